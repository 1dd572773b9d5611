//! The command streamer: turns the control loop's overlapping action chunks (6-DoF end-effector
//! velocity, one chunk every loop period) into one smooth, limited twist per arm period.
//!
//! Per [`Streamer::cycle`]:
//! 1. **blend** — temporal ensembling over every stored chunk that covers `now` by absolute time
//!    (`obs_time + offset + k·step`), weight `exp(-m·age)`; stall / max-age handling;
//! 2. **frames** — calibration rotation (+ lever arm), then policy frame → arm frame (the measured
//!    tool orientation where the tool frame is involved);
//! 3. **target limits** — per-axis velocity clamp; workspace box with a look-ahead;
//! 4. **ruckig** — jerk-limited velocity interface (C++ through an allocation-free shim);
//! 5. **output limits** — per-axis velocity clamp; workspace box over one period;
//! 6. **finite check** — anything non-finite: zero twist.
//!
//! [`Streamer::cycle_target`] runs steps 2–6 on a target the caller gives (a teleoperation
//! twist, in the policy frame like a blended chunk step) in place of step 1; the stored chunks
//! are neither read nor changed. Both share one body.
//!
//! Every method after [`Streamer::new`] is allocation-free (Rust and C++; `tests/cxx_alloc.rs`),
//! reads no clock and is deterministic.

pub mod config;
pub mod otg;

use awm_core::{Timestamp, Twist};
use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

pub use config::{
    BlendConfig, BoxMode, ChunkConfig, Frame, FramesConfig, LimitsConfig, MAX_CAPACITY, MAX_STEPS,
    OnStall, Sample, StallConfig, StreamerConfig, Synchronization, WorkspaceConfig,
};
pub use otg::Otg;

/// Construction errors.
#[derive(Debug, thiserror::Error)]
pub enum StreamerError {
    /// A config field is out of range.
    #[error("streamer config: `{field}` {reason}")]
    Config {
        /// The field, as a dotted path.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// The ruckig shim failed.
    #[error("streamer ruckig shim: {what}")]
    Ruckig {
        /// What failed.
        what: &'static str,
    },
}

/// Why [`Streamer::submit_chunk`] refused a chunk (the chunk is dropped, counted in the stats).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ChunkRejected {
    /// Not `steps` rows of 6 values.
    #[error("chunk rejected: {got} values, expected {expected} (config chunk.steps × 6)")]
    WrongLength {
        /// Values received.
        got: usize,
        /// Values expected.
        expected: usize,
    },
    /// A NaN or infinity.
    #[error("chunk rejected: non-finite value at step {step}, axis {axis}")]
    NonFinite {
        /// Step index.
        step: usize,
        /// Axis index (0..6: vx vy vz wx wy wz).
        axis: usize,
    },
    /// The ring is full of newer chunks.
    #[error("chunk rejected: observation time {obs_ns} ns is older than every stored chunk")]
    Outdated {
        /// The chunk's observation time.
        obs_ns: u64,
    },
}

/// The arm's measured state, input of every cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmFeedback {
    /// Tool position in the base frame (m). Used by the workspace box.
    pub tool_position_m: [f64; 3],
    /// Tool orientation in the base frame, unit quaternion `[x, y, z, w]` (`R_base←tool`). Used
    /// whenever the policy or the arm frame is the tool frame.
    pub tool_orientation_xyzw: [f64; 4],
}

impl ArmFeedback {
    /// At the origin with the identity orientation.
    pub const IDENTITY: ArmFeedback = ArmFeedback {
        tool_position_m: [0.0; 3],
        tool_orientation_xyzw: [0.0, 0.0, 0.0, 1.0],
    };
}

/// Where the last cycle's target came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Source {
    /// No chunk received yet (or none observed before `now`): target zero.
    #[default]
    NoChunk,
    /// The newest chunk is fresh: the ensemble.
    Fresh,
    /// The newest chunk is stale: the ensemble of the remaining steps (decayed with
    /// [`OnStall::Decay`]).
    Stalled,
    /// No usable chunk covers `now` (horizon exhausted): target zero.
    Uncovered,
    /// The newest chunk is older than `max_age_ms`: target zero.
    Expired,
    /// Invalid feedback, a ruckig error or a non-finite value: the output is the zero twist.
    Fault,
    /// The caller's target ([`Streamer::cycle_target`]), not the chunks.
    Direct,
}

/// Diagnostics of the last cycle.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CycleReport {
    /// Where the target came from.
    pub source: Source,
    /// Chunks that entered the ensemble.
    pub chunks_blended: usize,
    /// Ruckig's target (arm frame, after the target limits).
    pub target: [f64; 6],
    /// The published twist.
    pub output: Twist<f32>,
}

/// Counters since construction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StreamerStats {
    /// Cycles run.
    pub cycles: u64,
    /// Chunks stored.
    pub chunks_accepted: u64,
    /// Chunks that replaced a stored chunk with the same observation time.
    pub chunks_replaced: u64,
    /// Chunks rejected for a NaN/Inf.
    pub chunks_rejected_nonfinite: u64,
    /// Chunks rejected for their length.
    pub chunks_rejected_length: u64,
    /// Chunks rejected as older than every stored one.
    pub chunks_rejected_outdated: u64,
    /// Cycles with [`Source::Stalled`].
    pub stalled_cycles: u64,
    /// Cycles with [`Source::Expired`].
    pub expired_cycles: u64,
    /// Cycles with [`Source::NoChunk`] or [`Source::Uncovered`].
    pub idle_cycles: u64,
    /// Cycles whose feedback was unusable (zero output).
    pub feedback_invalid_cycles: u64,
    /// Cycles where ruckig returned an error (zero output).
    pub ruckig_errors: u64,
    /// Cycles where something non-finite appeared (zero output).
    pub nonfinite_cycles: u64,
    /// Cycles where the output velocity clamp changed ruckig's output.
    pub velocity_clamped_cycles: u64,
    /// Cycles where the workspace box changed the target.
    pub workspace_target_limited_cycles: u64,
    /// Cycles where the workspace box changed the output.
    pub workspace_output_limited_cycles: u64,
    /// Cycles run by [`Streamer::cycle_target`] (included in `cycles`).
    pub direct_cycles: u64,
}

/// Where a cycle's policy-frame target comes from (step 1).
#[derive(Debug, Clone, Copy)]
enum Step1 {
    /// The blend of the stored chunks, multiplied by this scale (in `[0, 1]`).
    Blend(f64),
    /// The caller's target.
    Direct([f64; 6]),
}

/// One stored chunk.
#[derive(Clone, Copy)]
struct Slot {
    valid: bool,
    obs_ns: u64,
    steps: [[f32; 6]; MAX_STEPS],
}

const EMPTY_SLOT: Slot = Slot {
    valid: false,
    obs_ns: 0,
    steps: [[0.0; 6]; MAX_STEPS],
};

/// Derived, validated constants.
#[derive(Debug, Clone, Copy)]
struct Derived {
    period_s: f64,
    step_ns: u64,
    offset_ns: i128,
    stale_ns: u64,
    max_age_ns: u64,
    tau_s: f64,
    calib: Matrix3<f64>,
    lever: Vector3<f64>,
    needs_orientation: bool,
}

/// The command streamer. See the crate docs.
pub struct Streamer {
    cfg: StreamerConfig,
    d: Derived,
    ring: Box<[Slot]>,
    otg: Otg,
    vel: [f64; 6],
    acc: [f64; 6],
    stats: StreamerStats,
    last: CycleReport,
}

impl std::fmt::Debug for Streamer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Streamer")
            .field("cfg", &self.cfg)
            .field("vel", &self.vel)
            .field("acc", &self.acc)
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

fn bad(field: &'static str, reason: impl Into<String>) -> StreamerError {
    StreamerError::Config {
        field,
        reason: reason.into(),
    }
}

fn positive(field: &'static str, v: f64) -> Result<f64, StreamerError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(bad(field, format!("must be finite and > 0, got {v}")))
    }
}

fn ms_to_ns(ms: f64) -> u64 {
    (ms * 1e6).round() as u64
}

impl Streamer {
    /// Validates the config and allocates everything the streamer will ever use (the chunk ring
    /// and the ruckig instance).
    pub fn new(cfg: StreamerConfig) -> Result<Streamer, StreamerError> {
        let rate = positive("rate_hz", cfg.rate_hz)?;
        let c = &cfg.chunk;
        if c.steps == 0 || c.steps > MAX_STEPS {
            return Err(bad(
                "chunk.steps",
                format!("must be in 1..={MAX_STEPS}, got {}", c.steps),
            ));
        }
        positive("chunk.step_ms", c.step_ms)?;
        if !c.step0_offset_ms.is_finite() || c.step0_offset_ms.abs() > 60_000.0 {
            return Err(bad("chunk.step0_offset_ms", "must be finite, |x| ≤ 60000"));
        }
        let step_ns = ms_to_ns(c.step_ms);
        if step_ns == 0 {
            return Err(bad("chunk.step_ms", "rounds to 0 ns"));
        }
        let b = &cfg.blend;
        if b.capacity == 0 || b.capacity > MAX_CAPACITY {
            return Err(bad(
                "blend.capacity",
                format!("must be in 1..={MAX_CAPACITY}, got {}", b.capacity),
            ));
        }
        let s = &cfg.stall;
        positive("stall.stale_after_ms", s.stale_after_ms)?;
        positive("stall.max_age_ms", s.max_age_ms)?;
        let tau_ms = positive("stall.decay_tau_ms", s.decay_tau_ms)?;
        if s.max_age_ms < s.stale_after_ms {
            return Err(bad("stall.max_age_ms", "must be ≥ stall.stale_after_ms"));
        }
        if !b.decay_per_s.is_finite() || (b.decay_per_s * s.max_age_ms * 1e-3).abs() > 200.0 {
            return Err(bad(
                "blend.decay_per_s",
                "must be finite with |decay_per_s · max_age_s| ≤ 200",
            ));
        }
        let l = &cfg.limits;
        for i in 0..6 {
            positive("limits.max_velocity", l.max_velocity[i])?;
            positive("limits.max_acceleration", l.max_acceleration[i])?;
            positive("limits.max_jerk", l.max_jerk[i])?;
        }
        if let Some(w) = &cfg.workspace {
            for i in 0..3 {
                if !(w.min_m[i].is_finite() && w.max_m[i].is_finite() && w.min_m[i] < w.max_m[i]) {
                    return Err(bad(
                        "workspace",
                        format!("axis {i}: need finite min_m < max_m"),
                    ));
                }
            }
            if !(w.target_lookahead_s.is_finite() && w.target_lookahead_s >= 0.0) {
                return Err(bad(
                    "workspace.target_lookahead_s",
                    "must be finite and ≥ 0",
                ));
            }
        }
        let f = &cfg.frames;
        let [x, y, z, w] = f.calib_rotation_xyzw;
        let q = Quaternion::new(w, x, y, z);
        let n = q.norm();
        if !n.is_finite() || (n - 1.0).abs() > 1e-3 {
            return Err(bad(
                "frames.calib_rotation_xyzw",
                format!("must be a unit quaternion [x, y, z, w], norm is {n}"),
            ));
        }
        if f.lever_arm_m.iter().any(|v| !v.is_finite()) {
            return Err(bad("frames.lever_arm_m", "must be finite"));
        }
        let d = Derived {
            period_s: 1.0 / rate,
            step_ns,
            offset_ns: (c.step0_offset_ms * 1e6).round() as i128,
            stale_ns: ms_to_ns(s.stale_after_ms),
            max_age_ns: ms_to_ns(s.max_age_ms),
            tau_s: tau_ms * 1e-3,
            calib: *UnitQuaternion::from_quaternion(q)
                .to_rotation_matrix()
                .matrix(),
            lever: Vector3::from(f.lever_arm_m),
            needs_orientation: f.policy != f.arm,
        };
        let otg = Otg::new(
            d.period_s,
            &l.max_acceleration,
            &l.max_jerk,
            cfg.synchronization,
        )?;
        Ok(Streamer {
            ring: vec![EMPTY_SLOT; b.capacity].into_boxed_slice(),
            cfg,
            d,
            otg,
            vel: [0.0; 6],
            acc: [0.0; 6],
            stats: StreamerStats::default(),
            last: CycleReport::default(),
        })
    }

    /// The config in use.
    pub fn config(&self) -> &StreamerConfig {
        &self.cfg
    }

    /// Counters since construction.
    pub fn stats(&self) -> StreamerStats {
        self.stats
    }

    /// Diagnostics of the last cycle.
    pub fn last_cycle(&self) -> CycleReport {
        self.last
    }

    /// Stores a chunk computed from the observation taken at `obs_time`: `chunk.steps` rows of
    /// `[vx, vy, vz, wx, wy, wz]` in the policy frame. A `&[[f32; 6]; 16]` coerces.
    pub fn submit_chunk(
        &mut self,
        chunk: &[[f32; 6]],
        obs_time: Timestamp,
    ) -> Result<(), ChunkRejected> {
        self.submit_flat(chunk.as_flattened(), obs_time)
    }

    /// [`submit_chunk`](Self::submit_chunk) with a flat, row-major slice (`steps × 6` values).
    pub fn submit_flat(&mut self, chunk: &[f32], obs_time: Timestamp) -> Result<(), ChunkRejected> {
        let steps = self.cfg.chunk.steps;
        if chunk.len() != steps * 6 {
            self.stats.chunks_rejected_length += 1;
            return Err(ChunkRejected::WrongLength {
                got: chunk.len(),
                expected: steps * 6,
            });
        }
        if let Some(i) = chunk.iter().position(|v| !v.is_finite()) {
            self.stats.chunks_rejected_nonfinite += 1;
            return Err(ChunkRejected::NonFinite {
                step: i / 6,
                axis: i % 6,
            });
        }
        let obs = obs_time.nanos();
        // Same observation time: replace. Else an empty slot, else the oldest.
        let mut pick = None;
        for (i, s) in self.ring.iter().enumerate() {
            if s.valid && s.obs_ns == obs {
                pick = Some(i);
                self.stats.chunks_replaced += 1;
                break;
            }
        }
        if pick.is_none() {
            pick = self.ring.iter().position(|s| !s.valid);
        }
        let i = match pick {
            Some(i) => i,
            None => {
                let (i, oldest) = self
                    .ring
                    .iter()
                    .enumerate()
                    .min_by_key(|(_, s)| s.obs_ns)
                    .map(|(i, s)| (i, s.obs_ns))
                    .unwrap_or((0, 0));
                if obs < oldest {
                    self.stats.chunks_rejected_outdated += 1;
                    return Err(ChunkRejected::Outdated { obs_ns: obs });
                }
                i
            }
        };
        let slot = &mut self.ring[i];
        slot.valid = true;
        slot.obs_ns = obs;
        for (dst, src) in slot.steps.iter_mut().zip(chunk.chunks_exact(6)) {
            dst.copy_from_slice(src);
        }
        self.stats.chunks_accepted += 1;
        Ok(())
    }

    /// Takes over the motion state of `previous` (a streamer with another configuration, e.g.
    /// after a reload): its stored chunks (the newest ones if this ring is smaller), ruckig's
    /// velocity and acceleration, the last cycle's report and the counters, so the output
    /// continues smoothly. Both must have the same `chunk.steps`, else nothing is copied and
    /// `false` is returned. Allocates nothing.
    pub fn continue_from(&mut self, previous: &Streamer) -> bool {
        if previous.cfg.chunk.steps != self.cfg.chunk.steps {
            return false;
        }
        for s in self.ring.iter_mut() {
            s.valid = false;
        }
        // Copy the newest `min(capacity)` chunks: repeatedly the newest not yet copied.
        let mut bound = u64::MAX;
        let mut include_bound = true;
        for dst in 0..self.ring.len() {
            let mut pick: Option<usize> = None;
            for (i, s) in previous.ring.iter().enumerate() {
                let below = if include_bound {
                    s.obs_ns <= bound
                } else {
                    s.obs_ns < bound
                };
                if s.valid && below && pick.is_none_or(|p| s.obs_ns > previous.ring[p].obs_ns) {
                    pick = Some(i);
                }
            }
            let Some(i) = pick else { break };
            self.ring[dst] = previous.ring[i];
            bound = previous.ring[i].obs_ns;
            include_bound = false;
        }
        self.vel = previous.vel;
        self.acc = previous.acc;
        self.last = previous.last;
        self.stats = previous.stats;
        self.otg.reset();
        true
    }

    /// Drops every stored chunk and brings ruckig's state to rest (e.g. after an e-stop).
    pub fn clear(&mut self) {
        for s in self.ring.iter_mut() {
            s.valid = false;
        }
        self.vel = [0.0; 6];
        self.acc = [0.0; 6];
        self.otg.reset();
    }

    /// The ensemble target at `now` in the policy frame, with its source and chunk count.
    fn blend(&self, now: u64) -> ([f64; 6], Source, usize) {
        let d = &self.d;
        let steps = self.cfg.chunk.steps;
        let newest = self
            .ring
            .iter()
            .filter(|s| s.valid && s.obs_ns <= now)
            .map(|s| s.obs_ns)
            .max();
        let Some(newest) = newest else {
            return ([0.0; 6], Source::NoChunk, 0);
        };
        let newest_age = now - newest;
        if newest_age > d.max_age_ns {
            return ([0.0; 6], Source::Expired, 0);
        }
        let m = self.cfg.blend.decay_per_s;
        // Weights relative to the newest chunk (exp(-m·(age - newest_age))): the same normalised
        // result as exp(-m·age), without underflow.
        let mut sum = [0.0f64; 6];
        let mut wsum = 0.0f64;
        let mut n = 0usize;
        for s in self.ring.iter() {
            if !s.valid || s.obs_ns > now {
                continue;
            }
            let age = now - s.obs_ns;
            if age > d.max_age_ns {
                continue;
            }
            let t_rel = age as i128 - d.offset_ns;
            if t_rel < 0 {
                continue;
            }
            let k = (t_rel / d.step_ns as i128) as usize;
            if k >= steps {
                continue;
            }
            let w = (-m * ((age - newest_age) as f64 * 1e-9)).exp();
            let a = &s.steps[k];
            match self.cfg.chunk.sample {
                Sample::Hold => {
                    for i in 0..6 {
                        sum[i] += w * a[i] as f64;
                    }
                }
                Sample::Linear => {
                    let frac = (t_rel % d.step_ns as i128) as f64 / d.step_ns as f64;
                    let b = if k + 1 < steps { &s.steps[k + 1] } else { a };
                    for i in 0..6 {
                        let v = a[i] as f64 + frac * (b[i] as f64 - a[i] as f64);
                        sum[i] += w * v;
                    }
                }
            }
            wsum += w;
            n += 1;
        }
        if n == 0 || wsum.is_nan() || wsum <= 0.0 {
            return ([0.0; 6], Source::Uncovered, 0);
        }
        let mut out = [0.0; 6];
        for i in 0..6 {
            out[i] = sum[i] / wsum;
        }
        if newest_age > d.stale_ns {
            if self.cfg.stall.on_stall == OnStall::Decay {
                let g = (-((newest_age - d.stale_ns) as f64 * 1e-9) / d.tau_s).exp();
                for v in out.iter_mut() {
                    *v *= g;
                }
            }
            (out, Source::Stalled, n)
        } else {
            (out, Source::Fresh, n)
        }
    }

    /// Policy-frame twist → arm-frame twist. `r_bt` = `R_base←tool`.
    fn to_arm(&self, t: &[f64; 6], r_bt: &Matrix3<f64>) -> [f64; 6] {
        let c = &self.d.calib;
        let w = c * Vector3::new(t[3], t[4], t[5]);
        let v = c * Vector3::new(t[0], t[1], t[2]) + self.d.lever.cross(&w);
        let f = &self.cfg.frames;
        let (v, w) = match (f.policy, f.arm) {
            (Frame::Tool, Frame::Base) => (r_bt * v, r_bt * w),
            (Frame::Base, Frame::Tool) => (r_bt.transpose() * v, r_bt.transpose() * w),
            _ => (v, w),
        };
        [v[0], v[1], v[2], w[0], w[1], w[2]]
    }

    /// Applies the workspace box to the linear part of `t` (arm frame) over `horizon` seconds;
    /// returns whether it changed anything.
    fn apply_box(
        &self,
        t: &mut [f64; 6],
        ws: &WorkspaceConfig,
        p: &[f64; 3],
        r_bt: &Matrix3<f64>,
        horizon: f64,
    ) -> bool {
        let in_tool = self.cfg.frames.arm == Frame::Tool;
        let v_arm = Vector3::new(t[0], t[1], t[2]);
        let mut v = if in_tool { r_bt * v_arm } else { v_arm };
        let mut changed = false;
        for i in 0..3 {
            let next = p[i] + v[i] * horizon;
            if v[i] > 0.0 && next > ws.max_m[i] {
                v[i] = match ws.mode {
                    BoxMode::Zero => 0.0,
                    BoxMode::Clip if horizon > 0.0 => ((ws.max_m[i] - p[i]) / horizon).max(0.0),
                    BoxMode::Clip => 0.0,
                };
                changed = true;
            } else if v[i] < 0.0 && next < ws.min_m[i] {
                v[i] = match ws.mode {
                    BoxMode::Zero => 0.0,
                    BoxMode::Clip if horizon > 0.0 => ((ws.min_m[i] - p[i]) / horizon).min(0.0),
                    BoxMode::Clip => 0.0,
                };
                changed = true;
            }
        }
        if changed {
            let v = if in_tool { r_bt.transpose() * v } else { v };
            t[0] = v[0];
            t[1] = v[1];
            t[2] = v[2];
        }
        changed
    }

    fn fault(&mut self, source_counter: fn(&mut StreamerStats)) -> Twist<f32> {
        source_counter(&mut self.stats);
        self.vel = [0.0; 6];
        self.acc = [0.0; 6];
        self.otg.reset();
        self.last = CycleReport {
            source: Source::Fault,
            chunks_blended: 0,
            target: [0.0; 6],
            output: Twist::ZERO,
        };
        Twist::ZERO
    }

    /// One arm period: the twist to publish now, in the arm's frame. `measured` is the tool pose
    /// at `now`. Never fails: on any doubt the result is [`Twist::ZERO`].
    pub fn cycle(&mut self, now: Timestamp, measured: &ArmFeedback) -> Twist<f32> {
        self.cycle_scaled(now, measured, 1.0)
    }

    /// [`cycle`](Self::cycle) with the blended policy target multiplied by `target_scale`
    /// (clamped to `[0, 1]`; NaN counts as 0) before the frames, limits and ruckig, so a caller's
    /// decay policy (e.g. the daemon's on a control-loop overrun) stays jerk-limited. A scale of
    /// exactly 1 is bit-identical to [`cycle`](Self::cycle).
    pub fn cycle_scaled(
        &mut self,
        now: Timestamp,
        measured: &ArmFeedback,
        target_scale: f64,
    ) -> Twist<f32> {
        let target_scale = if target_scale.is_nan() {
            0.0
        } else {
            target_scale.clamp(0.0, 1.0)
        };
        self.cycle_with(now, measured, Step1::Blend(target_scale))
    }

    /// One arm period on a target the caller gives instead of the chunks: `target`
    /// `[vx, vy, vz, wx, wy, wz]` (m/s, rad/s) in the **policy frame** (`frames.policy`), as a
    /// blended chunk step would be. It goes through the same frames (calibration rotation, lever
    /// arm, policy → arm frame), target limits, workspace box, ruckig and output limits as
    /// [`cycle`](Self::cycle); a zero target brings the arm to rest within the jerk limits, a
    /// non-finite one gives the zero twist ([`Source::Fault`]). The stored chunks are neither
    /// read nor changed. Allocation-free, deterministic.
    pub fn cycle_target(
        &mut self,
        now: Timestamp,
        measured: &ArmFeedback,
        target: [f64; 6],
    ) -> Twist<f32> {
        self.cycle_with(now, measured, Step1::Direct(target))
    }

    /// The body of every cycle: feedback, step 1 as `step1` says, then steps 2–6.
    fn cycle_with(&mut self, now: Timestamp, measured: &ArmFeedback, step1: Step1) -> Twist<f32> {
        self.stats.cycles += 1;

        // Feedback.
        let mut r_bt = Matrix3::identity();
        let box_in_tool = self.cfg.workspace.is_some() && self.cfg.frames.arm == Frame::Tool;
        if self.d.needs_orientation || box_in_tool {
            let [x, y, z, w] = measured.tool_orientation_xyzw;
            let q = Quaternion::new(w, x, y, z);
            let n = q.norm();
            if !n.is_finite() || (n - 1.0).abs() > 1e-2 {
                return self.fault(|s| s.feedback_invalid_cycles += 1);
            }
            r_bt = *UnitQuaternion::from_quaternion(q)
                .to_rotation_matrix()
                .matrix();
        }
        if self.cfg.workspace.is_some() && measured.tool_position_m.iter().any(|v| !v.is_finite()) {
            return self.fault(|s| s.feedback_invalid_cycles += 1);
        }

        // 1. Blend (or the caller's target).
        let (policy_target, source, n) = match step1 {
            Step1::Blend(target_scale) => {
                let (mut policy_target, source, n) = self.blend(now.nanos());
                if target_scale != 1.0 {
                    for v in policy_target.iter_mut() {
                        *v *= target_scale;
                    }
                }
                (policy_target, source, n)
            }
            Step1::Direct(t) => (t, Source::Direct, 0),
        };
        match source {
            Source::Stalled => self.stats.stalled_cycles += 1,
            Source::Expired => self.stats.expired_cycles += 1,
            Source::NoChunk | Source::Uncovered => self.stats.idle_cycles += 1,
            Source::Direct => self.stats.direct_cycles += 1,
            Source::Fresh | Source::Fault => {}
        }

        // 2. Frames.
        let mut target = self.to_arm(&policy_target, &r_bt);

        // 3. Target limits.
        let vmax = self.cfg.limits.max_velocity;
        for i in 0..6 {
            target[i] = target[i].clamp(-vmax[i], vmax[i]);
        }
        if let Some(ws) = self.cfg.workspace {
            let h = self.d.period_s + ws.target_lookahead_s;
            if self.apply_box(&mut target, &ws, &measured.tool_position_m, &r_bt, h) {
                self.stats.workspace_target_limited_cycles += 1;
            }
        }
        if target.iter().any(|v| !v.is_finite()) {
            return self.fault(|s| s.nonfinite_cycles += 1);
        }

        // 4. Ruckig.
        let (mut vel, mut acc) = match self.otg.update(&self.vel, &self.acc, &target) {
            Ok(x) => x,
            Err(_) => return self.fault(|s| s.ruckig_errors += 1),
        };

        // 5. Output limits. Where they change ruckig's output, its state follows the command
        // (velocity as commanded, acceleration zero).
        let mut clamped = false;
        for i in 0..6 {
            let c = vel[i].clamp(-vmax[i], vmax[i]);
            if c != vel[i] {
                vel[i] = c;
                acc[i] = 0.0;
                clamped = true;
            }
        }
        if clamped {
            self.stats.velocity_clamped_cycles += 1;
        }
        if let Some(ws) = self.cfg.workspace {
            let before = vel;
            let h = self.d.period_s;
            if self.apply_box(&mut vel, &ws, &measured.tool_position_m, &r_bt, h) {
                self.stats.workspace_output_limited_cycles += 1;
                for i in 0..3 {
                    if vel[i] != before[i] {
                        acc[i] = 0.0;
                    }
                }
            }
        }

        // 6. Finite check, also of the published f32 values.
        let out = Twist::from_array(vel).to_f32();
        if vel.iter().chain(acc.iter()).any(|v| !v.is_finite()) || !out.is_finite() {
            return self.fault(|s| s.nonfinite_cycles += 1);
        }
        self.vel = vel;
        self.acc = acc;
        self.last = CycleReport {
            source,
            chunks_blended: n,
            target,
            output: out,
        };
        out
    }

    /// Ruckig's current state `(velocity, acceleration)` in the arm frame (for tests/telemetry).
    pub fn state(&self) -> ([f64; 6], [f64; 6]) {
        (self.vel, self.acc)
    }
}
