//! `awm eval water --relabel DIR`: every trial written as a demonstration episode whose states
//! are the policy's own and whose labels are the privileged expert's (DAgger). The folder is an
//! `awm-water-demos` dataset (water/README.md, "Dataset format"), so `train_water.py train
//! --relabelled DIR` trains the policies on it unchanged.
//!
//! Per tick `i` (deadline `i · 50 ms`, the demonstrations' timing), taken when the runner asks
//! for the tick's camera frame, i.e. with the scene standing at the deadline (tick 0, before
//! the runner's first, at the start):
//! * `frames[i]`: that frame;
//! * `actions[i]`: the label, [`Expert::resume`] from the scene's state and the twist the arm
//!   executes, its [`Expert::chunk`] in the tool frame ("what the expert would do from here");
//! * `ticks[i]`: the state row, `expert_phase` the resumed expert's phase;
//! * `plans[i]`: the chunk the policy produced at that tick ([`World::tick_output`]; zeros at
//!   ticks where the models did not run), from which the world model's frame condition is made;
//! * per streamer cycle (25 ms at 40 Hz): `twists` (the command in force, base frame) and
//!   `cycle_pose`; the microphone as `audio.wav`.
//!
//! A trial ends when its outcome is decided, so an episode has no tail after the decision
//! (`tail_s` 0). The recording is taken through [`World`]'s calls, so the trial is the same as
//! without it.

use std::path::Path;

use anyhow::{Context, Result};
use awm_core::Timestamp;
use awm_daemon::virtual_time::{TickView, World, WorldError, WorldWrapper};
use awm_ipc::{ArmState, TwistCommand};
use awm_tasks::water::WaterWorld;
use awm_water::dataset::{
    self, DemoConfig, EarlyRelease, EpisodeData, EpisodeSummary, LateRelease,
};
use awm_water::{ActionFrame, CHUNK_STEPS, Expert, ExpertConfig, Resume, SceneConfig};

/// Samples of one 50 ms tick at 44.1 kHz.
const SAMPLES_PER_TICK: usize = 2205;
/// Streamer cycles per tick in the demonstrations' format (25 ms control periods).
const CYCLES_PER_TICK: usize = 2;
const CHUNK_LEN: usize = CHUNK_STEPS * 6;

/// A [`WaterWorld`] that records the trial as a relabelled demonstration.
pub struct RelabelWorld {
    inner: WaterWorld,
    home: Expert,
    resume: Resume,
    d: EpisodeData,
}

/// How relabelled episodes are described in their `episode.json` and `dataset.json`.
pub fn demo_config(scene: &SceneConfig, image_size: usize) -> DemoConfig {
    DemoConfig {
        scene: scene.clone(),
        expert: ExpertConfig::default(),
        image_size,
        tail_s: 0.0,
        late_release: LateRelease::OFF,
        early_release: EarlyRelease::OFF,
        execution_delay_s: 0.0,
    }
}

impl RelabelWorld {
    /// Records `inner` (a trial at its start), labelling with the default expert, made now so
    /// that its home is the trial's start pose.
    pub fn new(inner: WaterWorld, scene: &SceneConfig) -> Result<Self, WorldError> {
        let s = inner.scene();
        let home = Expert::new(ExpertConfig::default(), s.physics())
            .map_err(|e| WorldError(format!("relabel: the expert: {e}")))?;
        let (w, _) = inner.camera_size();
        let d = EpisodeData {
            seed: s.seed(),
            params: *s.params(),
            outcome: s.outcome(),
            events: Vec::new(),
            ticks: 0,
            cycles: 0,
            image_size: w as usize,
            audio: Vec::new(),
            frames: Vec::new(),
            actions: Vec::new(),
            plans: Vec::new(),
            late_release_s: None,
            early_release_level: None,
            twists: Vec::new(),
            cycle_pose: Vec::new(),
            state: Vec::new(),
        };
        let mut me = Self {
            inner,
            home,
            resume: Resume::for_scene(scene),
            d,
        };
        // The runner's first tick is at one period (its audio is the first 50 ms); tick 0, at
        // t = 0, is recorded here (rendering is a pure function of the state).
        let (w, h) = me.inner.camera_size();
        let mut rgb = vec![0u8; w as usize * h as usize * 3];
        World::camera(&mut me, 0, Timestamp(0), &mut rgb)?;
        Ok(me)
    }

    /// The recorded world.
    pub fn inner(&self) -> &WaterWorld {
        &self.inner
    }

    /// The episode: the ticks whose audio was heard (`T` = whole ticks of audio, at most the
    /// frames taken), `2T` streamer cycles; outcome and events as the trial ended.
    pub fn finish(self) -> Result<(WaterWorld, EpisodeData)> {
        let mut d = self.d;
        let t = d.ticks.min(d.audio.len() / SAMPLES_PER_TICK);
        let c = t * CYCLES_PER_TICK;
        anyhow::ensure!(
            d.cycles >= c,
            "relabel: {} streamer cycles for {t} ticks (expected {c})",
            d.cycles
        );
        let px = d.image_size * d.image_size * 3;
        d.ticks = t;
        d.cycles = c;
        d.audio.truncate(t * SAMPLES_PER_TICK);
        d.frames.truncate(t * px);
        d.actions.truncate(t * CHUNK_LEN);
        d.plans.truncate(t * CHUNK_LEN);
        d.state.truncate(t * dataset::TICK_COLUMNS.len());
        d.twists.truncate(c * 6);
        d.cycle_pose.truncate(c * 7);
        let s = self.inner.scene();
        d.outcome = s.outcome();
        d.events = s.events().to_vec();
        Ok((self.inner, d))
    }
}

/// Writes `d` as episode `i` of the dataset `root`; its summary for the index.
pub fn write(root: &Path, cfg: &DemoConfig, i: usize, d: &EpisodeData) -> Result<EpisodeSummary> {
    let dir = dataset::episode_dir_name(i);
    dataset::write_episode(&root.join(&dir), cfg, d)
        .with_context(|| format!("writing {}", root.join(&dir).display()))?;
    Ok(EpisodeSummary {
        dir,
        seed: d.seed,
        outcome: d.outcome,
        ticks: d.ticks,
        late_release_s: None,
        early_release_level: None,
    })
}

/// Records the episode; the rest is the water world's.
impl WorldWrapper for RelabelWorld {
    type Inner = WaterWorld;
    fn wrapped(&self) -> &WaterWorld {
        &self.inner
    }
    fn wrapped_mut(&mut self) -> &mut WaterWorld {
        &mut self.inner
    }
    fn audio(&mut self, first: u64, out: &mut [f32]) -> Result<(), WorldError> {
        self.inner.audio(first, out)?;
        self.d.audio.extend_from_slice(out);
        Ok(())
    }
    fn camera(&mut self, index: u64, t: Timestamp, rgb: &mut [u8]) -> Result<(), WorldError> {
        self.inner.camera(index, t, rgb)?;
        if index != self.d.ticks as u64 {
            return Err(WorldError(format!(
                "relabel: camera frame {index} after {} frames: every tick's frame is needed \
                 (camera period = control period, no skipped ticks)",
                self.d.ticks
            )));
        }
        let ph = self.inner.scene().physics();
        let expert = self.home.resume(ph, self.inner.twist(), self.resume);
        let label = expert.chunk(ph, ActionFrame::Tool);
        let mut first = expert.clone();
        first.act(ph);
        self.d
            .state
            .extend_from_slice(&dataset::state_row(ph, first.phase()));
        self.d.actions.extend(label.iter().flatten());
        self.d.plans.extend([0.0f32; CHUNK_LEN]);
        self.d.frames.extend_from_slice(rgb);
        self.d.ticks += 1;
        Ok(())
    }
    fn arm_state(&mut self, t: Timestamp) -> Option<ArmState> {
        let s = self.inner.arm_state(t);
        let pose = self.inner.scene().tool_pose();
        self.d
            .cycle_pose
            .extend(pose.position.iter().map(|&v| v as f32));
        self.d
            .cycle_pose
            .extend(pose.orientation.iter().map(|&v| v as f32));
        s
    }
    fn command(&mut self, cmd: &TwistCommand) {
        self.inner.command(cmd);
        self.d
            .twists
            .extend(self.inner.twist().to_array().map(|v| v as f32));
        self.d.cycles += 1;
    }
    fn tick_output(&mut self, tick: &TickView<'_>) {
        let Ok(i) = usize::try_from(tick.index) else {
            return;
        };
        let a = &tick.output.actions;
        if let Some(dst) = self.d.plans.get_mut(i * CHUNK_LEN..(i + 1) * CHUNK_LEN)
            && a.len() == CHUNK_LEN
        {
            dst.copy_from_slice(a);
        }
    }
}
