//! The allocation-free FFI to ruckig's C++ `Ruckig<6>` with the velocity control interface.
//!
//! The C++ side (`cpp/ruckig_shim.cpp`) owns one `Ruckig<6>`, `InputParameter<6>` and
//! `OutputParameter<6>`, created once in [`Otg::new`] (the only allocation: one `new`). Each
//! [`Otg::update`] copies six doubles in, calls `Ruckig::update`, and copies the new velocity and
//! acceleration out, with no heap allocation on either side.

use std::ffi::{c_int, c_void};

use crate::StreamerError;

unsafe extern "C" {
    fn awm_ruckig_new(
        delta_time: f64,
        max_acc: *const f64,
        max_jerk: *const f64,
        sync: c_int,
    ) -> *mut c_void;
    fn awm_ruckig_free(h: *mut c_void);
    fn awm_ruckig_update(
        h: *mut c_void,
        cur_vel: *const f64,
        cur_acc: *const f64,
        target_vel: *const f64,
        new_vel: *mut f64,
        new_acc: *mut f64,
    ) -> c_int;
    fn awm_ruckig_reset(h: *mut c_void);
    fn awm_ruckig_probe_new() -> c_int;
}

/// How ruckig synchronises the six axes (ruckig's `Synchronization`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Synchronization {
    /// All axes reach the target at the same time.
    Time,
    /// Synchronise only where necessary.
    TimeIfNecessary,
    /// Straight line in velocity space where possible (else `time`): the twist keeps its
    /// direction during a transition.
    #[default]
    Phase,
    /// Every axis independently (fastest transition per axis).
    None,
}

impl Synchronization {
    fn code(self) -> c_int {
        match self {
            Synchronization::Time => 0,
            Synchronization::TimeIfNecessary => 1,
            Synchronization::Phase => 2,
            Synchronization::None => 3,
        }
    }
}

/// One jerk-limited velocity generator (6 axes).
#[derive(Debug)]
pub struct Otg {
    handle: *mut c_void,
}

// SAFETY: the C++ object is owned exclusively by this value and has no thread affinity.
unsafe impl Send for Otg {}

impl Otg {
    /// Creates the generator (one C++ `new`). `delta_time` is the cycle period in seconds.
    pub fn new(
        delta_time: f64,
        max_acceleration: &[f64; 6],
        max_jerk: &[f64; 6],
        sync: Synchronization,
    ) -> Result<Otg, StreamerError> {
        // SAFETY: the arrays hold 6 doubles each; the shim copies them.
        let handle = unsafe {
            awm_ruckig_new(
                delta_time,
                max_acceleration.as_ptr(),
                max_jerk.as_ptr(),
                sync.code(),
            )
        };
        if handle.is_null() {
            return Err(StreamerError::Ruckig {
                what: "awm_ruckig_new returned null (bad delta_time or out of memory)",
            });
        }
        Ok(Otg { handle })
    }

    /// One cycle from `(vel, acc)` towards `target` (target acceleration zero); returns the state
    /// one period later, or ruckig's (negative) result code on error.
    #[inline]
    pub fn update(
        &mut self,
        vel: &[f64; 6],
        acc: &[f64; 6],
        target: &[f64; 6],
    ) -> Result<([f64; 6], [f64; 6]), i32> {
        let mut nv = [0.0; 6];
        let mut na = [0.0; 6];
        // SAFETY: the handle is live; all pointers address 6 doubles.
        let rc = unsafe {
            awm_ruckig_update(
                self.handle,
                vel.as_ptr(),
                acc.as_ptr(),
                target.as_ptr(),
                nv.as_mut_ptr(),
                na.as_mut_ptr(),
            )
        };
        if rc < 0 { Err(rc) } else { Ok((nv, na)) }
    }

    /// Forces a fresh calculation on the next update.
    pub fn reset(&mut self) {
        // SAFETY: the handle is live.
        unsafe { awm_ruckig_reset(self.handle) }
    }
}

impl Drop for Otg {
    fn drop(&mut self) {
        // SAFETY: created by awm_ruckig_new, freed once.
        unsafe { awm_ruckig_free(self.handle) }
    }
}

/// One `new int` + `delete` inside the C++ library: the positive control of the allocation test.
#[doc(hidden)]
pub fn cxx_probe_new() -> i32 {
    // SAFETY: no arguments, no state.
    unsafe { awm_ruckig_probe_new() }
}
