//! Scene variants: bottle shapes (the volume ↔ height relation and the air column's resonance)
//! and flow laws that change within an episode. The default scene (a cylinder, a constant flow)
//! never enters this module's arithmetic: its code paths in the physics and the audio are the
//! original ones, bit for bit.
//!
//! Bottle profiles are made of up to three straight sections stacked from the base, each a
//! frustum (a cylinder when both radii are equal). The level is a fraction of the **volume**;
//! the water's height follows from the volume through the cross-section `A(h) = π r(h)²`.

use serde::{Deserialize, Serialize};

use crate::config::{AudioConfig, EpisodeParams, Range};
use crate::error::{WaterError, param};

use std::f64::consts::{FRAC_PI_2, PI, TAU};

/// The inner end correction of a neck opening into a cavity, × the neck radius. With the outer
/// (open mouth) correction of `AudioConfig::end_correction` (0.6) the neck's effective length is
/// `L + 1.5 r` (the usual flanged-inside + unflanged-outside sum).
pub const INNER_END_CORRECTION: f64 = 0.9;

/// The inner end correction fades in while the cavity under the neck grows from 0 to the volume
/// of a slug of the neck `BLEND_NECK_RADII` radii long (smoothstep), so the pitch is continuous
/// when the surface passes into the neck.
pub const BLEND_NECK_RADII: f64 = 1.0;

/// The kinds of bottle a config may draw from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ShapeKind {
    /// An upright cylinder (the original scene).
    Cylinder,
    /// A body cylinder, a conical shoulder, a narrow cylindrical neck.
    Shouldered,
    /// A conical body narrowing to a cylindrical neck.
    Flask,
}

/// One episode's bottle shape; the body radius and the height are `EpisodeParams`'
/// `bottle_radius_m` and `bottle_height_m`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum BottleShape {
    /// Radius `r` from the base to the mouth.
    #[default]
    Cylinder,
    /// Radius `r` up to `shoulder_start · H`, a cone to `neck_radius_ratio · r` at
    /// `neck_start · H`, the neck up to `H`.
    Shouldered {
        /// Where the body cylinder ends, fraction of the height.
        shoulder_start: f64,
        /// Where the neck begins, fraction of the height.
        neck_start: f64,
        /// Neck radius / body radius.
        neck_radius_ratio: f64,
    },
    /// A cone from radius `r` at the base to `neck_radius_ratio · r` at `neck_start · H`, the
    /// neck up to `H`.
    Flask {
        /// Where the neck begins, fraction of the height.
        neck_start: f64,
        /// Neck radius / base radius.
        neck_radius_ratio: f64,
    },
}

impl BottleShape {
    /// The plain cylinder (serde skips it, so the default scene's JSON is unchanged).
    pub fn is_cylinder(&self) -> bool {
        matches!(self, BottleShape::Cylinder)
    }

    /// Its kind.
    pub fn kind(&self) -> ShapeKind {
        match self {
            BottleShape::Cylinder => ShapeKind::Cylinder,
            BottleShape::Shouldered { .. } => ShapeKind::Shouldered,
            BottleShape::Flask { .. } => ShapeKind::Flask,
        }
    }

    /// The profile of a bottle of this shape, `height` tall with body radius `radius`.
    pub fn profile(&self, height: f64, radius: f64) -> Profile {
        match *self {
            BottleShape::Cylinder => Profile {
                points: 2,
                z: [0.0, height, height, height],
                r: [radius, radius, radius, radius],
            },
            BottleShape::Shouldered {
                shoulder_start,
                neck_start,
                neck_radius_ratio,
            } => {
                let rn = radius * neck_radius_ratio;
                Profile {
                    points: 4,
                    z: [0.0, shoulder_start * height, neck_start * height, height],
                    r: [radius, radius, rn, rn],
                }
            }
            BottleShape::Flask {
                neck_start,
                neck_radius_ratio,
            } => {
                let rn = radius * neck_radius_ratio;
                Profile {
                    points: 3,
                    z: [0.0, neck_start * height, height, height],
                    r: [radius, rn, rn, rn],
                }
            }
        }
    }
}

/// A bottle's inner profile: `points` (2–4) heights `z` from the base with radii `r`, joined by
/// straight sections (frustums). Cheap to copy; nothing allocates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Profile {
    points: usize,
    z: [f64; 4],
    r: [f64; 4],
}

/// Volume of the part of a frustum from its bottom (radius `r0`, widening by `s` per metre) up
/// to `y`, m³.
fn frustum_volume(r0: f64, s: f64, y: f64) -> f64 {
    PI * y * (r0 * r0 + r0 * s * y + s * s * y * y / 3.0)
}

impl Profile {
    /// The profile's points `(z, r)` from the base up.
    pub fn points(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        (0..self.points).map(|i| (self.z[i], self.r[i]))
    }

    /// Total height, m.
    pub fn height(&self) -> f64 {
        self.z[self.points - 1]
    }

    fn section(&self, i: usize) -> (f64, f64, f64) {
        let len = self.z[i + 1] - self.z[i];
        let s = if len > 0.0 {
            (self.r[i + 1] - self.r[i]) / len
        } else {
            0.0
        };
        (self.r[i], s, len)
    }

    /// Volume below height `h` (clamped to the bottle), m³.
    pub fn volume_below(&self, h: f64) -> f64 {
        let mut v = 0.0;
        for i in 0..self.points - 1 {
            let (r0, s, len) = self.section(i);
            let y = (h - self.z[i]).clamp(0.0, len);
            v += frustum_volume(r0, s, y);
            if h <= self.z[i + 1] {
                break;
            }
        }
        v
    }

    /// The whole volume, m³.
    pub fn volume_m3(&self) -> f64 {
        self.volume_below(self.height())
    }

    /// The height of the water surface when the bottle holds `v` m³ (clamped to `[0, H]`): the
    /// inverse of [`Profile::volume_below`], closed form per section.
    pub fn height_of_volume(&self, v: f64) -> f64 {
        let mut left = v.max(0.0);
        for i in 0..self.points - 1 {
            let (r0, s, len) = self.section(i);
            let full = frustum_volume(r0, s, len);
            if left >= full && i + 2 < self.points {
                left -= full;
                continue;
            }
            let y = if s.abs() * len < 1e-9 * r0 {
                left / (PI * r0 * r0)
            } else {
                // (r0 + s y)³ = r0³ + 3 s V / π.
                let c = (r0 * r0 * r0 + 3.0 * s * left / PI).max(0.0).cbrt();
                (c - r0) / s
            };
            return self.z[i] + y.clamp(0.0, len);
        }
        self.height()
    }

    /// The height of the surface at `level` (fraction of the volume).
    pub fn height_at_level(&self, level: f64) -> f64 {
        self.height_of_volume(level.clamp(0.0, 1.0) * self.volume_m3())
    }

    /// The neck: `(z where it begins, its radius)` when the top section is a cylinder narrower
    /// than the section below it.
    pub fn neck(&self) -> Option<(f64, f64)> {
        let top = self.points - 1;
        (self.points >= 3 && self.r[top] == self.r[top - 1] && self.r[top - 1] < self.r[top - 2])
            .then_some((self.z[top - 1], self.r[top]))
    }
}

/// Solves `x tan x = alpha` for `x` in `(0, π/2)` (as `x sin x − α cos x = 0`, no pole),
/// safeguarded Newton from `guess`. `alpha = ∞` (no cavity) gives π/2.
pub(crate) fn neck_mode(alpha: f64, guess: f64) -> f64 {
    if !alpha.is_finite() {
        return FRAC_PI_2;
    }
    if alpha <= 0.0 {
        return 0.0;
    }
    let (mut lo, mut hi) = (0.0, FRAC_PI_2);
    let mut x = if guess > 0.0 && guess < FRAC_PI_2 {
        guess
    } else {
        // x² ≈ α for a small α, → π/2 for a large one.
        (alpha.sqrt())
            .min(FRAC_PI_2 * alpha / (1.0 + alpha))
            .clamp(1e-9, FRAC_PI_2 - 1e-9)
    };
    for _ in 0..60 {
        let (s, c) = x.sin_cos();
        let g = x * s - alpha * c;
        if g > 0.0 {
            hi = x;
        } else {
            lo = x;
        }
        let dg = s + x * c + alpha * s;
        let mut next = x - g / dg;
        if !(next > lo && next < hi) {
            next = 0.5 * (lo + hi);
        }
        if (next - x).abs() <= 1e-14 * FRAC_PI_2 {
            return next;
        }
        x = next;
    }
    x
}

/// The air column's fundamental above the water at height `h` in a bottle with a neck, Hz, and
/// the solved `k·L_eff` (a warm start for the next call).
///
/// * Surface in the neck: a quarter-wave tube, `f = c / (4 (H − h + e·r_n))` (as the cylinder).
/// * Surface below the neck: the cavity `V` under the neck and the neck as a tube of effective
///   length `L_eff = L + e·r_n + 0.9·r_n·w`, open at the top and closed by the cavity's
///   compliance: `k L_eff · tan(k L_eff) = A_n L_eff / V`, `f = c k / 2π`. For a large cavity this
///   is Helmholtz, `f = c/(2π) · sqrt(A_n / (V L_eff))`; as the cavity vanishes it becomes the
///   neck's quarter wave. `w` fades the inner end correction in (smoothstep over a cavity of
///   `A_n · r_n`), so the pitch is continuous where the surface enters the neck.
pub(crate) fn necked_resonance(
    profile: &Profile,
    neck: (f64, f64),
    c: f64,
    end_correction: f64,
    h: f64,
    guess: f64,
) -> (f64, f64) {
    let (zn, rn) = neck;
    let top = profile.height();
    if h >= zn {
        let air = (top - h) + end_correction * rn;
        return (c / (4.0 * air.max(1e-4)), FRAC_PI_2);
    }
    let area = PI * rn * rn;
    let cavity = profile.volume_below(zn) - profile.volume_below(h);
    let t = (cavity / (area * BLEND_NECK_RADII * rn)).clamp(0.0, 1.0);
    let w = t * t * (3.0 - 2.0 * t);
    let l_eff = (top - zn) + end_correction * rn + INNER_END_CORRECTION * rn * w;
    let alpha = if cavity > 0.0 {
        area * l_eff / cavity
    } else {
        f64::INFINITY
    };
    let x = neck_mode(alpha, guess);
    (c * x / (TAU * l_eff), x)
}

/// The fundamental of the air column of a bottle of `params`' shape at `level`, Hz (cylinder:
/// `c / (4 (H (1 − level) + e r))`).
pub(crate) fn shaped_resonance_hz(audio: &AudioConfig, params: &EpisodeParams, level: f64) -> f64 {
    let profile = params
        .shape
        .profile(params.bottle_height_m, params.bottle_radius_m);
    let h = profile.height_at_level(level);
    match profile.neck() {
        Some(neck) => {
            necked_resonance(
                &profile,
                neck,
                audio.speed_of_sound_m_s,
                audio.end_correction,
                h,
                0.0,
            )
            .0
        }
        None => {
            let air = (profile.height() - h) + audio.end_correction * params.bottle_radius_m;
            audio.speed_of_sound_m_s / (4.0 * air.max(1e-4))
        }
    }
}

/// The kinds of flow a config may draw from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FlowKind {
    /// The flow rate is constant while the valve is open (the original scene).
    Constant,
    /// The dispenser's tank drains: `q = q0 · sqrt(head / head0)`.
    Head,
    /// A pulsing pump: `q = q0 · (1 + a sin(2π f t + φ))`.
    Pulsing,
    /// A second tap opens: the flow is multiplied by a factor from a time after the valve first
    /// opens.
    Step,
}

/// One episode's flow law; `q0` is `EpisodeParams::flow_rate_l_per_s`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum FlowLaw {
    /// `q = q0`.
    #[default]
    Constant,
    /// `q = q0 · sqrt(head / head0)` with `head / head0 = 1 − head_drop · D / V`, `D` the volume
    /// dispensed since the start (spill included: the tank does not know), `V` the bottle's.
    Head {
        /// The fraction of the head lost per bottle volume dispensed.
        head_drop: f64,
    },
    /// `q = q0 · (1 + depth · sin(2π freq_hz · t + phase_rad))`, `t` the scene time (the pump
    /// runs whether the valve is open or not).
    Pulsing {
        /// Relative depth `a` (< 1).
        depth: f64,
        /// Pulse frequency, Hz.
        freq_hz: f64,
        /// Phase at t = 0, rad.
        phase_rad: f64,
    },
    /// `q = q0` until `after_s` after the first flow start, then `q0 · factor`.
    Step {
        /// Delay from the first flow start to the step, s.
        after_s: f64,
        /// Flow multiplier after the step.
        factor: f64,
    },
}

impl FlowLaw {
    /// The constant flow (serde skips it, so the default scene's JSON is unchanged).
    pub fn is_constant(&self) -> bool {
        matches!(self, FlowLaw::Constant)
    }

    /// Its kind.
    pub fn kind(&self) -> FlowKind {
        match self {
            FlowLaw::Constant => FlowKind::Constant,
            FlowLaw::Head { .. } => FlowKind::Head,
            FlowLaw::Pulsing { .. } => FlowKind::Pulsing,
            FlowLaw::Step { .. } => FlowKind::Step,
        }
    }
}

/// The bottle shapes a config draws from, and their ranges.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BottleVariants {
    /// The kinds, one drawn uniformly per episode (`["cylinder"]`: the original scene).
    pub shapes: Vec<ShapeKind>,
    /// Shouldered: where the body cylinder ends, fraction of the height.
    pub shoulder_start: Range,
    /// Shouldered: where the neck begins, fraction of the height.
    pub neck_start: Range,
    /// Flask: where the neck begins, fraction of the height.
    pub flask_neck_start: Range,
    /// Shouldered and flask: neck radius / body (base) radius.
    pub neck_radius_ratio: Range,
}

impl Default for BottleVariants {
    fn default() -> Self {
        BottleVariants {
            shapes: vec![ShapeKind::Cylinder],
            shoulder_start: Range::new(0.55, 0.70),
            neck_start: Range::new(0.80, 0.88),
            flask_neck_start: Range::new(0.72, 0.85),
            neck_radius_ratio: Range::new(0.35, 0.50),
        }
    }
}

/// The flow laws a config draws from, and their ranges.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlowVariants {
    /// The kinds, one drawn uniformly per episode (`["constant"]`: the original scene).
    pub laws: Vec<FlowKind>,
    /// Head: the fraction of the head lost per bottle volume dispensed.
    pub head_drop: Range,
    /// Pulsing: relative depth.
    pub pulse_depth: Range,
    /// Pulsing: frequency, Hz.
    pub pulse_hz: Range,
    /// Step: delay from the first flow start, s.
    pub step_after_s: Range,
    /// Step: the flow's multiplier.
    pub step_factor: Range,
}

impl Default for FlowVariants {
    fn default() -> Self {
        FlowVariants {
            laws: vec![FlowKind::Constant],
            head_drop: Range::new(0.3, 0.7),
            // A period of 0.8 – 1.7 s, comparable with the release delay plus the retract
            // (~0.55 s): the flow during the delay is not the flow heard before the release.
            pulse_depth: Range::new(0.4, 0.7),
            pulse_hz: Range::new(0.6, 1.2),
            step_after_s: Range::new(1.0, 8.0),
            step_factor: Range::new(0.4, 2.5),
        }
    }
}

/// When an episode succeeds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SuccessRule {
    /// The water stops with the level in `success_level`; stopping below it decides nothing
    /// (top-ups allowed). The original scene.
    #[default]
    Window,
    /// The water stops in `success_level` after exactly one press: a second press while the
    /// episode runs is `Failed(SecondPress)`, a stop outside the window `Failed(OutsideWindow)`.
    OnePress,
}

fn pick_kind<T: Copy>(g: &mut crate::rng::SplitMix64, kinds: &[T]) -> T {
    let i = ((g.uniform() * kinds.len() as f64) as usize).min(kinds.len() - 1);
    kinds[i]
}

impl BottleVariants {
    pub(crate) fn validate(&self) -> Result<(), WaterError> {
        if self.shapes.is_empty() {
            return Err(param("bottle.shapes", "must list at least one shape"));
        }
        self.shoulder_start
            .check("bottle.shoulder_start", 0.1, 0.95)?;
        self.neck_start.check("bottle.neck_start", 0.1, 0.97)?;
        self.flask_neck_start
            .check("bottle.flask_neck_start", 0.1, 0.97)?;
        self.neck_radius_ratio
            .check("bottle.neck_radius_ratio", 0.1, 0.9)?;
        if self.shoulder_start.max >= self.neck_start.min {
            return Err(param(
                "bottle.shoulder_start",
                format!(
                    "max {} must be below bottle.neck_start's min {}",
                    self.shoulder_start.max, self.neck_start.min
                ),
            ));
        }
        Ok(())
    }

    pub(crate) fn draw(&self, seed: u64) -> BottleShape {
        let mut g = crate::rng::SplitMix64::new(seed);
        match pick_kind(&mut g, &self.shapes) {
            ShapeKind::Cylinder => BottleShape::Cylinder,
            ShapeKind::Shouldered => {
                let shoulder_start = g.range(self.shoulder_start.min, self.shoulder_start.max);
                let neck_start = g.range(self.neck_start.min, self.neck_start.max);
                let neck_radius_ratio =
                    g.range(self.neck_radius_ratio.min, self.neck_radius_ratio.max);
                BottleShape::Shouldered {
                    shoulder_start,
                    neck_start,
                    neck_radius_ratio,
                }
            }
            ShapeKind::Flask => {
                let neck_start = g.range(self.flask_neck_start.min, self.flask_neck_start.max);
                let neck_radius_ratio =
                    g.range(self.neck_radius_ratio.min, self.neck_radius_ratio.max);
                BottleShape::Flask {
                    neck_start,
                    neck_radius_ratio,
                }
            }
        }
    }

    pub(crate) fn check(&self, shape: &BottleShape) -> Result<(), WaterError> {
        if !self.shapes.contains(&shape.kind()) {
            return Err(param(
                "params.shape",
                format!(
                    "{:?} is not in bottle.shapes {:?}",
                    shape.kind(),
                    self.shapes
                ),
            ));
        }
        let checks: Vec<(&str, f64, &Range)> = match *shape {
            BottleShape::Cylinder => vec![],
            BottleShape::Shouldered {
                shoulder_start,
                neck_start,
                neck_radius_ratio,
            } => vec![
                (
                    "params.shape.shoulder_start",
                    shoulder_start,
                    &self.shoulder_start,
                ),
                ("params.shape.neck_start", neck_start, &self.neck_start),
                (
                    "params.shape.neck_radius_ratio",
                    neck_radius_ratio,
                    &self.neck_radius_ratio,
                ),
            ],
            BottleShape::Flask {
                neck_start,
                neck_radius_ratio,
            } => vec![
                (
                    "params.shape.neck_start",
                    neck_start,
                    &self.flask_neck_start,
                ),
                (
                    "params.shape.neck_radius_ratio",
                    neck_radius_ratio,
                    &self.neck_radius_ratio,
                ),
            ],
        };
        check_all(&checks)
    }
}

fn check_all(checks: &[(&str, f64, &Range)]) -> Result<(), WaterError> {
    for &(field, v, range) in checks {
        if !(v.is_finite() && v >= range.min && v <= range.max) {
            return Err(param(
                field,
                format!("{v} is outside [{}, {}]", range.min, range.max),
            ));
        }
    }
    Ok(())
}

impl FlowVariants {
    pub(crate) fn validate(&self) -> Result<(), WaterError> {
        if self.laws.is_empty() {
            return Err(param("flow.laws", "must list at least one flow law"));
        }
        self.head_drop.check("flow.head_drop", 0.01, 0.95)?;
        self.pulse_depth.check("flow.pulse_depth", 0.0, 0.9)?;
        self.pulse_hz.check("flow.pulse_hz", 0.01, 20.0)?;
        self.step_after_s.check("flow.step_after_s", 0.0, 60.0)?;
        self.step_factor.check("flow.step_factor", 0.1, 5.0)?;
        Ok(())
    }

    pub(crate) fn draw(&self, seed: u64) -> FlowLaw {
        let mut g = crate::rng::SplitMix64::new(seed);
        match pick_kind(&mut g, &self.laws) {
            FlowKind::Constant => FlowLaw::Constant,
            FlowKind::Head => FlowLaw::Head {
                head_drop: g.range(self.head_drop.min, self.head_drop.max),
            },
            FlowKind::Pulsing => {
                let depth = g.range(self.pulse_depth.min, self.pulse_depth.max);
                let freq_hz = g.range(self.pulse_hz.min, self.pulse_hz.max);
                let phase_rad = g.range(0.0, TAU);
                FlowLaw::Pulsing {
                    depth,
                    freq_hz,
                    phase_rad,
                }
            }
            FlowKind::Step => {
                let after_s = g.range(self.step_after_s.min, self.step_after_s.max);
                let factor = g.range(self.step_factor.min, self.step_factor.max);
                FlowLaw::Step { after_s, factor }
            }
        }
    }

    pub(crate) fn check(&self, law: &FlowLaw) -> Result<(), WaterError> {
        if !self.laws.contains(&law.kind()) {
            return Err(param(
                "params.flow",
                format!("{:?} is not in flow.laws {:?}", law.kind(), self.laws),
            ));
        }
        let phase = Range::new(0.0, TAU);
        let checks: Vec<(&str, f64, &Range)> = match *law {
            FlowLaw::Constant => vec![],
            FlowLaw::Head { head_drop } => {
                vec![("params.flow.head_drop", head_drop, &self.head_drop)]
            }
            FlowLaw::Pulsing {
                depth,
                freq_hz,
                phase_rad,
            } => vec![
                ("params.flow.depth", depth, &self.pulse_depth),
                ("params.flow.freq_hz", freq_hz, &self.pulse_hz),
                ("params.flow.phase_rad", phase_rad, &phase),
            ],
            FlowLaw::Step { after_s, factor } => vec![
                ("params.flow.after_s", after_s, &self.step_after_s),
                ("params.flow.factor", factor, &self.step_factor),
            ],
        };
        check_all(&checks)
    }
}

/// The flow law on the sample clock, for the level track (see `physics::LevelTrack`).
#[derive(Debug, Clone, Copy)]
pub(crate) enum LawState {
    Head {
        beta: f64,
    },
    Pulsing {
        depth: f64,
        /// rad per sample.
        w: f64,
        phase: f64,
    },
    Step {
        after: u64,
        factor: f64,
        /// The sample of the step, once the water has first flowed.
        at: Option<u64>,
    },
}

impl LawState {
    /// `None` for the constant flow (the level track's original code path).
    pub(crate) fn new(law: &FlowLaw, sample_rate: f64) -> Option<Self> {
        match *law {
            FlowLaw::Constant => None,
            FlowLaw::Head { head_drop } => Some(LawState::Head { beta: head_drop }),
            FlowLaw::Pulsing {
                depth,
                freq_hz,
                phase_rad,
            } => Some(LawState::Pulsing {
                depth,
                w: TAU * freq_hz / sample_rate,
                phase: phase_rad,
            }),
            FlowLaw::Step { after_s, factor } => Some(LawState::Step {
                after: (after_s * sample_rate).round() as u64,
                factor,
                at: None,
            }),
        }
    }

    /// Called at every flow start at sample `n`.
    pub(crate) fn on_start(&mut self, n: u64) {
        if let LawState::Step { after, at, .. } = self {
            at.get_or_insert(n + *after);
        }
    }

    /// The dispensed fraction of the bottle's volume from the state's origin: by wall sample
    /// `n` (pulsing, step) or after `open` samples of flow (head); `k` = the nominal rise per
    /// sample.
    pub(crate) fn cumulative(&self, k: f64, n: u64, open: u64) -> f64 {
        match *self {
            LawState::Head { beta } => {
                let u = (1.0 - 0.5 * beta * k * open as f64).max(0.0);
                (1.0 - u * u) / beta
            }
            LawState::Pulsing { depth, w, phase } => {
                let t = n as f64;
                k * (t - depth / w * ((w * t + phase).cos() - phase.cos()))
            }
            LawState::Step { factor, at, .. } => {
                let t = n as f64;
                let extra = at.map_or(0.0, |a| n.saturating_sub(a) as f64);
                k * (t + (factor - 1.0) * extra)
            }
        }
    }

    /// The flow relative to `q0` at wall sample `n` after `open` samples of flow.
    pub(crate) fn relative_flow(&self, k: f64, n: u64, open: u64) -> f64 {
        match *self {
            LawState::Head { beta } => (1.0 - 0.5 * beta * k * open as f64).max(0.0),
            LawState::Pulsing { depth, w, phase } => 1.0 + depth * (w * n as f64 + phase).sin(),
            LawState::Step { factor, at, .. } => {
                if at.is_some_and(|a| n >= a) {
                    factor
                } else {
                    1.0
                }
            }
        }
    }
}
