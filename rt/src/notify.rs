//! systemd's notify protocol (`sd_notify(3)`), implemented directly without libsystemd.
//!
//! The service manager passes a Unix datagram socket in `NOTIFY_SOCKET`: a file-system path
//! (`/run/systemd/notify`) or an abstract name written with a leading `@`. Each notification is one
//! datagram of newline-separated `KEY=VALUE` assignments. [`Notifier`] sends them; with no
//! `NOTIFY_SOCKET` it is a no-op notifier ([`Notifier::is_enabled`] says so, and every send returns
//! `Ok(false)`).
//!
//! The watchdog: with `WatchdogSec=` systemd sets `WATCHDOG_USEC` (and `WATCHDOG_PID`) and expects
//! `WATCHDOG=1` at least that often. [`watchdog_interval`] reads it; [`WatchdogGate`] makes the
//! ping conditional on the control loop having advanced, so a hung loop stops the pings and
//! systemd restarts the daemon.

use std::ffi::OsStr;
use std::io;
use std::os::linux::net::SocketAddrExt;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::path::{Path, PathBuf};
use std::time::Duration;

use awm_core::Timestamp;

/// The environment variable with the notification socket.
pub const NOTIFY_SOCKET_ENV: &str = "NOTIFY_SOCKET";
/// The environment variable with the watchdog interval in µs.
pub const WATCHDOG_USEC_ENV: &str = "WATCHDOG_USEC";
/// The environment variable with the PID the watchdog is meant for.
pub const WATCHDOG_PID_ENV: &str = "WATCHDOG_PID";

/// Errors of the notify protocol.
#[derive(Debug, thiserror::Error)]
pub enum NotifyError {
    /// `NOTIFY_SOCKET` holds something that is neither an absolute path nor an `@` name.
    #[error("NOTIFY_SOCKET={value:?}: {reason}")]
    BadSocketAddress {
        /// The value.
        value: String,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// Creating the socket or the address failed.
    #[error("notify socket {addr}: {op} failed: {source}")]
    Socket {
        /// The address.
        addr: String,
        /// The failing operation.
        op: &'static str,
        /// The error.
        #[source]
        source: io::Error,
    },
    /// Sending a datagram failed.
    #[error("notify socket {addr}: sending {message:?} failed: {source}")]
    Send {
        /// The address.
        addr: String,
        /// The message (first line).
        message: String,
        /// The error.
        #[source]
        source: io::Error,
    },
    /// A message holds something the protocol cannot carry.
    #[error("notify message {message:?}: {reason}")]
    BadMessage {
        /// The message.
        message: String,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// `WATCHDOG_USEC` / `WATCHDOG_PID` do not parse.
    #[error("{var}={value:?}: {reason}")]
    BadWatchdogEnv {
        /// The variable.
        var: &'static str,
        /// Its value.
        value: String,
        /// What is wrong with it.
        reason: &'static str,
    },
}

/// Where notifications go.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NotifyTarget {
    /// A socket file.
    Path(PathBuf),
    /// An abstract socket name (without the leading `@` / NUL).
    Abstract(Vec<u8>),
}

impl NotifyTarget {
    /// Parses a `NOTIFY_SOCKET` value.
    pub fn parse(value: &OsStr) -> Result<Self, NotifyError> {
        use std::os::unix::ffi::OsStrExt;
        let b = value.as_bytes();
        let bad = |reason| NotifyError::BadSocketAddress {
            value: value.to_string_lossy().into_owned(),
            reason,
        };
        match b.first() {
            None => Err(bad("empty")),
            Some(b'@') if b.len() == 1 => Err(bad("empty abstract name")),
            Some(b'@') => Ok(NotifyTarget::Abstract(b[1..].to_vec())),
            Some(b'/') => Ok(NotifyTarget::Path(PathBuf::from(value))),
            _ if b.starts_with(b"vsock:") => Err(bad("AF_VSOCK notify sockets are not supported")),
            _ => Err(bad("neither an absolute path nor an @abstract name")),
        }
    }
}

impl std::fmt::Display for NotifyTarget {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            NotifyTarget::Path(p) => write!(f, "{}", p.display()),
            NotifyTarget::Abstract(n) => write!(f, "@{}", String::from_utf8_lossy(n)),
        }
    }
}

#[derive(Debug)]
struct Connected {
    socket: UnixDatagram,
    addr: SocketAddr,
    target: NotifyTarget,
}

/// Sends notifications to the service manager, or does nothing when there is none.
#[derive(Debug)]
pub struct Notifier {
    inner: Option<Connected>,
}

impl Notifier {
    /// The notifier `NOTIFY_SOCKET` asks for; a no-op one when it is unset (check
    /// [`Notifier::is_enabled`] to report that).
    pub fn from_env() -> Result<Self, NotifyError> {
        match std::env::var_os(NOTIFY_SOCKET_ENV) {
            None => Ok(Self::disabled()),
            Some(v) => Self::to_target(NotifyTarget::parse(&v)?),
        }
    }

    /// A notifier that sends nothing.
    pub fn disabled() -> Self {
        Self { inner: None }
    }

    /// A notifier for a socket file.
    pub fn to_path(path: impl AsRef<Path>) -> Result<Self, NotifyError> {
        Self::to_target(NotifyTarget::Path(path.as_ref().to_path_buf()))
    }

    /// A notifier for an abstract socket name (without the `@`).
    pub fn to_abstract(name: impl AsRef<[u8]>) -> Result<Self, NotifyError> {
        Self::to_target(NotifyTarget::Abstract(name.as_ref().to_vec()))
    }

    /// A notifier for `target`.
    pub fn to_target(target: NotifyTarget) -> Result<Self, NotifyError> {
        let sock_err = |op, source| NotifyError::Socket {
            addr: target.to_string(),
            op,
            source,
        };
        let addr = match &target {
            NotifyTarget::Path(p) => SocketAddr::from_pathname(p),
            NotifyTarget::Abstract(n) => SocketAddr::from_abstract_name(n),
        }
        .map_err(|e| sock_err("address", e))?;
        let socket = UnixDatagram::unbound().map_err(|e| sock_err("socket", e))?;
        Ok(Self {
            inner: Some(Connected {
                socket,
                addr,
                target,
            }),
        })
    }

    /// Whether notifications go anywhere.
    pub fn is_enabled(&self) -> bool {
        self.inner.is_some()
    }

    /// Where notifications go.
    pub fn target(&self) -> Option<&NotifyTarget> {
        self.inner.as_ref().map(|c| &c.target)
    }

    /// Sends `state` (newline-separated `KEY=VALUE` lines) as one datagram. `Ok(false)` when the
    /// notifier is disabled.
    pub fn send(&self, state: &str) -> Result<bool, NotifyError> {
        let Some(c) = &self.inner else {
            return Ok(false);
        };
        if state.contains('\0') {
            return Err(NotifyError::BadMessage {
                message: state.into(),
                reason: "contains NUL",
            });
        }
        c.socket
            .send_to_addr(state.as_bytes(), &c.addr)
            .map_err(|source| NotifyError::Send {
                addr: c.target.to_string(),
                message: state.lines().next().unwrap_or("").into(),
                source,
            })?;
        Ok(true)
    }

    /// `READY=1`: start-up is complete.
    pub fn ready(&self) -> Result<bool, NotifyError> {
        self.send("READY=1")
    }

    /// `RELOADING=1` with `MONOTONIC_USEC=` of `now` (CLOCK_MONOTONIC), as systemd requires; send
    /// [`Notifier::ready`] when the reload is done.
    pub fn reloading(&self, now: Timestamp) -> Result<bool, NotifyError> {
        self.send(&reloading_message(now))
    }

    /// `STOPPING=1`: shutting down.
    pub fn stopping(&self) -> Result<bool, NotifyError> {
        self.send("STOPPING=1")
    }

    /// `STATUS=...`: a one-line status shown by `systemctl status`.
    pub fn status(&self, status: &str) -> Result<bool, NotifyError> {
        if status.contains('\n') {
            return Err(NotifyError::BadMessage {
                message: status.into(),
                reason: "STATUS must be one line",
            });
        }
        self.send(&format!("STATUS={status}"))
    }

    /// `WATCHDOG=1`: the keep-alive ping.
    pub fn watchdog(&self) -> Result<bool, NotifyError> {
        self.send("WATCHDOG=1")
    }

    /// `WATCHDOG=trigger`: asks systemd to act as if the watchdog had expired.
    pub fn watchdog_trigger(&self) -> Result<bool, NotifyError> {
        self.send("WATCHDOG=trigger")
    }

    /// `MAINPID=pid`: the daemon's main process is `pid`.
    pub fn mainpid(&self, pid: u32) -> Result<bool, NotifyError> {
        self.send(&format!("MAINPID={pid}"))
    }

    /// `EXTEND_TIMEOUT_USEC=`: start-up / shutdown needs `by` more time.
    pub fn extend_timeout(&self, by: Duration) -> Result<bool, NotifyError> {
        self.send(&format!("EXTEND_TIMEOUT_USEC={}", by.as_micros()))
    }
}

/// The `RELOADING=1` datagram for `now`.
pub fn reloading_message(now: Timestamp) -> String {
    format!("RELOADING=1\nMONOTONIC_USEC={}", now.nanos() / 1000)
}

/// The watchdog interval systemd expects pings within, from the environment; `None` when the
/// watchdog is off or meant for another process (`WATCHDOG_PID` ≠ our PID). Ping at half of it.
pub fn watchdog_interval() -> Result<Option<Duration>, NotifyError> {
    let usec = std::env::var(WATCHDOG_USEC_ENV).ok();
    let pid = std::env::var(WATCHDOG_PID_ENV).ok();
    parse_watchdog(usec.as_deref(), pid.as_deref(), std::process::id())
}

/// [`watchdog_interval`] on explicit values (as `sd_watchdog_enabled` does): no `usec` → `None`;
/// `usec` must be a positive integer; a `pid` that is not `my_pid` → `None`.
pub fn parse_watchdog(
    usec: Option<&str>,
    pid: Option<&str>,
    my_pid: u32,
) -> Result<Option<Duration>, NotifyError> {
    let Some(usec) = usec else {
        return Ok(None);
    };
    let bad = |var, value: &str, reason| NotifyError::BadWatchdogEnv {
        var,
        value: value.into(),
        reason,
    };
    let us: u64 = usec
        .parse()
        .map_err(|_| bad(WATCHDOG_USEC_ENV, usec, "not an unsigned integer"))?;
    if us == 0 {
        return Err(bad(WATCHDOG_USEC_ENV, usec, "must be > 0"));
    }
    if let Some(pid) = pid {
        let p: u32 = pid
            .parse()
            .map_err(|_| bad(WATCHDOG_PID_ENV, pid, "not a PID"))?;
        if p == 0 {
            return Err(bad(WATCHDOG_PID_ENV, pid, "must be > 0"));
        }
        if p != my_pid {
            return Ok(None);
        }
    }
    Ok(Some(Duration::from_micros(us)))
}

/// Decides whether the supervisor may ping the watchdog: only when the control loop's tick counter
/// has moved since the last ping. A loop that is stuck (deadlock, endless computation, blocked
/// I/O) stops advancing, the pings stop, and systemd's `WatchdogSec=` restarts the daemon — the
/// supervisor thread alone being alive is not evidence that the loop is.
#[derive(Debug, Clone)]
pub struct WatchdogGate {
    last_pinged: u64,
    pings: u64,
    refusals: u64,
}

impl WatchdogGate {
    /// A gate that needs the counter to move past `current_tick` before the first ping.
    pub fn new(current_tick: u64) -> Self {
        Self {
            last_pinged: current_tick,
            pings: 0,
            refusals: 0,
        }
    }

    /// `true` (and remembers `tick`) when `tick` differs from the tick of the last ping.
    pub fn should_ping(&mut self, tick: u64) -> bool {
        if tick != self.last_pinged {
            self.last_pinged = tick;
            self.pings += 1;
            true
        } else {
            self.refusals += 1;
            false
        }
    }

    /// Sends `WATCHDOG=1` through `notifier` if [`WatchdogGate::should_ping`] allows; returns
    /// whether it pinged.
    pub fn ping_if_advanced(
        &mut self,
        tick: u64,
        notifier: &Notifier,
    ) -> Result<bool, NotifyError> {
        if self.should_ping(tick) {
            notifier.watchdog()?;
            Ok(true)
        } else {
            Ok(false)
        }
    }

    /// Pings allowed so far.
    pub fn pings(&self) -> u64 {
        self.pings
    }

    /// Checks that found the loop not advanced, so far.
    pub fn refusals(&self) -> u64 {
        self.refusals
    }
}
