//! The simulated arm's motion state: the tool pose and joint angles, the active set-point, the
//! kinematic limits, and the integration of a twist or joint speeds over time.

use std::collections::HashMap;
use std::time::Instant;

use awm_core::Twist;
use awm_core::euler::matrix_to_euler_xyz;
use nalgebra::{Matrix3, Rotation3, Vector3};

use super::{HARD_JOINT_SPEEDS, HARD_TWIST_ANGULAR, HARD_TWIST_LINEAR, JOINTS, SimConfig, State};
use crate::messages as wire;
use crate::units::{ReferenceFrame, deg_to_rad, rad_to_deg};

/// Integration step, s: a set-point is integrated in steps of at most this.
const STEP: f64 = 0.001;

/// The arm: pose, joints, set-point, arm state and servoing mode.
#[derive(Debug)]
pub(super) struct Arm {
    pub(super) position: [f64; 3],
    /// Tool orientation in the base frame.
    pub(super) rot: Rotation3<f64>,
    pub(super) twist: Option<(ReferenceFrame, Twist)>,
    pub(super) last_wire_twist: Option<wire::TwistCommand>,
    pub(super) joint_speeds: Option<[f64; JOINTS]>,
    pub(super) joints: [f64; JOINTS],
    pub(super) base_twist: Twist,
    pub(super) state: i32,
    pub(super) mode: i32,
    pub(super) fault_a: u32,
    /// The session whose motion this is (twist, joint speeds, or the admittance it entered):
    /// its connection timeout or its end stops it.
    pub(super) motion_owner: Option<u16>,
    /// In admittance: the wire `AdmittanceMode` (CARTESIAN only: the simulator refuses the
    /// others) and when it was entered (the hand script's time 0).
    pub(super) admittance: Option<(i32, Instant)>,
    pub(super) last_update: Instant,
    pub(super) max_lin: f64,
    pub(super) max_ang: f64,
}

impl Arm {
    /// The arm at start: `config`'s initial pose and joints, at rest, ready for single-level
    /// servoing.
    pub(super) fn new(config: &SimConfig, now: Instant) -> Self {
        Self {
            position: config.initial_pose.position,
            rot: euler_to_rot(config.initial_pose.orientation),
            twist: None,
            last_wire_twist: None,
            joint_speeds: None,
            joints: config.initial_joints.map(|j| j.rem_euclid(360.0)),
            base_twist: Twist::ZERO,
            state: wire::ArmState::ServoingReady as i32,
            mode: wire::ServoingMode::SingleLevelServoing as i32,
            fault_a: 0,
            motion_owner: None,
            admittance: None,
            last_update: now,
            max_lin: 0.0,
            max_ang: 0.0,
        }
    }
}

/// The soft limits at start: the hard limits, for every control mode but UNSPECIFIED.
pub(super) fn initial_soft_limits() -> HashMap<i32, wire::KinematicLimits> {
    let mut soft = HashMap::new();
    for m in CONTROL_MODES {
        if m != wire::ControlMode::Unspecified {
            let mut l = hard_limits();
            l.control_mode = m as i32;
            soft.insert(m as i32, l);
        }
    }
    soft
}

/// The hard limits (PROTOCOL.md 9.2), as GetKinematicHardLimits answers them.
pub(super) fn hard_limits() -> wire::KinematicLimits {
    wire::KinematicLimits {
        control_mode: 0,
        twist_linear: HARD_TWIST_LINEAR,
        twist_angular: HARD_TWIST_ANGULAR,
        joint_speed_limits: HARD_JOINT_SPEEDS.to_vec(),
        joint_acceleration_limits: Vec::new(),
    }
}

const CONTROL_MODES: [wire::ControlMode; 12] = [
    wire::ControlMode::AngularJoystick,
    wire::ControlMode::CartesianJoystick,
    wire::ControlMode::AngularTrajectory,
    wire::ControlMode::CartesianTrajectory,
    wire::ControlMode::CartesianAdmittance,
    wire::ControlMode::JointAdmittance,
    wire::ControlMode::NullSpaceAdmittance,
    wire::ControlMode::ForceControl,
    wire::ControlMode::ForceControlMotionRestricted,
    wire::ControlMode::CartesianWaypointTrajectory,
    wire::ControlMode::Idle,
    wire::ControlMode::Unspecified,
];

/// R = Rz(tz)·Ry(ty)·Rx(tx) from `[tx, ty, tz]`, rad (PROTOCOL.md 8: fixed-axis X-Y-Z angles):
/// nalgebra's roll, pitch, yaw.
fn euler_to_rot(t: [f64; 3]) -> Rotation3<f64> {
    Rotation3::from_euler_angles(t[0], t[1], t[2])
}

/// `[tx, ty, tz]` of `r` (the inverse of [`euler_to_rot`], ty in [-π/2, π/2]): awm-core's
/// [`matrix_to_euler_xyz`] (the arm driver's convention, one implementation). Not nalgebra's
/// `euler_angles`, which takes ty from an `asin` and loses precision near ty = ±π/2.
pub(super) fn rot_to_euler(r: &Rotation3<f64>) -> [f64; 3] {
    let m = r.matrix();
    let rows = [0, 1, 2].map(|i| [m[(i, 0)], m[(i, 1)], m[(i, 2)]]);
    matrix_to_euler_xyz(&rows)
}

/// Re-orthonormalises a rotation (Gram-Schmidt on the columns: x kept in direction, y made
/// orthogonal to it, z = x × y), undoing the rounding drift of many small rotation steps.
fn orthonormalise(r: &Rotation3<f64>) -> Rotation3<f64> {
    let m = r.matrix();
    let x = m.column(0).normalize();
    let y0 = m.column(1);
    let y = (y0 - x * x.dot(&y0)).normalize();
    let z = x.cross(&y);
    Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]))
}

pub(super) fn cartesian_limits(st: &State) -> (f64, f64) {
    let l = &st.soft[&(wire::ControlMode::CartesianJoystick as i32)];
    (
        f64::from(l.twist_linear),
        deg_to_rad(f64::from(l.twist_angular)),
    )
}

pub(super) fn joint_limits(st: &State) -> [f64; JOINTS] {
    let l = &st.soft[&(wire::ControlMode::AngularJoystick as i32)];
    std::array::from_fn(|i| f64::from(l.joint_speed_limits.get(i).copied().unwrap_or(0.0)))
}

/// Integrates the active set-point (or, in admittance, the scripted hand) up to `now` in steps
/// of at most 1 ms.
pub(super) fn advance(st: &mut State, now: Instant) {
    let prev = st.arm.last_update;
    let dt_total = now.saturating_duration_since(prev).as_secs_f64();
    st.arm.last_update = now;
    let (max_lin, max_ang) = cartesian_limits(st);
    let jl = joint_limits(st);
    let hand = st.hand.clone();
    let arm = &mut st.arm;
    arm.base_twist = Twist::ZERO;
    if dt_total <= 0.0 {
        return;
    }
    let steps = (dt_total / STEP).ceil().max(1.0);
    let dt = dt_total / steps;
    // Moves the tool by the base-frame twist `b` (saturated to the soft limits) for `dt`.
    let step = |arm: &mut Arm, b: Twist| {
        // Never integrate above the current soft limits, even if they were lowered.
        let b = b.saturated(max_lin, max_ang);
        for (p, v) in arm.position.iter_mut().zip(b.linear) {
            *p += v * dt;
        }
        // The step's rotation (axis × angle in the base frame, Rodrigues) applied on the left.
        arm.rot = Rotation3::from_scaled_axis(Vector3::from(b.angular) * dt) * arm.rot;
        arm.base_twist = b;
        arm.max_lin = arm.max_lin.max(b.linear_norm());
        arm.max_ang = arm.max_ang.max(rad_to_deg(b.angular_norm()));
    };
    if let Some((frame, t)) = arm.twist {
        for _ in 0..steps as u64 {
            let in_base = |v: [f64; 3]| -> [f64; 3] { (arm.rot * Vector3::from(v)).into() };
            let (v, w) = match frame {
                ReferenceFrame::Base => (t.linear, t.angular),
                ReferenceFrame::Tool => (in_base(t.linear), in_base(t.angular)),
                ReferenceFrame::Mixed => (t.linear, in_base(t.angular)),
            };
            step(
                arm,
                Twist {
                    linear: v,
                    angular: w,
                },
            );
        }
        arm.rot = orthonormalise(&arm.rot);
    } else if let (Some((_, since)), Some(hand)) = (arm.admittance, hand) {
        // The hand's twist at each step's midpoint, in the base frame.
        let t0 = prev.saturating_duration_since(since).as_secs_f64();
        for k in 0..steps as u64 {
            step(arm, hand.twist_at(t0 + (k as f64 + 0.5) * dt));
        }
        arm.rot = orthonormalise(&arm.rot);
    }
    if let Some(js) = arm.joint_speeds {
        for i in 0..JOINTS {
            let v = js[i].clamp(-jl[i], jl[i]);
            arm.joints[i] = (arm.joints[i] + v * dt_total).rem_euclid(360.0);
        }
    }
}

/// Stops every motion, admittance included (the arm holds its pose).
pub(super) fn stop_motion(arm: &mut Arm) {
    arm.admittance = None;
    arm.twist = None;
    arm.joint_speeds = None;
    arm.base_twist = Twist::ZERO;
    arm.motion_owner = None;
}

#[cfg(test)]
mod tests {
    use std::f64::consts::FRAC_PI_2;
    use std::time::Duration;

    use super::*;

    /// Angles `[tx, ty, tz]` (rad) over the range, including ty at and next to ±π/2.
    const ANGLES: [[f64; 3]; 10] = [
        [0.0, 0.0, 0.0],
        [0.3, -0.7, 2.1],
        [-3.0, 1.2, -0.4],
        [FRAC_PI_2, 0.0, FRAC_PI_2],
        [2.5, -1.5, 3.1],
        [0.4, FRAC_PI_2 - 1e-6, -1.0],
        [-1.1, -FRAC_PI_2 + 1e-7, 0.6],
        [0.7, FRAC_PI_2 - 1e-9, 2.0],
        [0.2, FRAC_PI_2, 0.0],
        [-0.9, -FRAC_PI_2, 1.3],
    ];

    /// Rz(tz)·Ry(ty)·Rx(tx) multiplied out from the three elementary rotations by hand.
    fn direct(t: [f64; 3]) -> [[f64; 3]; 3] {
        let (sx, cx) = t[0].sin_cos();
        let (sy, cy) = t[1].sin_cos();
        let (sz, cz) = t[2].sin_cos();
        let rx = [[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]];
        let ry = [[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]];
        let rz = [[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]];
        let mul = |a: [[f64; 3]; 3], b: [[f64; 3]; 3]| {
            std::array::from_fn(|i| {
                std::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum())
            })
        };
        mul(rz, mul(ry, rx))
    }

    fn assert_same_rotation(r: &Rotation3<f64>, d: [[f64; 3]; 3], tol: f64, what: &str) {
        for (i, row) in d.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                let got = r.matrix()[(i, j)];
                assert!(
                    (got - v).abs() < tol,
                    "{what}: R[{i}][{j}] = {got}, expected {v}"
                );
            }
        }
    }

    #[test]
    fn euler_to_rot_is_rz_ry_rx() {
        for t in ANGLES {
            assert_same_rotation(&euler_to_rot(t), direct(t), 1e-15, &format!("{t:?}"));
        }
    }

    #[test]
    fn rot_to_euler_inverts_euler_to_rot_up_to_the_gimbal_lock() {
        for t in ANGLES {
            let e = rot_to_euler(&euler_to_rot(t));
            if (t[1].abs() - FRAC_PI_2).abs() < 1e-12 {
                // At the lock only tx ∓ tz is defined: the angles must give the same rotation.
                assert!((e[1] - t[1]).abs() < 1e-9, "{e:?} vs {t:?}");
                assert_same_rotation(&euler_to_rot(e), direct(t), 1e-9, &format!("{t:?}"));
            } else {
                for i in 0..3 {
                    assert!((e[i] - t[i]).abs() < 1e-9, "{e:?} vs {t:?}");
                }
            }
        }
    }

    fn state_with_twist(frame: ReferenceFrame, twist: Twist, t0: Instant) -> State {
        let mut arm = Arm::new(&SimConfig::default(), t0);
        arm.twist = Some((frame, twist));
        State::new(arm)
    }

    /// A constant twist about one axis integrates to the closed form: in the base frame the
    /// rotation is applied on the left (R = Rot(ω t)·R0), in the tool frame on the right
    /// (R = R0·Rot(ω t)), and the position moves by v t in the frame's axes.
    #[test]
    fn constant_twist_integrates_to_the_closed_form() {
        let t0 = Instant::now();
        let r0 = euler_to_rot(SimConfig::default().initial_pose.orientation);
        let p0 = SimConfig::default().initial_pose.position;
        let (v, w, secs) = ([0.01, -0.02, 0.03], [0.0, 0.0, 0.5], 0.75);
        let rot_w = |a: f64| euler_to_rot([0.0, 0.0, a]);
        for frame in [ReferenceFrame::Base, ReferenceFrame::Tool] {
            let twist = Twist {
                linear: v,
                angular: w,
            };
            let mut st = state_with_twist(frame, twist, t0);
            // Uneven calls, as the housekeeping thread and requests make them.
            for ms in [1, 3, 10, 11, 250, 500, 749, 750] {
                advance(&mut st, t0 + Duration::from_millis(ms));
            }
            let (rot, dp) = match frame {
                ReferenceFrame::Base => (rot_w(w[2] * secs) * r0, v.map(|x| x * secs)),
                _ => {
                    // The tool's linear velocity turns with the tool: ∫ R0·Rz(ω s)·v ds.
                    let (s, c) = (w[2] * secs).sin_cos();
                    let k = w[2];
                    let local = [
                        (v[0] * s - v[1] * (1.0 - c)) / k,
                        (v[0] * (1.0 - c) + v[1] * s) / k,
                        v[2] * secs,
                    ];
                    (r0 * rot_w(w[2] * secs), (r0 * Vector3::from(local)).into())
                }
            };
            let want: [[f64; 3]; 3] =
                std::array::from_fn(|i| std::array::from_fn(|j| rot.matrix()[(i, j)]));
            assert_same_rotation(&st.arm.rot, want, 1e-9, &format!("{frame:?}"));
            // Each 1 ms step moves along the tool's axes at the step's start: the tool case
            // is exact only to |ω|·|v|·t·step, the base case to rounding.
            let tol = match frame {
                ReferenceFrame::Base => 1e-12,
                _ => w[2] * twist.linear_norm() * secs * STEP,
            };
            for i in 0..3 {
                let got = st.arm.position[i] - p0[i];
                assert!(
                    (got - dp[i]).abs() < tol,
                    "{frame:?}: dp[{i}] = {got}, expected {}",
                    dp[i]
                );
            }
        }
    }
}
