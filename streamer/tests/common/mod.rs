//! Shared test helpers.
#![allow(dead_code)]

use awm_core::Timestamp;
use awm_streamer::*;

pub const MS: u64 = 1_000_000;
/// The 40 Hz period.
pub const PERIOD_NS: u64 = 25 * MS;

/// Base → base, identity calibration, generous limits (targets pass unclamped), no box.
pub fn plain() -> StreamerConfig {
    let mut c = StreamerConfig::kinova_default();
    c.frames.policy = Frame::Base;
    c.frames.arm = Frame::Base;
    c.limits.max_velocity = [10.0; 6];
    c.limits.max_acceleration = [50.0; 6];
    c.limits.max_jerk = [500.0; 6];
    c.stall.stale_after_ms = 150.0;
    c.stall.max_age_ms = 800.0;
    c.stall.on_stall = OnStall::HoldLast;
    c
}

/// A chunk whose step `k` is `f(k)` on every axis `i` scaled by `(i + 1)`.
pub fn chunk(f: impl Fn(usize) -> f32) -> [[f32; 6]; 16] {
    let mut c = [[0.0; 6]; 16];
    for (k, row) in c.iter_mut().enumerate() {
        for (i, v) in row.iter_mut().enumerate() {
            *v = f(k) * (i as f32 + 1.0);
        }
    }
    c
}

/// A constant chunk.
pub fn constant(v: [f32; 6]) -> [[f32; 6]; 16] {
    [v; 16]
}

pub fn t(ns: u64) -> Timestamp {
    Timestamp(ns)
}

/// Quaternion `[x, y, z, w]` of a rotation by `angle` about unit `axis`.
pub fn quat(axis: [f64; 3], angle: f64) -> [f64; 4] {
    let (s, c) = (angle / 2.0).sin_cos();
    [axis[0] * s, axis[1] * s, axis[2] * s, c]
}

/// Tiny deterministic PRNG (xorshift64*), values in [-1, 1).
pub struct Rng(pub u64);
impl Rng {
    pub fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        let x = self.0.wrapping_mul(0x2545_F491_4F6C_DD1D);
        (x >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }
}
