//! SIGTERM / SIGINT → a flag the driver loop polls (awm-ipc disables iceoryx2's own handlers).

use std::sync::atomic::{AtomicBool, Ordering};

use crate::ArmError;

static TERMINATE: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_signal: libc::c_int) {
    // Only an atomic store: async-signal-safe.
    TERMINATE.store(true, Ordering::SeqCst);
}

/// Installs the handler for SIGTERM and SIGINT and returns the flag it sets.
pub fn install_termination_handler() -> Result<&'static AtomicBool, ArmError> {
    for signal in [libc::SIGTERM, libc::SIGINT] {
        let handler = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
        // SAFETY: `on_signal` is an `extern "C" fn(c_int)` that only performs an atomic store,
        // which is async-signal-safe; SIGTERM/SIGINT are valid, catchable signals.
        let previous = unsafe { libc::signal(signal, handler) };
        if previous == libc::SIG_ERR {
            return Err(ArmError::Signal {
                signal,
                source: std::io::Error::last_os_error(),
            });
        }
    }
    Ok(&TERMINATE)
}
