//! The lock-free structures under concurrent stress, and the front-end worker that joins them.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use awm_audio::frontend::{Frontend, FrontendWorker};
use awm_audio::ring::sample_ring;
use awm_audio::window::{WindowError, spectrogram_window};
use awm_audio::{FbankConfig, N_MELS};
use awm_core::Timestamp;

/// Sample `i` of the stress stream: exactly representable and distinct over 2^24 samples.
fn value(i: u64) -> f32 {
    (i % (1 << 24)) as f32
}

#[test]
fn ring_delivers_every_sample_in_order_under_concurrency() {
    const TOTAL: u64 = 2_000_000;
    let (mut tx, mut rx) = sample_ring(1024, 48_000);
    let producer = std::thread::spawn(move || {
        let mut next = 0u64;
        let mut chunk = [0.0f32; 97];
        while next < TOTAL {
            let n = (chunk.len() as u64).min(TOTAL - next) as usize;
            // Push only what fits, so nothing is dropped: this test is about ordering.
            let n = n.min(tx.free());
            if n == 0 {
                std::thread::yield_now();
                continue;
            }
            for (k, c) in chunk[..n].iter_mut().enumerate() {
                *c = value(next + k as u64);
            }
            assert_eq!(tx.push(&chunk[..n], Timestamp(next)), n);
            next += n as u64;
        }
    });
    let mut expect = 0u64;
    let mut buf = [0.0f32; 61];
    while expect < TOTAL {
        let (n, first) = rx.pop(&mut buf);
        if n == 0 {
            std::thread::yield_now();
            continue;
        }
        assert_eq!(first, expect, "absolute index of the first sample");
        for (k, &v) in buf[..n].iter().enumerate() {
            assert_eq!(v, value(expect + k as u64), "sample {}", expect + k as u64);
        }
        expect += n as u64;
    }
    producer.join().unwrap();
    assert_eq!(rx.overruns().samples, 0);
}

#[test]
fn ring_counts_overruns_and_keeps_what_it_kept_in_order() {
    let (mut tx, mut rx) = sample_ring(64, 44_100);
    let data: Vec<f32> = (0..100).map(|i| i as f32).collect();
    assert_eq!(tx.push(&data, Timestamp(0)), 64);
    assert_eq!(tx.push(&data[..5], Timestamp(1)), 0);
    let o = rx.overruns();
    assert_eq!((o.samples, o.events), (36 + 5, 2));
    let mut out = [0.0f32; 100];
    let (n, first) = rx.pop(&mut out);
    assert_eq!((n, first), (64, 0));
    assert_eq!(&out[..64], &data[..64]);
}

#[test]
fn ring_timestamps_follow_the_newest_anchor() {
    let (mut tx, rx) = sample_ring(1 << 16, 48_000);
    tx.push(&[0.0; 480], Timestamp(1_000_000_000));
    // Sample 240 is 5 ms after sample 0.
    assert_eq!(rx.timestamp_of(240), Timestamp(1_005_000_000));
    // A later push re-anchors (e.g. the device clock drifted by 1 ms).
    tx.push(&[0.0; 480], Timestamp(1_011_000_000));
    assert_eq!(rx.timestamp_of(480), Timestamp(1_011_000_000));
    assert_eq!(rx.timestamp_of(0), Timestamp(1_001_000_000));
}

#[test]
fn window_snapshots_are_never_torn_under_a_fast_writer() {
    const BINS: usize = 128;
    const FRAMES: usize = 16;
    let (mut w, r) = spectrogram_window(FRAMES, BINS, 4);
    let stop = Arc::new(AtomicBool::new(false));
    let stop2 = stop.clone();
    let writer = std::thread::spawn(move || {
        let mut frame = [0.0f32; BINS];
        let mut i = 0u64;
        while !stop2.load(Ordering::Relaxed) {
            frame.iter_mut().for_each(|x| *x = i as f32);
            w.push(&frame, Timestamp(i * 10));
            i += 1;
        }
        i
    });
    let mut out = vec![0.0f32; FRAMES * BINS];
    let (mut ok, mut contended, mut last) = (0u32, 0u32, 0u64);
    let deadline = std::time::Instant::now() + Duration::from_millis(1500);
    while std::time::Instant::now() < deadline && ok < 20_000 {
        match r.snapshot(&mut out) {
            Ok(meta) => {
                ok += 1;
                assert!(meta.newest_frame >= last, "frames went backwards");
                last = meta.newest_frame;
                let first = meta.newest_frame + 1 - FRAMES as u64;
                for (row, f) in (first..=meta.newest_frame).enumerate() {
                    let cells = &out[row * BINS..(row + 1) * BINS];
                    assert!(
                        cells.iter().all(|&x| x == f as f32),
                        "torn row {row} of frame {f}"
                    );
                }
                assert_eq!(meta.newest_ts, Timestamp(meta.newest_frame * 10));
                assert_eq!(meta.oldest_ts, Timestamp(first * 10));
            }
            Err(WindowError::Filling { .. }) => {}
            Err(WindowError::Contended(_)) => contended += 1,
            Err(e) => panic!("{e}"),
        }
    }
    stop.store(true, Ordering::Relaxed);
    let written = writer.join().unwrap();
    assert!(
        ok > 0,
        "no snapshot succeeded ({contended} contended, {written} frames)"
    );
}

#[test]
fn window_reports_filling_and_bad_buffers() {
    let (mut w, r) = spectrogram_window(4, 2, 2);
    let mut out = vec![0.0; 8];
    assert_eq!(
        r.snapshot(&mut out),
        Err(WindowError::Filling { have: 0, need: 4 })
    );
    for i in 0..6 {
        w.push(&[i as f32, -(i as f32)], Timestamp(i));
    }
    let meta = r.snapshot(&mut out).unwrap();
    assert_eq!(out, vec![2.0, -2.0, 3.0, -3.0, 4.0, -4.0, 5.0, -5.0]);
    assert_eq!(meta.newest_frame, 5);
    assert!(matches!(
        r.snapshot(&mut [0.0; 3]),
        Err(WindowError::BufferSize { got: 3, need: 8 })
    ));
}

#[test]
fn worker_turns_ring_samples_into_stamped_window_frames() {
    let rate = 48_000;
    let (mut tx, rx) = sample_ring(rate as usize, rate);
    let (w, r) = spectrogram_window(8, N_MELS, 8);
    let fe = Frontend::new(rate, FbankConfig::default(), None, "test").unwrap();
    let mut worker = FrontendWorker::new(rx, fe, w, 480);
    let t0 = Timestamp(5_000_000_000);
    let signal: Vec<f32> = (0..rate / 2)
        .map(|i| {
            (0.3 * (2.0 * std::f64::consts::PI * 1000.0 * i as f64 / rate as f64).sin()) as f32
        })
        .collect();
    // Push 10 ms at a time, each block stamped with its ideal capture time.
    for (k, c) in signal.chunks(480).enumerate() {
        tx.push(c, t0.add_nanos(k as u64 * 10_000_000));
        worker.poll();
    }
    let stats = worker.stats();
    // 0.5 s at 48 kHz → 22050 samples at 44.1 kHz minus the resampler's buffering.
    assert!(stats.frames >= 40, "{stats:?}");
    assert_eq!(stats.gaps, 0);
    let mut out = vec![0.0; 8 * N_MELS];
    let meta = r.snapshot(&mut out).unwrap();
    // Frame f starts at 44.1 kHz sample 441 f, i.e. 10 ms f after the stream's first sample.
    assert_eq!(meta.newest_ts, t0.add_nanos(meta.newest_frame * 10_000_000));
    // 1 kHz sits in one mel bin: it must dominate.
    let last = &out[7 * N_MELS..];
    let peak = last.iter().cloned().fold(f32::MIN, f32::max);
    assert!(
        peak > 0.0,
        "a 0.3-amplitude tone must have positive log energy, got {peak}"
    );
}

#[test]
fn worker_restarts_the_chain_after_an_overrun() {
    let (mut tx, rx) = sample_ring(4096, 44_100);
    let (w, _r) = spectrogram_window(4, N_MELS, 4);
    let fe = Frontend::new(44_100, FbankConfig::default(), None, "test").unwrap();
    let mut worker = FrontendWorker::new(rx, fe, w, 441);
    tx.push(&[0.1; 3000], Timestamp(0));
    worker.poll();
    let before = worker.stats();
    tx.push(&[0.1; 6000], Timestamp(1)); // more than the ring holds: an overrun
    worker.poll();
    let after = worker.stats();
    assert_eq!(after.gaps, before.gaps + 1);
    assert!(after.dropped_samples > 0);
}

#[test]
fn a_reported_loss_restarts_the_chain_like_an_overrun() {
    let (mut tx, rx) = sample_ring(4096, 44_100);
    let (w, _r) = spectrogram_window(4, N_MELS, 4);
    let fe = Frontend::new(44_100, FbankConfig::default(), None, "test").unwrap();
    let mut worker = FrontendWorker::new(rx, fe, w, 441);
    tx.push(&[0.1; 3000], Timestamp(0));
    worker.poll();
    let before = worker.stats();
    assert_eq!(before.gaps, 0);
    tx.report_lost(441);
    tx.push(&[0.1; 441], Timestamp(1));
    worker.poll();
    let after = worker.stats();
    assert_eq!(after.gaps, 1);
    assert_eq!(after.dropped_samples, 441);
}
