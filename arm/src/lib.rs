//! `awm-arm`: the arm driver.
//!
//! It subscribes to `awmd`'s [`TwistCommand`](awm_ipc::TwistCommand)s and
//! [`Heartbeat`](awm_ipc::Heartbeat) over iceoryx2, enforces the dead-man rules ([`deadman`]),
//! drives a [`Backend`] (the [`MockBackend`] now, Kortex later) and publishes
//! [`ArmState`](awm_ipc::ArmState).
//!
//! * [`backend`]: the [`Backend`] trait (send twist / stop / read state, explicit time).
//! * [`mock`]: [`MockBackend`], a kinematic tool model with latency and per-axis limits.
//! * [`deadman`]: [`DeadMan`], the pure command/heartbeat supervision logic.
//! * [`driver`]: [`Driver`] (dead-man + backend → `ArmState`, pure) and [`driver::run`], the
//!   iceoryx2 loop.
//! * [`config`]: the TOML configuration.
//! * [`signal`]: the SIGTERM/SIGINT flag.

pub mod backend;
pub mod config;
pub mod deadman;
pub mod driver;
pub mod mock;
pub mod signal;

use std::path::PathBuf;

pub use backend::{Backend, BackendState, Twist};
pub use config::{Config, DriverConfig, MockConfig};
pub use deadman::{Action, Counters, DeadMan};
pub use driver::Driver;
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
    /// The backend refused or failed an operation.
    #[error("backend {backend}: {op}: {why}")]
    Backend {
        /// Backend name.
        backend: &'static str,
        /// Operation ("send_twist", "stop", "read_state").
        op: &'static str,
        /// What happened.
        why: String,
    },
    /// A signal handler could not be installed.
    #[error("installing the handler for signal {signal}: {source}")]
    Signal {
        /// Signal number.
        signal: i32,
        /// The OS error.
        source: std::io::Error,
    },
}
