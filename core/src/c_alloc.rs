//! Counting the C allocator, so a test can prove that C and C++ code (ONNX Runtime, ruckig) makes
//! no heap allocation on a hot path. A Rust `#[global_allocator]` sees only Rust allocations;
//! C++'s `operator new` calls `malloc` directly.
//!
//! A test binary installs the interposer with [`c_alloc_interposer!`](crate::c_alloc_interposer):
//! it defines `malloc`, `calloc`, `realloc`, `free`, `posix_memalign`, `aligned_alloc`,
//! `memalign`, `valloc` and `pvalloc` in the executable, forwarding to glibc's `__libc_*` entry
//! points. An executable's symbols take precedence for every shared object (a `dlopen`ed
//! `libonnxruntime.so` included) and Rust's `System` allocator calls them too, so the counts cover
//! C, C++ and Rust. Counting itself allocates nothing: an "armed" flag, the armed thread's
//! `pthread_self()` and static atomics. Only test binaries may install it.

use std::ffi::c_void;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering::Relaxed, Ordering::SeqCst};

static ARMED: AtomicBool = AtomicBool::new(false);
static ARMED_THREAD: AtomicUsize = AtomicUsize::new(0);
static MINE: AtomicU64 = AtomicU64::new(0);
static OTHER: AtomicU64 = AtomicU64::new(0);
static FREES: AtomicU64 = AtomicU64::new(0);
static LOCK: Mutex<()> = Mutex::new(());

fn this_thread() -> usize {
    // SAFETY: pthread_self reads the thread pointer; it neither allocates nor fails.
    unsafe { libc::pthread_self() as usize }
}

/// Slots of [`watch_this_thread`].
pub const WATCH_SLOTS: usize = 8;
static WATCHING: AtomicBool = AtomicBool::new(false);
static WATCHED: [AtomicUsize; WATCH_SLOTS] = [const { AtomicUsize::new(0) }; WATCH_SLOTS];
static WATCHED_ALLOCS: [AtomicU64; WATCH_SLOTS] = [const { AtomicU64::new(0) }; WATCH_SLOTS];

/// From now on, every allocation of the calling thread is counted in `slot` (0..
/// [`WATCH_SLOTS`]), for as long as the process lives: how a test proves that a long-running
/// thread (the daemon's loop and streamer threads) allocates nothing between two readings of
/// [`watched_allocs`]. Without the interposer installed nothing is counted. Two atomic stores
/// and no allocation: real-time threads call it as they start.
pub fn watch_this_thread(slot: usize) {
    if let Some(w) = WATCHED.get(slot) {
        w.store(this_thread(), SeqCst);
        WATCHING.store(true, SeqCst);
    }
}

/// Allocations counted so far in `slot` ([`watch_this_thread`]); 0 for a slot out of range.
pub fn watched_allocs(slot: usize) -> u64 {
    WATCHED_ALLOCS.get(slot).map_or(0, |a| a.load(SeqCst))
}

/// Whether a thread has registered in `slot`.
pub fn is_watched(slot: usize) -> bool {
    WATCHED.get(slot).is_some_and(|w| w.load(SeqCst) != 0)
}

#[inline(always)]
fn note_watched() {
    if WATCHING.load(Relaxed) {
        let me = this_thread();
        for (w, n) in WATCHED.iter().zip(&WATCHED_ALLOCS) {
            if w.load(Relaxed) == me {
                n.fetch_add(1, Relaxed);
                return;
            }
        }
    }
}

/// Called by the interposer on every allocation.
#[doc(hidden)]
#[inline(always)]
pub fn note_alloc() {
    note_watched();
    if ARMED.load(Relaxed) {
        if this_thread() == ARMED_THREAD.load(Relaxed) {
            MINE.fetch_add(1, Relaxed);
        } else {
            OTHER.fetch_add(1, Relaxed);
        }
    }
}

/// Called by the interposer on every `free`.
#[doc(hidden)]
#[inline(always)]
pub fn note_free(p: *mut c_void) {
    if !p.is_null() && ARMED.load(Relaxed) && this_thread() == ARMED_THREAD.load(Relaxed) {
        FREES.fetch_add(1, Relaxed);
    }
}

/// C-level allocation counts of one armed section.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CCounts {
    /// Allocations (malloc, calloc, realloc, the memalign family) on the calling thread.
    pub mine: u64,
    /// Allocations on any other thread meanwhile.
    pub other: u64,
    /// Frees on the calling thread.
    pub frees: u64,
}

/// Runs `f` with the counter armed for the calling thread and returns its result with the counts.
/// Armed sections of one process are serialised (the counters are process-global). Without the
/// interposer installed every count is 0.
pub fn counted<R>(f: impl FnOnce() -> R) -> (R, CCounts) {
    let _guard = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    MINE.store(0, Relaxed);
    OTHER.store(0, Relaxed);
    FREES.store(0, Relaxed);
    ARMED_THREAD.store(this_thread(), Relaxed);
    std::sync::atomic::fence(SeqCst);
    ARMED.store(true, Relaxed);
    let r = std::hint::black_box(f());
    ARMED.store(false, Relaxed);
    std::sync::atomic::fence(SeqCst);
    (
        r,
        CCounts {
            mine: MINE.load(Relaxed),
            other: OTHER.load(Relaxed),
            frees: FREES.load(Relaxed),
        },
    )
}

/// Installs the counting C allocator in the test binary that invokes it (once, at top level).
#[macro_export]
macro_rules! c_alloc_interposer {
    () => {
        #[doc(hidden)]
        mod __awm_c_alloc_interposer {
            use std::ffi::{c_int, c_void};

            unsafe extern "C" {
                fn __libc_malloc(n: usize) -> *mut c_void;
                fn __libc_calloc(n: usize, m: usize) -> *mut c_void;
                fn __libc_realloc(p: *mut c_void, n: usize) -> *mut c_void;
                fn __libc_free(p: *mut c_void);
                fn __libc_memalign(align: usize, n: usize) -> *mut c_void;
                fn __libc_valloc(n: usize) -> *mut c_void;
                fn __libc_pvalloc(n: usize) -> *mut c_void;
            }

            /// # Safety
            /// The C `malloc` contract.
            #[unsafe(no_mangle)]
            pub unsafe extern "C" fn malloc(n: usize) -> *mut c_void {
                $crate::c_alloc::note_alloc();
                // SAFETY: forwarded unchanged to glibc.
                unsafe { __libc_malloc(n) }
            }

            /// # Safety
            /// The C `calloc` contract.
            #[unsafe(no_mangle)]
            pub unsafe extern "C" fn calloc(n: usize, m: usize) -> *mut c_void {
                $crate::c_alloc::note_alloc();
                // SAFETY: forwarded unchanged to glibc.
                unsafe { __libc_calloc(n, m) }
            }

            /// # Safety
            /// The C `realloc` contract.
            #[unsafe(no_mangle)]
            pub unsafe extern "C" fn realloc(p: *mut c_void, n: usize) -> *mut c_void {
                $crate::c_alloc::note_alloc();
                // SAFETY: forwarded unchanged to glibc.
                unsafe { __libc_realloc(p, n) }
            }

            /// # Safety
            /// The C `free` contract.
            #[unsafe(no_mangle)]
            pub unsafe extern "C" fn free(p: *mut c_void) {
                $crate::c_alloc::note_free(p);
                // SAFETY: forwarded unchanged to glibc.
                unsafe { __libc_free(p) }
            }

            /// # Safety
            /// The C `posix_memalign` contract.
            #[unsafe(no_mangle)]
            pub unsafe extern "C" fn posix_memalign(
                out: *mut *mut c_void,
                align: usize,
                n: usize,
            ) -> c_int {
                $crate::c_alloc::note_alloc();
                if !align.is_power_of_two() || !align.is_multiple_of(std::mem::size_of::<usize>()) {
                    return 22; // EINVAL
                }
                // SAFETY: a valid alignment; glibc's memalign.
                let p = unsafe { __libc_memalign(align, n) };
                if p.is_null() {
                    return 12; // ENOMEM
                }
                // SAFETY: `out` is a valid pointer by contract.
                unsafe { *out = p };
                0
            }

            /// # Safety
            /// The C `aligned_alloc` contract.
            #[unsafe(no_mangle)]
            pub unsafe extern "C" fn aligned_alloc(align: usize, n: usize) -> *mut c_void {
                $crate::c_alloc::note_alloc();
                // SAFETY: forwarded to glibc.
                unsafe { __libc_memalign(align, n) }
            }

            /// # Safety
            /// The C `memalign` contract.
            #[unsafe(no_mangle)]
            pub unsafe extern "C" fn memalign(align: usize, n: usize) -> *mut c_void {
                $crate::c_alloc::note_alloc();
                // SAFETY: forwarded to glibc.
                unsafe { __libc_memalign(align, n) }
            }

            /// # Safety
            /// The C `valloc` contract.
            #[unsafe(no_mangle)]
            pub unsafe extern "C" fn valloc(n: usize) -> *mut c_void {
                $crate::c_alloc::note_alloc();
                // SAFETY: forwarded to glibc.
                unsafe { __libc_valloc(n) }
            }

            /// # Safety
            /// The C `pvalloc` contract.
            #[unsafe(no_mangle)]
            pub unsafe extern "C" fn pvalloc(n: usize) -> *mut c_void {
                $crate::c_alloc::note_alloc();
                // SAFETY: forwarded to glibc.
                unsafe { __libc_pvalloc(n) }
            }
        }
    };
}
