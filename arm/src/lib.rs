//! `awm-arm`: the arm driver.
//!
//! It subscribes to `awmd`'s [`TwistCommand`](awm_ipc::TwistCommand)s and
//! [`Heartbeat`](awm_ipc::Heartbeat) over iceoryx2, enforces the dead-man rules ([`deadman`]),
//! drives a [`Backend`] (the [`MockBackend`] or the [`KortexBackend`] of a Kinova Gen3) and
//! publishes [`ArmState`](awm_ipc::ArmState).
//!
//! * [`backend`]: the [`Backend`] trait (send twist / stop / read state, explicit time).
//! * [`mock`]: [`MockBackend`], a kinematic tool model with latency and per-axis limits.
//! * [`kortex`]: [`KortexBackend`], a Kinova Gen3 over the Kortex protocol (`awm-kortex`), with
//!   reconnect and backoff.
//! * Kortex's fixed-axis X-Y-Z Euler angles ↔ awm's quaternion: [`awm_core::euler`].
//! * [`deadman`]: [`DeadMan`], the pure command/heartbeat supervision logic.
//! * [`driver`]: [`Driver`] (dead-man + backend → `ArmState`, pure) and [`driver::run`], the
//!   iceoryx2 loop.
//! * [`config`]: the TOML configuration.
//! * [`stop_budget`]: the worst-case time from the daemon's death to the arm at rest, from the
//!   configuration (the 100 ms deadline).
//! * [`signal`]: the SIGTERM/SIGINT flag.

pub mod backend;
pub mod config;
pub mod deadman;
pub mod driver;
pub mod kortex;
pub mod mock;
pub mod stop_budget;

use std::path::PathBuf;

pub use backend::{Backend, BackendState};
pub use config::{
    Admittance, BackendKind, Config, DriverConfig, FeedbackChannel, KortexConfig, MockConfig,
};
pub use deadman::{Action, Counters, DeadMan, TripReason};
pub use driver::Driver;
pub use kortex::KortexBackend;
pub use mock::MockBackend;

/// Everything that can go wrong in `awm-arm`; each variant names what and where.
#[derive(Debug, thiserror::Error)]
pub enum ArmError {
    /// The config file could not be read.
    #[error("config {path}: cannot read: {source}")]
    ConfigRead {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The config file is not valid TOML for [`Config`] (unknown field, wrong type, ...).
    #[error("config {path}: field `{field}`: {source}")]
    ConfigParse {
        /// The file.
        path: PathBuf,
        /// Dotted key the error points at (`driver.loop_rate_hz`), `?` if unknown.
        field: String,
        /// The TOML error (message, line and column).
        source: Box<toml::de::Error>,
    },
    /// A field has a value out of its range.
    #[error("config {path}: field `{field}`: {why}")]
    ConfigInvalid {
        /// The file.
        path: PathBuf,
        /// Dotted key.
        field: &'static str,
        /// What is wrong.
        why: String,
    },
    /// An iceoryx2 operation failed.
    #[error("{what}: {source}")]
    Ipc {
        /// The operation ("opening node", "publishing ArmState", ...).
        what: &'static str,
        /// The awm-ipc error (names the service / path).
        source: awm_ipc::IpcError,
    },
    /// The backend refused or failed an operation (fatal: the driver exits).
    #[error("backend {backend}: {op}: {why}")]
    Backend {
        /// Backend name.
        backend: &'static str,
        /// Operation ("send_twist", "stop", "read_state").
        op: &'static str,
        /// What happened.
        why: String,
    },
    /// The link to the arm is down: socket error, closed connection, no answer within the RPC
    /// timeout, or an expired session. The backend reconnects with backoff; the driver holds.
    #[error("backend {backend}: {op}: link to the arm at {addr} lost: {why}")]
    LinkLost {
        /// Backend name.
        backend: &'static str,
        /// Operation.
        op: &'static str,
        /// The arm's address.
        addr: String,
        /// What happened (the client's error, naming the RPC).
        why: String,
    },
    /// The arm refused the credentials of `CreateSession` (fatal: fix the config).
    #[error(
        "backend {backend}: the arm at {addr} refused user {user:?} ({why}); check \
         kortex.username and kortex.password"
    )]
    Credentials {
        /// Backend name.
        backend: &'static str,
        /// The arm's address.
        addr: String,
        /// The user name sent.
        user: String,
        /// The arm's answer (USER_NOT_FOUND or INVALID_PASSWORD, with its text).
        why: String,
    },
    /// The arm refused a command because it is not in the servoing mode the command needs
    /// (twists need single-level servoing).
    #[error(
        "backend {backend}: {op}: the arm is not in single-level servoing ({why}); set \
         kortex.set_single_level_servoing = true or switch the mode on the arm"
    )]
    WrongServoingMode {
        /// Backend name.
        backend: &'static str,
        /// Operation.
        op: &'static str,
        /// The arm's answer.
        why: String,
    },
    /// The arm is in fault or emergency stop and refuses motion until its faults are cleared
    /// (deliberately not done by the driver).
    #[error(
        "backend {backend}: {op}: the arm is in fault or emergency stop ({why}); clear the \
         fault on the arm (ClearFaults) to move again"
    )]
    ArmFault {
        /// Backend name.
        backend: &'static str,
        /// Operation.
        op: &'static str,
        /// The arm's answer.
        why: String,
    },
    /// The arm answered an RPC with any other error frame.
    #[error("backend {backend}: {op}: the arm refused with error {code}/{sub_code}: {why}")]
    ArmRefused {
        /// Backend name.
        backend: &'static str,
        /// Operation.
        op: &'static str,
        /// Kortex `ErrorCodes` value.
        code: u32,
        /// Kortex `SubErrorCodes` value.
        sub_code: u32,
        /// The arm's answer, with the names of both codes and its text.
        why: String,
    },
    /// The arm is hand-guided (`kortex.admittance`): the driver sends no twist while it is.
    #[error(
        "backend {backend}: {op}: the arm is hand-guided (kortex.admittance = \"cartesian\"); \
         no twist is sent"
    )]
    Guided {
        /// Backend name.
        backend: &'static str,
        /// Operation.
        op: &'static str,
    },
    /// The arm's feedback is unusable (a non-finite pose, ...).
    #[error("backend {backend}: feedback from {addr} is unusable: {why}")]
    BadFeedback {
        /// Backend name.
        backend: &'static str,
        /// The arm's address.
        addr: String,
        /// What is wrong.
        why: String,
    },
    /// The loop period was refused (a validated config has none that is).
    #[error("driver.loop_rate_hz: {0}")]
    Period(#[from] awm_rt::period::PeriodError),
    /// A signal handler could not be installed.
    #[error(transparent)]
    Signal(#[from] awm_rt::signals::SignalError),
}

impl ArmError {
    /// Whether the driver must exit. Link losses, refusals, faults and bad feedback are not
    /// fatal: the driver holds the arm (zero + stop where it can), logs, and goes on; the
    /// backend reconnects.
    pub fn is_fatal(&self) -> bool {
        !matches!(
            self,
            Self::LinkLost { .. }
                | Self::WrongServoingMode { .. }
                | Self::ArmFault { .. }
                | Self::ArmRefused { .. }
                | Self::Guided { .. }
                | Self::BadFeedback { .. }
        )
    }
}
