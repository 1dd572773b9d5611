//! The simulated arm's motion state: the tool pose and joint angles, the active set-point, the
//! kinematic limits, and the integration of a twist or joint speeds over time.

use std::collections::HashMap;
use std::time::Instant;

use super::{HARD_JOINT_SPEEDS, HARD_TWIST_ANGULAR, HARD_TWIST_LINEAR, JOINTS, SimConfig, State};
use crate::messages as wire;
use crate::units::{ReferenceFrame, Twist, deg_to_rad, rad_to_deg};

/// Integration step, s: a set-point is integrated in steps of at most this.
const STEP: f64 = 0.001;

/// The arm: pose, joints, set-point, arm state and servoing mode.
#[derive(Debug)]
pub(super) struct Arm {
    pub(super) position: [f64; 3],
    pub(super) rot: [[f64; 3]; 3],
    pub(super) twist: Option<(ReferenceFrame, Twist)>,
    pub(super) last_wire_twist: Option<wire::TwistCommand>,
    pub(super) joint_speeds: Option<[f64; JOINTS]>,
    pub(super) joints: [f64; JOINTS],
    pub(super) base_twist: Twist,
    pub(super) state: i32,
    pub(super) mode: i32,
    pub(super) fault_a: u32,
    pub(super) motion_owner: Option<u16>,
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

type Mat = [[f64; 3]; 3];

fn mat_mul(a: &Mat, b: &Mat) -> Mat {
    let mut r = [[0.0; 3]; 3];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    r
}

fn mat_vec(a: &Mat, v: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| a[i][0] * v[0] + a[i][1] * v[1] + a[i][2] * v[2])
}

/// R = Rz(tz)·Ry(ty)·Rx(tx), angles in rad.
fn euler_to_rot(t: [f64; 3]) -> Mat {
    let (sx, cx) = t[0].sin_cos();
    let (sy, cy) = t[1].sin_cos();
    let (sz, cz) = t[2].sin_cos();
    [
        [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx],
        [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx],
        [-sy, cy * sx, cy * cx],
    ]
}

pub(super) fn rot_to_euler(r: &Mat) -> [f64; 3] {
    let ty = (-r[2][0]).atan2((r[0][0] * r[0][0] + r[1][0] * r[1][0]).sqrt());
    let tx = r[2][1].atan2(r[2][2]);
    let tz = r[1][0].atan2(r[0][0]);
    [tx, ty, tz]
}

/// Rotation by the vector `w` (axis × angle, rad), Rodrigues' formula.
fn rotation(w: [f64; 3]) -> Mat {
    let theta = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
    if theta < 1e-15 {
        return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    }
    let k = w.map(|v| v / theta);
    let (s, c) = theta.sin_cos();
    let v = 1.0 - c;
    [
        [
            c + k[0] * k[0] * v,
            k[0] * k[1] * v - k[2] * s,
            k[0] * k[2] * v + k[1] * s,
        ],
        [
            k[1] * k[0] * v + k[2] * s,
            c + k[1] * k[1] * v,
            k[1] * k[2] * v - k[0] * s,
        ],
        [
            k[2] * k[0] * v - k[1] * s,
            k[2] * k[1] * v + k[0] * s,
            c + k[2] * k[2] * v,
        ],
    ]
}

/// Re-orthonormalises a rotation matrix (Gram-Schmidt on the columns).
fn orthonormalise(r: &mut Mat) {
    let col = |r: &Mat, j: usize| [r[0][j], r[1][j], r[2][j]];
    let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let unit = |a: [f64; 3]| {
        let n = dot(a, a).sqrt();
        a.map(|v| v / n)
    };
    let x = unit(col(r, 0));
    let y0 = col(r, 1);
    let d = dot(x, y0);
    let y = unit([y0[0] - d * x[0], y0[1] - d * x[1], y0[2] - d * x[2]]);
    let z = [
        x[1] * y[2] - x[2] * y[1],
        x[2] * y[0] - x[0] * y[2],
        x[0] * y[1] - x[1] * y[0],
    ];
    for i in 0..3 {
        r[i] = [x[i], y[i], z[i]];
    }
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

/// Integrates the active set-point up to `now` in steps of at most 1 ms.
pub(super) fn advance(st: &mut State, now: Instant) {
    let dt_total = now
        .saturating_duration_since(st.arm.last_update)
        .as_secs_f64();
    st.arm.last_update = now;
    let (max_lin, max_ang) = cartesian_limits(st);
    let jl = joint_limits(st);
    let arm = &mut st.arm;
    arm.base_twist = Twist::ZERO;
    if dt_total <= 0.0 {
        return;
    }
    let steps = (dt_total / STEP).ceil().max(1.0);
    let dt = dt_total / steps;
    if let Some((frame, t)) = arm.twist {
        for _ in 0..steps as u64 {
            let (v, w) = match frame {
                ReferenceFrame::Base => (t.linear, t.angular),
                ReferenceFrame::Tool => (mat_vec(&arm.rot, t.linear), mat_vec(&arm.rot, t.angular)),
                ReferenceFrame::Mixed => (t.linear, mat_vec(&arm.rot, t.angular)),
            };
            // Never integrate above the current soft limits, even if they were lowered.
            let b = Twist {
                linear: v,
                angular: w,
            }
            .saturated(max_lin, max_ang);
            for (p, v) in arm.position.iter_mut().zip(b.linear) {
                *p += v * dt;
            }
            arm.rot = mat_mul(&rotation(b.angular.map(|x| x * dt)), &arm.rot);
            arm.base_twist = b;
            arm.max_lin = arm.max_lin.max(b.linear_norm());
            arm.max_ang = arm.max_ang.max(rad_to_deg(b.angular_norm()));
        }
        orthonormalise(&mut arm.rot);
    }
    if let Some(js) = arm.joint_speeds {
        for i in 0..JOINTS {
            let v = js[i].clamp(-jl[i], jl[i]);
            arm.joints[i] = (arm.joints[i] + v * dt_total).rem_euclid(360.0);
        }
    }
}

pub(super) fn stop_motion(arm: &mut Arm) {
    arm.twist = None;
    arm.joint_speeds = None;
    arm.base_twist = Twist::ZERO;
    arm.motion_owner = None;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn euler_round_trip() {
        let t = [0.3, -0.7, 2.1];
        let e = rot_to_euler(&euler_to_rot(t));
        for i in 0..3 {
            assert!((e[i] - t[i]).abs() < 1e-12, "{e:?} vs {t:?}");
        }
    }

    #[test]
    fn rotation_about_z() {
        let r = rotation([0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        let v = mat_vec(&r, [1.0, 0.0, 0.0]);
        assert!((v[1] - 1.0).abs() < 1e-12 && v[0].abs() < 1e-12);
    }
}
