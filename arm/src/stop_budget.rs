//! The stop budget: from the configuration alone, how long after the daemon dies (SIGKILL) the
//! arm is at rest in the worst case, and whether that fits the safety deadline.
//!
//! Worst case, the daemon dies right after publishing a command, so the dead-man's age rule
//! (2 streamer periods) fires as late as possible:
//!
//! ```text
//! 2 × streamer period        the last command goes stale
//! + 1 loop period            the driver tick that notices and commands zero + Stop
//! + mock latency + 1 step    the stop takes effect in the arm
//! + braking                  fastest speed the commands allow on a base axis / its deceleration
//! + 1 loop period            the ArmState that shows the arm still
//! ```
//!
//! The commands' speed is bounded per axis of the command frame by the streamer's
//! `max_velocity`; a tool-frame command is rotated into the base frame by the arm, so on one base
//! axis it can reach the norm of the three per-axis limits (`rotated`), and never more than the
//! arm's own velocity limit.

use crate::config::{DriverConfig, MockConfig};

/// The safety deadline: SIGKILL of the daemon → the arm at rest, ms.
pub const STOP_BUDGET_MS: f64 = 100.0;

/// The braking rule of thumb per axis: `max_velocity / max_deceleration` ≤ this, ms (it keeps
/// ≈ 15 ms of [`STOP_BUDGET_MS`] for scheduling on a loaded machine).
pub const MAX_BRAKING_MS: f64 = 20.0;

/// The worst-case stop, in parts (ms).
#[derive(Debug, Clone, PartialEq)]
pub struct StopTime {
    /// The last command goes stale (2 streamer periods) and the next tick commands zero.
    pub detect_ms: f64,
    /// The mock's command latency and one integration step.
    pub latency_ms: f64,
    /// Braking from the fastest base-axis speed the commands allow, the slowest axis.
    pub braking_ms: f64,
    /// One loop period until the `ArmState` that reports the arm still.
    pub report_ms: f64,
    /// Per command axis `[vx, vy, vz, wx, wy, wz]`: `max_velocity / deceleration` of that axis,
    /// ms (the per-axis rule, [`MAX_BRAKING_MS`]).
    pub per_axis_braking_ms: [f64; 6],
}

impl StopTime {
    /// The whole worst case, ms.
    pub fn total_ms(&self) -> f64 {
        self.detect_ms + self.latency_ms + self.braking_ms + self.report_ms
    }

    /// The largest per-axis braking time, ms.
    pub fn max_per_axis_braking_ms(&self) -> f64 {
        self.per_axis_braking_ms.iter().copied().fold(0.0, f64::max)
    }
}

fn norm3(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// The worst-case stop of `mock` under `driver`, with commands bounded by `max_velocity`
/// (per command-frame axis, m/s and rad/s: the streamer's limits); `rotated`: the commands are
/// in the tool frame (rotated into the base frame by the arm).
pub fn worst_stop_time(
    driver: &DriverConfig,
    mock: &MockConfig,
    max_velocity: [f64; 6],
    rotated: bool,
) -> StopTime {
    let loop_ms = driver.loop_period_ns() as f64 * 1e-6;
    let mut braking_ms: f64 = 0.0;
    let mut per_axis = [0.0; 6];
    let parts = [
        (
            &max_velocity[..3],
            &mock.max_linear_velocity,
            &mock.max_linear_acceleration,
        ),
        (
            &max_velocity[3..],
            &mock.max_angular_velocity,
            &mock.max_angular_acceleration,
        ),
    ];
    for (k, (cmd, arm_max, decel)) in parts.into_iter().enumerate() {
        for i in 0..3 {
            let on_axis = if rotated { norm3(cmd) } else { cmd[i] };
            let speed = on_axis.min(arm_max[i]);
            braking_ms = braking_ms.max(speed / decel[i] * 1e3);
            per_axis[3 * k + i] = cmd[i].min(arm_max[i]) / decel[i] * 1e3;
        }
    }
    StopTime {
        detect_ms: 2.0 * driver.streamer_period_ms as f64 + loop_ms,
        latency_ms: mock.latency_ms as f64 + 1e3 / mock.rate_hz,
        braking_ms,
        report_ms: loop_ms,
        per_axis_braking_ms: per_axis,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adds_up_the_parts_and_takes_the_slowest_axis() {
        let d = DriverConfig::default(); // 25 ms period, 200 Hz loop
        let mut m = MockConfig {
            latency_ms: 5,
            rate_hz: 1000.0,
            max_linear_acceleration: [2.0, 2.0, 1.0],
            max_angular_acceleration: [4.0; 3],
            ..MockConfig::default()
        };
        let s = worst_stop_time(&d, &m, [0.02, 0.02, 0.02, 0.05, 0.05, 0.05], false);
        assert_eq!(s.detect_ms, 55.0);
        assert_eq!(s.latency_ms, 6.0);
        assert_eq!(s.report_ms, 5.0);
        // z linear: 0.02 m/s at 1 m/s² = 20 ms beats 0.05 rad/s at 4 rad/s² = 12.5 ms.
        assert!((s.braking_ms - 20.0).abs() < 1e-9, "{s:?}");
        assert!((s.total_ms() - 86.0).abs() < 1e-9, "{s:?}");
        assert!((s.per_axis_braking_ms[3] - 12.5).abs() < 1e-9, "{s:?}");
        // Rotated into the base frame, one axis can carry the norm: √3 × 0.02 at 1 m/s².
        let r = worst_stop_time(&d, &m, [0.02, 0.02, 0.02, 0.05, 0.05, 0.05], true);
        assert!(
            (r.braking_ms - 0.02 * 3f64.sqrt() * 1e3).abs() < 1e-9,
            "{r:?}"
        );
        assert_eq!(r.per_axis_braking_ms, s.per_axis_braking_ms);
        // The arm's own velocity limit caps what a command can ask of it.
        m.max_angular_velocity = [0.01; 3];
        let c = worst_stop_time(&d, &m, [0.0, 0.0, 0.0, 10.0, 10.0, 10.0], true);
        assert!((c.braking_ms - 2.5).abs() < 1e-9, "{c:?}");
    }

    /// The issue's numbers: 0.8 rad/s commanded, 4 rad/s² braking: 200 ms of braking alone.
    #[test]
    fn the_old_shipped_angular_limit_breaks_the_budget() {
        let m = MockConfig {
            max_angular_acceleration: [4.0; 3],
            ..MockConfig::default()
        };
        let s = worst_stop_time(
            &DriverConfig::default(),
            &m,
            [0.0, 0.0, 0.0, 0.8, 0.8, 0.8],
            false,
        );
        assert!((s.max_per_axis_braking_ms() - 200.0).abs() < 1e-9, "{s:?}");
        assert!(s.total_ms() > STOP_BUDGET_MS, "{s:?}");
    }
}
