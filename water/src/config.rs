//! The scene's configuration (fixed geometry, audio levels, camera, the ranges episodes are drawn
//! from) and the per-episode parameters drawn from it.
//!
//! All positions are in the arm's **base frame** (z up), metres; quaternions are `[x, y, z, w]`.

use serde::{Deserialize, Serialize};

use crate::error::{WaterError, param};
use crate::math::{self, Quat, V3};
use crate::rng::{SplitMix64, derive_seed};
use crate::variants::{BottleShape, BottleVariants, FlowLaw, FlowVariants, SuccessRule};

/// The audio sample rate of the scene (the front end's rate), Hz.
pub const SAMPLE_RATE: u32 = 44_100;

/// A closed interval `[min, max]` a parameter is drawn from, uniformly.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Range {
    /// Lower end.
    pub min: f64,
    /// Upper end (may equal `min`: a fixed value).
    pub max: f64,
}

impl Range {
    /// `[min, max]`.
    pub const fn new(min: f64, max: f64) -> Self {
        Self { min, max }
    }

    pub(crate) fn check(&self, field: &str, lo: f64, hi: f64) -> Result<(), WaterError> {
        if !(self.min.is_finite() && self.max.is_finite()) {
            return Err(param(field, "bounds must be finite"));
        }
        if self.min > self.max {
            return Err(param(
                field,
                format!("min {} is above max {}", self.min, self.max),
            ));
        }
        if self.min < lo || self.max > hi {
            return Err(param(
                field,
                format!("[{}, {}] must lie within [{lo}, {hi}]", self.min, self.max),
            ));
        }
        Ok(())
    }

    fn contains(&self, v: f64) -> bool {
        v >= self.min && v <= self.max
    }
}

/// The dispenser: where its button is and how it responds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DispenserConfig {
    /// Centre of the button's face at rest (not pressed), m.
    pub button_position_m: V3,
    /// Direction in which the button is pushed (unit vector after normalisation; pointing into the
    /// dispenser).
    pub button_axis: V3,
    /// Lateral tolerance: the tool point must be within this distance of the button's axis, m.
    pub button_radius_m: f64,
    /// Depth past the face (along the axis) at which the button engages, m.
    pub press_depth_m: f64,
    /// Depth below which an engaged button disengages (hysteresis; < `press_depth_m`), m.
    pub release_depth_m: f64,
    /// Mechanical travel; deeper counts as over-travel (recorded, the tool is not stopped), m.
    pub button_travel_m: f64,
    /// Centre of the bottle's base (it stands under the spout), m.
    pub bottle_base_m: V3,
}

/// The ranges the per-episode parameters are drawn from (uniformly, in the documented order).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeRanges {
    /// Inner height of the (cylindrical) bottle, m.
    pub bottle_height_m: Range,
    /// Inner radius of the bottle, m.
    pub bottle_radius_m: Range,
    /// Time the flow would take to fill the whole (empty) bottle, s; the episode's flow rate is
    /// `volume / full_fill_time`. Drawn this way, the level's rate of rise spreads evenly.
    pub full_fill_time_s: Range,
    /// Fill level at the start, fraction of the bottle's volume.
    pub start_level: Range,
    /// Delay from the button engaging to the water flowing, s.
    pub valve_delay_s: Range,
    /// Delay from the button disengaging to the water stopping, s.
    pub release_delay_s: Range,
    /// Overall audio gain, dB.
    pub audio_gain_db: Range,
    /// Each coordinate of the tool's start position is offset by a uniform value in
    /// `[-jitter, jitter]`, m.
    pub tool_start_jitter_m: f64,
}

/// The tool at the start of an episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ToolConfig {
    /// Nominal start position of the tool point (the point that presses the button), m.
    pub start_position_m: V3,
    /// Start orientation `R_base←tool`, `[x, y, z, w]`. The default points the tool's z axis along
    /// the base x axis, at the button.
    pub orientation_xyzw: Quat,
}

/// Levels and constants of the audio model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AudioConfig {
    /// Speed of sound in the bottle's air column, m/s.
    pub speed_of_sound_m_s: f64,
    /// End correction of the open mouth as a multiple of the bottle radius (0.6 for an unflanged
    /// pipe).
    pub end_correction: f64,
    /// RMS of the flow noise while the water runs (full scale = 1).
    pub flow_noise_rms: f64,
    /// Centre of the flow noise's band, Hz.
    pub flow_noise_center_hz: f64,
    /// Quality factor of the flow noise's band-pass.
    pub flow_noise_q: f64,
    /// Peak amplitude of the resonance's fundamental while the water runs.
    pub resonance_amplitude: f64,
    /// Amplitudes of the 3rd and 5th harmonics relative to the fundamental (a closed-open tube has
    /// odd harmonics only).
    pub harmonics: [f64; 2],
    /// Depth of the slow random amplitude modulation of the resonance (0 = steady).
    pub resonance_wobble: f64,
    /// Peak amplitude of the button's click.
    pub click_amplitude: f64,
    /// RMS of the background noise (always present).
    pub background_rms: f64,
    /// Time constant of the flow sound's onset, s.
    pub flow_attack_s: f64,
    /// Time constant of the flow sound's decay after the water stops, s.
    pub flow_decay_s: f64,
}

/// The fixed camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// Optical centre, m.
    pub position_m: V3,
    /// The point on the optical axis, m.
    pub look_at_m: V3,
    /// Vertical field of view, degrees.
    pub vertical_fov_deg: f64,
}

/// Everything fixed about the scene, plus the ranges episodes are drawn from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneConfig {
    /// Dispenser and button.
    pub dispenser: DispenserConfig,
    /// Per-episode parameter ranges.
    pub ranges: EpisodeRanges,
    /// Tool start.
    pub tool: ToolConfig,
    /// Audio model.
    pub audio: AudioConfig,
    /// Camera.
    pub camera: CameraConfig,
    /// An episode not decided by then fails, s.
    pub time_limit_s: f64,
    /// Success window on the level when the water stops: `[0.9, 1.0]`.
    pub success_level: Range,
    /// The bottle shapes drawn per episode (default: the cylinder only).
    #[serde(default)]
    pub bottle: BottleVariants,
    /// The flow laws drawn per episode (default: the constant flow only).
    #[serde(default)]
    pub flow: FlowVariants,
    /// `window` (default: top-ups allowed) or `one-press`.
    #[serde(default)]
    pub success_rule: SuccessRule,
}

impl Default for SceneConfig {
    fn default() -> Self {
        let h = std::f64::consts::FRAC_PI_4;
        SceneConfig {
            dispenser: DispenserConfig {
                button_position_m: [0.60, -0.08, 0.42],
                button_axis: [1.0, 0.0, 0.0],
                button_radius_m: 0.015,
                press_depth_m: 0.005,
                release_depth_m: 0.003,
                button_travel_m: 0.012,
                bottle_base_m: [0.56, 0.06, 0.05],
            },
            ranges: EpisodeRanges {
                bottle_height_m: Range::new(0.16, 0.24),
                bottle_radius_m: Range::new(0.028, 0.036),
                full_fill_time_s: Range::new(2.5, 10.0),
                start_level: Range::new(0.0, 0.3),
                valve_delay_s: Range::new(0.10, 0.30),
                release_delay_s: Range::new(0.35, 0.45),
                audio_gain_db: Range::new(-3.0, 3.0),
                // Within the button's 15 mm radius on every start (≤ 8·√2 ≈ 11.3 mm off its
                // axis): reaching is an approach along the tool axis, and the task's difficulty
                // is where the paper puts it, in the release timing.
                tool_start_jitter_m: 0.008,
            },
            tool: ToolConfig {
                start_position_m: [0.45, -0.08, 0.42],
                orientation_xyzw: [0.0, h.sin(), 0.0, h.cos()],
            },
            audio: AudioConfig {
                speed_of_sound_m_s: 343.0,
                end_correction: 0.6,
                flow_noise_rms: 0.05,
                flow_noise_center_hz: 1200.0,
                flow_noise_q: 0.6,
                resonance_amplitude: 0.15,
                harmonics: [0.35, 0.12],
                resonance_wobble: 0.25,
                click_amplitude: 0.5,
                background_rms: 0.003,
                flow_attack_s: 0.03,
                flow_decay_s: 0.05,
            },
            camera: CameraConfig {
                position_m: [0.30, -0.55, 0.62],
                look_at_m: [0.58, -0.02, 0.28],
                vertical_fov_deg: 50.0,
            },
            time_limit_s: 30.0,
            success_level: Range::new(0.9, 1.0),
            bottle: BottleVariants::default(),
            flow: FlowVariants::default(),
            success_rule: SuccessRule::Window,
        }
    }
}

fn finite3(field: &str, v: &V3) -> Result<(), WaterError> {
    if math::finite(v) {
        Ok(())
    } else {
        Err(param(field, format!("{v:?} must be finite")))
    }
}

fn positive(field: &str, v: f64) -> Result<(), WaterError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(param(field, format!("{v} must be finite and > 0")))
    }
}

fn non_negative(field: &str, v: f64) -> Result<(), WaterError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(param(field, format!("{v} must be finite and >= 0")))
    }
}

impl SceneConfig {
    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), WaterError> {
        let d = &self.dispenser;
        finite3("dispenser.button_position_m", &d.button_position_m)?;
        finite3("dispenser.button_axis", &d.button_axis)?;
        if math::norm(d.button_axis) < 1e-6 {
            return Err(param("dispenser.button_axis", "must not be zero"));
        }
        positive("dispenser.button_radius_m", d.button_radius_m)?;
        positive("dispenser.press_depth_m", d.press_depth_m)?;
        non_negative("dispenser.release_depth_m", d.release_depth_m)?;
        positive("dispenser.button_travel_m", d.button_travel_m)?;
        if d.release_depth_m >= d.press_depth_m {
            return Err(param(
                "dispenser.release_depth_m",
                format!(
                    "{} must be below press_depth_m {}",
                    d.release_depth_m, d.press_depth_m
                ),
            ));
        }
        if d.press_depth_m >= d.button_travel_m {
            return Err(param(
                "dispenser.press_depth_m",
                format!(
                    "{} must be below button_travel_m {}",
                    d.press_depth_m, d.button_travel_m
                ),
            ));
        }
        finite3("dispenser.bottle_base_m", &d.bottle_base_m)?;

        let r = &self.ranges;
        r.bottle_height_m
            .check("ranges.bottle_height_m", 0.02, 2.0)?;
        r.bottle_radius_m
            .check("ranges.bottle_radius_m", 0.005, 0.5)?;
        r.full_fill_time_s
            .check("ranges.full_fill_time_s", 0.1, 3600.0)?;
        r.start_level.check("ranges.start_level", 0.0, 0.99)?;
        r.valve_delay_s.check("ranges.valve_delay_s", 0.0, 10.0)?;
        r.release_delay_s
            .check("ranges.release_delay_s", 0.0, 10.0)?;
        r.audio_gain_db.check("ranges.audio_gain_db", -40.0, 20.0)?;
        non_negative("ranges.tool_start_jitter_m", r.tool_start_jitter_m)?;
        if r.tool_start_jitter_m > 0.5 {
            return Err(param("ranges.tool_start_jitter_m", "must be <= 0.5 m"));
        }

        finite3("tool.start_position_m", &self.tool.start_position_m)?;
        check_quat("tool.orientation_xyzw", &self.tool.orientation_xyzw)?;

        let a = &self.audio;
        positive("audio.speed_of_sound_m_s", a.speed_of_sound_m_s)?;
        non_negative("audio.end_correction", a.end_correction)?;
        non_negative("audio.flow_noise_rms", a.flow_noise_rms)?;
        positive("audio.flow_noise_center_hz", a.flow_noise_center_hz)?;
        if a.flow_noise_center_hz >= 0.45 * SAMPLE_RATE as f64 {
            return Err(param(
                "audio.flow_noise_center_hz",
                "must be below 0.45 × 44100 Hz",
            ));
        }
        positive("audio.flow_noise_q", a.flow_noise_q)?;
        non_negative("audio.resonance_amplitude", a.resonance_amplitude)?;
        non_negative("audio.harmonics[0]", a.harmonics[0])?;
        non_negative("audio.harmonics[1]", a.harmonics[1])?;
        non_negative("audio.resonance_wobble", a.resonance_wobble)?;
        if a.resonance_wobble > 1.0 {
            return Err(param("audio.resonance_wobble", "must be <= 1"));
        }
        non_negative("audio.click_amplitude", a.click_amplitude)?;
        non_negative("audio.background_rms", a.background_rms)?;
        positive("audio.flow_attack_s", a.flow_attack_s)?;
        positive("audio.flow_decay_s", a.flow_decay_s)?;

        let c = &self.camera;
        finite3("camera.position_m", &c.position_m)?;
        finite3("camera.look_at_m", &c.look_at_m)?;
        let fwd = math::sub(c.look_at_m, c.position_m);
        if math::norm(fwd) < 1e-6 {
            return Err(param(
                "camera.look_at_m",
                "must differ from camera.position_m",
            ));
        }
        if math::norm(math::cross(math::normalize(fwd), [0.0, 0.0, 1.0])) < 1e-6 {
            return Err(param(
                "camera.look_at_m",
                "the optical axis must not be vertical",
            ));
        }
        if !(c.vertical_fov_deg.is_finite()
            && c.vertical_fov_deg > 1.0
            && c.vertical_fov_deg < 170.0)
        {
            return Err(param(
                "camera.vertical_fov_deg",
                "must be in (1, 170) degrees",
            ));
        }

        positive("time_limit_s", self.time_limit_s)?;
        if self.time_limit_s > 3600.0 {
            return Err(param("time_limit_s", "must be <= 3600 s"));
        }
        self.success_level.check("success_level", 0.0, 1.0)?;
        self.bottle.validate()?;
        self.flow.validate()?;
        Ok(())
    }

    /// The button axis as a unit vector.
    pub fn button_axis_unit(&self) -> V3 {
        math::normalize(self.dispenser.button_axis)
    }

    /// Draws the episode parameters of `seed` (validating the config first).
    ///
    /// Draw order (fixed, so a seed keeps its meaning): bottle height, bottle radius, full-fill
    /// time (→ flow rate), start level, valve delay, release delay, audio gain, tool jitter x, y,
    /// z — each uniform in its range, from the SplitMix64 stream `derive_seed(seed, 1)`. The
    /// bottle's shape (kind, then its parameters) comes from the stream `derive_seed(seed, 3)`
    /// and the flow law from `derive_seed(seed, 4)`, so adding them moved none of the draws
    /// above (stream 2 is the audio noise).
    pub fn draw(&self, seed: u64) -> Result<EpisodeParams, WaterError> {
        self.validate()?;
        let r = &self.ranges;
        let mut g = SplitMix64::new(derive_seed(seed, 1));
        let mut pick = |range: &Range| g.range(range.min, range.max);
        let bottle_height_m = pick(&r.bottle_height_m);
        let bottle_radius_m = pick(&r.bottle_radius_m);
        let full_fill_time_s = pick(&r.full_fill_time_s);
        let shape = self.bottle.draw(derive_seed(seed, 3));
        let flow = self.flow.draw(derive_seed(seed, 4));
        let volume_l = shape_volume_l(&shape, bottle_height_m, bottle_radius_m);
        let flow_rate_l_per_s = volume_l / full_fill_time_s;
        let start_level = pick(&r.start_level);
        let valve_delay_s = pick(&r.valve_delay_s);
        let release_delay_s = pick(&r.release_delay_s);
        let audio_gain_db = pick(&r.audio_gain_db);
        let j = r.tool_start_jitter_m;
        let jitter = Range::new(-j, j);
        let mut start = self.tool.start_position_m;
        for v in &mut start {
            *v += pick(&jitter);
        }
        Ok(EpisodeParams {
            bottle_height_m,
            bottle_radius_m,
            flow_rate_l_per_s,
            start_level,
            valve_delay_s,
            release_delay_s,
            audio_gain_db,
            tool_start_position_m: start,
            shape,
            flow,
        })
    }
}

fn check_quat(field: &str, q: &Quat) -> Result<(), WaterError> {
    if !math::finite(q) {
        return Err(param(field, format!("{q:?} must be finite")));
    }
    let n = math::qnorm(*q);
    if (n - 1.0).abs() > 1e-3 {
        return Err(param(
            field,
            format!("{q:?} is not a unit quaternion (norm {n})"),
        ));
    }
    Ok(())
}

/// The parameters of one episode (drawn by [`SceneConfig::draw`], or given).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeParams {
    /// Inner height of the bottle, m.
    pub bottle_height_m: f64,
    /// Inner radius of the bottle, m.
    pub bottle_radius_m: f64,
    /// Flow rate while the valve is open, l/s.
    pub flow_rate_l_per_s: f64,
    /// Level at the start, fraction of the volume.
    pub start_level: f64,
    /// Button engaged → water flows, s.
    pub valve_delay_s: f64,
    /// Button disengaged → water stops, s.
    pub release_delay_s: f64,
    /// Overall audio gain, dB.
    pub audio_gain_db: f64,
    /// The tool point's start position, m.
    pub tool_start_position_m: V3,
    /// The bottle's shape (absent in JSON: the cylinder).
    #[serde(default, skip_serializing_if = "BottleShape::is_cylinder")]
    pub shape: BottleShape,
    /// The flow law (absent in JSON: constant).
    #[serde(default, skip_serializing_if = "FlowLaw::is_constant")]
    pub flow: FlowLaw,
}

/// The volume of a bottle, litres; the cylinder by its original expression `π r² H · 1000`.
fn shape_volume_l(shape: &BottleShape, height: f64, radius: f64) -> f64 {
    match shape {
        BottleShape::Cylinder => std::f64::consts::PI * radius.powi(2) * height * 1000.0,
        _ => shape.profile(height, radius).volume_m3() * 1000.0,
    }
}

impl EpisodeParams {
    /// Volume of the bottle (to the brim), litres: `π r² H · 1000` for the cylinder, the
    /// profile's volume for the other shapes.
    pub fn volume_l(&self) -> f64 {
        shape_volume_l(&self.shape, self.bottle_height_m, self.bottle_radius_m)
    }

    /// Rise of the level while flowing, fraction per second (`flow_rate / volume`).
    pub fn fill_rate_per_s(&self) -> f64 {
        self.flow_rate_l_per_s / self.volume_l()
    }

    /// Checks the parameters against the config's ranges (a given, not drawn, parameter set must
    /// lie inside them too, so the documented ranges hold for every episode).
    pub fn validate(&self, cfg: &SceneConfig) -> Result<(), WaterError> {
        let r = &cfg.ranges;
        if !(self.flow_rate_l_per_s.is_finite() && self.flow_rate_l_per_s > 0.0) {
            return Err(param(
                "params.flow_rate_l_per_s",
                format!("{} must be finite and > 0", self.flow_rate_l_per_s),
            ));
        }
        // The full-fill time must lie in its range (to rounding).
        let fill = self.volume_l() / self.flow_rate_l_per_s;
        let fr = &r.full_fill_time_s;
        let slack = 1e-9 * fr.max.max(1.0);
        if !(fill >= fr.min - slack && fill <= fr.max + slack) {
            return Err(param(
                "params.flow_rate_l_per_s",
                format!(
                    "{} l/s fills the {:.4} l bottle in {fill} s, outside \
                     ranges.full_fill_time_s [{}, {}]",
                    self.flow_rate_l_per_s,
                    self.volume_l(),
                    fr.min,
                    fr.max
                ),
            ));
        }
        let checks: [(&str, f64, &Range); 6] = [
            (
                "params.bottle_height_m",
                self.bottle_height_m,
                &r.bottle_height_m,
            ),
            (
                "params.bottle_radius_m",
                self.bottle_radius_m,
                &r.bottle_radius_m,
            ),
            ("params.start_level", self.start_level, &r.start_level),
            ("params.valve_delay_s", self.valve_delay_s, &r.valve_delay_s),
            (
                "params.release_delay_s",
                self.release_delay_s,
                &r.release_delay_s,
            ),
            ("params.audio_gain_db", self.audio_gain_db, &r.audio_gain_db),
        ];
        for (field, v, range) in checks {
            if !v.is_finite() || !range.contains(v) {
                return Err(param(
                    field,
                    format!("{v} is outside [{}, {}]", range.min, range.max),
                ));
            }
        }
        finite3("params.tool_start_position_m", &self.tool_start_position_m)?;
        cfg.bottle.check(&self.shape)?;
        cfg.flow.check(&self.flow)?;
        Ok(())
    }
}
