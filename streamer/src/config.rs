//! The streamer's configuration (calibration values included). All fields are plain values: the
//! config is copied into the [`Streamer`](crate::Streamer), nothing of it lives on the heap.

use serde::{Deserialize, Serialize};

pub use crate::otg::Synchronization;

/// Most steps a chunk may have.
pub const MAX_STEPS: usize = 64;
/// Most chunks the ring may hold.
pub const MAX_CAPACITY: usize = 64;

/// Everything the streamer needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamerConfig {
    /// Rate of [`Streamer::cycle`](crate::Streamer::cycle), i.e. the arm's command rate (Hz).
    /// Also ruckig's cycle time (1 / rate).
    pub rate_hz: f64,
    /// Shape and timing of the policy's action chunks.
    pub chunk: ChunkConfig,
    /// Temporal ensembling.
    pub blend: BlendConfig,
    /// What to do when no fresh chunk arrives.
    pub stall: StallConfig,
    /// Per-axis kinematic limits, in the arm's command frame (the `[limits]` of the arm
    /// calibration, awm-calib: one definition).
    pub limits: LimitsConfig,
    /// How ruckig synchronises the six axes.
    #[serde(default)]
    pub synchronization: Synchronization,
    /// Optional workspace box on the tool position (arm base frame).
    #[serde(default)]
    pub workspace: Option<WorkspaceConfig>,
    /// Policy frame → arm frame.
    pub frames: FramesConfig,
}

/// Shape and timing of a chunk.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChunkConfig {
    /// Steps per chunk (16), at most [`MAX_STEPS`].
    pub steps: usize,
    /// Period of one step (ms): step `k` covers `[t0 + k·step_ms, t0 + (k+1)·step_ms)`.
    pub step_ms: f64,
    /// `t0 = obs_time + step0_offset_ms` (0: step 0 is the action at the observation time).
    #[serde(default)]
    pub step0_offset_ms: f64,
    /// How a chunk is sampled between its steps.
    #[serde(default)]
    pub sample: Sample,
}

/// Sampling of a chunk between its steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Sample {
    /// Step `k`'s value for its whole step period (zero-order hold: "apply a_k during step k").
    #[default]
    Hold,
    /// Linear between step `k` at `t0 + k·dt` and step `k+1`; the last step is held.
    Linear,
}

/// Temporal ensembling: weight `exp(-decay_per_s · age_s)` of every chunk covering "now".
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BlendConfig {
    /// Chunks kept (ring capacity), at most [`MAX_CAPACITY`]. `steps·step_ms / loop period`
    /// covers every overlapping chunk (16 for 16 × 50 ms chunks every 50 ms).
    pub capacity: usize,
    /// `m` in `exp(-m·age)` (1/s). `> 0` favours fresh chunks (reactive), `0` is the plain mean,
    /// `< 0` favours old chunks (ACT's original convention, smoother).
    pub decay_per_s: f64,
}

/// Stall handling.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StallConfig {
    /// The newest chunk is stale once its age exceeds this (ms).
    pub stale_after_ms: f64,
    /// What to do while stale.
    pub on_stall: OnStall,
    /// Time constant of [`OnStall::Decay`] (ms).
    #[serde(default = "default_tau")]
    pub decay_tau_ms: f64,
    /// A chunk older than this is never used; the target is zero once the newest is (ms).
    pub max_age_ms: f64,
}

fn default_tau() -> f64 {
    100.0
}

/// Behaviour while the newest chunk is stale (but not older than `max_age_ms`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OnStall {
    /// Keep executing what the stored chunks still cover (the last chunk's remaining steps).
    HoldLast,
    /// The same, multiplied by `exp(-(age - stale_after) / tau)`.
    Decay,
}

/// Per-axis limits `[vx, vy, vz, wx, wy, wz]` (m/s, m/s², m/s³; rad/s, rad/s², rad/s³).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitsConfig {
    /// Velocity clamp (applied to the target and to ruckig's output).
    pub max_velocity: [f64; 6],
    /// Given to ruckig.
    pub max_acceleration: [f64; 6],
    /// Given to ruckig.
    pub max_jerk: [f64; 6],
}

/// Axis-aligned box on the tool position in the arm's base frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorkspaceConfig {
    /// Lower corner (m).
    pub min_m: [f64; 3],
    /// Upper corner (m).
    pub max_m: [f64; 3],
    /// What happens to a linear component that would leave the box (default `clip`).
    #[serde(default = "default_box_mode")]
    pub mode: BoxMode,
    /// Look-ahead of the check on ruckig's *target* (s), so that ruckig brakes smoothly before
    /// the wall; the output is checked over one period regardless.
    #[serde(default = "default_lookahead")]
    pub target_lookahead_s: f64,
}

fn default_lookahead() -> f64 {
    0.25
}

fn default_box_mode() -> BoxMode {
    BoxMode::Clip
}

/// Box enforcement per base axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BoxMode {
    /// The outward component becomes zero.
    Zero,
    /// The outward component is reduced so that the tool lands on the wall (never pulled in).
    Clip,
}

/// The frame of the policy's actions and of the arm's commands: awm-core's one definition.
pub use awm_core::Frame;

/// Frames: `twist_arm = R_arm←ref · (R_calib · twist_policy)`, lever arm applied in `ref`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FramesConfig {
    /// The frame the policy's twist refers to, after the calibration rotation.
    pub policy: Frame,
    /// The frame the arm expects the twist in (Kinova: the twist command's reference frame).
    pub arm: Frame,
    /// Calibration rotation from the policy's own axes into `policy`, unit quaternion
    /// `[x, y, z, w]` (identity `[0, 0, 0, 1]`).
    #[serde(default = "identity_xyzw")]
    pub calib_rotation_xyzw: [f64; 4],
    /// Lever arm (m) from the arm's tool point to the point whose velocity the policy commands,
    /// in `policy` axes: `v_tool = v_point + r × ω`. Zero: the same point.
    #[serde(default)]
    pub lever_arm_m: [f64; 3],
}

fn identity_xyzw() -> [f64; 4] {
    [0.0, 0.0, 0.0, 1.0]
}

impl StreamerConfig {
    /// Kinova Gen3 high-level twist streaming (40 Hz), 16 × 50 ms chunks from a 20 Hz loop,
    /// tool-frame policy, base-frame commands, no box. Conservative limits.
    pub fn kinova_default() -> StreamerConfig {
        StreamerConfig {
            rate_hz: 40.0,
            chunk: ChunkConfig {
                steps: 16,
                step_ms: 50.0,
                step0_offset_ms: 0.0,
                sample: Sample::Hold,
            },
            blend: BlendConfig {
                capacity: 16,
                decay_per_s: 5.0,
            },
            stall: StallConfig {
                stale_after_ms: 150.0,
                on_stall: OnStall::Decay,
                decay_tau_ms: 100.0,
                max_age_ms: 400.0,
            },
            limits: LimitsConfig {
                max_velocity: [0.25, 0.25, 0.25, 0.8, 0.8, 0.8],
                max_acceleration: [1.0, 1.0, 1.0, 3.0, 3.0, 3.0],
                max_jerk: [10.0, 10.0, 10.0, 30.0, 30.0, 30.0],
            },
            synchronization: Synchronization::Phase,
            workspace: None,
            frames: FramesConfig {
                policy: Frame::Tool,
                arm: Frame::Base,
                calib_rotation_xyzw: identity_xyzw(),
                lever_arm_m: [0.0; 3],
            },
        }
    }
}
