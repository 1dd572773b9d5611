//! The scene's physics: the tool point, the button, the valve and the bottle, on a clock of audio
//! samples.
//!
//! Time is counted in samples of 44.1 kHz. [`Physics::step`] moves the tool over the step (a
//! constant twist, or a straight line to a commanded pose) and evaluates the button **at every
//! sample**, so a press or release happens at an exact sample; everything else follows exactly
//! from those instants:
//!
//! * the button engages when the tool point is within `button_radius_m` of the button's axis and at
//!   least `press_depth_m` past its face; it disengages when the point is less than
//!   `release_depth_m` deep or more than `button_radius_m + 1 mm` off the axis (hysteresis);
//! * each engagement opens a *flow window* `[press + valve_delay, release + release_delay)`; water
//!   flows during the union of the windows (a window that would end before it starts never opens);
//! * while water flows the level rises by `flow_rate / volume` per second; at 100 % (the brim) it
//!   overflows: the level stays at 1 and the water is spilled.
//!
//! Every instant is logged as an [`Event`], which the audio synthesiser reads back, sample-exactly.

use awm_core::Twist;
use serde::Serialize;

use crate::config::{EpisodeParams, SAMPLE_RATE, SceneConfig};
use crate::error::WaterError;
use crate::math::{self, Quat, V3};
use crate::variants::{LawState, SuccessRule};

/// Off-axis hysteresis of the release condition, m.
const LATERAL_HYSTERESIS_M: f64 = 0.001;
/// The longest single step accepted, s.
const MAX_STEP_S: f64 = 60.0;

/// The tool point's pose in the base frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ToolPose {
    /// Position of the tool point, m.
    pub position: V3,
    /// Orientation `R_base←tool`, unit quaternion `[x, y, z, w]`.
    pub orientation: Quat,
}

/// What moves the tool during a step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ToolCommand {
    /// Integrate this base-frame twist (m/s, rad/s) kinematically over the step.
    Twist(Twist),
    /// The measured pose at the end of the step (e.g. `ArmState`); the tool point moves on a
    /// straight line from the previous pose to it during the step.
    Pose(ToolPose),
}

/// The kinds of logged instants.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EventKind {
    /// The button engaged (click).
    Press,
    /// The button disengaged (click).
    Release,
    /// Water starts to flow.
    FlowStart,
    /// Water stops.
    FlowStop,
    /// The level reached the brim while water flows.
    Overflow,
}

/// A logged instant: `kind` happened at audio sample `sample` (time `sample / 44100` s).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Event {
    /// The sample index.
    pub sample: u64,
    /// What happened.
    pub kind: EventKind,
}

/// Why an episode failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Failure {
    /// The bottle ran over.
    Overflow,
    /// Not decided within the time limit (never filled to the window, or still pressed).
    TimeLimit,
    /// `one-press` rule: the button was pressed a second time (decided at that press).
    SecondPress,
    /// `one-press` rule: the water stopped outside the success window, below it or above it
    /// without overflowing (decided at that stop; no top-up can follow).
    OutsideWindow,
}

/// The episode's state of decision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// Not decided yet.
    Running,
    /// The water stopped (after a release) with the level in the success window, no overflow.
    Success,
    /// Failed.
    Failed(Failure),
}

/// The outcome of an episode. Frozen once `status` is no longer `Running`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Outcome {
    /// Decision.
    pub status: Status,
    /// When it was decided, s.
    pub decided_at_s: Option<f64>,
    /// Level at the decision (or now, while running).
    pub final_level: f64,
    /// Level at the last release before the decision (`None`: never released).
    pub level_at_release: Option<f64>,
    /// Time of that release, s.
    pub release_time_s: Option<f64>,
    /// Time of the first press, s.
    pub first_press_s: Option<f64>,
    /// Number of presses until the decision.
    pub presses: u32,
    /// Spilled water until the decision, litres.
    pub spilled_l: f64,
    /// Deepest the tool point went past the button's face while within twice the button's
    /// radius of its axis, m (`None`: never that close).
    pub max_depth_m: Option<f64>,
    /// The tool was pushed against the dispenser's face: commanded deeper than the button's
    /// travel, where the face stops it ([`Physics`] clamps the tool point there).
    pub over_travel: bool,
}

impl Outcome {
    /// `status == Success`.
    pub fn success(&self) -> bool {
        self.status == Status::Success
    }

    /// No longer running.
    pub fn decided(&self) -> bool {
        self.status != Status::Running
    }
}

/// The level while water flows in segments: exact per sample, shared by the physics and the
/// audio so both see the identical level at every sample.
#[derive(Debug, Clone)]
pub(crate) struct LevelTrack {
    /// Level rise per sample while flowing.
    k: f64,
    flowing: bool,
    seg_n: u64,
    seg_level: f64,
    /// First sample at which the level is 1 (while flowing).
    n_full: u64,
    /// Spill of closed segments, fraction of the volume.
    spilled_closed: f64,
    /// A flow law other than the constant one (`None`: the original linear segments).
    law: Option<LawState>,
    /// Samples of flow in the closed segments (the head law's clock).
    open_closed: u64,
}

impl LevelTrack {
    pub(crate) fn new(start_level: f64, k_per_sample: f64, law: Option<LawState>) -> Self {
        Self {
            k: k_per_sample,
            flowing: false,
            seg_n: 0,
            seg_level: start_level.clamp(0.0, 1.0),
            n_full: u64::MAX,
            spilled_closed: 0.0,
            law,
            open_closed: 0,
        }
    }

    /// The rise of the level in the open segment from its start to sample `n` (a varying law).
    fn rise(law: &LawState, k: f64, seg_n: u64, open_closed: u64, n: u64) -> f64 {
        let open = n.saturating_sub(seg_n);
        law.cumulative(k, n.max(seg_n), open_closed + open) - law.cumulative(k, seg_n, open_closed)
    }

    /// The flow now relative to its nominal rate (1 for the constant flow; 0 when not flowing).
    pub(crate) fn relative_flow(&self, n: u64) -> f64 {
        match &self.law {
            None => 1.0,
            Some(law) => {
                let open = if self.flowing {
                    self.open_closed + n.saturating_sub(self.seg_n)
                } else {
                    self.open_closed
                };
                law.relative_flow(self.k, n, open)
            }
        }
    }

    pub(crate) fn flowing(&self) -> bool {
        self.flowing
    }

    pub(crate) fn n_full(&self) -> Option<u64> {
        self.flowing.then_some(self.n_full)
    }

    pub(crate) fn level(&self, n: u64) -> f64 {
        if !self.flowing {
            self.seg_level
        } else if n >= self.n_full {
            1.0
        } else if let Some(law) = &self.law {
            (self.seg_level + Self::rise(law, self.k, self.seg_n, self.open_closed, n)).min(1.0)
        } else {
            (self.seg_level + self.k * n.saturating_sub(self.seg_n) as f64).min(1.0)
        }
    }

    fn open_spill(&self, n: u64) -> f64 {
        if self.flowing && n > self.n_full {
            let rise = match &self.law {
                Some(law) => Self::rise(law, self.k, self.seg_n, self.open_closed, n),
                None => self.k * (n - self.seg_n) as f64,
            };
            (self.seg_level + rise - 1.0).max(0.0)
        } else {
            0.0
        }
    }

    /// Spilled fraction of the volume up to sample `n`.
    pub(crate) fn spilled(&self, n: u64) -> f64 {
        self.spilled_closed + self.open_spill(n)
    }

    pub(crate) fn start(&mut self, n: u64) {
        if self.flowing {
            return;
        }
        self.flowing = true;
        self.seg_n = n;
        if let Some(law) = &mut self.law {
            law.on_start(n);
            self.n_full = self.first_full(n);
            return;
        }
        let need = ((1.0 - self.seg_level) / self.k).ceil();
        self.n_full = if need <= 0.0 {
            n
        } else if need < 1e15 {
            n + need as u64
        } else {
            u64::MAX
        };
    }

    /// A varying law: the first sample `>= n` at which the open segment (starting at `n`)
    /// reaches the brim (the rise is non-decreasing: exponential then binary search), or
    /// `u64::MAX` when it never does (a drained tank).
    fn first_full(&self, n: u64) -> u64 {
        let Some(law) = &self.law else {
            return u64::MAX;
        };
        let full = |m: u64| self.seg_level + Self::rise(law, self.k, n, self.open_closed, m) >= 1.0;
        if full(n) {
            return n;
        }
        let (mut lo, mut step) = (n, 1u64);
        loop {
            let hi = n.saturating_add(step);
            if full(hi) {
                let mut hi = hi;
                while hi - lo > 1 {
                    let mid = lo + (hi - lo) / 2;
                    if full(mid) {
                        hi = mid;
                    } else {
                        lo = mid;
                    }
                }
                return hi;
            }
            lo = hi;
            if step >= 1 << 40 {
                return u64::MAX;
            }
            step *= 2;
        }
    }

    pub(crate) fn stop(&mut self, n: u64) {
        if !self.flowing {
            return;
        }
        self.spilled_closed += self.open_spill(n);
        self.seg_level = self.level(n);
        self.open_closed += n.saturating_sub(self.seg_n);
        self.seg_n = n;
        self.flowing = false;
        self.n_full = u64::MAX;
    }
}

/// A scheduled change of the number of open flow windows.
#[derive(Debug, Clone, Copy)]
struct Pending {
    sample: u64,
    delta: i32,
    window: u32,
}

/// Around the button's axis, out to this distance, the dispenser's face stops the tool point at
/// the button's full travel, m (the face is wider; this is the part a press can reach).
pub const FACE_STOP_LATERAL_M: f64 = 0.05;

/// The button geometry the physics needs, copied out of the config.
#[derive(Debug, Clone, Copy)]
struct Button {
    pos: V3,
    axis: V3,
    radius: f64,
    press: f64,
    release: f64,
    travel: f64,
}

impl Button {
    /// (depth past the face along the axis, distance from the axis).
    fn measure(&self, p: V3) -> (f64, f64) {
        let d = math::sub(p, self.pos);
        let depth = math::dot(d, self.axis);
        let lateral = math::norm(math::sub(d, math::scale(self.axis, depth)));
        (depth, lateral)
    }

    fn engages(&self, p: V3) -> bool {
        let (depth, lateral) = self.measure(p);
        depth >= self.press && lateral <= self.radius
    }

    fn holds(&self, p: V3) -> bool {
        let (depth, lateral) = self.measure(p);
        depth >= self.release && lateral <= self.radius + LATERAL_HYSTERESIS_M
    }
}

/// The physical state of one episode. Cheap to clone (the expert rolls clones forward).
#[derive(Debug, Clone)]
pub struct Physics {
    params: EpisodeParams,
    button: Button,
    success_min: f64,
    success_max: f64,
    rule: SuccessRule,
    law: Option<LawState>,
    volume_l: f64,
    k_per_sample: f64,
    valve_delay: u64,
    release_delay: u64,
    limit_sample: u64,
    /// Physics time: samples `< n` are final; the button has been evaluated at sample `n`.
    n: u64,
    /// Sum of the requested step durations, s (sample quantisation never drifts).
    requested_s: f64,
    pose: ToolPose,
    pressed: bool,
    windows_open: i32,
    window_id: u32,
    pending: Vec<Pending>,
    level: LevelTrack,
    overflow_logged: bool,
    events: Vec<Event>,
    outcome: Outcome,
    last_release: Option<(u64, f64)>,
}

fn samples_of(s: f64) -> u64 {
    (s * SAMPLE_RATE as f64).round() as u64
}

fn seconds_of(n: u64) -> f64 {
    n as f64 / SAMPLE_RATE as f64
}

impl Physics {
    /// The physics of an episode with these parameters; the tool starts at
    /// `params.tool_start_position_m` with the config's orientation, at rest.
    pub fn new(cfg: &SceneConfig, params: EpisodeParams) -> Result<Self, WaterError> {
        cfg.validate()?;
        params.validate(cfg)?;
        let d = &cfg.dispenser;
        let button = Button {
            pos: d.button_position_m,
            axis: cfg.button_axis_unit(),
            radius: d.button_radius_m,
            press: d.press_depth_m,
            release: d.release_depth_m,
            travel: d.button_travel_m,
        };
        let volume_l = params.volume_l();
        let k = params.fill_rate_per_s() / SAMPLE_RATE as f64;
        let law = LawState::new(&params.flow, SAMPLE_RATE as f64);
        let pose = ToolPose {
            position: params.tool_start_position_m,
            orientation: math::qnormalize(cfg.tool.orientation_xyzw),
        };
        let mut p = Physics {
            params,
            button,
            success_min: cfg.success_level.min,
            success_max: cfg.success_level.max,
            rule: cfg.success_rule,
            law,
            volume_l,
            k_per_sample: k,
            valve_delay: samples_of(params.valve_delay_s),
            release_delay: samples_of(params.release_delay_s),
            limit_sample: samples_of(cfg.time_limit_s),
            n: 0,
            requested_s: 0.0,
            pose,
            pressed: false,
            windows_open: 0,
            window_id: 0,
            pending: Vec::with_capacity(16),
            level: LevelTrack::new(params.start_level, k, law),
            overflow_logged: false,
            events: Vec::with_capacity(64),
            outcome: Outcome {
                status: Status::Running,
                decided_at_s: None,
                final_level: params.start_level,
                level_at_release: None,
                release_time_s: None,
                first_press_s: None,
                presses: 0,
                spilled_l: 0.0,
                max_depth_m: None,
                over_travel: false,
            },
            last_release: None,
        };
        // Sample 0: the tool may start on the button.
        p.note_depth(pose.position);
        if p.button.engages(pose.position) {
            p.toggle(0);
        }
        p.fire_pending(0);
        Ok(p)
    }

    /// Advances by `dt` seconds under `cmd`. The physics clock is quantised to samples: after any
    /// sequence of steps, the time is `round(Σ dt · 44100)` samples.
    pub fn step(&mut self, dt: f64, cmd: ToolCommand) -> Result<(), WaterError> {
        if !(dt.is_finite() && dt > 0.0 && dt <= MAX_STEP_S) {
            return Err(WaterError::InvalidInput {
                call: "Scene::step",
                why: format!("dt {dt} must be finite, > 0 and <= {MAX_STEP_S} s"),
            });
        }
        check_command(&cmd)?;
        let requested = self.requested_s + dt;
        let n_end = samples_of(requested).max(self.n);
        self.advance(n_end, dt, cmd);
        self.requested_s = requested;
        Ok(())
    }

    /// Advances by exactly `samples` samples under `cmd`.
    pub fn step_samples(&mut self, samples: u64, cmd: ToolCommand) -> Result<(), WaterError> {
        if samples == 0 || samples > samples_of(MAX_STEP_S) {
            return Err(WaterError::InvalidInput {
                call: "Scene::step_samples",
                why: format!(
                    "{samples} samples must be in [1, {}]",
                    samples_of(MAX_STEP_S)
                ),
            });
        }
        check_command(&cmd)?;
        let n_end = self.n + samples;
        self.advance(n_end, seconds_of(samples), cmd);
        self.requested_s = seconds_of(n_end);
        Ok(())
    }

    fn advance(&mut self, n_end: u64, dt: f64, cmd: ToolCommand) {
        let p0 = self.pose.position;
        let mut end_pose = match cmd {
            ToolCommand::Twist(t) => ToolPose {
                position: math::add(p0, math::scale(t.linear, dt)),
                orientation: math::integrate_orientation(self.pose.orientation, t.angular, dt),
            },
            ToolCommand::Pose(p) => ToolPose {
                position: p.position,
                orientation: math::qnormalize(p.orientation),
            },
        };
        // The dispenser's face (at the button's full travel) is rigid: the tool point stops
        // there. Depth is linear along the straight path, so clamping its end keeps the whole
        // step in front of the face.
        let (depth, lateral) = self.button.measure(end_pose.position);
        if depth > self.button.travel && lateral <= FACE_STOP_LATERAL_M {
            end_pose.position = math::sub(
                end_pose.position,
                math::scale(self.button.axis, depth - self.button.travel),
            );
            if self.outcome.status == Status::Running {
                self.outcome.over_travel = true;
            }
        }
        let p1 = end_pose.position;
        let n0 = self.n;
        let len = n_end - n0;
        let pos_at = |m: u64| -> V3 {
            if len == 0 {
                p1
            } else {
                let f = (m - n0) as f64 / len as f64;
                math::add(p0, math::scale(math::sub(p1, p0), f))
            }
        };
        let mut cur = n0;
        while cur < n_end {
            let mut next = n_end;
            if let Some(p) = self.pending.first() {
                next = next.min(p.sample);
            }
            if !self.overflow_logged
                && let Some(full) = self.level.n_full()
            {
                next = next.min(full);
            }
            if self.outcome.status == Status::Running && self.limit_sample > cur {
                next = next.min(self.limit_sample);
            }
            let next = next.max(cur + 1);
            match self.find_transition(cur, next, &pos_at) {
                Some(m) => {
                    cur = m;
                    self.toggle(m);
                }
                None => cur = next,
            }
            self.fire_pending(cur);
        }
        self.note_depth(p1);
        self.pose = end_pose;
        self.n = n_end;
    }

    /// The first sample in `(a, b]` at which the button changes state, if any.
    fn find_transition(&self, a: u64, b: u64, pos_at: &impl Fn(u64) -> V3) -> Option<u64> {
        let (pa, pb) = (pos_at(a + 1), pos_at(b));
        let (da, la) = self.button.measure(pa);
        let (db, lb) = self.button.measure(pb);
        // Depth is linear and the distance from the axis convex along the straight segment, so
        // the endpoints bound the whole interval.
        if self.pressed {
            if da.min(db) >= self.button.release
                && la.max(lb) <= self.button.radius + LATERAL_HYSTERESIS_M
            {
                return None;
            }
            (a + 1..=b).find(|&m| !self.button.holds(pos_at(m)))
        } else {
            if da.max(db) < self.button.press {
                return None;
            }
            (a + 1..=b).find(|&m| self.button.engages(pos_at(m)))
        }
    }

    /// Depth is linear along a step, so its maximum is at a step's end: noting every end pose
    /// finds the deepest point.
    fn note_depth(&mut self, p: V3) {
        let (depth, lateral) = self.button.measure(p);
        let o = &mut self.outcome;
        if o.status == Status::Running
            && lateral <= self.button.radius * 2.0
            && o.max_depth_m.is_none_or(|m| depth > m)
        {
            o.max_depth_m = Some(depth);
        }
    }

    fn toggle(&mut self, m: u64) {
        if self.pressed {
            self.pressed = false;
            self.log(m, EventKind::Release);
            let level = self.level.level(m);
            self.last_release = Some((m, level));
            let id = self.window_id;
            let stop = m + self.release_delay;
            // The window's start may still be pending: if it would not open before it closes,
            // it never opens.
            if let Some(i) = self
                .pending
                .iter()
                .position(|p| p.window == id && p.delta > 0)
                && self.pending[i].sample >= stop
            {
                self.pending.remove(i);
                return;
            }
            self.schedule(Pending {
                sample: stop,
                delta: -1,
                window: id,
            });
        } else {
            self.pressed = true;
            self.log(m, EventKind::Press);
            if self.outcome.status == Status::Running {
                self.outcome.presses += 1;
                self.outcome.first_press_s.get_or_insert(seconds_of(m));
                if self.rule == SuccessRule::OnePress && self.outcome.presses > 1 {
                    self.decide(m, Status::Failed(Failure::SecondPress));
                }
            }
            self.window_id = self.window_id.wrapping_add(1);
            self.schedule(Pending {
                sample: m + self.valve_delay,
                delta: 1,
                window: self.window_id,
            });
        }
    }

    fn schedule(&mut self, p: Pending) {
        let at = self.pending.partition_point(|q| q.sample <= p.sample);
        self.pending.insert(at, p);
    }

    /// Fires every pending change due at or before `cur`, then the overflow and time-limit
    /// checks at `cur`.
    fn fire_pending(&mut self, cur: u64) {
        // The brim first: water that reaches it at the very sample it stops has overflowed.
        self.check_overflow(cur);
        while let Some(&first) = self.pending.first() {
            if first.sample > cur {
                break;
            }
            let s = first.sample;
            let before = self.windows_open > 0;
            while self.pending.first().is_some_and(|p| p.sample == s) {
                let p = self.pending.remove(0);
                self.windows_open += p.delta;
            }
            let after = self.windows_open > 0;
            if !before && after {
                self.level.start(s);
                self.log(s, EventKind::FlowStart);
            } else if before && !after {
                self.level.stop(s);
                self.log(s, EventKind::FlowStop);
                let level = self.level.level(s);
                if self.outcome.status == Status::Running && !self.overflow_logged {
                    if level >= self.success_min && level <= self.success_max {
                        self.decide(s, Status::Success);
                    } else if self.rule == SuccessRule::OnePress {
                        self.decide(s, Status::Failed(Failure::OutsideWindow));
                    }
                }
            }
        }
        self.check_overflow(cur);
        if self.outcome.status == Status::Running && cur >= self.limit_sample {
            self.decide(self.limit_sample, Status::Failed(Failure::TimeLimit));
        }
    }

    fn check_overflow(&mut self, cur: u64) {
        if !self.overflow_logged
            && let Some(full) = self.level.n_full()
            && cur >= full
        {
            self.overflow_logged = true;
            self.log(full, EventKind::Overflow);
            if self.outcome.status == Status::Running {
                self.decide(full, Status::Failed(Failure::Overflow));
            }
        }
    }

    fn decide(&mut self, s: u64, status: Status) {
        let o = &mut self.outcome;
        o.status = status;
        o.decided_at_s = Some(seconds_of(s));
        o.final_level = self.level.level(s);
        o.spilled_l = self.level.spilled(s) * self.volume_l;
        if let Some((m, level)) = self.last_release {
            o.level_at_release = Some(level);
            o.release_time_s = Some(seconds_of(m));
        }
    }

    fn log(&mut self, sample: u64, kind: EventKind) {
        self.events.push(Event { sample, kind });
    }

    /// Physics time in samples (audio samples `[0, sample())` are determined).
    pub fn sample(&self) -> u64 {
        self.n
    }

    /// Physics time, s.
    pub fn time_s(&self) -> f64 {
        seconds_of(self.n)
    }

    /// The episode parameters.
    pub fn params(&self) -> &EpisodeParams {
        &self.params
    }

    /// The tool pose now.
    pub fn tool_pose(&self) -> ToolPose {
        self.pose
    }

    /// The button is engaged now.
    pub fn button_pressed(&self) -> bool {
        self.pressed
    }

    /// How far the tool point is past the button's face along its axis now, m (negative: in
    /// front of it).
    pub fn button_depth_m(&self) -> f64 {
        self.button.measure(self.pose.position).0
    }

    /// Distance of the tool point from the button's axis now, m.
    pub fn button_offset_m(&self) -> f64 {
        self.button.measure(self.pose.position).1
    }

    /// How far the button itself is pushed in, for drawing: the tool's depth clamped to
    /// `[0, travel]` when the tool point is over the button, else 0.
    pub fn button_displacement_m(&self) -> f64 {
        let (depth, lateral) = self.button.measure(self.pose.position);
        if lateral <= self.button.radius + LATERAL_HYSTERESIS_M {
            depth.clamp(0.0, self.button.travel)
        } else {
            0.0
        }
    }

    /// The flow now relative to the episode's nominal `flow_rate_l_per_s` (1 for the constant
    /// flow; the law's value when the valve is closed).
    pub fn relative_flow(&self) -> f64 {
        self.level.relative_flow(self.n)
    }

    /// The success rule of the episode.
    pub fn success_rule(&self) -> SuccessRule {
        self.rule
    }

    /// Water is flowing now.
    pub fn flowing(&self) -> bool {
        self.level.flowing()
    }

    /// Fill level now, fraction of the bottle's volume (1 = brim).
    pub fn level(&self) -> f64 {
        self.level.level(self.n)
    }

    /// Water spilled so far, litres.
    pub fn spilled_l(&self) -> f64 {
        self.level.spilled(self.n) * self.volume_l
    }

    /// No water flows and none is scheduled to (the button is not engaged, no window pending).
    pub fn settled(&self) -> bool {
        !self.pressed && !self.level.flowing() && self.pending.is_empty()
    }

    /// Every logged event so far, in order of `sample`.
    pub fn events(&self) -> &[Event] {
        &self.events
    }

    /// The outcome (frozen once decided).
    pub fn outcome(&self) -> Outcome {
        let mut o = self.outcome;
        if o.status == Status::Running {
            o.final_level = self.level();
            o.spilled_l = self.spilled_l();
            if let Some((m, level)) = self.last_release {
                o.level_at_release = Some(level);
                o.release_time_s = Some(seconds_of(m));
            }
        }
        o
    }

    /// The centre of the button's face at rest and the direction it is pushed (unit).
    pub fn button_frame(&self) -> (V3, V3) {
        (self.button.pos, self.button.axis)
    }

    /// A level track at the episode's start, for the audio to replay the events on.
    pub(crate) fn initial_level_track(&self) -> LevelTrack {
        LevelTrack::new(self.params.start_level, self.k_per_sample, self.law)
    }
}

fn check_command(cmd: &ToolCommand) -> Result<(), WaterError> {
    match cmd {
        ToolCommand::Twist(t) => {
            if !(math::finite(&t.linear) && math::finite(&t.angular)) {
                return Err(WaterError::InvalidInput {
                    call: "Scene::step",
                    why: format!("twist {t:?} is not finite"),
                });
            }
            if math::norm(t.linear) > 10.0 || math::norm(t.angular) > 100.0 {
                return Err(WaterError::InvalidInput {
                    call: "Scene::step",
                    why: format!("twist {t:?} is beyond 10 m/s or 100 rad/s"),
                });
            }
        }
        ToolCommand::Pose(p) => {
            if !(math::finite(&p.position) && math::finite(&p.orientation)) {
                return Err(WaterError::InvalidInput {
                    call: "Scene::step",
                    why: format!("pose {p:?} is not finite"),
                });
            }
            let n = math::qnorm(p.orientation);
            if (n - 1.0).abs() > 1e-3 {
                return Err(WaterError::InvalidInput {
                    call: "Scene::step",
                    why: format!("pose orientation {:?} has norm {n}, not 1", p.orientation),
                });
            }
        }
    }
    Ok(())
}
