//! Kinova Kortex wire protocol, velocity-control subset, for the Gen3 arm.
//!
//! * [`frame`]: TCP framing (magic + big-endian length), UDP datagrams, header bit fields, and a
//!   bounded incremental decoder.
//! * [`messages`]: hand-written protobuf messages (wire units: degrees).
//! * [`units`]: the SI types awm uses and the conversion at the protocol boundary.
//! * [`client`]: [`Client`] (TCP, every service) and [`CyclicClient`] (UDP feedback), with
//!   keep-alive driven by the caller's control loop, never by a thread of its own.
//! * [`sim`]: a protocol-level Gen3 simulator (also the `awm-kortex-sim` binary).
//!
//! The protocol facts come from `shared/kortex/PROTOCOL.md`; see `kortex/README.md`.

pub mod client;
pub mod codes;
pub mod error;
pub mod frame;
pub mod messages;
pub mod sim;
pub mod units;

pub use client::{
    AdmittanceMode, Backoff, Client, ClientConfig, CyclicClient, Notification, ServoingMode,
};
pub use error::KortexError;
pub use sim::{HandScript, MotionEvent, MotionKind, OverLimit, SimConfig, SimSnapshot, Simulator};
pub use units::{
    CyclicFeedback, KinematicLimits, Pose, ReferenceFrame, twist_from_wire, twist_to_wire,
};
