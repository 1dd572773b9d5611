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
    /// Non-finite (NaN, ±Inf) input samples. Each is replaced by 0 before the resampler (so
    /// the chain's state stays finite) and every frame within reach of it is marked bad in
    /// the window ([`crate::window::SnapshotMeta::bad_frames`]).
    pub nonfinite_samples: u64,
    /// Frames written marked bad (non-finite or disowned input).
    pub bad_frames: u64,
    /// Times the source disowned what it had pushed ([`crate::ring::RingProducer::disown_pushed`]).
    pub disowned: u64,
    /// Episodes of silence longer than [`LevelWatch::silence_after_s`].
    pub silence_episodes: u64,
    /// Episodes of clipping longer than [`LevelWatch::clip_after_s`].
    pub clip_episodes: u64,
    /// The input is silent now (an episode is running).
    pub silent_now: bool,
    /// The input clips now (an episode is running).
    pub clipping_now: bool,
}

impl std::fmt::Display for WorkerStats {
    /// `frames=… gaps=… dropped_samples=… nonfinite_samples=… bad_frames=… disowned=…
    /// silence_episodes=… clip_episodes=… silent_now=… clipping_now=…`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "frames={} gaps={} dropped_samples={} nonfinite_samples={} bad_frames={} \
             disowned={} silence_episodes={} clip_episodes={} silent_now={} clipping_now={}",
            self.frames,
            self.gaps,
            self.dropped_samples,
            self.nonfinite_samples,
            self.bad_frames,
            self.disowned,
            self.silence_episodes,
            self.clip_episodes,
            self.silent_now,
            self.clipping_now
        )
    }
}

/// What counts as a microphone delivering silence or clipping, on the input samples in blocks
/// of the worker's chunk (10 ms): a block is *silent* when its peak `|x|` is at most
/// `silence_level`, *clipped* when its peak reaches `clip_level`. An episode starts when the
/// blocks have been silent (clipped) without a break for `silence_after_s` (`clip_after_s`)
/// and is counted once ([`WorkerStats::silence_episodes`], [`WorkerStats::clip_episodes`]).
/// A duration of 0 turns that check off.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LevelWatch {
    /// Peak at or below which a block is silent (full scale 1.0).
    pub silence_level: f32,
    /// Seconds of silent blocks that make an episode (0 = off).
    pub silence_after_s: f64,
    /// Peak at or above which a block is clipped.
    pub clip_level: f32,
    /// Seconds of clipped blocks that make an episode (0 = off).
    pub clip_after_s: f64,
}

impl LevelWatch {
    /// Both checks off.
    pub const OFF: LevelWatch = LevelWatch {
        silence_level: 0.0,
        silence_after_s: 0.0,
        clip_level: 1.0,
        clip_after_s: 0.0,
    };
}

/// One block of input samples as [`FrontendWorker::poll_with`] took it from the ring.
#[derive(Debug, Clone, Copy)]
pub struct InputBlock<'a> {
    /// The samples, in capture order; a non-finite sample is already replaced by 0 (and counted
    /// in [`WorkerStats::nonfinite_samples`]), as the front end sees it.
    pub samples: &'a [f32],
    /// Absolute ring index of `samples[0]`.
    pub index: u64,
    /// Capture time of `samples[0]`: the source's timestamp of its newest push, moved to this
    /// sample at the ring's nominal rate ([`crate::ring::RingConsumer::timestamp_of`]).
    pub timestamp: Timestamp,
    /// Samples were lost between the previous block and this one (the ring overran, or the
    /// source reported lost input); `index` and `timestamp` jump over them.
    pub after_gap: bool,
}

/// Input samples (absolute ring indices, inclusive) whose frames are bad.
#[derive(Debug, Clone, Copy)]
struct Poison {
    lo: u64,
    hi: u64,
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
    /// An overrun was seen and no input block has been handed to `on_input` since.
    input_gap: bool,
    seen_disowned: u64,
    poison: Option<Poison>,
    /// Input samples around a bad one whose frames are bad too: the resampler's reach.
    margin: u64,
    /// Input samples of one fbank frame (rounded up).
    frame_in: u64,
    watch: LevelWatch,
    silent_run: u64,
    clip_run: u64,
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
        let in_rate = u64::from(frontend.input_rate());
        let cfg = frontend.fbank_config();
        let frame_in = (cfg.frame_length as u64 * in_rate).div_ceil(u64::from(FBANK_SAMPLE_RATE));
        // The resampler's filter reaches `delay` each way; one block of slack on top.
        let margin =
            (frontend.resampler_delay_secs() * in_rate as f64).ceil() as u64 + (in_rate / 50) + 2;
        Self {
            ring,
            frontend,
            window,
            chunk: vec![0.0; chunk_len.max(1)],
            base_index,
            seen_overrun_events: 0,
            input_gap: false,
            seen_disowned: 0,
            poison: None,
            margin,
            frame_in,
            watch: LevelWatch::OFF,
            silent_run: 0,
            clip_run: 0,
            stats: WorkerStats::default(),
        }
    }

    /// Watches the input level for silence and clipping ([`LevelWatch`]; off by default).
    pub fn set_level_watch(&mut self, watch: LevelWatch) {
        self.watch = watch;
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

    fn add_poison(&mut self, lo: u64, hi: u64) {
        // Regions closer than 2 s merge (conservative: the clean samples between are bad too);
        // a region older than that has long been emitted.
        let far = 2 * u64::from(self.frontend.input_rate());
        self.poison = Some(match self.poison {
            Some(p) if lo <= p.hi.saturating_add(far) => Poison {
                lo: p.lo.min(lo),
                hi: p.hi.max(hi),
            },
            _ => Poison { lo, hi },
        });
    }

    /// Watches the level of one block of input samples (all finite).
    fn watch_level(&mut self, block: &[f32]) {
        let w = self.watch;
        let rate = f64::from(self.frontend.input_rate());
        let peak = block.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        let n = block.len() as u64;
        if w.silence_after_s > 0.0 {
            if peak <= w.silence_level {
                self.silent_run += n;
                if !self.stats.silent_now && self.silent_run as f64 >= w.silence_after_s * rate {
                    self.stats.silent_now = true;
                    self.stats.silence_episodes += 1;
                }
            } else {
                self.silent_run = 0;
                self.stats.silent_now = false;
            }
        }
        if w.clip_after_s > 0.0 {
            if peak >= w.clip_level {
                self.clip_run += n;
                if !self.stats.clipping_now && self.clip_run as f64 >= w.clip_after_s * rate {
                    self.stats.clipping_now = true;
                    self.stats.clip_episodes += 1;
                }
            } else {
                self.clip_run = 0;
                self.stats.clipping_now = false;
            }
        }
    }

    /// As [`FrontendWorker::poll`], and also hands each frame (its index since the last restart,
    /// its first sample's time, its values) to `on_frame` after it went into the window.
    pub fn poll_each(&mut self, on_frame: impl FnMut(u64, Timestamp, &[f32])) -> u64 {
        self.poll_with(|_| {}, on_frame)
    }

    /// As [`FrontendWorker::poll_each`], and also hands every block of input samples taken from
    /// the ring to `on_input` before the front end processes it ([`InputBlock`]: the source's
    /// samples in order, each exactly once, with their capture time), e.g. to republish what the
    /// microphone delivered. Allocation-free itself; what `on_input` does is the caller's.
    pub fn poll_with(
        &mut self,
        mut on_input: impl FnMut(&InputBlock<'_>),
        mut on_frame: impl FnMut(u64, Timestamp, &[f32]),
    ) -> u64 {
        let before = self.stats.frames;
        loop {
            let over = self.ring.overruns();
            if over.events != self.seen_overrun_events {
                // Samples are missing: the chain's state no longer matches the signal.
                self.input_gap = true;
                self.seen_overrun_events = over.events;
                self.stats.gaps += 1;
                self.stats.dropped_samples = over.samples;
                self.frontend.reset();
                self.base_index = self.ring.read_index();
            }
            let disowned = self.ring.disowned_before();
            if disowned > self.seen_disowned {
                // What the source pushed before this is suspect: the frames already computed
                // from it and those still to come.
                self.seen_disowned = disowned;
                self.stats.disowned += 1;
                self.window.mark_all_bad();
                self.add_poison(0, disowned - 1);
            }
            let (n, first) = self.ring.pop(&mut self.chunk);
            if n == 0 {
                break;
            }
            let mut bad_lo = None;
            let mut bad_hi = 0;
            for (i, x) in self.chunk[..n].iter_mut().enumerate() {
                if !x.is_finite() {
                    *x = 0.0;
                    self.stats.nonfinite_samples += 1;
                    bad_lo.get_or_insert(first + i as u64);
                    bad_hi = first + i as u64;
                }
            }
            if let Some(lo) = bad_lo {
                self.add_poison(lo, bad_hi);
            }
            on_input(&InputBlock {
                samples: &self.chunk[..n],
                index: first,
                timestamp: self.ring.timestamp_of(first),
                after_gap: std::mem::take(&mut self.input_gap),
            });
            if self.watch.silence_after_s > 0.0 || self.watch.clip_after_s > 0.0 {
                let chunk = std::mem::take(&mut self.chunk);
                self.watch_level(&chunk[..n]);
                self.chunk = chunk;
            }
            let Self {
                ring,
                frontend,
                window,
                chunk,
                base_index,
                stats,
                poison,
                margin,
                frame_in,
                ..
            } = self;
            let in_rate = frontend.input_rate() as u64;
            let shift = frontend.fbank_config().frame_shift as u64;
            let base = *base_index;
            let (poison, margin, frame_in) = (*poison, *margin, *frame_in);
            frontend.push(&chunk[..n], |index, frame| {
                let first_out = index * shift;
                let first_in = base + first_out * in_rate / FBANK_SAMPLE_RATE as u64;
                let ts = ring.timestamp_of(first_in);
                let bad = poison.is_some_and(|p| {
                    first_in.saturating_sub(margin) <= p.hi && first_in + frame_in + margin >= p.lo
                });
                window.push_marked(frame, ts, bad);
                stats.frames += 1;
                if bad {
                    stats.bad_frames += 1;
                }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ring::sample_ring;
    use crate::window::spectrogram_window;

    #[test]
    fn poll_with_hands_over_every_input_sample_once_with_its_time_and_gaps() {
        let rate = 44_100;
        let (mut tx, rx) = sample_ring(4096, rate);
        let (w, _r) = spectrogram_window(4, crate::N_MELS, 4);
        let fe = Frontend::new(rate, FbankConfig::default(), None, "test").unwrap();
        let mut worker = FrontendWorker::new(rx, fe, w, 441);
        let signal: Vec<f32> = (0..3000).map(|i| i as f32 * 1e-4).collect();
        let t0 = Timestamp(7_000_000_000);
        tx.push(&signal[..1000], t0);
        tx.push(&signal[1000..], t0.add_nanos(1000 * 1_000_000_000 / 44_100));
        let mut got = Vec::new();
        let mut blocks = Vec::new();
        worker.poll_with(
            |b| {
                got.extend_from_slice(b.samples);
                blocks.push((b.index, b.timestamp, b.after_gap, b.samples.len()));
            },
            |_, _, _| {},
        );
        assert_eq!(got, signal);
        assert!(blocks.iter().all(|b| b.3 <= 441 && !b.2), "{blocks:?}");
        assert_eq!(blocks[0].0, 0);
        assert_eq!(blocks[1].0, 441);
        // Sample 441's time at the nominal rate from the newest anchor (sample 1000).
        assert_eq!(blocks[1].1, tx_time(t0, 441, rate));

        // An overrun (more than the ring holds): the next block says so; the one after does not.
        tx.push(&[0.25; 5000], t0.add_nanos(1_000_000_000));
        blocks.clear();
        worker.poll_with(
            |b| blocks.push((b.index, b.timestamp, b.after_gap, 0)),
            |_, _, _| {},
        );
        assert!(blocks[0].2, "{blocks:?}");
        assert!(blocks[1..].iter().all(|b| !b.2), "{blocks:?}");
        // A NaN reaches on_input as 0 (AudioChunk and every consumer want finite samples).
        tx.push(&[f32::NAN, 0.5], t0.add_nanos(2_000_000_000));
        let mut last = Vec::new();
        worker.poll_with(|b| last.extend_from_slice(b.samples), |_, _, _| {});
        assert_eq!(last, [0.0, 0.5]);
    }

    fn tx_time(t0: Timestamp, index: u64, rate: u32) -> Timestamp {
        // The anchor of the second push: sample 1000 at t0 + 1000 / rate.
        let a = t0.add_nanos(1000 * 1_000_000_000 / u64::from(rate));
        let back = (1000 - index) as i128 * 1_000_000_000 / i128::from(rate);
        Timestamp((a.0 as i128 - back) as u64)
    }
}
