//! A protocol-level Kinova Gen3 simulator: the arm's Kortex server on a TCP and a UDP socket.
//!
//! What it does (PROTOCOL.md conventions throughout, see `kortex/README.md`):
//!
//! * TCP (every service it serves) and UDP (Session and BaseCyclic only), several clients at
//!   once, one thread per TCP connection, one for UDP, one housekeeping thread.
//! * Sessions with credentials, both inactivity timeouts (the connection timeout stops motion
//!   started from the quiet session; the session timeout forgets the session).
//! * Servoing modes (twist and joint speeds need single-level servoing), faults, emergency stop,
//!   ClearFaults, ArmState / ServoingMode notifications.
//! * A twist is integrated into the tool pose until it is replaced, stopped or timed out (no
//!   per-command watchdog, PROTOCOL.md 9.3). Over-limit twists are saturated by default (norms
//!   scaled to the soft limits, direction kept) or refused ([`OverLimit::Reject`]); the
//!   integrator itself never exceeds the current soft limits.
//! * At most [`MAX_TCP_CONNECTIONS`] TCP connections; one without a session is closed after
//!   [`SimConfig::sessionless_timeout`], and while every slot is taken a newcomer evicts the
//!   longest session-less one, so idle connections cannot lock clients out.
//! * Unknown services and methods are answered with UNSUPPORTED_SERVICE / UNSUPPORTED_METHOD;
//!   garbage on TCP closes that connection only.
//! * Optionally a motion log ([`SimConfig::motion_log`], `--motion-log`): every set-point change
//!   and session event as a line stamped with the simulator's own `CLOCK_MONOTONIC`
//!   ([`MotionEvent`], [`read_motion_log`]), for tests in other processes.
//!
//! There is no kinematic model: Cartesian motion moves the tool pose and joint-speed motion
//! moves the joint angles, independently.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::io::{ErrorKind, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use prost::Message;

use crate::codes::{error_code, frame_type, rpc, service, sub_code};
use crate::frame::{self, Frame, FrameDecoder, FrameError, HeaderFields};
use crate::messages as wire;
use crate::units::{Pose, ReferenceFrame, Twist, deg_to_rad, rad_to_deg};

/// Gen3 hard limit on the linear twist norm, m/s (PROTOCOL.md 9.2).
pub const HARD_TWIST_LINEAR: f32 = 0.5;
/// Gen3 hard limit on the angular twist norm, deg/s.
pub const HARD_TWIST_ANGULAR: f32 = 100.0;
/// Gen3 hard joint speed limits, deg/s.
pub const HARD_JOINT_SPEEDS: [f32; 7] = [80.0, 80.0, 80.0, 80.0, 70.0, 70.0, 70.0];
/// Joints of the simulated arm.
pub const JOINTS: usize = 7;
/// Fault bit set in `fault_bank_a` by ApplyEmergencyStop (a mock value).
pub const FAULT_EMERGENCY_STOP: u32 = 1;

/// TCP connections served at once (the slots); see [`SimConfig::sessionless_timeout`] for how
/// one client is kept from holding them all.
pub const MAX_TCP_CONNECTIONS: usize = 64;
const MAX_SESSIONS: usize = 256;
const POLL: Duration = Duration::from_millis(20);
const HOUSEKEEPING: Duration = Duration::from_millis(2);
const STEP: f64 = 0.001;

/// What the simulator does with a twist above the soft limits (PROTOCOL.md 9.4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OverLimit {
    /// Scale the linear and angular parts to the limits, keeping direction (the default).
    #[default]
    Saturate,
    /// Refuse with ERROR_DEVICE / VALUE_IS_ABOVE_MAXIMUM, keeping the previous motion.
    Reject,
}

/// Simulator settings.
#[derive(Debug, Clone)]
pub struct SimConfig {
    /// TCP listen address (port 0 for an ephemeral port).
    pub tcp_addr: SocketAddr,
    /// UDP bind address (port 0 for an ephemeral port).
    pub udp_addr: SocketAddr,
    /// The one user name accepted.
    pub username: String,
    /// Its password.
    pub password: String,
    /// Over-limit twist behaviour.
    pub over_limit: OverLimit,
    /// Largest TCP frame accepted; a longer length prefix closes the connection.
    pub max_frame_len: usize,
    /// Tool pose at start (SI).
    pub initial_pose: Pose,
    /// Joint angles at start, deg.
    pub initial_joints: [f64; JOINTS],
    /// If set, every change of the motion set-point (twist, joint speeds, Stop, e-stop, fault,
    /// servoing-mode change, connection timeout) and every session created or closed is appended
    /// to this file as one line stamped with the simulator's own `CLOCK_MONOTONIC` time (see
    /// [`MotionEvent`]), so a test in another process can tell exactly when the arm stopped.
    pub motion_log: Option<PathBuf>,
    /// How long a TCP connection may stay without a session, from its accept or from the end
    /// of its last session (CloseSession, or the session's own inactivity timeout), before the
    /// simulator closes it (5 s by default; zero: never). While every one of the
    /// [`MAX_TCP_CONNECTIONS`] slots is taken, a new connection also evicts the session-less
    /// connection that has been so the longest, or failing one, the connection quiet the longest
    /// whose sessions are all past their connection inactivity timeout; only when every slot
    /// holds a session that is alive by its own timeouts is the newcomer refused (closed).
    pub sessionless_timeout: Duration,
}

impl Default for SimConfig {
    fn default() -> Self {
        let lo = std::net::Ipv4Addr::LOCALHOST.into();
        Self {
            tcp_addr: SocketAddr::new(lo, 10000),
            udp_addr: SocketAddr::new(lo, 10001),
            username: "admin".into(),
            password: "admin".into(),
            over_limit: OverLimit::Saturate,
            max_frame_len: 1 << 20,
            initial_pose: Pose {
                position: [0.576, 0.0013, 0.434],
                orientation: [deg_to_rad(90.0), 0.0, deg_to_rad(90.0)],
            },
            initial_joints: [0.0, 15.0, 180.0, 230.0, 0.0, 55.0, 90.0],
            motion_log: None,
            sessionless_timeout: Duration::from_secs(5),
        }
    }
}

/// Failure to start the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A socket could not be bound or configured.
    #[error("simulator cannot {op} {addr}: {source}")]
    Socket {
        /// What failed (`"listen on TCP"`, `"bind UDP"`, ...).
        op: &'static str,
        /// The address.
        addr: SocketAddr,
        /// The OS error.
        source: std::io::Error,
    },
    /// The motion log could not be opened.
    #[error("simulator cannot open the motion log {path}: {source}")]
    MotionLog {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// A copy of the simulated arm's state, for tests and tools.
#[derive(Debug, Clone)]
pub struct SimSnapshot {
    /// Tool pose (SI).
    pub pose: Pose,
    /// Active twist set-point as received (SI, after saturation), if any.
    pub twist: Option<(ReferenceFrame, Twist)>,
    /// The last TwistCommand exactly as decoded from the wire (deg/s), if any.
    pub last_wire_twist: Option<wire::TwistCommand>,
    /// Joint angles, deg in [0, 360).
    pub joints_deg: [f64; JOINTS],
    /// Active joint speeds, deg/s, if any.
    pub joint_speeds_deg: Option<[f64; JOINTS]>,
    /// Arm state (wire value).
    pub arm_state: i32,
    /// Servoing mode (wire value).
    pub servoing_mode: i32,
    /// Live sessions.
    pub sessions: usize,
    /// Connection inactivity timeouts that stopped motion.
    pub connection_timeouts: u64,
    /// Sessions forgotten by their inactivity timeout.
    pub session_expiries: u64,
    /// Requests answered so far.
    pub requests: u64,
    /// Open TCP connections.
    pub tcp_connections: usize,
    /// TCP connections the simulator closed because they held no live session: by
    /// [`SimConfig::sessionless_timeout`] or evicted for a newcomer while every slot was taken.
    pub idle_connections_closed: u64,
    /// New TCP connections refused (closed at once) because every slot held a live session.
    pub connections_refused: u64,
    /// Highest linear speed ever integrated, m/s.
    pub max_linear_speed: f64,
    /// Highest angular speed ever integrated, deg/s.
    pub max_angular_speed: f64,
}

impl SimSnapshot {
    /// Whether a twist or joint-speed set-point is active (and non-zero).
    pub fn is_moving(&self) -> bool {
        self.twist
            .is_some_and(|(_, t)| t.linear_norm() > 0.0 || t.angular_norm() > 0.0)
            || self
                .joint_speeds_deg
                .is_some_and(|j| j.iter().any(|&v| v != 0.0))
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Peer {
    Tcp(u32),
    Udp(SocketAddr),
}

#[derive(Debug)]
struct Session {
    peer: Peer,
    connection_id: u32,
    last_rx: Instant,
    session_timeout: Duration,
    connection_timeout: Duration,
    connection_timed_out: bool,
    disconnected: bool,
    /// (service id, topic uid, handle).
    subscriptions: Vec<(u16, u32, u16)>,
}

type Writer = Arc<Mutex<TcpStream>>;

#[derive(Debug)]
struct Connection {
    writer: Writer,
    info: String,
    next_handle: u16,
    /// Since when the connection has had no live session (its accept, or the end of its last
    /// session); `None` while it has one.
    sessionless_since: Option<Instant>,
}

#[derive(Debug)]
struct Arm {
    position: [f64; 3],
    rot: [[f64; 3]; 3],
    twist: Option<(ReferenceFrame, Twist)>,
    last_wire_twist: Option<wire::TwistCommand>,
    joint_speeds: Option<[f64; JOINTS]>,
    joints: [f64; JOINTS],
    base_twist: Twist,
    state: i32,
    mode: i32,
    fault_a: u32,
    motion_owner: Option<u16>,
    last_update: Instant,
    max_lin: f64,
    max_ang: f64,
}

#[derive(Debug)]
struct State {
    arm: Arm,
    sessions: HashMap<u16, Session>,
    next_session: u16,
    connections: HashMap<u32, Connection>,
    next_connection: u32,
    soft: HashMap<i32, wire::KinematicLimits>,
    feedback_counter: u32,
    connection_timeouts: u64,
    session_expiries: u64,
    requests: u64,
    idle_connections_closed: u64,
    connections_refused: u64,
}

#[derive(Debug)]
struct Shared {
    config: SimConfig,
    state: Mutex<State>,
    stop: AtomicBool,
    unresponsive: AtomicBool,
    motion_log: Option<Mutex<std::fs::File>>,
}

impl Shared {
    /// Appends one event to the motion log (if any), stamped now. Called with the state lock
    /// held, so the order of the lines is the order of the set-point changes.
    fn log_motion(&self, session: u16, kind: MotionKind) {
        let Some(file) = &self.motion_log else {
            return;
        };
        let line = MotionEvent {
            t_ns: awm_core::MonotonicClock::now().nanos(),
            session,
            kind,
        }
        .to_line();
        let mut f = file.lock().unwrap_or_else(|p| p.into_inner());
        // A test tool: a failed write loses one line, never the simulator.
        let _ = f.write_all(line.as_bytes());
    }
}

/// One line of the motion log ([`SimConfig::motion_log`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionEvent {
    /// When the simulator applied it, ns of `CLOCK_MONOTONIC` (the clock of
    /// `awm_core::MonotonicClock`, system-wide).
    pub t_ns: u64,
    /// The session it came from (0 for the simulator itself: start, fault, timeouts of no
    /// session).
    pub session: u16,
    /// What happened.
    pub kind: MotionKind,
}

/// What a [`MotionEvent`] records.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MotionKind {
    /// The simulator started serving.
    Started,
    /// A session was created (over UDP if `udp`).
    SessionCreated {
        /// Created on the UDP port.
        udp: bool,
    },
    /// A session was closed with CloseSession.
    SessionClosed,
    /// A session was forgotten by its inactivity timeout (or after its closed connection's
    /// connection timeout).
    SessionExpired,
    /// A twist set-point was accepted, exactly as decoded from the wire (before saturation).
    Twist {
        /// Its reference frame.
        frame: ReferenceFrame,
        /// Linear part, m/s.
        linear: [f32; 3],
        /// Angular part, **deg/s** (wire units).
        angular_deg: [f32; 3],
    },
    /// A joint-speed set-point was accepted.
    JointSpeeds,
    /// `Base.Stop`: motion stopped.
    Stop,
    /// `Base.ApplyEmergencyStop`: motion stopped, arm in fault.
    EmergencyStop,
    /// A fault was injected: motion stopped, arm in fault.
    Fault,
    /// The servoing mode changed (motion stopped) to this wire value.
    ServoingMode(i32),
    /// The connection inactivity timeout of the session stopped its motion.
    ConnectionTimeout,
}

fn frame_name(f: ReferenceFrame) -> &'static str {
    match f {
        ReferenceFrame::Base => "base",
        ReferenceFrame::Tool => "tool",
        ReferenceFrame::Mixed => "mixed",
    }
}

fn parse3(s: &str) -> Option<[f32; 3]> {
    let mut it = s.split(',').map(|x| x.parse::<f32>());
    let v = [it.next()?.ok()?, it.next()?.ok()?, it.next()?.ok()?];
    it.next().is_none().then_some(v)
}

impl MotionEvent {
    /// Whether the event leaves the arm without a (non-zero) set-point: Stop, e-stop, fault,
    /// mode change, connection timeout, or a zero twist.
    pub fn stops_motion(&self) -> bool {
        match self.kind {
            MotionKind::Stop
            | MotionKind::EmergencyStop
            | MotionKind::Fault
            | MotionKind::ServoingMode(_)
            | MotionKind::ConnectionTimeout => true,
            MotionKind::Twist {
                linear,
                angular_deg,
                ..
            } => linear.iter().chain(&angular_deg).all(|v| *v == 0.0),
            _ => false,
        }
    }

    /// Whether the event is a non-zero twist or joint-speed set-point.
    pub fn starts_motion(&self) -> bool {
        matches!(
            self.kind,
            MotionKind::Twist { .. } | MotionKind::JointSpeeds
        ) && !self.stops_motion()
    }

    /// The log line, newline-terminated: `<t_ns> <kind> session=<id> [details]`.
    pub fn to_line(&self) -> String {
        let mut l = format!("{} ", self.t_ns);
        let _ = match self.kind {
            MotionKind::Started => write!(l, "started"),
            MotionKind::SessionCreated { udp } => {
                write!(l, "session_created {}", if udp { "udp" } else { "tcp" })
            }
            MotionKind::SessionClosed => write!(l, "session_closed"),
            MotionKind::SessionExpired => write!(l, "session_expired"),
            MotionKind::Twist {
                frame,
                linear: v,
                angular_deg: w,
            } => write!(
                l,
                "twist {} lin={},{},{} ang_deg={},{},{}",
                frame_name(frame),
                v[0],
                v[1],
                v[2],
                w[0],
                w[1],
                w[2]
            ),
            MotionKind::JointSpeeds => write!(l, "joint_speeds"),
            MotionKind::Stop => write!(l, "stop"),
            MotionKind::EmergencyStop => write!(l, "estop"),
            MotionKind::Fault => write!(l, "fault"),
            MotionKind::ServoingMode(m) => write!(l, "servoing_mode {m}"),
            MotionKind::ConnectionTimeout => write!(l, "connection_timeout"),
        };
        let _ = writeln!(l, " session={}", self.session);
        l
    }

    /// Parses a line written by [`to_line`](Self::to_line); `None` if it is not one.
    pub fn parse(line: &str) -> Option<Self> {
        let mut w = line.split_whitespace();
        let t_ns = w.next()?.parse().ok()?;
        let kind = w.next()?;
        let mut rest: Vec<&str> = w.collect();
        let session = rest
            .iter()
            .position(|x| x.starts_with("session="))
            .map(|i| rest.remove(i))?
            .strip_prefix("session=")?
            .parse()
            .ok()?;
        let kind = match (kind, rest.as_slice()) {
            ("started", []) => MotionKind::Started,
            ("session_created", [t]) => MotionKind::SessionCreated { udp: *t == "udp" },
            ("session_closed", []) => MotionKind::SessionClosed,
            ("session_expired", []) => MotionKind::SessionExpired,
            ("twist", [f, lin, ang]) => MotionKind::Twist {
                frame: match *f {
                    "base" => ReferenceFrame::Base,
                    "tool" => ReferenceFrame::Tool,
                    "mixed" => ReferenceFrame::Mixed,
                    _ => return None,
                },
                linear: parse3(lin.strip_prefix("lin=")?)?,
                angular_deg: parse3(ang.strip_prefix("ang_deg=")?)?,
            },
            ("joint_speeds", []) => MotionKind::JointSpeeds,
            ("stop", []) => MotionKind::Stop,
            ("estop", []) => MotionKind::EmergencyStop,
            ("fault", []) => MotionKind::Fault,
            ("servoing_mode", [m]) => MotionKind::ServoingMode(m.parse().ok()?),
            ("connection_timeout", []) => MotionKind::ConnectionTimeout,
            _ => return None,
        };
        Some(Self {
            t_ns,
            session,
            kind,
        })
    }
}

/// Reads a motion log; lines that do not parse (a partial last line) are skipped.
pub fn read_motion_log(path: &std::path::Path) -> std::io::Result<Vec<MotionEvent>> {
    Ok(std::fs::read_to_string(path)?
        .lines()
        .filter_map(MotionEvent::parse)
        .collect())
}

/// Bytes to write to a connection once the state lock is released.
type Outgoing = Vec<(Writer, Vec<u8>)>;

/// A running simulator. Dropping it shuts it down.
#[derive(Debug)]
pub struct Simulator {
    shared: Arc<Shared>,
    tcp_addr: SocketAddr,
    udp_addr: SocketAddr,
    threads: Vec<JoinHandle<()>>,
    conn_threads: Arc<Mutex<Vec<JoinHandle<()>>>>,
}

fn hard_limits() -> wire::KinematicLimits {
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

fn lock(m: &Mutex<State>) -> MutexGuard<'_, State> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn lock_writer(w: &Writer) -> MutexGuard<'_, TcpStream> {
    w.lock().unwrap_or_else(|p| p.into_inner())
}

impl Simulator {
    /// Binds both sockets and starts serving.
    pub fn start(config: SimConfig) -> Result<Self, SimError> {
        let listener = TcpListener::bind(config.tcp_addr).map_err(|source| SimError::Socket {
            op: "listen on TCP",
            addr: config.tcp_addr,
            source,
        })?;
        let udp = UdpSocket::bind(config.udp_addr).map_err(|source| SimError::Socket {
            op: "bind UDP",
            addr: config.udp_addr,
            source,
        })?;
        let tcp_addr = listener.local_addr().map_err(|source| SimError::Socket {
            op: "read the address of",
            addr: config.tcp_addr,
            source,
        })?;
        let udp_addr = udp.local_addr().map_err(|source| SimError::Socket {
            op: "read the address of",
            addr: config.udp_addr,
            source,
        })?;
        udp.set_read_timeout(Some(POLL))
            .map_err(|source| SimError::Socket {
                op: "set a read timeout on",
                addr: udp_addr,
                source,
            })?;
        let now = Instant::now();
        let mut soft = HashMap::new();
        for m in CONTROL_MODES {
            if m != wire::ControlMode::Unspecified {
                let mut l = hard_limits();
                l.control_mode = m as i32;
                soft.insert(m as i32, l);
            }
        }
        let o = config.initial_pose.orientation;
        let state = State {
            arm: Arm {
                position: config.initial_pose.position,
                rot: euler_to_rot(o),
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
            },
            sessions: HashMap::new(),
            next_session: 1,
            connections: HashMap::new(),
            next_connection: 1,
            soft,
            feedback_counter: 0,
            connection_timeouts: 0,
            session_expiries: 0,
            requests: 0,
            idle_connections_closed: 0,
            connections_refused: 0,
        };
        let motion_log = match &config.motion_log {
            None => None,
            Some(path) => Some(Mutex::new(
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(path)
                    .map_err(|source| SimError::MotionLog {
                        path: path.clone(),
                        source,
                    })?,
            )),
        };
        let shared = Arc::new(Shared {
            config,
            state: Mutex::new(state),
            stop: AtomicBool::new(false),
            unresponsive: AtomicBool::new(false),
            motion_log,
        });
        shared.log_motion(0, MotionKind::Started);
        let conn_threads = Arc::new(Mutex::new(Vec::new()));
        let mut threads = Vec::new();
        {
            let shared = shared.clone();
            let conn_threads = conn_threads.clone();
            threads.push(std::thread::spawn(move || {
                accept_loop(&shared, &listener, &conn_threads)
            }));
        }
        {
            let shared = shared.clone();
            threads.push(std::thread::spawn(move || udp_loop(&shared, &udp)));
        }
        {
            let shared = shared.clone();
            threads.push(std::thread::spawn(move || housekeeping_loop(&shared)));
        }
        Ok(Self {
            shared,
            tcp_addr,
            udp_addr,
            threads,
            conn_threads,
        })
    }

    /// The bound TCP address.
    pub fn tcp_addr(&self) -> SocketAddr {
        self.tcp_addr
    }

    /// The bound UDP address.
    pub fn udp_addr(&self) -> SocketAddr {
        self.udp_addr
    }

    /// A copy of the arm's state, advanced to now.
    pub fn snapshot(&self) -> SimSnapshot {
        let mut st = lock(&self.shared.state);
        advance(&mut st, Instant::now());
        let a = &st.arm;
        SimSnapshot {
            pose: Pose {
                position: a.position,
                orientation: rot_to_euler(&a.rot),
            },
            twist: a.twist,
            last_wire_twist: a.last_wire_twist,
            joints_deg: a.joints,
            joint_speeds_deg: a.joint_speeds,
            arm_state: a.state,
            servoing_mode: a.mode,
            sessions: st.sessions.values().filter(|s| !s.disconnected).count(),
            connection_timeouts: st.connection_timeouts,
            session_expiries: st.session_expiries,
            requests: st.requests,
            tcp_connections: st.connections.len(),
            idle_connections_closed: st.idle_connections_closed,
            connections_refused: st.connections_refused,
            max_linear_speed: a.max_lin,
            max_angular_speed: a.max_ang,
        }
    }

    /// While set, requests are read but never answered (to test client timeouts).
    pub fn set_unresponsive(&self, unresponsive: bool) {
        self.shared
            .unresponsive
            .store(unresponsive, Ordering::SeqCst);
    }

    /// Puts the arm in fault with `bank_a` flags, as a hardware fault would (motion stops).
    pub fn inject_fault(&self, bank_a: u32) {
        let out = {
            let mut st = lock(&self.shared.state);
            advance(&mut st, Instant::now());
            st.arm.fault_a |= bank_a.max(1);
            stop_motion(&mut st.arm);
            self.shared.log_motion(0, MotionKind::Fault);
            set_arm_state(&mut st, wire::ArmState::InFault as i32)
        };
        flush(out);
    }

    /// Stops every thread and closes every socket.
    pub fn shutdown(mut self) {
        self.stop_threads();
    }

    fn stop_threads(&mut self) {
        if self.shared.stop.swap(true, Ordering::SeqCst) {
            return;
        }
        // Wake the blocking accept.
        let _ = TcpStream::connect_timeout(&self.tcp_addr, Duration::from_millis(200));
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        let conns: Vec<_> = self
            .conn_threads
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .drain(..)
            .collect();
        for t in conns {
            let _ = t.join();
        }
    }
}

impl Drop for Simulator {
    fn drop(&mut self) {
        self.stop_threads();
    }
}

// ---------------------------------------------------------------- kinematics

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

fn rot_to_euler(r: &Mat) -> [f64; 3] {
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

fn cartesian_limits(st: &State) -> (f64, f64) {
    let l = &st.soft[&(wire::ControlMode::CartesianJoystick as i32)];
    (
        f64::from(l.twist_linear),
        deg_to_rad(f64::from(l.twist_angular)),
    )
}

fn joint_limits(st: &State) -> [f64; JOINTS] {
    let l = &st.soft[&(wire::ControlMode::AngularJoystick as i32)];
    std::array::from_fn(|i| f64::from(l.joint_speed_limits.get(i).copied().unwrap_or(0.0)))
}

/// Integrates the active set-point up to `now` in steps of at most 1 ms.
fn advance(st: &mut State, now: Instant) {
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

fn stop_motion(arm: &mut Arm) {
    arm.twist = None;
    arm.joint_speeds = None;
    arm.base_twist = Twist::ZERO;
    arm.motion_owner = None;
}

// ---------------------------------------------------------------- notifications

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

fn set_arm_state(st: &mut State, new: i32) -> Outgoing {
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

fn set_mode(st: &mut State, mode: i32) -> Outgoing {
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

fn flush(out: Outgoing) {
    for (w, bytes) in out {
        let mut s = lock_writer(&w);
        if s.write_all(&bytes).is_err() {
            let _ = s.shutdown(Shutdown::Both);
        }
    }
}

// ---------------------------------------------------------------- request handling

/// An RPC failure: code and sub-code.
struct Refusal {
    code: u32,
    sub: u32,
    text: String,
}

fn refuse(code: u32, sub: u32, text: impl Into<String>) -> Refusal {
    Refusal {
        code,
        sub,
        text: text.into(),
    }
}

fn device(sub: u32, text: impl Into<String>) -> Refusal {
    refuse(error_code::DEVICE, sub, text)
}

fn proto(sub: u32, text: impl Into<String>) -> Refusal {
    refuse(error_code::PROTOCOL_SERVER, sub, text)
}

fn decode<M: Message + Default>(payload: &[u8], what: &str) -> Result<M, Refusal> {
    M::decode(payload).map_err(|e| {
        proto(
            sub_code::PAYLOAD_DECODING_ERR,
            format!("payload does not decode as {what}: {e}"),
        )
    })
}

fn response(req: &HeaderFields, session: u16, result: Result<Vec<u8>, Refusal>) -> Frame {
    let mut h = HeaderFields {
        version: 1,
        frame_type: frame_type::RESPONSE,
        device_id: req.device_id,
        session_id: session,
        message_id: req.message_id,
        service_version: req.service_version,
        uid: req.uid,
        ..HeaderFields::default()
    };
    match result {
        Ok(payload) => Frame::new(h, payload),
        Err(r) => {
            h.error_code = r.code as u8;
            h.error_sub_code = r.sub as u16;
            let e = wire::ErrorInfo {
                error_code: r.code,
                error_sub_code: r.sub,
                error_sub_string: r.text,
            };
            Frame::new(h, e.encode_to_vec())
        }
    }
}

fn service_known(service_id: u16) -> bool {
    matches!(
        service_id,
        service::SESSION | service::BASE | service::BASE_CYCLIC | service::CONTROL_CONFIG
    )
}

/// Handles one decoded frame from `peer`; returns the response (if any) and notifications.
fn handle_frame(shared: &Shared, peer: Peer, frame: Frame) -> (Option<Frame>, Outgoing) {
    let h = frame.fields();
    if h.frame_type == frame_type::PING && h.version == 1 {
        let mut pong = frame.clone();
        let mut f = h;
        f.frame_type = frame_type::PONG;
        pong.header = Some(f.pack());
        return (Some(pong), Vec::new());
    }
    if h.frame_type != frame_type::REQUEST {
        return (None, Vec::new()); // not a request: ignored
    }
    let now = Instant::now();
    let mut st = lock(&shared.state);
    advance(&mut st, now);
    st.requests += 1;
    let mut out = Vec::new();
    // Any frame on a valid session counts as activity, even a refused one.
    let session_ok = match st.sessions.get_mut(&h.session_id) {
        Some(s) if s.peer == peer && !s.disconnected && h.session_id != 0 => {
            s.last_rx = now;
            s.connection_timed_out = false;
            true
        }
        _ => false,
    };
    if shared.unresponsive.load(Ordering::SeqCst) {
        return (None, Vec::new());
    }
    let mut session = h.session_id;
    let result = (|| -> Result<Vec<u8>, Refusal> {
        if h.version != 1 {
            return Err(proto(
                sub_code::INCOMPATIBLE_HEADER_VERSION,
                format!("header version {} (only 1 exists)", h.version),
            ));
        }
        if h.device_id != 0 {
            return Err(proto(
                sub_code::INVALID_DEVICE,
                format!(
                    "device id {}: the simulator has no bridged devices",
                    h.device_id
                ),
            ));
        }
        if h.uid == rpc::CREATE_SESSION {
            let (id, payload) = create_session(shared, &mut st, peer, &frame.payload, now)?;
            session = id;
            return Ok(payload);
        }
        if !session_ok {
            return Err(proto(
                sub_code::INVALID_SESSION,
                format!("session {} is not open on this connection", h.session_id),
            ));
        }
        if !service_known(h.service_id()) {
            return Err(proto(
                sub_code::UNSUPPORTED_SERVICE,
                format!("service {} is not served", h.service_id()),
            ));
        }
        if matches!(peer, Peer::Udp(_))
            && !matches!(h.service_id(), service::SESSION | service::BASE_CYCLIC)
        {
            return Err(proto(
                sub_code::UNSUPPORTED_SERVICE,
                format!("service {} is not served on UDP", h.service_id()),
            ));
        }
        serve(
            shared,
            &mut st,
            peer,
            h.session_id,
            h.uid,
            &frame.payload,
            &mut out,
        )
    })();
    drop(st);
    (Some(response(&h, session, result)), out)
}

fn create_session(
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

fn require_motion_ready(st: &State) -> Result<(), Refusal> {
    if st.arm.mode != wire::ServoingMode::SingleLevelServoing as i32 {
        return Err(device(
            sub_code::WRONG_SERVOING_MODE,
            "twist and joint-speed commands need single-level servoing",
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

fn serve(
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
            shared.log_motion(sid, MotionKind::SessionClosed);
            empty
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
            let t = Twist::from_wire(&cmd.twist.unwrap_or_default());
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
            let m = if st.arm.twist.is_some() {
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

// ---------------------------------------------------------------- threads

fn housekeeping_loop(shared: &Shared) {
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
            shared.log_motion(id, MotionKind::SessionExpired);
            if !disconnected {
                st.session_expiries += 1;
            }
        }
        close_sessionless(shared, &mut st, now);
    }
}

/// The TCP connections that hold a live (not disconnected) session.
fn connections_with_session(st: &State) -> std::collections::HashSet<u32> {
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
fn close_sessionless(shared: &Shared, st: &mut State, now: Instant) {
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
fn drop_connection(st: &mut State, id: u32) {
    if let Some(c) = st.connections.remove(&id) {
        let _ = lock_writer(&c.writer).shutdown(Shutdown::Both);
    }
}

/// With every slot taken: the connection to give up for a newcomer, if any. First the one
/// session-less the longest; else the one whose sessions are all past their connection
/// inactivity timeout (the client declared itself dead by its own terms), quiet the longest.
/// A connection with a session alive by its own timeouts is never chosen.
fn eviction_candidate(st: &State, now: Instant) -> Option<u32> {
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

fn accept_loop(shared: &Arc<Shared>, listener: &TcpListener, threads: &Mutex<Vec<JoinHandle<()>>>) {
    for stream in listener.incoming() {
        if shared.stop.load(Ordering::SeqCst) {
            break;
        }
        let Ok(stream) = stream else {
            std::thread::sleep(Duration::from_millis(10));
            continue;
        };
        let peer = stream
            .peer_addr()
            .map(|a| a.to_string())
            .unwrap_or_default();
        let conn_id = {
            let mut st = lock(&shared.state);
            let now = Instant::now();
            if st.connections.len() >= MAX_TCP_CONNECTIONS {
                // Keep the newcomer if an idle (session-less or timed-out) connection can make
                // room: an idle client must not lock every other one out (a Kinova client and
                // awm-arm connect and create their session at once).
                close_sessionless(shared, &mut st, now);
                if st.connections.len() >= MAX_TCP_CONNECTIONS {
                    match eviction_candidate(&st, now) {
                        Some(id) => {
                            drop_connection(&mut st, id);
                            st.idle_connections_closed += 1;
                        }
                        None => {
                            st.connections_refused += 1;
                            let _ = stream.shutdown(Shutdown::Both);
                            continue;
                        }
                    }
                }
            }
            let Ok(w) = stream.try_clone() else { continue };
            let _ = stream.set_nodelay(true);
            let _ = w.set_write_timeout(Some(Duration::from_secs(1)));
            let id = st.next_connection;
            st.next_connection += 1;
            st.connections.insert(
                id,
                Connection {
                    writer: Arc::new(Mutex::new(w)),
                    info: peer,
                    next_handle: 1,
                    sessionless_since: Some(now),
                },
            );
            id
        };
        let shared2 = shared.clone();
        let handle = std::thread::spawn(move || connection_loop(&shared2, stream, conn_id));
        let mut t = threads.lock().unwrap_or_else(|p| p.into_inner());
        t.retain(|h| !h.is_finished());
        t.push(handle);
    }
}

fn connection_loop(shared: &Shared, mut stream: TcpStream, conn_id: u32) {
    let _ = stream.set_read_timeout(Some(POLL));
    let writer = lock(&shared.state)
        .connections
        .get(&conn_id)
        .map(|c| c.writer.clone());
    let mut decoder = FrameDecoder::new(shared.config.max_frame_len);
    let mut buf = vec![0u8; 64 * 1024];
    'outer: while !shared.stop.load(Ordering::SeqCst) {
        match stream.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => decoder.push(&buf[..n]),
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => continue,
            Err(e) if e.kind() == ErrorKind::Interrupted => continue,
            Err(_) => break,
        }
        loop {
            match decoder.next_frame() {
                Ok(Some(frame)) => {
                    let (resp, out) = handle_frame(shared, Peer::Tcp(conn_id), frame);
                    if let (Some(resp), Some(w)) = (resp, &writer)
                        && let Ok(bytes) = frame::encode_tcp(&resp)
                        && lock_writer(w).write_all(&bytes).is_err()
                    {
                        break 'outer;
                    }
                    flush(out);
                }
                Ok(None) => break,
                Err(FrameError::Undecodable { .. } | FrameError::PayloadTooLarge { .. }) => {
                    // No usable message id: the frame is dropped, the stream is still in sync.
                }
                Err(_) => break 'outer, // lost synchronisation: close
            }
        }
    }
    let _ = stream.shutdown(Shutdown::Both);
    let mut st = lock(&shared.state);
    st.connections.remove(&conn_id);
    for s in st.sessions.values_mut() {
        if s.peer == Peer::Tcp(conn_id) {
            s.disconnected = true;
        }
    }
}

fn udp_loop(shared: &Shared, socket: &UdpSocket) {
    let mut buf = vec![0u8; frame::MAX_UDP_DATAGRAM + 1];
    while !shared.stop.load(Ordering::SeqCst) {
        let (n, from) = match socket.recv_from(&mut buf) {
            Ok(x) => x,
            Err(_) => continue,
        };
        let Ok(frame) = frame::decode_udp(&buf[..n]) else {
            continue; // undecodable: no usable id, dropped
        };
        let (resp, _) = handle_frame(shared, Peer::Udp(from), frame);
        if let Some(resp) = resp
            && let Ok(bytes) = frame::encode_udp(&resp)
        {
            let _ = socket.send_to(&bytes, from);
        }
    }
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
    fn motion_log_lines_round_trip() {
        for kind in [
            MotionKind::Started,
            MotionKind::SessionCreated { udp: true },
            MotionKind::SessionClosed,
            MotionKind::SessionExpired,
            MotionKind::Twist {
                frame: ReferenceFrame::Tool,
                linear: [0.02, -0.0, 1e-7],
                angular_deg: [0.0, 0.0, 2.864_789],
            },
            MotionKind::JointSpeeds,
            MotionKind::Stop,
            MotionKind::EmergencyStop,
            MotionKind::Fault,
            MotionKind::ServoingMode(3),
            MotionKind::ConnectionTimeout,
        ] {
            let e = MotionEvent {
                t_ns: 123_456_789_012,
                session: 7,
                kind,
            };
            assert_eq!(MotionEvent::parse(&e.to_line()), Some(e), "{}", e.to_line());
        }
        assert_eq!(MotionEvent::parse("12 twist base lin=1,2"), None);
        assert_eq!(MotionEvent::parse("garbage"), None);
    }

    #[test]
    fn rotation_about_z() {
        let r = rotation([0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        let v = mat_vec(&r, [1.0, 0.0, 0.0]);
        assert!((v[1] - 1.0).abs() < 1e-12 && v[0].abs() < 1e-12);
    }
}
