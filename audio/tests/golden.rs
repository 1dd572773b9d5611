//! The filterbank against the torchaudio goldens (see `golden/README.md` for their provenance and
//! the tolerances), plus the streaming invariance the daemon relies on.

use std::path::PathBuf;

use awm_audio::fbank::{Fbank, FbankConfig, LOG_FLOOR, hanning_window, mel_banks};
use awm_audio::npy::read_npy;
use awm_audio::wav::read_wav;
use proptest::prelude::*;

fn golden(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/golden")
        .join(name)
}

/// Max |Δ| where the reference is >= -8, and where it is below.
fn compare(ours: &[f32], reference: &[f64]) -> (f64, f64) {
    assert_eq!(ours.len(), reference.len());
    let (mut hi, mut lo) = (0.0f64, 0.0f64);
    for (&a, &r) in ours.iter().zip(reference) {
        let d = (a as f64 - r).abs();
        if r >= -8.0 {
            hi = hi.max(d);
        } else {
            lo = lo.max(d);
        }
    }
    (hi, lo)
}

fn check_clip(stem: &str) {
    let wav = read_wav(&golden(&format!("{stem}.f32.wav")), 0).unwrap();
    assert_eq!(wav.sample_rate, 44_100);
    let mut fb = Fbank::new(FbankConfig::default()).unwrap();
    let ours = fb.compute(&wav.samples);
    for reference in ["fbank_torchaudio_f32", "fbank_numpy_f64"] {
        let r = read_npy(&golden(&format!("{stem}.{reference}.npy"))).unwrap();
        assert_eq!(
            r.shape,
            vec![ours.len() / 128, 128],
            "{stem} vs {reference}"
        );
        let (hi, lo) = compare(&ours, &r.data);
        eprintln!("{stem} vs {reference}: max |d| {hi:.2e} (ref >= -8), {lo:.2e} (below)");
        assert!(
            hi <= 5e-4,
            "{stem} vs {reference}: {hi} > 5e-4 where ref >= -8"
        );
        assert!(lo <= 1e-2, "{stem} vs {reference}: {lo} > 1e-2 below -8");
    }
}

#[test]
fn chirp_matches_torchaudio() {
    check_clip("chirp_200_4000_2s");
}

#[test]
fn white_noise_matches_torchaudio() {
    check_clip("white_noise_seed20240601_2s");
}

#[test]
fn window_matches_torchaudio_hanning() {
    let r = read_npy(&golden("window_hanning_1102.npy")).unwrap();
    let w = hanning_window(1102);
    assert_eq!(r.data.len(), w.len());
    // torchaudio computes the window in f32: allow two ulps.
    for (i, (&a, &b)) in w.iter().zip(&r.data).enumerate() {
        assert!((a as f64 - b).abs() <= 2.5e-7, "window[{i}]: {a} vs {b}");
    }
}

#[test]
fn mel_matrix_matches_reference() {
    let r = read_npy(&golden("melbanks_128x1025_44k1_nfft2048_f64.npy")).unwrap();
    assert_eq!(r.shape, vec![128, 1025]);
    let m = mel_banks(&FbankConfig::default());
    for (i, row) in m.iter().enumerate() {
        assert_eq!(row[1024], 0.0, "Nyquist column of filter {i} must be zero");
        for (k, &w) in row.iter().enumerate() {
            let d = (w - r.data[i * 1025 + k]).abs();
            assert!(d <= 1e-9, "mel[{i}][{k}]: {w} vs {}", r.data[i * 1025 + k]);
        }
    }
}

#[test]
fn digital_silence_is_exactly_the_log_floor() {
    let mut fb = Fbank::new(FbankConfig::default()).unwrap();
    let out = fb.compute(&vec![0.0; 57_109]);
    assert_eq!(out.len(), 128 * 128, "57109 samples make 128 frames");
    assert_eq!(LOG_FLOOR.ln(), -15.942385);
    assert!(out.iter().all(|&x| x == -15.942385));
}

#[test]
fn frame_counts_follow_snip_edges() {
    let cfg = FbankConfig::default();
    assert_eq!(cfg.frames_for(1101), 0);
    assert_eq!(cfg.frames_for(1102), 1);
    assert_eq!(cfg.frames_for(57_109), 128);
    assert_eq!(cfg.frames_for(113_557), 256);
    let mut fb = Fbank::new(cfg).unwrap();
    assert_eq!(fb.compute(&vec![0.1; 113_557]).len(), 256 * 128);
}

#[test]
fn bad_configs_are_refused_with_the_reason() {
    let cfg = FbankConfig {
        frame_shift: 0,
        ..FbankConfig::default()
    };
    let e = Fbank::new(cfg).unwrap_err().to_string();
    assert!(e.contains("frame_shift"), "{e}");
    let cfg = FbankConfig {
        high_freq: 30_000.0,
        ..FbankConfig::default()
    };
    let e = Fbank::new(cfg).unwrap_err().to_string();
    assert!(e.contains("Nyquist"), "{e}");
}

fn chirp() -> &'static [f32] {
    use std::sync::OnceLock;
    static S: OnceLock<Vec<f32>> = OnceLock::new();
    S.get_or_init(|| {
        read_wav(&golden("chirp_200_4000_2s.f32.wav"), 0)
            .unwrap()
            .samples[..20_000]
            .to_vec()
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]
    /// Frames are bit-identical however the samples are chunked.
    #[test]
    fn chunking_does_not_change_frames(sizes in prop::collection::vec(1usize..3000, 1..40)) {
        let samples = chirp();
        let whole = Fbank::new(FbankConfig::default()).unwrap().compute(samples);
        let mut fb = Fbank::new(FbankConfig::default()).unwrap();
        let mut chunked = Vec::new();
        let mut pos = 0;
        let mut i = 0;
        while pos < samples.len() {
            let n = sizes[i % sizes.len()].min(samples.len() - pos);
            fb.push(&samples[pos..pos + n], |f| chunked.extend_from_slice(f));
            pos += n;
            i += 1;
        }
        prop_assert_eq!(whole.len(), chunked.len());
        prop_assert!(whole.iter().zip(&chunked).all(|(a, b)| a.to_bits() == b.to_bits()));
    }
}
