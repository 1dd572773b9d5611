//! Zero heap allocations per 10 ms of input after warm-up, on the hot paths the benchmarks time:
//! `Fbank::push`, `StreamResampler::push`, `Frontend::push` (48/96/192 kHz) and the camera
//! `Preprocessor::process`. Counted with awm-core's per-thread counting allocator; these tests
//! assert behaviour (allocation counts, frames produced), never timing.

use awm_audio::fbank::{Fbank, FbankConfig};
use awm_audio::frontend::Frontend;
use awm_audio::normalise::Normaliser;
use awm_audio::resample::StreamResampler;
use awm_camera::{PreprocessConfig, Preprocessor};
use awm_core::alloc_count::{CountingAlloc, count};

#[global_allocator]
static A: CountingAlloc = CountingAlloc;

const HOPS: usize = 1000;

/// A deterministic test signal (a sum of two tones and a little LCG noise) at `rate`.
fn signal(rate: u32, n: usize) -> Vec<f32> {
    let mut s = 0x2024_0601u32;
    (0..n)
        .map(|i| {
            s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            let t = i as f32 / rate as f32;
            0.3 * (2.0 * std::f32::consts::PI * 440.0 * t).sin()
                + 0.1 * (2.0 * std::f32::consts::PI * 3150.0 * t).sin()
                + 0.01 * ((s >> 8) as f32 / (1u32 << 24) as f32 - 0.5)
        })
        .collect()
}

#[test]
fn counting_allocator_sees_allocations() {
    // Guards the tests below against a counter that silently counts nothing.
    let (v, n) = count(|| vec![1u8; 64]);
    assert_eq!(v.len(), 64);
    assert!(n >= 1);
}

#[test]
fn fbank_push_allocates_nothing_per_hop() {
    let cfg = FbankConfig::default();
    let x = signal(44_100, cfg.frame_length + (HOPS + 100) * cfg.frame_shift);
    let mut fb = Fbank::new(cfg.clone()).unwrap();
    let mut sink = vec![0.0f32; cfg.n_mels];
    let warm = cfg.frame_length + 100 * cfg.frame_shift;
    fb.push(&x[..warm], |f| sink.copy_from_slice(f));
    let mut frames = 0;
    let ((), allocs) = count(|| {
        for hop in x[warm..].chunks_exact(cfg.frame_shift).take(HOPS) {
            fb.push(hop, |f| {
                sink.copy_from_slice(f);
                frames += 1;
            });
        }
    });
    assert_eq!(frames, HOPS, "one frame per hop");
    assert_eq!(
        allocs, 0,
        "Fbank::push allocated {allocs} times in {HOPS} hops"
    );
}

#[test]
fn fbank_push_allocates_nothing_for_odd_chunks() {
    let cfg = FbankConfig::default();
    let x = signal(44_100, 200_000);
    let mut fb = Fbank::new(cfg.clone()).unwrap();
    fb.push(&x[..5_000], |_| {});
    let mut frames = 0u64;
    let ((), allocs) = count(|| {
        let mut rest = &x[5_000..];
        for size in [1usize, 37, 440, 441, 442, 1102, 4410, 9999].iter().cycle() {
            if rest.len() < *size {
                break;
            }
            fb.push(&rest[..*size], |_| frames += 1);
            rest = &rest[*size..];
        }
    });
    assert!(frames > 400);
    assert_eq!(allocs, 0);
}

#[test]
fn resampler_push_allocates_nothing_per_10ms() {
    for rate in [48_000u32, 96_000, 192_000] {
        let chunk = rate as usize / 100;
        let x = signal(rate, chunk * (HOPS + 100));
        let mut r = StreamResampler::new(rate, 44_100).unwrap();
        let mut produced = 0usize;
        for c in x.chunks_exact(chunk).take(100) {
            r.push(c, |o| produced += o.len());
        }
        let before = produced;
        let ((), allocs) = count(|| {
            for c in x.chunks_exact(chunk).skip(100) {
                r.push(c, |o| produced += o.len());
            }
        });
        // 10 s of input gives 10 s of output, give or take a block or two (the
        // delay is trimmed from the start).
        let out = produced - before;
        assert!(
            out.abs_diff(HOPS * 441) <= 4 * 441,
            "{rate} Hz: {out} output samples for {HOPS} x 10 ms"
        );
        assert_eq!(
            allocs, 0,
            "{rate} Hz: StreamResampler::push allocated {allocs} times"
        );
    }
}

#[test]
fn frontend_push_allocates_nothing_per_10ms() {
    for rate in [44_100u32, 48_000, 96_000, 192_000] {
        let chunk = rate as usize / 100;
        let x = signal(rate, chunk * (HOPS + 100));
        let norm = Normaliser::min_max(-15.942385, 5.0, true).unwrap();
        let mut fe = Frontend::new(rate, FbankConfig::default(), Some(norm), "alloc test").unwrap();
        let mut sink = vec![0.0f32; 128];
        for c in x.chunks_exact(chunk).take(100) {
            fe.push(c, |_, f| sink.copy_from_slice(f));
        }
        let before = fe.frames_emitted();
        let ((), allocs) = count(|| {
            for c in x.chunks_exact(chunk).skip(100) {
                fe.push(c, |_, f| sink.copy_from_slice(f));
            }
        });
        let frames = fe.frames_emitted() - before;
        assert!(
            frames.abs_diff(HOPS as u64) <= 5,
            "{rate} Hz: {frames} frames for {HOPS} x 10 ms"
        );
        assert_eq!(
            allocs, 0,
            "{rate} Hz: Frontend::push allocated {allocs} times"
        );
    }
}

#[test]
fn camera_preprocess_allocates_nothing_per_frame() {
    for (w, h) in [(640u32, 480u32), (1280, 720)] {
        let rgb: Vec<u8> = (0..w as usize * h as usize * 3)
            .map(|i| (i * 7 % 251) as u8)
            .collect();
        let mut p = Preprocessor::new(PreprocessConfig::default()).unwrap();
        let mut out = vec![0.0f32; p.output_len()];
        p.process(&rgb, w, h, &mut out).unwrap();
        let (r, allocs) = count(|| {
            for _ in 0..20 {
                p.process(&rgb, w, h, &mut out).unwrap();
            }
        });
        assert!(out.iter().all(|v| v.is_finite()));
        let () = r;
        assert_eq!(
            allocs, 0,
            "{w}x{h}: Preprocessor::process allocated {allocs} times"
        );
    }
}
