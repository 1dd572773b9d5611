//! The mock backend: a kinematic model of the tool, integrated at a fixed internal rate.
//!
//! * A command (twist or stop) received at `t` takes effect at `t + latency_ms`.
//! * The active set-point is converted to the base frame (a tool-frame twist with the current
//!   orientation), clamped per axis to the velocity limits, and the measured velocity follows it
//!   with at most the per-axis acceleration limit (so stopping also decelerates, like an arm).
//! * Position integrates the linear velocity, within the rigid stops (`stop_min_m` /
//!   `stop_max_m`: at one, the position rests on it and the velocity into it is zero).
//!   Orientation integrates the base-frame angular velocity with the exact quaternion
//!   exponential (`q ← exp(ω·dt/2) ⊗ q`, renormalised).
//!
//! Pure logic: time only advances through the `now` arguments, in steps of `1 / rate_hz`.

use std::collections::VecDeque;

use awm_core::{FramedTwist, Timestamp, geom};
use awm_ipc::{ArmMode, Frame};

use crate::ArmError;
use crate::backend::{Backend, BackendState};
use crate::config::MockConfig;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Setpoint {
    Twist(FramedTwist),
    Stop,
}

/// The simulated arm. See the module docs.
#[derive(Debug)]
pub struct MockBackend {
    cfg: MockConfig,
    step_ns: u64,
    latency_ns: u64,
    /// Time the model has been integrated up to (`None` until the first call).
    t: Option<Timestamp>,
    /// Commands not yet in effect: (effective time, set-point), in time order.
    pending: VecDeque<(Timestamp, Setpoint)>,
    active: Setpoint,
    position: [f64; 3],
    orientation: [f64; 4],
    vel_lin: [f64; 3],
    vel_ang: [f64; 3],
}

impl MockBackend {
    /// A mock arm at the configured initial pose, at rest. `cfg` must have passed
    /// [`MockConfig::validate`].
    pub fn new(cfg: MockConfig) -> Self {
        let step_ns = (1e9 / cfg.rate_hz).round().max(1.0) as u64;
        Self {
            step_ns,
            latency_ns: cfg.latency_ms * 1_000_000,
            t: None,
            pending: VecDeque::with_capacity(64),
            active: Setpoint::Stop,
            position: cfg.initial_position,
            orientation: geom::qnormalize(cfg.initial_orientation),
            vel_lin: [0.0; 3],
            vel_ang: [0.0; 3],
            cfg,
        }
    }

    fn start(&mut self, now: Timestamp) {
        if self.t.is_none() {
            self.t = Some(now);
        }
    }

    fn enqueue(&mut self, now: Timestamp, sp: Setpoint) {
        self.start(now);
        self.advance(now);
        self.pending.push_back((now.add_nanos(self.latency_ns), sp));
    }

    /// Integrates in fixed steps up to `now` (the model time stays ≤ `now`).
    fn advance(&mut self, now: Timestamp) {
        let Some(mut t) = self.t else { return };
        while t.add_nanos(self.step_ns) <= now {
            // A command effective at `eff` governs the steps starting at or after `eff`.
            while let Some(&(eff, sp)) = self.pending.front() {
                if eff > t {
                    break;
                }
                self.active = sp;
                self.pending.pop_front();
            }
            self.step();
            t = t.add_nanos(self.step_ns);
        }
        self.t = Some(t);
    }

    fn step(&mut self) {
        let dt = self.step_ns as f64 * 1e-9;
        let (target_lin, target_ang) = match self.active {
            Setpoint::Stop => ([0.0; 3], [0.0; 3]),
            Setpoint::Twist(tw) => {
                let base = match tw.frame {
                    Frame::Base => tw.twist,
                    Frame::Tool => tw.twist.rotated(self.orientation),
                };
                (base.linear, base.angular)
            }
        };
        for i in 0..3 {
            self.vel_lin[i] = approach(
                self.vel_lin[i],
                target_lin[i].clamp(
                    -self.cfg.max_linear_velocity[i],
                    self.cfg.max_linear_velocity[i],
                ),
                self.cfg.max_linear_acceleration[i] * dt,
            );
            self.vel_ang[i] = approach(
                self.vel_ang[i],
                target_ang[i].clamp(
                    -self.cfg.max_angular_velocity[i],
                    self.cfg.max_angular_velocity[i],
                ),
                self.cfg.max_angular_acceleration[i] * dt,
            );
            self.position[i] += self.vel_lin[i] * dt;
            // A rigid stop: the tool rests against it, not moving along that axis.
            let (lo, hi) = (self.cfg.stop_min_m[i], self.cfg.stop_max_m[i]);
            if self.position[i] > hi {
                self.position[i] = hi;
                self.vel_lin[i] = self.vel_lin[i].min(0.0);
            } else if self.position[i] < lo {
                self.position[i] = lo;
                self.vel_lin[i] = self.vel_lin[i].max(0.0);
            }
        }
        let rotvec = geom::scale(self.vel_ang, dt);
        self.orientation =
            geom::qnormalize(geom::qmul(geom::quat_from_rotvec(rotvec), self.orientation));
    }

    /// The time the model has been integrated up to.
    pub fn model_time(&self) -> Option<Timestamp> {
        self.t
    }
}

impl Backend for MockBackend {
    fn name(&self) -> &'static str {
        "mock"
    }

    fn send_twist(&mut self, now: Timestamp, twist: FramedTwist) -> Result<(), ArmError> {
        if !twist.twist.is_finite() {
            return Err(ArmError::Backend {
                backend: "mock",
                op: "send_twist",
                why: "non-finite twist component".to_string(),
            });
        }
        self.enqueue(now, Setpoint::Twist(twist));
        Ok(())
    }

    fn stop(&mut self, now: Timestamp) -> Result<(), ArmError> {
        self.enqueue(now, Setpoint::Stop);
        Ok(())
    }

    fn read_state(&mut self, now: Timestamp) -> Result<BackendState, ArmError> {
        self.start(now);
        self.advance(now);
        let (active_setpoint, mode) = match self.active {
            Setpoint::Stop => (FramedTwist::ZERO, ArmMode::Idle),
            Setpoint::Twist(tw) => (tw, ArmMode::Velocity),
        };
        Ok(BackendState {
            timestamp: self.t.unwrap_or(now),
            position: self.position,
            orientation: self.orientation,
            twist_linear: self.vel_lin,
            twist_angular: self.vel_ang,
            active_setpoint,
            mode,
            fault_flags: 0,
            connected_since: Some(Timestamp(0)),
        })
    }
}

/// Moves `v` towards `target` by at most `max_dv`; lands exactly on `target` when within reach.
fn approach(v: f64, target: f64, max_dv: f64) -> f64 {
    let d = target - v;
    if d.abs() <= max_dv {
        target
    } else {
        v + max_dv.copysign(d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn cfg() -> MockConfig {
        MockConfig {
            rate_hz: 1000.0,
            latency_ms: 10,
            max_linear_velocity: [0.1, 0.1, 0.1],
            max_angular_velocity: [1.0, 1.0, 1.0],
            max_linear_acceleration: [1.0, 1.0, 1.0],
            max_angular_acceleration: [10.0, 10.0, 10.0],
            initial_position: [0.0; 3],
            ..MockConfig::default()
        }
    }

    fn tw(linear: [f64; 3], angular: [f64; 3], frame: Frame) -> FramedTwist {
        awm_core::Twist { linear, angular }.in_frame(frame)
    }

    #[test]
    fn latency_then_acceleration_limit_then_velocity_limit() {
        let mut m = MockBackend::new(cfg());
        let t0 = Timestamp(1_000 * MS);
        m.send_twist(t0, tw([0.5, -0.05, 0.0], [0.0; 3], Frame::Base))
            .unwrap();
        // Nothing happens during the 10 ms latency.
        let s = m.read_state(t0.add_nanos(10 * MS)).unwrap();
        assert!(s.is_still(), "{s:?}");
        assert_eq!(s.position, [0.0; 3]);
        // At 30 ms: 20 ms of acceleration at 1 m/s² → 0.02 m/s on both axes.
        let s = m.read_state(t0.add_nanos(30 * MS)).unwrap();
        assert!((s.twist_linear[0] - 0.020).abs() < 1e-9, "{s:?}");
        assert!((s.twist_linear[1] + 0.020).abs() < 1e-9, "{s:?}");
        // Long after: x clamped to the 0.1 m/s limit, y at its commanded -0.05.
        let s = m.read_state(t0.add_nanos(1_000 * MS)).unwrap();
        assert_eq!(s.twist_linear, [0.1, -0.05, 0.0]);
        assert_eq!(s.mode, ArmMode::Velocity);
        // Position ≈ integral of the ramp + plateau.
        let expected_x = 0.1 * (0.990 - 0.1) + 0.5 * 0.1 * 0.1;
        assert!(
            (s.position[0] - expected_x).abs() < 1e-3,
            "{}",
            s.position[0]
        );
    }

    #[test]
    fn stop_decelerates_after_latency_and_lands_exactly_on_zero() {
        let mut m = MockBackend::new(cfg());
        let t0 = Timestamp(0);
        m.send_twist(t0, tw([0.05, 0.0, 0.0], [0.0; 3], Frame::Base))
            .unwrap();
        let s = m.read_state(t0.add_nanos(500 * MS)).unwrap();
        assert_eq!(s.twist_linear[0], 0.05);
        m.stop(t0.add_nanos(500 * MS)).unwrap();
        let s = m.read_state(t0.add_nanos(510 * MS)).unwrap();
        assert_eq!(s.twist_linear[0], 0.05, "still moving during the latency");
        // 0.05 m/s at 1 m/s² → 50 ms of deceleration.
        let s = m.read_state(t0.add_nanos(540 * MS)).unwrap();
        assert!(s.twist_linear[0] > 0.0);
        let s = m.read_state(t0.add_nanos(561 * MS)).unwrap();
        assert!(s.is_still(), "{s:?}");
        assert_eq!(s.mode, ArmMode::Idle);
    }

    #[test]
    fn a_rigid_stop_holds_the_tool_while_it_pushes_and_lets_it_back_at_once() {
        let mut c = cfg();
        c.latency_ms = 0;
        c.stop_max_m = [0.02, f64::INFINITY, f64::INFINITY];
        c.stop_min_m = [f64::NEG_INFINITY, -0.01, f64::NEG_INFINITY];
        let mut m = MockBackend::new(c);
        let t0 = Timestamp(0);
        // Push +x into the stop at 2 cm for a second, sliding -y into the other at -1 cm.
        m.send_twist(t0, tw([0.05, -0.02, 0.01], [0.0; 3], Frame::Base))
            .unwrap();
        let s = m.read_state(t0.add_nanos(1_000 * MS)).unwrap();
        assert_eq!(s.position[0], 0.02, "resting on the stop");
        assert_eq!(s.position[1], -0.01);
        assert_eq!(s.twist_linear[0], 0.0, "no velocity into the stop");
        assert_eq!(s.twist_linear[1], 0.0);
        assert!(
            (s.twist_linear[2] - 0.01).abs() < 1e-12,
            "the free axis moves"
        );
        assert!(s.position[2] > 0.009, "{s:?}");
        // Backing off moves at once: no pushed-in travel to undo first.
        m.send_twist(
            t0.add_nanos(1_000 * MS),
            tw([-0.05, 0.0, 0.0], [0.0; 3], Frame::Base),
        )
        .unwrap();
        let s = m.read_state(t0.add_nanos(1_010 * MS)).unwrap();
        assert!(s.position[0] < 0.02, "{s:?}");
        assert!(s.twist_linear[0] < 0.0, "{s:?}");
    }

    #[test]
    fn angular_velocity_integrates_into_the_quaternion() {
        let mut c = cfg();
        c.latency_ms = 0;
        c.max_angular_acceleration = [1e6; 3];
        c.max_angular_velocity = [2.0; 3];
        let mut m = MockBackend::new(c);
        let w = std::f64::consts::FRAC_PI_2; // 90°/s about z
        m.send_twist(Timestamp(0), tw([0.0; 3], [0.0, 0.0, w], Frame::Base))
            .unwrap();
        let s = m.read_state(Timestamp(1_000 * MS)).unwrap();
        let h = std::f64::consts::FRAC_PI_4;
        let expect = [0.0, 0.0, h.sin(), h.cos()];
        for (got, want) in s.orientation.iter().zip(expect) {
            assert!((got - want).abs() < 2e-3, "{:?}", s.orientation);
        }
        let n: f64 = s.orientation.iter().map(|x| x * x).sum();
        assert!((n - 1.0).abs() < 1e-12);
    }

    #[test]
    fn tool_frame_twist_is_rotated_into_the_base_frame() {
        let mut c = cfg();
        c.latency_ms = 0;
        c.max_linear_acceleration = [1e6; 3];
        // Tool rotated 90° about base z: tool x = base y.
        let h = std::f64::consts::FRAC_PI_4;
        c.initial_orientation = [0.0, 0.0, h.sin(), h.cos()];
        let mut m = MockBackend::new(c);
        m.send_twist(Timestamp(0), tw([0.05, 0.0, 0.0], [0.0; 3], Frame::Tool))
            .unwrap();
        let s = m.read_state(Timestamp(100 * MS)).unwrap();
        assert!(s.twist_linear[0].abs() < 1e-12);
        assert!((s.twist_linear[1] - 0.05).abs() < 1e-12);
    }

    #[test]
    fn non_finite_twist_is_refused() {
        let mut m = MockBackend::new(cfg());
        let e = m
            .send_twist(
                Timestamp(0),
                tw([f64::NAN, 0.0, 0.0], [0.0; 3], Frame::Base),
            )
            .unwrap_err();
        assert!(e.to_string().contains("mock"), "{e}");
    }
}
