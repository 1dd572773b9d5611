//! [`KortexBackend`]: a Kinova Gen3 (or `awm-kortex-sim`) driven over the Kortex protocol with
//! the `awm-kortex` client.
//!
//! * **Commands**: [`Backend::send_twist`] → `Base.SendTwistCommand` on the TCP session, once per
//!   command the dead-man accepts (the daemon's ~40 Hz, the high-level rate of the arm). The
//!   frame maps one to one (`Base` → `CARTESIAN_REFERENCE_FRAME_BASE`, `Tool` → `…_TOOL`); the
//!   twist is SI inside awm and converted to deg/s only at the protocol boundary
//!   (`awm_kortex::units`). With `clamp_to_soft_limits` it is first saturated to the arm's
//!   Cartesian soft limits (linear and angular norms, direction kept), read on every connect.
//! * **Stop** (dead-man, shutdown, loss of the daemon): zero twist, then `Base.Stop`
//!   (`ROBOT_NOT_MOVING` tolerated; in fault the zero twist is refused but `Stop` is enough).
//! * **Feedback**: `BaseCyclic.RefreshFeedback` every driver tick, over UDP (own session) or
//!   TCP. Kortex's pose (m, fixed-axis X-Y-Z Euler angles) becomes position + unit quaternion
//!   `[x, y, z, w]`, tool → base ([`crate::orientation`]); the measured twist is the base frame
//!   (simulator convention). `ARMSTATE_IN_FAULT` or a non-zero fault bank → mode `Fault`, fault
//!   bit `CONTROLLER` (the driver then holds at zero).
//! * **Keep-alive**: `Client::keep_alive_if_due` from [`Backend::read_state`], i.e. once per driver
//!   tick — no thread of its own. If the driver loop hangs, all traffic stops and the arm's
//!   connection inactivity timeout (`kortex.connection_inactivity_timeout_ms`) halts it.
//! * **Link loss** (socket error, closed connection, an RPC unanswered within
//!   `kortex.rpc_timeout_ms`, an expired session): the sessions are dropped, `read_state` reports
//!   mode `Disconnected` (fault bit `COMMUNICATION`, last known pose, zero twist) and tries to
//!   connect again — from the driver tick, paced by [`Backoff`] (`reconnect_backoff_min_ms`
//!   doubling up to `…_max_ms`). Every new session is first **halted** (zero twist + Stop, so no
//!   set-point the arm may still hold from the old session survives) and put in single-level
//!   servoing if configured. The backend never re-sends a set-point on its own; the driver only
//!   executes commands stamped after [`BackendState::connected_since`], so nothing from before the
//!   disconnect is ever replayed.
//! * **Errors**: wrong credentials → [`ArmError::Credentials`] (fatal); a wrong servoing mode →
//!   [`ArmError::WrongServoingMode`]; fault / e-stop → [`ArmError::ArmFault`]; any other error
//!   frame → [`ArmError::ArmRefused`] with code and sub-code; link problems →
//!   [`ArmError::LinkLost`]. Only the credentials and a bad client configuration are fatal.

use std::collections::VecDeque;
use std::net::{IpAddr, SocketAddr};
use std::time::{Duration, Instant};

use awm_core::{FramedTwist, MonotonicClock, Timestamp, Twist};
use awm_ipc::{ArmMode, FaultFlags, Frame};
use awm_kortex::codes::sub_code;
use awm_kortex::messages as wire;
use awm_kortex::{
    AdmittanceMode, Backoff, Client, ClientConfig, CyclicClient, CyclicFeedback, KortexError,
    ReferenceFrame, ServoingMode,
};

use crate::ArmError;
use crate::backend::{Backend, BackendState};
use crate::config::{Admittance, FeedbackChannel, KortexConfig};
use awm_core::euler::euler_xyz_to_quaternion;

/// The backend's name in logs and errors.
pub const NAME: &str = "kortex";

/// Most queued log lines (older ones are dropped).
const MAX_LOG_LINES: usize = 256;

/// What the backend did, for the driver's exit report.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct KortexStats {
    /// Successful connects (the first one included).
    pub connects: u64,
    /// Failed connect attempts.
    pub failed_connects: u64,
    /// Links lost while connected.
    pub link_losses: u64,
    /// Twists sent.
    pub twists: u64,
    /// Halts (zero twist + Stop) sent.
    pub stops: u64,
    /// KeepAlives the loop had to send (none while streaming).
    pub keep_alives: u64,
    /// Commands the arm refused.
    pub refusals: u64,
    /// `SetAdmittance(CARTESIAN)` accepted (`kortex.admittance`; once per connect).
    pub admittance_entries: u64,
    /// Twists refused by the backend itself because the arm is hand-guided (never sent).
    pub guided_refusals: u64,
}

#[derive(Debug)]
struct Link {
    tcp: Client,
    udp: Option<CyclicClient>,
    /// When the link was established (after the halt): commands stamped before never execute.
    since: Timestamp,
    /// The arm's Cartesian soft limits (m/s, rad/s), if clamping.
    limits: Option<(f64, f64)>,
    /// `kortex.admittance`: the arm accepted `SetAdmittance(CARTESIAN)` on this link.
    guided: bool,
    /// When to try `SetAdmittance` again after a refusal.
    admittance_retry: Instant,
}

/// A Kinova Gen3 behind the [`Backend`] trait. See the module docs.
pub struct KortexBackend {
    cfg: KortexConfig,
    client: ClientConfig,
    addr: String,
    link: Option<Link>,
    backoff: Backoff,
    next_attempt: Instant,
    failed_attempts: u64,
    last: BackendState,
    setpoint: FramedTwist,
    refusal_flags: u32,
    /// [`Backend::shutdown`] ran: admittance is left and never entered again.
    shut: bool,
    log: VecDeque<String>,
    stats: KortexStats,
}

impl std::fmt::Debug for KortexBackend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Not the config: it holds the password.
        f.debug_struct("KortexBackend")
            .field("addr", &self.addr)
            .field("connected", &self.link.is_some())
            .field("stats", &self.stats)
            .finish_non_exhaustive()
    }
}

fn ms(v: u64) -> Duration {
    Duration::from_millis(v)
}

/// The `awm_kortex` client settings of a (validated) `[kortex]` table.
pub fn client_config(cfg: &KortexConfig) -> Result<ClientConfig, ArmError> {
    let ip: IpAddr = cfg.address.parse().map_err(|_| ArmError::Backend {
        backend: NAME,
        op: "configure",
        why: format!("kortex.address {:?} is not an IP address", cfg.address),
    })?;
    let mut c = ClientConfig::for_ports(ip, cfg.tcp_port, cfg.udp_port);
    c.username = cfg.username.clone();
    c.password = cfg.password.clone();
    c.session_inactivity_timeout = ms(cfg.session_inactivity_timeout_ms);
    c.connection_inactivity_timeout = ms(cfg.connection_inactivity_timeout_ms);
    c.call_timeout = ms(cfg.rpc_timeout_ms);
    c.connect_timeout = ms(cfg.connect_timeout_ms);
    c.keep_alive_interval = ms(cfg.keep_alive_interval_ms);
    // The backend saturates itself, with the limits it read from the arm.
    c.twist_limits = None;
    Ok(c)
}

/// Zero twist then Stop. `Stop` is what counts: `ROBOT_NOT_MOVING` is success, and so is a zero
/// twist refused because the arm is in fault (it is not moving then).
fn halt(c: &mut Client) -> Result<(), KortexError> {
    let zero = c.send_twist(ReferenceFrame::Base, &Twist::ZERO);
    if let Err(e) = &zero
        && e.is_connection_lost()
    {
        return zero;
    }
    match c.stop() {
        Err(e) if e.server_codes().map(|(_, s)| s) == Some(sub_code::ROBOT_NOT_MOVING) => {}
        Err(e) => return Err(e),
        Ok(()) => {}
    }
    match zero {
        Err(e) if !e.is_in_fault() => Err(e),
        _ => Ok(()),
    }
}

/// `Stop` alone (`ROBOT_NOT_MOVING` is success): what the admittance mode sends instead of
/// [`halt`], since it never sends a twist. `Stop` also leaves admittance (mock convention).
fn stop_only(c: &mut Client) -> Result<(), KortexError> {
    match c.stop() {
        Err(e) if e.server_codes().map(|(_, s)| s) == Some(sub_code::ROBOT_NOT_MOVING) => Ok(()),
        r => r,
    }
}

/// An error's text without the `backend kortex: ` prefix (the log already names the backend).
fn plain(e: &ArmError) -> String {
    let s = e.to_string();
    match s.strip_prefix("backend kortex: ") {
        Some(rest) => rest.to_string(),
        None => s,
    }
}

fn finite(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl KortexBackend {
    /// A backend for `cfg` (validated, see [`KortexConfig::validate`]). Tries to connect once
    /// right away: wrong credentials or an unusable configuration are returned as errors; an
    /// unreachable arm is not (the backend starts `Disconnected` and keeps trying from
    /// [`Backend::read_state`]).
    pub fn new(cfg: &KortexConfig) -> Result<Self, ArmError> {
        let client = client_config(cfg)?;
        let addr = client.tcp_addr.to_string();
        let now = MonotonicClock::now();
        let mut b = Self {
            backoff: Backoff::new(
                ms(cfg.reconnect_backoff_min_ms),
                ms(cfg.reconnect_backoff_max_ms),
            ),
            cfg: cfg.clone(),
            client,
            addr,
            link: None,
            next_attempt: Instant::now(),
            failed_attempts: 0,
            last: BackendState {
                timestamp: now,
                position: [0.0; 3],
                orientation: [0.0, 0.0, 0.0, 1.0],
                twist_linear: [0.0; 3],
                twist_angular: [0.0; 3],
                active_setpoint: FramedTwist::ZERO,
                mode: ArmMode::Disconnected,
                fault_flags: FaultFlags::COMMUNICATION,
                connected_since: None,
            },
            setpoint: FramedTwist::ZERO,
            refusal_flags: 0,
            shut: false,
            log: VecDeque::new(),
            stats: KortexStats::default(),
        };
        b.reconnect()?;
        Ok(b)
    }

    /// Whether a session with the arm is open.
    pub fn is_connected(&self) -> bool {
        self.link.is_some()
    }

    /// The arm's TCP address.
    pub fn addr(&self) -> &str {
        &self.addr
    }

    /// Counters.
    pub fn stats(&self) -> KortexStats {
        self.stats
    }

    /// `kortex.admittance` is on and shutdown has not left it: the arm is (to be) hand-guided
    /// and the backend sends no twist.
    fn teaching(&self) -> bool {
        self.cfg.admittance != Admittance::Off && !self.shut
    }

    /// Whether the arm is in admittance on the current link.
    pub fn is_guided(&self) -> bool {
        self.link.as_ref().is_some_and(|l| l.guided)
    }

    /// One `SetAdmittance(CARTESIAN)` on `tcp`.
    fn enter_admittance(tcp: &mut Client) -> Result<(), KortexError> {
        tcp.set_admittance(AdmittanceMode::Cartesian)
    }

    fn note(&mut self, line: String) {
        if self.log.len() >= MAX_LOG_LINES {
            self.log.pop_front();
        }
        self.log.push_back(line);
    }

    /// Maps a client error to the driver's error; see the module docs.
    fn classify(&self, op: &'static str, e: KortexError) -> ArmError {
        if e.is_connection_lost() || e.is_timeout() || matches!(e, KortexError::Decode { .. }) {
            return ArmError::LinkLost {
                backend: NAME,
                op,
                addr: self.addr.clone(),
                why: e.to_string(),
            };
        }
        match e.server_codes() {
            Some((_, sub_code::USER_NOT_FOUND | sub_code::INVALID_PASSWORD)) => {
                ArmError::Credentials {
                    backend: NAME,
                    addr: self.addr.clone(),
                    user: self.cfg.username.clone(),
                    why: e.to_string(),
                }
            }
            Some(_) if e.is_wrong_servoing_mode() => ArmError::WrongServoingMode {
                backend: NAME,
                op,
                why: e.to_string(),
            },
            Some(_) if e.is_in_fault() => ArmError::ArmFault {
                backend: NAME,
                op,
                why: e.to_string(),
            },
            Some((code, sub_code)) => ArmError::ArmRefused {
                backend: NAME,
                op,
                code,
                sub_code,
                why: e.to_string(),
            },
            // A configuration the client refuses or a twist it cannot send: a bug, fatal.
            None => ArmError::Backend {
                backend: NAME,
                op,
                why: e.to_string(),
            },
        }
    }

    /// Classifies `e`; a lost link drops the sessions and schedules the reconnect, a refusal
    /// sets the refusal fault bits until the next accepted twist.
    fn fail(&mut self, op: &'static str, e: KortexError) -> ArmError {
        let sub = e.server_codes().map(|(_, s)| s);
        let err = self.classify(op, e);
        match &err {
            ArmError::LinkLost { .. } => self.drop_link(&err),
            ArmError::WrongServoingMode { .. }
            | ArmError::ArmFault { .. }
            | ArmError::ArmRefused { .. } => {
                self.stats.refusals += 1;
                self.refusal_flags = FaultFlags::CONTROLLER;
                if sub == Some(sub_code::ROBOT_IN_EMERGENCY_STOP) {
                    self.refusal_flags |= FaultFlags::ESTOP;
                }
            }
            _ => {}
        }
        err
    }

    fn drop_link(&mut self, why: &ArmError) {
        if self.link.take().is_none() {
            return;
        }
        self.stats.link_losses += 1;
        self.setpoint = FramedTwist::ZERO;
        let delay = self.backoff.next_delay();
        self.next_attempt = Instant::now() + delay;
        self.note(format!(
            "{}; reconnecting in {} ms",
            plain(why),
            delay.as_millis()
        ));
    }

    fn not_connected(&self, op: &'static str) -> ArmError {
        ArmError::LinkLost {
            backend: NAME,
            op,
            addr: self.addr.clone(),
            why: "not connected (reconnecting)".to_string(),
        }
    }

    /// One connect attempt; on failure the next one is scheduled after the backoff delay.
    /// Only fatal errors (credentials, configuration) are returned.
    fn reconnect(&mut self) -> Result<(), ArmError> {
        match self.connect() {
            Ok((link, notes)) => {
                self.stats.connects += 1;
                let attempts = self.failed_attempts + 1;
                self.failed_attempts = 0;
                self.backoff.reset();
                let udp = link
                    .udp
                    .as_ref()
                    .map_or("none (TCP feedback)".to_string(), |u| {
                        u.session_id().to_string()
                    });
                let limits = link.limits.map_or("not clamped".to_string(), |(l, a)| {
                    format!("clamped to {l} m/s, {a:.4} rad/s")
                });
                self.note(format!(
                    "connected to {} as {:?} (attempt {attempts}): TCP session {}, UDP session \
                     {udp}, halted (zero twist + Stop), twists {limits}{}",
                    self.addr,
                    self.cfg.username,
                    link.tcp.session_id(),
                    notes.iter().map(|n| format!("; {n}")).collect::<String>(),
                ));
                self.setpoint = FramedTwist::ZERO;
                self.refusal_flags = 0;
                self.link = Some(link);
                Ok(())
            }
            Err(e) if e.is_fatal() => Err(e),
            Err(e) => {
                self.stats.failed_connects += 1;
                self.failed_attempts += 1;
                let delay = self.backoff.next_delay();
                self.next_attempt = Instant::now() + delay;
                self.note(format!(
                    "connect attempt {} failed: {}; next attempt in {} ms",
                    self.failed_attempts,
                    plain(&e),
                    delay.as_millis()
                ));
                Ok(())
            }
        }
    }

    /// Opens the sessions and prepares the arm: servoing mode, halt, limits.
    fn connect(&mut self) -> Result<(Link, Vec<String>), ArmError> {
        let mut tcp =
            Client::connect(self.client.clone()).map_err(|e| self.classify("connect (TCP)", e))?;
        let udp = match self.cfg.feedback {
            FeedbackChannel::Udp => match CyclicClient::connect(self.client.clone()) {
                Ok(u) => Some(u),
                Err(e) => {
                    let _ = tcp.close();
                    return Err(self.classify("connect (UDP)", e));
                }
            },
            FeedbackChannel::Tcp => None,
        };
        let mut notes = Vec::new();
        // Only link problems and fatal errors abort the connect; a refusal is reported.
        let soft = |op: &'static str, e: KortexError, notes: &mut Vec<String>| {
            let err = self.classify(op, e);
            if matches!(err, ArmError::LinkLost { .. }) || err.is_fatal() {
                Err(err)
            } else {
                notes.push(plain(&err));
                Ok(())
            }
        };
        if self.cfg.set_single_level_servoing {
            match tcp.get_servoing_mode() {
                Ok(Some(ServoingMode::SingleLevel)) => {}
                Ok(m) => match tcp.set_servoing_mode(ServoingMode::SingleLevel) {
                    Ok(()) => notes.push(format!("servoing mode {m:?} set to single-level")),
                    Err(e) => soft("set_servoing_mode", e, &mut notes)?,
                },
                Err(e) => soft("get_servoing_mode", e, &mut notes)?,
            }
        }
        // A clean slate: stop whatever set-point the arm may still hold (from our previous
        // session, whose connection timeout may not have fired yet). Nothing is resumed. In
        // admittance mode `Stop` alone: no twist is ever sent (and Stop leaves an admittance the
        // old session may have left behind).
        let teaching = self.teaching();
        let clean = if teaching {
            stop_only(&mut tcp)
        } else {
            halt(&mut tcp)
        };
        if let Err(e) = clean {
            soft("halt", e, &mut notes)?;
        }
        let mut limits = None;
        if self.cfg.clamp_to_soft_limits {
            let cartesian = wire::ControlMode::CartesianJoystick as i32;
            match tcp.get_all_kinematic_soft_limits() {
                Ok(list) => match list.iter().find(|l| l.control_mode == cartesian) {
                    Some(l) => limits = Some((l.twist_linear, l.twist_angular)),
                    None => notes.push("no CARTESIAN_JOYSTICK soft limits reported".into()),
                },
                Err(e) => soft("get_all_kinematic_soft_limits", e, &mut notes)?,
            }
            if limits.is_none() {
                match tcp.get_kinematic_hard_limits() {
                    Ok(l) => limits = Some((l.twist_linear, l.twist_angular)),
                    Err(e) => soft("get_kinematic_hard_limits", e, &mut notes)?,
                }
            }
            limits = limits.filter(|&(l, a)| l.is_finite() && a.is_finite() && l > 0.0 && a > 0.0);
        }
        let mut guided = false;
        if teaching {
            match Self::enter_admittance(&mut tcp) {
                Ok(()) => {
                    guided = true;
                    self.stats.admittance_entries += 1;
                    notes.push(
                        "CARTESIAN admittance entered (kortex.admittance): the arm is hand-guided, \
                         no twist is sent"
                            .into(),
                    );
                }
                Err(e) => soft("set_admittance", e, &mut notes)?,
            }
        }
        Ok((
            Link {
                tcp,
                udp,
                since: MonotonicClock::now(),
                limits,
                guided,
                admittance_retry: Instant::now() + ms(self.cfg.reconnect_backoff_max_ms),
            },
            notes,
        ))
    }

    fn disconnected_state(&self, now: Timestamp) -> BackendState {
        BackendState {
            timestamp: now,
            twist_linear: [0.0; 3],
            twist_angular: [0.0; 3],
            active_setpoint: FramedTwist::ZERO,
            mode: ArmMode::Disconnected,
            fault_flags: FaultFlags::COMMUNICATION,
            connected_since: None,
            ..self.last
        }
    }

    fn state_from(&self, fb: &CyclicFeedback, since: Timestamp) -> Result<BackendState, ArmError> {
        let p = &fb.tool_pose;
        let (v, w) = (fb.tool_twist.linear, fb.tool_twist.angular);
        if !(finite(&p.position) && finite(&p.orientation) && finite(&v) && finite(&w)) {
            return Err(ArmError::BadFeedback {
                backend: NAME,
                addr: self.addr.clone(),
                why: format!("non-finite tool pose or twist: {p:?}, {v:?}, {w:?}"),
            });
        }
        let fault = fb.arm_state == wire::ArmState::InFault as i32 || fb.fault_banks != [0, 0];
        // Admittance configured but refused: the arm is neither guided nor to be commanded.
        let not_guided = self.teaching() && !self.is_guided();
        let mode = if fault || not_guided {
            ArmMode::Fault
        } else if self.teaching() {
            ArmMode::Guided
        } else if self.setpoint.is_zero() {
            ArmMode::Idle
        } else {
            ArmMode::Velocity
        };
        Ok(BackendState {
            timestamp: MonotonicClock::now(),
            position: p.position,
            orientation: euler_xyz_to_quaternion(p.orientation),
            twist_linear: v,
            twist_angular: w,
            active_setpoint: self.setpoint,
            mode,
            fault_flags: self.refusal_flags
                | if fault || not_guided {
                    FaultFlags::CONTROLLER
                } else {
                    0
                },
            connected_since: Some(since),
        })
    }
}

impl Backend for KortexBackend {
    fn name(&self) -> &'static str {
        NAME
    }

    fn send_twist(&mut self, _now: Timestamp, twist: FramedTwist) -> Result<(), ArmError> {
        if self.cfg.admittance != Admittance::Off {
            // Teaching: never a twist (the driver refuses commands before they get here).
            self.stats.guided_refusals += 1;
            return Err(ArmError::Guided {
                backend: NAME,
                op: "send_twist",
            });
        }
        let Some(link) = &mut self.link else {
            return Err(self.not_connected("send_twist"));
        };
        let frame = match twist.frame {
            Frame::Base => ReferenceFrame::Base,
            Frame::Tool => ReferenceFrame::Tool,
        };
        let mut t = twist.twist;
        if let Some((l, a)) = link.limits {
            t = t.saturated(l, a);
        }
        match link.tcp.send_twist(frame, &t) {
            Ok(()) => {
                self.stats.twists += 1;
                self.refusal_flags = 0;
                self.setpoint = t.in_frame(twist.frame);
                Ok(())
            }
            Err(e) => Err(self.fail("send_twist", e)),
        }
    }

    fn stop(&mut self, _now: Timestamp) -> Result<(), ArmError> {
        self.setpoint = FramedTwist::ZERO;
        // Disconnected: nothing to send now. Every new session is halted before anything else,
        // and the arm's connection inactivity timeout stops the old session's motion.
        let Some(link) = &mut self.link else {
            return Ok(());
        };
        if self.cfg.admittance != Admittance::Off {
            if !self.shut {
                // Hand-guided: nothing commanded to stop, and Stop would leave admittance.
                return Ok(());
            }
            self.stats.stops += 1;
            return stop_only(&mut link.tcp).map_err(|e| self.fail("stop", e));
        }
        self.stats.stops += 1;
        halt(&mut link.tcp).map_err(|e| self.fail("stop", e))
    }

    fn shutdown(&mut self, now: Timestamp) -> Result<(), ArmError> {
        if self.cfg.admittance == Admittance::Off {
            return self.stop(now);
        }
        self.shut = true;
        self.setpoint = FramedTwist::ZERO;
        let Some(link) = &mut self.link else {
            // The arm leaves admittance when it loses our session (mock convention).
            return Ok(());
        };
        let was_guided = std::mem::replace(&mut link.guided, false);
        let left = if was_guided {
            link.tcp.set_admittance(AdmittanceMode::Unspecified)
        } else {
            Ok(())
        };
        // Stop in any case: it also leaves admittance, and holds.
        self.stats.stops += 1;
        let stopped = stop_only(&mut link.tcp);
        match (left, stopped) {
            (Ok(()), Ok(())) => {
                if was_guided {
                    self.note(
                        "left admittance (SetAdmittance UNSPECIFIED) and sent Stop: the arm holds"
                            .into(),
                    );
                }
                Ok(())
            }
            (Err(e), _) => Err(self.fail("set_admittance", e)),
            (_, Err(e)) => Err(self.fail("stop", e)),
        }
    }

    fn read_state(&mut self, now: Timestamp) -> Result<BackendState, ArmError> {
        if self.link.is_none() && Instant::now() >= self.next_attempt {
            self.reconnect()?;
        }
        let Some(link) = &mut self.link else {
            return Ok(self.disconnected_state(now));
        };
        // Loop-driven keep-alive: only when the session was idle for the interval.
        match link.tcp.keep_alive_if_due(Instant::now()) {
            Ok(sent) => self.stats.keep_alives += u64::from(sent),
            Err(e) => {
                let e = self.fail("keep_alive", e);
                if self.link.is_none() {
                    return Ok(self.disconnected_state(now));
                }
                return Err(e);
            }
        }
        if self.cfg.admittance != Admittance::Off
            && !self.shut
            && !link.guided
            && Instant::now() >= link.admittance_retry
        {
            // SetAdmittance was refused on connect (a fault, say): try again, paced.
            link.admittance_retry = Instant::now() + ms(self.cfg.reconnect_backoff_max_ms);
            match Self::enter_admittance(&mut link.tcp) {
                Ok(()) => {
                    link.guided = true;
                    self.stats.admittance_entries += 1;
                    self.note("CARTESIAN admittance entered: the arm is hand-guided".into());
                }
                Err(e) => {
                    let e = self.fail("set_admittance", e);
                    if self.link.is_none() {
                        return Ok(self.disconnected_state(now));
                    }
                    self.note(plain(&e));
                }
            }
        }
        let Some(link) = &mut self.link else {
            return Ok(self.disconnected_state(now));
        };
        let since = link.since;
        let fb = match &mut link.udp {
            Some(u) => u
                .keep_alive_if_due(Instant::now())
                .and_then(|_| u.refresh_feedback()),
            None => link.tcp.refresh_feedback(),
        };
        match fb {
            Ok(fb) => {
                let s = self.state_from(&fb, since)?;
                self.last = s;
                Ok(s)
            }
            Err(e) => {
                let e = self.fail("refresh_feedback", e);
                if self.link.is_none() {
                    return Ok(self.disconnected_state(now));
                }
                Err(e)
            }
        }
    }

    fn drain_log(&mut self, log: &mut dyn FnMut(&str)) {
        while let Some(l) = self.log.pop_front() {
            log(&l);
        }
    }

    fn close(&mut self) -> Result<(), ArmError> {
        if let Some(link) = self.link.take() {
            if let Some(u) = link.udp
                && let Err(e) = u.close()
            {
                self.note(format!("closing the UDP session: {e}"));
            }
            match link.tcp.close() {
                Ok(()) => self.note(format!("sessions with {} closed", self.addr)),
                Err(e) => self.note(format!("closing the TCP session: {e}")),
            }
        }
        Ok(())
    }
}

/// The arm's address for a config, for messages.
pub fn address(cfg: &KortexConfig) -> String {
    cfg.address
        .parse::<IpAddr>()
        .map(|ip| SocketAddr::new(ip, cfg.tcp_port).to_string())
        .unwrap_or_else(|_| cfg.address.clone())
}

#[cfg(test)]
mod tests {
    use super::*;
    use awm_kortex::{SimConfig, Simulator};
    use std::net::Ipv4Addr;

    const LO: IpAddr = IpAddr::V4(Ipv4Addr::LOCALHOST);

    fn sim_on(tcp: u16, udp: u16, password: &str) -> Simulator {
        Simulator::start(SimConfig {
            tcp_addr: SocketAddr::new(LO, tcp),
            udp_addr: SocketAddr::new(LO, udp),
            password: password.into(),
            ..SimConfig::default()
        })
        .unwrap()
    }

    fn config(sim: &Simulator) -> KortexConfig {
        KortexConfig {
            address: "127.0.0.1".into(),
            tcp_port: sim.tcp_addr().port(),
            udp_port: sim.udp_addr().port(),
            // Generous: the tests share two loaded cores.
            rpc_timeout_ms: 2_000,
            connect_timeout_ms: 2_000,
            reconnect_backoff_min_ms: 20,
            reconnect_backoff_max_ms: 80,
            ..KortexConfig::default()
        }
    }

    fn now() -> Timestamp {
        MonotonicClock::now()
    }

    fn log_of(b: &mut KortexBackend) -> Vec<String> {
        let mut v = Vec::new();
        b.drain_log(&mut |l| v.push(l.to_string()));
        v
    }

    /// `v` m/s along the base x axis.
    fn base_x(v: f64) -> FramedTwist {
        Twist {
            linear: [v, 0.0, 0.0],
            ..Twist::ZERO
        }
        .in_frame(Frame::Base)
    }

    fn wait_until(mut cond: impl FnMut() -> bool) -> bool {
        let end = Instant::now() + Duration::from_secs(20);
        while Instant::now() < end {
            if cond() {
                return true;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        false
    }

    #[test]
    fn streams_twists_in_wire_units_and_reports_the_pose_as_a_quaternion() {
        let sim = sim_on(0, 0, "admin");
        let mut b = KortexBackend::new(&config(&sim)).unwrap();
        assert!(b.is_connected(), "{:?}", log_of(&mut b));
        let s = b.read_state(now()).unwrap();
        assert_eq!(s.mode, ArmMode::Idle);
        assert!(s.connected_since.is_some());
        // The simulator starts at θx = 90°, θz = 90°: the quaternion (½, ½, ½, ½).
        for (i, want) in [0.576, 0.0013, 0.434].iter().enumerate() {
            assert!((s.position[i] - want).abs() < 1e-6, "{:?}", s.position);
        }
        for q in s.orientation {
            assert!((q - 0.5).abs() < 1e-6, "{:?}", s.orientation);
        }
        // 0.5 rad/s about the tool z axis is 28.648 deg/s on the wire, in the TOOL frame.
        let tw = Twist {
            linear: [0.0, 0.03, 0.0],
            angular: [0.0, 0.0, 0.5],
        }
        .in_frame(Frame::Tool);
        b.send_twist(now(), tw).unwrap();
        let w = sim.snapshot().last_wire_twist.unwrap();
        assert_eq!(
            w.reference_frame,
            wire::CartesianReferenceFrame::Tool as i32
        );
        let t = w.twist.unwrap();
        assert!((t.angular_z - 28.647_89).abs() < 1e-3, "{t:?}");
        assert!((t.linear_y - 0.03).abs() < 1e-7, "{t:?}");
        let s = b.read_state(now()).unwrap();
        assert_eq!(s.mode, ArmMode::Velocity);
        assert!((s.twist_angular.iter().map(|w| w * w).sum::<f64>().sqrt() - 0.5).abs() < 1e-5);
        // A base-frame twist goes out as BASE; Stop = zero twist + Stop.
        b.send_twist(
            now(),
            FramedTwist {
                frame: Frame::Base,
                ..tw
            },
        )
        .unwrap();
        assert_eq!(
            sim.snapshot().last_wire_twist.unwrap().reference_frame,
            wire::CartesianReferenceFrame::Base as i32
        );
        b.stop(now()).unwrap();
        assert!(!sim.snapshot().is_moving());
        let s = b.read_state(now()).unwrap();
        assert_eq!(s.mode, ArmMode::Idle);
        assert!(s.is_still());
        assert_eq!(b.stats().twists, 2);
        b.close().unwrap();
        assert_eq!(sim.snapshot().sessions, 0);
    }

    #[test]
    fn twists_are_clamped_to_the_arm_soft_limits() {
        let sim = sim_on(0, 0, "admin");
        let mut b = KortexBackend::new(&config(&sim)).unwrap();
        b.send_twist(
            now(),
            Twist {
                linear: [3.0, 4.0, 0.0],
                angular: [0.0, 0.0, -10.0],
            }
            .in_frame(Frame::Base),
        )
        .unwrap();
        let t = sim.snapshot().last_wire_twist.unwrap().twist.unwrap();
        let lin = (t.linear_x.powi(2) + t.linear_y.powi(2)).sqrt();
        assert!((lin - 0.5).abs() < 1e-6, "{t:?}");
        assert!(
            (t.linear_x / t.linear_y - 0.75).abs() < 1e-5,
            "direction kept: {t:?}"
        );
        assert!((t.angular_z + 100.0).abs() < 1e-3, "{t:?}");
    }

    #[test]
    fn wrong_credentials_are_a_clear_fatal_error() {
        let sim = sim_on(0, 0, "secret");
        let e = KortexBackend::new(&config(&sim)).unwrap_err();
        assert!(e.is_fatal());
        let msg = e.to_string();
        assert!(matches!(e, ArmError::Credentials { .. }), "{msg}");
        for want in [
            "refused user \"admin\"",
            "INVALID_PASSWORD",
            "kortex.password",
        ] {
            assert!(msg.contains(want), "{msg}");
        }
        let e = KortexBackend::new(&KortexConfig {
            username: "operator".into(),
            ..config(&sim)
        })
        .unwrap_err();
        assert!(e.to_string().contains("USER_NOT_FOUND"), "{e}");
    }

    #[test]
    fn a_fault_is_reported_and_refused_twists_map_to_arm_fault() {
        let sim = sim_on(0, 0, "admin");
        let mut b = KortexBackend::new(&config(&sim)).unwrap();
        sim.inject_fault(4);
        let s = b.read_state(now()).unwrap();
        assert_eq!(s.mode, ArmMode::Fault);
        assert_ne!(s.fault_flags & FaultFlags::CONTROLLER, 0);
        let e = b.send_twist(now(), base_x(0.01)).unwrap_err();
        assert!(matches!(e, ArmError::ArmFault { .. }), "{e}");
        assert!(!e.is_fatal());
        assert!(e.to_string().contains("ROBOT_IN_FAULT"), "{e}");
        // The halt still succeeds (Stop is accepted in fault); the link stays up.
        b.stop(now()).unwrap();
        assert!(b.is_connected());
    }

    #[test]
    fn wrong_servoing_mode_is_an_error_or_fixed_on_connect() {
        let sim = sim_on(0, 0, "admin");
        let mut other = Client::connect(client_config(&config(&sim)).unwrap()).unwrap();
        other.set_servoing_mode(ServoingMode::LowLevel).unwrap();
        let mut b = KortexBackend::new(&KortexConfig {
            set_single_level_servoing: false,
            ..config(&sim)
        })
        .unwrap();
        let e = b.send_twist(now(), base_x(0.01)).unwrap_err();
        assert!(matches!(e, ArmError::WrongServoingMode { .. }), "{e}");
        assert!(e.to_string().contains("WRONG_SERVOING_MODE"), "{e}");
        let s = b.read_state(now()).unwrap();
        assert_ne!(s.fault_flags & FaultFlags::CONTROLLER, 0);
        // With set_single_level_servoing the backend switches the arm on connect.
        let mut b = KortexBackend::new(&config(&sim)).unwrap();
        assert_eq!(
            sim.snapshot().servoing_mode,
            wire::ServoingMode::SingleLevelServoing as i32
        );
        assert!(
            log_of(&mut b)
                .iter()
                .any(|l| l.contains("set to single-level")),
        );
        b.send_twist(now(), base_x(0.01)).unwrap();
    }

    #[test]
    fn tcp_feedback_works_too() {
        let sim = sim_on(0, 0, "admin");
        let mut b = KortexBackend::new(&KortexConfig {
            feedback: FeedbackChannel::Tcp,
            ..config(&sim)
        })
        .unwrap();
        let s = b.read_state(now()).unwrap();
        assert_eq!(s.mode, ArmMode::Idle);
        assert!((s.position[0] - 0.576).abs() < 1e-6);
    }

    /// The simulator goes away mid-motion and comes back on the same ports: `Disconnected`
    /// with the last pose, reconnect attempts paced by the doubling backoff, then a new session
    /// that starts halted — the pre-disconnect twist is not re-sent.
    #[test]
    fn reconnects_with_backoff_after_a_restart_and_never_resends_the_old_twist() {
        let sim = sim_on(0, 0, "admin");
        let cfg = config(&sim);
        let (tcp, udp) = (sim.tcp_addr().port(), sim.udp_addr().port());
        let mut b = KortexBackend::new(&cfg).unwrap();
        let first = b.read_state(now()).unwrap();
        b.send_twist(now(), base_x(0.05)).unwrap();
        assert!(sim.snapshot().is_moving());
        sim.shutdown();
        // The link loss shows on the next read (feedback or keep-alive) or send.
        assert!(wait_until(|| {
            b.read_state(now()).unwrap_or(first).mode == ArmMode::Disconnected
        }));
        let s = b.read_state(now()).unwrap();
        assert_eq!(s.fault_flags, FaultFlags::COMMUNICATION);
        assert!(s.is_still() && s.connected_since.is_none());
        assert!(matches!(
            b.send_twist(now(), FramedTwist::ZERO),
            Err(ArmError::LinkLost { .. })
        ));
        b.stop(now()).unwrap();
        // Several failed attempts, with delays 20, 40, 80, 80, ... ms.
        assert!(wait_until(|| {
            b.read_state(now()).unwrap();
            b.stats().failed_connects >= 4
        }));
        let log = log_of(&mut b);
        let delays: Vec<u64> = log
            .iter()
            .filter_map(|l| l.split("next attempt in ").nth(1))
            .filter_map(|r| r.trim_end_matches(" ms").parse().ok())
            .collect();
        assert!(delays.len() >= 4, "{log:?}");
        assert_eq!(&delays[..3], &[40, 80, 80], "{log:?}");
        // Back on the same ports; the new session is halted and nothing moves.
        let sim = sim_on(tcp, udp, "admin");
        let restarted = now();
        assert!(wait_until(|| {
            b.read_state(now()).unwrap().mode != ArmMode::Disconnected
        }));
        let s = b.read_state(now()).unwrap();
        assert_eq!(s.mode, ArmMode::Idle);
        assert!(s.connected_since.unwrap() > restarted);
        assert!(log_of(&mut b).iter().any(|l| l.starts_with("connected to")));
        for _ in 0..20 {
            b.read_state(now()).unwrap();
        }
        let snap = sim.snapshot();
        assert!(!snap.is_moving(), "{snap:?}");
        let w = snap.last_wire_twist.unwrap().twist.unwrap_or_default();
        assert_eq!(
            w,
            wire::Twist::default(),
            "only the halt's zero twist was sent"
        );
        assert_eq!(b.stats().connects, 2);
        assert_eq!(b.stats().link_losses, 1);
    }

    fn sim_with_hand(hand: &str) -> Simulator {
        Simulator::start(SimConfig {
            tcp_addr: SocketAddr::new(LO, 0),
            udp_addr: SocketAddr::new(LO, 0),
            hand: Some(awm_kortex::HandScript::parse(hand, std::path::Path::new("hand")).unwrap()),
            ..SimConfig::default()
        })
        .unwrap()
    }

    fn teaching(sim: &Simulator) -> KortexConfig {
        KortexConfig {
            admittance: Admittance::Cartesian,
            ..config(sim)
        }
    }

    /// With `kortex.admittance = "cartesian"`: admittance on connect, mode `Guided` with the
    /// hand's twist, no twist ever sent (refused by the backend itself), `stop` leaves the arm
    /// guided, `shutdown` leaves admittance and the arm holds.
    #[test]
    fn admittance_guides_the_arm_and_never_sends_a_twist() {
        let sim = sim_with_hand("0 0.01 0 0 0 0 0\n");
        let mut b = KortexBackend::new(&teaching(&sim)).unwrap();
        assert!(b.is_guided(), "{:?}", log_of(&mut b));
        assert_eq!(sim.snapshot().admittance, Some(1));
        assert!(
            log_of(&mut b)
                .iter()
                .any(|l| l.contains("admittance entered"))
        );
        assert!(wait_until(|| {
            let s = b.read_state(now()).unwrap();
            s.mode == ArmMode::Guided && (s.twist_linear[0] - 0.01).abs() < 1e-6
        }));
        let e = b.send_twist(now(), base_x(0.02)).unwrap_err();
        assert!(matches!(e, ArmError::Guided { .. }) && !e.is_fatal(), "{e}");
        b.stop(now()).unwrap();
        assert_eq!(sim.snapshot().admittance, Some(1), "stop left admittance");
        assert!(sim.snapshot().last_wire_twist.is_none(), "a twist was sent");
        assert_eq!(b.stats().guided_refusals, 1);

        b.shutdown(now()).unwrap();
        assert_eq!(sim.snapshot().admittance, None);
        let p = sim.snapshot().pose;
        assert!(wait_until(|| b.read_state(now()).unwrap().is_still()));
        std::thread::sleep(Duration::from_millis(50));
        assert_eq!(sim.snapshot().pose, p, "the arm moved after shutdown");
        assert_eq!(b.read_state(now()).unwrap().mode, ArmMode::Idle);
        assert!(log_of(&mut b).iter().any(|l| l.contains("left admittance")));
        assert!(sim.snapshot().last_wire_twist.is_none(), "a twist was sent");
        b.close().unwrap();
    }

    /// A refused SetAdmittance (wrong servoing mode) reports `Fault` and is retried; a restart
    /// of the arm re-enters admittance on the new session.
    #[test]
    fn admittance_is_retried_after_a_refusal_and_entered_again_after_a_reconnect() {
        let sim = sim_with_hand("0 0 0 0 0 0 0\n");
        let (tcp, udp) = (sim.tcp_addr().port(), sim.udp_addr().port());
        let mut other = Client::connect(client_config(&config(&sim)).unwrap()).unwrap();
        other.set_servoing_mode(ServoingMode::LowLevel).unwrap();
        let cfg = KortexConfig {
            set_single_level_servoing: false,
            ..teaching(&sim)
        };
        let mut b = KortexBackend::new(&cfg).unwrap();
        assert!(!b.is_guided());
        let s = b.read_state(now()).unwrap();
        assert_eq!(s.mode, ArmMode::Fault);
        assert_ne!(s.fault_flags & FaultFlags::CONTROLLER, 0);
        other.set_servoing_mode(ServoingMode::SingleLevel).unwrap();
        assert!(wait_until(
            || b.read_state(now()).unwrap().mode == ArmMode::Guided
        ));
        assert_eq!(b.stats().admittance_entries, 1);
        drop(other);

        sim.shutdown();
        assert!(wait_until(|| {
            b.read_state(now())
                .is_ok_and(|s| s.mode == ArmMode::Disconnected)
        }));
        let sim = sim_on(tcp, udp, "admin");
        assert!(wait_until(
            || b.read_state(now()).unwrap().mode == ArmMode::Guided
        ));
        assert_eq!(sim.snapshot().admittance, Some(1));
        assert_eq!(b.stats().admittance_entries, 2);
        assert!(sim.snapshot().last_wire_twist.is_none(), "a twist was sent");
    }
}
