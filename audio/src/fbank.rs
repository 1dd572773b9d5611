//! The Kaldi log-Mel filterbank of the paper (AudioMAE recipe), streaming, on rustfft.
//!
//! Parameters and the order of operations follow `torchaudio.compliance.kaldi.fbank` with
//! `htk_compat=False, window_type="hanning", dither=0, num_mel_bins=128, frame_shift=10,
//! frame_length=25, use_energy=False, snip_edges=True` at 44.1 kHz; see the README of this crate for
//! the table and the golden tests in `tests/golden.rs` for the tolerances.
//!
//! Samples go in as chunks of any size; a frame comes out every 441 samples once 1102 have been
//! seen. The output does not depend on how the input was chunked, and after construction
//! [`Fbank::push`] performs no heap allocation.

use std::sync::Arc;

use realfft::num_complex::Complex;
use realfft::{RealFftPlanner, RealToComplex};

use crate::AudioError;

/// Number of mel bins of the paper's front end.
pub const N_MELS: usize = 128;

/// The sample rate the filterbank runs at.
pub const FBANK_SAMPLE_RATE: u32 = 44_100;

/// `f32::EPSILON`, the floor Kaldi applies before the log (so silence is `ln(eps)` = -15.942385).
pub const LOG_FLOOR: f32 = f32::EPSILON;

/// The filterbank's parameters. [`FbankConfig::default`] is the paper's; change a field only to match
/// a model trained differently (the model contract records these values).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FbankConfig {
    /// Input sample rate in Hz.
    pub sample_rate: u32,
    /// Frame length in samples (25 ms → `int(44100 * 0.025)` = 1102).
    pub frame_length: usize,
    /// Frame shift in samples (10 ms → 441).
    pub frame_shift: usize,
    /// Number of triangular mel filters.
    pub n_mels: usize,
    /// Lowest filter edge in Hz.
    pub low_freq: f64,
    /// Highest filter edge in Hz; `<= 0` means Nyquist + this value (Kaldi's convention).
    pub high_freq: f64,
    /// Pre-emphasis coefficient.
    pub preemphasis: f32,
    /// Subtract each frame's mean before pre-emphasis.
    pub remove_dc_offset: bool,
}

impl Default for FbankConfig {
    fn default() -> Self {
        Self {
            sample_rate: FBANK_SAMPLE_RATE,
            frame_length: 1102,
            frame_shift: 441,
            n_mels: N_MELS,
            low_freq: 20.0,
            high_freq: 0.0,
            preemphasis: 0.97,
            remove_dc_offset: true,
        }
    }
}

impl FbankConfig {
    /// FFT size: the next power of two of the frame length (2048 for the paper).
    pub fn n_fft(&self) -> usize {
        self.frame_length.next_power_of_two()
    }

    /// Frames produced from `n` samples with `snip_edges = true`.
    pub fn frames_for(&self, n: usize) -> usize {
        if n < self.frame_length {
            0
        } else {
            1 + (n - self.frame_length) / self.frame_shift
        }
    }

    fn validate(&self) -> Result<(), AudioError> {
        let bad = |why: String| Err(AudioError::Config { what: "fbank", why });
        if self.sample_rate == 0 {
            return bad("sample_rate is 0".into());
        }
        if self.frame_length < 2 || self.frame_shift == 0 || self.frame_shift > self.frame_length {
            return bad(format!(
                "frame_length {} / frame_shift {} (need 2 <= length, 1 <= shift <= length)",
                self.frame_length, self.frame_shift
            ));
        }
        if self.n_mels < 3 {
            return bad(format!("n_mels {} (need >= 3)", self.n_mels));
        }
        let nyquist = 0.5 * self.sample_rate as f64;
        let high = self.effective_high_freq();
        if !(self.low_freq >= 0.0 && self.low_freq < high && high <= nyquist) {
            return bad(format!(
                "low_freq {} / high_freq {} (effective {high}) outside 0 <= low < high <= Nyquist {nyquist}",
                self.low_freq, self.high_freq
            ));
        }
        Ok(())
    }

    fn effective_high_freq(&self) -> f64 {
        let nyquist = 0.5 * self.sample_rate as f64;
        if self.high_freq <= 0.0 {
            nyquist + self.high_freq
        } else {
            self.high_freq
        }
    }
}

/// The HTK/Kaldi mel scale, `1127 ln(1 + f/700)`.
pub fn mel_scale(hz: f64) -> f64 {
    1127.0 * (1.0 + hz / 700.0).ln()
}

/// The symmetric Hann ("hanning") window of Kaldi, `0.5 - 0.5 cos(2πn/(N-1))`.
pub fn hanning_window(n: usize) -> Vec<f32> {
    let denom = (n - 1) as f64;
    (0..n)
        .map(|i| (0.5 - 0.5 * (2.0 * std::f64::consts::PI * i as f64 / denom).cos()) as f32)
        .collect()
}

/// The mel filter matrix, `n_mels` rows of `n_fft/2 + 1` weights (the Nyquist column is zero), in f64.
pub fn mel_banks(cfg: &FbankConfig) -> Vec<Vec<f64>> {
    let n_fft = cfg.n_fft();
    let num_fft_bins = n_fft / 2;
    let bin_width = cfg.sample_rate as f64 / n_fft as f64;
    let mel_low = mel_scale(cfg.low_freq);
    let mel_high = mel_scale(cfg.effective_high_freq());
    let delta = (mel_high - mel_low) / (cfg.n_mels as f64 + 1.0);
    let bin_mels: Vec<f64> = (0..num_fft_bins)
        .map(|k| mel_scale(bin_width * k as f64))
        .collect();
    (0..cfg.n_mels)
        .map(|m| {
            let left = mel_low + m as f64 * delta;
            let centre = mel_low + (m as f64 + 1.0) * delta;
            let right = mel_low + (m as f64 + 2.0) * delta;
            let mut row = vec![0.0; num_fft_bins + 1];
            for (w, &mel) in row.iter_mut().zip(&bin_mels) {
                let up = (mel - left) / (centre - left);
                let down = (right - mel) / (right - centre);
                *w = up.min(down).max(0.0);
            }
            row
        })
        .collect()
}

/// The mean of `x` in f64, with independent partial sums so the compiler can vectorise it.
fn mean_f64(x: &[f32]) -> f64 {
    let mut acc = [0.0f64; 8];
    let chunks = x.chunks_exact(8);
    let tail: f64 = chunks.remainder().iter().map(|&v| v as f64).sum();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += v as f64;
        }
    }
    (acc.iter().sum::<f64>() + tail) / x.len() as f64
}

/// One mel filter as its non-zero span of FFT bins.
#[derive(Debug, Clone)]
struct MelFilter {
    first_bin: usize,
    weights: Vec<f32>,
}

/// The streaming filterbank.
pub struct Fbank {
    cfg: FbankConfig,
    window: Vec<f32>,
    filters: Vec<MelFilter>,
    fft: Arc<dyn RealToComplex<f32>>,
    /// Samples not yet consumed by a frame; never longer than `frame_length`.
    pending: Vec<f32>,
    frame: Vec<f32>,
    spectrum: Vec<Complex<f32>>,
    scratch: Vec<Complex<f32>>,
    power: Vec<f32>,
    out: Vec<f32>,
    frames_emitted: u64,
}

impl std::fmt::Debug for Fbank {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Fbank")
            .field("cfg", &self.cfg)
            .field("pending", &self.pending.len())
            .field("frames_emitted", &self.frames_emitted)
            .finish_non_exhaustive()
    }
}

impl Fbank {
    /// Plans the FFT and builds the window and filters; all buffers are allocated here.
    pub fn new(cfg: FbankConfig) -> Result<Self, AudioError> {
        cfg.validate()?;
        let n_fft = cfg.n_fft();
        let fft = RealFftPlanner::<f32>::new().plan_fft_forward(n_fft);
        let filters = mel_banks(&cfg)
            .into_iter()
            .map(|row| {
                let first = row.iter().position(|&w| w > 0.0).unwrap_or(0);
                let last = row.iter().rposition(|&w| w > 0.0).unwrap_or(0);
                MelFilter {
                    first_bin: first,
                    weights: row[first..=last.max(first)]
                        .iter()
                        .map(|&w| w as f32)
                        .collect(),
                }
            })
            .collect();
        Ok(Self {
            window: hanning_window(cfg.frame_length),
            filters,
            pending: Vec::with_capacity(cfg.frame_length),
            frame: fft.make_input_vec(),
            spectrum: fft.make_output_vec(),
            scratch: fft.make_scratch_vec(),
            power: vec![0.0; n_fft / 2 + 1],
            out: vec![0.0; cfg.n_mels],
            fft,
            cfg,
            frames_emitted: 0,
        })
    }

    /// The configuration this filterbank was built from.
    pub fn config(&self) -> &FbankConfig {
        &self.cfg
    }

    /// Frames emitted since construction or the last [`Fbank::reset`].
    pub fn frames_emitted(&self) -> u64 {
        self.frames_emitted
    }

    /// Samples held back for the next frame.
    pub fn pending_samples(&self) -> usize {
        self.pending.len()
    }

    /// Forgets buffered samples, as after a gap in the input.
    pub fn reset(&mut self) {
        self.pending.clear();
        self.frames_emitted = 0;
    }

    /// Feeds samples; calls `emit` with each completed frame (`n_mels` log energies), in order.
    pub fn push(&mut self, mut samples: &[f32], mut emit: impl FnMut(&[f32])) {
        let len = self.cfg.frame_length;
        while !samples.is_empty() {
            let take = (len - self.pending.len()).min(samples.len());
            self.pending.extend_from_slice(&samples[..take]);
            samples = &samples[take..];
            if self.pending.len() == len {
                self.compute_frame();
                emit(&self.out);
                self.frames_emitted += 1;
                self.pending.drain(..self.cfg.frame_shift);
            }
        }
    }

    /// Computes all frames of a whole signal (a convenience over [`Fbank::push`]).
    pub fn compute(&mut self, samples: &[f32]) -> Vec<f32> {
        let mut all = Vec::with_capacity(self.cfg.frames_for(samples.len()) * self.cfg.n_mels);
        self.push(samples, |f| all.extend_from_slice(f));
        all
    }

    fn compute_frame(&mut self) {
        let len = self.cfg.frame_length;
        let frame = &mut self.frame[..];
        let p = &self.pending[..];
        let mean = if self.cfg.remove_dc_offset {
            mean_f64(p) as f32
        } else {
            0.0
        };
        // DC removal, pre-emphasis and window in one forward pass:
        // y[i] = w[i] · ((p[i] - m) - k (p[i-1] - m)), with p[-1] := p[0] (Kaldi's convention).
        let k = self.cfg.preemphasis;
        let w = &self.window[..];
        frame[0] = w[0] * ((p[0] - mean) - k * (p[0] - mean));
        for (((y, &wi), &xi), &xp) in frame[1..len]
            .iter_mut()
            .zip(&w[1..])
            .zip(&p[1..])
            .zip(&p[..len - 1])
        {
            *y = wi * ((xi - mean) - k * (xp - mean));
        }
        frame[len..].iter_mut().for_each(|x| *x = 0.0);
        // Lengths are fixed at construction, so the only error (a length mismatch) cannot occur.
        let _ = self
            .fft
            .process_with_scratch(frame, &mut self.spectrum, &mut self.scratch);
        for (p, c) in self.power.iter_mut().zip(&self.spectrum) {
            *p = c.re * c.re + c.im * c.im;
        }
        for (o, f) in self.out.iter_mut().zip(&self.filters) {
            let bins = &self.power[f.first_bin..f.first_bin + f.weights.len()];
            let e: f32 = bins.iter().zip(&f.weights).map(|(p, w)| p * w).sum();
            *o = e.max(LOG_FLOOR).ln();
        }
    }
}
