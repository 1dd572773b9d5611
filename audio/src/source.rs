//! Audio sources behind one interface. Every source delivers mono `f32` samples of one channel at
//! its native rate into a [`RingProducer`], stamped on the monotonic clock, and reports what happens
//! to it (start, errors, reopen, end of stream) as [`SourceEvent`]s.
//!
//! * [`crate::device::DeviceSource`]: a cpal (ALSA) capture device.
//! * [`WavSource`]: a WAV file, paced at real time or as fast as the consumer reads, looped or not.
//! * [`SyntheticSource`]: generated signals for tests (tones, chirps, seeded noise, silence).
//!
//! Every source, here or in another crate (awmd's IPC source), starts the same way through
//! [`spawn_delivery`]: the ring's rate checked, a named delivery thread with the stop flag of its
//! [`SourceHandle`], and the thread's [`Ready`] report (device or node opened) awaited.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{RecvTimeoutError, SyncSender, sync_channel};
use std::thread::JoinHandle;
use std::time::Duration;

use awm_core::{MonotonicClock, Timestamp};

use crate::AudioError;
use crate::ring::RingProducer;
use crate::wav::read_wav;

/// Something that happened to a source, for the supervisor and the logs.
#[derive(Debug, Clone, PartialEq)]
pub enum SourceEvent {
    /// Delivery started.
    Started {
        /// The source.
        source: String,
    },
    /// The stream failed (e.g. the device was unplugged).
    StreamError {
        /// The source.
        source: String,
        /// What the backend said.
        message: String,
    },
    /// The source will try to reopen after `delay`.
    Reopening {
        /// The source.
        source: String,
        /// Attempt number, from 1.
        attempt: u32,
        /// Back-off before this attempt.
        delay: Duration,
    },
    /// A finite source delivered its last sample.
    EndOfStream {
        /// The source.
        source: String,
        /// Samples delivered.
        samples: u64,
    },
}

/// Where a source sends its events; a full channel drops the event rather than block the source.
#[derive(Debug, Clone)]
pub struct EventSink(Option<SyncSender<SourceEvent>>);

impl EventSink {
    /// Events go to `tx`.
    pub fn new(tx: SyncSender<SourceEvent>) -> Self {
        Self(Some(tx))
    }

    /// Events are discarded.
    pub fn none() -> Self {
        Self(None)
    }

    /// Sends without blocking.
    pub fn send(&self, ev: SourceEvent) {
        if let Some(tx) = &self.0 {
            let _ = tx.try_send(ev);
        }
    }
}

/// What a source delivers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SourceInfo {
    /// A human-readable name (device name, file path, signal).
    pub name: String,
    /// Samples per second of what goes into the ring.
    pub sample_rate: u32,
    /// Channels the underlying stream has.
    pub channels: u16,
    /// The channel taken from it.
    pub channel: u16,
    /// Sample format of the underlying stream (`i16`, `i24`, `i32`, `f32`, ...).
    pub format: String,
}

/// A running source; dropping it (or [`SourceHandle::stop`]) stops delivery.
#[derive(Debug)]
pub struct SourceHandle {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl SourceHandle {
    /// A handle over a delivery thread that watches `stop`.
    pub fn new(stop: Arc<AtomicBool>, thread: JoinHandle<()>) -> Self {
        Self {
            stop,
            thread: Some(thread),
        }
    }

    /// Whether delivery has ended on its own (end of a finite source).
    pub fn is_finished(&self) -> bool {
        self.thread.as_ref().is_none_or(JoinHandle::is_finished)
    }

    /// Stops delivery and waits for the thread.
    pub fn stop(mut self) {
        self.shutdown();
    }

    /// Stops delivery and waits up to `timeout` for the thread; `false` if it did not end in
    /// time (e.g. blocked opening a device that does not answer), in which case it is left
    /// running detached (it ends with the process).
    pub fn stop_within(mut self, timeout: Duration) -> bool {
        self.stop.store(true, Ordering::Release);
        let Some(t) = self.thread.take() else {
            return true;
        };
        let until = std::time::Instant::now() + timeout;
        while !t.is_finished() {
            if std::time::Instant::now() >= until {
                return false;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let _ = t.join();
        true
    }

    /// Waits until a finite source has delivered everything.
    pub fn join(mut self) {
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for SourceHandle {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// The one interface of all audio sources.
pub trait AudioSource: Send {
    /// What this source delivers.
    fn info(&self) -> &SourceInfo;

    /// Starts delivering into `ring`. The ring's sample rate must equal `info().sample_rate`.
    fn start(
        self: Box<Self>,
        ring: RingProducer,
        events: EventSink,
    ) -> Result<SourceHandle, AudioError>;
}

/// How a file or synthetic source is paced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Pacing {
    /// One block per block duration of wall time, on absolute deadlines, like a microphone.
    /// Samples are stamped with their ideal capture time.
    RealTime,
    /// As fast as the consumer reads: waits for ring space, never overruns. Samples are stamped as
    /// if captured in real time from the start.
    AsFastAsPossible,
}

/// Pacing block: 10 ms (one fbank hop) of samples per push.
const BLOCK_SECS_DIV: u32 = 100;

/// A generator of mono samples; returns how many it wrote (0 = end of signal).
trait Generator: Send + 'static {
    fn fill(&mut self, out: &mut [f32]) -> usize;
    fn rewind(&mut self) -> bool;
}

/// Refuses a ring whose rate differs from what the source delivers.
fn check_ring(ring: &RingProducer, info: &SourceInfo) -> Result<(), AudioError> {
    if ring.sample_rate() != info.sample_rate {
        return Err(AudioError::Config {
            what: "audio source",
            why: format!(
                "{} delivers {} Hz but the ring was made for {} Hz",
                info.name,
                info.sample_rate,
                ring.sample_rate()
            ),
        });
    }
    Ok(())
}

/// The delivery thread's report of how its start-up went (device or node opened, or not), which
/// [`spawn_delivery`] waits for. Dropping it unsent fails the start.
#[derive(Debug)]
pub struct Ready(SyncSender<Result<(), AudioError>>);

impl Ready {
    /// Reports `result`: [`spawn_delivery`] returns the handle on `Ok`, the error otherwise (the
    /// thread should then end).
    pub fn report(self, result: Result<(), AudioError>) {
        // The channel holds one report and this is the only one: the send never blocks.
        let _ = self.0.send(result);
    }

    /// Reports success and sends [`SourceEvent::Started`] for `source` to `events`.
    pub fn started(self, events: &EventSink, source: &str) {
        self.report(Ok(()));
        events.send(SourceEvent::Started {
            source: source.to_owned(),
        });
    }
}

/// How every source starts: checks that `ring` runs at `info`'s rate, spawns the delivery
/// thread `thread` running `body` (with the ring, the stop flag the returned [`SourceHandle`]
/// sets, and the [`Ready`] report), and waits for that report (at most `open_within`, if given).
/// The handle is returned once the thread reported success; on a failed report, a thread that
/// ended without one, or the time running out, the thread is stopped and joined and the error
/// returned. `error` makes the errors of the start itself (spawning, no report) from their text.
pub fn spawn_delivery(
    info: &SourceInfo,
    ring: RingProducer,
    thread: &str,
    open_within: Option<Duration>,
    error: impl FnOnce(String) -> AudioError,
    body: impl FnOnce(RingProducer, Arc<AtomicBool>, Ready) + Send + 'static,
) -> Result<SourceHandle, AudioError> {
    check_ring(&ring, info)?;
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = sync_channel(1);
    let ready = Ready(ready_tx);
    let thread_stop = stop.clone();
    let spawned = std::thread::Builder::new()
        .name(thread.into())
        .spawn(move || body(ring, thread_stop, ready));
    let handle = match spawned {
        Ok(t) => SourceHandle::new(stop, t),
        Err(e) => return Err(error(format!("cannot spawn the {thread} thread: {e}"))),
    };
    let report = match open_within {
        Some(limit) => ready_rx.recv_timeout(limit),
        None => ready_rx.recv().map_err(|_| RecvTimeoutError::Disconnected),
    };
    // An error drops `handle`, which stops and joins the thread.
    match report {
        Ok(Ok(())) => Ok(handle),
        Ok(Err(e)) => Err(e),
        Err(RecvTimeoutError::Disconnected) => Err(error(format!(
            "the {thread} thread ended before it started delivering"
        ))),
        Err(RecvTimeoutError::Timeout) => Err(error(format!(
            "the {thread} thread did not start within {:?}",
            open_within.unwrap_or_default()
        ))),
    }
}

/// The file and synthetic sources: a generator delivered at a pace.
#[derive(Debug, Clone)]
struct Paced<G> {
    info: SourceInfo,
    generator: G,
    pacing: Pacing,
    looped: bool,
}

impl<G: Generator> Paced<G> {
    fn start(self, ring: RingProducer, events: EventSink) -> Result<SourceHandle, AudioError> {
        let Paced {
            info,
            mut generator,
            pacing,
            looped,
        } = self;
        let rate = info.sample_rate as u64;
        let block = (info.sample_rate / BLOCK_SECS_DIV).max(1) as usize;
        let name = info.name.clone();
        let config = |why| AudioError::Config {
            what: "audio source",
            why,
        };
        spawn_delivery(
            &info,
            ring,
            "awm-audio-src",
            None,
            config,
            move |mut ring, stop, ready| {
                ready.started(&events, &name);
                let mut buf = vec![0.0f32; block];
                let start = MonotonicClock::now();
                let mut delivered: u64 = 0;
                while !stop.load(Ordering::Acquire) {
                    let mut n = generator.fill(&mut buf);
                    if n == 0 && looped && generator.rewind() {
                        n = generator.fill(&mut buf);
                    }
                    if n == 0 {
                        events.send(SourceEvent::EndOfStream {
                            source: name.clone(),
                            samples: delivered,
                        });
                        return;
                    }
                    let stamp = start.add_nanos(delivered * 1_000_000_000 / rate);
                    match pacing {
                        Pacing::RealTime => {
                            // Deliver a block once its last sample would have been captured.
                            let due =
                                start.add_nanos((delivered + n as u64) * 1_000_000_000 / rate);
                            sleep_until(due, &stop);
                            ring.push(&buf[..n], stamp);
                        }
                        Pacing::AsFastAsPossible => {
                            while ring.free() < n {
                                if stop.load(Ordering::Acquire) {
                                    return;
                                }
                                std::thread::sleep(Duration::from_micros(200));
                            }
                            ring.push(&buf[..n], stamp);
                        }
                    }
                    delivered += n as u64;
                }
            },
        )
    }
}

/// `AudioSource` for a newtype over [`Paced`].
macro_rules! paced_source {
    ($($source:ident),*) => {$(
        impl AudioSource for $source {
            fn info(&self) -> &SourceInfo {
                &self.0.info
            }

            fn start(
                self: Box<Self>,
                ring: RingProducer,
                events: EventSink,
            ) -> Result<SourceHandle, AudioError> {
                self.0.start(ring, events)
            }
        }
    )*};
}

paced_source!(WavSource, SyntheticSource);

fn sleep_until(due: Timestamp, stop: &AtomicBool) {
    loop {
        let now = MonotonicClock::now();
        if now >= due || stop.load(Ordering::Acquire) {
            return;
        }
        // Short sleeps keep stop responsive; absolute `due` keeps the pace free of drift.
        std::thread::sleep(Duration::from_nanos(due.since(now).min(20_000_000)));
    }
}

#[derive(Debug)]
struct BufferGen {
    samples: Arc<[f32]>,
    pos: usize,
}

impl Generator for BufferGen {
    fn fill(&mut self, out: &mut [f32]) -> usize {
        let n = out.len().min(self.samples.len() - self.pos);
        out[..n].copy_from_slice(&self.samples[self.pos..self.pos + n]);
        self.pos += n;
        n
    }
    fn rewind(&mut self) -> bool {
        self.pos = 0;
        !self.samples.is_empty()
    }
}

/// A WAV file as a source.
#[derive(Debug)]
pub struct WavSource(Paced<BufferGen>);

impl WavSource {
    /// Opens and decodes `path` (channel `channel`); errors name the file.
    pub fn open(
        path: impl Into<PathBuf>,
        channel: u16,
        pacing: Pacing,
        looped: bool,
    ) -> Result<Self, AudioError> {
        let path = path.into();
        let wav = read_wav(&path, channel)?;
        Ok(Self(Paced {
            info: SourceInfo {
                name: path.display().to_string(),
                sample_rate: wav.sample_rate,
                channels: wav.channels,
                channel,
                format: wav.format,
            },
            generator: BufferGen {
                samples: wav.samples.into(),
                pos: 0,
            },
            pacing,
            looped,
        }))
    }

    /// Samples in one pass of the file.
    pub fn len(&self) -> usize {
        self.0.generator.samples.len()
    }

    /// Whether the file holds no samples (never true: empty files are refused at open).
    pub fn is_empty(&self) -> bool {
        self.0.generator.samples.is_empty()
    }
}

/// A generated test signal.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Signal {
    /// `amplitude · sin(2π f t)`.
    Sine {
        /// Hz.
        freq: f64,
        /// Peak amplitude.
        amplitude: f32,
    },
    /// A linear chirp from `f0` to `f1` over `seconds`, repeating.
    Chirp {
        /// Start frequency, Hz.
        f0: f64,
        /// End frequency, Hz.
        f1: f64,
        /// Sweep duration, s.
        seconds: f64,
        /// Peak amplitude.
        amplitude: f32,
    },
    /// Uniform white noise from a seeded generator.
    Noise {
        /// Seed.
        seed: u64,
        /// Peak amplitude.
        amplitude: f32,
    },
    /// Digital silence.
    Silence,
    /// The sample index itself, scaled: sample `i` is `(i mod 2^20) / 2^20`. Makes every sample's
    /// position checkable downstream.
    Ramp,
}

impl Signal {
    /// Sample `i` of the signal at `rate` Hz (noise needs `state`).
    fn sample(&self, i: u64, rate: f64, state: &mut u64) -> f32 {
        let t = i as f64 / rate;
        match *self {
            Signal::Sine { freq, amplitude } => {
                amplitude * (2.0 * std::f64::consts::PI * freq * t).sin() as f32
            }
            Signal::Chirp {
                f0,
                f1,
                seconds,
                amplitude,
            } => {
                let tt = t % seconds;
                let phase = f0 * tt + 0.5 * (f1 - f0) / seconds * tt * tt;
                amplitude * (2.0 * std::f64::consts::PI * phase).sin() as f32
            }
            Signal::Noise { amplitude, .. } => {
                // xorshift64*: deterministic and allocation-free.
                *state ^= *state >> 12;
                *state ^= *state << 25;
                *state ^= *state >> 27;
                let r = state.wrapping_mul(0x2545_F491_4F6C_DD1D);
                amplitude * ((r >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0)
            }
            Signal::Silence => 0.0,
            Signal::Ramp => (i % (1 << 20)) as f32 / (1 << 20) as f32,
        }
    }

    /// `n` samples at `rate` Hz from the start of the signal.
    pub fn render(&self, rate: u32, n: usize) -> Vec<f32> {
        let mut state = self.seed_state();
        (0..n as u64)
            .map(|i| self.sample(i, rate as f64, &mut state))
            .collect()
    }

    fn seed_state(&self) -> u64 {
        match self {
            Signal::Noise { seed, .. } => seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1,
            _ => 1,
        }
    }
}

#[derive(Debug, Clone)]
struct SignalGen {
    signal: Signal,
    rate: f64,
    index: u64,
    end: Option<u64>,
    state: u64,
}

impl Generator for SignalGen {
    fn fill(&mut self, out: &mut [f32]) -> usize {
        let left = self.end.map_or(u64::MAX, |e| e - self.index);
        let n = (out.len() as u64).min(left) as usize;
        for o in &mut out[..n] {
            *o = self.signal.sample(self.index, self.rate, &mut self.state);
            self.index += 1;
        }
        n
    }
    fn rewind(&mut self) -> bool {
        self.index = 0;
        self.state = self.signal.seed_state();
        true
    }
}

/// A synthetic source: a [`Signal`] at a chosen rate, for a duration or forever.
#[derive(Debug, Clone)]
pub struct SyntheticSource(Paced<SignalGen>);

impl SyntheticSource {
    /// `samples = None` runs forever; `looped` restarts a finite signal at its end.
    pub fn new(
        signal: Signal,
        sample_rate: u32,
        samples: Option<u64>,
        pacing: Pacing,
        looped: bool,
    ) -> Self {
        Self(Paced {
            info: SourceInfo {
                name: format!("synthetic {signal:?}"),
                sample_rate,
                channels: 1,
                channel: 0,
                format: "f32".into(),
            },
            generator: SignalGen {
                state: signal.seed_state(),
                signal,
                rate: sample_rate as f64,
                index: 0,
                end: samples,
            },
            pacing,
            looped,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ring::sample_ring;

    fn info(rate: u32) -> SourceInfo {
        SourceInfo {
            name: "test source".into(),
            sample_rate: rate,
            channels: 1,
            channel: 0,
            format: "f32".into(),
        }
    }

    fn config(why: String) -> AudioError {
        AudioError::Config {
            what: "audio source",
            why,
        }
    }

    #[test]
    fn a_ring_of_another_rate_is_refused_before_any_thread_starts() {
        let (tx, _rx) = sample_ring(1024, 48_000);
        let spawned = Arc::new(AtomicBool::new(false));
        let s2 = spawned.clone();
        let err = spawn_delivery(&info(44_100), tx, "t-rate", None, config, move |_, _, r| {
            s2.store(true, Ordering::Release);
            r.report(Ok(()));
        })
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("test source delivers 44100 Hz but the ring was made for 48000 Hz"),
            "{err}"
        );
        assert!(!spawned.load(Ordering::Acquire));
    }

    #[test]
    fn start_waits_for_the_report_and_the_handle_stops_the_thread() {
        let (tx, mut rx) = sample_ring(1024, 8_000);
        let (ev_tx, ev_rx) = std::sync::mpsc::sync_channel(4);
        let events = EventSink::new(ev_tx);
        let handle = spawn_delivery(
            &info(8_000),
            tx,
            "t-ok",
            None,
            config,
            move |mut ring, stop, r| {
                ring.push(&[0.5; 10], Timestamp(1));
                r.started(&events, "test source");
                while !stop.load(Ordering::Acquire) {
                    std::thread::sleep(Duration::from_millis(1));
                }
            },
        )
        .unwrap();
        // The report came after the push: the samples are there when start returns.
        let mut out = [0.0; 16];
        assert_eq!(rx.pop(&mut out).0, 10);
        assert_eq!(
            ev_rx.recv_timeout(Duration::from_secs(5)),
            Ok(SourceEvent::Started {
                source: "test source".into()
            })
        );
        assert!(!handle.is_finished());
        assert!(handle.stop_within(Duration::from_secs(5)));
    }

    #[test]
    fn a_failed_report_is_the_start_error() {
        let (tx, _rx) = sample_ring(1024, 8_000);
        let err = spawn_delivery(&info(8_000), tx, "t-err", None, config, |_, _, r| {
            r.report(Err(AudioError::Device {
                name: "hw:9".into(),
                why: "no such card".into(),
            }));
        })
        .unwrap_err();
        assert_eq!(err.to_string(), "audio device \"hw:9\": no such card");
    }

    #[test]
    fn a_thread_that_ends_without_a_report_fails_the_start() {
        let (tx, _rx) = sample_ring(1024, 8_000);
        let err = spawn_delivery(&info(8_000), tx, "t-gone", None, config, |_, _, r| drop(r))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("the t-gone thread ended before it started delivering"),
            "{err}"
        );
    }

    #[test]
    fn a_report_that_does_not_come_in_time_fails_the_start_and_stops_the_thread() {
        let (tx, _rx) = sample_ring(1024, 8_000);
        let stopped = Arc::new(AtomicBool::new(false));
        let s2 = stopped.clone();
        let err = spawn_delivery(
            &info(8_000),
            tx,
            "t-slow",
            Some(Duration::from_millis(20)),
            config,
            move |_, stop, r| {
                while !stop.load(Ordering::Acquire) {
                    std::thread::sleep(Duration::from_millis(1));
                }
                s2.store(true, Ordering::Release);
                drop(r);
            },
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("the t-slow thread did not start within 20ms"),
            "{err}"
        );
        // The error was returned after the thread was told to stop and joined.
        assert!(stopped.load(Ordering::Acquire));
    }
}
