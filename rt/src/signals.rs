//! The process's termination and reload signals as flags: SIGTERM and SIGINT set
//! [`Flags::terminate`], SIGHUP (when asked for) sets [`Flags::reload`]. The handler only stores
//! to an atomic (async-signal-safe); the threads poll the flags. One handler for every binary of
//! awm (`awmd`, `awm`, `awm-arm`); `awm-ipc` turns iceoryx2's own handlers off.

use std::sync::atomic::{AtomicBool, Ordering};

/// Why the handlers could not be installed.
#[derive(Debug, thiserror::Error)]
#[error("installing the handler of signal {signal}: {source}")]
pub struct SignalError {
    /// The signal number.
    pub signal: i32,
    /// `signal(2)`'s error.
    #[source]
    pub source: std::io::Error,
}

/// The flags the handlers set (process-wide, never cleared by the handler).
#[derive(Debug)]
pub struct Flags {
    /// SIGTERM or SIGINT arrived.
    pub terminate: AtomicBool,
    /// SIGHUP arrived (taken with `swap(false)` by whoever reloads).
    pub reload: AtomicBool,
}

static FLAGS: Flags = Flags {
    terminate: AtomicBool::new(false),
    reload: AtomicBool::new(false),
};

extern "C" fn on_signal(signal: libc::c_int) {
    // Only atomic stores: async-signal-safe.
    if signal == libc::SIGHUP {
        FLAGS.reload.store(true, Ordering::SeqCst);
    } else {
        FLAGS.terminate.store(true, Ordering::SeqCst);
    }
}

/// Which signals to catch besides SIGTERM and SIGINT.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reload {
    /// SIGHUP sets [`Flags::reload`].
    OnSighup,
    /// SIGHUP keeps its default action.
    No,
}

/// Installs the handler for SIGTERM, SIGINT and (with [`Reload::OnSighup`]) SIGHUP; returns the
/// flags it sets. Calling it again is harmless.
pub fn install(reload: Reload) -> Result<&'static Flags, SignalError> {
    let mut signals = vec![libc::SIGTERM, libc::SIGINT];
    if reload == Reload::OnSighup {
        signals.push(libc::SIGHUP);
    }
    for signal in signals {
        let handler = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
        // SAFETY: `on_signal` is an `extern "C" fn(c_int)` that only performs atomic stores,
        // which is async-signal-safe; these are valid, catchable signals.
        let previous = unsafe { libc::signal(signal, handler) };
        if previous == libc::SIG_ERR {
            return Err(SignalError {
                signal,
                source: std::io::Error::last_os_error(),
            });
        }
    }
    Ok(&FLAGS)
}

/// The flags, whether or not the handlers are installed.
pub fn flags() -> &'static Flags {
    &FLAGS
}
