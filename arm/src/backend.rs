//! The [`Backend`] trait every arm backend implements (mock now, Kortex later).
//!
//! Every call takes the current monotonic time explicitly, so a backend that simulates (the
//! [`MockBackend`](crate::mock::MockBackend)) is pure logic that unit tests drive with a virtual
//! clock; a hardware backend ignores it (or uses it for keep-alive pacing).

use awm_core::{FramedTwist, Timestamp};
use awm_ipc::ArmMode;

use crate::ArmError;

/// What a backend reports about the arm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BackendState {
    /// When the state was measured.
    pub timestamp: Timestamp,
    /// Tool position in the base frame, m.
    pub position: [f64; 3],
    /// Tool orientation, unit quaternion `[x, y, z, w]`, tool → base.
    pub orientation: [f64; 4],
    /// Measured linear tool velocity in the base frame, m/s.
    pub twist_linear: [f64; 3],
    /// Measured angular tool velocity in the base frame, rad/s.
    pub twist_angular: [f64; 3],
    /// The set-point the arm is executing right now (after its latency): the mock reports it in
    /// the base frame, the Kortex backend as sent (in its own frame, after clamping).
    pub active_setpoint: FramedTwist,
    /// Backend-level mode: `Velocity` while a set-point is active, `Idle` after `stop`,
    /// `Fault` / `Disconnected` / `Guided` (hand-guided: admittance) from a hardware backend.
    /// The driver may override it with its own view (e.g. `Holding` after a dead-man stop);
    /// `Fault`, `Disconnected` and `Guided` it publishes as they are.
    pub mode: ArmMode,
    /// Backend fault bits ([`awm_ipc::FaultFlags`]).
    pub fault_flags: u32,
    /// When the current link to the arm was established (monotonic); `None` while
    /// disconnected. The driver never executes a command stamped at or before this time, so a
    /// reconnect never resumes a set-point from before it. A backend without a link (the mock)
    /// reports `Some(Timestamp(0))`.
    pub connected_since: Option<Timestamp>,
}

impl BackendState {
    /// The measured twist is exactly zero.
    pub fn is_still(&self) -> bool {
        self.twist_linear
            .iter()
            .chain(&self.twist_angular)
            .all(|v| *v == 0.0)
    }
}

/// An arm the driver can command. The calls map one-to-one onto the Kortex client
/// (`awm_kortex::Client::send_twist`, `halt` = zero twist + `Stop`, `CyclicClient::refresh_feedback`),
/// so the [`KortexBackend`](crate::KortexBackend) is a thin adapter.
///
/// Errors: a [fatal](ArmError::is_fatal) error ends the driver; any other (link lost, refused,
/// fault) is logged, the driver holds the arm and goes on calling the backend, which recovers on
/// its own (reconnects) and reports its condition through [`BackendState::mode`].
pub trait Backend {
    /// Short name for logs ("mock", "kortex").
    fn name(&self) -> &'static str;

    /// Streams a velocity set-point received at `now`. A set-point persists until the next one or
    /// [`stop`](Self::stop) (Kortex semantics: the arm has no watchdog of its own; the driver's
    /// dead-man is the watchdog).
    fn send_twist(&mut self, now: Timestamp, twist: FramedTwist) -> Result<(), ArmError>;

    /// Commands zero velocity and stops (Kortex `halt`: zero twist then `Stop`).
    fn stop(&mut self, now: Timestamp) -> Result<(), ArmError>;

    /// Shutdown (SIGTERM): leave whatever the backend put the arm in and stop it so it holds.
    /// Called once, instead of [`stop`](Self::stop); the default is `stop`. The Kortex backend
    /// leaves admittance here (and never again enters it).
    fn shutdown(&mut self, now: Timestamp) -> Result<(), ArmError> {
        self.stop(now)
    }

    /// The arm's state at `now` (a simulating backend advances its model up to `now` first).
    /// Called once per driver tick, so a backend drives its own keep-alive and reconnect
    /// attempts from here: they stop when the driver loop stops.
    fn read_state(&mut self, now: Timestamp) -> Result<BackendState, ArmError>;

    /// Hands the backend's log lines (connects, disconnects, reconnect attempts) to `log`.
    fn drain_log(&mut self, _log: &mut dyn FnMut(&str)) {}

    /// Ends the session with the arm (after the final stop).
    fn close(&mut self) -> Result<(), ArmError> {
        Ok(())
    }
}
