//! Kortex client: TCP ([`Client`], every service) and UDP ([`CyclicClient`], Session and
//! BaseCyclic).
//!
//! # Keep-alive is driven by the caller's control loop
//!
//! Kinova's reference clients keep the session alive from a background thread, which keeps
//! flowing when the control loop hangs; the arm then keeps executing the last twist forever
//! (there is no per-command watchdog, PROTOCOL.md 9.3). This client has **no background thread
//! at all**. Every request counts as activity, and the control loop calls
//! [`Client::keep_alive_if_due`] once per iteration; it sends `Session.KeepAlive` only when
//! nothing was sent for [`ClientConfig::keep_alive_interval`]. A loop streaming twists at 40 Hz
//! therefore never sends a KeepAlive, and a loop that stops iterating stops all traffic, so the
//! arm's connection inactivity timeout ([`ClientConfig::connection_inactivity_timeout`], short by
//! default) halts the motion. Keep-alive liveness is control-loop liveness.
//!
//! # Threads
//!
//! A [`Client`] is a plain value (`Send`, not shared): calls take `&mut self`, write the request
//! and read the socket until the matching response arrives. Responses are matched by message id;
//! [`Client::submit`] / [`Client::wait`] allow several outstanding requests, responses to other
//! outstanding ids are kept until they are waited for, and responses to no outstanding id (for
//! example the late answer to a call that timed out) are discarded. Notifications that arrive
//! meanwhile are queued ([`Client::take_notifications`], [`Client::poll_notifications`]).
//!
//! # Units
//!
//! Every public method takes and returns SI ([`crate::units`]); degrees exist only on the wire.

use std::collections::{HashMap, HashSet, VecDeque};
use std::io::{ErrorKind, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpStream, UdpSocket};
use std::time::{Duration, Instant};

use awm_core::Twist;
use prost::Message;

use crate::codes::{frame_type, rpc, sub_code};
use crate::error::KortexError;
use crate::frame::{self, Frame, FrameDecoder, FrameError, HeaderFields};
use crate::messages as wire;
use crate::units::{CyclicFeedback, KinematicLimits, Pose, ReferenceFrame, twist_to_wire};

/// Default TCP port of the arm.
pub const DEFAULT_TCP_PORT: u16 = 10000;
/// Default UDP port of the arm.
pub const DEFAULT_UDP_PORT: u16 = 10001;
/// Number of joints of the 7-DoF Gen3.
pub const GEN3_JOINTS: usize = 7;

/// Most queued notifications; older ones are dropped beyond this.
const MAX_QUEUED_NOTIFICATIONS: usize = 1024;

/// Connection and session settings.
#[derive(Debug, Clone)]
pub struct ClientConfig {
    /// The arm's TCP endpoint (all services), port 10000 on a real arm.
    pub tcp_addr: SocketAddr,
    /// The arm's UDP endpoint (Session and BaseCyclic), port 10001 on a real arm.
    pub udp_addr: SocketAddr,
    /// User name for `CreateSession`.
    pub username: String,
    /// Password for `CreateSession`.
    pub password: String,
    /// Server closes the session after this long without frames (ms on the wire, 0 = never).
    pub session_inactivity_timeout: Duration,
    /// Server stops motion started from this session after this long without frames (ms on the
    /// wire, 0 = never). Keep it short: it bounds how long the arm moves after awm dies or hangs.
    pub connection_inactivity_timeout: Duration,
    /// TCP connect timeout.
    pub connect_timeout: Duration,
    /// Default time to wait for each response.
    pub call_timeout: Duration,
    /// Send a KeepAlive from [`Client::keep_alive_if_due`] when nothing was sent for this long.
    pub keep_alive_interval: Duration,
    /// UDP: send a request this many times in all before giving up (datagrams may be lost).
    pub udp_attempts: u32,
    /// Largest frame accepted from the arm.
    pub max_frame_len: usize,
    /// If set, `(linear m/s, angular rad/s)`: [`Client::send_twist`] saturates every twist to
    /// these norms before sending (PROTOCOL.md 9.4: a client should clamp below the limits).
    pub twist_limits: Option<(f64, f64)>,
}

impl ClientConfig {
    /// Factory settings for an arm at `ip`: ports 10000/10001, admin/admin, session timeout
    /// 35 s, connection timeout 1 s, keep-alive after 150 ms idle, 1 s call timeout.
    pub fn for_ip(ip: std::net::IpAddr) -> Self {
        Self {
            tcp_addr: SocketAddr::new(ip, DEFAULT_TCP_PORT),
            udp_addr: SocketAddr::new(ip, DEFAULT_UDP_PORT),
            username: "admin".into(),
            password: "admin".into(),
            session_inactivity_timeout: Duration::from_secs(35),
            connection_inactivity_timeout: Duration::from_secs(1),
            connect_timeout: Duration::from_secs(3),
            call_timeout: Duration::from_secs(1),
            keep_alive_interval: Duration::from_millis(150),
            udp_attempts: 3,
            max_frame_len: 1 << 20,
            twist_limits: None,
        }
    }

    /// [`ClientConfig::for_ip`] with explicit ports (for the simulator on ephemeral ports).
    pub fn for_ports(ip: std::net::IpAddr, tcp_port: u16, udp_port: u16) -> Self {
        let mut c = Self::for_ip(ip);
        c.tcp_addr.set_port(tcp_port);
        c.udp_addr.set_port(udp_port);
        c
    }

    fn validate(&self) -> Result<(), KortexError> {
        let ms = |d: Duration| d.as_millis();
        for (name, d) in [
            (
                "session_inactivity_timeout",
                self.session_inactivity_timeout,
            ),
            (
                "connection_inactivity_timeout",
                self.connection_inactivity_timeout,
            ),
        ] {
            if ms(d) > u128::from(u32::MAX) {
                return Err(KortexError::Config(format!(
                    "{name} {d:?} does not fit the protocol's u32 milliseconds"
                )));
            }
        }
        if self.call_timeout.is_zero() || self.connect_timeout.is_zero() {
            return Err(KortexError::Config(
                "call_timeout and connect_timeout must be positive".into(),
            ));
        }
        let conn = self.connection_inactivity_timeout;
        if !conn.is_zero() && self.keep_alive_interval * 2 > conn {
            return Err(KortexError::Config(format!(
                "keep_alive_interval {:?} must be at most half of connection_inactivity_timeout {conn:?}",
                self.keep_alive_interval
            )));
        }
        if self.udp_attempts == 0 {
            return Err(KortexError::Config(
                "udp_attempts must be at least 1".into(),
            ));
        }
        if let Some((l, a)) = self.twist_limits
            && !(l.is_finite() && a.is_finite() && l >= 0.0 && a >= 0.0)
        {
            return Err(KortexError::Config(format!(
                "twist_limits ({l}, {a}) must be finite and non-negative"
            )));
        }
        Ok(())
    }

    fn session_info(&self) -> wire::CreateSessionInfo {
        wire::CreateSessionInfo {
            username: self.username.clone(),
            session_inactivity_timeout: self.session_inactivity_timeout.as_millis() as u32,
            password: self.password.clone(),
            connection_inactivity_timeout: self.connection_inactivity_timeout.as_millis() as u32,
        }
    }
}

/// Servoing mode (`Base.ServoingMode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServoingMode {
    /// High-level control through the base (twists, joint speeds); the mode after boot.
    SingleLevel,
    /// The client drives actuators through BaseCyclic at 1 kHz.
    LowLevel,
    /// Bypass.
    Bypass,
}

impl ServoingMode {
    /// The wire value.
    pub fn to_wire(self) -> i32 {
        match self {
            Self::SingleLevel => wire::ServoingMode::SingleLevelServoing as i32,
            Self::LowLevel => wire::ServoingMode::LowLevelServoing as i32,
            Self::Bypass => wire::ServoingMode::BypassServoing as i32,
        }
    }

    /// From the wire value.
    pub fn from_wire(v: i32) -> Option<Self> {
        match wire::ServoingMode::try_from(v).ok()? {
            wire::ServoingMode::SingleLevelServoing => Some(Self::SingleLevel),
            wire::ServoingMode::LowLevelServoing => Some(Self::LowLevel),
            wire::ServoingMode::BypassServoing => Some(Self::Bypass),
            wire::ServoingMode::Unspecified => None,
        }
    }
}

/// Admittance mode (`Base.AdmittanceMode`, PROTOCOL.md section 12): how the arm yields to a
/// hand pushing it (kinesthetic teaching).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AdmittanceMode {
    /// `UNSPECIFIED_ADMITTANCE_MODE` (0): leaves admittance (the arm holds its pose).
    Unspecified,
    /// `CARTESIAN` (1): the tool follows the hand in Cartesian space.
    Cartesian,
    /// `JOINT` (2).
    Joint,
    /// `NULL_SPACE` (3).
    NullSpace,
}

impl AdmittanceMode {
    /// The wire value.
    pub fn to_wire(self) -> i32 {
        match self {
            Self::Unspecified => wire::AdmittanceMode::Unspecified as i32,
            Self::Cartesian => wire::AdmittanceMode::Cartesian as i32,
            Self::Joint => wire::AdmittanceMode::Joint as i32,
            Self::NullSpace => wire::AdmittanceMode::NullSpace as i32,
        }
    }

    /// From the wire value (`None` for an unknown one).
    pub fn from_wire(v: i32) -> Option<Self> {
        Some(match wire::AdmittanceMode::try_from(v).ok()? {
            wire::AdmittanceMode::Unspecified => Self::Unspecified,
            wire::AdmittanceMode::Cartesian => Self::Cartesian,
            wire::AdmittanceMode::Joint => Self::Joint,
            wire::AdmittanceMode::NullSpace => Self::NullSpace,
        })
    }
}

/// A notification received from the arm.
#[derive(Debug, Clone, PartialEq)]
pub enum Notification {
    /// `Base.ArmStateNotification`.
    ArmState {
        /// Subscription handle.
        handle: u16,
        /// New arm state (wire value, see [`wire::ArmState`]).
        state: i32,
        /// When it changed, `(sec, usec)` since the Unix epoch.
        timestamp: Option<(u32, u32)>,
    },
    /// `Base.ServoingModeNotification`.
    ServoingMode {
        /// Subscription handle.
        handle: u16,
        /// New servoing mode (wire value).
        mode: i32,
    },
    /// Any other notification, undecoded.
    Other {
        /// Function uid from `service_info`.
        uid: u32,
        /// Subscription handle.
        handle: u16,
        /// Serialized notification message.
        payload: Vec<u8>,
    },
}

/// Exponential reconnect backoff for a driver's reconnect loop.
#[derive(Debug, Clone)]
pub struct Backoff {
    min: Duration,
    max: Duration,
    next: Duration,
}

impl Backoff {
    /// Delays start at `min` and double up to `max`.
    pub fn new(min: Duration, max: Duration) -> Self {
        Self {
            min,
            max: max.max(min),
            next: min,
        }
    }

    /// The delay to wait before the next attempt; doubles the following one.
    pub fn next_delay(&mut self) -> Duration {
        let d = self.next;
        self.next = (self.next * 2).min(self.max);
        d
    }

    /// Back to the shortest delay (after a successful connect).
    pub fn reset(&mut self) {
        self.next = self.min;
    }
}

fn decode_payload<M: Message + Default>(
    uid: u32,
    addr: SocketAddr,
    bytes: &[u8],
    message: &'static str,
) -> Result<M, KortexError> {
    M::decode(bytes).map_err(|e| KortexError::Decode {
        rpc: rpc::name(uid),
        addr,
        message,
        reason: e.to_string(),
    })
}

/// Turns a response frame into its payload, or the typed error it carries.
fn check_response(frame: Frame, uid: u32, addr: SocketAddr) -> Result<Vec<u8>, KortexError> {
    let f = frame.fields();
    if f.error_code == 0 {
        return Ok(frame.payload);
    }
    let info = wire::ErrorInfo::decode(frame.payload.as_slice()).unwrap_or_default();
    let mut sub = u32::from(f.error_sub_code);
    if sub == 0 {
        sub = info.error_sub_code;
    }
    Err(KortexError::Server {
        rpc: rpc::name(uid),
        addr,
        code: u32::from(f.error_code),
        sub_code: sub,
        text: info.error_sub_string,
    })
}

fn next_id(counter: &mut u16) -> u16 {
    let id = *counter;
    *counter = counter.wrapping_add(1);
    id
}

fn twist_command(frame: ReferenceFrame, twist: &Twist) -> Result<wire::TwistCommand, KortexError> {
    if !twist.is_finite() {
        return Err(KortexError::InvalidArgument {
            rpc: rpc::name(rpc::SEND_TWIST_COMMAND),
            reason: format!("twist has a non-finite component: {twist:?}"),
        });
    }
    Ok(wire::TwistCommand {
        reference_frame: frame.to_wire() as i32,
        twist: Some(twist_to_wire(twist)),
        duration: 0,
    })
}

/// A session with the arm over TCP (port 10000): every service.
pub struct Client {
    stream: TcpStream,
    addr: SocketAddr,
    config: ClientConfig,
    decoder: FrameDecoder,
    read_buf: Vec<u8>,
    session_id: u16,
    next_message_id: u16,
    last_sent: Instant,
    outstanding: HashMap<u16, u32>,
    early: HashMap<u16, Frame>,
    notifications: VecDeque<Notification>,
    subscriptions: HashSet<(u16, u16)>,
    read_timeout: Option<Duration>,
}

impl Client {
    /// Connects to `config.tcp_addr` and creates a session with the configured credentials.
    pub fn connect(config: ClientConfig) -> Result<Self, KortexError> {
        config.validate()?;
        let addr = config.tcp_addr;
        let stream =
            TcpStream::connect_timeout(&addr, config.connect_timeout).map_err(|source| {
                KortexError::Io {
                    op: "connect to",
                    addr,
                    source,
                }
            })?;
        let io = |op: &'static str| move |source| KortexError::Io { op, addr, source };
        stream.set_nodelay(true).map_err(io("set TCP_NODELAY on"))?;
        stream
            .set_write_timeout(Some(config.call_timeout))
            .map_err(io("set write timeout on"))?;
        let mut client = Self {
            stream,
            addr,
            decoder: FrameDecoder::new(config.max_frame_len),
            read_buf: vec![0; 64 * 1024],
            session_id: 0,
            next_message_id: 1,
            last_sent: Instant::now(),
            outstanding: HashMap::new(),
            early: HashMap::new(),
            notifications: VecDeque::new(),
            subscriptions: HashSet::new(),
            read_timeout: None,
            config,
        };
        let info = client.config.session_info();
        let id = client.submit(rpc::CREATE_SESSION, &info)?;
        let frame = client.wait_frame(id, client.config.call_timeout)?;
        let session = frame.fields().session_id;
        check_response(frame, rpc::CREATE_SESSION, addr)?;
        if session == 0 {
            return Err(KortexError::Server {
                rpc: rpc::name(rpc::CREATE_SESSION),
                addr,
                code: crate::codes::error_code::PROTOCOL_SERVER,
                sub_code: sub_code::INVALID_SESSION,
                text: "CreateSession answered with session id 0".into(),
            });
        }
        client.session_id = session;
        Ok(client)
    }

    /// The session id the arm assigned.
    pub fn session_id(&self) -> u16 {
        self.session_id
    }

    /// The arm's address.
    pub fn peer(&self) -> SocketAddr {
        self.addr
    }

    /// The configuration in use.
    pub fn config(&self) -> &ClientConfig {
        &self.config
    }

    /// When the last request was written.
    pub fn last_sent(&self) -> Instant {
        self.last_sent
    }

    // ------------------------------------------------------------ raw calls

    /// Writes a request for `uid` with `body` and returns its message id without waiting.
    pub fn submit<M: Message>(&mut self, uid: u32, body: &M) -> Result<u16, KortexError> {
        let mut id = next_id(&mut self.next_message_id);
        while self.outstanding.contains_key(&id) {
            id = next_id(&mut self.next_message_id);
        }
        let frame = Frame::request(self.session_id, id, uid, body.encode_to_vec());
        let bytes = frame::encode_tcp(&frame).map_err(|source| KortexError::Frame {
            addr: self.addr,
            source,
        })?;
        let addr = self.addr;
        // One write for prefix and frame (PROTOCOL.md 2.1).
        self.stream
            .write_all(&bytes)
            .map_err(|source| KortexError::Io {
                op: "write to",
                addr,
                source,
            })?;
        self.last_sent = Instant::now();
        self.outstanding.insert(id, uid);
        Ok(id)
    }

    /// Waits up to `timeout` for the response to message `id` and returns its payload, or the
    /// typed error it carries. On timeout the id is forgotten and a late response discarded.
    pub fn wait(&mut self, id: u16, timeout: Duration) -> Result<Vec<u8>, KortexError> {
        let uid = self.outstanding.get(&id).copied().unwrap_or(0);
        let frame = self.wait_frame(id, timeout)?;
        check_response(frame, uid, self.addr)
    }

    /// Calls `uid` with `body` and waits for the response payload (default call timeout).
    pub fn call_raw<M: Message>(&mut self, uid: u32, body: &M) -> Result<Vec<u8>, KortexError> {
        self.call_raw_timeout(uid, body, self.config.call_timeout)
    }

    /// [`Client::call_raw`] with an explicit timeout.
    pub fn call_raw_timeout<M: Message>(
        &mut self,
        uid: u32,
        body: &M,
        timeout: Duration,
    ) -> Result<Vec<u8>, KortexError> {
        let id = self.submit(uid, body)?;
        self.wait(id, timeout)
    }

    fn call<M: Message, R: Message + Default>(
        &mut self,
        uid: u32,
        body: &M,
        message: &'static str,
    ) -> Result<R, KortexError> {
        let bytes = self.call_raw(uid, body)?;
        decode_payload(uid, self.addr, &bytes, message)
    }

    /// An RPC whose request is `Empty`: a read of the arm's state or settings.
    fn query<R: Message + Default>(
        &mut self,
        uid: u32,
        message: &'static str,
    ) -> Result<R, KortexError> {
        self.call(uid, &wire::Empty {}, message)
    }

    fn call_empty<M: Message>(&mut self, uid: u32, body: &M) -> Result<(), KortexError> {
        self.call_raw(uid, body).map(|_| ())
    }

    fn wait_frame(&mut self, id: u16, timeout: Duration) -> Result<Frame, KortexError> {
        let uid = self.outstanding.get(&id).copied().unwrap_or(0);
        if let Some(f) = self.early.remove(&id) {
            self.outstanding.remove(&id);
            return Ok(f);
        }
        let deadline = Instant::now() + timeout;
        loop {
            let frame = match self.read_frame(deadline) {
                Ok(Some(f)) => f,
                Ok(None) => {
                    self.outstanding.remove(&id);
                    return Err(KortexError::Timeout {
                        rpc: rpc::name(uid),
                        message_id: id,
                        addr: self.addr,
                        timeout,
                    });
                }
                Err(KortexError::ConnectionClosed { addr, .. }) => {
                    return Err(KortexError::ConnectionClosed {
                        addr,
                        during: format!(" while waiting for {}", rpc::name(uid)),
                    });
                }
                Err(e) => return Err(e),
            };
            if let Some(f) = self.dispatch(frame, Some(id)) {
                self.outstanding.remove(&id);
                return Ok(f);
            }
        }
    }

    /// Routes a received frame: returns it if it answers `awaited`, keeps responses to other
    /// outstanding ids, queues notifications, drops the rest.
    fn dispatch(&mut self, frame: Frame, awaited: Option<u16>) -> Option<Frame> {
        let f = frame.fields();
        match f.frame_type {
            frame_type::RESPONSE => {
                if awaited == Some(f.message_id) && self.outstanding.contains_key(&f.message_id) {
                    Some(frame)
                } else {
                    if self.outstanding.contains_key(&f.message_id) {
                        self.early.insert(f.message_id, frame);
                    }
                    // Otherwise UNREGISTERED_FRAME_RECEIVED: discarded.
                    None
                }
            }
            frame_type::NOTIFICATION => {
                self.queue_notification(&f, frame.payload);
                None
            }
            _ => None, // UNSUPPORTED_FRAME_TYPE: dropped.
        }
    }

    fn queue_notification(&mut self, f: &HeaderFields, payload: Vec<u8>) {
        if !self.subscriptions.contains(&(f.service_id(), f.message_id)) {
            return; // UNREGISTERED_NOTIFICATION_RECEIVED
        }
        let handle = f.message_id;
        let n = match f.uid {
            rpc::ARM_STATE_TOPIC => match wire::ArmStateNotification::decode(payload.as_slice()) {
                Ok(m) => Notification::ArmState {
                    handle,
                    state: m.active_state,
                    timestamp: m.timestamp.map(|t| (t.sec, t.usec)),
                },
                Err(_) => return,
            },
            rpc::SERVOING_MODE_TOPIC => {
                match wire::ServoingModeNotification::decode(payload.as_slice()) {
                    Ok(m) => Notification::ServoingMode {
                        handle,
                        mode: m.servoing_mode,
                    },
                    Err(_) => return,
                }
            }
            uid => Notification::Other {
                uid,
                handle,
                payload,
            },
        };
        if self.notifications.len() >= MAX_QUEUED_NOTIFICATIONS {
            self.notifications.pop_front();
        }
        self.notifications.push_back(n);
    }

    /// Reads until one frame is complete or `deadline` passes (`Ok(None)`).
    fn read_frame(&mut self, deadline: Instant) -> Result<Option<Frame>, KortexError> {
        loop {
            match self.decoder.next_frame() {
                Ok(Some(f)) => return Ok(Some(f)),
                Ok(None) => {}
                Err(FrameError::Undecodable { .. }) => continue, // no usable id: dropped
                Err(source) => {
                    return Err(KortexError::Frame {
                        addr: self.addr,
                        source,
                    });
                }
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            let remaining = (deadline - now).max(Duration::from_micros(100));
            if self.read_timeout != Some(remaining) {
                let addr = self.addr;
                self.stream
                    .set_read_timeout(Some(remaining))
                    .map_err(|source| KortexError::Io {
                        op: "set read timeout on",
                        addr,
                        source,
                    })?;
                self.read_timeout = Some(remaining);
            }
            match self.stream.read(&mut self.read_buf) {
                Ok(0) => {
                    return Err(KortexError::ConnectionClosed {
                        addr: self.addr,
                        during: String::new(),
                    });
                }
                Ok(n) => self.decoder.push(&self.read_buf[..n]),
                Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                    return Ok(None);
                }
                Err(e) if e.kind() == ErrorKind::Interrupted => {}
                Err(source) => {
                    return Err(KortexError::Io {
                        op: "read from",
                        addr: self.addr,
                        source,
                    });
                }
            }
        }
    }

    // ------------------------------------------------------------ session

    /// Sends `Session.KeepAlive` and waits for the reply.
    pub fn keep_alive(&mut self) -> Result<(), KortexError> {
        self.call_empty(rpc::KEEP_ALIVE, &wire::Empty {})
    }

    /// The control loop's keep-alive hook: sends a KeepAlive if nothing was sent for
    /// [`ClientConfig::keep_alive_interval`] as of `now`. Returns whether one was sent. Call it
    /// once per control-loop iteration; never from a thread of its own.
    pub fn keep_alive_if_due(&mut self, now: Instant) -> Result<bool, KortexError> {
        if now.saturating_duration_since(self.last_sent) < self.config.keep_alive_interval {
            return Ok(false);
        }
        self.keep_alive().map(|()| true)
    }

    /// Closes the session (`Session.CloseSession`) and the connection.
    pub fn close(mut self) -> Result<(), KortexError> {
        let r = self.call_empty(rpc::CLOSE_SESSION, &wire::Empty {});
        let _ = self.stream.shutdown(Shutdown::Both);
        r
    }

    /// `Session.GetConnections`: the connections the arm knows.
    pub fn get_connections(&mut self) -> Result<wire::ConnectionList, KortexError> {
        self.query(rpc::GET_CONNECTIONS, "Session.ConnectionList")
    }

    // ------------------------------------------------------------ motion

    /// `Base.SendTwistCommand`: `twist` in m/s and rad/s (sent as deg/s). Saturated first if
    /// [`ClientConfig::twist_limits`] is set. The arm keeps this twist until replaced.
    pub fn send_twist(&mut self, frame: ReferenceFrame, twist: &Twist) -> Result<(), KortexError> {
        let twist = match self.config.twist_limits {
            Some((l, a)) => twist.saturated(l, a),
            None => *twist,
        };
        let cmd = twist_command(frame, &twist)?;
        self.call_empty(rpc::SEND_TWIST_COMMAND, &cmd)
    }

    /// `Base.SendJointSpeedsCommand`: one speed per joint in rad/s (sent as deg/s).
    pub fn send_joint_speeds(&mut self, speeds: &[f64]) -> Result<(), KortexError> {
        if let Some(v) = speeds.iter().find(|v| !v.is_finite()) {
            return Err(KortexError::InvalidArgument {
                rpc: rpc::name(rpc::SEND_JOINT_SPEEDS_COMMAND),
                reason: format!("non-finite joint speed {v}"),
            });
        }
        let msg = wire::JointSpeeds {
            joint_speeds: speeds
                .iter()
                .enumerate()
                .map(|(i, &v)| wire::JointSpeed {
                    joint_identifier: i as u32,
                    value: crate::units::rad_to_deg(v) as f32,
                    duration: 0,
                })
                .collect(),
            duration: 0,
        };
        self.call_empty(rpc::SEND_JOINT_SPEEDS_COMMAND, &msg)
    }

    /// `Base.Stop`.
    pub fn stop(&mut self) -> Result<(), KortexError> {
        self.call_empty(rpc::STOP, &wire::Empty {})
    }

    /// Dead-man halt: a zero twist, then `Stop`, both attempted even if the first fails. Returns
    /// the first error.
    pub fn halt(&mut self) -> Result<(), KortexError> {
        let a = self.send_twist(ReferenceFrame::Base, &Twist::ZERO);
        let b = self.stop();
        a.and(b)
    }

    /// `Base.ApplyEmergencyStop`: the arm halts and enters ARMSTATE_IN_FAULT.
    pub fn apply_emergency_stop(&mut self) -> Result<(), KortexError> {
        self.call_empty(rpc::APPLY_EMERGENCY_STOP, &wire::Empty {})
    }

    /// `Base.ClearFaults`.
    pub fn clear_faults(&mut self) -> Result<(), KortexError> {
        self.call_empty(rpc::CLEAR_FAULTS, &wire::Empty {})
    }

    /// `Base.SetServoingMode`.
    pub fn set_servoing_mode(&mut self, mode: ServoingMode) -> Result<(), KortexError> {
        let msg = wire::ServoingModeInformation {
            servoing_mode: mode.to_wire(),
        };
        self.call_empty(rpc::SET_SERVOING_MODE, &msg)
    }

    /// `Base.SetAdmittance`: enters admittance `mode` (the arm then follows a hand pushing it
    /// and refuses commanded motion, PROTOCOL.md section 12), or leaves it with
    /// [`AdmittanceMode::Unspecified`]. Sent in single-level servoing, like twist commands.
    pub fn set_admittance(&mut self, mode: AdmittanceMode) -> Result<(), KortexError> {
        let msg = wire::Admittance {
            admittance_mode: mode.to_wire(),
        };
        self.call_empty(rpc::SET_ADMITTANCE, &msg)
    }

    /// `Base.GetServoingMode` (`None` for an unspecified or unknown value).
    pub fn get_servoing_mode(&mut self) -> Result<Option<ServoingMode>, KortexError> {
        let m: wire::ServoingModeInformation =
            self.query(rpc::GET_SERVOING_MODE, "Base.ServoingModeInformation")?;
        Ok(ServoingMode::from_wire(m.servoing_mode))
    }

    // ------------------------------------------------------------ state

    /// `Base.GetMeasuredCartesianPose`, in m and rad.
    pub fn get_measured_cartesian_pose(&mut self) -> Result<Pose, KortexError> {
        let p: wire::Pose = self.query(rpc::GET_MEASURED_CARTESIAN_POSE, "Base.Pose")?;
        Ok(Pose::from_wire(&p))
    }

    /// `Base.GetArmState`: the wire `ArmState` value (compare with [`wire::ArmState`]).
    pub fn get_arm_state(&mut self) -> Result<i32, KortexError> {
        let s: wire::ArmStateInformation =
            self.query(rpc::GET_ARM_STATE, "Base.ArmStateInformation")?;
        Ok(s.active_state)
    }

    /// `Base.GetMeasuredJointAngles`, rad.
    pub fn get_measured_joint_angles(&mut self) -> Result<Vec<f64>, KortexError> {
        let a: wire::JointAngles =
            self.query(rpc::GET_MEASURED_JOINT_ANGLES, "Base.JointAngles")?;
        let mut v: Vec<_> = a
            .joint_angles
            .iter()
            .map(|j| (j.joint_identifier, j.value))
            .collect();
        v.sort_by_key(|&(i, _)| i);
        Ok(v.into_iter()
            .map(|(_, d)| crate::units::deg_to_rad(f64::from(d)))
            .collect())
    }

    /// `Base.GetActuatorCount`.
    pub fn get_actuator_count(&mut self) -> Result<u32, KortexError> {
        let a: wire::ActuatorInformation =
            self.query(rpc::GET_ACTUATOR_COUNT, "Base.ActuatorInformation")?;
        Ok(a.count)
    }

    /// `BaseCyclic.RefreshFeedback` over TCP (25 ms refresh); SI.
    pub fn refresh_feedback(&mut self) -> Result<CyclicFeedback, KortexError> {
        let f: wire::Feedback = self.query(rpc::REFRESH_FEEDBACK, "BaseCyclic.Feedback")?;
        Ok(CyclicFeedback::from_wire(&f))
    }

    // ------------------------------------------------------------ limits

    /// `ControlConfig.GetKinematicHardLimits`, SI.
    pub fn get_kinematic_hard_limits(&mut self) -> Result<KinematicLimits, KortexError> {
        let l: wire::KinematicLimits = self.query(
            rpc::GET_KINEMATIC_HARD_LIMITS,
            "ControlConfig.KinematicLimits",
        )?;
        Ok(KinematicLimits::from_wire(&l))
    }

    /// `ControlConfig.GetAllKinematicSoftLimits`, SI, one entry per control mode.
    pub fn get_all_kinematic_soft_limits(&mut self) -> Result<Vec<KinematicLimits>, KortexError> {
        let l: wire::KinematicLimitsList = self.query(
            rpc::GET_ALL_KINEMATIC_SOFT_LIMITS,
            "ControlConfig.KinematicLimitsList",
        )?;
        Ok(l.kinematic_limits_list
            .iter()
            .map(KinematicLimits::from_wire)
            .collect())
    }

    /// `ControlConfig.SetTwistLinearSoftLimit`, m/s, for `mode` (wire `ControlMode` value).
    pub fn set_twist_linear_soft_limit(
        &mut self,
        mode: wire::ControlMode,
        limit: f64,
    ) -> Result<(), KortexError> {
        let msg = wire::TwistLinearSoftLimit {
            control_mode: mode as i32,
            twist_linear_soft_limit: limit as f32,
        };
        self.call_empty(rpc::SET_TWIST_LINEAR_SOFT_LIMIT, &msg)
    }

    /// `ControlConfig.SetTwistAngularSoftLimit`, rad/s (sent as deg/s), for `mode`.
    pub fn set_twist_angular_soft_limit(
        &mut self,
        mode: wire::ControlMode,
        limit: f64,
    ) -> Result<(), KortexError> {
        let msg = wire::TwistAngularSoftLimit {
            control_mode: mode as i32,
            twist_angular_soft_limit: crate::units::rad_to_deg(limit) as f32,
        };
        self.call_empty(rpc::SET_TWIST_ANGULAR_SOFT_LIMIT, &msg)
    }

    /// `ControlConfig.GetControlMode`: the wire `ControlMode` value (compare with
    /// [`wire::ControlMode`]; 6 is CARTESIAN_ADMITTANCE).
    pub fn get_control_mode(&mut self) -> Result<i32, KortexError> {
        let m: wire::ControlModeInformation = self.query(
            rpc::GET_CONTROL_MODE,
            "ControlConfig.ControlModeInformation",
        )?;
        Ok(m.control_mode)
    }

    // ------------------------------------------------------------ notifications

    /// Subscribes to a topic RPC (for example [`rpc::ARM_STATE_TOPIC`]); returns the handle.
    pub fn subscribe(&mut self, topic_uid: u32) -> Result<u16, KortexError> {
        let h: wire::NotificationHandle = self.call(
            topic_uid,
            &wire::NotificationOptions::default(),
            "Common.NotificationHandle",
        )?;
        let handle = (h.identifier & 0xffff) as u16;
        self.subscriptions
            .insert((((topic_uid >> 16) & 0x0fff) as u16, handle));
        Ok(handle)
    }

    /// Subscribes to `Base.ArmStateTopic`.
    pub fn subscribe_arm_state(&mut self) -> Result<u16, KortexError> {
        self.subscribe(rpc::ARM_STATE_TOPIC)
    }

    /// `Base.Unsubscribe` for a Base topic handle.
    pub fn unsubscribe(&mut self, handle: u16) -> Result<(), KortexError> {
        let msg = wire::NotificationHandle {
            identifier: u32::from(handle),
        };
        self.call_empty(rpc::BASE_UNSUBSCRIBE, &msg)?;
        self.subscriptions
            .remove(&(crate::codes::service::BASE, handle));
        Ok(())
    }

    /// Notifications received so far (during calls or polls), oldest first.
    pub fn take_notifications(&mut self) -> Vec<Notification> {
        self.notifications.drain(..).collect()
    }

    /// Reads the socket for up to `timeout` (returning early once a notification is queued) and
    /// returns the queued notifications.
    pub fn poll_notifications(
        &mut self,
        timeout: Duration,
    ) -> Result<Vec<Notification>, KortexError> {
        let deadline = Instant::now() + timeout;
        while self.notifications.is_empty() {
            match self.read_frame(deadline)? {
                Some(f) => {
                    let _ = self.dispatch(f, None);
                }
                None => break,
            }
        }
        Ok(self.take_notifications())
    }
}

/// A session with the arm over UDP (port 10001): Session and BaseCyclic only.
///
/// Datagrams may be lost: each call is sent up to [`ClientConfig::udp_attempts`] times, each
/// attempt waiting [`ClientConfig::call_timeout`] divided by the attempts. A refused port (ICMP
/// port unreachable: the arm's UDP server is gone) is reported at once as
/// [`KortexError::Io`] (a lost connection), not as a timeout. Keep-alive works as for
/// [`Client`]: the caller's loop drives [`CyclicClient::keep_alive_if_due`].
pub struct CyclicClient {
    socket: UdpSocket,
    addr: SocketAddr,
    config: ClientConfig,
    session_id: u16,
    next_message_id: u16,
    last_sent: Instant,
    buf: Vec<u8>,
}

impl CyclicClient {
    /// Binds an ephemeral UDP port, and creates a session on `config.udp_addr`.
    pub fn connect(config: ClientConfig) -> Result<Self, KortexError> {
        config.validate()?;
        let addr = config.udp_addr;
        let io = |op: &'static str| move |source| KortexError::Io { op, addr, source };
        let local: SocketAddr = if addr.is_ipv4() {
            "0.0.0.0:0".parse().expect("literal address")
        } else {
            "[::]:0".parse().expect("literal address")
        };
        let socket = UdpSocket::bind(local).map_err(io("bind a UDP socket for"))?;
        socket.connect(addr).map_err(io("connect UDP socket to"))?;
        let mut c = Self {
            socket,
            addr,
            session_id: 0,
            next_message_id: 1,
            last_sent: Instant::now(),
            buf: vec![0; frame::MAX_UDP_DATAGRAM + 1],
            config,
        };
        let info = c.config.session_info();
        let frame = c.call_frame(rpc::CREATE_SESSION, info.encode_to_vec())?;
        let session = frame.fields().session_id;
        check_response(frame, rpc::CREATE_SESSION, addr)?;
        if session == 0 {
            return Err(KortexError::Server {
                rpc: rpc::name(rpc::CREATE_SESSION),
                addr,
                code: crate::codes::error_code::PROTOCOL_SERVER,
                sub_code: sub_code::INVALID_SESSION,
                text: "CreateSession answered with session id 0".into(),
            });
        }
        c.session_id = session;
        Ok(c)
    }

    /// The session id the arm assigned on UDP.
    pub fn session_id(&self) -> u16 {
        self.session_id
    }

    fn call_frame(&mut self, uid: u32, payload: Vec<u8>) -> Result<Frame, KortexError> {
        let id = next_id(&mut self.next_message_id);
        let frame = Frame::request(self.session_id, id, uid, payload);
        let addr = self.addr;
        let bytes =
            frame::encode_udp(&frame).map_err(|source| KortexError::Frame { addr, source })?;
        let attempts = self.config.udp_attempts;
        let per_try = (self.config.call_timeout / attempts).max(Duration::from_millis(1));
        for _ in 0..attempts {
            self.socket.send(&bytes).map_err(|source| KortexError::Io {
                op: "send to",
                addr,
                source,
            })?;
            self.last_sent = Instant::now();
            let deadline = Instant::now() + per_try;
            loop {
                let now = Instant::now();
                if now >= deadline {
                    break;
                }
                self.socket
                    .set_read_timeout(Some(deadline - now))
                    .map_err(|source| KortexError::Io {
                        op: "set read timeout on",
                        addr,
                        source,
                    })?;
                match self.socket.recv(&mut self.buf) {
                    Ok(n) => {
                        let Ok(f) = frame::decode_udp(&self.buf[..n]) else {
                            continue; // undecodable datagram: dropped
                        };
                        let h = f.fields();
                        if h.frame_type == frame_type::RESPONSE && h.message_id == id {
                            return Ok(f);
                        }
                    }
                    Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                        break;
                    }
                    Err(e) if e.kind() == ErrorKind::Interrupted => {}
                    // Anything else, ConnectionRefused included (an ICMP port unreachable: no
                    // one serves the port, the arm's server is gone), is reported at once as a
                    // lost link rather than after the whole timeout.
                    Err(source) => {
                        return Err(KortexError::Io {
                            op: "receive from",
                            addr,
                            source,
                        });
                    }
                }
            }
        }
        Err(KortexError::Timeout {
            rpc: rpc::name(uid),
            message_id: id,
            addr,
            timeout: self.config.call_timeout,
        })
    }

    fn call_raw(&mut self, uid: u32, payload: Vec<u8>) -> Result<Vec<u8>, KortexError> {
        let f = self.call_frame(uid, payload)?;
        check_response(f, uid, self.addr)
    }

    /// `BaseCyclic.RefreshFeedback`, SI.
    pub fn refresh_feedback(&mut self) -> Result<CyclicFeedback, KortexError> {
        let f = self.refresh_feedback_wire()?;
        Ok(CyclicFeedback::from_wire(&f))
    }

    /// `BaseCyclic.RefreshFeedback`, the wire message (degrees).
    pub fn refresh_feedback_wire(&mut self) -> Result<wire::Feedback, KortexError> {
        let bytes = self.call_raw(rpc::REFRESH_FEEDBACK, Vec::new())?;
        decode_payload(
            rpc::REFRESH_FEEDBACK,
            self.addr,
            &bytes,
            "BaseCyclic.Feedback",
        )
    }

    /// `Session.KeepAlive`.
    pub fn keep_alive(&mut self) -> Result<(), KortexError> {
        self.call_raw(rpc::KEEP_ALIVE, Vec::new()).map(|_| ())
    }

    /// Sends a KeepAlive if nothing was sent for the keep-alive interval (see [`Client`]).
    pub fn keep_alive_if_due(&mut self, now: Instant) -> Result<bool, KortexError> {
        if now.saturating_duration_since(self.last_sent) < self.config.keep_alive_interval {
            return Ok(false);
        }
        self.keep_alive().map(|()| true)
    }

    /// `Session.CloseSession`.
    pub fn close(mut self) -> Result<(), KortexError> {
        self.call_raw(rpc::CLOSE_SESSION, Vec::new()).map(|_| ())
    }
}

impl std::fmt::Debug for Client {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Client")
            .field("addr", &self.addr)
            .field("session_id", &self.session_id)
            .field("next_message_id", &self.next_message_id)
            .field("outstanding", &self.outstanding.len())
            .field("queued_notifications", &self.notifications.len())
            .finish_non_exhaustive()
    }
}

impl std::fmt::Debug for CyclicClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CyclicClient")
            .field("addr", &self.addr)
            .field("session_id", &self.session_id)
            .field("next_message_id", &self.next_message_id)
            .finish_non_exhaustive()
    }
}
