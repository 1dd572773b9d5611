//! From a device's normalised axes to a twist: per-axis source, sign, scale and dead band, then
//! the linear and angular norms clamped.

use serde::{Deserialize, Serialize};

use awm_core::geom::clamp_norm;

use crate::{MAX_AXES, MAX_BUTTONS, Twist};

/// Where one twist component comes from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AxisMap {
    /// The device's axis number ([`crate::Inputs::axes`] index).
    pub source: usize,
    /// Flip the sign.
    #[serde(default)]
    pub invert: bool,
    /// The twist component at full deflection: m/s for vx vy vz, rad/s for wx wy wz.
    pub scale: f64,
    /// Deflections with |x| ≤ this (a fraction of full deflection, in [0, 1)) give zero; above
    /// it the rest of the travel is rescaled to [0, 1], so the output has no step.
    #[serde(default)]
    pub dead_band: f64,
}

impl AxisMap {
    /// `source` → `scale` at full deflection, no dead band, not inverted.
    pub const fn new(source: usize, scale: f64) -> Self {
        Self {
            source,
            invert: false,
            scale,
            dead_band: 0.0,
        }
    }

    /// The same, inverted.
    pub const fn inverted(mut self) -> Self {
        self.invert = !self.invert;
        self
    }

    /// The same with dead band `d`.
    pub const fn with_dead_band(mut self, d: f64) -> Self {
        self.dead_band = d;
        self
    }
}

/// A device's axes and buttons → twist, dead-man and labels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mapping {
    /// Linear x (m/s).
    #[serde(default)]
    pub vx: Option<AxisMap>,
    /// Linear y (m/s).
    #[serde(default)]
    pub vy: Option<AxisMap>,
    /// Linear z (m/s).
    #[serde(default)]
    pub vz: Option<AxisMap>,
    /// Angular x (rad/s).
    #[serde(default)]
    pub wx: Option<AxisMap>,
    /// Angular y (rad/s).
    #[serde(default)]
    pub wy: Option<AxisMap>,
    /// Angular z (rad/s).
    #[serde(default)]
    pub wz: Option<AxisMap>,
    /// The largest linear speed, m/s: a longer (vx, vy, vz) is scaled down to it.
    pub max_linear: f64,
    /// The largest angular speed, rad/s: a longer (wx, wy, wz) is scaled down to it.
    pub max_angular: f64,
    /// The dead-man button: released → zero twist, always.
    pub deadman: u16,
    /// Start-episode button.
    #[serde(default)]
    pub start: Option<u16>,
    /// Stop-episode button.
    #[serde(default)]
    pub stop: Option<u16>,
    /// Label-success button.
    #[serde(default)]
    pub success: Option<u16>,
    /// Label-failure button.
    #[serde(default)]
    pub failure: Option<u16>,
    /// Quit button.
    #[serde(default)]
    pub quit: Option<u16>,
    /// No complete report for longer than this → zero twist and dead-man released. 0 turns the
    /// check off (for devices that only report changes; see the README).
    #[serde(default)]
    pub stale_after_ms: u64,
}

/// A mapping or device configuration that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// A field's value is out of range.
    #[error("teleop config: {field}: {why}")]
    Invalid {
        /// The field (`mapping.vx.scale`, `keyboard.axes[2]`).
        field: String,
        /// What is wrong with it.
        why: String,
    },
}

fn invalid(field: impl Into<String>, why: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field: field.into(),
        why: why.into(),
    }
}

/// The names of the six components, in twist order.
pub const COMPONENTS: [&str; 6] = ["vx", "vy", "vz", "wx", "wy", "wz"];

/// `x` with the dead band `d` removed: 0 for |x| ≤ d, else `sign(x) (|x| - d) / (1 - d)`;
/// continuous, and ±1 stays ±1.
pub fn dead_band(x: f64, d: f64) -> f64 {
    let a = x.abs();
    if a <= d {
        0.0
    } else {
        x.signum() * (a - d) / (1.0 - d)
    }
}

impl Mapping {
    /// The six component maps in twist order.
    pub fn components(&self) -> [Option<AxisMap>; 6] {
        [self.vx, self.vy, self.vz, self.wx, self.wy, self.wz]
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (name, m) in COMPONENTS.iter().zip(self.components()) {
            let Some(m) = m else { continue };
            if m.source >= MAX_AXES {
                return Err(invalid(
                    format!("mapping.{name}.source"),
                    format!("{} is not an axis number below {MAX_AXES}", m.source),
                ));
            }
            if !m.scale.is_finite() {
                return Err(invalid(
                    format!("mapping.{name}.scale"),
                    format!("{} is not finite", m.scale),
                ));
            }
            if !(0.0..1.0).contains(&m.dead_band) {
                return Err(invalid(
                    format!("mapping.{name}.dead_band"),
                    format!("{} is not in [0, 1)", m.dead_band),
                ));
            }
        }
        for (field, v) in [
            ("max_linear", self.max_linear),
            ("max_angular", self.max_angular),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(
                    format!("mapping.{field}"),
                    format!("{v} is not a finite speed ≥ 0"),
                ));
            }
        }
        for (field, b) in [
            ("deadman", Some(self.deadman)),
            ("start", self.start),
            ("stop", self.stop),
            ("success", self.success),
            ("failure", self.failure),
            ("quit", self.quit),
        ] {
            if let Some(b) = b
                && b as usize >= MAX_BUTTONS
            {
                return Err(invalid(
                    format!("mapping.{field}"),
                    format!("button {b} is not below {MAX_BUTTONS}"),
                ));
            }
        }
        Ok(())
    }

    /// The twist for `axes`, ignoring the dead-man. `Err((axis, value))` when an axis the
    /// mapping reads is NaN or infinite.
    pub fn twist(&self, axes: &[f64; MAX_AXES]) -> Result<Twist, (usize, f64)> {
        let mut t = [0.0; 6];
        for (out, m) in t.iter_mut().zip(self.components()) {
            let Some(m) = m else { continue };
            let x = axes[m.source];
            if !x.is_finite() {
                return Err((m.source, x));
            }
            let x = dead_band(x.clamp(-1.0, 1.0), m.dead_band);
            *out = if m.invert { -x } else { x } * m.scale;
        }
        Ok(Twist {
            linear: clamp_norm([t[0], t[1], t[2]], self.max_linear),
            angular: clamp_norm([t[3], t[4], t[5]], self.max_angular),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dead_band_is_continuous_and_keeps_full_scale() {
        let d = 0.2;
        assert_eq!(dead_band(0.2, d), 0.0);
        assert_eq!(dead_band(-0.2, d), 0.0);
        assert!(dead_band(0.2 + 1e-9, d) < 1e-8);
        assert!((dead_band(1.0, d) - 1.0).abs() < 1e-12);
        assert!((dead_band(-1.0, d) + 1.0).abs() < 1e-12);
        assert!((dead_band(0.6, d) - 0.5).abs() < 1e-12);
    }
}
