//! Model checks of awm-rt's lock-free cells with loom: every interleaving of the threads (and
//! every reordering the memory model allows) of small scenarios is explored. Run with
//! `RUSTFLAGS="--cfg awm_loom" cargo test -p awm-rt-loom --release` (scripts/test does, in
//! target/loom); without the cfg this file is empty. Every participant runs on a thread of its
//! own (loom explores the main thread's operations against a spawned thread's only partly).
#![cfg(awm_loom)]

use std::sync::atomic::{AtomicUsize, Ordering};

use awm_rt::cells::{Mailbox, SeqCell};
use loom::sync::Arc;
use loom::thread;

/// A reader racing two writes never keeps a torn copy and never goes back in time: every value
/// is `[k, k, k]`, written in order k = 1, 2. Also counts the explored executions, so that a
/// model that explores nothing fails.
#[test]
fn seq_cell_reads_are_never_torn_or_older_than_the_last_read() {
    static RUNS: AtomicUsize = AtomicUsize::new(0);
    loom::model(|| {
        RUNS.fetch_add(1, Ordering::Relaxed);
        let c = Arc::new(SeqCell::new(3));
        let (w, r) = (c.clone(), c.clone());
        let writer = thread::spawn(move || {
            w.write([1, 1, 1]);
            w.write([2, 2, 2]);
        });
        let reader = thread::spawn(move || {
            let mut out = [0u64; 3];
            let mut last = (0u64, 0u64);
            for _ in 0..2 {
                if let Some(s) = r.read(last.0, &mut out) {
                    assert!(out.iter().all(|v| *v == out[0]), "torn copy {out:?}");
                    assert!(out[0] > last.1, "value {} after {}", out[0], last.1);
                    assert!(s > last.0 && s % 2 == 0, "sequence {s} after {}", last.0);
                    last = (s, out[0]);
                }
            }
        });
        writer.join().unwrap();
        reader.join().unwrap();
        // After the writer is done the newest value is there.
        let mut out = [0u64; 3];
        assert!(c.read(0, &mut out).is_some());
        assert_eq!(out, [2, 2, 2]);
    });
    let runs = RUNS.load(Ordering::Relaxed);
    assert!(runs > 100, "loom explored only {runs} executions");
}

/// The box put into a mailbox comes out exactly once, whole, whichever side runs first; a put
/// into a full mailbox gets its box back (loom also checks that nothing leaks or is freed twice).
#[test]
fn mailbox_hands_the_box_over_exactly_once() {
    static RUNS: AtomicUsize = AtomicUsize::new(0);
    loom::model(|| {
        RUNS.fetch_add(1, Ordering::Relaxed);
        let m = Arc::new(Mailbox::new());
        let (p, t) = (m.clone(), m.clone());
        let putter = thread::spawn(move || {
            let first = p.put(Box::new(7u64)).is_ok();
            let second = p.put(Box::new(8u64));
            (first, second.err().map(|b| *b))
        });
        let taker = thread::spawn(move || {
            let mut got = Vec::new();
            for _ in 0..2 {
                if let Some(b) = t.take() {
                    got.push(*b);
                }
            }
            got
        });
        let (first, refused) = putter.join().unwrap();
        let mut got = taker.join().unwrap();
        assert!(first, "the first put finds the mailbox empty");
        while let Some(b) = m.take() {
            got.push(*b);
        }
        // 7 always arrives, first; 8 arrives unless the mailbox was still full.
        assert_eq!(got.first(), Some(&7));
        match refused {
            Some(v) => assert_eq!((v, got.len()), (8, 1)),
            None => assert_eq!(got, [7, 8]),
        }
    });
    let runs = RUNS.load(Ordering::Relaxed);
    assert!(runs > 10, "loom explored only {runs} executions");
}
