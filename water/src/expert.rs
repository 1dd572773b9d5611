//! The scripted expert (privileged: it reads the level, the flow rate and the delays) and the
//! reactive baseline that only releases when it "hears full".
//!
//! Both are the same state machine — approach a stand-off point in front of the button, press
//! along the button's axis to a hold depth, hold, retract to the stand-off point, return to the
//! start — and differ only in [`ReleaseRule`]:
//!
//! * [`ReleaseRule::Anticipate`]: at every control period while holding, roll a clone of the
//!   physics forward "hold one more period, then retract" until the water stops; if that would end
//!   above `target_level`, retract now. The water then stops within one period's rise below the
//!   target, whatever the release delay. With [`ExpertConfig::actuation_delay_s`] (an arm lag
//!   and latency known in advance) the rollout holds that much longer before it retracts.
//! * [`ReleaseRule::React`]: retract once the level is at or above `threshold` — an ideal listener
//!   with no latency that releases on hearing "full"; the release delay still lets water in.
//!
//! Motion: a proportional controller on the position with a speed cap per phase, braking so it
//! can stop within `max_accel_m_s2`, and the change of the commanded velocity per period limited
//! to `max_accel_m_s2 · period`; the orientation is held at the start orientation by a capped
//! proportional controller. Output: a base-frame twist per control period (40 Hz), and
//! [`Expert::chunk`]: the next 16 × 50 ms of the expert's own plan, the policy's output shape
//! (`[16, 6]`, tool frame by default as in the ONNX contract).

use awm_core::Twist;
use serde::{Deserialize, Serialize};

use crate::error::{WaterError, param};
use crate::math::{self, Quat, V3};
use crate::physics::{Physics, ToolCommand};

/// Steps of an action chunk (the policy's horizon `H`).
pub const CHUNK_STEPS: usize = 16;
/// Period of an action chunk's steps (the control tick), s.
pub const CHUNK_STEP_S: f64 = 0.05;
/// Kinova Gen3's hard limit on the linear twist norm, m/s.
pub const GEN3_MAX_LINEAR_M_S: f64 = 0.5;
/// Kinova Gen3's hard limit on the angular twist norm, rad/s (100 deg/s).
pub const GEN3_MAX_ANGULAR_RAD_S: f64 = 100.0 * std::f64::consts::PI / 180.0;

/// When the expert lets go of the button.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum ReleaseRule {
    /// Privileged anticipation: the water stops at most one period's rise below `target_level`.
    Anticipate {
        /// Level at which the water should stop.
        target_level: f64,
    },
    /// Reactive: retract once the level is at or above `threshold`.
    React {
        /// Level that sounds "full".
        threshold: f64,
    },
}

/// The frame of a chunk's twists.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActionFrame {
    /// The tool frame of the pose at each step (the ONNX contract's `awm.action_frame`).
    Tool,
    /// The arm's base frame.
    Base,
}

/// How [`Expert::resume`] reads a state it did not reach itself.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Resume {
    /// More water is needed while the level the water would stop at (backing off now) is
    /// below this: the scene's lowest successful level.
    pub top_up_below: f64,
    /// The tool point counts as on the button's axis within this distance of it, m.
    pub on_axis_m: f64,
}

impl Resume {
    /// For `scene`: its success band's lower end, and the button's radius less 3 mm.
    pub fn for_scene(scene: &crate::config::SceneConfig) -> Self {
        Resume {
            top_up_below: scene.success_level.min,
            on_axis_m: (scene.dispenser.button_radius_m - 0.003).max(0.0),
        }
    }
}

/// The expert's gains and limits.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpertConfig {
    /// Control period, s; must divide [`CHUNK_STEP_S`] (default 0.025: 40 Hz).
    pub control_period_s: f64,
    /// Speed cap approaching the stand-off point and returning, m/s.
    pub approach_speed_m_s: f64,
    /// Speed cap pressing, m/s.
    pub press_speed_m_s: f64,
    /// Speed cap retracting, m/s.
    pub retract_speed_m_s: f64,
    /// Acceleration limit, m/s² (retracting: `retract_accel_m_s2`).
    pub max_accel_m_s2: f64,
    /// Acceleration limit retracting, m/s²: letting go of the button is the one motion whose
    /// timing decides the task (the water runs until the button is out), so it goes as fast as
    /// the streamer allows (its default limit is 1 m/s² per axis) and brakes only for the
    /// stand-off point.
    #[serde(default = "default_retract_accel")]
    pub retract_accel_m_s2: f64,
    /// Proportional gain on the position error, 1/s.
    pub position_gain_per_s: f64,
    /// Proportional gain on the orientation error, 1/s.
    pub orientation_gain_per_s: f64,
    /// Angular speed cap, rad/s.
    pub max_angular_rad_s: f64,
    /// Distance of the stand-off point in front of the button's face, m.
    pub standoff_m: f64,
    /// Depth past the button's face the press goes to, m: the button's full travel, where the
    /// dispenser's face stops the tool.
    pub hold_depth_m: f64,
    /// While holding, the target lies this far beyond `hold_depth_m`, m: the expert keeps
    /// pushing the button against its stop (at `position_gain_per_s` × this, 8 mm/s) like a
    /// finger does, so a small error in the commanded velocity cannot let it slip out.
    pub hold_push_m: f64,
    /// When to let go.
    pub release: ReleaseRule,
    /// A known delay between the expert's decision and the retract acting on the tool, s (the
    /// arm's dead time and twist response, the inference latency): [`ReleaseRule::Anticipate`]
    /// then rolls out "hold one more period, then this delay (rounded to control periods), then
    /// retract", i.e. it lets go when the water would stop above the target if the retract
    /// started that much later than the decision. 0 (the default, left out of the JSON): the
    /// retract acts at once, the expert as it was. [`ReleaseRule::React`] ignores it.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub actuation_delay_s: f64,
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

impl Default for ExpertConfig {
    fn default() -> Self {
        ExpertConfig {
            control_period_s: 0.025,
            approach_speed_m_s: 0.2,
            press_speed_m_s: 0.05,
            retract_speed_m_s: 0.20,
            max_accel_m_s2: 0.5,
            retract_accel_m_s2: default_retract_accel(),
            position_gain_per_s: 4.0,
            orientation_gain_per_s: 2.0,
            max_angular_rad_s: 0.5,
            standoff_m: 0.02,
            hold_depth_m: 0.012,
            hold_push_m: 0.002,
            release: ReleaseRule::Anticipate { target_level: 0.95 },
            actuation_delay_s: 0.0,
        }
    }
}

fn default_retract_accel() -> f64 {
    1.0
}

impl ExpertConfig {
    /// The reactive baseline: the same motion, releasing at `threshold`.
    pub fn reactive(threshold: f64) -> Self {
        ExpertConfig {
            release: ReleaseRule::React { threshold },
            ..ExpertConfig::default()
        }
    }

    /// [`ExpertConfig::actuation_delay_s`] in whole control periods (rounded to the nearest).
    pub fn actuation_delay_periods(&self) -> u32 {
        (self.actuation_delay_s / self.control_period_s).round() as u32
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<(), WaterError> {
        let pos = |field: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(param(
                    format!("expert.{field}"),
                    format!("{v} must be finite and > 0"),
                ))
            }
        };
        pos("control_period_s", self.control_period_s)?;
        let ratio = CHUNK_STEP_S / self.control_period_s;
        if (ratio - ratio.round()).abs() > 1e-9 || ratio.round() < 1.0 {
            return Err(param(
                "expert.control_period_s",
                format!(
                    "{} must divide the chunk step {CHUNK_STEP_S} s",
                    self.control_period_s
                ),
            ));
        }
        pos("approach_speed_m_s", self.approach_speed_m_s)?;
        pos("press_speed_m_s", self.press_speed_m_s)?;
        pos("retract_speed_m_s", self.retract_speed_m_s)?;
        for (f, v) in [
            ("approach_speed_m_s", self.approach_speed_m_s),
            ("press_speed_m_s", self.press_speed_m_s),
            ("retract_speed_m_s", self.retract_speed_m_s),
        ] {
            if v > GEN3_MAX_LINEAR_M_S {
                return Err(param(
                    format!("expert.{f}"),
                    format!("{v} exceeds the Gen3 twist limit {GEN3_MAX_LINEAR_M_S} m/s"),
                ));
            }
        }
        pos("max_accel_m_s2", self.max_accel_m_s2)?;
        pos("retract_accel_m_s2", self.retract_accel_m_s2)?;
        pos("position_gain_per_s", self.position_gain_per_s)?;
        pos("orientation_gain_per_s", self.orientation_gain_per_s)?;
        pos("max_angular_rad_s", self.max_angular_rad_s)?;
        if self.max_angular_rad_s > GEN3_MAX_ANGULAR_RAD_S {
            return Err(param(
                "expert.max_angular_rad_s",
                format!("exceeds the Gen3 limit {GEN3_MAX_ANGULAR_RAD_S} rad/s"),
            ));
        }
        pos("standoff_m", self.standoff_m)?;
        pos("hold_depth_m", self.hold_depth_m)?;
        if !(self.hold_push_m.is_finite() && (0.0..=0.02).contains(&self.hold_push_m)) {
            return Err(param(
                "hold_push_m",
                format!("{} must be in [0, 0.02] m", self.hold_push_m),
            ));
        }
        if !(self.actuation_delay_s.is_finite() && (0.0..=1.0).contains(&self.actuation_delay_s)) {
            return Err(param(
                "expert.actuation_delay_s",
                format!("{} must be in [0, 1] s", self.actuation_delay_s),
            ));
        }
        match self.release {
            ReleaseRule::Anticipate { target_level: l } | ReleaseRule::React { threshold: l } => {
                if !(l.is_finite() && l > 0.0 && l <= 1.0) {
                    return Err(param(
                        "expert.release",
                        format!("level {l} must be in (0, 1]"),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Where the expert is in its script.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Moving to the stand-off point in front of the button.
    Approach,
    /// Pushing along the button's axis to the hold depth.
    Press,
    /// Holding the button while the bottle fills.
    Hold,
    /// Backing off to the stand-off point.
    Retract,
    /// Going back to the start position.
    Return,
    /// At rest at the start position.
    Done,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Mode {
    /// Apply the release rule.
    Decide,
    /// Rollout: hold this many more periods, then retract (no nested prediction).
    Scripted { hold_left: u32 },
}

/// The scripted expert (or, with [`ReleaseRule::React`], the reactive baseline).
#[derive(Debug, Clone)]
pub struct Expert {
    cfg: ExpertConfig,
    phase: Phase,
    last: Twist,
    home: V3,
    orientation: Quat,
    mode: Mode,
    cycles: u64,
}

impl Expert {
    /// An expert for the episode in `physics`, starting now; the start pose is its home and the
    /// start orientation is held throughout.
    pub fn new(cfg: ExpertConfig, physics: &Physics) -> Result<Self, WaterError> {
        cfg.validate()?;
        let pose = physics.tool_pose();
        Ok(Expert {
            cfg,
            phase: Phase::Approach,
            last: Twist::ZERO,
            home: pose.position,
            orientation: pose.orientation,
            mode: Mode::Decide,
            cycles: 0,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &ExpertConfig {
        &self.cfg
    }

    /// The current phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The last twist [`Expert::act`] returned.
    pub fn last_twist(&self) -> Twist {
        self.last
    }

    /// The twist for the next control period (base frame). Call once per period, then step the
    /// scene by `control_period_s` with it.
    pub fn act(&mut self, physics: &Physics) -> Twist {
        self.cycles += 1;
        let (button, axis) = physics.button_frame();
        let standoff = math::sub(button, math::scale(axis, self.cfg.standoff_m));
        let hold = math::add(button, math::scale(axis, self.cfg.hold_depth_m));
        let push = math::add(hold, math::scale(axis, self.cfg.hold_push_m));
        let p = physics.tool_pose().position;
        let speed = math::norm(self.last.linear);
        // Phase transitions, on the state at the start of the period.
        loop {
            let phase = self.phase;
            let next = match phase {
                Phase::Approach if math::norm(math::sub(standoff, p)) < 0.002 && speed < 0.01 => {
                    Phase::Press
                }
                Phase::Press
                    if physics.button_pressed()
                        && physics.button_depth_m() >= self.cfg.hold_depth_m - 0.0015 =>
                {
                    Phase::Hold
                }
                Phase::Hold if self.should_release(physics) => Phase::Retract,
                Phase::Retract if math::norm(math::sub(standoff, p)) < 0.003 => Phase::Return,
                Phase::Return if math::norm(math::sub(self.home, p)) < 0.003 && speed < 0.01 => {
                    Phase::Done
                }
                _ => break,
            };
            self.phase = next;
        }
        let (target, vmax) = match self.phase {
            Phase::Approach => (standoff, self.cfg.approach_speed_m_s),
            Phase::Press => (hold, self.cfg.press_speed_m_s),
            Phase::Hold => (push, self.cfg.press_speed_m_s),
            Phase::Retract => (standoff, self.cfg.retract_speed_m_s),
            Phase::Return | Phase::Done => (self.home, self.cfg.approach_speed_m_s),
        };
        let linear = match self.phase {
            Phase::Done => self.limit_change(self.last.linear, [0.0; 3], self.cfg.max_accel_m_s2),
            Phase::Retract => self.retract_to(p, target, vmax),
            _ => self.goto(p, target, vmax),
        };
        let angular = self.hold_orientation(physics.tool_pose().orientation);
        self.last = Twist { linear, angular };
        self.last
    }

    /// Whether the release rule says to let go now (in [`Phase::Hold`], following the rule;
    /// whatever [`Expert::delay_release`] did). `self` is untouched.
    pub fn release_due(&self, physics: &Physics) -> bool {
        self.phase == Phase::Hold && self.deciding().should_release(physics)
    }

    /// A demonstration perturbation: while in [`Phase::Hold`], hold for `periods` more control
    /// periods whatever the release rule says, then retract. Outside the hold it does nothing.
    pub fn delay_release(&mut self, periods: u32) {
        if self.phase == Phase::Hold {
            self.mode = Mode::Scripted { hold_left: periods };
        }
    }

    /// A copy that follows the release rule from now on (undoes [`Expert::delay_release`]): what
    /// the expert would do in this state. Its [`Expert::chunk`] is the label of a perturbed
    /// demonstration.
    pub fn deciding(&self) -> Expert {
        let mut e = self.clone();
        e.mode = Mode::Decide;
        e
    }

    /// The expert taking over in a state it did not reach itself (DAgger relabelling: the
    /// states a policy visits, labelled with what the expert would do from there). `self` gives
    /// the home pose and orientation (an expert made at the episode's start); `in_force` is the
    /// twist the arm is executing now (base frame), from which the expert's velocity ramps.
    ///
    /// The phase is read from the state, and the release rule applies from now on:
    /// * the button is engaged → [`Phase::Hold`] (so the rule may say "retract" at once),
    ///   except while the tool already moves away from it and backing off would leave the
    ///   bottle at `resume.top_up_below` or more: [`Phase::Retract`];
    /// * not engaged, and the water would stop below `resume.top_up_below` if the tool backed
    ///   off now → more water is needed: [`Phase::Press`] when the tool point is on the button's
    ///   axis (within `resume.on_axis_m`) and no farther in front of it than the stand-off
    ///   point, else [`Phase::Approach`];
    /// * otherwise the bottle is done: [`Phase::Retract`] in that zone in front of the button,
    ///   else [`Phase::Return`] (then [`Phase::Done`] at home).
    pub fn resume(&self, physics: &Physics, in_force: Twist, resume: Resume) -> Expert {
        let mut e = self.clone();
        e.mode = Mode::Decide;
        e.last = in_force;
        let near = physics.button_depth_m() > -(self.cfg.standoff_m + 0.003)
            && physics.button_offset_m() <= resume.on_axis_m;
        let (_, axis) = physics.button_frame();
        let backing_away = math::dot(in_force.linear, axis) < 0.0;
        let done_if_backing_off = || {
            let mut b = e.clone();
            b.phase = Phase::Retract;
            b.final_level_if_released_after(physics, 0) >= resume.top_up_below
        };
        e.phase = if physics.button_pressed() {
            if backing_away && done_if_backing_off() {
                Phase::Retract
            } else {
                Phase::Hold
            }
        } else if !done_if_backing_off() {
            if near { Phase::Press } else { Phase::Approach }
        } else if near {
            Phase::Retract
        } else {
            Phase::Return
        };
        e
    }

    fn should_release(&mut self, physics: &Physics) -> bool {
        match self.mode {
            Mode::Scripted { hold_left } => {
                if hold_left == 0 {
                    true
                } else {
                    self.mode = Mode::Scripted {
                        hold_left: hold_left - 1,
                    };
                    false
                }
            }
            Mode::Decide => match self.cfg.release {
                ReleaseRule::React { threshold } => physics.level() >= threshold,
                ReleaseRule::Anticipate { target_level } => {
                    // The retract decided now acts `actuation_delay_s` later: roll out holding
                    // that much longer (0: "one more period, then retract").
                    let hold = 1 + self.cfg.actuation_delay_periods();
                    self.final_level_if_released_after(physics, hold) > target_level
                }
            },
        }
    }

    /// The level at which the water would stop if the expert held for `hold` more periods and
    /// then retracted (over 1 when it would overflow: level + spilled fraction).
    pub fn final_level_if_released_after(&self, physics: &Physics, hold: u32) -> f64 {
        let mut p = physics.clone();
        let mut e = self.clone();
        e.mode = Mode::Scripted { hold_left: hold };
        let dt = self.cfg.control_period_s;
        let max_cycles = (10.0 / dt) as usize;
        for _ in 0..max_cycles {
            let tw = e.act(&p);
            if p.step(dt, ToolCommand::Twist(tw)).is_err() {
                break;
            }
            if matches!(e.phase, Phase::Retract | Phase::Return | Phase::Done) && p.settled() {
                break;
            }
        }
        p.level() + p.spilled_l() / p.params().volume_l()
    }

    fn limit_change(&self, from: V3, to: V3, accel: f64) -> V3 {
        let dv = math::clamp_norm(math::sub(to, from), accel * self.cfg.control_period_s);
        math::add(from, dv)
    }

    fn goto(&self, p: V3, target: V3, vmax: f64) -> V3 {
        let gain = self.cfg.position_gain_per_s;
        self.move_to(p, target, vmax, self.cfg.max_accel_m_s2, Some(gain))
    }

    /// Backing off: at `retract_accel_m_s2` up to `vmax`, braking for `target` (no
    /// proportional slow-down: the button must come out fast).
    fn retract_to(&self, p: V3, target: V3, vmax: f64) -> V3 {
        self.move_to(p, target, vmax, self.cfg.retract_accel_m_s2, None)
    }

    /// Towards `target` at up to `vmax`, slowing proportionally to the distance (`gain`, 1/s)
    /// and braking so it can stop within `accel`; the change per period limited to `accel`.
    fn move_to(&self, p: V3, target: V3, vmax: f64, accel: f64, gain: Option<f64>) -> V3 {
        let err = math::sub(target, p);
        let d = math::norm(err);
        let mut speed = vmax;
        if let Some(g) = gain {
            speed = speed.min(g * d);
        }
        let speed = speed.min((2.0 * 0.8 * accel * d).sqrt());
        let want = if d > 1e-12 {
            math::scale(err, speed / d)
        } else {
            [0.0; 3]
        };
        self.limit_change(self.last.linear, want, accel)
    }

    fn hold_orientation(&self, q: Quat) -> V3 {
        let err = math::rotvec_from_quat(math::qmul(self.orientation, math::qconj(q)));
        let want = math::clamp_norm(
            math::scale(err, self.cfg.orientation_gain_per_s),
            self.cfg.max_angular_rad_s,
        );
        let dw = math::clamp_norm(
            math::sub(want, self.last.angular),
            4.0 * self.cfg.control_period_s,
        );
        math::add(self.last.angular, dw)
    }

    /// The next [`CHUNK_STEPS`] × 50 ms of the expert's plan from now, as the policy would output
    /// it: step `k` is the mean twist over `[now + 50k ms, now + 50(k+1) ms)` (the mean of the
    /// control periods in it), `[vx, vy, vz, wx, wy, wz]` in m/s and rad/s, in `frame` (tool:
    /// rotated by the pose at each period). Rolls clones forward; `self` and `physics` are
    /// untouched. Step 0 equals what [`Expert::act`] then produces for the next 50 ms.
    pub fn chunk(&self, physics: &Physics, frame: ActionFrame) -> [[f32; 6]; CHUNK_STEPS] {
        self.chunk_by(physics, frame, |_, _| {})
    }

    /// [`Expert::chunk`] of an expert that is backing off and will be taken over by
    /// [`Expert::resume`] once it reaches the stand-off point ([`Phase::Return`]): the plan of
    /// a demonstration's early release and top-up.
    pub fn chunk_resuming(
        &self,
        physics: &Physics,
        frame: ActionFrame,
        resume: Resume,
    ) -> [[f32; 6]; CHUNK_STEPS] {
        let mut resumed = false;
        self.chunk_by(physics, frame, |e, p| {
            if !resumed && e.phase == Phase::Return {
                *e = e.resume(p, e.last, resume);
                resumed = true;
            }
        })
    }

    /// The chunk, with `before_act` called on the rolled-out expert before each period.
    fn chunk_by(
        &self,
        physics: &Physics,
        frame: ActionFrame,
        mut before_act: impl FnMut(&mut Expert, &Physics),
    ) -> [[f32; 6]; CHUNK_STEPS] {
        let mut p = physics.clone();
        let mut e = self.clone();
        let dt = self.cfg.control_period_s;
        let per = (CHUNK_STEP_S / dt).round() as usize;
        let mut out = [[0.0f32; 6]; CHUNK_STEPS];
        for step in &mut out {
            let mut sum = [0.0f64; 6];
            for _ in 0..per {
                before_act(&mut e, &p);
                let tw = e.act(&p);
                let expressed = match frame {
                    ActionFrame::Base => tw,
                    ActionFrame::Tool => tw.rotated_inv(p.tool_pose().orientation),
                };
                for (s, v) in sum.iter_mut().zip(expressed.to_array()) {
                    *s += v;
                }
                // A twist the expert made is always finite and within limits.
                let _ = p.step(dt, ToolCommand::Twist(tw));
            }
            for (o, s) in step.iter_mut().zip(sum) {
                *o = (s / per as f64) as f32;
            }
        }
        out
    }
}
