//! Notifications: ArmState and ServoingMode changes published to the sessions subscribed to
//! them, built under the state lock and written once it is released.

use std::io::Write;
use std::net::Shutdown;
use std::time::{SystemTime, UNIX_EPOCH};

use prost::Message;

use super::State;
use super::kinematics::stop_motion;
use super::session::{Peer, Writer, lock_writer};
use crate::codes::{frame_type, rpc};
use crate::frame::{self, Frame, HeaderFields};
use crate::messages as wire;

/// Bytes to write to a connection once the state lock is released.
pub(super) type Outgoing = Vec<(Writer, Vec<u8>)>;

fn now_timestamp() -> wire::Timestamp {
    let d = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or_default();
    wire::Timestamp {
        sec: d.as_secs() as u32,
        usec: d.subsec_micros(),
    }
}

/// Frames for every live subscription to `topic`.
fn publish(st: &State, topic: u32, payload: &[u8]) -> Outgoing {
    let mut out = Vec::new();
    for (&sid, s) in &st.sessions {
        let Peer::Tcp(conn) = s.peer else { continue };
        if s.disconnected {
            continue;
        }
        let Some(c) = st.connections.get(&conn) else {
            continue;
        };
        for &(_, uid, handle) in s.subscriptions.iter().filter(|x| x.1 == topic) {
            let f = Frame::new(
                HeaderFields::new(frame_type::NOTIFICATION, sid, handle, uid),
                payload.to_vec(),
            );
            if let Ok(bytes) = frame::encode_tcp(&f) {
                out.push((c.writer.clone(), bytes));
            }
        }
    }
    out
}

pub(super) fn set_arm_state(st: &mut State, new: i32) -> Outgoing {
    if st.arm.state == new {
        return Vec::new();
    }
    st.arm.state = new;
    let n = wire::ArmStateNotification {
        active_state: new,
        timestamp: Some(now_timestamp()),
        connection: None,
    };
    publish(st, rpc::ARM_STATE_TOPIC, &n.encode_to_vec())
}

pub(super) fn set_mode(st: &mut State, mode: i32) -> Outgoing {
    if st.arm.mode == mode {
        return Vec::new();
    }
    st.arm.mode = mode;
    stop_motion(&mut st.arm); // switching servoing mode stops motion
    let n = wire::ServoingModeNotification {
        servoing_mode: mode,
        timestamp: Some(now_timestamp()),
        user_handle: None,
        connection: None,
    };
    let mut out = publish(st, rpc::SERVOING_MODE_TOPIC, &n.encode_to_vec());
    if st.arm.state != wire::ArmState::InFault as i32 {
        let s = if mode == wire::ServoingMode::LowLevelServoing as i32 {
            wire::ArmState::ServoingLowLevel
        } else {
            wire::ArmState::ServoingReady
        };
        out.extend(set_arm_state(st, s as i32));
    }
    out
}

pub(super) fn flush(out: Outgoing) {
    for (w, bytes) in out {
        let mut s = lock_writer(&w);
        if s.write_all(&bytes).is_err() {
            let _ = s.shutdown(Shutdown::Both);
        }
    }
}
