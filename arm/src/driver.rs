//! [`Driver`]: dead-man + backend → `ArmState` (pure, explicit time), and [`run`], the iceoryx2
//! loop of the `awm-arm` binary.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use awm_core::{MonotonicClock, Timestamp};
use awm_ipc::{
    ArmMode, ArmState, AwmNode, Heartbeat, IpcError, IpcSettings, MessageKind, MsgHeader,
    TwistCommand, services,
};

use crate::ArmError;
use crate::backend::{Backend, BackendState};
use crate::config::Config;
use crate::deadman::{Action, Counters, DeadMan, TripReason};
use crate::mock::MockBackend;

/// The driver's per-tick logic over any backend. Feed it the tick's heartbeats and commands, then
/// call [`finish_tick`](Self::finish_tick).
#[derive(Debug)]
pub struct Driver<B: Backend> {
    backend: B,
    deadman: DeadMan,
    pending: Action,
    sequence: u64,
}

impl<B: Backend> Driver<B> {
    /// A driver with the thresholds of `cfg.driver`.
    pub fn new(backend: B, cfg: &crate::config::DriverConfig) -> Self {
        Self {
            backend,
            deadman: DeadMan::new(cfg.max_command_age_ns(), cfg.heartbeat_timeout_ns()),
            pending: Action::None,
            sequence: 0,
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

    /// A heartbeat arrived.
    pub fn heartbeat(&mut self, hb: Result<Heartbeat, IpcError>) {
        self.deadman.on_heartbeat(hb);
    }

    /// A command arrived at `now`.
    pub fn command(&mut self, now: Timestamp, cmd: Result<TwistCommand, IpcError>) {
        let a = self.deadman.on_command(now, cmd);
        self.pending = self.pending.then(a);
    }

    /// Runs the dead-man check, applies the tick's resulting action to the backend and returns
    /// the `ArmState` to publish.
    pub fn finish_tick(&mut self, now: Timestamp) -> Result<ArmState, ArmError> {
        let a = self.deadman.check(now);
        let action = std::mem::replace(&mut self.pending, Action::None).then(a);
        self.apply(now, action)?;
        let s = self.backend.read_state(now)?;
        Ok(self.arm_state(&s))
    }

    /// Zero twist + stop (shutdown); keep calling [`finish_tick`](Self::finish_tick) until the
    /// arm is still.
    pub fn shutdown(&mut self, now: Timestamp) -> Result<(), ArmError> {
        self.pending = Action::None;
        let a = self.deadman.shutdown();
        self.apply(now, a)
    }

    fn apply(&mut self, now: Timestamp, action: Action) -> Result<(), ArmError> {
        match action {
            Action::None => Ok(()),
            Action::Send(tw) => self.backend.send_twist(now, tw),
            Action::Stop => self.backend.stop(now),
        }
    }

    fn arm_state(&mut self, s: &BackendState) -> ArmState {
        let mode = match s.mode {
            m @ (ArmMode::Fault | ArmMode::Disconnected) => m,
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
    /// The arm was still when the loop exited.
    pub still_at_exit: bool,
}

/// The driver loop with the mock backend: opens the node and services, runs at
/// `cfg.driver.loop_rate_hz` until `terminate` is set, then stops the arm, publishes its state
/// until it is still (at most 2 s) and returns. `log` gets one line per notable event.
pub fn run(
    cfg: &Config,
    settings: &IpcSettings,
    terminate: &AtomicBool,
    mut log: impl FnMut(&str),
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

    let backend = MockBackend::new(cfg.mock.clone());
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
    let mut driver = Driver::new(backend, &cfg.driver);
    let period = cfg.driver.loop_period_ns();
    let mut next = MonotonicClock::now();
    let mut report = RunReport {
        counters: Counters::default(),
        ticks: 0,
        late_ticks: 0,
        still_at_exit: false,
    };
    let mut shutdown_since: Option<Timestamp> = None;
    let mut was_active = false;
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

        next = next.add_nanos(period);
        let after = MonotonicClock::now();
        if after >= next {
            report.late_ticks += u64::from(after.since(next) > period);
            next = after;
        } else {
            std::thread::sleep(Duration::from_nanos(next.since(after)));
        }
    }
    report.counters = driver.deadman().counters();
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
}
