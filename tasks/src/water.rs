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
//!   arm, like [`awm_daemon::virtual_time::KinematicArm`]). With [`WaterWorldOptions::arm_lag`] the
//!   command reaches the tool through the Gen3 twist-response model instead ([`ArmLag`]: dead
//!   time, then a first-order lag), and the arm state reports the lagged (actual) twist.
//! * **Inference latency**: [`World::tick_work`] of a tick that ran the models is drawn from
//!   [`WaterWorldOptions::latency`] ([`LatencyModel`]: a constant, or the measured distribution
//!   of an engine), seeded by [`WaterWorldOptions::seed`].
//! * **End**: [`World::finished`] once the scene's outcome is decided, so the run stops there.
//!
//! Time is the scene's sample clock: virtual time `t` (the run starting at 0) is sample
//! `round(t · 44100)`. A scene error inside [`World::command`] (which cannot fail) is kept and
//! returned by the next [`World::audio`] call.

use std::collections::VecDeque;
use std::time::Duration;

use awm_core::{Timestamp, Twist};
use awm_ipc::{ArmMode, ArmState, Frame, MessageKind, MsgHeader, TwistCommand};
use awm_water::{
    ActionFrame, CHUNK_STEPS, Expert, ExpertConfig, Resume, SAMPLE_RATE, Scene, ToolCommand,
};

use awm_daemon::virtual_time::{World, WorldError};

/// The Gen3's response to a streamed twist, first order plus dead time: a command published at
/// `t` starts to act at `t + dead_time`, and from then the tool's twist `v` follows the
/// commanded `u` by `dv/dt = (u − v) / tau` (per component, base frame): a step reaches 63 % of
/// its height `tau` after the dead time, 95 % after `3 tau`.
///
/// [`ArmLag::GEN3_ASSUMED`] holds the defaults, which are **assumed, not measured**: neither the
/// Kortex protocol notes nor the platform facts of this project give a measured twist response of
/// the Gen3, and no published step response of its high-level twist command was found. What is
/// documented (Kinova's Gen3 user guide and Kortex API): high-level servoing runs the base's
/// kinematic control at 1 kHz, streamed twists are accepted at 40 Hz (25 ms, the feedback rate
/// of the high-level channel), and the arm filters and acceleration-limits the commanded twist.
/// The assumed 40 ms dead time is one 25 ms high-level cycle plus the network and the control
/// library's set-point handoff; the 50 ms time constant (a −3 dB bandwidth of ~3 Hz) is the
/// smoothing of that filter. Both should be replaced by a step response measured on the arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ArmLag {
    /// Commands take effect this much after their time stamp (0..=1 s).
    pub dead_time: Duration,
    /// Time constant of the first-order lag (0 = none: the command acts at once; 0..=1 s).
    pub tau: Duration,
}

impl ArmLag {
    /// The assumed Gen3 twist response: 40 ms dead time, 50 ms time constant (see the type).
    pub const GEN3_ASSUMED: ArmLag = ArmLag {
        dead_time: Duration::from_millis(40),
        tau: Duration::from_millis(50),
    };

    /// Largest dead time and time constant accepted.
    pub const MAX: Duration = Duration::from_secs(1);

    /// Both in `0..=`[`ArmLag::MAX`].
    pub fn validate(&self) -> Result<(), DelayError> {
        if self.dead_time > Self::MAX || self.tau > Self::MAX {
            return Err(DelayError::ArmLag(format!(
                "dead time {:?} and time constant {:?} must be at most {:?} each",
                self.dead_time,
                self.tau,
                Self::MAX
            )));
        }
        Ok(())
    }
}

/// The simulated work of a tick that ran the models ([`World::tick_work`]): the inference
/// latency of the engine in use.
#[derive(Debug, Clone, PartialEq)]
pub enum LatencyModel {
    /// Every model tick takes this long (`virtual.tick_work_ms`; zero by default).
    Fixed(Duration),
    /// Every model tick takes one of these durations (ns), drawn uniformly and independently
    /// from a random stream seeded by [`WaterWorldOptions::seed`]: the measured distribution
    /// of an engine ([`LatencyModel::measured`]).
    Empirical {
        /// The measured durations, ns (at least one).
        samples_ns: Vec<u64>,
    },
}

impl Default for LatencyModel {
    /// No work: `Fixed(0)`.
    fn default() -> Self {
        LatencyModel::Fixed(Duration::ZERO)
    }
}

/// The measured latency distributions shipped with the crate (`tasks/data/latency-NAME.json`).
const MEASURED: &[(&str, &str)] = &[("tract", include_str!("../data/latency-tract.json"))];

impl LatencyModel {
    /// Names of the measured distributions [`LatencyModel::measured`] knows.
    pub fn measured_names() -> Vec<&'static str> {
        MEASURED.iter().map(|(n, _)| *n).collect()
    }

    /// The measured distribution `name` (`tract`: the tract engine running the bundled water
    /// models on the 2-core machine; `tasks/data/latency-tract.json` says how it was measured).
    pub fn measured(name: &str) -> Result<Self, DelayError> {
        let (_, text) = MEASURED.iter().find(|(n, _)| *n == name).ok_or_else(|| {
            DelayError::Latency(format!(
                "no measured latency named {name:?} (known: {})",
                Self::measured_names().join(", ")
            ))
        })?;
        Self::from_json(text)
    }

    /// A distribution from a latency file (`{"samples_ns": [...], ...}`, the format of
    /// `tasks/data/latency-*.json`).
    pub fn from_json(text: &str) -> Result<Self, DelayError> {
        #[derive(serde::Deserialize)]
        struct File {
            samples_ns: Vec<u64>,
        }
        let f: File = serde_json::from_str(text)
            .map_err(|e| DelayError::Latency(format!("latency file: {e}")))?;
        let m = LatencyModel::Empirical {
            samples_ns: f.samples_ns,
        };
        m.validate()?;
        Ok(m)
    }

    /// An empirical distribution has at least one sample, every duration is at most 10 s.
    pub fn validate(&self) -> Result<(), DelayError> {
        const MAX_NS: u64 = 10_000_000_000;
        match self {
            LatencyModel::Fixed(d) if *d > Duration::from_nanos(MAX_NS) => Err(
                DelayError::Latency(format!("fixed latency {d:?} is above 10 s")),
            ),
            LatencyModel::Fixed(_) => Ok(()),
            LatencyModel::Empirical { samples_ns } if samples_ns.is_empty() => Err(
                DelayError::Latency("empirical latency without samples".into()),
            ),
            LatencyModel::Empirical { samples_ns } => match samples_ns.iter().max() {
                Some(&m) if m > MAX_NS => Err(DelayError::Latency(format!(
                    "empirical latency sample {m} ns is above 10 s"
                ))),
                _ => Ok(()),
            },
        }
    }

    /// Mean, ns.
    pub fn mean_ns(&self) -> f64 {
        match self {
            LatencyModel::Fixed(d) => d.as_nanos() as f64,
            LatencyModel::Empirical { samples_ns } => {
                samples_ns.iter().map(|&s| s as f64).sum::<f64>() / samples_ns.len().max(1) as f64
            }
        }
    }

    /// The `q`-quantile (0..=1, nearest rank), ns.
    pub fn quantile_ns(&self, q: f64) -> u64 {
        match self {
            LatencyModel::Fixed(d) => u64::try_from(d.as_nanos()).unwrap_or(u64::MAX),
            LatencyModel::Empirical { samples_ns } => {
                let mut v = samples_ns.clone();
                v.sort_unstable();
                let i = ((q.clamp(0.0, 1.0) * v.len() as f64).ceil() as usize).max(1) - 1;
                v.get(i).copied().unwrap_or(0)
            }
        }
    }
}

/// A bad [`ArmLag`] or [`LatencyModel`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DelayError {
    /// The arm lag is out of range.
    #[error("arm lag: {0}")]
    ArmLag(String),
    /// The latency model is unusable.
    #[error("latency: {0}")]
    Latency(String),
}

/// Options of a [`WaterWorld`].
#[derive(Debug, Clone, PartialEq)]
pub struct WaterWorldOptions {
    /// Camera frame size `(width, height)`, pixels (8..=4096 each).
    pub camera_size: (u32, u32),
    /// Camera frame period.
    pub camera_period: Duration,
    /// Simulated work of every tick that ran the models (see [`World::tick_work`]): fixed (the
    /// default, zero) or drawn per tick.
    pub latency: LatencyModel,
    /// Seed of the latency draws ([`LatencyModel::Empirical`]); `awm eval water` uses the
    /// trial's seed.
    pub seed: u64,
    /// The arm's twist response ([`ArmLag`]); `None`: a perfect arm, the command acts at once.
    pub arm_lag: Option<ArmLag>,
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
    /// 112×112 (the demonstrations' default `--image-size`), a frame per 50 ms tick, no work,
    /// a perfect arm.
    fn default() -> Self {
        Self {
            camera_size: (112, 112),
            camera_period: Duration::from_millis(50),
            latency: LatencyModel::default(),
            seed: 0,
            arm_lag: None,
            expert_chunks: None,
        }
    }
}

/// [`awm_water::Scene`] as a [`World`] (see the module documentation).
#[derive(Debug, Clone)]
pub struct WaterWorld {
    scene: Scene,
    opts: WaterWorldOptions,
    /// The twist in force, base frame (with [`WaterWorldOptions::arm_lag`]: the lagged one).
    twist: Twist,
    /// The newest command, base frame.
    commanded: Twist,
    /// With [`WaterWorldOptions::arm_lag`]: the commands in their dead time and the lag.
    lag: Option<Lag>,
    /// The latency draws' random stream (splitmix64 state).
    rng: u64,
    error: Option<WorldError>,
    seq: u64,
    commands: u64,
    /// With [`WaterWorldOptions::expert_chunks`]: the expert whose home is the start pose, how
    /// it resumes, and its chunk at the last camera frame (tool frame).
    expert: Option<(Expert, Resume)>,
    label: Option<[[f32; 6]; CHUNK_STEPS]>,
}

/// The arm lag's state: the commands in their dead time and the command in force.
#[derive(Debug, Clone)]
struct Lag {
    dead_time_ns: u64,
    tau_s: f64,
    /// `(first sample it acts at, twist)`, in order; sized at creation (one command per ms of
    /// dead time, plus two), so a command allocates nothing.
    pending: VecDeque<(u64, Twist)>,
    /// The command acting now (past its dead time).
    target: Twist,
}

impl Lag {
    /// Makes every command whose dead time has ended by sample `s` the one acting; whether one
    /// did.
    fn take_due(&mut self, s: u64) -> bool {
        let mut any = false;
        while let Some(&(at, tw)) = self.pending.front() {
            if at > s {
                break;
            }
            self.target = tw;
            self.pending.pop_front();
            any = true;
        }
        any
    }
}

/// The lag's sub-step: 44 samples (~1 ms), on boundaries at multiples of it.
const LAG_SUBSTEP: u64 = 44;

/// `a + (b − a)·w`, per component.
fn lerp(a: Twist, b: Twist, w: f64) -> Twist {
    let (a, b) = (a.to_array(), b.to_array());
    Twist::from_array(std::array::from_fn(|i| a[i] + (b[i] - a[i]) * w))
}

/// splitmix64: the next value of the stream at `state`.
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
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
        opts.latency
            .validate()
            .map_err(|e| WorldError(format!("water world: {e}")))?;
        let lag = match opts.arm_lag {
            None => None,
            Some(l) => {
                l.validate()
                    .map_err(|e| WorldError(format!("water world: {e}")))?;
                let cap = usize::try_from(l.dead_time.as_millis()).unwrap_or(usize::MAX) + 2;
                Some(Lag {
                    dead_time_ns: u64::try_from(l.dead_time.as_nanos()).unwrap_or(u64::MAX),
                    tau_s: l.tau.as_secs_f64(),
                    pending: VecDeque::with_capacity(cap),
                    target: Twist::ZERO,
                })
            }
        };
        let expert = if let Some(cfg) = opts.expert_chunks {
            let e = Expert::new(cfg, scene.physics())
                .map_err(|e| WorldError(format!("water world: the expert: {e}")))?;
            Some((e, Resume::for_scene(scene.config())))
        } else {
            None
        };
        Ok(Self {
            scene,
            rng: opts.seed ^ 0x6c61_7465_6e63_7921,
            opts,
            twist: Twist::ZERO,
            commanded: Twist::ZERO,
            lag,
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

    /// The twist in force, base frame: with [`WaterWorldOptions::arm_lag`] the arm's actual
    /// (lagged) twist, else the newest command.
    pub fn twist(&self) -> Twist {
        self.twist
    }

    /// The newest command, base frame (before the arm's lag).
    pub fn commanded_twist(&self) -> Twist {
        self.commanded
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
        if self.lag.is_some() {
            return self.advance_lagged(target);
        }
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

    /// [`WaterWorld::advance_to`] through the arm lag: in sub-steps of ~1 ms (and at every
    /// command's end of dead time), each stepped under the exact mean of the exponential over
    /// it, so the tool's position at every boundary is the lagged twist's integral.
    fn advance_lagged(&mut self, target: u64) -> Result<(), WorldError> {
        let Some(lag) = self.lag.as_mut() else {
            return Ok(());
        };
        while self.scene.sample() < target {
            let s = self.scene.sample();
            lag.take_due(s);
            let mut end = target.min((s / LAG_SUBSTEP + 1) * LAG_SUBSTEP);
            if let Some(&(at, _)) = lag.pending.front() {
                end = end.min(at);
            }
            let n = end - s;
            let (mean, next) = if lag.tau_s > 0.0 {
                let h = n as f64 / f64::from(SAMPLE_RATE);
                let decay = (-h / lag.tau_s).exp();
                // v(t) = u + (v0 − u)·e^(−t/τ); its mean over [0, h] and its value at h.
                let mean_rest = (1.0 - decay) * lag.tau_s / h;
                (
                    lerp(lag.target, self.twist, mean_rest),
                    lerp(lag.target, self.twist, decay),
                )
            } else {
                (lag.target, lag.target)
            };
            self.scene
                .step_samples(n, ToolCommand::Twist(mean))
                .map_err(|e| WorldError(format!("water scene: {e}")))?;
            self.twist = next;
        }
        // A command whose dead time ends exactly here acts from here (at once without a lag).
        if lag.take_due(self.scene.sample()) && lag.tau_s <= 0.0 {
            self.twist = lag.target;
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
        // With the arm lag: the actual (lagged) twist.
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
        let twist = if twist.is_finite() {
            twist
        } else {
            Twist::ZERO
        };
        self.commanded = twist;
        match self.lag.as_mut() {
            None => self.twist = twist,
            Some(lag) => {
                let at = sample_of(Timestamp(
                    cmd.header.timestamp_ns.saturating_add(lag.dead_time_ns),
                ));
                // Full only if commands come faster than one per ms: the oldest then acts now.
                if lag.pending.len() == lag.pending.capacity()
                    && let Some((_, tw)) = lag.pending.pop_front()
                {
                    lag.target = tw;
                }
                lag.pending.push_back((at, twist));
            }
        }
    }

    fn tick_work(&mut self, _index: u64, _deadline: Timestamp, ran_pipeline: bool) -> Duration {
        if !ran_pipeline {
            return Duration::ZERO;
        }
        match &self.opts.latency {
            LatencyModel::Fixed(d) => *d,
            LatencyModel::Empirical { samples_ns } => {
                let r = splitmix64(&mut self.rng);
                let i = ((u128::from(r) * samples_ns.len() as u128) >> 64) as usize;
                Duration::from_nanos(samples_ns.get(i).copied().unwrap_or(0))
            }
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
