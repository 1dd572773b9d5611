//! The front end as one chain, shared by the daemon and by `awm fbank` so that training features
//! and live features come from the same code: resample to 44.1 kHz → Kaldi fbank → (optional)
//! normalisation. [`FrontendWorker`] runs the chain between a [`crate::ring`] and a
//! [`crate::window`], stamping each frame with the monotonic time of its first sample.

use awm_core::Timestamp;

use crate::AudioError;
use crate::fbank::{FBANK_SAMPLE_RATE, Fbank, FbankConfig};
use crate::normalise::Normaliser;
use crate::resample::{StreamResampler, check_rate};
use crate::ring::RingConsumer;
use crate::window::WindowWriter;

/// Resampler + filterbank + normaliser.
#[derive(Debug)]
pub struct Frontend {
    resampler: StreamResampler,
    fbank: Fbank,
    norm: Option<Normaliser>,
    frame: Vec<f32>,
}

impl Frontend {
    /// A chain for input at `input_rate` Hz (one of [`crate::resample::SUPPORTED_RATES`]).
    /// `source` names the input for error messages.
    pub fn new(
        input_rate: u32,
        cfg: FbankConfig,
        norm: Option<Normaliser>,
        source: &str,
    ) -> Result<Self, AudioError> {
        check_rate(input_rate, source)?;
        if cfg.sample_rate != FBANK_SAMPLE_RATE {
            return Err(AudioError::Config {
                what: "fbank",
                why: format!(
                    "sample_rate {} Hz; the front end resamples to {FBANK_SAMPLE_RATE} Hz",
                    cfg.sample_rate
                ),
            });
        }
        let n = cfg.n_mels;
        Ok(Self {
            resampler: StreamResampler::new(input_rate, FBANK_SAMPLE_RATE)?,
            fbank: Fbank::new(cfg)?,
            norm,
            frame: vec![0.0; n],
        })
    }

    /// The filterbank configuration.
    pub fn fbank_config(&self) -> &FbankConfig {
        self.fbank.config()
    }

    /// The input rate.
    pub fn input_rate(&self) -> u32 {
        self.resampler.input_rate()
    }

    /// How far the chain's output lags its input in a live stream (resampler delay + buffering).
    pub fn resampler_delay_secs(&self) -> f64 {
        self.resampler.delay_secs()
    }

    /// Frames emitted since start or the last reset.
    pub fn frames_emitted(&self) -> u64 {
        self.fbank.frames_emitted()
    }

    /// Starts afresh, as after a gap in the input.
    pub fn reset(&mut self) {
        self.resampler.reset();
        self.fbank.reset();
    }

    /// Feeds input samples; calls `emit(frame_index, frame)` per finished frame. No allocation.
    pub fn push(&mut self, input: &[f32], mut emit: impl FnMut(u64, &[f32])) {
        let Self {
            resampler,
            fbank,
            norm,
            frame,
        } = self;
        resampler.push(input, |out| {
            push_fbank(fbank, norm.as_ref(), frame, out, &mut emit);
        });
    }

    /// Ends a finite input (a file): flushes the resampler's tail.
    pub fn finish(&mut self, mut emit: impl FnMut(u64, &[f32])) {
        let Self {
            resampler,
            fbank,
            norm,
            frame,
        } = self;
        resampler.flush(|out| push_fbank(fbank, norm.as_ref(), frame, out, &mut emit));
    }

    /// Runs the whole chain over a finite signal; returns `[frames × n_mels]`, row-major.
    pub fn process_all(&mut self, samples: &[f32]) -> Vec<f32> {
        let mut all = Vec::new();
        self.push(samples, |_, f| all.extend_from_slice(f));
        self.finish(|_, f| all.extend_from_slice(f));
        all
    }
}

fn push_fbank(
    fbank: &mut Fbank,
    norm: Option<&Normaliser>,
    frame: &mut [f32],
    samples: &[f32],
    emit: &mut impl FnMut(u64, &[f32]),
) {
    let mut index = fbank.frames_emitted();
    fbank.push(samples, |f| {
        frame.copy_from_slice(f);
        if let Some(n) = norm {
            n.apply(frame);
        }
        emit(index, frame);
        index += 1;
    });
}

/// Counters of a [`FrontendWorker`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WorkerStats {
    /// Frames written to the window.
    pub frames: u64,
    /// Gaps (ring overruns) after which the chain was restarted.
    pub gaps: u64,
    /// Samples the ring dropped in total.
    pub dropped_samples: u64,
}

/// Moves samples from the ring through the chain into the spectrogram window.
#[derive(Debug)]
pub struct FrontendWorker {
    ring: RingConsumer,
    frontend: Frontend,
    window: WindowWriter,
    chunk: Vec<f32>,
    /// Ring index of the first sample since the last (re)start of the chain.
    base_index: u64,
    seen_overrun_events: u64,
    stats: WorkerStats,
}

impl FrontendWorker {
    /// Pops at most `chunk_len` samples per step (10 ms of input is a good value).
    pub fn new(
        ring: RingConsumer,
        frontend: Frontend,
        window: WindowWriter,
        chunk_len: usize,
    ) -> Self {
        let base_index = ring.read_index();
        Self {
            ring,
            frontend,
            window,
            chunk: vec![0.0; chunk_len.max(1)],
            base_index,
            seen_overrun_events: 0,
            stats: WorkerStats::default(),
        }
    }

    /// The counters so far.
    pub fn stats(&self) -> WorkerStats {
        self.stats
    }

    /// Processes everything available now; returns the number of frames written. No allocation,
    /// no lock, no syscall.
    pub fn poll(&mut self) -> u64 {
        self.poll_each(|_, _, _| {})
    }

    /// As [`FrontendWorker::poll`], and also hands each frame (its index since the last restart,
    /// its first sample's time, its values) to `on_frame` after it went into the window.
    pub fn poll_each(&mut self, mut on_frame: impl FnMut(u64, Timestamp, &[f32])) -> u64 {
        let before = self.stats.frames;
        loop {
            let over = self.ring.overruns();
            if over.events != self.seen_overrun_events {
                // Samples are missing: the chain's state no longer matches the signal.
                self.seen_overrun_events = over.events;
                self.stats.gaps += 1;
                self.stats.dropped_samples = over.samples;
                self.frontend.reset();
                self.base_index = self.ring.read_index();
            }
            let (n, _) = self.ring.pop(&mut self.chunk);
            if n == 0 {
                break;
            }
            let Self {
                ring,
                frontend,
                window,
                chunk,
                base_index,
                stats,
                ..
            } = self;
            let in_rate = frontend.input_rate() as u64;
            let shift = frontend.fbank_config().frame_shift as u64;
            let base = *base_index;
            frontend.push(&chunk[..n], |index, frame| {
                let first_out = index * shift;
                let first_in = base + first_out * in_rate / FBANK_SAMPLE_RATE as u64;
                let ts = ring.timestamp_of(first_in);
                window.push(frame, ts);
                stats.frames += 1;
                on_frame(index, ts, frame);
            });
        }
        self.stats.frames - before
    }
}

/// The time of a frame's first sample given the time of the stream's first sample (for offline use).
pub fn frame_start(stream_start: Timestamp, frame_index: u64, frame_shift: usize) -> Timestamp {
    stream_start
        .add_nanos(frame_index * frame_shift as u64 * 1_000_000_000 / FBANK_SAMPLE_RATE as u64)
}
