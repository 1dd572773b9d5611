//! Numeric facts of the protocol: service and RPC identifiers (as function uids), frame types,
//! error codes and sub-codes (PROTOCOL.md sections 2.2, 5 and 7).

/// Service ids (PROTOCOL.md section 7).
pub mod service {
    /// Session service.
    pub const SESSION: u16 = 1;
    /// Base service.
    pub const BASE: u16 = 2;
    /// BaseCyclic service.
    pub const BASE_CYCLIC: u16 = 3;
    /// ControlConfig service.
    pub const CONTROL_CONFIG: u16 = 16;
}

/// Builds a function uid, `(service_id << 16) | rpc_id`.
pub const fn uid(service: u16, rpc: u16) -> u32 {
    ((service as u32) << 16) | rpc as u32
}

/// Function uids of every RPC this crate knows (PROTOCOL.md section 7).
pub mod rpc {
    use super::{service::*, uid};

    /// Session.CreateSession.
    pub const CREATE_SESSION: u32 = uid(SESSION, 1);
    /// Session.CloseSession.
    pub const CLOSE_SESSION: u32 = uid(SESSION, 2);
    /// Session.KeepAlive.
    pub const KEEP_ALIVE: u32 = uid(SESSION, 3);
    /// Session.GetConnections.
    pub const GET_CONNECTIONS: u32 = uid(SESSION, 4);

    /// Base.SendTwistCommand.
    pub const SEND_TWIST_COMMAND: u32 = uid(BASE, 121);
    /// Base.Stop.
    pub const STOP: u32 = uid(BASE, 112);
    /// Base.ApplyEmergencyStop.
    pub const APPLY_EMERGENCY_STOP: u32 = uid(BASE, 145);
    /// Base.ClearFaults.
    pub const CLEAR_FAULTS: u32 = uid(BASE, 146);
    /// Base.SetAdmittance (PROTOCOL.md section 12).
    pub const SET_ADMITTANCE: u32 = uid(BASE, 139);
    /// Base.SetServoingMode.
    pub const SET_SERVOING_MODE: u32 = uid(BASE, 152);
    /// Base.GetServoingMode.
    pub const GET_SERVOING_MODE: u32 = uid(BASE, 153);
    /// Base.GetMeasuredCartesianPose.
    pub const GET_MEASURED_CARTESIAN_POSE: u32 = uid(BASE, 115);
    /// Base.GetArmState.
    pub const GET_ARM_STATE: u32 = uid(BASE, 175);
    /// Base.SendJointSpeedsCommand.
    pub const SEND_JOINT_SPEEDS_COMMAND: u32 = uid(BASE, 132);
    /// Base.ActionTopic (OnNotificationActionTopic).
    pub const ACTION_TOPIC: u32 = uid(BASE, 106);
    /// Base.ArmStateTopic (OnNotificationArmStateTopic).
    pub const ARM_STATE_TOPIC: u32 = uid(BASE, 176);
    /// Base.ServoingModeTopic (OnNotificationServoingModeTopic).
    pub const SERVOING_MODE_TOPIC: u32 = uid(BASE, 154);
    /// Base.Unsubscribe.
    pub const BASE_UNSUBSCRIBE: u32 = uid(BASE, 97);
    /// Base.GetMeasuredJointAngles.
    pub const GET_MEASURED_JOINT_ANGLES: u32 = uid(BASE, 126);
    /// Base.GetActuatorCount.
    pub const GET_ACTUATOR_COUNT: u32 = uid(BASE, 171);
    /// Base.GetAvailableWifi: not served by the simulator (test vector V4).
    pub const GET_AVAILABLE_WIFI: u32 = uid(BASE, 63);

    /// BaseCyclic.Refresh.
    pub const REFRESH: u32 = uid(BASE_CYCLIC, 1);
    /// BaseCyclic.RefreshCommand.
    pub const REFRESH_COMMAND: u32 = uid(BASE_CYCLIC, 2);
    /// BaseCyclic.RefreshFeedback.
    pub const REFRESH_FEEDBACK: u32 = uid(BASE_CYCLIC, 3);

    /// ControlConfig.SetTwistLinearSoftLimit.
    pub const SET_TWIST_LINEAR_SOFT_LIMIT: u32 = uid(CONTROL_CONFIG, 15);
    /// ControlConfig.SetTwistAngularSoftLimit.
    pub const SET_TWIST_ANGULAR_SOFT_LIMIT: u32 = uid(CONTROL_CONFIG, 16);
    /// ControlConfig.GetKinematicHardLimits.
    pub const GET_KINEMATIC_HARD_LIMITS: u32 = uid(CONTROL_CONFIG, 18);
    /// ControlConfig.GetKinematicSoftLimits.
    pub const GET_KINEMATIC_SOFT_LIMITS: u32 = uid(CONTROL_CONFIG, 19);
    /// ControlConfig.GetAllKinematicSoftLimits.
    pub const GET_ALL_KINEMATIC_SOFT_LIMITS: u32 = uid(CONTROL_CONFIG, 20);
    /// ControlConfig.ResetTwistLinearSoftLimit.
    pub const RESET_TWIST_LINEAR_SOFT_LIMIT: u32 = uid(CONTROL_CONFIG, 29);
    /// ControlConfig.ResetTwistAngularSoftLimit.
    pub const RESET_TWIST_ANGULAR_SOFT_LIMIT: u32 = uid(CONTROL_CONFIG, 30);
    /// ControlConfig.GetControlMode.
    pub const GET_CONTROL_MODE: u32 = uid(CONTROL_CONFIG, 13);
    /// ControlConfig.Unsubscribe.
    pub const CONTROL_CONFIG_UNSUBSCRIBE: u32 = uid(CONTROL_CONFIG, 8);

    /// A human-readable name for a uid, for error messages (`"0x2003f"` for unknown ones).
    pub fn name(uid: u32) -> String {
        let known = match uid {
            CREATE_SESSION => "Session.CreateSession",
            CLOSE_SESSION => "Session.CloseSession",
            KEEP_ALIVE => "Session.KeepAlive",
            GET_CONNECTIONS => "Session.GetConnections",
            SEND_TWIST_COMMAND => "Base.SendTwistCommand",
            STOP => "Base.Stop",
            APPLY_EMERGENCY_STOP => "Base.ApplyEmergencyStop",
            CLEAR_FAULTS => "Base.ClearFaults",
            SET_ADMITTANCE => "Base.SetAdmittance",
            SET_SERVOING_MODE => "Base.SetServoingMode",
            GET_SERVOING_MODE => "Base.GetServoingMode",
            GET_MEASURED_CARTESIAN_POSE => "Base.GetMeasuredCartesianPose",
            GET_ARM_STATE => "Base.GetArmState",
            SEND_JOINT_SPEEDS_COMMAND => "Base.SendJointSpeedsCommand",
            ACTION_TOPIC => "Base.ActionTopic",
            ARM_STATE_TOPIC => "Base.ArmStateTopic",
            SERVOING_MODE_TOPIC => "Base.ServoingModeTopic",
            BASE_UNSUBSCRIBE => "Base.Unsubscribe",
            GET_MEASURED_JOINT_ANGLES => "Base.GetMeasuredJointAngles",
            GET_ACTUATOR_COUNT => "Base.GetActuatorCount",
            GET_AVAILABLE_WIFI => "Base.GetAvailableWifi",
            REFRESH => "BaseCyclic.Refresh",
            REFRESH_COMMAND => "BaseCyclic.RefreshCommand",
            REFRESH_FEEDBACK => "BaseCyclic.RefreshFeedback",
            SET_TWIST_LINEAR_SOFT_LIMIT => "ControlConfig.SetTwistLinearSoftLimit",
            SET_TWIST_ANGULAR_SOFT_LIMIT => "ControlConfig.SetTwistAngularSoftLimit",
            GET_KINEMATIC_HARD_LIMITS => "ControlConfig.GetKinematicHardLimits",
            GET_KINEMATIC_SOFT_LIMITS => "ControlConfig.GetKinematicSoftLimits",
            GET_ALL_KINEMATIC_SOFT_LIMITS => "ControlConfig.GetAllKinematicSoftLimits",
            RESET_TWIST_LINEAR_SOFT_LIMIT => "ControlConfig.ResetTwistLinearSoftLimit",
            RESET_TWIST_ANGULAR_SOFT_LIMIT => "ControlConfig.ResetTwistAngularSoftLimit",
            GET_CONTROL_MODE => "ControlConfig.GetControlMode",
            CONTROL_CONFIG_UNSUBSCRIBE => "ControlConfig.Unsubscribe",
            _ => return format!("{uid:#x}"),
        };
        known.to_string()
    }
}

/// Frame types (header `frame_info` bits 27..24).
pub mod frame_type {
    /// Never sent.
    pub const RESERVED: u8 = 0;
    /// Client to server RPC call.
    pub const REQUEST: u8 = 1;
    /// Defined, unused here.
    pub const RAW: u8 = 2;
    /// Server to client, answers one request.
    pub const RESPONSE: u8 = 3;
    /// Server to client, unsolicited publication.
    pub const NOTIFICATION: u8 = 5;
    /// Defined, unused by the reference clients.
    pub const PING: u8 = 7;
    /// Defined, unused by the reference clients.
    pub const PONG: u8 = 8;
}

/// `ErrorCodes` (header `frame_info` bits 15..12, `Error.error_code`).
pub mod error_code {
    /// Success.
    pub const NONE: u32 = 0;
    /// The server rejected the frame or call at protocol level.
    pub const PROTOCOL_SERVER: u32 = 1;
    /// Raised inside client libraries only.
    pub const PROTOCOL_CLIENT: u32 = 2;
    /// The robot refused or failed the call.
    pub const DEVICE: u32 = 3;
    /// Internal failure.
    pub const INTERNAL: u32 = 4;

    /// The code's name from PROTOCOL.md section 5.2.
    pub fn name(code: u32) -> &'static str {
        match code {
            NONE => "ERROR_NONE",
            PROTOCOL_SERVER => "ERROR_PROTOCOL_SERVER",
            PROTOCOL_CLIENT => "ERROR_PROTOCOL_CLIENT",
            DEVICE => "ERROR_DEVICE",
            INTERNAL => "ERROR_INTERNAL",
            _ => "unknown error code",
        }
    }
}

/// `SubErrorCodes` (header `frame_info` bits 11..0, `Error.error_sub_code`).
#[allow(missing_docs)]
pub mod sub_code {
    pub const NONE: u32 = 0;
    pub const METHOD_FAILED: u32 = 1;
    pub const UNIMPLEMENTED: u32 = 2;
    pub const INVALID_PARAM: u32 = 3;
    pub const UNSUPPORTED_SERVICE: u32 = 4;
    pub const UNSUPPORTED_METHOD: u32 = 5;
    pub const TOO_LARGE_ENCODED_FRAME_BUFFER: u32 = 6;
    pub const FRAME_ENCODING_ERR: u32 = 7;
    pub const FRAME_DECODING_ERR: u32 = 8;
    pub const INCOMPATIBLE_HEADER_VERSION: u32 = 9;
    pub const UNSUPPORTED_FRAME_TYPE: u32 = 10;
    pub const UNREGISTERED_NOTIFICATION_RECEIVED: u32 = 11;
    pub const INVALID_SESSION: u32 = 12;
    pub const PAYLOAD_DECODING_ERR: u32 = 13;
    pub const UNREGISTERED_FRAME_RECEIVED: u32 = 14;
    pub const INVALID_PASSWORD: u32 = 15;
    pub const USER_NOT_FOUND: u32 = 16;
    pub const ENTITY_NOT_FOUND: u32 = 17;
    pub const ROBOT_MOVEMENT_IN_PROGRESS: u32 = 18;
    pub const ROBOT_NOT_MOVING: u32 = 19;
    pub const ROBOT_NOT_READY: u32 = 21;
    pub const ROBOT_IN_FAULT: u32 = 22;
    pub const ROBOT_IN_MAINTENANCE: u32 = 23;
    pub const ROBOT_IN_UPDATE_MODE: u32 = 24;
    pub const ROBOT_IN_EMERGENCY_STOP: u32 = 25;
    pub const SINGLE_LEVEL_SERVOING: u32 = 26;
    pub const LOW_LEVEL_SERVOING: u32 = 27;
    pub const TOO_LARGE_ENCODED_PAYLOAD_BUFFER: u32 = 38;
    pub const VALUE_IS_ABOVE_MAXIMUM: u32 = 48;
    pub const VALUE_IS_BELOW_MINIMUM: u32 = 49;
    pub const DEVICE_NOT_READY: u32 = 51;
    pub const INVALID_DEVICE: u32 = 52;
    pub const SAFETY_THRESHOLD_REACHED: u32 = 53;
    pub const INVALID_USER_SESSION_ACCESS: u32 = 54;
    pub const CONTROL_ACTUATOR_COUNT_MISMATCH: u32 = 57;
    pub const CONTROL_INVALID_SPEED: u32 = 59;
    pub const CONTROL_LARGE_SPEED: u32 = 60;
    pub const WRONG_SERVOING_MODE: u32 = 75;
    pub const SESSION_NOT_IN_CONTROL: u32 = 130;
    pub const METHOD_TIMEOUT: u32 = 131;

    /// The sub-code's name from PROTOCOL.md section 5.3.
    pub fn name(sub: u32) -> &'static str {
        match sub {
            NONE => "SUB_ERROR_NONE",
            METHOD_FAILED => "METHOD_FAILED",
            UNIMPLEMENTED => "UNIMPLEMENTED",
            INVALID_PARAM => "INVALID_PARAM",
            UNSUPPORTED_SERVICE => "UNSUPPORTED_SERVICE",
            UNSUPPORTED_METHOD => "UNSUPPORTED_METHOD",
            TOO_LARGE_ENCODED_FRAME_BUFFER => "TOO_LARGE_ENCODED_FRAME_BUFFER",
            FRAME_ENCODING_ERR => "FRAME_ENCODING_ERR",
            FRAME_DECODING_ERR => "FRAME_DECODING_ERR",
            INCOMPATIBLE_HEADER_VERSION => "INCOMPATIBLE_HEADER_VERSION",
            UNSUPPORTED_FRAME_TYPE => "UNSUPPORTED_FRAME_TYPE",
            UNREGISTERED_NOTIFICATION_RECEIVED => "UNREGISTERED_NOTIFICATION_RECEIVED",
            INVALID_SESSION => "INVALID_SESSION",
            PAYLOAD_DECODING_ERR => "PAYLOAD_DECODING_ERR",
            UNREGISTERED_FRAME_RECEIVED => "UNREGISTERED_FRAME_RECEIVED",
            INVALID_PASSWORD => "INVALID_PASSWORD",
            USER_NOT_FOUND => "USER_NOT_FOUND",
            ENTITY_NOT_FOUND => "ENTITY_NOT_FOUND",
            ROBOT_MOVEMENT_IN_PROGRESS => "ROBOT_MOVEMENT_IN_PROGRESS",
            ROBOT_NOT_MOVING => "ROBOT_NOT_MOVING",
            ROBOT_NOT_READY => "ROBOT_NOT_READY",
            ROBOT_IN_FAULT => "ROBOT_IN_FAULT",
            ROBOT_IN_MAINTENANCE => "ROBOT_IN_MAINTENANCE",
            ROBOT_IN_UPDATE_MODE => "ROBOT_IN_UPDATE_MODE",
            ROBOT_IN_EMERGENCY_STOP => "ROBOT_IN_EMERGENCY_STOP",
            SINGLE_LEVEL_SERVOING => "SINGLE_LEVEL_SERVOING",
            LOW_LEVEL_SERVOING => "LOW_LEVEL_SERVOING",
            TOO_LARGE_ENCODED_PAYLOAD_BUFFER => "TOO_LARGE_ENCODED_PAYLOAD_BUFFER",
            VALUE_IS_ABOVE_MAXIMUM => "VALUE_IS_ABOVE_MAXIMUM",
            VALUE_IS_BELOW_MINIMUM => "VALUE_IS_BELOW_MINIMUM",
            DEVICE_NOT_READY => "DEVICE_NOT_READY",
            INVALID_DEVICE => "INVALID_DEVICE",
            SAFETY_THRESHOLD_REACHED => "SAFETY_THRESHOLD_REACHED",
            INVALID_USER_SESSION_ACCESS => "INVALID_USER_SESSION_ACCESS",
            CONTROL_ACTUATOR_COUNT_MISMATCH => "CONTROL_ACTUATOR_COUNT_MISMATCH",
            CONTROL_INVALID_SPEED => "CONTROL_INVALID_SPEED",
            CONTROL_LARGE_SPEED => "CONTROL_LARGE_SPEED",
            WRONG_SERVOING_MODE => "WRONG_SERVOING_MODE",
            SESSION_NOT_IN_CONTROL => "SESSION_NOT_IN_CONTROL",
            METHOD_TIMEOUT => "METHOD_TIMEOUT",
            _ => "unknown sub-code",
        }
    }
}
