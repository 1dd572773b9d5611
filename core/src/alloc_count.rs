//! A global allocator that counts allocations per thread, so a test can prove that a hot path
//! allocates nothing after warm-up.
//!
//! Install it in a test binary with
//! `#[global_allocator] static A: awm_core::alloc_count::CountingAlloc = awm_core::alloc_count::CountingAlloc;`
//! and wrap the code under test in [`count`]. Only the calling thread's allocations are counted, so
//! the test harness's own threads do not disturb the figure. C and C++ code linked into the binary
//! calls `malloc` directly and is not seen here; those paths are covered separately (see the README).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
    static BYTES: Cell<u64> = const { Cell::new(0) };
}

/// Counts allocations and reallocations of the current thread, then defers to the system allocator.
#[derive(Debug, Clone, Copy, Default)]
pub struct CountingAlloc;

fn note(bytes: usize) {
    // `try_with` because the TLS slot may already be gone while a thread is being torn down.
    let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
    let _ = BYTES.try_with(|c| c.set(c.get() + bytes as u64));
}

// SAFETY: every method forwards to `System` with the caller's arguments unchanged.
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        // SAFETY: forwarded contract.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        // SAFETY: forwarded contract.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        // SAFETY: forwarded contract.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded contract.
        unsafe { System.dealloc(ptr, layout) }
    }
}

/// Allocations made by the current thread so far (only meaningful with [`CountingAlloc`] installed).
pub fn allocations() -> u64 {
    ALLOCS.with(Cell::get)
}

/// Runs `f` and returns its result with the number of allocations it made on this thread.
pub fn count<R>(f: impl FnOnce() -> R) -> (R, u64) {
    let before = allocations();
    let r = f();
    (r, allocations() - before)
}
