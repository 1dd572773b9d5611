//! The water-filling scene ([`awm_water::Scene`]) as a virtual-time [`World`]: the daemon's own
//! tick and streamer code closes the loop on the simulated dispenser (issue 6, `awm eval water`).
//!
//! * **Microphone**: the scene's 44.1 kHz audio; the scene is stepped (under the twist in force)
//!   up to the end of each block before the block is read, so only simulated time is heard.
//! * **Camera**: [`Scene::render`] at [`WaterWorldOptions::camera_size`] (square, the size the
//!   demonstrations were recorded at), one frame per [`WaterWorldOptions::camera_period`]
//!   (default 50 ms: frame `k` at tick `k`'s deadline, when the scene stands exactly there —
//!   the demonstrations' timing). A frame asked for at a time the scene has passed shows the
//!   scene now.
//! * **Arm**: the scene's tool is the arm. [`World::arm_state`] steps the scene to the cycle's
//!   time and reports the tool pose and the twist in force; [`World::command`] turns the
//!   published [`TwistCommand`] from its frame (`command.frame`) into the base frame with the
//!   tool orientation at its time and holds it until the next one (a perfect velocity-controlled
//!   arm, like [`awm_daemon::sim::KinematicArm`]).
//! * **End**: [`World::finished`] once the scene's outcome is decided, so the run stops there.
//!
//! Time is the scene's sample clock: virtual time `t` (the run starting at 0) is sample
//! `round(t · 44100)`. A scene error inside [`World::command`] (which cannot fail) is kept and
//! returned by the next [`World::audio`] call.

use std::time::Duration;

use awm_core::{Timestamp, Twist};
use awm_ipc::{ArmMode, ArmState, Frame, MessageKind, MsgHeader, TwistCommand};
use awm_water::{
    ActionFrame, CHUNK_STEPS, Expert, ExpertConfig, Resume, SAMPLE_RATE, Scene, ToolCommand,
};

use awm_daemon::sim::{World, WorldError};

/// Options of a [`WaterWorld`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WaterWorldOptions {
    /// Camera frame size `(width, height)`, pixels (8..=4096 each).
    pub camera_size: (u32, u32),
    /// Camera frame period.
    pub camera_period: Duration,
    /// Simulated work of every tick that ran the models (see [`World::tick_work`]).
    pub tick_work: Duration,
    /// Replace each chunk the models produce with the privileged expert's chunk from the
    /// scene's state at the tick's deadline ([`awm_water::Expert::resume`], tool frame), so the
    /// expert acts through the daemon's own streamer (ensembling, ruckig, limits): the ceiling
    /// a learned policy can reach on this actuation path. The models still run (same timing).
    ///
    /// The expert's configuration: [`ExpertConfig::default`] is the anticipating expert,
    /// [`ExpertConfig::reactive`] the reactive rule (a pure level threshold). `None`: the
    /// models' own chunks.
    pub expert_chunks: Option<ExpertConfig>,
}

impl Default for WaterWorldOptions {
    /// 112×112 (the demonstrations' default `--image-size`), a frame per 50 ms tick, no work.
    fn default() -> Self {
        Self {
            camera_size: (112, 112),
            camera_period: Duration::from_millis(50),
            tick_work: Duration::ZERO,
            expert_chunks: None,
        }
    }
}

/// [`awm_water::Scene`] as a [`World`] (see the module documentation).
#[derive(Debug, Clone)]
pub struct WaterWorld {
    scene: Scene,
    opts: WaterWorldOptions,
    /// The twist in force, base frame.
    twist: Twist,
    error: Option<WorldError>,
    seq: u64,
    commands: u64,
    /// With [`WaterWorldOptions::expert_chunks`]: the expert whose home is the start pose, how
    /// it resumes, and its chunk at the last camera frame (tool frame).
    expert: Option<(Expert, Resume)>,
    label: Option<[[f32; 6]; CHUNK_STEPS]>,
}

/// Sample index of virtual time `t` (from 0): `round(t · 44100)`.
pub fn sample_of(t: Timestamp) -> u64 {
    let r = u128::from(SAMPLE_RATE);
    u64::try_from((u128::from(t.0) * r + 500_000_000) / 1_000_000_000).unwrap_or(u64::MAX)
}

impl WaterWorld {
    /// The scene as a world. The arm starts at [`Scene::tool_pose`], at rest.
    pub fn new(scene: Scene, opts: WaterWorldOptions) -> Result<Self, WorldError> {
        let (w, h) = opts.camera_size;
        if !(8..=4096).contains(&w) || !(8..=4096).contains(&h) {
            return Err(WorldError(format!(
                "water world: camera size {w}×{h} must be 8..=4096 each"
            )));
        }
        if opts.camera_period.is_zero() {
            return Err(WorldError("water world: camera period is zero".into()));
        }
        let expert = if let Some(cfg) = opts.expert_chunks {
            let e = Expert::new(cfg, scene.physics())
                .map_err(|e| WorldError(format!("water world: the expert: {e}")))?;
            Some((e, Resume::for_scene(scene.config())))
        } else {
            None
        };
        Ok(Self {
            scene,
            opts,
            twist: Twist::ZERO,
            error: None,
            seq: 0,
            commands: 0,
            expert,
            label: None,
        })
    }

    /// The scene (outcome, level, events, …).
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// The twist in force, base frame.
    pub fn twist(&self) -> Twist {
        self.twist
    }

    /// Commands received.
    pub fn commands(&self) -> u64 {
        self.commands
    }

    /// A scene error raised while applying a command, if any (also returned by the next
    /// [`World::audio`]).
    pub fn error(&self) -> Option<&WorldError> {
        self.error.as_ref()
    }

    /// Steps the scene under the twist in force to sample `target` (no-op if it is there).
    fn advance_to(&mut self, target: u64) -> Result<(), WorldError> {
        // At most 60 s per step (the scene's limit).
        const MAX: u64 = 60 * SAMPLE_RATE as u64;
        while self.scene.sample() < target {
            let n = (target - self.scene.sample()).min(MAX);
            self.scene
                .step_samples(n, ToolCommand::Twist(self.twist))
                .map_err(|e| WorldError(format!("water scene: {e}")))?;
        }
        Ok(())
    }

    fn keep(&mut self, r: Result<(), WorldError>) {
        if let Err(e) = r
            && self.error.is_none()
        {
            self.error = Some(e);
        }
    }
}

impl World for WaterWorld {
    fn audio_rate(&self) -> u32 {
        SAMPLE_RATE
    }

    fn audio(&mut self, first: u64, out: &mut [f32]) -> Result<(), WorldError> {
        if let Some(e) = &self.error {
            return Err(e.clone());
        }
        if first != self.scene.audio_position() {
            return Err(WorldError(format!(
                "water world: audio asked from sample {first}, the scene is at {}",
                self.scene.audio_position()
            )));
        }
        self.advance_to(first + out.len() as u64)?;
        self.scene
            .audio(out)
            .map_err(|e| WorldError(format!("water scene: {e}")))
    }

    fn camera_size(&self) -> (u32, u32) {
        self.opts.camera_size
    }

    fn camera_period(&self) -> Duration {
        self.opts.camera_period
    }

    fn camera(&mut self, _index: u64, t: Timestamp, rgb: &mut [u8]) -> Result<(), WorldError> {
        self.advance_to(sample_of(t))?;
        if let Some((home, resume)) = &self.expert {
            let ph = self.scene.physics();
            let chunk = home
                .resume(ph, self.twist, *resume)
                .chunk(ph, ActionFrame::Tool);
            self.label = Some(chunk);
        }
        let (w, h) = self.opts.camera_size;
        self.scene
            .render(rgb, w as usize, h as usize)
            .map_err(|e| WorldError(format!("water scene: render: {e}")))
    }

    fn arm_state(&mut self, t: Timestamp) -> Option<ArmState> {
        let r = self.advance_to(sample_of(t));
        self.keep(r);
        let pose = self.scene.tool_pose();
        let s = ArmState {
            header: MsgHeader::new(MessageKind::ArmState, t, self.seq),
            position: pose.position,
            orientation: pose.orientation,
            twist_linear: self.twist.linear,
            twist_angular: self.twist.angular,
            mode: ArmMode::Velocity as u32,
            fault_flags: 0,
        };
        self.seq += 1;
        Some(s)
    }

    fn command(&mut self, cmd: &TwistCommand) {
        self.commands += 1;
        let r = self.advance_to(sample_of(Timestamp(cmd.header.timestamp_ns)));
        self.keep(r);
        let twist = Twist {
            linear: cmd.linear,
            angular: cmd.angular,
        };
        let twist = match cmd.frame() {
            Some(Frame::Tool) => twist.rotated(self.scene.tool_pose().orientation),
            _ => twist,
        };
        self.twist = if twist.is_finite() {
            twist
        } else {
            Twist::ZERO
        };
    }

    fn tick_work(&mut self, _index: u64, _deadline: Timestamp, ran_pipeline: bool) -> Duration {
        if ran_pipeline {
            self.opts.tick_work
        } else {
            Duration::ZERO
        }
    }

    fn finished(&self) -> bool {
        self.scene.done() || self.error.is_some()
    }

    fn replace_chunk(&mut self, _index: u64, chunk: &mut [f32]) {
        // The expert's chunk from the scene at the newest camera frame: the tick's deadline
        // when the camera period is the control period (the default).
        if let Some(label) = &self.label
            && chunk.len() == CHUNK_STEPS * 6
        {
            for (dst, src) in chunk.iter_mut().zip(label.iter().flatten()) {
                *dst = *src;
            }
        }
    }
}
