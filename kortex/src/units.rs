//! SI types used inside awm, and their conversion to and from the wire (PROTOCOL.md 9.1).
//!
//! awm works in m, m/s, rad and rad/s. Kortex sends angles in **degrees** and angular rates in
//! **deg/s**. Every conversion happens here, at the protocol boundary, and nowhere else: the
//! client's public API takes and returns only these SI types. The twist is awm's one
//! [`awm_core::Twist`]; [`twist_to_wire`] and [`twist_from_wire`] convert it here.

use awm_core::Twist;

use crate::messages as wire;

/// Degrees per radian.
pub const DEG_PER_RAD: f64 = 180.0 / std::f64::consts::PI;

/// Radians to degrees.
pub fn rad_to_deg(rad: f64) -> f64 {
    rad * DEG_PER_RAD
}

/// Degrees to radians.
pub fn deg_to_rad(deg: f64) -> f64 {
    deg / DEG_PER_RAD
}

/// Reference frame of a twist (`Common.CartesianReferenceFrame`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReferenceFrame {
    /// Translation along the base axes, rotation about the tool axes.
    Mixed,
    /// Translation and rotation in the current tool frame.
    Tool,
    /// Translation and rotation in the base frame.
    Base,
}

impl ReferenceFrame {
    /// The wire enum value.
    pub fn to_wire(self) -> wire::CartesianReferenceFrame {
        match self {
            Self::Mixed => wire::CartesianReferenceFrame::Mixed,
            Self::Tool => wire::CartesianReferenceFrame::Tool,
            Self::Base => wire::CartesianReferenceFrame::Base,
        }
    }

    /// From the wire enum value (`None` for UNSPECIFIED or unknown values).
    pub fn from_wire(v: i32) -> Option<Self> {
        match wire::CartesianReferenceFrame::try_from(v).ok()? {
            wire::CartesianReferenceFrame::Mixed => Some(Self::Mixed),
            wire::CartesianReferenceFrame::Tool => Some(Self::Tool),
            wire::CartesianReferenceFrame::Base => Some(Self::Base),
            wire::CartesianReferenceFrame::Unspecified => None,
        }
    }
}

/// The wire `Base.Twist` of an SI twist (rad/s to deg/s for the angular part, each component
/// rounded to `f32`).
pub fn twist_to_wire(t: &Twist) -> wire::Twist {
    wire::Twist {
        linear_x: t.linear[0] as f32,
        linear_y: t.linear[1] as f32,
        linear_z: t.linear[2] as f32,
        angular_x: rad_to_deg(t.angular[0]) as f32,
        angular_y: rad_to_deg(t.angular[1]) as f32,
        angular_z: rad_to_deg(t.angular[2]) as f32,
    }
}

/// The SI twist of a wire `Base.Twist` (deg/s to rad/s).
pub fn twist_from_wire(t: &wire::Twist) -> Twist {
    Twist {
        linear: [
            f64::from(t.linear_x),
            f64::from(t.linear_y),
            f64::from(t.linear_z),
        ],
        angular: [
            deg_to_rad(f64::from(t.angular_x)),
            deg_to_rad(f64::from(t.angular_y)),
            deg_to_rad(f64::from(t.angular_z)),
        ],
    }
}

/// A tool pose in the base frame: `position` in m, `orientation` as fixed-axis X-Y-Z angles in
/// rad (R = Rz(θz)·Ry(θy)·Rx(θx)).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose {
    /// Position, m.
    pub position: [f64; 3],
    /// Orientation θx, θy, θz, rad.
    pub orientation: [f64; 3],
}

impl Pose {
    /// The wire `Base.Pose` (degrees).
    pub fn to_wire(&self) -> wire::Pose {
        wire::Pose {
            x: self.position[0] as f32,
            y: self.position[1] as f32,
            z: self.position[2] as f32,
            theta_x: rad_to_deg(self.orientation[0]) as f32,
            theta_y: rad_to_deg(self.orientation[1]) as f32,
            theta_z: rad_to_deg(self.orientation[2]) as f32,
        }
    }

    /// From a wire `Base.Pose` (degrees to rad).
    pub fn from_wire(p: &wire::Pose) -> Self {
        Self {
            position: [f64::from(p.x), f64::from(p.y), f64::from(p.z)],
            orientation: [
                deg_to_rad(f64::from(p.theta_x)),
                deg_to_rad(f64::from(p.theta_y)),
                deg_to_rad(f64::from(p.theta_z)),
            ],
        }
    }
}

/// Kinematic limits in SI (from `ControlConfig.KinematicLimits`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct KinematicLimits {
    /// Control mode the limits apply to (wire enum value, 0 in the hard-limit reply).
    pub control_mode: i32,
    /// Limit on the norm of the linear twist, m/s.
    pub twist_linear: f64,
    /// Limit on the norm of the angular twist, rad/s.
    pub twist_angular: f64,
    /// Per-joint speed limits, rad/s.
    pub joint_speed: Vec<f64>,
    /// Per-joint acceleration limits, rad/s².
    pub joint_acceleration: Vec<f64>,
}

impl KinematicLimits {
    /// From the wire message (deg/s, deg/s² to rad/s, rad/s²).
    pub fn from_wire(l: &wire::KinematicLimits) -> Self {
        Self {
            control_mode: l.control_mode,
            twist_linear: f64::from(l.twist_linear),
            twist_angular: deg_to_rad(f64::from(l.twist_angular)),
            joint_speed: l
                .joint_speed_limits
                .iter()
                .map(|&v| deg_to_rad(f64::from(v)))
                .collect(),
            joint_acceleration: l
                .joint_acceleration_limits
                .iter()
                .map(|&v| deg_to_rad(f64::from(v)))
                .collect(),
        }
    }

    /// To the wire message.
    pub fn to_wire(&self) -> wire::KinematicLimits {
        wire::KinematicLimits {
            control_mode: self.control_mode,
            twist_linear: self.twist_linear as f32,
            twist_angular: rad_to_deg(self.twist_angular) as f32,
            joint_speed_limits: self
                .joint_speed
                .iter()
                .map(|&v| rad_to_deg(v) as f32)
                .collect(),
            joint_acceleration_limits: self
                .joint_acceleration
                .iter()
                .map(|&v| rad_to_deg(v) as f32)
                .collect(),
        }
    }
}

/// Cyclic feedback in SI (from `BaseCyclic.Feedback`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CyclicFeedback {
    /// The feedback's frame id.
    pub frame_id: u32,
    /// Arm state (wire enum value, see [`wire::ArmState`]).
    pub arm_state: i32,
    /// Measured tool pose.
    pub tool_pose: Pose,
    /// Commanded tool pose.
    pub commanded_tool_pose: Pose,
    /// Measured tool twist (base frame in the simulator).
    pub tool_twist: Twist,
    /// Arm fault flags, banks A and B (0 = no fault).
    pub fault_banks: [u32; 2],
    /// Joint positions, rad, in [0, 2π).
    pub joint_positions: Vec<f64>,
    /// Joint velocities, rad/s.
    pub joint_velocities: Vec<f64>,
}

impl CyclicFeedback {
    /// From the wire message (every angle deg to rad).
    pub fn from_wire(f: &wire::Feedback) -> Self {
        let b = f.base.unwrap_or_default();
        let p = |x: f32, y: f32, z: f32, tx: f32, ty: f32, tz: f32| {
            Pose::from_wire(&wire::Pose {
                x,
                y,
                z,
                theta_x: tx,
                theta_y: ty,
                theta_z: tz,
            })
        };
        Self {
            frame_id: f.frame_id,
            arm_state: b.active_state,
            tool_pose: p(
                b.tool_pose_x,
                b.tool_pose_y,
                b.tool_pose_z,
                b.tool_pose_theta_x,
                b.tool_pose_theta_y,
                b.tool_pose_theta_z,
            ),
            commanded_tool_pose: p(
                b.commanded_tool_pose_x,
                b.commanded_tool_pose_y,
                b.commanded_tool_pose_z,
                b.commanded_tool_pose_theta_x,
                b.commanded_tool_pose_theta_y,
                b.commanded_tool_pose_theta_z,
            ),
            tool_twist: twist_from_wire(&wire::Twist {
                linear_x: b.tool_twist_linear_x,
                linear_y: b.tool_twist_linear_y,
                linear_z: b.tool_twist_linear_z,
                angular_x: b.tool_twist_angular_x,
                angular_y: b.tool_twist_angular_y,
                angular_z: b.tool_twist_angular_z,
            }),
            fault_banks: [b.fault_bank_a, b.fault_bank_b],
            joint_positions: f
                .actuators
                .iter()
                .map(|a| deg_to_rad(f64::from(a.position)))
                .collect(),
            joint_velocities: f
                .actuators
                .iter()
                .map(|a| deg_to_rad(f64::from(a.velocity)))
                .collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_rad_per_second_is_28_65_deg() {
        let t = Twist {
            linear: [0.0; 3],
            angular: [0.0, 0.0, 0.5],
        };
        let w = twist_to_wire(&t);
        assert!((w.angular_z - 28.647_89).abs() < 1e-4);
        let back = twist_from_wire(&w);
        assert!((back.angular[2] - 0.5).abs() < 1e-6);
    }
}
