//! `awm-ipc`: the zero-copy messages between awm processes over iceoryx2.
//!
//! * [`msg`]: the `#[repr(C)]` payloads ([`TwistCommand`], [`ArmState`], [`AudioChunk`],
//!   [`CameraFrameHeader`] + pixel slice, [`Heartbeat`], [`Telemetry`]) with [`SCHEMA_VERSION`] in
//!   every header and a `check()` per message.
//! * [`services`]: every service name and its limits, one opener per service, so `awmd` and the
//!   arm driver cannot disagree.
//! * [`config`]: the iceoryx2 [`Config`](iceoryx2::config::Config) every awm process uses (root path
//!   `/run/awm/iceoryx2/` by default, `AWM_IPC_ROOT` overrides) and [`AwmNode::open`], the start-up
//!   call that removes what killed processes left behind and creates the node.
//!
//! ```no_run
//! use awm_core::MonotonicClock;
//! use awm_ipc::{AwmNode, Frame, IpcSettings, TwistCommand, services};
//!
//! let node = AwmNode::open(&IpcSettings::from_env(), "awmd")?;
//! let twist = services::twist_cmd(&node)?;
//! let publisher = services::publisher(&twist)?;
//! let cmd = TwistCommand::new(MonotonicClock::now(), 0, Frame::Tool, [0.0; 3], [0.0; 3]);
//! services::send(&publisher, cmd)?;
//!
//! // the driver
//! let sub = services::subscriber(&twist)?;
//! if let Some(cmd) = services::receive(&sub)? {
//!     // `cmd` passed `TwistCommand::check()`
//! }
//! # Ok::<(), awm_ipc::IpcError>(())
//! ```

pub mod config;
pub mod msg;
pub mod services;

pub use config::{
    AwmNode, CleanupReport, DeadNode, IpcSettings, check_root_tree, cleanup_dead_nodes,
};
pub use msg::*;

/// The iceoryx2 service flavour awm uses: inter-process, one thread per port (not `Sync`).
pub type Svc = iceoryx2::service::ipc::Service;

/// Everything that can go wrong in `awm-ipc`; each variant names the message/field or the
/// service/path involved.
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// A message written by a peer with another [`SCHEMA_VERSION`].
    #[error("{message}: schema version {found}, this build speaks {expected}")]
    SchemaVersion {
        /// Message type.
        message: &'static str,
        /// Version in the header.
        found: u32,
        /// [`SCHEMA_VERSION`].
        expected: u32,
    },
    /// A header of another message kind.
    #[error("{message}: header kind {found} belongs to another message")]
    WrongKind {
        /// Message type expected.
        message: &'static str,
        /// Kind in the header.
        found: u32,
    },
    /// A NaN or infinite float.
    #[error("{message}.{field}[{index}] is NaN or infinite")]
    NonFinite {
        /// Message type.
        message: &'static str,
        /// Field.
        field: &'static str,
        /// Element index.
        index: usize,
    },
    /// An enum or bitmask value this build does not know.
    #[error("{message}.{field} = {value} is not a known value")]
    UnknownEnum {
        /// Message type.
        message: &'static str,
        /// Field.
        field: &'static str,
        /// The wire value.
        value: u32,
    },
    /// A count or length above its capacity.
    #[error("{message}.{field} = {value} exceeds the maximum {max}")]
    OutOfRange {
        /// Message type.
        message: &'static str,
        /// Field.
        field: &'static str,
        /// The value.
        value: u64,
        /// Capacity.
        max: u64,
    },
    /// Any other inconsistent field.
    #[error("{message}.{field} {why}")]
    Invalid {
        /// Message type.
        message: &'static str,
        /// Field.
        field: &'static str,
        /// What is wrong.
        why: &'static str,
    },
    /// A root path, namespace or node name iceoryx2 does not accept.
    #[error("invalid {what} {value:?}: {why}")]
    BadName {
        /// "root path", "service name", "node name".
        what: &'static str,
        /// The rejected value.
        value: String,
        /// Why.
        why: String,
    },
    /// The iceoryx2 root directory could not be created.
    #[error(
        "cannot create the iceoryx2 root directory {path} ({source}); create it (the units' \
         RuntimeDirectory=) or set AWM_IPC_ROOT to a writable directory shared by all awm processes"
    )]
    RootDir {
        /// The directory.
        path: std::path::PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A file or directory of the iceoryx2 tree could not be inspected.
    #[error("cannot inspect {path} (iceoryx2 root tree): {source}")]
    Inspect {
        /// The path.
        path: std::path::PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A directory of the iceoryx2 tree (the root, a parent of it, `nodes/`, `services/`) that
    /// another local user may have created or can write: using it would let them lock awm out or
    /// squat its services.
    #[error(
        "iceoryx2 {what} {path} is {why} (owner uid {owner}, mode {mode:04o}; this process is \
         uid {euid}): awm uses only directories owned by its own user or root and not writable by \
         other users; remove it if another user planted it, fix its owner/mode, or set AWM_IPC_ROOT \
         to a directory of this user"
    )]
    UntrustedDir {
        /// "root", "root's parent", "node directory", "service directory".
        what: &'static str,
        /// The directory.
        path: std::path::PathBuf,
        /// Its owner's uid.
        owner: u32,
        /// Its permission bits (with setuid/setgid/sticky).
        mode: u32,
        /// This process's effective uid.
        euid: u32,
        /// What is wrong.
        why: &'static str,
    },
    /// An existing service that belongs to another user: its static config file, or a node
    /// registered at it, is owned by another uid. Joining it would silently connect to whatever
    /// that user publishes (or receive nothing).
    #[error(
        "service {service} is held by another user: {what} {path} is owned by uid {owner}, this \
         process is uid {euid}; refusing to join it (another local user may be squatting the \
         name: stop that user's process and remove the file)"
    )]
    ServiceSquatted {
        /// Full service name.
        service: String,
        /// "its static config", "its node <id> (pid <pid>)".
        what: String,
        /// The file or node directory.
        path: std::path::PathBuf,
        /// Its owner's uid.
        owner: u32,
        /// This process's effective uid.
        euid: u32,
    },
    /// The nodes registered at a service could not be listed.
    #[error("listing the nodes of service {service}: {source}")]
    ServiceNodes {
        /// Full service name.
        service: String,
        /// iceoryx2's error.
        source: iceoryx2::node::NodeListFailure,
    },
    /// The node could not be created.
    #[error("creating iceoryx2 node {name:?} under {root}: {source}")]
    Node {
        /// Node name.
        name: String,
        /// Root path.
        root: String,
        /// iceoryx2's error.
        source: iceoryx2::node::NodeCreationFailure,
    },
    /// The node list could not be read.
    #[error("listing iceoryx2 nodes under {root}: {source}")]
    NodeList {
        /// Root path.
        root: String,
        /// iceoryx2's error.
        source: iceoryx2::node::NodeListFailure,
    },
    /// A publish-subscribe service could not be opened or created.
    #[error("opening service {service}: {source}")]
    Service {
        /// Full service name.
        service: String,
        /// iceoryx2's error.
        source: iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError,
    },
    /// A publisher could not be created.
    #[error("creating a publisher on {service}: {source}")]
    Publisher {
        /// Full service name.
        service: String,
        /// iceoryx2's error.
        source: iceoryx2::port::publisher::PublisherCreateError,
    },
    /// A subscriber could not be created.
    #[error("creating a subscriber on {service}: {source}")]
    Subscriber {
        /// Full service name.
        service: String,
        /// iceoryx2's error.
        source: iceoryx2::port::subscriber::SubscriberCreateError,
    },
    /// Loaning a sample failed.
    #[error("loaning a sample on {service}: {source}")]
    Loan {
        /// Full service name.
        service: String,
        /// iceoryx2's error.
        source: iceoryx2::port::LoanError,
    },
    /// Sending failed.
    #[error("sending on {service}: {source}")]
    Send {
        /// Full service name.
        service: String,
        /// iceoryx2's error.
        source: iceoryx2::port::SendError,
    },
    /// Receiving failed.
    #[error("receiving on {service}: {source}")]
    Receive {
        /// Full service name.
        service: String,
        /// iceoryx2's error.
        source: iceoryx2::port::ReceiveError,
    },
}
