//! Sessions and TCP connections: credentials, the two inactivity timeouts (connection timeout
//! stops motion, session timeout forgets the session), the session-less timeout and eviction of
//! idle connections, and the housekeeping thread that applies them.

use std::collections::{HashMap, HashSet};
use std::net::{Shutdown, SocketAddr, TcpStream};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use super::dispatch::{Refusal, decode, proto, refuse};
use super::kinematics::{advance, stop_motion};
use super::{MotionKind, Shared, State, lock};
use crate::codes::{error_code, sub_code};
use crate::messages as wire;

/// Sessions kept at once.
const MAX_SESSIONS: usize = 256;
/// Period of the housekeeping thread (integration, timeouts).
const HOUSEKEEPING: Duration = Duration::from_millis(2);

/// Where a request came from: a TCP connection (its id) or a UDP peer address.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(super) enum Peer {
    Tcp(u32),
    Udp(SocketAddr),
}

/// A session: its owner, activity and timeouts, and subscriptions.
#[derive(Debug)]
pub(super) struct Session {
    pub(super) peer: Peer,
    pub(super) connection_id: u32,
    pub(super) last_rx: Instant,
    pub(super) session_timeout: Duration,
    pub(super) connection_timeout: Duration,
    pub(super) connection_timed_out: bool,
    pub(super) disconnected: bool,
    /// (service id, topic uid, handle).
    pub(super) subscriptions: Vec<(u16, u32, u16)>,
}

/// The write half of a TCP connection, shared with whoever sends on it.
pub(super) type Writer = Arc<Mutex<TcpStream>>;

/// An open TCP connection.
#[derive(Debug)]
pub(super) struct Connection {
    pub(super) writer: Writer,
    pub(super) info: String,
    pub(super) next_handle: u16,
    /// Since when the connection has had no live session (its accept, or the end of its last
    /// session); `None` while it has one.
    pub(super) sessionless_since: Option<Instant>,
}

pub(super) fn lock_writer(w: &Writer) -> MutexGuard<'_, TcpStream> {
    w.lock().unwrap_or_else(|p| p.into_inner())
}

pub(super) fn create_session(
    shared: &Shared,
    st: &mut State,
    peer: Peer,
    payload: &[u8],
    now: Instant,
) -> Result<(u16, Vec<u8>), Refusal> {
    let info: wire::CreateSessionInfo = decode(payload, "Session.CreateSessionInfo")?;
    if info.username != shared.config.username {
        return Err(proto(
            sub_code::USER_NOT_FOUND,
            format!("unknown user {:?}", info.username),
        ));
    }
    if info.password != shared.config.password {
        return Err(proto(sub_code::INVALID_PASSWORD, "wrong password"));
    }
    if st.sessions.len() >= MAX_SESSIONS {
        return Err(refuse(
            error_code::INTERNAL,
            sub_code::METHOD_FAILED,
            format!("too many sessions ({MAX_SESSIONS})"),
        ));
    }
    let mut id = st.next_session;
    while id == 0 || st.sessions.contains_key(&id) {
        id = id.wrapping_add(1);
    }
    st.next_session = id.wrapping_add(1);
    let connection_id = match peer {
        Peer::Tcp(c) => c,
        Peer::Udp(_) => {
            let c = st.next_connection;
            st.next_connection += 1;
            c
        }
    };
    st.sessions.insert(
        id,
        Session {
            peer,
            connection_id,
            last_rx: now,
            session_timeout: Duration::from_millis(info.session_inactivity_timeout.into()),
            connection_timeout: Duration::from_millis(info.connection_inactivity_timeout.into()),
            connection_timed_out: false,
            disconnected: false,
            subscriptions: Vec::new(),
        },
    );
    shared.log_motion(
        id,
        MotionKind::SessionCreated {
            udp: matches!(peer, Peer::Udp(_)),
        },
    );
    Ok((id, Vec::new()))
}

pub(super) fn housekeeping_loop(shared: &Shared) {
    while !shared.stop.load(Ordering::SeqCst) {
        std::thread::sleep(HOUSEKEEPING);
        let now = Instant::now();
        let mut st = lock(&shared.state);
        advance(&mut st, now);
        let mut expired = Vec::new();
        let mut stop = None;
        let mut timeouts = 0;
        let owner = st.arm.motion_owner;
        for (&id, s) in st.sessions.iter_mut() {
            let quiet = now.saturating_duration_since(s.last_rx);
            if !s.connection_timeout.is_zero()
                && quiet >= s.connection_timeout
                && !s.connection_timed_out
            {
                s.connection_timed_out = true;
                if owner == Some(id) {
                    stop = Some(id);
                    timeouts += 1;
                }
            }
            let gone = if s.disconnected {
                s.connection_timeout.is_zero() || s.connection_timed_out
            } else {
                !s.session_timeout.is_zero() && quiet >= s.session_timeout
            };
            if gone {
                expired.push((id, s.disconnected));
            }
        }
        if let Some(id) = stop {
            stop_motion(&mut st.arm);
            shared.log_motion(id, MotionKind::ConnectionTimeout);
        }
        st.connection_timeouts += timeouts;
        for (id, disconnected) in expired {
            st.sessions.remove(&id);
            super::dispatch::session_gone(shared, &mut st, id);
            shared.log_motion(id, MotionKind::SessionExpired);
            if !disconnected {
                st.session_expiries += 1;
            }
        }
        close_sessionless(shared, &mut st, now);
    }
}

/// The TCP connections that hold a live (not disconnected) session.
fn connections_with_session(st: &State) -> HashSet<u32> {
    st.sessions
        .values()
        .filter(|s| !s.disconnected)
        .filter_map(|s| match s.peer {
            Peer::Tcp(c) => Some(c),
            Peer::Udp(_) => None,
        })
        .collect()
}

/// Updates each connection's `sessionless_since` and closes those session-less for
/// [`SimConfig::sessionless_timeout`].
pub(super) fn close_sessionless(shared: &Shared, st: &mut State, now: Instant) {
    let with = connections_with_session(st);
    let limit = shared.config.sessionless_timeout;
    let mut close = Vec::new();
    for (&id, c) in st.connections.iter_mut() {
        if with.contains(&id) {
            c.sessionless_since = None;
        } else {
            let since = *c.sessionless_since.get_or_insert(now);
            if !limit.is_zero() && now.saturating_duration_since(since) >= limit {
                close.push(id);
            }
        }
    }
    for id in close {
        drop_connection(st, id);
        st.idle_connections_closed += 1;
    }
}

/// Closes connection `id` (its thread sees the socket shut and marks its sessions disconnected)
/// and frees its slot at once.
pub(super) fn drop_connection(st: &mut State, id: u32) {
    if let Some(c) = st.connections.remove(&id) {
        let _ = lock_writer(&c.writer).shutdown(Shutdown::Both);
    }
}

/// With every slot taken: the connection to give up for a newcomer, if any. First the one
/// session-less the longest; else the one whose sessions are all past their connection
/// inactivity timeout (the client declared itself dead by its own terms), quiet the longest.
/// A connection with a session alive by its own timeouts is never chosen.
pub(super) fn eviction_candidate(st: &State, now: Instant) -> Option<u32> {
    let with = connections_with_session(st);
    let sessionless = st
        .connections
        .iter()
        .filter(|(id, _)| !with.contains(id))
        .min_by_key(|(_, c)| c.sessionless_since.unwrap_or(now))
        .map(|(&id, _)| id);
    if sessionless.is_some() {
        return sessionless;
    }
    let mut quiet: HashMap<u32, (bool, Instant)> = HashMap::new();
    for s in st.sessions.values().filter(|s| !s.disconnected) {
        let Peer::Tcp(c) = s.peer else { continue };
        let e = quiet.entry(c).or_insert((true, s.last_rx));
        e.0 &= s.connection_timed_out;
        e.1 = e.1.max(s.last_rx);
    }
    quiet
        .into_iter()
        .filter(|(id, (dead, _))| *dead && st.connections.contains_key(id))
        .min_by_key(|(_, (_, last))| *last)
        .map(|(id, _)| id)
}
