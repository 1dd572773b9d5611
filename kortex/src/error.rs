//! The crate's error type.

use std::net::SocketAddr;
use std::time::Duration;

use crate::codes::{error_code, sub_code};
use crate::frame::FrameError;

/// Everything the client can run into. Each message names what failed and where (the arm's
/// address, the RPC, the message id), so a log line is enough to act on.
#[derive(Debug, thiserror::Error)]
pub enum KortexError {
    /// A socket operation failed.
    #[error("{op} {addr} failed: {source}")]
    Io {
        /// What was being done (`"connect to"`, `"write to"`, ...).
        op: &'static str,
        /// The arm's address.
        addr: SocketAddr,
        /// The OS error.
        source: std::io::Error,
    },
    /// The arm closed the connection.
    #[error("{addr} closed the connection{during}")]
    ConnectionClosed {
        /// The arm's address.
        addr: SocketAddr,
        /// `" while waiting for <rpc>"` or empty.
        during: String,
    },
    /// The byte stream or a datagram from the arm did not decode as frames.
    #[error("bad frame from {addr}: {source}")]
    Frame {
        /// The arm's address.
        addr: SocketAddr,
        /// What was wrong.
        source: FrameError,
    },
    /// No response arrived in time. The connection stays usable; a late response is discarded.
    #[error("{rpc} (message id {message_id}) to {addr}: no response within {timeout:?}")]
    Timeout {
        /// The RPC's name.
        rpc: String,
        /// The request's message id.
        message_id: u16,
        /// The arm's address.
        addr: SocketAddr,
        /// The timeout that expired.
        timeout: Duration,
    },
    /// The arm answered with an error frame.
    #[error(
        "{rpc} refused by {addr}: {} / {} ({code}/{sub_code}){}",
        error_code::name(*code),
        sub_code::name(*sub_code),
        if text.is_empty() { String::new() } else { format!(": {text}") }
    )]
    Server {
        /// The RPC's name.
        rpc: String,
        /// The arm's address.
        addr: SocketAddr,
        /// `ErrorCodes` value (from `frame_info`).
        code: u32,
        /// `SubErrorCodes` value.
        sub_code: u32,
        /// The `Error` payload's free text (may be empty).
        text: String,
    },
    /// A response payload did not decode as the RPC's response message.
    #[error("{rpc} response from {addr} does not decode as {message}: {reason}")]
    Decode {
        /// The RPC's name.
        rpc: String,
        /// The arm's address.
        addr: SocketAddr,
        /// The expected message type.
        message: &'static str,
        /// The protobuf decoder's message.
        reason: String,
    },
    /// The client configuration is unusable.
    #[error("invalid Kortex client configuration: {0}")]
    Config(String),
    /// An argument cannot be sent (for example a non-finite twist).
    #[error("invalid argument for {rpc}: {reason}")]
    InvalidArgument {
        /// The RPC's name.
        rpc: String,
        /// What is wrong with it.
        reason: String,
    },
}

impl KortexError {
    /// Whether the connection is unusable and the caller should reconnect (socket error, closed
    /// connection, lost stream synchronisation, or an expired/invalid session).
    pub fn is_connection_lost(&self) -> bool {
        match self {
            Self::Io { .. } | Self::ConnectionClosed { .. } => true,
            Self::Frame { source, .. } => source.is_fatal(),
            Self::Server { sub_code: s, .. } => *s == sub_code::INVALID_SESSION,
            _ => false,
        }
    }

    /// The `(code, sub_code)` of an error response, if this is one.
    pub fn server_codes(&self) -> Option<(u32, u32)> {
        match self {
            Self::Server { code, sub_code, .. } => Some((*code, *sub_code)),
            _ => None,
        }
    }

    /// "Wrong servoing mode": sub-codes 26, 27 and 75 (PROTOCOL.md 5.3).
    pub fn is_wrong_servoing_mode(&self) -> bool {
        matches!(
            self.server_codes(),
            Some((
                _,
                sub_code::SINGLE_LEVEL_SERVOING
                    | sub_code::LOW_LEVEL_SERVOING
                    | sub_code::WRONG_SERVOING_MODE
            ))
        )
    }

    /// "Robot in fault or emergency stop": sub-codes 22 and 25 (PROTOCOL.md 5.3).
    pub fn is_in_fault(&self) -> bool {
        matches!(
            self.server_codes(),
            Some((
                _,
                sub_code::ROBOT_IN_FAULT | sub_code::ROBOT_IN_EMERGENCY_STOP
            ))
        )
    }

    /// Whether this is a timeout.
    pub fn is_timeout(&self) -> bool {
        matches!(self, Self::Timeout { .. })
    }
}
