//! The resampler with tones: passband flat to 20 kHz within 0.1 dB, aliases and images at or
//! below -80 dB, and the streamed output independent of how the input is chunked.

use awm_audio::resample::StreamResampler;

const OUT: u32 = 44_100;

fn tone(rate: u32, freq: f64, n: usize) -> Vec<f32> {
    (0..n)
        .map(|i| (0.5 * (2.0 * std::f64::consts::PI * freq * i as f64 / rate as f64).sin()) as f32)
        .collect()
}

fn resample(from: u32, input: &[f32], chunk: usize) -> Vec<f32> {
    let mut r = StreamResampler::new(from, OUT).unwrap();
    let mut out = Vec::new();
    for c in input.chunks(chunk) {
        r.push(c, |o| out.extend_from_slice(o));
    }
    r.flush(|o| out.extend_from_slice(o));
    out
}

/// Least-squares fit of `a sin + b cos` at `freq`; returns (amplitude, rms of the residual).
fn fit(x: &[f32], rate: u32, freq: f64) -> (f64, f64) {
    let w = 2.0 * std::f64::consts::PI * freq / rate as f64;
    let (mut ss, mut cc, mut sc, mut xs, mut xc) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (i, &v) in x.iter().enumerate() {
        let (s, c) = (w * i as f64).sin_cos();
        ss += s * s;
        cc += c * c;
        sc += s * c;
        xs += v as f64 * s;
        xc += v as f64 * c;
    }
    let det = ss * cc - sc * sc;
    let a = (xs * cc - xc * sc) / det;
    let b = (xc * ss - xs * sc) / det;
    let mut res = 0.0;
    for (i, &v) in x.iter().enumerate() {
        let (s, c) = (w * i as f64).sin_cos();
        res += (v as f64 - a * s - b * c).powi(2);
    }
    ((a * a + b * b).sqrt(), (res / x.len() as f64).sqrt())
}

fn db(x: f64) -> f64 {
    20.0 * x.log10()
}

/// The steady-state middle of an output (the filter's edges are excluded).
fn middle(x: &[f32]) -> &[f32] {
    &x[x.len() / 4..x.len() * 3 / 4]
}

#[test]
fn output_length_and_alignment() {
    for from in [48_000, 96_000, 192_000] {
        let n = from as usize; // 1 s
        let out = resample(from, &tone(from, 1000.0, n), 777);
        assert_eq!(
            out.len(),
            OUT as usize,
            "{from} Hz: 1 s in must give 44100 samples out"
        );
        // The delay is trimmed: the output's phase matches an ideal 1 kHz sine from t = 0.
        let ideal = tone(OUT, 1000.0, out.len());
        let m = |x: &[f32]| middle(x).to_vec();
        let err = m(&out)
            .iter()
            .zip(m(&ideal))
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(
            err < 1e-3,
            "{from} Hz: output deviates {err} from the ideal sine"
        );
    }
}

#[test]
fn passband_is_flat_to_20_khz() {
    for from in [48_000, 96_000, 192_000] {
        for freq in [
            50.0, 440.0, 1000.0, 5000.0, 10_000.0, 15_000.0, 18_000.0, 19_000.0, 20_000.0,
        ] {
            let out = resample(from, &tone(from, freq, from as usize / 2), 1024);
            let (amp, residual) = fit(middle(&out), OUT, freq);
            let gain_db = db(amp / 0.5);
            let noise_db = db(residual / 0.5);
            eprintln!("{from} Hz, {freq} Hz: gain {gain_db:+.4} dB, residual {noise_db:.1} dB");
            assert!(
                gain_db.abs() <= 0.1,
                "{from} Hz, {freq} Hz tone: gain {gain_db} dB"
            );
            assert!(
                noise_db <= -80.0,
                "{from} Hz, {freq} Hz: distortion {noise_db} dB"
            );
        }
    }
}

#[test]
fn out_of_band_tones_are_rejected() {
    // A tone above the output Nyquist (22.05 kHz) must not fold back: everything that comes out is
    // an alias. Tones from the start of the stop band up to the input Nyquist.
    let cases: [(u32, &[f64]); 3] = [
        (48_000, &[22_500.0, 23_000.0, 23_900.0]),
        (96_000, &[22_500.0, 24_000.0, 30_000.0, 40_000.0, 47_000.0]),
        (192_000, &[22_500.0, 25_000.0, 44_100.0, 60_000.0, 90_000.0]),
    ];
    for (from, freqs) in cases {
        for &freq in freqs {
            let out = resample(from, &tone(from, freq, from as usize / 2), 1024);
            let x = middle(&out);
            let rms = (x.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / x.len() as f64).sqrt();
            let level = db(rms / (0.5 / 2f64.sqrt()));
            eprintln!("{from} Hz, {freq} Hz: alias level {level:.1} dB");
            assert!(
                level <= -80.0,
                "{from} Hz input, {freq} Hz tone: alias at {level} dB"
            );
        }
    }
}

#[test]
fn chunking_does_not_change_the_output() {
    let input = tone(96_000, 3000.0, 50_000);
    let a = resample(96_000, &input, 1);
    let b = resample(96_000, &input, 960);
    let c = resample(96_000, &input, 50_000);
    assert_eq!(a, b);
    assert_eq!(b, c);
}

#[test]
fn same_rate_passes_through() {
    let input = tone(44_100, 1000.0, 5000);
    assert_eq!(resample(44_100, &input, 300), input);
}
