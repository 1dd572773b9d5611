//! Protobuf messages, written by hand from PROTOCOL.md section 8 (no protoc, no prost-build).
//!
//! These are **wire** types: angles in degrees, angular rates in deg/s, exactly as the arm sends
//! them. The rest of awm uses the SI types of [`crate::units`]; conversion happens there.
//!
//! Field declaration order equals field-number order, so prost writes the canonical form of
//! PROTOCOL.md section 2.3 (fields in number order, proto3 defaults omitted).

#![allow(missing_docs)]

// ---------------------------------------------------------------- Kinova.Api (errors)

/// `Kinova.Api.Error`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct ErrorInfo {
    #[prost(uint32, tag = "1")]
    pub error_code: u32,
    #[prost(uint32, tag = "2")]
    pub error_sub_code: u32,
    #[prost(string, tag = "3")]
    pub error_sub_string: String,
}

// ---------------------------------------------------------------- Common

/// `Common.Empty`.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct Empty {}

/// `Common.NotificationType`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
#[repr(i32)]
pub enum NotificationType {
    Unspecified = 0,
    Threshold = 1,
    FixRate = 2,
    Event = 3,
}

/// `Common.NotificationOptions`.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct NotificationOptions {
    #[prost(enumeration = "NotificationType", tag = "1")]
    pub r#type: i32,
    #[prost(uint32, tag = "2")]
    pub rate_m_sec: u32,
    #[prost(float, tag = "3")]
    pub threshold_value: f32,
}

/// `Common.NotificationHandle`.
#[derive(Clone, Copy, PartialEq, Eq, prost::Message)]
pub struct NotificationHandle {
    #[prost(uint32, tag = "1")]
    pub identifier: u32,
}

/// `Common.Timestamp`.
#[derive(Clone, Copy, PartialEq, Eq, prost::Message)]
pub struct Timestamp {
    #[prost(uint32, tag = "1")]
    pub sec: u32,
    #[prost(uint32, tag = "2")]
    pub usec: u32,
}

/// `Common.UserProfileHandle`.
#[derive(Clone, Copy, PartialEq, Eq, prost::Message)]
pub struct UserProfileHandle {
    #[prost(uint32, tag = "1")]
    pub identifier: u32,
    #[prost(fixed32, tag = "2")]
    pub permission: u32,
}

/// `Common.Connection`.
#[derive(Clone, PartialEq, Eq, prost::Message)]
pub struct Connection {
    #[prost(message, optional, tag = "1")]
    pub user_handle: Option<UserProfileHandle>,
    #[prost(string, tag = "2")]
    pub connection_information: String,
    #[prost(uint32, tag = "3")]
    pub connection_identifier: u32,
}

/// `Common.CartesianReferenceFrame`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
#[repr(i32)]
pub enum CartesianReferenceFrame {
    Unspecified = 0,
    /// Translation along base axes, rotation about tool axes.
    Mixed = 1,
    /// Translation and rotation in the tool frame.
    Tool = 2,
    /// Translation and rotation in the base frame.
    Base = 3,
}

/// `Common.ArmState`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
#[repr(i32)]
pub enum ArmState {
    Unspecified = 0,
    BaseInitialization = 1,
    Idle = 2,
    Initialization = 3,
    InFault = 4,
    Maintenance = 5,
    ServoingLowLevel = 6,
    ServoingReady = 7,
    ServoingPlayingSequence = 8,
    ServoingManuallyControlled = 9,
    BrakeReleasing = 10,
    Reserved = 255,
}

// ---------------------------------------------------------------- Session

/// `Session.CreateSessionInfo`. Note the field order: password is field 3.
#[derive(Clone, PartialEq, Eq, prost::Message)]
pub struct CreateSessionInfo {
    #[prost(string, tag = "1")]
    pub username: String,
    #[prost(uint32, tag = "2")]
    pub session_inactivity_timeout: u32,
    #[prost(string, tag = "3")]
    pub password: String,
    #[prost(uint32, tag = "4")]
    pub connection_inactivity_timeout: u32,
}

/// `Session.ConnectionList`.
#[derive(Clone, PartialEq, Eq, prost::Message)]
pub struct ConnectionList {
    #[prost(message, repeated, tag = "1")]
    pub connection: Vec<Connection>,
}

// ---------------------------------------------------------------- Base

/// `Base.Twist`: m/s and **deg/s**.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct Twist {
    #[prost(float, tag = "1")]
    pub linear_x: f32,
    #[prost(float, tag = "2")]
    pub linear_y: f32,
    #[prost(float, tag = "3")]
    pub linear_z: f32,
    #[prost(float, tag = "4")]
    pub angular_x: f32,
    #[prost(float, tag = "5")]
    pub angular_y: f32,
    #[prost(float, tag = "6")]
    pub angular_z: f32,
}

/// `Base.TwistCommand`.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct TwistCommand {
    #[prost(enumeration = "CartesianReferenceFrame", tag = "1")]
    pub reference_frame: i32,
    #[prost(message, optional, tag = "2")]
    pub twist: Option<Twist>,
    /// Not implemented by the arm: send 0.
    #[prost(uint32, tag = "3")]
    pub duration: u32,
}

/// `Base.Pose`: m and **deg** (fixed-axis X-Y-Z, R = Rz·Ry·Rx).
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct Pose {
    #[prost(float, tag = "1")]
    pub x: f32,
    #[prost(float, tag = "2")]
    pub y: f32,
    #[prost(float, tag = "3")]
    pub z: f32,
    #[prost(float, tag = "4")]
    pub theta_x: f32,
    #[prost(float, tag = "5")]
    pub theta_y: f32,
    #[prost(float, tag = "6")]
    pub theta_z: f32,
}

/// `Base.JointSpeed`: deg/s.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct JointSpeed {
    #[prost(uint32, tag = "1")]
    pub joint_identifier: u32,
    #[prost(float, tag = "2")]
    pub value: f32,
    #[prost(uint32, tag = "3")]
    pub duration: u32,
}

/// `Base.JointSpeeds`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct JointSpeeds {
    #[prost(message, repeated, tag = "1")]
    pub joint_speeds: Vec<JointSpeed>,
    #[prost(uint32, tag = "2")]
    pub duration: u32,
}

/// `Base.JointAngle`: deg.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct JointAngle {
    #[prost(uint32, tag = "1")]
    pub joint_identifier: u32,
    #[prost(float, tag = "2")]
    pub value: f32,
}

/// `Base.JointAngles`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct JointAngles {
    #[prost(message, repeated, tag = "1")]
    pub joint_angles: Vec<JointAngle>,
}

/// `Base.ActuatorInformation`.
#[derive(Clone, Copy, PartialEq, Eq, prost::Message)]
pub struct ActuatorInformation {
    #[prost(uint32, tag = "1")]
    pub count: u32,
}

/// `Base.ServoingMode`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
#[repr(i32)]
pub enum ServoingMode {
    Unspecified = 0,
    SingleLevelServoing = 2,
    LowLevelServoing = 3,
    BypassServoing = 4,
}

/// `Base.ServoingModeInformation`.
#[derive(Clone, Copy, PartialEq, Eq, prost::Message)]
pub struct ServoingModeInformation {
    #[prost(enumeration = "ServoingMode", tag = "1")]
    pub servoing_mode: i32,
}

/// `Base.ArmStateInformation`.
#[derive(Clone, PartialEq, Eq, prost::Message)]
pub struct ArmStateInformation {
    #[prost(enumeration = "ArmState", tag = "1")]
    pub active_state: i32,
    #[prost(message, optional, tag = "2")]
    pub connection: Option<Connection>,
}

/// `Base.ArmStateNotification`.
#[derive(Clone, PartialEq, Eq, prost::Message)]
pub struct ArmStateNotification {
    #[prost(enumeration = "ArmState", tag = "1")]
    pub active_state: i32,
    #[prost(message, optional, tag = "2")]
    pub timestamp: Option<Timestamp>,
    #[prost(message, optional, tag = "3")]
    pub connection: Option<Connection>,
}

/// `Base.ServoingModeNotification`.
#[derive(Clone, PartialEq, Eq, prost::Message)]
pub struct ServoingModeNotification {
    #[prost(enumeration = "ServoingMode", tag = "1")]
    pub servoing_mode: i32,
    #[prost(message, optional, tag = "2")]
    pub timestamp: Option<Timestamp>,
    #[prost(message, optional, tag = "3")]
    pub user_handle: Option<UserProfileHandle>,
    #[prost(message, optional, tag = "4")]
    pub connection: Option<Connection>,
}

/// `Base.AdmittanceMode` (PROTOCOL.md section 12).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
#[repr(i32)]
pub enum AdmittanceMode {
    /// `UNSPECIFIED_ADMITTANCE_MODE`: leaves admittance.
    Unspecified = 0,
    Cartesian = 1,
    Joint = 2,
    NullSpace = 3,
}

/// `Base.Admittance`, the request of `Base.SetAdmittance`.
#[derive(Clone, Copy, PartialEq, Eq, prost::Message)]
pub struct Admittance {
    #[prost(enumeration = "AdmittanceMode", tag = "1")]
    pub admittance_mode: i32,
}

// ---------------------------------------------------------------- BaseCyclic

/// `BaseCyclic.ActuatorCommand`.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct ActuatorCommand {
    #[prost(fixed32, tag = "1")]
    pub command_id: u32,
    #[prost(fixed32, tag = "2")]
    pub flags: u32,
    #[prost(float, tag = "3")]
    pub position: f32,
    #[prost(float, tag = "4")]
    pub velocity: f32,
    #[prost(float, tag = "5")]
    pub torque_joint: f32,
    #[prost(float, tag = "6")]
    pub current_motor: f32,
}

/// `BaseCyclic.Command` (the `interconnect` field 3 is left unset and skipped when read).
#[derive(Clone, PartialEq, prost::Message)]
pub struct CyclicCommand {
    #[prost(fixed32, tag = "1")]
    pub frame_id: u32,
    #[prost(message, repeated, tag = "2")]
    pub actuators: Vec<ActuatorCommand>,
}

/// `BaseCyclic.BaseFeedback`, all 40 fields.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct BaseFeedback {
    #[prost(uint32, tag = "1")]
    pub active_state_connection_identifier: u32,
    #[prost(enumeration = "ArmState", tag = "2")]
    pub active_state: i32,
    #[prost(float, tag = "3")]
    pub arm_voltage: f32,
    #[prost(float, tag = "4")]
    pub arm_current: f32,
    #[prost(float, tag = "5")]
    pub temperature_cpu: f32,
    #[prost(float, tag = "6")]
    pub temperature_ambient: f32,
    #[prost(float, tag = "7")]
    pub imu_acceleration_x: f32,
    #[prost(float, tag = "8")]
    pub imu_acceleration_y: f32,
    #[prost(float, tag = "9")]
    pub imu_acceleration_z: f32,
    #[prost(float, tag = "10")]
    pub imu_angular_velocity_x: f32,
    #[prost(float, tag = "11")]
    pub imu_angular_velocity_y: f32,
    #[prost(float, tag = "12")]
    pub imu_angular_velocity_z: f32,
    #[prost(float, tag = "13")]
    pub tool_pose_x: f32,
    #[prost(float, tag = "14")]
    pub tool_pose_y: f32,
    #[prost(float, tag = "15")]
    pub tool_pose_z: f32,
    #[prost(float, tag = "16")]
    pub tool_pose_theta_x: f32,
    #[prost(float, tag = "17")]
    pub tool_pose_theta_y: f32,
    #[prost(float, tag = "18")]
    pub tool_pose_theta_z: f32,
    #[prost(float, tag = "19")]
    pub tool_twist_linear_x: f32,
    #[prost(float, tag = "20")]
    pub tool_twist_linear_y: f32,
    #[prost(float, tag = "21")]
    pub tool_twist_linear_z: f32,
    #[prost(float, tag = "22")]
    pub tool_twist_angular_x: f32,
    #[prost(float, tag = "23")]
    pub tool_twist_angular_y: f32,
    #[prost(float, tag = "24")]
    pub tool_twist_angular_z: f32,
    #[prost(float, tag = "25")]
    pub tool_external_wrench_force_x: f32,
    #[prost(float, tag = "26")]
    pub tool_external_wrench_force_y: f32,
    #[prost(float, tag = "27")]
    pub tool_external_wrench_force_z: f32,
    #[prost(float, tag = "28")]
    pub tool_external_wrench_torque_x: f32,
    #[prost(float, tag = "29")]
    pub tool_external_wrench_torque_y: f32,
    #[prost(float, tag = "30")]
    pub tool_external_wrench_torque_z: f32,
    #[prost(fixed32, tag = "31")]
    pub fault_bank_a: u32,
    #[prost(fixed32, tag = "32")]
    pub fault_bank_b: u32,
    #[prost(fixed32, tag = "33")]
    pub warning_bank_a: u32,
    #[prost(fixed32, tag = "34")]
    pub warning_bank_b: u32,
    #[prost(float, tag = "35")]
    pub commanded_tool_pose_x: f32,
    #[prost(float, tag = "36")]
    pub commanded_tool_pose_y: f32,
    #[prost(float, tag = "37")]
    pub commanded_tool_pose_z: f32,
    #[prost(float, tag = "38")]
    pub commanded_tool_pose_theta_x: f32,
    #[prost(float, tag = "39")]
    pub commanded_tool_pose_theta_y: f32,
    #[prost(float, tag = "40")]
    pub commanded_tool_pose_theta_z: f32,
}

/// `BaseCyclic.ActuatorFeedback`.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct ActuatorFeedback {
    #[prost(fixed32, tag = "1")]
    pub command_id: u32,
    #[prost(fixed32, tag = "2")]
    pub status_flags: u32,
    #[prost(fixed32, tag = "3")]
    pub jitter_comm: u32,
    #[prost(float, tag = "4")]
    pub position: f32,
    #[prost(float, tag = "5")]
    pub velocity: f32,
    #[prost(float, tag = "6")]
    pub torque: f32,
    #[prost(float, tag = "7")]
    pub current_motor: f32,
    #[prost(float, tag = "8")]
    pub voltage: f32,
    #[prost(float, tag = "9")]
    pub temperature_motor: f32,
    #[prost(float, tag = "10")]
    pub temperature_core: f32,
    #[prost(fixed32, tag = "11")]
    pub fault_bank_a: u32,
    #[prost(fixed32, tag = "12")]
    pub fault_bank_b: u32,
    #[prost(fixed32, tag = "13")]
    pub warning_bank_a: u32,
    #[prost(fixed32, tag = "14")]
    pub warning_bank_b: u32,
}

/// `BaseCyclic.Feedback` (the `interconnect` field 4 is not produced and skipped when read).
#[derive(Clone, PartialEq, prost::Message)]
pub struct Feedback {
    #[prost(fixed32, tag = "1")]
    pub frame_id: u32,
    #[prost(message, optional, tag = "2")]
    pub base: Option<BaseFeedback>,
    #[prost(message, repeated, tag = "3")]
    pub actuators: Vec<ActuatorFeedback>,
}

// ---------------------------------------------------------------- ControlConfig

/// `ControlConfig.ControlMode`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, prost::Enumeration)]
#[repr(i32)]
pub enum ControlMode {
    Unspecified = 0,
    AngularJoystick = 1,
    CartesianJoystick = 2,
    AngularTrajectory = 4,
    CartesianTrajectory = 5,
    CartesianAdmittance = 6,
    JointAdmittance = 7,
    NullSpaceAdmittance = 8,
    ForceControl = 10,
    ForceControlMotionRestricted = 11,
    CartesianWaypointTrajectory = 12,
    Idle = 13,
}

/// `ControlConfig.KinematicLimits`: m/s, **deg/s**, deg/s².
#[derive(Clone, PartialEq, prost::Message)]
pub struct KinematicLimits {
    #[prost(enumeration = "ControlMode", tag = "1")]
    pub control_mode: i32,
    #[prost(float, tag = "2")]
    pub twist_linear: f32,
    #[prost(float, tag = "3")]
    pub twist_angular: f32,
    #[prost(float, repeated, tag = "4")]
    pub joint_speed_limits: Vec<f32>,
    #[prost(float, repeated, tag = "5")]
    pub joint_acceleration_limits: Vec<f32>,
}

/// `ControlConfig.KinematicLimitsList`.
#[derive(Clone, PartialEq, prost::Message)]
pub struct KinematicLimitsList {
    #[prost(message, repeated, tag = "1")]
    pub kinematic_limits_list: Vec<KinematicLimits>,
}

/// `ControlConfig.TwistLinearSoftLimit`: m/s.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct TwistLinearSoftLimit {
    #[prost(enumeration = "ControlMode", tag = "1")]
    pub control_mode: i32,
    #[prost(float, tag = "2")]
    pub twist_linear_soft_limit: f32,
}

/// `ControlConfig.TwistAngularSoftLimit`: **deg/s**.
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct TwistAngularSoftLimit {
    #[prost(enumeration = "ControlMode", tag = "1")]
    pub control_mode: i32,
    #[prost(float, tag = "2")]
    pub twist_angular_soft_limit: f32,
}

/// `ControlConfig.ControlModeInformation`.
#[derive(Clone, Copy, PartialEq, Eq, prost::Message)]
pub struct ControlModeInformation {
    #[prost(enumeration = "ControlMode", tag = "1")]
    pub control_mode: i32,
}
