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
//! * Admittance (`Base.SetAdmittance`, PROTOCOL.md 12): in CARTESIAN admittance the tool follows
//!   a scripted hand ([`SimConfig::hand`], `--hand FILE`, [`HandScript`]) and twist / joint-speed
//!   commands are refused; UNSPECIFIED, Stop, a fault, a servoing-mode change and the loss of
//!   the session that entered it leave it (the arm holds). JOINT and NULL_SPACE are refused.
//! * Optionally a motion log ([`SimConfig::motion_log`], `--motion-log`): every set-point change
//!   and session event as a line stamped with the simulator's own `CLOCK_MONOTONIC`
//!   ([`MotionEvent`], [`read_motion_log`]), for tests in other processes.
//!
//! There is no kinematic model: Cartesian motion moves the tool pose and joint-speed motion
//! moves the joint angles, independently.
//!
//! Layout: this file holds the public API (config, snapshot, [`Simulator`]) and the shared
//! state; `server` the sockets and frame handling, `dispatch` the RPCs, `session` sessions,
//! connections and their timeouts, `kinematics` the arm's motion and limits, `notify` the
//! subscriptions' notifications, `motion_log` the log.

mod dispatch;
mod hand;
mod kinematics;
mod motion_log;
mod notify;
mod server;
mod session;

use std::collections::HashMap;
use std::net::{SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use awm_core::Twist;

use crate::messages as wire;
use crate::units::{Pose, ReferenceFrame, deg_to_rad};

pub use hand::{HandError, HandScript};
use kinematics::{Arm, advance, rot_to_euler, stop_motion};
pub use motion_log::{MotionEvent, MotionKind, read_motion_log};
use notify::{flush, set_arm_state};
use session::{Connection, Session};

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
    /// The scripted hand of CARTESIAN admittance (`--hand FILE`, [`HandScript`]): the tool
    /// follows it while the arm is in admittance. `None`: the arm stays still in admittance.
    pub hand: Option<HandScript>,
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
            hand: None,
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
    /// The admittance mode the arm is in (wire `AdmittanceMode`), if any.
    pub admittance: Option<i32>,
    /// The session that entered it (or owns the twist / joint-speed motion), if any.
    pub motion_owner: Option<u16>,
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
    /// Whether a twist or joint-speed set-point is active (and non-zero). Admittance is not a
    /// set-point: see [`SimSnapshot::admittance`].
    pub fn is_moving(&self) -> bool {
        self.twist
            .is_some_and(|(_, t)| t.linear_norm() > 0.0 || t.angular_norm() > 0.0)
            || self
                .joint_speeds_deg
                .is_some_and(|j| j.iter().any(|&v| v != 0.0))
    }
}

/// Everything the threads share under one lock: the arm, sessions, connections, soft limits
/// and counters.
#[derive(Debug)]
struct State {
    arm: Arm,
    /// The scripted hand of admittance mode.
    hand: Option<Arc<hand::HandScript>>,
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

impl State {
    /// A fresh state around `arm`: no sessions or connections, the initial soft limits, zero
    /// counters.
    fn new(arm: Arm) -> Self {
        Self {
            arm,
            hand: None,
            sessions: HashMap::new(),
            next_session: 1,
            connections: HashMap::new(),
            next_connection: 1,
            soft: kinematics::initial_soft_limits(),
            feedback_counter: 0,
            connection_timeouts: 0,
            session_expiries: 0,
            requests: 0,
            idle_connections_closed: 0,
            connections_refused: 0,
        }
    }
}

/// What every simulator thread holds.
#[derive(Debug)]
struct Shared {
    config: SimConfig,
    state: Mutex<State>,
    stop: AtomicBool,
    unresponsive: AtomicBool,
    motion_log: Option<Mutex<std::fs::File>>,
}

/// A running simulator. Dropping it shuts it down.
#[derive(Debug)]
pub struct Simulator {
    shared: Arc<Shared>,
    tcp_addr: SocketAddr,
    udp_addr: SocketAddr,
    threads: Vec<JoinHandle<()>>,
    conn_threads: Arc<Mutex<Vec<JoinHandle<()>>>>,
}

/// Locks the state; a panicked holder does not poison the simulator.
fn lock(m: &Mutex<State>) -> MutexGuard<'_, State> {
    m.lock().unwrap_or_else(|p| p.into_inner())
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
        udp.set_read_timeout(Some(server::POLL))
            .map_err(|source| SimError::Socket {
                op: "set a read timeout on",
                addr: udp_addr,
                source,
            })?;
        let mut state = State::new(Arm::new(&config, Instant::now()));
        state.hand = config.hand.clone().map(Arc::new);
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
                server::accept_loop(&shared, &listener, &conn_threads)
            }));
        }
        {
            let shared = shared.clone();
            threads.push(std::thread::spawn(move || server::udp_loop(&shared, &udp)));
        }
        {
            let shared = shared.clone();
            threads.push(std::thread::spawn(move || {
                session::housekeeping_loop(&shared)
            }));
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
            admittance: a.admittance.map(|(m, _)| m),
            motion_owner: a.motion_owner,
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
