//! The synchronisation primitives of the sample ring ([`crate::ring`]) and the spectrogram
//! window ([`crate::window`]): the standard library's, or loom's under `--cfg awm_loom`, where
//! `rt/loom/tests/audio.rs` compiles those two files (by path) and model-checks them
//! (`RUSTFLAGS="--cfg awm_loom" cargo test -p awm-rt-loom --release`, run by scripts/test).

#[cfg(awm_loom)]
pub(crate) use loom::sync::Arc;
#[cfg(awm_loom)]
pub(crate) use loom::sync::atomic::{AtomicU32, AtomicU64, Ordering, fence};
#[cfg(not(awm_loom))]
pub(crate) use std::sync::Arc;
#[cfg(not(awm_loom))]
pub(crate) use std::sync::atomic::{AtomicU32, AtomicU64, Ordering, fence};

/// A busy-wait hint (loom: lets the other threads run).
#[inline]
pub(crate) fn spin() {
    #[cfg(awm_loom)]
    loom::hint::spin_loop();
    #[cfg(not(awm_loom))]
    std::hint::spin_loop();
}

/// One sample slot of the ring: an `UnsafeCell<f32>` whose accesses the ring's index protocol
/// keeps disjoint (loom's cell checks that it does).
pub(crate) struct SampleCell(
    #[cfg(awm_loom)] loom::cell::UnsafeCell<f32>,
    #[cfg(not(awm_loom))] std::cell::UnsafeCell<f32>,
);

impl SampleCell {
    pub(crate) fn new(v: f32) -> Self {
        #[cfg(awm_loom)]
        return Self(loom::cell::UnsafeCell::new(v));
        #[cfg(not(awm_loom))]
        Self(std::cell::UnsafeCell::new(v))
    }

    /// # Safety
    /// No other access to this cell may run at the same time.
    #[inline]
    pub(crate) unsafe fn write(&self, v: f32) {
        #[cfg(awm_loom)]
        // SAFETY: the caller's contract.
        self.0.with_mut(|p| unsafe { *p = v });
        #[cfg(not(awm_loom))]
        // SAFETY: the caller's contract.
        unsafe {
            *self.0.get() = v
        };
    }

    /// # Safety
    /// No write to this cell may run at the same time.
    #[inline]
    pub(crate) unsafe fn read(&self) -> f32 {
        #[cfg(awm_loom)]
        // SAFETY: the caller's contract.
        return self.0.with(|p| unsafe { *p });
        #[cfg(not(awm_loom))]
        // SAFETY: the caller's contract.
        unsafe {
            *self.0.get()
        }
    }
}
