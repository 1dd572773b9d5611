//! The `[arm]` section: what the command streamer needs to know about the arm it drives — the
//! per-axis motion limits, the workspace box and the policy-frame → arm-frame transform.
//!
//! The limits and the workspace box are the streamer's own types (`awm_streamer::LimitsConfig`,
//! `WorkspaceConfig`, `BoxMode`: described once, handed to the streamer as they are read); the
//! frames are awm-core's `Frame`. [`ArmCalibration::validate`] checks every value and names the
//! field (`arm.limits.max_velocity[2]`) in its error.

use std::path::Path;

use serde::{Deserialize, Serialize};

use awm_core::Frame;
pub use awm_streamer::{BoxMode, LimitsConfig, WorkspaceConfig};

use crate::CalibError;

/// `[arm]`: limits (required), workspace box (optional) and frames (optional, identity).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmCalibration {
    /// `[arm.limits]`: per-axis velocity, acceleration and jerk limits.
    pub limits: LimitsConfig,
    /// `[arm.workspace]`: an axis-aligned box on the tool position in the base frame; absent =
    /// no box.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub workspace: Option<WorkspaceConfig>,
    /// `[arm.frames]`: the policy frame → arm frame transform; absent = the policy commands the
    /// tool point in the tool frame, no calibration rotation, no lever arm.
    #[serde(default)]
    pub frames: ArmFrames,
}

/// `twist_arm = R_arm←policy · (R_calib · twist_policy)`, with the lever arm applied in the
/// policy frame. The arm frame itself is the daemon's `command.frame`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmFrames {
    /// The frame the policy's twist refers to (after the calibration rotation).
    #[serde(default = "default_policy_frame")]
    pub policy: Frame,
    /// Rotation from the policy's own axes into `policy`, unit quaternion `[x, y, z, w]`.
    #[serde(default = "identity_xyzw")]
    pub calib_rotation_xyzw: [f64; 4],
    /// Lever arm (m) from the tool point to the point the policy commands, in `policy` axes.
    #[serde(default)]
    pub lever_arm_m: [f64; 3],
}

fn default_policy_frame() -> Frame {
    Frame::Tool
}

fn identity_xyzw() -> [f64; 4] {
    [0.0, 0.0, 0.0, 1.0]
}

impl Default for ArmFrames {
    fn default() -> Self {
        Self {
            policy: default_policy_frame(),
            calib_rotation_xyzw: identity_xyzw(),
            lever_arm_m: [0.0; 3],
        }
    }
}

/// Largest accepted limit of any axis (a typo guard: 1000 m/s, rad/s, …/s², …/s³ are not arms).
pub const MAX_LIMIT: f64 = 1.0e4;
/// Largest accepted workspace coordinate or lever arm (m).
pub const MAX_EXTENT_M: f64 = 100.0;

impl ArmCalibration {
    /// Checks every value; the error names `path` and the field.
    pub fn validate(&self, path: &Path) -> Result<(), CalibError> {
        let invalid = |field: String, why: String| CalibError::Invalid {
            path: path.into(),
            why: format!("field `{field}`: {why}"),
        };
        let l = &self.limits;
        for (name, v) in [
            ("max_velocity", &l.max_velocity),
            ("max_acceleration", &l.max_acceleration),
            ("max_jerk", &l.max_jerk),
        ] {
            for (i, x) in v.iter().enumerate() {
                if !(x.is_finite() && *x > 0.0 && *x <= MAX_LIMIT) {
                    return Err(invalid(
                        format!("arm.limits.{name}[{i}]"),
                        format!("{x}: must be finite, > 0 and ≤ {MAX_LIMIT}"),
                    ));
                }
            }
        }
        if let Some(w) = &self.workspace {
            for i in 0..3 {
                for (name, x) in [("min_m", w.min_m[i]), ("max_m", w.max_m[i])] {
                    if !(x.is_finite() && x.abs() <= MAX_EXTENT_M) {
                        return Err(invalid(
                            format!("arm.workspace.{name}[{i}]"),
                            format!("{x}: must be finite with |x| ≤ {MAX_EXTENT_M}"),
                        ));
                    }
                }
                if w.min_m[i] >= w.max_m[i] {
                    return Err(invalid(
                        format!("arm.workspace.max_m[{i}]"),
                        format!("{} is not above min_m[{i}] = {}", w.max_m[i], w.min_m[i]),
                    ));
                }
            }
            if !(w.target_lookahead_s.is_finite() && (0.0..=10.0).contains(&w.target_lookahead_s)) {
                return Err(invalid(
                    "arm.workspace.target_lookahead_s".into(),
                    format!("{}: must be in [0, 10]", w.target_lookahead_s),
                ));
            }
        }
        let f = &self.frames;
        let q = f.calib_rotation_xyzw;
        let norm = q.iter().map(|x| x * x).sum::<f64>().sqrt();
        if !(norm.is_finite() && (norm - 1.0).abs() <= 1e-3) {
            return Err(invalid(
                "arm.frames.calib_rotation_xyzw".into(),
                format!("{q:?}: must be a unit quaternion [x, y, z, w] (norm is {norm})"),
            ));
        }
        for (i, x) in f.lever_arm_m.iter().enumerate() {
            if !(x.is_finite() && x.abs() <= MAX_EXTENT_M) {
                return Err(invalid(
                    format!("arm.frames.lever_arm_m[{i}]"),
                    format!("{x}: must be finite with |x| ≤ {MAX_EXTENT_M}"),
                ));
            }
        }
        Ok(())
    }
}
