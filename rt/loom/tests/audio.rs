//! Model checks of awm-audio's two lock-free structures with loom: the sample ring
//! (`audio/src/ring.rs`, capture thread → front end) and the spectrogram window
//! (`audio/src/window.rs`, front end → control loop). Both files are compiled here by path,
//! with `audio/src/sync.rs` giving them loom's atomics and `UnsafeCell` under `--cfg awm_loom`,
//! so what is checked is the production code itself. loom reports any data race on the ring's
//! sample cells; the tests assert what each reader may see. Run with `RUSTFLAGS="--cfg awm_loom"
//! cargo test -p awm-rt-loom --release` (scripts/test does); without the cfg this file is empty.
#![cfg(awm_loom)]
#![allow(dead_code)]

#[path = "../../../audio/src/sync.rs"]
mod sync;

#[path = "../../../audio/src/ring.rs"]
mod ring;

#[path = "../../../audio/src/window.rs"]
mod window;

use std::sync::atomic::{AtomicUsize, Ordering};

use awm_core::Timestamp;
use loom::thread;

/// Explores with at most `bound` preemptions (the structures' loops make the unbounded state
/// space too large); counts the executions so that a model that explores nothing fails.
fn model(bound: usize, f: impl Fn() + Sync + Send + 'static) -> usize {
    static RUNS: AtomicUsize = AtomicUsize::new(0);
    RUNS.store(0, Ordering::Relaxed);
    let mut b = loom::model::Builder::new();
    b.preemption_bound = Some(bound);
    b.check(move || {
        RUNS.fetch_add(1, Ordering::Relaxed);
        f()
    });
    RUNS.load(Ordering::Relaxed)
}

/// The consumer pops exactly the samples the producer wrote, in order, none twice, none torn
/// (loom would report a race on a cell), and the time of sample 0 derived from whichever anchor
/// it reads is exact (a torn anchor, one push's index with the other's time, would be 3 ms off).
#[test]
fn ring_hands_over_what_was_written_in_order_with_a_consistent_anchor() {
    let runs = model(3, || {
        // 1 kHz: sample k at 1 s + k ms.
        let (mut p, mut c) = ring::sample_ring(4, 1000);
        let producer = thread::spawn(move || {
            let a = p.push(&[1.0, 2.0, 3.0], Timestamp(1_000_000_000));
            let b = p.push(&[4.0, 5.0, 6.0], Timestamp(1_003_000_000));
            (a, b)
        });
        let consumer = thread::spawn(move || {
            let mut got = Vec::new();
            let mut buf = [0.0f32; 4];
            for _ in 0..2 {
                let (n, first) = c.pop(&mut buf);
                assert_eq!(
                    first as usize,
                    got.len(),
                    "a gap or a repeat in the indices"
                );
                got.extend_from_slice(&buf[..n]);
                if c.read_index() > 0 {
                    assert_eq!(c.timestamp_of(0), Timestamp(1_000_000_000), "torn anchor");
                }
            }
            got
        });
        let (a, b) = producer.join().unwrap();
        let got = consumer.join().unwrap();
        assert_eq!(a, 3, "the first push fits the empty ring");
        let written: Vec<f32> = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0][..a + b].to_vec();
        assert!(
            written.starts_with(&got),
            "popped {got:?}, written {written:?}"
        );
    });
    assert!(runs > 50, "loom explored only {runs} executions");
}

/// Every snapshot the loop takes while the front end writes is whole: two consecutive frames,
/// each row one frame (not a mix of two), stamped with its own time, never older than the
/// snapshot before it. Frame k (0-based) holds `[k + 1, k + 1]` and is stamped `k + 1`.
#[test]
fn window_snapshots_are_never_torn_or_out_of_order() {
    let runs = model(2, || {
        let (mut w, r) = window::spectrogram_window(2, 2, 1);
        let writer = thread::spawn(move || {
            for k in 1..=4u32 {
                w.push(&[k as f32, k as f32], Timestamp(u64::from(k)));
            }
        });
        let reader = thread::spawn(move || {
            let mut out = [0.0f32; 4];
            let mut last = None;
            for _ in 0..2 {
                match r.snapshot(&mut out) {
                    Ok(m) => {
                        let (a, b) = (out[0], out[2]);
                        assert_eq!(out, [a, a, b, b], "a torn row: {out:?}");
                        assert_eq!(b, a + 1.0, "not consecutive frames: {out:?}");
                        assert_eq!(b as u64, m.newest_frame + 1, "{out:?} vs {m:?}");
                        assert_eq!(m.newest_ts, Timestamp(b as u64), "{m:?}");
                        assert_eq!(m.oldest_ts, Timestamp(a as u64), "{m:?}");
                        assert!(last.is_none_or(|l| m.newest_frame >= l), "went back: {m:?}");
                        last = Some(m.newest_frame);
                    }
                    Err(
                        window::WindowError::Filling { .. } | window::WindowError::Contended(_),
                    ) => {}
                    Err(e) => panic!("{e}"),
                }
            }
        });
        writer.join().unwrap();
        reader.join().unwrap();
    });
    assert!(runs > 50, "loom explored only {runs} executions");
}
