//! Resampling of capture rates to the filterbank's 44.1 kHz, on rubato's synchronous FFT resampler.
//!
//! The input is cut into fixed blocks of 20 ms: 48, 96 and 192 kHz then all give 882 output samples
//! per block, an even FFT size, so the filter's delay (half a block) is a whole number of samples
//! and can be trimmed exactly (10 ms blocks give a 220.5-sample delay and a half-sample skew); rubato's `Fft` resampler is allocation-free in
//! `process_into_buffer`, and all buffers are allocated in [`StreamResampler::new`]. The resampler's
//! start-up delay is trimmed, so output sample `k` corresponds to input time `k / 44100` s exactly
//! as for an ideal converter; [`StreamResampler::delay_secs`] says how far output lags input in a
//! live stream.

use audioadapter_buffers::direct::InterleavedSlice;
use rubato::{Fft, FixedSync, Resampler};

use crate::AudioError;

/// Input rates with a tested path to 44.1 kHz. 44.1 kHz itself passes through untouched.
pub const SUPPORTED_RATES: [u32; 4] = [44_100, 48_000, 96_000, 192_000];

/// Length of one resampler block in milliseconds (see the module documentation).
pub const DEFAULT_BLOCK_MS: u32 = 20;

/// Sub-chunks per block given to rubato: fewer means a longer filter (sharper, more delay).
const SUB_CHUNKS: usize = 1;

/// Checks that `rate` is one awm can bring to 44.1 kHz; `what` names the file or device.
pub fn check_rate(rate: u32, what: &str) -> Result<(), AudioError> {
    if SUPPORTED_RATES.contains(&rate) {
        Ok(())
    } else {
        Err(AudioError::UnsupportedRate {
            what: what.to_string(),
            rate,
            supported: SUPPORTED_RATES
                .iter()
                .map(|r| format!("{r}"))
                .collect::<Vec<_>>()
                .join(", "),
        })
    }
}

/// A streaming mono resampler from `from` Hz to `to` Hz with the start-up delay trimmed.
pub struct StreamResampler {
    from: u32,
    to: u32,
    inner: Option<Fft<f32>>,
    block_in: Vec<f32>,
    filled: usize,
    block_out: Vec<f32>,
    /// Output samples still to drop from the start (the filter's delay).
    to_skip: usize,
    delay_out: usize,
    consumed_in: u64,
    produced_out: u64,
}

impl std::fmt::Debug for StreamResampler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StreamResampler")
            .field("from", &self.from)
            .field("to", &self.to)
            .field("block_in", &self.block_in.len())
            .field("delay_out", &self.delay_out)
            .finish_non_exhaustive()
    }
}

impl StreamResampler {
    /// A resampler with [`DEFAULT_BLOCK_MS`] blocks. `from == to` gives a pass-through.
    pub fn new(from: u32, to: u32) -> Result<Self, AudioError> {
        Self::with_block_ms(from, to, DEFAULT_BLOCK_MS)
    }

    /// A resampler whose input blocks last `block_ms` milliseconds.
    pub fn with_block_ms(from: u32, to: u32, block_ms: u32) -> Result<Self, AudioError> {
        let err = |why: String| AudioError::Resampler { from, to, why };
        if from == 0 || to == 0 || block_ms == 0 {
            return Err(err("rates and block length must be > 0".into()));
        }
        if from == to {
            return Ok(Self {
                from,
                to,
                inner: None,
                block_in: Vec::new(),
                filled: 0,
                block_out: Vec::new(),
                to_skip: 0,
                delay_out: 0,
                consumed_in: 0,
                produced_out: 0,
            });
        }
        let chunk = (from as u64 * block_ms as u64 / 1000) as usize;
        let fft = Fft::<f32>::new_custom(
            from as usize,
            to as usize,
            chunk,
            SUB_CHUNKS,
            1,
            rubato::WindowFunction::BlackmanHarris2,
            FixedSync::Both,
        )
        .map_err(|e| err(e.to_string()))?;
        let delay = fft.output_delay();
        Ok(Self {
            from,
            to,
            block_in: vec![0.0; fft.input_frames_max()],
            filled: 0,
            block_out: vec![0.0; fft.output_frames_max()],
            to_skip: delay,
            delay_out: delay,
            inner: Some(fft),
            consumed_in: 0,
            produced_out: 0,
        })
    }

    /// Input rate in Hz.
    pub fn input_rate(&self) -> u32 {
        self.from
    }

    /// Output rate in Hz.
    pub fn output_rate(&self) -> u32 {
        self.to
    }

    /// How long the newest output sample lags the newest input sample in a live stream, at most:
    /// the filter delay plus one block of buffering.
    pub fn delay_secs(&self) -> f64 {
        self.delay_out as f64 / self.to as f64 + self.block_in.len() as f64 / self.from as f64
    }

    /// Input samples per resampler block (0 for a pass-through).
    pub fn block_len(&self) -> usize {
        self.block_in.len()
    }

    /// Output samples produced so far (after delay trimming).
    pub fn produced(&self) -> u64 {
        self.produced_out
    }

    /// Clears all state, as after a gap in the input.
    pub fn reset(&mut self) {
        if let Some(r) = self.inner.as_mut() {
            r.reset();
        }
        self.filled = 0;
        self.to_skip = self.delay_out;
        self.consumed_in = 0;
        self.produced_out = 0;
    }

    /// Feeds input samples; calls `emit` with each run of output samples. No allocation.
    pub fn push(&mut self, mut input: &[f32], mut emit: impl FnMut(&[f32])) {
        self.consumed_in += input.len() as u64;
        let Some(r) = self.inner.as_mut() else {
            self.produced_out += input.len() as u64;
            emit(input);
            return;
        };
        while !input.is_empty() {
            let need = self.block_in.len() - self.filled;
            let take = need.min(input.len());
            self.block_in[self.filled..self.filled + take].copy_from_slice(&input[..take]);
            self.filled += take;
            input = &input[take..];
            if self.filled == self.block_in.len() {
                self.filled = 0;
                let produced = run_block(r, &self.block_in, &mut self.block_out);
                let skip = self.to_skip.min(produced);
                self.to_skip -= skip;
                if produced > skip {
                    self.produced_out += (produced - skip) as u64;
                    emit(&self.block_out[skip..produced]);
                }
            }
        }
    }

    /// Ends a finite input: pushes silence until every input sample has its output, and emits
    /// exactly `floor(inputs * to / from)` samples in total. For files; a live stream never flushes.
    pub fn flush(&mut self, mut emit: impl FnMut(&[f32])) {
        if self.inner.is_none() {
            return;
        }
        let total = (self.consumed_in * self.to as u64 / self.from as u64).max(self.produced_out);
        let zeros = [0.0f32; 256];
        let consumed_before = self.consumed_in;
        while self.produced_out < total {
            let remaining = total - self.produced_out;
            let produced_before = self.produced_out;
            self.push(&zeros, |out| {
                let n = (out.len() as u64).min(remaining) as usize;
                emit(&out[..n]);
            });
            // `push` counted all produced samples; cap at the total so the count stays true.
            self.produced_out = self.produced_out.min(produced_before + remaining);
        }
        self.consumed_in = consumed_before;
    }
}

fn run_block(r: &mut Fft<f32>, block_in: &[f32], block_out: &mut [f32]) -> usize {
    let frames_in = block_in.len();
    let frames_out = block_out.len();
    let (Ok(inp), Ok(mut out)) = (
        InterleavedSlice::new(block_in, 1, frames_in),
        InterleavedSlice::new_mut(block_out, 1, frames_out),
    ) else {
        return 0;
    };
    // Buffer sizes are the resampler's own maxima, so processing cannot fail on sizes.
    r.process_into_buffer(&inp, &mut out, None)
        .map(|(_, n)| n)
        .unwrap_or(0)
}
