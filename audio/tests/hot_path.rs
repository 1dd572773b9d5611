//! The front-end thread's hot path allocates nothing after warm-up: ring push/pop, the worker's
//! resample → fbank → normalise → window chain at every supported rate, and window snapshots.
//! (Locks and syscalls: the code takes none by construction — atomics only; see the README.)

use awm_audio::frontend::{Frontend, FrontendWorker};
use awm_audio::normalise::Normaliser;
use awm_audio::ring::sample_ring;
use awm_audio::source::Signal;
use awm_audio::window::spectrogram_window;
use awm_audio::{FbankConfig, N_MELS};
use awm_core::Timestamp;
use awm_core::alloc_count::{CountingAlloc, count};

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

#[test]
fn front_end_thread_allocates_nothing_after_warm_up() {
    for rate in [44_100u32, 48_000, 96_000, 192_000] {
        let block = (rate / 100) as usize;
        let signal = Signal::Chirp {
            f0: 100.0,
            f1: 8000.0,
            seconds: 1.0,
            amplitude: 0.4,
        }
        .render(rate, rate as usize * 3);
        let (mut tx, rx) = sample_ring(rate as usize, rate);
        let (w, r) = spectrogram_window(128, N_MELS, 32);
        let norm = Normaliser::min_max(-15.9, 12.0, true).unwrap();
        let fe = Frontend::new(rate, FbankConfig::default(), Some(norm), "test").unwrap();
        let mut worker = FrontendWorker::new(rx, fe, w, block);
        let mut snap = vec![0.0f32; 128 * N_MELS];
        let mut blocks = signal.chunks_exact(block).enumerate();
        // Warm-up: the first 1.5 s fill the 128-frame window.
        for (k, c) in blocks.by_ref().take(150) {
            tx.push(c, Timestamp(k as u64 * 10_000_000));
            worker.poll();
        }
        let ((), n) = count(|| {
            for (k, c) in blocks.by_ref() {
                tx.push(c, Timestamp(k as u64 * 10_000_000));
                worker.poll();
                r.snapshot(&mut snap).unwrap();
            }
        });
        assert_eq!(
            n, 0,
            "{rate} Hz: {n} allocations in 1.5 s of steady-state front end"
        );
        assert!(
            worker.stats().frames > 280,
            "{rate} Hz: {:?}",
            worker.stats()
        );
        assert!(snap.iter().all(|v| (-1.0..=1.0).contains(v)));
    }
}
