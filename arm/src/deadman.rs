//! The dead-man rules, as pure logic with explicit time.
//!
//! A command is **executed** only if it passed `check()`, was at most `max_command_age`
//! (2 streamer periods) old when it arrived, is **newer** than the last executed command
//! (later timestamp and, from the same daemon process, a higher sequence) and a valid, fresh
//! heartbeat of a daemon in `Running`/`Degraded` state is present.
//!
//! While executing, the arm is **stopped** (zero twist + stop, [`Action::Stop`]) as soon as
//! * the executed command becomes older than `max_command_age` (no newer one arrived), or
//! * the newest heartbeat is older than `heartbeat_timeout` or reports another state, or
//! * an invalid command arrives (treated as zero; counted).
//!
//! After a stop nothing is replayed: motion resumes only with a new command that passes every
//! rule above. The heartbeat's pid identifies the daemon process: a restarted daemon starts its
//! sequence again, so the sequence rule restarts with a new pid (the timestamp rule does not).
//!
//! The arm side: while the backend reports the arm unavailable (link lost, arm in fault, or
//! hand-guided in admittance: [`DeadMan::arm_guided`]) every command is refused ([`DeadMan::arm_unavailable`]); when it is back, only commands stamped
//! **after** the new link was established (and after the last unavailable tick) are executed
//! ([`DeadMan::arm_available`]). A command the arm refused stops the arm the same way
//! ([`DeadMan::command_failed`]). So a reconnect never resumes the pre-disconnect set-point: the
//! driver must see a fresh command newer than the reconnect.

use awm_core::{FramedTwist, Timestamp, Twist};
use awm_ipc::{ArmMode, DaemonState, FaultFlags, Heartbeat, IpcError, TwistCommand};

/// What the backend must do after an input or a check.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    /// Nothing changes.
    None,
    /// Stream this set-point.
    Send(FramedTwist),
    /// Zero twist and stop.
    Stop,
}

impl Action {
    /// `later` overrides `self` unless it is [`Action::None`] (collapsing one tick's actions).
    pub fn then(self, later: Action) -> Action {
        match later {
            Action::None => self,
            a => a,
        }
    }
}

/// Counters of everything the dead-man saw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    /// Valid commands received.
    pub commands: u64,
    /// Commands executed.
    pub accepted: u64,
    /// Commands older than the age limit on arrival (ignored).
    pub stale: u64,
    /// Commands not newer than the last executed one (ignored).
    pub replayed: u64,
    /// Commands that failed `check()` (treated as zero).
    pub invalid: u64,
    /// Valid, fresh commands ignored because no fresh heartbeat was present.
    pub no_heartbeat: u64,
    /// Valid heartbeats received.
    pub heartbeats: u64,
    /// Heartbeats that failed `check()` (ignored).
    pub invalid_heartbeats: u64,
    /// Valid, fresh commands refused because the arm was unavailable (link down, fault) or
    /// because they were stamped before the arm became available again.
    pub unavailable: u64,
    /// Valid, fresh commands refused because the arm is hand-guided (admittance): never sent.
    pub guided: u64,
    /// Dead-man stops of a moving arm (command timeout, heartbeat loss, arm unavailable or
    /// command refused by the arm).
    pub trips: u64,
}

/// Why the last dead-man stop happened.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TripReason {
    /// The executed command grew older than 2 streamer periods.
    CommandTimeout,
    /// The heartbeat grew older than its timeout.
    HeartbeatTimeout,
    /// The daemon's heartbeat reported a state other than running/degraded.
    DaemonState,
    /// An invalid command arrived.
    InvalidCommand,
    /// The backend lost its link to the arm.
    LinkLost,
    /// The arm is in fault.
    ArmFault,
    /// The arm (or the link) refused the command being sent.
    CommandFailed,
    /// The arm is hand-guided (admittance).
    Guided,
}

/// The supervisor. See the module docs.
#[derive(Debug, Clone)]
pub struct DeadMan {
    max_command_age_ns: u64,
    heartbeat_timeout_ns: u64,
    last_heartbeat: Option<Heartbeat>,
    /// Daemon pid of the sequence numbers in `last_seq`.
    epoch_pid: Option<u32>,
    /// Timestamp of the last executed command (never reset).
    last_ts: Option<Timestamp>,
    /// Sequence of the last executed command of the current daemon process.
    last_seq: Option<u64>,
    /// The command being executed; `None` = stopped.
    active: Option<TwistCommand>,
    ever_active: bool,
    fault_flags: u32,
    last_trip: Option<TripReason>,
    counters: Counters,
    /// The backend reports the arm unavailable: refuse every command.
    unavailable: bool,
    /// ... because it is hand-guided (counted apart).
    guided: bool,
    /// Commands stamped at or before this are never executed (the last time the arm was
    /// unavailable or refused a command, or the start of the current link).
    barrier: Option<Timestamp>,
}

impl DeadMan {
    /// A supervisor with the given limits (ns).
    pub fn new(max_command_age_ns: u64, heartbeat_timeout_ns: u64) -> Self {
        Self {
            max_command_age_ns,
            heartbeat_timeout_ns,
            last_heartbeat: None,
            epoch_pid: None,
            last_ts: None,
            last_seq: None,
            active: None,
            ever_active: false,
            fault_flags: 0,
            last_trip: None,
            counters: Counters::default(),
            unavailable: false,
            guided: false,
            barrier: None,
        }
    }

    /// The counters.
    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The command being executed.
    pub fn active(&self) -> Option<&TwistCommand> {
        self.active.as_ref()
    }

    /// Why the last stop happened.
    pub fn last_trip(&self) -> Option<TripReason> {
        self.last_trip
    }

    /// `Velocity` while executing, `Holding` after a stop, `Idle` before the first command.
    pub fn mode(&self) -> ArmMode {
        match (&self.active, self.ever_active || self.fault_flags != 0) {
            (Some(_), _) => ArmMode::Velocity,
            (None, true) => ArmMode::Holding,
            (None, false) => ArmMode::Idle,
        }
    }

    /// `COMMAND_TIMEOUT` after a timeout stop, `INVALID_COMMAND` after an invalid command;
    /// cleared by the next executed command.
    pub fn fault_flags(&self) -> u32 {
        self.fault_flags
    }

    /// The heartbeat is valid, fresh at `now` and reports a running daemon.
    pub fn heartbeat_ok(&self, now: Timestamp) -> Result<(), TripReason> {
        let Some(hb) = &self.last_heartbeat else {
            return Err(TripReason::HeartbeatTimeout);
        };
        if now.since(hb.header.timestamp()) > self.heartbeat_timeout_ns {
            return Err(TripReason::HeartbeatTimeout);
        }
        match hb.state() {
            Some(DaemonState::Running | DaemonState::Degraded) => Ok(()),
            _ => Err(TripReason::DaemonState),
        }
    }

    /// A heartbeat (or a heartbeat that failed `check()`) arrived.
    pub fn on_heartbeat(&mut self, hb: Result<Heartbeat, IpcError>) {
        match hb {
            Err(_) => self.counters.invalid_heartbeats += 1,
            Ok(hb) => {
                self.counters.heartbeats += 1;
                if self.epoch_pid != Some(hb.pid) {
                    self.epoch_pid = Some(hb.pid);
                    self.last_seq = None;
                }
                // Keep the newest (a restarted daemon's history sample may be older).
                let newer = self
                    .last_heartbeat
                    .is_none_or(|old| hb.header.timestamp_ns >= old.header.timestamp_ns);
                if newer {
                    self.last_heartbeat = Some(hb);
                }
            }
        }
    }

    /// A command (or a command that failed `check()`) arrived at `now`.
    pub fn on_command(&mut self, now: Timestamp, cmd: Result<TwistCommand, IpcError>) -> Action {
        let cmd = match cmd {
            Ok(c) => c,
            Err(_) => {
                self.counters.invalid += 1;
                self.fault_flags |= FaultFlags::INVALID_COMMAND;
                return self.stop(TripReason::InvalidCommand, false);
            }
        };
        self.counters.commands += 1;
        let ts = cmd.header.timestamp();
        if now.since(ts) > self.max_command_age_ns {
            self.counters.stale += 1;
            return Action::None;
        }
        if self.guided {
            self.counters.guided += 1;
            return Action::None;
        }
        if self.unavailable || self.barrier.is_some_and(|b| ts <= b) {
            self.counters.unavailable += 1;
            return Action::None;
        }
        let older_ts = self.last_ts.is_some_and(|last| ts <= last);
        let older_seq = self
            .last_seq
            .is_some_and(|last| cmd.header.sequence <= last);
        if older_ts || older_seq {
            self.counters.replayed += 1;
            return Action::None;
        }
        if self.heartbeat_ok(now).is_err() {
            self.counters.no_heartbeat += 1;
            return Action::None;
        }
        self.counters.accepted += 1;
        self.last_ts = Some(ts);
        self.last_seq = Some(cmd.header.sequence);
        self.active = Some(cmd);
        self.ever_active = true;
        self.fault_flags &= !(FaultFlags::COMMAND_TIMEOUT | FaultFlags::INVALID_COMMAND);
        let twist = Twist {
            linear: cmd.linear,
            angular: cmd.angular,
        };
        // `check()` passed, so the frame is known.
        Action::Send(twist.in_frame(cmd.frame().unwrap_or(awm_ipc::Frame::Base)))
    }

    /// The periodic check at `now`: stops a moving arm whose command or heartbeat went stale.
    pub fn check(&mut self, now: Timestamp) -> Action {
        let Some(cmd) = &self.active else {
            return Action::None;
        };
        if now.since(cmd.header.timestamp()) > self.max_command_age_ns {
            self.fault_flags |= FaultFlags::COMMAND_TIMEOUT;
            return self.stop(TripReason::CommandTimeout, true);
        }
        if let Err(reason) = self.heartbeat_ok(now) {
            self.fault_flags |= FaultFlags::COMMAND_TIMEOUT;
            return self.stop(reason, true);
        }
        Action::None
    }

    /// The backend reports the arm unavailable at `now` (link lost, arm in fault): stop if
    /// moving, refuse every command until [`arm_available`](Self::arm_available), and never
    /// execute a command stamped at or before `now`.
    pub fn arm_unavailable(&mut self, now: Timestamp, reason: TripReason) -> Action {
        self.unavailable = true;
        self.guided = false;
        self.raise_barrier(now);
        self.stop(reason, true)
    }

    /// The backend reports the arm hand-guided at `now` (admittance): like
    /// [`arm_unavailable`](Self::arm_unavailable), every command is refused (counted as
    /// [`Counters::guided`]) and none stamped at or before `now` ever executes.
    pub fn arm_guided(&mut self, now: Timestamp) -> Action {
        let a = self.arm_unavailable(now, TripReason::Guided);
        self.guided = true;
        a
    }

    /// The backend reports the arm available, on a link established at `since`: commands
    /// stamped after `since` (and after the last unavailable tick) may execute again.
    pub fn arm_available(&mut self, since: Timestamp) {
        self.unavailable = false;
        self.guided = false;
        self.raise_barrier(since);
    }

    /// Sending the active command failed at `now` (refused by the arm, or the link dropped):
    /// stop, and never resume it or anything stamped before `now`.
    pub fn command_failed(&mut self, now: Timestamp) -> Action {
        self.raise_barrier(now);
        self.stop(TripReason::CommandFailed, true)
    }

    fn raise_barrier(&mut self, t: Timestamp) {
        self.barrier = Some(self.barrier.map_or(t, |b| b.max(t)));
    }

    /// Stops for shutdown (no fault).
    pub fn shutdown(&mut self) -> Action {
        self.active = None;
        Action::Stop
    }

    fn stop(&mut self, reason: TripReason, trip: bool) -> Action {
        if self.active.take().is_none() {
            // Already stopped; an invalid command while stopped changes nothing.
            return Action::None;
        }
        if trip {
            self.counters.trips += 1;
        }
        self.last_trip = Some(reason);
        Action::Stop
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use awm_ipc::Frame;

    const MS: u64 = 1_000_000;

    fn dm() -> DeadMan {
        DeadMan::new(50 * MS, 60 * MS)
    }

    fn hb(t_ms: u64, pid: u32) -> Result<Heartbeat, IpcError> {
        let mut h = Heartbeat::new(Timestamp(t_ms * MS), t_ms, DaemonState::Running, t_ms);
        h.pid = pid;
        Ok(h)
    }

    fn cmd(t_ms: u64, seq: u64) -> Result<TwistCommand, IpcError> {
        let c = TwistCommand::new(
            Timestamp(t_ms * MS),
            seq,
            Frame::Base,
            [0.1, 0.0, 0.0],
            [0.0; 3],
        );
        c.check().map(|_| c)
    }

    fn at(ms: u64) -> Timestamp {
        Timestamp(ms * MS)
    }

    #[test]
    fn fresh_command_with_heartbeat_is_executed() {
        let mut d = dm();
        d.on_heartbeat(hb(1000, 7));
        assert!(matches!(
            d.on_command(at(1001), cmd(1000, 1)),
            Action::Send(_)
        ));
        assert_eq!(d.mode(), ArmMode::Velocity);
        assert_eq!(d.check(at(1040)), Action::None);
    }

    #[test]
    fn command_timeout_stops_exactly_after_two_periods() {
        let mut d = dm();
        d.on_heartbeat(hb(1000, 7));
        d.on_command(at(1000), cmd(1000, 1));
        d.on_heartbeat(hb(1040, 7));
        assert_eq!(d.check(at(1050)), Action::None, "50 ms old is still valid");
        assert_eq!(d.check(at(1050).add_nanos(1)), Action::Stop);
        assert_eq!(d.last_trip(), Some(TripReason::CommandTimeout));
        assert_eq!(d.mode(), ArmMode::Holding);
        assert_eq!(d.fault_flags(), FaultFlags::COMMAND_TIMEOUT);
        assert_eq!(d.check(at(1100)), Action::None, "stop is issued once");
        assert_eq!(d.counters().trips, 1);
    }

    #[test]
    fn heartbeat_loss_stops_even_with_fresh_commands() {
        let mut d = dm();
        d.on_heartbeat(hb(1000, 7));
        for (i, t) in (1000..1070).step_by(10).enumerate() {
            d.on_command(at(t), cmd(t, i as u64 + 1));
        }
        assert_eq!(d.check(at(1060)), Action::None);
        assert_eq!(d.check(at(1061)), Action::Stop);
        assert_eq!(d.last_trip(), Some(TripReason::HeartbeatTimeout));
        // A fresh command without a fresh heartbeat does not resume.
        assert_eq!(d.on_command(at(1070), cmd(1070, 99)), Action::None);
        assert_eq!(d.counters().no_heartbeat, 1);
    }

    #[test]
    fn while_guided_every_command_is_refused_and_counted_apart() {
        let mut d = dm();
        d.on_heartbeat(hb(1000, 7));
        assert!(matches!(
            d.on_command(at(1000), cmd(1000, 1)),
            Action::Send(_)
        ));
        // The arm turns hand-guided: the moving arm is stopped once, then nothing executes.
        assert_eq!(d.arm_guided(at(1005)), Action::Stop);
        assert_eq!(d.last_trip(), Some(TripReason::Guided));
        for t in [1010, 1020, 1030] {
            d.on_heartbeat(hb(t, 7));
            assert_eq!(d.on_command(at(t), cmd(t, t)), Action::None);
            assert_eq!(d.arm_guided(at(t)), Action::None);
        }
        assert_eq!((d.counters().guided, d.counters().unavailable), (3, 0));
        // Guidance over (a new link since 1035): only newer commands execute.
        d.arm_available(at(1035));
        d.on_heartbeat(hb(1040, 7));
        assert!(matches!(
            d.on_command(at(1040), cmd(1040, 2000)),
            Action::Send(_)
        ));
    }

    #[test]
    fn stale_command_is_ignored() {
        let mut d = dm();
        d.on_heartbeat(hb(1000, 7));
        assert_eq!(d.on_command(at(1051), cmd(1000, 1)), Action::None);
        assert_eq!(d.counters().stale, 1);
        assert_eq!(d.mode(), ArmMode::Idle);
    }

    #[test]
    fn no_replay_after_a_stop_only_newer_commands_resume() {
        let mut d = dm();
        d.on_heartbeat(hb(1000, 7));
        d.on_command(at(1000), cmd(1000, 5));
        assert_eq!(d.check(at(1051)), Action::Stop);
        d.on_heartbeat(hb(1052, 7));
        // The old command again: stale. A fresh one with the same or an older sequence: replay.
        assert_eq!(d.on_command(at(1052), cmd(1000, 5)), Action::None);
        assert_eq!(d.counters().stale, 1);
        assert_eq!(d.on_command(at(1052), cmd(1052, 5)), Action::None);
        assert_eq!(d.on_command(at(1052), cmd(1052, 4)), Action::None);
        assert_eq!(d.counters().replayed, 2);
        assert!(matches!(
            d.on_command(at(1053), cmd(1053, 6)),
            Action::Send(_)
        ));
        assert_eq!(d.fault_flags(), 0);
    }

    #[test]
    fn restarted_daemon_restarts_the_sequence_but_not_the_clock() {
        let mut d = dm();
        d.on_heartbeat(hb(1000, 7));
        d.on_command(at(1000), cmd(1000, 500));
        d.check(at(1100));
        d.on_heartbeat(hb(2000, 8));
        assert!(matches!(
            d.on_command(at(2000), cmd(2000, 0)),
            Action::Send(_)
        ));
    }

    #[test]
    fn invalid_command_is_zero_and_counted() {
        let mut d = dm();
        d.on_heartbeat(hb(1000, 7));
        d.on_command(at(1000), cmd(1000, 1));
        let mut bad = TwistCommand::new(at(1010), 2, Frame::Base, [f64::NAN, 0.0, 0.0], [0.0; 3]);
        let r = bad.check().map(|_| bad);
        assert_eq!(d.on_command(at(1010), r), Action::Stop);
        assert_eq!(d.counters().invalid, 1);
        assert_eq!(d.fault_flags(), FaultFlags::INVALID_COMMAND);
        bad.header.sequence = 3;
        assert_eq!(
            d.on_command(at(1011), bad.check().map(|_| bad)),
            Action::None
        );
        assert_eq!(d.counters().invalid, 2);
    }

    #[test]
    fn unavailable_arm_stops_and_only_commands_after_the_reconnect_resume() {
        let mut d = dm();
        d.on_heartbeat(hb(1000, 7));
        assert!(matches!(
            d.on_command(at(1000), cmd(1000, 1)),
            Action::Send(_)
        ));
        // The link drops at 1010: stop once; fresh commands are refused while it is down.
        assert_eq!(
            d.arm_unavailable(at(1010), TripReason::LinkLost),
            Action::Stop
        );
        assert_eq!(d.last_trip(), Some(TripReason::LinkLost));
        assert_eq!(d.mode(), ArmMode::Holding);
        assert_eq!(
            d.arm_unavailable(at(1015), TripReason::LinkLost),
            Action::None
        );
        d.on_heartbeat(hb(1020, 7));
        assert_eq!(d.on_command(at(1020), cmd(1020, 2)), Action::None);
        assert_eq!(d.counters().unavailable, 1);
        // Reconnected at 1032 (last unavailable tick 1030): a command stamped 1031 — fresh by
        // the age rule, newer than the last executed one — is still refused: it predates the
        // reconnect. The first command stamped after it moves the arm.
        d.arm_unavailable(at(1030), TripReason::LinkLost);
        d.arm_available(at(1032));
        d.on_heartbeat(hb(1033, 7));
        assert_eq!(d.on_command(at(1033), cmd(1031, 3)), Action::None);
        assert_eq!(d.on_command(at(1033), cmd(1032, 4)), Action::None);
        assert_eq!(d.counters().unavailable, 3);
        assert!(matches!(
            d.on_command(at(1034), cmd(1033, 5)),
            Action::Send(_)
        ));
        assert_eq!(d.counters().trips, 1);
        // An older link start never lowers the barrier.
        d.arm_available(at(1));
        assert_eq!(d.on_command(at(1040), cmd(1032, 6)), Action::None);
    }

    #[test]
    fn a_refused_command_stops_and_is_not_resumed() {
        let mut d = dm();
        d.on_heartbeat(hb(1000, 7));
        d.on_command(at(1000), cmd(1000, 1));
        assert_eq!(d.command_failed(at(1001)), Action::Stop);
        assert_eq!(d.last_trip(), Some(TripReason::CommandFailed));
        assert_eq!(d.check(at(1010)), Action::None);
        assert!(matches!(
            d.on_command(at(1025), cmd(1025, 2)),
            Action::Send(_)
        ));
    }

    #[test]
    fn stopping_daemon_state_stops() {
        let mut d = dm();
        d.on_heartbeat(hb(1000, 7));
        d.on_command(at(1000), cmd(1000, 1));
        let mut h = Heartbeat::new(at(1010), 2, DaemonState::Stopping, 2);
        h.pid = 7;
        d.on_heartbeat(Ok(h));
        assert_eq!(d.check(at(1011)), Action::Stop);
        assert_eq!(d.last_trip(), Some(TripReason::DaemonState));
    }
}
