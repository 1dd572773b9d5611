//! The RPC dispatch: what each served method does to the simulated arm, its sessions and its
//! limits, and the refusals (error code, sub-code, text) it answers with.

use prost::Message;

use super::kinematics::{cartesian_limits, hard_limits, joint_limits, rot_to_euler, stop_motion};
use super::notify::{Outgoing, set_arm_state, set_mode};
use super::session::Peer;
use super::{
    FAULT_EMERGENCY_STOP, HARD_TWIST_ANGULAR, HARD_TWIST_LINEAR, JOINTS, MotionKind, OverLimit,
    Shared, State,
};
use crate::codes::{error_code, rpc, sub_code};
use crate::messages as wire;
use crate::units::{Pose, ReferenceFrame, rad_to_deg, twist_from_wire};

/// An RPC failure: code, sub-code and the text of the `Error` payload.
pub(super) struct Refusal {
    pub(super) code: u32,
    pub(super) sub: u32,
    pub(super) text: String,
}

pub(super) fn refuse(code: u32, sub: u32, text: impl Into<String>) -> Refusal {
    Refusal {
        code,
        sub,
        text: text.into(),
    }
}

pub(super) fn device(sub: u32, text: impl Into<String>) -> Refusal {
    refuse(error_code::DEVICE, sub, text)
}

pub(super) fn proto(sub: u32, text: impl Into<String>) -> Refusal {
    refuse(error_code::PROTOCOL_SERVER, sub, text)
}

pub(super) fn decode<M: Message + Default>(payload: &[u8], what: &str) -> Result<M, Refusal> {
    M::decode(payload).map_err(|e| {
        proto(
            sub_code::PAYLOAD_DECODING_ERR,
            format!("payload does not decode as {what}: {e}"),
        )
    })
}

fn require_single_level_ready(st: &State, what: &str) -> Result<(), Refusal> {
    if st.arm.mode != wire::ServoingMode::SingleLevelServoing as i32 {
        return Err(device(
            sub_code::WRONG_SERVOING_MODE,
            format!("{what} need single-level servoing"),
        ));
    }
    if st.arm.state == wire::ArmState::InFault as i32 {
        return Err(device(
            sub_code::ROBOT_IN_FAULT,
            "robot is in fault; call ClearFaults",
        ));
    }
    Ok(())
}

/// Commanded motion needs single-level servoing, no fault, and the arm out of admittance
/// (mock convention, PROTOCOL.md 12: hand guidance and commanded motion are not mixed; refused
/// with ERROR_DEVICE / ROBOT_MOVEMENT_IN_PROGRESS, the hand being the motion in progress).
fn require_motion_ready(st: &State) -> Result<(), Refusal> {
    require_single_level_ready(st, "twist and joint-speed commands")?;
    if let Some((m, _)) = st.arm.admittance {
        return Err(device(
            sub_code::ROBOT_MOVEMENT_IN_PROGRESS,
            format!(
                "the arm is in admittance mode {m} (hand guiding); leave it with \
                 SetAdmittance(UNSPECIFIED) or Stop first"
            ),
        ));
    }
    Ok(())
}

/// Leaves admittance if session `sid` entered it (its session ended): the arm holds.
pub(super) fn session_gone(shared: &Shared, st: &mut State, sid: u16) {
    if st.arm.admittance.is_some() && st.arm.motion_owner == Some(sid) {
        stop_motion(&mut st.arm);
        shared.log_motion(sid, MotionKind::Admittance(0));
    }
}

fn feedback(st: &mut State, frame_id: Option<u32>) -> wire::Feedback {
    st.feedback_counter = st.feedback_counter.wrapping_add(1);
    let a = &st.arm;
    let e = rot_to_euler(&a.rot).map(rad_to_deg);
    let t = a.base_twist;
    let base = wire::BaseFeedback {
        active_state_connection_identifier: 0,
        active_state: a.state,
        arm_voltage: 24.0,
        arm_current: 0.6,
        temperature_cpu: 45.0,
        temperature_ambient: 30.0,
        imu_acceleration_z: 9.81,
        tool_pose_x: a.position[0] as f32,
        tool_pose_y: a.position[1] as f32,
        tool_pose_z: a.position[2] as f32,
        tool_pose_theta_x: e[0] as f32,
        tool_pose_theta_y: e[1] as f32,
        tool_pose_theta_z: e[2] as f32,
        tool_twist_linear_x: t.linear[0] as f32,
        tool_twist_linear_y: t.linear[1] as f32,
        tool_twist_linear_z: t.linear[2] as f32,
        tool_twist_angular_x: rad_to_deg(t.angular[0]) as f32,
        tool_twist_angular_y: rad_to_deg(t.angular[1]) as f32,
        tool_twist_angular_z: rad_to_deg(t.angular[2]) as f32,
        fault_bank_a: a.fault_a,
        commanded_tool_pose_x: a.position[0] as f32,
        commanded_tool_pose_y: a.position[1] as f32,
        commanded_tool_pose_z: a.position[2] as f32,
        commanded_tool_pose_theta_x: e[0] as f32,
        commanded_tool_pose_theta_y: e[1] as f32,
        commanded_tool_pose_theta_z: e[2] as f32,
        ..wire::BaseFeedback::default()
    };
    let actuators = (0..JOINTS)
        .map(|i| wire::ActuatorFeedback {
            command_id: i as u32,
            position: a.joints[i] as f32,
            velocity: a.joint_speeds.map_or(0.0, |j| j[i]) as f32,
            voltage: 24.0,
            temperature_motor: 35.0,
            temperature_core: 40.0,
            ..wire::ActuatorFeedback::default()
        })
        .collect();
    wire::Feedback {
        frame_id: frame_id.unwrap_or(st.feedback_counter),
        base: Some(base),
        actuators,
    }
}

fn control_mode_valid(m: i32) -> bool {
    m != 0 && wire::ControlMode::try_from(m).is_ok()
}

fn check_soft(value: f32, hard: f32, what: &str) -> Result<(), Refusal> {
    if !value.is_finite() {
        return Err(device(
            sub_code::INVALID_PARAM,
            format!("{what} {value} is not finite"),
        ));
    }
    if value > hard {
        return Err(device(
            sub_code::VALUE_IS_ABOVE_MAXIMUM,
            format!("{what} {value} exceeds the hard limit {hard}"),
        ));
    }
    if value <= 0.0 {
        return Err(device(
            sub_code::VALUE_IS_BELOW_MINIMUM,
            format!("{what} {value} must be positive"),
        ));
    }
    Ok(())
}

/// Serves RPC `uid` for session `sid` (already checked to belong to `peer`); notifications it
/// causes go to `out`.
pub(super) fn serve(
    shared: &Shared,
    st: &mut State,
    peer: Peer,
    sid: u16,
    uid: u32,
    payload: &[u8],
    out: &mut Outgoing,
) -> Result<Vec<u8>, Refusal> {
    let empty = Ok(Vec::new());
    match uid {
        rpc::CLOSE_SESSION => {
            st.sessions.remove(&sid);
            session_gone(shared, st, sid);
            shared.log_motion(sid, MotionKind::SessionClosed);
            empty
        }
        rpc::SET_ADMITTANCE => {
            let a: wire::Admittance = decode(payload, "Base.Admittance")?;
            match wire::AdmittanceMode::try_from(a.admittance_mode) {
                Ok(wire::AdmittanceMode::Unspecified) => {
                    // Leaves admittance (mock convention); the arm holds. A no-op outside it.
                    if st.arm.admittance.take().is_some() {
                        st.arm.base_twist = awm_core::Twist::ZERO;
                        st.arm.motion_owner = None;
                        shared.log_motion(sid, MotionKind::Admittance(0));
                    }
                    empty
                }
                Ok(wire::AdmittanceMode::Cartesian) => {
                    require_single_level_ready(st, "SetAdmittance")?;
                    if st.arm.admittance.is_none() {
                        // Commanded motion ends; the hand's clock starts now.
                        st.arm.twist = None;
                        st.arm.joint_speeds = None;
                        st.arm.admittance = Some((a.admittance_mode, st.arm.last_update));
                        shared.log_motion(sid, MotionKind::Admittance(a.admittance_mode));
                    }
                    // Re-sent while in it (a new session, say): the hand's clock goes on, the
                    // sender owns it.
                    st.arm.motion_owner = Some(sid);
                    empty
                }
                Ok(m @ (wire::AdmittanceMode::Joint | wire::AdmittanceMode::NullSpace)) => {
                    Err(device(
                        sub_code::UNIMPLEMENTED,
                        format!(
                            "admittance mode {} ({m:?}) is not simulated; only CARTESIAN (1)",
                            a.admittance_mode
                        ),
                    ))
                }
                Err(_) => Err(device(
                    sub_code::INVALID_PARAM,
                    format!("admittance mode {} is not valid", a.admittance_mode),
                )),
            }
        }
        rpc::KEEP_ALIVE => empty,
        rpc::GET_CONNECTIONS => {
            let list = wire::ConnectionList {
                connection: st
                    .sessions
                    .values()
                    .filter(|s| !s.disconnected)
                    .map(|s| wire::Connection {
                        user_handle: Some(wire::UserProfileHandle {
                            identifier: 1,
                            permission: 7,
                        }),
                        connection_information: match s.peer {
                            Peer::Tcp(c) => st
                                .connections
                                .get(&c)
                                .map(|c| c.info.clone())
                                .unwrap_or_default(),
                            Peer::Udp(a) => a.to_string(),
                        },
                        connection_identifier: s.connection_id,
                    })
                    .collect(),
            };
            Ok(list.encode_to_vec())
        }
        rpc::SEND_TWIST_COMMAND => {
            let cmd: wire::TwistCommand = decode(payload, "Base.TwistCommand")?;
            let Some(frame) = ReferenceFrame::from_wire(cmd.reference_frame) else {
                return Err(device(
                    sub_code::INVALID_PARAM,
                    format!(
                        "reference frame {} is not valid for motion",
                        cmd.reference_frame
                    ),
                ));
            };
            let t = twist_from_wire(&cmd.twist.unwrap_or_default());
            if !t.is_finite() {
                return Err(device(
                    sub_code::INVALID_PARAM,
                    "non-finite twist component",
                ));
            }
            require_motion_ready(st)?;
            let (lin, ang) = cartesian_limits(st);
            // Compare in f32 wire precision so a twist sent exactly at the limit is accepted.
            let over = t.linear_norm() as f32 > lin as f32
                || rad_to_deg(t.angular_norm()) as f32 > rad_to_deg(ang) as f32;
            if over && shared.config.over_limit == OverLimit::Reject {
                return Err(device(
                    sub_code::VALUE_IS_ABOVE_MAXIMUM,
                    format!(
                        "twist |v| {:.4} m/s, |w| {:.3} deg/s above the limits {lin} m/s, {:.3} deg/s",
                        t.linear_norm(),
                        rad_to_deg(t.angular_norm()),
                        rad_to_deg(ang)
                    ),
                ));
            }
            let w = cmd.twist.unwrap_or_default();
            shared.log_motion(
                sid,
                MotionKind::Twist {
                    frame,
                    linear: [w.linear_x, w.linear_y, w.linear_z],
                    angular_deg: [w.angular_x, w.angular_y, w.angular_z],
                },
            );
            st.arm.last_wire_twist = Some(cmd);
            st.arm.joint_speeds = None;
            st.arm.twist = Some((frame, t.saturated(lin, ang)));
            st.arm.motion_owner = Some(sid);
            empty
        }
        rpc::SEND_JOINT_SPEEDS_COMMAND => {
            let js: wire::JointSpeeds = decode(payload, "Base.JointSpeeds")?;
            if js.joint_speeds.len() != JOINTS {
                return Err(device(
                    sub_code::CONTROL_ACTUATOR_COUNT_MISMATCH,
                    format!(
                        "{} joint speeds for {JOINTS} actuators",
                        js.joint_speeds.len()
                    ),
                ));
            }
            let mut speeds = [f64::NAN; JOINTS];
            for j in &js.joint_speeds {
                let i = j.joint_identifier as usize;
                if i >= JOINTS || !speeds[i].is_nan() {
                    return Err(device(
                        sub_code::INVALID_PARAM,
                        format!("bad or repeated joint id {}", j.joint_identifier),
                    ));
                }
                if !j.value.is_finite() {
                    return Err(device(sub_code::INVALID_PARAM, "non-finite joint speed"));
                }
                speeds[i] = f64::from(j.value);
            }
            require_motion_ready(st)?;
            let jl = joint_limits(st);
            let over = speeds
                .iter()
                .zip(jl)
                .any(|(v, l)| v.abs() as f32 > l as f32);
            if over && shared.config.over_limit == OverLimit::Reject {
                return Err(device(
                    sub_code::VALUE_IS_ABOVE_MAXIMUM,
                    format!("joint speeds {speeds:?} deg/s above the limits {jl:?}"),
                ));
            }
            st.arm.twist = None;
            st.arm.joint_speeds = Some(std::array::from_fn(|i| speeds[i].clamp(-jl[i], jl[i])));
            st.arm.motion_owner = Some(sid);
            shared.log_motion(sid, MotionKind::JointSpeeds);
            empty
        }
        rpc::STOP => {
            stop_motion(&mut st.arm);
            shared.log_motion(sid, MotionKind::Stop);
            empty
        }
        rpc::APPLY_EMERGENCY_STOP => {
            stop_motion(&mut st.arm);
            shared.log_motion(sid, MotionKind::EmergencyStop);
            st.arm.fault_a |= FAULT_EMERGENCY_STOP;
            out.extend(set_arm_state(st, wire::ArmState::InFault as i32));
            empty
        }
        rpc::CLEAR_FAULTS => {
            st.arm.fault_a = 0;
            if st.arm.state == wire::ArmState::InFault as i32 {
                let s = if st.arm.mode == wire::ServoingMode::LowLevelServoing as i32 {
                    wire::ArmState::ServoingLowLevel
                } else {
                    wire::ArmState::ServoingReady
                };
                out.extend(set_arm_state(st, s as i32));
            }
            empty
        }
        rpc::SET_SERVOING_MODE => {
            let m: wire::ServoingModeInformation = decode(payload, "Base.ServoingModeInformation")?;
            match wire::ServoingMode::try_from(m.servoing_mode) {
                Ok(wire::ServoingMode::Unspecified) | Err(_) => Err(device(
                    sub_code::INVALID_PARAM,
                    format!("servoing mode {} is not valid", m.servoing_mode),
                )),
                Ok(_) => {
                    if st.arm.mode != m.servoing_mode {
                        shared.log_motion(sid, MotionKind::ServoingMode(m.servoing_mode));
                    }
                    out.extend(set_mode(st, m.servoing_mode));
                    empty
                }
            }
        }
        rpc::GET_SERVOING_MODE => Ok(wire::ServoingModeInformation {
            servoing_mode: st.arm.mode,
        }
        .encode_to_vec()),
        rpc::GET_MEASURED_CARTESIAN_POSE => Ok(Pose {
            position: st.arm.position,
            orientation: rot_to_euler(&st.arm.rot),
        }
        .to_wire()
        .encode_to_vec()),
        rpc::GET_ARM_STATE => Ok(wire::ArmStateInformation {
            active_state: st.arm.state,
            connection: None,
        }
        .encode_to_vec()),
        rpc::GET_MEASURED_JOINT_ANGLES => Ok(wire::JointAngles {
            joint_angles: (0..JOINTS)
                .map(|i| wire::JointAngle {
                    joint_identifier: i as u32,
                    value: st.arm.joints[i] as f32,
                })
                .collect(),
        }
        .encode_to_vec()),
        rpc::GET_ACTUATOR_COUNT => Ok(wire::ActuatorInformation {
            count: JOINTS as u32,
        }
        .encode_to_vec()),
        rpc::ARM_STATE_TOPIC | rpc::SERVOING_MODE_TOPIC | rpc::ACTION_TOPIC => {
            let _: wire::NotificationOptions = decode(payload, "Common.NotificationOptions")?;
            let Peer::Tcp(conn) = peer else {
                return Err(proto(sub_code::UNSUPPORTED_SERVICE, "no topics on UDP"));
            };
            let c = st.connections.get_mut(&conn).ok_or_else(|| {
                refuse(
                    error_code::INTERNAL,
                    sub_code::METHOD_FAILED,
                    "no connection",
                )
            })?;
            let handle = c.next_handle;
            c.next_handle = c.next_handle.wrapping_add(1).max(1);
            if let Some(s) = st.sessions.get_mut(&sid) {
                s.subscriptions.push(((uid >> 16) as u16, uid, handle));
            }
            Ok(wire::NotificationHandle {
                identifier: u32::from(handle),
            }
            .encode_to_vec())
        }
        rpc::BASE_UNSUBSCRIBE | rpc::CONTROL_CONFIG_UNSUBSCRIBE => {
            let h: wire::NotificationHandle = decode(payload, "Common.NotificationHandle")?;
            let svc = (uid >> 16) as u16;
            let s = st.sessions.get_mut(&sid);
            let found = s.and_then(|s| {
                let i = s
                    .subscriptions
                    .iter()
                    .position(|x| x.0 == svc && u32::from(x.2) == h.identifier)?;
                s.subscriptions.remove(i);
                Some(())
            });
            match found {
                Some(()) => empty,
                None => Err(device(
                    sub_code::ENTITY_NOT_FOUND,
                    format!("no subscription with handle {}", h.identifier),
                )),
            }
        }
        rpc::REFRESH_FEEDBACK => Ok(feedback(st, None).encode_to_vec()),
        rpc::REFRESH | rpc::REFRESH_COMMAND => {
            let cmd: wire::CyclicCommand = decode(payload, "BaseCyclic.Command")?;
            if st.arm.mode != wire::ServoingMode::LowLevelServoing as i32 {
                return Err(device(
                    sub_code::WRONG_SERVOING_MODE,
                    "Refresh and RefreshCommand need low-level servoing",
                ));
            }
            if st.arm.state == wire::ArmState::InFault as i32 {
                return Err(device(sub_code::ROBOT_IN_FAULT, "robot is in fault"));
            }
            if cmd.actuators.len() == JOINTS {
                for (j, a) in st.arm.joints.iter_mut().zip(&cmd.actuators) {
                    if a.position.is_finite() {
                        *j = f64::from(a.position).rem_euclid(360.0);
                    }
                }
            }
            if uid == rpc::REFRESH {
                Ok(feedback(st, Some(cmd.frame_id)).encode_to_vec())
            } else {
                empty
            }
        }
        rpc::GET_KINEMATIC_HARD_LIMITS => Ok(hard_limits().encode_to_vec()),
        rpc::GET_KINEMATIC_SOFT_LIMITS => {
            let m: wire::ControlModeInformation =
                decode(payload, "ControlConfig.ControlModeInformation")?;
            st.soft
                .get(&m.control_mode)
                .map(|l| l.encode_to_vec())
                .ok_or_else(|| {
                    device(
                        sub_code::INVALID_PARAM,
                        format!("control mode {} has no limits", m.control_mode),
                    )
                })
        }
        rpc::GET_ALL_KINEMATIC_SOFT_LIMITS => {
            let mut list: Vec<_> = st.soft.values().cloned().collect();
            list.sort_by_key(|l| l.control_mode);
            Ok(wire::KinematicLimitsList {
                kinematic_limits_list: list,
            }
            .encode_to_vec())
        }
        rpc::SET_TWIST_LINEAR_SOFT_LIMIT => {
            let m: wire::TwistLinearSoftLimit =
                decode(payload, "ControlConfig.TwistLinearSoftLimit")?;
            if !control_mode_valid(m.control_mode) {
                return Err(device(
                    sub_code::INVALID_PARAM,
                    format!("control mode {} is not valid", m.control_mode),
                ));
            }
            check_soft(
                m.twist_linear_soft_limit,
                HARD_TWIST_LINEAR,
                "linear soft limit",
            )?;
            if let Some(l) = st.soft.get_mut(&m.control_mode) {
                l.twist_linear = m.twist_linear_soft_limit;
            }
            empty
        }
        rpc::SET_TWIST_ANGULAR_SOFT_LIMIT => {
            let m: wire::TwistAngularSoftLimit =
                decode(payload, "ControlConfig.TwistAngularSoftLimit")?;
            if !control_mode_valid(m.control_mode) {
                return Err(device(
                    sub_code::INVALID_PARAM,
                    format!("control mode {} is not valid", m.control_mode),
                ));
            }
            check_soft(
                m.twist_angular_soft_limit,
                HARD_TWIST_ANGULAR,
                "angular soft limit",
            )?;
            if let Some(l) = st.soft.get_mut(&m.control_mode) {
                l.twist_angular = m.twist_angular_soft_limit;
            }
            empty
        }
        rpc::RESET_TWIST_LINEAR_SOFT_LIMIT | rpc::RESET_TWIST_ANGULAR_SOFT_LIMIT => {
            let m: wire::ControlModeInformation =
                decode(payload, "ControlConfig.ControlModeInformation")?;
            let Some(l) = st.soft.get_mut(&m.control_mode) else {
                return Err(device(
                    sub_code::INVALID_PARAM,
                    format!("control mode {} is not valid", m.control_mode),
                ));
            };
            if uid == rpc::RESET_TWIST_LINEAR_SOFT_LIMIT {
                l.twist_linear = HARD_TWIST_LINEAR;
                Ok(wire::TwistLinearSoftLimit {
                    control_mode: m.control_mode,
                    twist_linear_soft_limit: HARD_TWIST_LINEAR,
                }
                .encode_to_vec())
            } else {
                l.twist_angular = HARD_TWIST_ANGULAR;
                Ok(wire::TwistAngularSoftLimit {
                    control_mode: m.control_mode,
                    twist_angular_soft_limit: HARD_TWIST_ANGULAR,
                }
                .encode_to_vec())
            }
        }
        rpc::GET_CONTROL_MODE => {
            let m = if st.arm.admittance.is_some() {
                wire::ControlMode::CartesianAdmittance
            } else if st.arm.twist.is_some() {
                wire::ControlMode::CartesianJoystick
            } else if st.arm.joint_speeds.is_some() {
                wire::ControlMode::AngularJoystick
            } else {
                wire::ControlMode::Idle
            };
            Ok(wire::ControlModeInformation {
                control_mode: m as i32,
            }
            .encode_to_vec())
        }
        _ => Err(proto(
            sub_code::UNSUPPORTED_METHOD,
            format!("{} is not served by the simulator", rpc::name(uid)),
        )),
    }
}
