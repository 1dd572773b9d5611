//! Concurrent stress test of the triple buffer: no torn frames, sequence never goes backwards.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use awm_camera::{FrameMeta, frame_handoff};
use awm_core::Timestamp;

const CAP: usize = 64 * 1024;
/// The producer runs at least `run_for` and until the reader has seen this many new frames (or
/// a minute has passed), so a loaded machine stretches the run instead of thinning it.
const MIN_NEW_FRAMES: u64 = 200;

#[test]
fn no_torn_frames_and_monotonic_seq() {
    let (mut tx, mut rx) = frame_handoff(CAP);
    let done = Arc::new(AtomicBool::new(false));
    let seen_new = Arc::new(AtomicU64::new(0));
    let run_for = Duration::from_millis(1500);
    let give_up = Duration::from_secs(60);

    let producer = {
        let done = Arc::clone(&done);
        let seen_new = Arc::clone(&seen_new);
        std::thread::spawn(move || {
            let start = Instant::now();
            let mut seq = 0u64;
            while start.elapsed() < run_for
                || (seen_new.load(Ordering::Relaxed) < MIN_NEW_FRAMES && start.elapsed() < give_up)
            {
                // Varying lengths, every byte = low byte of seq, and the length encodes seq too.
                let len = CAP - (seq % 1000) as usize;
                let b = seq as u8;
                tx.slot_mut()[..len].fill(b);
                let meta = FrameMeta {
                    ts: Timestamp(seq),
                    seq,
                    width: len as u32,
                    height: 1,
                };
                tx.commit(meta, len).unwrap();
                seq += 1;
            }
            done.store(true, Ordering::Release);
            seq
        })
    };

    let mut last: Option<u64> = None;
    let (mut reads, mut new_frames) = (0u64, 0u64);
    loop {
        let finished = done.load(Ordering::Acquire);
        if let Some(f) = rx.latest() {
            reads += 1;
            let seq = f.meta.seq;
            assert_eq!(
                f.data.len(),
                f.meta.width as usize,
                "seq {seq}: length/meta mismatch"
            );
            assert_eq!(
                f.data.len(),
                CAP - (seq % 1000) as usize,
                "seq {seq}: wrong length"
            );
            let b = seq as u8;
            if let Some(i) = f.data.iter().position(|&x| x != b) {
                panic!("torn frame: seq {seq} has byte {} at {i}", f.data[i]);
            }
            assert_eq!(f.meta.ts, Timestamp(seq));
            if let Some(prev) = last {
                if f.is_new {
                    assert!(seq > prev, "new frame {seq} after {prev}");
                    new_frames += 1;
                    seen_new.store(new_frames, Ordering::Relaxed);
                } else {
                    assert_eq!(seq, prev, "repeat read changed frame");
                }
            }
            last = Some(seq);
        }
        if finished {
            break;
        }
    }
    let produced = producer.join().unwrap();
    // After the producer is done the reader sees its final frame.
    let f = rx.latest().unwrap();
    assert_eq!(f.meta.seq, produced - 1);
    assert!(
        produced > 1000 && reads > 1000 && new_frames >= MIN_NEW_FRAMES,
        "produced {produced}, reads {reads}, new {new_frames}"
    );
}
