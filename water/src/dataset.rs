//! Demonstrations: the expert run over episodes, recorded at the control loop's rates, and the
//! on-disk dataset format (documented in `water/README.md`, read by
//! `water/python/awm_water_data.py`).

use std::path::Path;

use serde_json::{Value, json};

use crate::audio::resonance_hz;
use crate::config::{EpisodeParams, SAMPLE_RATE, SceneConfig};
use crate::error::WaterError;
use crate::expert::{ActionFrame, CHUNK_STEP_S, CHUNK_STEPS, Expert, ExpertConfig, Phase, Resume};
use crate::physics::{Event, EventKind, Failure, Outcome, Status, ToolCommand};
use crate::scene::Scene;

/// Format name in `dataset.json`.
pub const DATASET_FORMAT: &str = "awm-water-demos";
/// Format name in each `episode.json`.
pub const EPISODE_FORMAT: &str = "awm-water-episode";
/// Format version of both.
pub const FORMAT_VERSION: u32 = 1;
/// The control tick (camera frame, action chunk, state row), s.
pub const TICK_S: f64 = CHUNK_STEP_S;
/// Audio samples per tick (50 ms at 44.1 kHz).
pub const SAMPLES_PER_TICK: usize = 2205;
/// Columns of `ticks.npy`.
pub const TICK_COLUMNS: [&str; 14] = [
    "time_s",
    "level",
    "button_pressed",
    "flowing",
    "spilled_l",
    "button_depth_m",
    "tool_x",
    "tool_y",
    "tool_z",
    "tool_qx",
    "tool_qy",
    "tool_qz",
    "tool_qw",
    "expert_phase",
];
/// Names of the `expert_phase` codes 0..=5.
pub const PHASES: [&str; 6] = ["approach", "press", "hold", "retract", "return", "done"];

fn phase_code(p: Phase) -> u8 {
    match p {
        Phase::Approach => 0,
        Phase::Press => 1,
        Phase::Hold => 2,
        Phase::Retract => 3,
        Phase::Return => 4,
        Phase::Done => 5,
    }
}

/// The `ticks.npy` row of `physics` with the expert in `phase` (columns [`TICK_COLUMNS`]).
pub fn state_row(ph: &crate::physics::Physics, phase: Phase) -> [f32; 14] {
    let pose = ph.tool_pose();
    [
        ph.time_s() as f32,
        ph.level() as f32,
        f32::from(u8::from(ph.button_pressed())),
        f32::from(u8::from(ph.flowing())),
        ph.spilled_l() as f32,
        ph.button_depth_m() as f32,
        pose.position[0] as f32,
        pose.position[1] as f32,
        pose.position[2] as f32,
        pose.orientation[0] as f32,
        pose.orientation[1] as f32,
        pose.orientation[2] as f32,
        pose.orientation[3] as f32,
        f32::from(phase_code(phase)),
    ]
}

/// How demonstrations are made.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoConfig {
    /// The scene.
    pub scene: SceneConfig,
    /// The expert.
    pub expert: ExpertConfig,
    /// Side of the square camera frames, pixels.
    pub image_size: usize,
    /// Recorded after the expert is back home and the outcome is decided, s.
    pub tail_s: f64,
    /// Late-release perturbation of some episodes (off by default).
    pub late_release: LateRelease,
    /// Early-release perturbation of some other episodes (off by default).
    pub early_release: EarlyRelease,
    /// The delay between a decision and its effect on the tool in the scene the demonstrations
    /// are for (the arm's twist response and the inference latency; `awm eval water --scene
    /// hard` adds 102.5 ms), s, in `[0, 1]`. Every episode's executed release then comes this
    /// much (rounded to control periods) after the expert's decision, as the arm would let go,
    /// while the recorded chunks are the decision itself ("retract now"). Give the expert the
    /// same [`ExpertConfig::actuation_delay_s`] so it decides that much ahead. 0 (default):
    /// the release acts at once, the demonstrations as before.
    pub execution_delay_s: f64,
}

/// A demonstration perturbation (DART-style): in a fraction of the episodes the executed
/// release comes late — the arm keeps holding the button for a random delay after the expert's
/// rule says "let go" — while the recorded chunks stay the expert's own decision from each state
/// ("retract now"). A policy trained on expert states only never sees a bottle past its release
/// point and has no example of what to do there; these episodes give it one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LateRelease {
    /// Fraction of episodes perturbed, in [0, 1].
    pub fraction: f64,
    /// The delay is uniform in `[min_s, max_s]`.
    pub min_s: f64,
    /// See `min_s`.
    pub max_s: f64,
}

impl LateRelease {
    /// No perturbation.
    pub const OFF: LateRelease = LateRelease {
        fraction: 0.0,
        min_s: 0.0,
        max_s: 0.0,
    };

    fn validate(&self) -> Result<(), WaterError> {
        if !(self.fraction.is_finite() && (0.0..=1.0).contains(&self.fraction)) {
            return Err(crate::error::param(
                "late_release.fraction",
                "must be in [0, 1]",
            ));
        }
        if !(self.min_s.is_finite()
            && self.max_s.is_finite()
            && 0.0 <= self.min_s
            && self.min_s <= self.max_s
            && self.max_s <= 5.0)
        {
            return Err(crate::error::param(
                "late_release",
                format!(
                    "delay range [{}, {}] s must satisfy 0 <= min <= max <= 5",
                    self.min_s, self.max_s
                ),
            ));
        }
        Ok(())
    }

    /// The delay of episode `seed` (s), or `None` when it is not perturbed. Its own stream
    /// (seed mixed with a constant), so the scene's draws do not change.
    pub fn delay_for(&self, seed: u64) -> Option<f64> {
        if self.fraction <= 0.0 {
            return None;
        }
        let mut r = crate::rng::SplitMix64::new(seed ^ 0x6c61_7465_5f72_656c);
        let u = r.uniform();
        let d = r.range(self.min_s, self.max_s);
        (u < self.fraction).then_some(d)
    }
}

/// The other demonstration perturbation: in a fraction of the episodes (never one with a late
/// release) the executed release comes early — the arm lets go once backing off would stop the
/// water at a level drawn below the success band — and then, back at the stand-off point, the
/// expert takes over again ([`Expert::resume`]) and tops the bottle up. While it backs off the
/// recorded chunks are, per [`EarlyLabels`], what is executed or the resumed expert's decision
/// from each state ("push back in"). A policy that let go too early finds itself in such a
/// state, and the expert's own episodes never show one: no top-up, no short second hold.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EarlyRelease {
    /// Fraction of episodes perturbed, in [0, 1]; with [`LateRelease::fraction`] at most 1.
    pub fraction: f64,
    /// The level the water would stop at is uniform in `[min_level, max_level]`.
    pub min_level: f64,
    /// See `min_level`; below the success band's lower end.
    pub max_level: f64,
    /// What the chunks recorded while backing off say.
    pub labels: EarlyLabels,
}

/// The labels of an early release's back-off (from the release to the expert's take-over).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EarlyLabels {
    /// The resumed expert's decision from each state ("push back in", then "press again"),
    /// DART-style: the back-off is a perturbation the labels correct.
    Resumed,
    /// What is executed (back off, then the take-over and the top-up): the back-off is part of
    /// the demonstration, and only the top-up is taught.
    Executed,
}

impl EarlyRelease {
    /// No perturbation.
    pub const OFF: EarlyRelease = EarlyRelease {
        fraction: 0.0,
        min_level: 0.0,
        max_level: 0.0,
        labels: EarlyLabels::Executed,
    };

    fn validate(&self, late: &LateRelease, scene: &SceneConfig) -> Result<(), WaterError> {
        if !(self.fraction.is_finite() && (0.0..=1.0).contains(&self.fraction)) {
            return Err(crate::error::param(
                "early_release.fraction",
                "must be in [0, 1]",
            ));
        }
        if self.fraction + late.fraction > 1.0 + 1e-12 {
            return Err(crate::error::param(
                "early_release.fraction",
                format!(
                    "{} + late_release.fraction {} must be at most 1 (an episode has one perturbation)",
                    self.fraction, late.fraction
                ),
            ));
        }
        if self.fraction > 0.0 {
            let band = scene.success_level.min;
            if !(self.min_level.is_finite()
                && self.max_level.is_finite()
                && 0.0 < self.min_level
                && self.min_level <= self.max_level
                && self.max_level < band)
            {
                return Err(crate::error::param(
                    "early_release",
                    format!(
                        "level range [{}, {}] must satisfy 0 < min <= max < {band} (the success band's lower end)",
                        self.min_level, self.max_level
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The level of episode `seed` at which the arm lets go early, or `None` when it is not
    /// perturbed. Drawn from the same stream as [`LateRelease::delay_for`]: the episodes with a
    /// late release are the same with or without this one, and none has both.
    pub fn level_for(&self, seed: u64, late: &LateRelease) -> Option<f64> {
        if self.fraction <= 0.0 {
            return None;
        }
        let mut r = crate::rng::SplitMix64::new(seed ^ 0x6c61_7465_5f72_656c);
        let u = r.uniform();
        let _late_delay = r.range(late.min_s, late.max_s);
        let level = r.range(self.min_level, self.max_level);
        let lo = late.fraction.max(0.0);
        (u >= lo && u < lo + self.fraction).then_some(level)
    }
}

impl Default for DemoConfig {
    fn default() -> Self {
        DemoConfig {
            scene: SceneConfig::default(),
            expert: ExpertConfig::default(),
            image_size: 112,
            tail_s: 0.25,
            late_release: LateRelease::OFF,
            early_release: EarlyRelease::OFF,
            execution_delay_s: 0.0,
        }
    }
}

/// One recorded episode, in memory (the arrays are C order, as written).
#[derive(Debug, Clone)]
pub struct EpisodeData {
    /// The episode's seed.
    pub seed: u64,
    /// Its parameters.
    pub params: EpisodeParams,
    /// Its outcome.
    pub outcome: Outcome,
    /// Every event.
    pub events: Vec<Event>,
    /// Ticks `T` (frames, chunks, state rows).
    pub ticks: usize,
    /// Control periods `C = T · periods_per_tick`.
    pub cycles: usize,
    /// Frame side, pixels.
    pub image_size: usize,
    /// `[T · 2205]` microphone samples.
    pub audio: Vec<f32>,
    /// `[T, S, S, 3]` RGB8 frames.
    pub frames: Vec<u8>,
    /// `[T, 16, 6]` action chunks, tool frame: the expert's decision from each state (the label).
    pub actions: Vec<f32>,
    /// `[T, 16, 6]` the chunks as executed (the plan of the perturbed expert); equal to
    /// `actions` in an episode without perturbation.
    pub plans: Vec<f32>,
    /// The late-release delay of this episode (s), `None` when not perturbed.
    pub late_release_s: Option<f64>,
    /// The early release's level (where the water would have stopped), `None` when not
    /// perturbed.
    pub early_release_level: Option<f64>,
    /// `[C, 6]` executed twists, base frame.
    pub twists: Vec<f32>,
    /// `[C, 7]` tool pose at the start of each control period.
    pub cycle_pose: Vec<f32>,
    /// `[T, 14]` state at each tick, columns [`TICK_COLUMNS`].
    pub state: Vec<f32>,
}

fn validate_execution_delay(d: f64) -> Result<(), WaterError> {
    if !(d.is_finite() && (0.0..=1.0).contains(&d)) {
        return Err(crate::error::param(
            "execution_delay_s",
            format!("{d} s must be in [0, 1]"),
        ));
    }
    Ok(())
}

/// Runs the expert over the episode of `seed` and records it.
///
/// Tick `i` is at `t_i = i · 50 ms`: the state row, the frame and the chunk are taken at `t_i`
/// (before stepping); then the expert acts for each control period of the tick and the scene
/// steps; then the tick's 2205 audio samples `[t_i, t_{i+1})` are read. Recording stops
/// `tail_s` after the expert is back home with the outcome decided, or at the time limit.
pub fn record_episode(cfg: &DemoConfig, seed: u64) -> Result<EpisodeData, WaterError> {
    let s = cfg.image_size;
    if !(crate::render::MIN_SIDE..=crate::render::MAX_SIDE).contains(&s) {
        return Err(crate::error::param(
            "image_size",
            format!("{s} must be in [8, 4096]"),
        ));
    }
    if !(cfg.tail_s.is_finite() && (0.0..=10.0).contains(&cfg.tail_s)) {
        return Err(crate::error::param("tail_s", "must be in [0, 10] s"));
    }
    cfg.late_release.validate()?;
    cfg.early_release.validate(&cfg.late_release, &cfg.scene)?;
    validate_execution_delay(cfg.execution_delay_s)?;
    let late = cfg.late_release.delay_for(seed);
    // The executed release lags the decision by the scene's delay plus the perturbation's.
    let hold_on = late.unwrap_or(0.0) + cfg.execution_delay_s;
    let mut late_pending = (hold_on > 0.0).then_some(hold_on);
    let label_decision = late_pending.is_some();
    let early = cfg.early_release.level_for(seed, &cfg.late_release);
    let mut early_pending = early;
    // Between the early release and the expert taking over again at the stand-off point.
    let mut backing_off_early = false;
    let resume = Resume::for_scene(&cfg.scene);
    let mut scene = Scene::new(&cfg.scene, seed)?;
    let mut expert = Expert::new(cfg.expert, scene.physics())?;
    let dt = cfg.expert.control_period_s;
    let per_tick = (TICK_S / dt).round() as usize;
    let max_ticks = ((cfg.scene.time_limit_s + cfg.tail_s) / TICK_S).ceil() as usize + 1;
    let tail_ticks = (cfg.tail_s / TICK_S).round() as usize;

    let mut d = EpisodeData {
        seed,
        params: *scene.params(),
        outcome: scene.outcome(),
        events: Vec::new(),
        ticks: 0,
        cycles: 0,
        image_size: s,
        audio: Vec::new(),
        frames: Vec::new(),
        actions: Vec::new(),
        plans: Vec::new(),
        late_release_s: late,
        early_release_level: early,
        twists: Vec::new(),
        cycle_pose: Vec::new(),
        state: Vec::new(),
    };
    let mut frame = vec![0u8; s * s * 3];
    let mut tail_left: Option<usize> = None;
    for _ in 0..max_ticks {
        d.state
            .extend_from_slice(&state_row(scene.physics(), expert.phase()));
        scene.render(&mut frame, s, s)?;
        d.frames.extend_from_slice(&frame);
        let plan = if backing_off_early {
            expert.chunk_resuming(scene.physics(), ActionFrame::Tool, resume)
        } else {
            expert.chunk(scene.physics(), ActionFrame::Tool)
        };
        let label = if backing_off_early {
            match cfg.early_release.labels {
                EarlyLabels::Resumed => expert
                    .resume(scene.physics(), expert.last_twist(), resume)
                    .chunk(scene.physics(), ActionFrame::Tool),
                EarlyLabels::Executed => plan,
            }
        } else if label_decision {
            expert.deciding().chunk(scene.physics(), ActionFrame::Tool)
        } else {
            plan
        };
        d.actions.extend(label.iter().flatten());
        d.plans.extend(plan.iter().flatten());
        for _ in 0..per_tick {
            if let Some(delay) = late_pending
                && expert.release_due(scene.physics())
            {
                expert.delay_release((delay / dt).round() as u32);
                late_pending = None;
            }
            if let Some(level) = early_pending
                && expert.phase() == Phase::Hold
                && !expert.release_due(scene.physics())
                && expert.final_level_if_released_after(scene.physics(), 0) >= level
            {
                expert.delay_release(0);
                early_pending = None;
                backing_off_early = true;
            }
            if backing_off_early && expert.phase() == Phase::Return {
                expert = expert.resume(scene.physics(), expert.last_twist(), resume);
                backing_off_early = false;
            }
            let pose = scene.tool_pose();
            let tw = expert.act(scene.physics());
            d.twists.extend(tw.to_array().map(|v| v as f32));
            d.cycle_pose.extend(pose.position.iter().map(|&v| v as f32));
            d.cycle_pose
                .extend(pose.orientation.iter().map(|&v| v as f32));
            scene.step(dt, ToolCommand::Twist(tw))?;
            d.cycles += 1;
        }
        let n = scene.audio_ready() as usize;
        let at = d.audio.len();
        d.audio.resize(at + n, 0.0);
        scene.audio(&mut d.audio[at..])?;
        d.ticks += 1;
        if tail_left.is_none() && expert.phase() == Phase::Done && scene.done() {
            tail_left = Some(tail_ticks);
        }
        if let Some(t) = &mut tail_left {
            if *t == 0 {
                break;
            }
            *t -= 1;
        }
        if scene.time_s() >= cfg.scene.time_limit_s + cfg.tail_s {
            break;
        }
    }
    if d.audio.len() != d.ticks * SAMPLES_PER_TICK {
        return Err(WaterError::Dataset {
            path: format!("episode {seed}"),
            why: format!(
                "{} audio samples for {} ticks (expected {} per tick)",
                d.audio.len(),
                d.ticks,
                SAMPLES_PER_TICK
            ),
        });
    }
    d.outcome = scene.outcome();
    d.events = scene.events().to_vec();
    Ok(d)
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> WaterError {
    WaterError::Dataset {
        path: path.display().to_string(),
        why: e.to_string(),
    }
}

/// Writes a `|u1` C-order `.npy` (NumPy format 1.0), through awm-audio's writer.
pub fn write_npy_u8(path: &Path, shape: &[usize], data: &[u8]) -> Result<(), WaterError> {
    awm_audio::npy::write_npy_u8(path, shape, data).map_err(|e| io_err(path, e))
}

fn write_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<(), WaterError> {
    awm_audio::npy::write_npy_f32(path, shape, data).map_err(|e| io_err(path, e))
}

/// The status as one word: `success`, `overflow`, `time_limit`, `second_press`,
/// `outside_window` (the last two: the `one-press` rule) or `running`.
pub fn status_name(s: Status) -> &'static str {
    match s {
        Status::Running => "running",
        Status::Success => "success",
        Status::Failed(Failure::Overflow) => "overflow",
        Status::Failed(Failure::TimeLimit) => "time_limit",
        Status::Failed(Failure::SecondPress) => "second_press",
        Status::Failed(Failure::OutsideWindow) => "outside_window",
    }
}

fn event_name(k: EventKind) -> &'static str {
    match k {
        EventKind::Press => "press",
        EventKind::Release => "release",
        EventKind::FlowStart => "flow_start",
        EventKind::FlowStop => "flow_stop",
        EventKind::Overflow => "overflow",
    }
}

/// The outcome as JSON (`status` one word).
pub fn outcome_json(o: &Outcome) -> Value {
    json!({
        "status": status_name(o.status),
        "success": o.success(),
        "decided_at_s": o.decided_at_s,
        "final_level": o.final_level,
        "level_at_release": o.level_at_release,
        "release_time_s": o.release_time_s,
        "first_press_s": o.first_press_s,
        "presses": o.presses,
        "spilled_l": o.spilled_l,
        "max_depth_m": o.max_depth_m,
        "over_travel": o.over_travel,
    })
}

/// Writes one episode into `dir` (created if needed): `audio.wav`, `frames.npy`,
/// `actions.npy`, `twists.npy`, `cycle_pose.npy`, `ticks.npy`, `episode.json`.
pub fn write_episode(dir: &Path, cfg: &DemoConfig, d: &EpisodeData) -> Result<(), WaterError> {
    std::fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
    let wav = dir.join("audio.wav");
    awm_audio::wav::write_wav_f32(&wav, &d.audio, SAMPLE_RATE).map_err(|e| io_err(&wav, e))?;
    let s = d.image_size;
    write_npy_u8(&dir.join("frames.npy"), &[d.ticks, s, s, 3], &d.frames)?;
    write_f32(
        &dir.join("actions.npy"),
        &[d.ticks, CHUNK_STEPS, 6],
        &d.actions,
    )?;
    write_f32(&dir.join("plans.npy"), &[d.ticks, CHUNK_STEPS, 6], &d.plans)?;
    write_f32(&dir.join("twists.npy"), &[d.cycles, 6], &d.twists)?;
    write_f32(&dir.join("cycle_pose.npy"), &[d.cycles, 7], &d.cycle_pose)?;
    write_f32(
        &dir.join("ticks.npy"),
        &[d.ticks, TICK_COLUMNS.len()],
        &d.state,
    )?;
    let p = &d.params;
    let events: Vec<Value> = d
        .events
        .iter()
        .map(|e| {
            json!({
                "sample": e.sample,
                "time_s": e.sample as f64 / f64::from(SAMPLE_RATE),
                "kind": event_name(e.kind),
            })
        })
        .collect();
    let meta = json!({
        "format": EPISODE_FORMAT,
        "version": FORMAT_VERSION,
        "seed": d.seed,
        "params": p,
        "derived": {
            "volume_l": p.volume_l(),
            "fill_rate_per_s": p.fill_rate_per_s(),
            "resonance_hz_start": resonance_hz(&cfg.scene.audio, p, p.start_level),
            "resonance_hz_full": resonance_hz(&cfg.scene.audio, p, 1.0),
        },
        "outcome": outcome_json(&d.outcome),
        "late_release_s": d.late_release_s,
        "early_release_level": d.early_release_level,
        "events": events,
        "sample_rate": SAMPLE_RATE,
        "tick_s": TICK_S,
        "samples_per_tick": SAMPLES_PER_TICK,
        "control_period_s": cfg.expert.control_period_s,
        "ticks": d.ticks,
        "cycles": d.cycles,
        "image": {"height": s, "width": s, "channels": 3},
        "chunk": {"steps": CHUNK_STEPS, "step_s": CHUNK_STEP_S},
        "action_frame": "tool",
        "action_units": "m/s,rad/s",
        "twist_frame": "base",
        "tick_columns": TICK_COLUMNS,
        "phases": PHASES,
        "files": {
            "audio": "audio.wav",
            "frames": "frames.npy",
            "actions": "actions.npy",
            "plans": "plans.npy",
            "twists": "twists.npy",
            "cycle_pose": "cycle_pose.npy",
            "ticks": "ticks.npy",
        },
    });
    write_json(&dir.join("episode.json"), &meta)
}

fn write_json(path: &Path, v: &Value) -> Result<(), WaterError> {
    let text = serde_json::to_string_pretty(v).map_err(|e| io_err(path, e))?;
    std::fs::write(path, text + "\n").map_err(|e| io_err(path, e))
}

/// One line of the dataset's index.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSummary {
    /// Folder name inside the dataset, `episode_00000`.
    pub dir: String,
    /// Seed.
    pub seed: u64,
    /// Outcome.
    pub outcome: Outcome,
    /// Ticks.
    pub ticks: usize,
    /// The late-release delay (s) when the episode was perturbed.
    pub late_release_s: Option<f64>,
    /// The early release's level when the episode was perturbed that way.
    pub early_release_level: Option<f64>,
}

/// The folder name of episode `i`.
pub fn episode_dir_name(i: usize) -> String {
    format!("episode_{i:05}")
}

/// Records `episodes` episodes with seeds `seed, seed + 1, …` into `out` (one folder each, plus
/// `dataset.json`); `progress` sees each episode's summary as it is written.
pub fn write_dataset(
    out: &Path,
    cfg: &DemoConfig,
    episodes: usize,
    seed: u64,
    mut progress: impl FnMut(&EpisodeSummary),
) -> Result<Vec<EpisodeSummary>, WaterError> {
    cfg.scene.validate()?;
    cfg.expert.validate()?;
    cfg.late_release.validate()?;
    cfg.early_release.validate(&cfg.late_release, &cfg.scene)?;
    validate_execution_delay(cfg.execution_delay_s)?;
    std::fs::create_dir_all(out).map_err(|e| io_err(out, e))?;
    let mut list = Vec::with_capacity(episodes);
    for i in 0..episodes {
        let ep_seed = seed.wrapping_add(i as u64);
        let d = record_episode(cfg, ep_seed)?;
        let name = episode_dir_name(i);
        write_episode(&out.join(&name), cfg, &d)?;
        let sum = EpisodeSummary {
            dir: name,
            seed: ep_seed,
            outcome: d.outcome,
            ticks: d.ticks,
            late_release_s: d.late_release_s,
            early_release_level: d.early_release_level,
        };
        progress(&sum);
        list.push(sum);
    }
    write_index(out, cfg, seed, &list, Value::Null)?;
    Ok(list)
}

/// Writes `out/dataset.json`, the index of the episodes in `list` (made with `cfg`, first seed
/// `seed`). A non-null `source` is added as the field `source` (e.g. how relabelled episodes
/// were made).
pub fn write_index(
    out: &Path,
    cfg: &DemoConfig,
    seed: u64,
    list: &[EpisodeSummary],
    source: Value,
) -> Result<(), WaterError> {
    let index: Vec<Value> = list
        .iter()
        .map(|e| {
            json!({
                "dir": e.dir,
                "seed": e.seed,
                "ticks": e.ticks,
                "status": status_name(e.outcome.status),
                "success": e.outcome.success(),
                "final_level": e.outcome.final_level,
                "level_at_release": e.outcome.level_at_release,
                "late_release_s": e.late_release_s,
                "early_release_level": e.early_release_level,
            })
        })
        .collect();
    let mut meta = json!({
        "format": DATASET_FORMAT,
        "version": FORMAT_VERSION,
        "seed": seed,
        "episodes": index,
        "successes": list.iter().filter(|e| e.outcome.success()).count(),
        "image_size": cfg.image_size,
        "tail_s": cfg.tail_s,
        "sample_rate": SAMPLE_RATE,
        "tick_s": TICK_S,
        "scene_config": cfg.scene,
        "expert": cfg.expert,
        "late_release": {
            "fraction": cfg.late_release.fraction,
            "min_s": cfg.late_release.min_s,
            "max_s": cfg.late_release.max_s,
        },
        "perturbed": list.iter().filter(|e| e.late_release_s.is_some()).count(),
        "early_release": {
            "fraction": cfg.early_release.fraction,
            "min_level": cfg.early_release.min_level,
            "max_level": cfg.early_release.max_level,
            "labels": match cfg.early_release.labels {
                EarlyLabels::Resumed => "resumed",
                EarlyLabels::Executed => "executed",
            },
        },
        "early_released": list.iter().filter(|e| e.early_release_level.is_some()).count(),
        "execution_delay_s": cfg.execution_delay_s,
    });
    if !source.is_null() {
        meta["source"] = source;
    }
    write_json(&out.join("dataset.json"), &meta)
}
