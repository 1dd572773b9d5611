//! Zero heap allocations in the streamer's hot path — Rust **and C++** — after warm-up.
//!
//! A Rust `#[global_allocator]` sees only Rust allocations; ruckig's C++ (`operator new` in
//! libstdc++ → `malloc`) goes straight to glibc. This test binary therefore defines `malloc`,
//! `calloc`, `realloc`, `free`, `posix_memalign`, `aligned_alloc`, `memalign`, `valloc` and
//! `pvalloc` itself, forwarding to glibc's `__libc_*` entry points. An executable's symbols take
//! precedence over libc's for every object in the process (libstdc++'s `operator new` included),
//! and Rust's `System` allocator calls them too, so the count covers C, C++ and Rust. Counting
//! allocates nothing: an "armed" flag, the armed thread's `pthread_self()` in an `AtomicU64`, and
//! static atomic counters. The Rust side is additionally counted by `awm_core`'s `CountingAlloc`.
//!
//! Positive controls: `libc::malloc` from Rust, `Vec::with_capacity`, one `new int` inside the
//! shim's C++ library, and constructing the ruckig instance (`new Shim`) are all counted.

#![allow(clippy::needless_range_loop)] // index loops over the 6 axes read best

use awm_core::Timestamp;
use awm_core::alloc_count::{CountingAlloc, count};
use awm_streamer::*;

mod common;
use common::*;

#[global_allocator]
static A: CountingAlloc = CountingAlloc;

// ---------------------------------------------------------------------------------------------
// The interposer.

awm_core::c_alloc_interposer!();

/// Allocation counts of one armed section on the calling thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Counts {
    /// C-level allocations (everything: C, C++, Rust).
    c_allocs: u64,
    /// C-level frees.
    c_frees: u64,
    /// Rust allocations seen by `awm_core`'s counting global allocator.
    rust_allocs: u64,
}

/// Runs `f` armed on this thread (C level through `awm_core::c_alloc`, Rust level through
/// `awm_core::alloc_count`).
fn counted<R>(f: impl FnOnce() -> R) -> (R, Counts) {
    let ((r, rust), c) = awm_core::c_alloc::counted(|| count(f));
    (
        r,
        Counts {
            c_allocs: c.mine,
            c_frees: c.frees,
            rust_allocs: rust,
        },
    )
}

// ---------------------------------------------------------------------------------------------
// Positive controls: the interposer really sees each kind of allocation.

#[test]
fn positive_control_libc_malloc_from_rust() {
    let (p, c) = counted(|| {
        // SAFETY: plain malloc/free.
        let p = unsafe { libc::malloc(64) };
        unsafe { libc::free(p) };
        p as usize
    });
    assert_ne!(p, 0);
    assert_eq!((c.c_allocs, c.c_frees, c.rust_allocs), (1, 1, 0), "{c:?}");
}

#[test]
fn positive_control_rust_vec() {
    let (len, c) = counted(|| {
        let v: Vec<u64> = Vec::with_capacity(1000);
        std::hint::black_box(&v);
        v.capacity()
    });
    assert!(len >= 1000);
    assert_eq!((c.c_allocs, c.rust_allocs), (1, 1), "{c:?}");
}

#[test]
fn positive_control_cxx_new_inside_the_shim() {
    let (v, c) = counted(otg::cxx_probe_new);
    assert_eq!(v, 42);
    assert_eq!((c.c_allocs, c.c_frees, c.rust_allocs), (1, 1, 0), "{c:?}");
}

#[test]
fn positive_control_ruckig_constructor_and_streamer_new() {
    let (o, c) =
        counted(|| Otg::new(0.025, &[1.0; 6], &[10.0; 6], Synchronization::Phase).unwrap());
    assert_eq!((c.c_allocs, c.rust_allocs), (1, 0), "new Shim: {c:?}");
    let (_, c) = counted(|| drop(o));
    assert_eq!(c.c_frees, 1, "delete Shim: {c:?}");
    let (s, c) = counted(|| Streamer::new(StreamerConfig::kinova_default()).unwrap());
    // The ring (Rust) + the ruckig instance (C++).
    assert_eq!((c.c_allocs, c.rust_allocs), (2, 1), "{c:?}");
    drop(s);
}

// ---------------------------------------------------------------------------------------------
// The claim.

/// A workload that runs every branch of the cycle: ensembling over overlapping chunks, tool → base
/// rotation with a changing orientation, calibration rotation + lever arm, target and output
/// velocity clamps, the workspace box on target and output, stalls (hold and decay), max-age
/// expiry, rejected NaN / wrong-length / outdated chunks, invalid feedback, and direct targets
/// (`cycle_target`, finite and not).
fn workload(s: &mut Streamer, rng: &mut Rng, k0: u64, cycles: u64, pos: &mut [f64; 3]) -> u64 {
    let mut sum = 0u64;
    for k in k0..k0 + cycles {
        let now = k * PERIOD_NS;
        let phase = k % 400;
        if k % 2 == 0 && phase < 300 {
            let mut ch = [[0.0f32; 6]; 16];
            for row in ch.iter_mut() {
                for v in row.iter_mut() {
                    *v = (rng.next() * 0.6) as f32;
                }
            }
            if k % 50 == 0 {
                ch[5][4] = f32::NAN;
            }
            let _ = s.submit_chunk(&ch, Timestamp(now.saturating_sub(40 * MS)));
            if k % 70 == 0 {
                let _ = s.submit_flat(&[0.0; 7], Timestamp(now));
                let _ = s.submit_chunk(&ch, Timestamp(now.saturating_sub(10_000 * MS)));
            }
        }
        let ang = (k as f64 * 0.01).sin() * 2.0;
        let mut fb = ArmFeedback {
            tool_position_m: *pos,
            tool_orientation_xyzw: quat([0.0, 0.6, 0.8], ang),
        };
        if k % 997 == 0 {
            fb.tool_orientation_xyzw = [f64::NAN; 4];
        }
        // Every fifth cycle a direct (teleoperation) target instead of the chunks, now and
        // then non-finite.
        let o = if k % 5 == 0 {
            let mut target = [0.0; 6];
            for v in target.iter_mut() {
                *v = rng.next() * 0.4;
            }
            if k % 85 == 0 {
                target[2] = f64::INFINITY;
            }
            s.cycle_target(Timestamp(now), &fb, target)
        } else {
            s.cycle(Timestamp(now), &fb)
        };
        for i in 0..3 {
            pos[i] = (pos[i] + o.linear[i] as f64 * 0.025).clamp(-0.6, 0.9);
        }
        sum = sum.wrapping_add(o.to_array().iter().map(|v| v.to_bits() as u64).sum::<u64>());
    }
    sum
}

fn exercising_config(on_stall: OnStall) -> StreamerConfig {
    let mut c = StreamerConfig::kinova_default();
    c.frames.policy = Frame::Tool;
    c.frames.arm = Frame::Base;
    c.frames.calib_rotation_xyzw = quat([1.0, 0.0, 0.0], 0.3);
    c.frames.lever_arm_m = [0.0, 0.0, 0.12];
    c.stall.on_stall = on_stall;
    c.chunk.sample = Sample::Linear;
    c.workspace = Some(WorkspaceConfig {
        min_m: [-0.3, -0.3, 0.05],
        max_m: [0.3, 0.3, 0.6],
        mode: BoxMode::Clip,
        target_lookahead_s: 0.2,
    });
    c
}

#[test]
fn streamer_cycles_allocate_nothing_rust_or_cxx() {
    for (cfg, name) in [
        (exercising_config(OnStall::Decay), "decay"),
        (exercising_config(OnStall::HoldLast), "hold_last"),
        (
            {
                let mut c = exercising_config(OnStall::HoldLast);
                c.frames.policy = Frame::Base;
                c.frames.arm = Frame::Tool;
                c.workspace.as_mut().unwrap().mode = BoxMode::Zero;
                c.synchronization = Synchronization::None;
                c
            },
            "base_to_tool",
        ),
    ] {
        let mut s = Streamer::new(cfg).unwrap();
        let mut rng = Rng(42);
        let mut pos = [0.0, 0.0, 0.3];
        // Warm-up (nothing is expected to need it; lazily-initialised runtime state would).
        workload(&mut s, &mut rng, 0, 1000, &mut pos);
        let before = s.stats();
        let cycles = 20_000;
        let (sum, c) = counted(|| workload(&mut s, &mut rng, 1000, cycles, &mut pos));
        let st = s.stats();
        eprintln!("{name}: {cycles} cycles, checksum {sum:#x}, counts {c:?}, stats {st:?}");
        assert_eq!(
            c,
            Counts {
                c_allocs: 0,
                c_frees: 0,
                rust_allocs: 0
            },
            "{name}: the hot path allocated"
        );
        // The workload did exercise the branches.
        assert_eq!(st.cycles - before.cycles, cycles);
        assert!(
            st.chunks_accepted > before.chunks_accepted + 1000,
            "{name}: {st:?}"
        );
        assert!(st.chunks_rejected_nonfinite > before.chunks_rejected_nonfinite);
        assert!(st.chunks_rejected_length > before.chunks_rejected_length);
        assert!(st.chunks_rejected_outdated > before.chunks_rejected_outdated);
        assert!(st.stalled_cycles > before.stalled_cycles);
        assert!(st.expired_cycles > before.expired_cycles);
        assert!(st.feedback_invalid_cycles > before.feedback_invalid_cycles);
        // One in five, less the few whose feedback was refused before the target was taken.
        let direct = st.direct_cycles - before.direct_cycles;
        assert!(
            direct > cycles / 5 - 10 && direct <= cycles / 5,
            "{name}: {direct}"
        );
        assert!(st.nonfinite_cycles > before.nonfinite_cycles);
        assert!(
            st.workspace_target_limited_cycles > before.workspace_target_limited_cycles,
            "{name}: {st:?}"
        );
    }
}

/// The anchor: the official crate's Rust wrapper allocates on every cycle (why the streamer does
/// not use it), and the interposer sees those allocations (C++ `std::vector`s from cxx included).
#[test]
fn official_wrapper_allocates_per_cycle() {
    let mut otg = ruckig::Ruckig::new_direct(6, 0.025);
    let mut inp = ruckig::InputParameter::new(6);
    let mut out = ruckig::OutputParameter::new_direct(6);
    inp.control_interface = ruckig::ControlInterface::Velocity;
    inp.max_acceleration = vec![1.0; 6];
    inp.max_jerk = vec![10.0; 6];
    inp.max_velocity = vec![1e9; 6];
    for _ in 0..10 {
        otg.update(&mut inp, &mut out);
        out.pass_to_input(&mut inp);
    }
    let (_, up) = counted(|| {
        inp.target_velocity[0] += 0.01;
        otg.update(&mut inp, &mut out)
    });
    let (_, pass) = counted(|| out.pass_to_input(&mut inp));
    eprintln!("official wrapper: update {up:?}, pass_to_input {pass:?}");
    assert!(up.c_allocs >= 3 && pass.c_allocs >= 12, "{up:?} {pass:?}");
}
