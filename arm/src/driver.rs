//! [`Driver`]: dead-man + backend → `ArmState` (pure, explicit time), and [`run`], the iceoryx2
//! loop of the `awm-arm` binary.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use awm_core::{FramedTwist, MonotonicClock, Timestamp};
use awm_ipc::{
    ArmMode, ArmState, AwmNode, FaultFlags, Heartbeat, IpcError, IpcSettings, MessageKind,
    MsgHeader, TwistCommand, services,
};
use awm_rt::period::Periodic;

use crate::ArmError;
use crate::backend::{Backend, BackendState};
use crate::config::{BackendKind, Config};
use crate::deadman::{Action, Counters, DeadMan, TripReason};
use crate::kortex::KortexBackend;
use crate::mock::MockBackend;

/// The driver's per-tick logic over any backend. Feed it the tick's heartbeats and commands, then
/// call [`finish_tick`](Self::finish_tick).
///
/// Backend errors that are not [fatal](ArmError::is_fatal) never end the driver: they are kept
/// for the caller to log ([`drain_errors`](Self::drain_errors)); a failed send stops the arm
/// ([`DeadMan::command_failed`]); a backend reporting `Disconnected` or `Fault` holds the dead-man
/// ([`DeadMan::arm_unavailable`]) until it is back, and then only commands stamped after the new
/// link was established execute ([`DeadMan::arm_available`]).
#[derive(Debug)]
pub struct Driver<B: Backend> {
    backend: B,
    deadman: DeadMan,
    pending: Action,
    sequence: u64,
    last: Option<BackendState>,
    errors: Vec<ArmError>,
}

impl<B: Backend> Driver<B> {
    /// A driver with the thresholds of `cfg.driver`. Commands are refused until the backend has
    /// reported its state once.
    pub fn new(backend: B, cfg: &crate::config::DriverConfig) -> Self {
        let mut deadman = DeadMan::new(cfg.max_command_age_ns(), cfg.heartbeat_timeout_ns());
        deadman.arm_unavailable(Timestamp(0), TripReason::LinkLost);
        Self {
            backend,
            deadman,
            pending: Action::None,
            sequence: 0,
            last: None,
            errors: Vec::new(),
        }
    }

    /// The dead-man state.
    pub fn deadman(&self) -> &DeadMan {
        &self.deadman
    }

    /// The backend.
    pub fn backend(&self) -> &B {
        &self.backend
    }

    /// The backend, mutably (to close it, to drain its log).
    pub fn backend_mut(&mut self) -> &mut B {
        &mut self.backend
    }

    /// Hands the non-fatal backend errors since the last call to `f`, oldest first.
    pub fn drain_errors(&mut self, mut f: impl FnMut(&ArmError)) {
        for e in self.errors.drain(..) {
            f(&e);
        }
    }

    /// A heartbeat arrived.
    pub fn heartbeat(&mut self, hb: Result<Heartbeat, IpcError>) {
        self.deadman.on_heartbeat(hb);
    }

    /// A command arrived at `now`.
    pub fn command(&mut self, now: Timestamp, cmd: Result<TwistCommand, IpcError>) {
        let a = self.deadman.on_command(now, cmd);
        self.pending = self.pending.then(a);
    }

    /// Runs the dead-man check, applies the tick's resulting action to the backend, reads the
    /// arm's state (holding the dead-man while the arm is unavailable) and returns the
    /// `ArmState` to publish. Only [fatal](ArmError::is_fatal) errors are returned.
    pub fn finish_tick(&mut self, now: Timestamp) -> Result<ArmState, ArmError> {
        let a = self.deadman.check(now);
        let action = std::mem::replace(&mut self.pending, Action::None).then(a);
        self.apply(now, action)?;
        let s = match self.backend.read_state(now) {
            Ok(s) => s,
            Err(e) => {
                self.keep(e)?;
                self.unreadable_state(now)
            }
        };
        self.last = Some(s);
        match s.mode {
            ArmMode::Guided => {
                // Hand-guided: no command is executed, none is sent.
                let a = self.deadman.arm_guided(now);
                self.apply(now, a)?;
            }
            ArmMode::Disconnected | ArmMode::Fault => {
                let reason = if s.mode == ArmMode::Fault {
                    TripReason::ArmFault
                } else {
                    TripReason::LinkLost
                };
                let a = self.deadman.arm_unavailable(now, reason);
                self.apply(now, a)?;
            }
            _ => match s.connected_since {
                Some(since) => self.deadman.arm_available(since),
                None => {
                    self.deadman.arm_unavailable(now, TripReason::LinkLost);
                }
            },
        }
        Ok(self.arm_state(&s))
    }

    /// Zero twist + stop (shutdown, [`Backend::shutdown`]: the Kortex backend leaves admittance
    /// first); keep calling [`finish_tick`](Self::finish_tick) until the arm is still.
    pub fn shutdown(&mut self, now: Timestamp) -> Result<(), ArmError> {
        self.pending = Action::None;
        let _ = self.deadman.shutdown();
        match self.backend.shutdown(now) {
            Ok(()) => Ok(()),
            Err(e) => self.keep(e),
        }
    }

    /// A non-fatal error is kept for [`drain_errors`](Self::drain_errors); a fatal one returned.
    fn keep(&mut self, e: ArmError) -> Result<(), ArmError> {
        if e.is_fatal() {
            return Err(e);
        }
        self.errors.push(e);
        Ok(())
    }

    fn apply(&mut self, now: Timestamp, action: Action) -> Result<(), ArmError> {
        let r = match action {
            Action::None => return Ok(()),
            Action::Send(tw) => self.backend.send_twist(now, tw),
            Action::Stop => self.backend.stop(now),
        };
        let Err(e) = r else { return Ok(()) };
        self.keep(e)?;
        if let Action::Send(_) = action {
            // Refused, or the link dropped: stop, and never resume this command.
            if self.deadman.command_failed(now) == Action::Stop
                && let Err(e) = self.backend.stop(now)
            {
                self.keep(e)?;
            }
        }
        Ok(())
    }

    /// The state published when the backend could not read one: the last known pose, no
    /// motion claimed, `COMMUNICATION` fault.
    fn unreadable_state(&self, now: Timestamp) -> BackendState {
        let base = self.last.unwrap_or(BackendState {
            timestamp: now,
            position: [0.0; 3],
            orientation: [0.0, 0.0, 0.0, 1.0],
            twist_linear: [0.0; 3],
            twist_angular: [0.0; 3],
            active_setpoint: FramedTwist::ZERO,
            mode: ArmMode::Disconnected,
            fault_flags: 0,
            connected_since: None,
        });
        BackendState {
            timestamp: now,
            fault_flags: base.fault_flags | FaultFlags::COMMUNICATION,
            ..base
        }
    }

    fn arm_state(&mut self, s: &BackendState) -> ArmState {
        let mode = match s.mode {
            m @ (ArmMode::Fault | ArmMode::Disconnected | ArmMode::Guided) => m,
            _ => self.deadman.mode(),
        };
        let msg = ArmState {
            header: MsgHeader::new(MessageKind::ArmState, s.timestamp, self.sequence),
            position: s.position,
            orientation: s.orientation,
            twist_linear: s.twist_linear,
            twist_angular: s.twist_angular,
            mode: mode as u32,
            fault_flags: s.fault_flags | self.deadman.fault_flags(),
        };
        self.sequence = self.sequence.wrapping_add(1);
        msg
    }
}

fn ipc(what: &'static str) -> impl FnOnce(IpcError) -> ArmError {
    move |source| ArmError::Ipc { what, source }
}

/// How the loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunReport {
    /// Dead-man counters.
    pub counters: Counters,
    /// Ticks run.
    pub ticks: u64,
    /// Ticks that started more than one period late.
    pub late_ticks: u64,
    /// Non-fatal backend errors (link lost, refused, fault).
    pub backend_errors: u64,
    /// Ticks that published mode `Disconnected`.
    pub disconnected_ticks: u64,
    /// The arm was still when the loop exited.
    pub still_at_exit: bool,
}

/// The driver loop with the backend of `cfg.driver.backend`: connects the backend (Kortex:
/// wrong credentials end here with [`ArmError::Credentials`]), opens the node and services, runs
/// at `cfg.driver.loop_rate_hz` until `terminate` is set, then stops the arm, publishes its
/// state until it is still (at most 2 s), closes the backend and returns. `log` gets one line
/// per notable event.
pub fn run(
    cfg: &Config,
    settings: &IpcSettings,
    terminate: &AtomicBool,
    mut log: impl FnMut(&str),
) -> Result<RunReport, ArmError> {
    // The binary has checked this against the file already; a library caller gets the same
    // refusal (no backend named, or kortex without its section) instead of a guess.
    let file = crate::config::builtin_path();
    match cfg.check_backend(&file)? {
        BackendKind::Mock => run_with(
            MockBackend::new(cfg.mock.clone()),
            cfg,
            settings,
            terminate,
            &mut log,
        ),
        BackendKind::Kortex => {
            let k = cfg.kortex_section(&file)?;
            log(&format!(
                "kortex: connecting to {} as {:?} (feedback over {:?}, RPC timeout {} ms, \
                 connection inactivity timeout {} ms)",
                crate::kortex::address(k),
                k.username,
                k.feedback,
                k.rpc_timeout_ms,
                k.connection_inactivity_timeout_ms,
            ));
            let mut backend = KortexBackend::new(k)?;
            backend.drain_log(&mut |l| log(&format!("kortex: {l}")));
            run_with(backend, cfg, settings, terminate, &mut log)
        }
    }
}

/// Logs repeated identical errors at most once per second, with the count of the others.
#[derive(Debug, Default)]
struct ErrorLog {
    last: String,
    at: Option<Timestamp>,
    suppressed: u64,
}

impl ErrorLog {
    fn log(&mut self, now: Timestamp, e: &ArmError, log: &mut dyn FnMut(&str)) {
        let msg = e.to_string();
        let recent = self.at.is_some_and(|t| now.since(t) < 1_000_000_000);
        if msg == self.last && recent {
            self.suppressed += 1;
            return;
        }
        if self.suppressed > 0 {
            log(&format!(
                "(the previous error repeated {} times)",
                self.suppressed
            ));
        }
        log(&msg);
        self.last = msg;
        self.at = Some(now);
        self.suppressed = 0;
    }
}

/// [`run`] with a given backend.
pub fn run_with<B: Backend>(
    backend: B,
    cfg: &Config,
    settings: &IpcSettings,
    terminate: &AtomicBool,
    log: &mut dyn FnMut(&str),
) -> Result<RunReport, ArmError> {
    let node = AwmNode::open(settings, &cfg.driver.node_name).map_err(ipc("opening the node"))?;
    for dead in &node.cleanup_report().dead {
        log(&format!(
            "removed dead node {} (pid {:?}, name {:?}): {:?}",
            dead.id, dead.pid, dead.name, dead.result
        ));
    }
    let twist = services::twist_cmd(&node).map_err(ipc("opening twist_cmd"))?;
    let twist_sub = services::subscriber(&twist).map_err(ipc("subscribing to twist_cmd"))?;
    let hb = services::heartbeat(&node).map_err(ipc("opening heartbeat"))?;
    let hb_sub = services::subscriber(&hb).map_err(ipc("subscribing to heartbeat"))?;
    let state = services::arm_state(&node).map_err(ipc("opening arm_state"))?;
    let state_pub = services::publisher(&state).map_err(ipc("publishing on arm_state"))?;

    log(&format!(
        "running: backend {}, loop {} Hz, command age limit {} ms, heartbeat timeout {} ms, \
         services under {}/ in {}",
        backend.name(),
        cfg.driver.loop_rate_hz,
        cfg.driver.max_command_age_ns() / 1_000_000,
        cfg.driver.heartbeat_timeout_ms,
        settings.namespace,
        settings.root_path.display()
    ));
    let name = backend.name();
    let mut driver = Driver::new(backend, &cfg.driver);
    let period = Duration::from_nanos(cfg.driver.loop_period_ns());
    let mut periodic = Periodic::new(MonotonicClock, period, Duration::ZERO)?;
    let mut report = RunReport {
        counters: Counters::default(),
        ticks: 0,
        late_ticks: 0,
        backend_errors: 0,
        disconnected_ticks: 0,
        still_at_exit: false,
    };
    let mut errors = ErrorLog::default();
    let mut shutdown_since: Option<Timestamp> = None;
    let mut was_active = false;
    let mut was_mode = None;
    loop {
        let now = MonotonicClock::now();
        if shutdown_since.is_none() && terminate.load(Ordering::SeqCst) {
            log("termination requested: zero twist + stop");
            driver.shutdown(now)?;
            shutdown_since = Some(now);
        }
        loop {
            match services::receive(&hb_sub) {
                Ok(None) => break,
                Ok(Some(h)) => driver.heartbeat(Ok(h)),
                Err(e @ IpcError::Receive { .. }) => return Err(ipc("receiving heartbeat")(e)),
                Err(e) => driver.heartbeat(Err(e)),
            }
        }
        loop {
            match services::receive(&twist_sub) {
                Ok(None) => break,
                Ok(Some(c)) if shutdown_since.is_none() => driver.command(now, Ok(c)),
                Ok(Some(_)) => {}
                Err(e @ IpcError::Receive { .. }) => return Err(ipc("receiving twist_cmd")(e)),
                Err(e) => {
                    log(&format!("invalid command treated as zero: {e}"));
                    driver.command(now, Err(e));
                }
            }
        }
        let msg = driver.finish_tick(now)?;
        services::send(&state_pub, msg).map_err(ipc("publishing ArmState"))?;
        report.ticks += 1;
        driver
            .backend_mut()
            .drain_log(&mut |l| log(&format!("{name}: {l}")));
        driver.drain_errors(|e| {
            report.backend_errors += 1;
            errors.log(now, e, log);
        });

        let mode = msg.mode();
        if mode == Some(ArmMode::Disconnected) {
            report.disconnected_ticks += 1;
        }
        if mode != was_mode {
            let notable =
                |m: Option<ArmMode>| matches!(m, Some(ArmMode::Disconnected | ArmMode::Guided));
            if notable(mode) || notable(was_mode) {
                let name =
                    |m: Option<ArmMode>| m.map_or("unknown".to_string(), |m| format!("{m:?}"));
                log(&format!("arm {} (was {})", name(mode), name(was_mode)));
            }
            was_mode = mode;
        }
        let active = driver.deadman().active().is_some();
        if active != was_active {
            if active {
                log("moving: executing fresh commands");
            } else {
                let why = match driver.deadman().last_trip() {
                    _ if shutdown_since.is_some() => "shutdown",
                    Some(TripReason::CommandTimeout) => "command older than 2 streamer periods",
                    Some(TripReason::HeartbeatTimeout) => "heartbeat timeout",
                    Some(TripReason::DaemonState) => "daemon not running",
                    Some(TripReason::InvalidCommand) => "invalid command",
                    Some(TripReason::LinkLost) => "link to the arm lost",
                    Some(TripReason::ArmFault) => "arm in fault",
                    Some(TripReason::CommandFailed) => "command refused by the arm",
                    Some(TripReason::Guided) => "arm hand-guided (admittance)",
                    None => "stopped",
                };
                log(&format!("dead-man stop: {why}"));
            }
            was_active = active;
        }

        if let Some(since) = shutdown_since {
            let still = msg
                .twist_linear
                .iter()
                .chain(&msg.twist_angular)
                .all(|v| *v == 0.0);
            if still || now.since(since) > 2_000_000_000 {
                report.still_at_exit = still;
                break;
            }
        }

        // The next deadline not already past; a tick that ran past a whole period skips (and
        // counts) the deadlines it missed.
        let wake = periodic.wait();
        report.late_ticks += u64::from(wake.missed > 0);
    }
    report.counters = driver.deadman().counters();
    driver.backend_mut().close()?;
    driver
        .backend_mut()
        .drain_log(&mut |l| log(&format!("{name}: {l}")));
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{DriverConfig, MockConfig};
    use awm_ipc::{DaemonState, Frame};

    const MS: u64 = 1_000_000;

    /// The whole chain with virtual time: 40 Hz commands, then silence; the arm is still within
    /// 2 periods + latency + deceleration + one loop period.
    #[test]
    fn silence_brings_the_mock_to_rest_within_the_budget() {
        let dcfg = DriverConfig::default();
        let mcfg = MockConfig::default();
        let mut d = Driver::new(MockBackend::new(mcfg.clone()), &dcfg);
        let lin = [0.02, 0.0, 0.0];
        let mut last_cmd = 0;
        let mut t = 1_000 * MS;
        let mut seq = 0;
        let mut zero_at = None;
        while t < 3_000 * MS {
            if t < 2_000 * MS && t.is_multiple_of(25 * MS) {
                let mut h = Heartbeat::new(Timestamp(t), seq, DaemonState::Running, seq);
                h.pid = 1;
                d.heartbeat(Ok(h));
                let c = TwistCommand::new(Timestamp(t), seq, Frame::Base, lin, [0.0; 3]);
                d.command(Timestamp(t), Ok(c));
                seq += 1;
                last_cmd = t;
            }
            let s = d.finish_tick(Timestamp(t)).unwrap();
            if t > 1_500 * MS && t < 2_000 * MS {
                assert_eq!(s.twist_linear, lin);
            }
            if t >= 2_000 * MS && zero_at.is_none() && s.twist_linear == [0.0; 3] {
                zero_at = Some(t);
            }
            t += 5 * MS;
        }
        let dt = zero_at.unwrap() - last_cmd;
        // 50 ms age + ≤5 ms tick + 5 ms latency + 0.02/2 = 10 ms deceleration.
        assert!(dt <= 70 * MS, "{} ms", dt / MS);
        assert_eq!(d.deadman().counters().trips, 1);
    }

    /// A backend whose link the test takes down and brings back; records what it was sent.
    #[derive(Debug, Default)]
    struct LinkBackend {
        up_since: Option<Timestamp>,
        sent: Vec<(Timestamp, FramedTwist)>,
        stops: u32,
        moving: bool,
    }

    impl Backend for LinkBackend {
        fn name(&self) -> &'static str {
            "link"
        }

        fn send_twist(&mut self, now: Timestamp, twist: FramedTwist) -> Result<(), ArmError> {
            if self.up_since.is_none() {
                return Err(ArmError::LinkLost {
                    backend: "link",
                    op: "send_twist",
                    addr: "test".into(),
                    why: "down".into(),
                });
            }
            self.sent.push((now, twist));
            self.moving = !twist.is_zero();
            Ok(())
        }

        fn stop(&mut self, _now: Timestamp) -> Result<(), ArmError> {
            self.stops += 1;
            self.moving = false;
            Ok(())
        }

        fn read_state(&mut self, now: Timestamp) -> Result<BackendState, ArmError> {
            let v = if self.moving && self.up_since.is_some() {
                0.02
            } else {
                0.0
            };
            Ok(BackendState {
                timestamp: now,
                position: [0.0; 3],
                orientation: [0.0, 0.0, 0.0, 1.0],
                twist_linear: [v, 0.0, 0.0],
                twist_angular: [0.0; 3],
                active_setpoint: FramedTwist::ZERO,
                mode: if self.up_since.is_some() {
                    ArmMode::Idle
                } else {
                    ArmMode::Disconnected
                },
                fault_flags: 0,
                connected_since: self.up_since,
            })
        }
    }

    /// The link drops mid-motion and comes back while the daemon keeps streaming: the driver
    /// reports `Disconnected`, sends nothing while down, and after the reconnect executes only a
    /// command stamped after the new link was established — never the pre-disconnect set-point,
    /// nor a command that was fresh but older than the reconnect.
    #[test]
    fn after_a_reconnect_only_commands_newer_than_the_link_move_the_arm() {
        let dcfg = DriverConfig::default();
        let mut d = Driver::new(
            LinkBackend {
                up_since: Some(Timestamp(500 * MS)),
                ..LinkBackend::default()
            },
            &dcfg,
        );
        let lin = [0.02, 0.0, 0.0];
        let mut seq = 0;
        let mut modes = Vec::new();
        let mut t = 1_000 * MS;
        while t <= 1_300 * MS {
            // The daemon: heartbeat + command every 25 ms, and one command stamped 1151 ms
            // (fresh on arrival at 1155 ms, but older than the reconnect at 1152 ms).
            let stamps: &[u64] = match t / MS {
                1155 => &[1151],
                x if x % 25 == 0 => &[x],
                _ => &[],
            };
            for &ts in stamps {
                let mut h = Heartbeat::new(Timestamp(ts * MS), seq, DaemonState::Running, seq);
                h.pid = 1;
                d.heartbeat(Ok(h));
                let c = TwistCommand::new(Timestamp(ts * MS), seq, Frame::Base, lin, [0.0; 3]);
                d.command(Timestamp(t), Ok(c));
                seq += 1;
            }
            match t / MS {
                // The link drops just before the tick of 1100 ms.
                1100 => d.backend_mut().up_since = None,
                // During the tick of 1150 ms the backend reconnects; the link is up at 1152 ms.
                1150 => d.backend_mut().up_since = Some(Timestamp(1152 * MS)),
                _ => {}
            }
            let s = d.finish_tick(Timestamp(t)).unwrap();
            modes.push((t / MS, s.mode()));
            t += 5 * MS;
        }
        let mode_at = |ms: u64| modes.iter().find(|m| m.0 == ms).unwrap().1;
        assert_eq!(mode_at(1050), Some(ArmMode::Velocity));
        assert_eq!(mode_at(1100), Some(ArmMode::Disconnected));
        assert_eq!(mode_at(1145), Some(ArmMode::Disconnected));
        assert_eq!(mode_at(1150), Some(ArmMode::Holding));
        assert_eq!(mode_at(1170), Some(ArmMode::Holding));
        assert_eq!(mode_at(1175), Some(ArmMode::Velocity));
        let b = d.backend();
        let sent: Vec<u64> = b.sent.iter().map(|(t, _)| t.0 / MS).collect();
        assert!(sent.iter().all(|t| !(1100..1175).contains(t)), "{sent:?}");
        assert_eq!(sent.iter().find(|&&t| t >= 1100), Some(&1175), "{sent:?}");
        // The driver stopped at the loss (dead-man trip, stop deferred by the backend).
        assert_eq!(d.deadman().counters().trips, 1);
        assert!(b.stops >= 1);
        // Refused: the first tick's command (before the backend had reported once), the ones
        // while down (1125), at the reconnect tick (1150) and the one stamped 1151.
        assert_eq!(d.deadman().counters().unavailable, 4);
        // The command of 1100 was accepted and its send found the link down: one error, kept
        // for the log, not fatal.
        let mut errs = Vec::new();
        d.drain_errors(|e| errs.push(e.to_string()));
        assert_eq!(errs.len(), 1, "{errs:?}");
        assert!(errs[0].contains("link to the arm at test lost"), "{errs:?}");
    }
}
