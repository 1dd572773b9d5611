//! cpal (ALSA) capture devices.
//!
//! [`DeviceSource`] opens an ALSA capture device by name (`"mic"`, `"hw:1,0"`, `"default"`, any PCM
//! an asoundrc defines), checks the requested rate, channel count and sample format against what
//! the device says it supports, and on [`AudioSource::start`] runs a supervisor thread that owns
//! the `cpal::Stream`:
//!
//! * The **data callback** (cpal's capture thread) converts the interleaved device buffer with
//!   [`channel_samples`] straight into [`RingProducer::push_iter`]. It allocates nothing, takes no
//!   lock and makes no syscall other than reading the monotonic clock (vDSO): the ring producer is
//!   moved into the callback (no `Arc<Mutex<_>>` around it), and the conversion is an iterator over
//!   the device buffer.
//! * The **error callback** (not real-time) records the error and unparks the supervisor.
//! * The **supervisor** emits [`SourceEvent::StreamError`], drops the stream (which hands the ring
//!   producer back, see `ProducerLease`) and reopens with exponential back-off, emitting
//!   [`SourceEvent::Reopening`] before and [`SourceEvent::Started`] after each successful open. It
//!   polls the [`SourceHandle`]'s stop flag with `park_timeout`, so stopping is prompt.
//!
//! # Timestamps
//!
//! The first sample of each buffer is stamped `MonotonicClock::now() - lag`, with `now` read on
//! entry to the callback and `lag` the age of that sample. cpal's ALSA backend reports
//! `capture = callback - delay` where `delay` is `snd_pcm_delay()` (frames digitised but not yet
//! read, i.e. the age of the oldest frame in this buffer). Its absolute `StreamInstant`s cannot be
//! mapped onto our monotonic clock reliably: their origin is the `htstamp` at `prepare()` inside
//! cpal (not observable), the clock may be `CLOCK_MONOTONIC_RAW` (which drifts against
//! `CLOCK_MONOTONIC`), and plugins without hardware timestamps fall back to an `Instant` taken at
//! stream creation. The *difference* `callback - capture` however is origin-free, so we use it as
//! `lag`, clamped to `[buffer duration, 4 × buffer duration]` (a buffer cannot be younger than its
//! own length; cpal runs two periods of buffering, so more than four is treated as a bogus
//! report). Plugins such as `null`/`file` report no delay at all, so there this is
//! `now - buffer duration`.
//!
//! # ALSA `file` plugin with a FIFO `infile`
//!
//! Works (it is what `audio/tests/alsa_fifo.rs` tests with), with caveats that come from the plugin:
//! every PCM open, probing in [`DeviceSource::open`] and [`list_input_devices`] included, opens the
//! FIFO (and blocks until it has a writer); the plugin reads one period per `read()` and fills a
//! short read with stale data, so the feeder must write whole periods and `buffer_frames` must be
//! set to that period; a reader blocked in `read()` only returns when data comes, so stopping the
//! source waits for the feeder's next write.
//!
//! # Policy
//!
//! * The first open happens in [`AudioSource::start`] (on the supervisor thread) and its failure is
//!   returned from `start`: a wrong configuration fails fast. Later failures are retried forever
//!   with back-off `reopen_backoff_ms`, doubling up to `reopen_backoff_max_ms`; the back-off starts
//!   over once a stream has run for [`STABLE_AFTER`].
//! * Capture overruns (xruns) are recovered by cpal itself; they are reported as a
//!   [`SourceEvent::StreamError`] (with a count) but do not reopen the device. Any other stream
//!   error reopens it.
//! * Every reopen reports a gap to the ring ([`RingProducer::report_lost`] of 0 samples): the
//!   front end restarts its chain, as the new stream does not continue the old one's signal.
//! * Counters for whoever watches the source: [`DeviceSource::stats`] ([`DeviceStats`]).
//!
//! # Runaway streams
//!
//! A device that delivers faster than its clock (a broken driver; the ALSA `file` plugin once
//! its FIFO has no writer left: every read returns at once with stale data) is not a
//! microphone. The data callback checks each buffer against the nominal rate (`Pace`: a credit
//! of `max(4 buffers, 100 ms)` of frames refilled at the sample rate, plus a one-off 2 s
//! allowance in the stream's first second for a backlog); the first buffer beyond it trips the
//! stream: it and every later buffer are refused and counted (`runaway_frames`), what was
//! pushed before is disowned ([`RingProducer::disown_pushed`]: the front end marks those frames
//! bad), and the supervisor drops the stream and reopens it with back-off as after any stream
//! error. Opening a FIFO-fed `file` PCM blocks until the FIFO has a writer again, so with the
//! FIFO the reopen completes when the writer comes back.

use std::fmt;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::{self, Thread};
use std::time::{Duration, Instant};

use awm_core::{MonotonicClock, Timestamp};
use cpal::traits::{DeviceTrait, HostTrait, StreamTrait};

use crate::AudioError;
use crate::convert::{IntoF32, channel_samples};
use crate::resample::check_rate;
use crate::ring::RingProducer;
use crate::source::{
    AudioSource, EventSink, Ready, SourceEvent, SourceHandle, SourceInfo, spawn_delivery,
};

/// How often the supervisor looks at the stop flag while it waits.
const POLL: Duration = Duration::from_millis(20);

/// cpal's ALSA poll timeout: bounds how long dropping a stream waits when the device delivers
/// nothing (a blocking read inside an ALSA plugin is not covered by this).
const ALSA_POLL_TIMEOUT: Duration = Duration::from_millis(200);

/// A stream that ran this long resets the reopen back-off.
pub const STABLE_AFTER: Duration = Duration::from_secs(2);

/// The largest `lag` (in buffer durations) believed from cpal's capture timestamp.
const MAX_LAG_BUFFERS: u64 = 4;

fn default_backoff_ms() -> u64 {
    100
}

fn default_backoff_max_ms() -> u64 {
    5_000
}

/// Sample format to open a device with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceFormat {
    /// Signed 16-bit.
    I16,
    /// Signed 24-bit in a 32-bit container (ALSA `S24_LE`).
    I24,
    /// Signed 32-bit.
    I32,
    /// 32-bit IEEE float.
    F32,
}

impl DeviceFormat {
    /// All formats, in the order they are tried in messages.
    pub const ALL: [DeviceFormat; 4] = [Self::I16, Self::I24, Self::I32, Self::F32];

    /// The name used in configuration files and [`SourceInfo::format`].
    pub fn as_str(self) -> &'static str {
        match self {
            Self::I16 => "i16",
            Self::I24 => "i24",
            Self::I32 => "i32",
            Self::F32 => "f32",
        }
    }

    /// The cpal sample format.
    pub fn to_cpal(self) -> cpal::SampleFormat {
        match self {
            Self::I16 => cpal::SampleFormat::I16,
            Self::I24 => cpal::SampleFormat::I24,
            Self::I32 => cpal::SampleFormat::I32,
            Self::F32 => cpal::SampleFormat::F32,
        }
    }

    /// The format for a cpal sample format, if awm can capture it.
    pub fn from_cpal(f: cpal::SampleFormat) -> Option<Self> {
        Self::ALL.into_iter().find(|d| d.to_cpal() == f)
    }
}

impl fmt::Display for DeviceFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A capture device as configured.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceConfig {
    /// ALSA PCM name: `"mic"` (an asoundrc PCM), `"hw:1,0"`, `"plughw:CARD=Mic,DEV=0"`, `"default"`.
    pub name: String,
    /// Sample rate to open the device at; must be one of [`crate::resample::SUPPORTED_RATES`].
    pub sample_rate: u32,
    /// Channels to open the device with.
    pub channels: u16,
    /// The channel (0-based) delivered into the ring.
    #[serde(default)]
    pub channel: u16,
    /// Sample format to open the device with.
    pub format: DeviceFormat,
    /// Period (callback buffer) size in frames; `None` lets the driver choose.
    #[serde(default)]
    pub buffer_frames: Option<u32>,
    /// First reopen back-off after a stream failure, ms; doubles per failed attempt.
    #[serde(default = "default_backoff_ms")]
    pub reopen_backoff_ms: u64,
    /// Largest reopen back-off, ms.
    #[serde(default = "default_backoff_max_ms")]
    pub reopen_backoff_max_ms: u64,
}

impl DeviceConfig {
    /// A configuration with the default channel (0), driver-chosen buffer and back-off
    /// (100 ms doubling to 5 s).
    pub fn new(
        name: impl Into<String>,
        sample_rate: u32,
        channels: u16,
        format: DeviceFormat,
    ) -> Self {
        Self {
            name: name.into(),
            sample_rate,
            channels,
            channel: 0,
            format,
            buffer_frames: None,
            reopen_backoff_ms: default_backoff_ms(),
            reopen_backoff_max_ms: default_backoff_max_ms(),
        }
    }

    /// Checks the values that need no device: channel in range, a rate awm can resample, sane
    /// buffer and back-off.
    pub fn validate(&self) -> Result<(), AudioError> {
        let bad = |why: String| AudioError::Config {
            what: "audio device",
            why,
        };
        if self.name.trim().is_empty() {
            return Err(bad("the device name is empty".into()));
        }
        if self.channels == 0 {
            return Err(bad(format!("{:?}: channels must be at least 1", self.name)));
        }
        if self.channel >= self.channels {
            return Err(bad(format!(
                "{:?}: channel {} asked for, but the device is opened with {} channel(s) \
                 (channel is 0-based, so it must be < channels)",
                self.name, self.channel, self.channels
            )));
        }
        check_rate(self.sample_rate, &format!("audio device {:?}", self.name))?;
        if self.buffer_frames == Some(0) {
            return Err(bad(format!(
                "{:?}: buffer_frames must be at least 1",
                self.name
            )));
        }
        if self.reopen_backoff_ms == 0 {
            return Err(bad(format!(
                "{:?}: reopen_backoff_ms must be at least 1",
                self.name
            )));
        }
        if self.reopen_backoff_max_ms < self.reopen_backoff_ms {
            return Err(bad(format!(
                "{:?}: reopen_backoff_max_ms ({}) is below reopen_backoff_ms ({})",
                self.name, self.reopen_backoff_max_ms, self.reopen_backoff_ms
            )));
        }
        Ok(())
    }

    fn stream_config(&self) -> cpal::StreamConfig {
        cpal::StreamConfig {
            channels: self.channels,
            sample_rate: self.sample_rate,
            buffer_size: self
                .buffer_frames
                .map_or(cpal::BufferSize::Default, cpal::BufferSize::Fixed),
        }
    }
}

/// Exponential back-off: `initial`, `2·initial`, ... capped at `max`.
#[derive(Debug, Clone)]
pub struct Backoff {
    initial: Duration,
    max: Duration,
    next: Duration,
    attempt: u32,
}

impl Backoff {
    /// Starts at `initial`, never exceeds `max`.
    pub fn new(initial: Duration, max: Duration) -> Self {
        let max = max.max(initial);
        Self {
            initial,
            max,
            next: initial,
            attempt: 0,
        }
    }

    /// The next attempt number (from 1) and its delay.
    pub fn next_delay(&mut self) -> (u32, Duration) {
        self.attempt = self.attempt.saturating_add(1);
        let d = self.next;
        self.next = self.next.saturating_mul(2).min(self.max);
        (self.attempt, d)
    }

    /// Back to the first attempt.
    pub fn reset(&mut self) {
        self.next = self.initial;
        self.attempt = 0;
    }
}

awm_core::counters! {
    /// Counters of a [`DeviceSource`], shared with whoever watches it (all atomics; the data
    /// callback only adds to them).
    pub struct DeviceStats {
        /// Frames pushed into the ring (all streams).
        pub frames: u64,
        /// Streams opened (the first one and every reopen).
        pub opens: u64,
        /// Capture overruns (xruns) the backend recovered from.
        pub xruns: u64,
        /// Fatal stream errors (each one drops the stream and reopens it with back-off), runaway
        /// streams included.
        pub stream_errors: u64,
        /// Frames refused because the device delivered them faster than its clock allows (see
        /// [`DeviceSource`], "Runaway streams").
        pub runaway_frames: u64,
        /// A stream is open and delivering now.
        pub streaming: bool,
    }
    /// A snapshot of [`DeviceStats`].
    pub struct DeviceCounts;
}

/// The data callback's check that a stream delivers no faster than its clock: a credit of
/// frames that grows with the time between callbacks (at the nominal rate) up to a cap of
/// `max(4 buffers, 100 ms)` (refilled 5 % above the nominal rate, for clock drift); a callback
/// whose frames exceed the credit trips it, and a tripped
/// pace refuses every later callback (the stream is reopened). In the first second after the
/// first callback a one-off allowance of 2 s of frames absorbs a backlog (what a FIFO or a
/// driver buffered before the stream started). Arithmetic only: no allocation, no syscall.
#[derive(Debug, Clone)]
pub(crate) struct Pace {
    rate: u64,
    first_ns: Option<u64>,
    last_ns: u64,
    credit: f64,
    start_credit: f64,
    tripped: bool,
}

impl Pace {
    pub(crate) fn new(rate: u32) -> Self {
        let rate = u64::from(rate.max(1));
        Self {
            rate,
            first_ns: None,
            last_ns: 0,
            credit: 0.0,
            start_credit: 2.0 * rate as f64,
            tripped: false,
        }
    }

    /// Whether `frames` handed over at `now_ns` are within the clock's pace.
    pub(crate) fn admit(&mut self, now_ns: u64, frames: usize) -> bool {
        if self.tripped {
            return false;
        }
        let n = frames as f64;
        let cap = (4.0 * n).max(self.rate as f64 / 10.0);
        let first = match self.first_ns {
            Some(f) => {
                // Refilled 5 % faster than nominal: a device clock a little fast against
                // CLOCK_MONOTONIC (ppm) never drains it.
                let dt = now_ns.saturating_sub(self.last_ns) as f64 * 1e-9;
                self.credit = (self.credit + dt * self.rate as f64 * 1.05).min(cap);
                f
            }
            None => {
                self.first_ns = Some(now_ns);
                self.credit = cap;
                now_ns
            }
        };
        self.last_ns = now_ns;
        if n <= self.credit {
            self.credit -= n;
            return true;
        }
        let short = n - self.credit;
        if now_ns.saturating_sub(first) <= 1_000_000_000 && short <= self.start_credit {
            self.start_credit -= short;
            self.credit = 0.0;
            return true;
        }
        self.tripped = true;
        false
    }
}

/// One supported input configuration range of a device.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InputConfigRange {
    /// Channels.
    pub channels: u16,
    /// Lowest sample rate, Hz.
    pub min_rate: u32,
    /// Highest sample rate, Hz.
    pub max_rate: u32,
    /// Sample format as cpal names it (`i16`, `i24`, `i32`, `f32`, `u8`, ...).
    pub format: String,
}

impl InputConfigRange {
    /// The format as one awm can open, if it is one.
    pub fn device_format(&self) -> Option<DeviceFormat> {
        DeviceFormat::ALL
            .into_iter()
            .find(|f| f.as_str() == self.format)
    }

    /// Whether `rate` lies in the range.
    pub fn contains_rate(&self, rate: u32) -> bool {
        (self.min_rate..=self.max_rate).contains(&rate)
    }

    fn from_cpal(r: &cpal::SupportedStreamConfigRange) -> Self {
        Self {
            channels: r.channels(),
            min_rate: r.min_sample_rate(),
            max_rate: r.max_sample_rate(),
            format: r.sample_format().to_string(),
        }
    }
}

/// A capture device and what it supports, for `awm devices`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InputDeviceInfo {
    /// The ALSA PCM name to put in [`DeviceConfig::name`].
    pub name: String,
    /// ALSA's description (first line), or the name.
    pub description: String,
    /// Supported input configurations (empty when `error` is set).
    pub configs: Vec<InputConfigRange>,
    /// Why the device could not be probed (busy, unplugged, playback only, ...).
    pub error: Option<String>,
}

impl fmt::Display for InputDeviceInfo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.name)?;
        if self.description != self.name {
            write!(f, " ({})", self.description)?;
        }
        writeln!(f)?;
        if let Some(e) = &self.error {
            writeln!(f, "    cannot probe: {e}")?;
        } else if self.configs.is_empty() {
            writeln!(f, "    no input configurations")?;
        } else {
            for line in summarize_configs(&self.configs) {
                writeln!(f, "    {line}")?;
            }
        }
        Ok(())
    }
}

/// One line per (format, rate range), channel counts collapsed into ranges:
/// `i16, 1-64 ch, 4000-4294967295 Hz`.
pub fn summarize_configs(configs: &[InputConfigRange]) -> Vec<String> {
    let mut groups: Vec<(&str, u32, u32, Vec<u16>)> = Vec::new();
    for c in configs {
        match groups
            .iter_mut()
            .find(|g| g.0 == c.format && g.1 == c.min_rate && g.2 == c.max_rate)
        {
            Some(g) => g.3.push(c.channels),
            None => groups.push((&c.format, c.min_rate, c.max_rate, vec![c.channels])),
        }
    }
    groups
        .into_iter()
        .map(|(format, lo, hi, mut chans)| {
            chans.sort_unstable();
            chans.dedup();
            let mut parts: Vec<String> = Vec::new();
            let mut i = 0;
            while i < chans.len() {
                let mut j = i;
                while j + 1 < chans.len() && chans[j + 1] == chans[j] + 1 {
                    j += 1;
                }
                parts.push(if i == j {
                    chans[i].to_string()
                } else {
                    format!("{}-{}", chans[i], chans[j])
                });
                i = j + 1;
            }
            let rates = if lo == hi {
                format!("{lo} Hz")
            } else {
                format!("{lo}-{hi} Hz")
            };
            format!("{format}, {} ch, {rates}", parts.join(","))
        })
        .collect()
}

/// Every ALSA capture device with its supported input configurations. Probing opens each device
/// briefly; a device that cannot be probed is listed with its `error`. No devices is `Ok(vec![])`.
pub fn list_input_devices() -> Result<Vec<InputDeviceInfo>, AudioError> {
    let host = alsa_host("ALSA")?;
    let devices = input_devices(&host).map_err(|e| AudioError::Device {
        name: "ALSA".into(),
        why: format!("cannot enumerate capture devices: {}", describe(&e)),
    })?;
    Ok(devices
        .into_iter()
        .map(|d| {
            let name = pcm_id(&d);
            let description = d
                .description()
                .map(|x| x.name().to_string())
                .unwrap_or_else(|_| name.clone());
            match d.supported_input_configs() {
                Ok(it) => InputDeviceInfo {
                    name,
                    description,
                    configs: it.map(|r| InputConfigRange::from_cpal(&r)).collect(),
                    error: None,
                },
                Err(e) => InputDeviceInfo {
                    name,
                    description,
                    configs: Vec::new(),
                    error: Some(describe(&e)),
                },
            }
        })
        .collect())
}

fn alsa_host(name: &str) -> Result<cpal::Host, AudioError> {
    cpal::host_from_id(cpal::HostId::Alsa).map_err(|e| AudioError::Device {
        name: name.into(),
        why: format!("ALSA is not available: {}", describe(&e)),
    })
}

fn input_devices(host: &cpal::Host) -> Result<Vec<cpal::Device>, cpal::Error> {
    Ok(host
        .devices()?
        .filter(DeviceTrait::supports_input)
        .collect())
}

fn pcm_id(d: &cpal::Device) -> String {
    d.id()
        .map(|id| id.id().to_string())
        .unwrap_or_else(|_| d.to_string())
}

/// `hw:1,0` → `hw:CARD=1,DEV=0`, `hw:CARD=PCH` → `hw:CARD=PCH,DEV=0` (how cpal names devices).
fn canonical_pcm_id(id: &str) -> String {
    if let Some((prefix, rest)) = id.split_once(':') {
        let (card, dev) = match rest.split_once(',') {
            Some((c, d)) => (c.trim(), d.trim()),
            None => (rest.trim(), "0"),
        };
        let card = card.strip_prefix("CARD=").unwrap_or(card);
        let dev = dev.strip_prefix("DEV=").unwrap_or(dev);
        if !card.is_empty() && !card.contains('=') && dev.parse::<u32>().is_ok() {
            return format!("{prefix}:CARD={card},DEV={dev}");
        }
    }
    id.to_string()
}

fn find_input_device(host: &cpal::Host, name: &str) -> Result<cpal::Device, AudioError> {
    let all: Vec<cpal::Device> = host
        .devices()
        .map_err(|e| AudioError::Device {
            name: name.into(),
            why: format!("cannot enumerate ALSA devices: {}", describe(&e)),
        })?
        .collect();
    let want = canonical_pcm_id(name);
    let found = all
        .iter()
        .find(|d| pcm_id(d) == name)
        .or_else(|| all.iter().find(|d| canonical_pcm_id(&pcm_id(d)) == want));
    if let Some(d) = found {
        if !d.supports_input() {
            return Err(AudioError::Device {
                name: name.into(),
                why: "is a playback-only device".into(),
            });
        }
        return Ok(d.clone());
    }
    if name == "default"
        && let Some(d) = host.default_input_device()
    {
        return Ok(d);
    }
    let inputs: Vec<String> = all
        .iter()
        .filter(|d| d.supports_input())
        .map(pcm_id)
        .collect();
    let list = if inputs.is_empty() {
        "none".to_string()
    } else {
        inputs.join(", ")
    };
    Err(AudioError::Device {
        name: name.into(),
        why: format!("no such ALSA capture device; capture devices here: {list}"),
    })
}

/// A cpal error in words: its kind's meaning plus the backend's message.
fn describe(e: &cpal::Error) -> String {
    let what = match e.kind() {
        cpal::ErrorKind::DeviceBusy => {
            "the device is busy (another program or stream has it open)".to_string()
        }
        cpal::ErrorKind::PermissionDenied => {
            "permission denied (is the user in the `audio` group?)".to_string()
        }
        cpal::ErrorKind::DeviceNotAvailable => {
            "the device is not available (unplugged or not present)".to_string()
        }
        cpal::ErrorKind::UnsupportedConfig => {
            "the device does not support this configuration".to_string()
        }
        cpal::ErrorKind::UnsupportedOperation => {
            "the device cannot do this (e.g. it cannot capture)".to_string()
        }
        cpal::ErrorKind::Xrun => "capture overrun (xrun)".to_string(),
        kind => kind.to_string(),
    };
    match e.message() {
        Some(m) if !m.is_empty() => format!("{what}: {m}"),
        _ => what,
    }
}

impl IntoF32 for cpal::I24 {
    fn into_f32(self) -> f32 {
        // Sign-extend from bit 23: the container's top byte is not guaranteed to be.
        crate::convert::I24((self.inner() << 8) >> 8).into_f32()
    }
}

/// A cpal (ALSA) capture device as an [`AudioSource`].
#[derive(Debug)]
pub struct DeviceSource {
    info: SourceInfo,
    cfg: DeviceConfig,
    device: cpal::Device,
    stats: Arc<DeviceStats>,
}

impl DeviceSource {
    /// Finds the device `cfg.name` among the ALSA capture devices and checks that it supports
    /// `cfg`'s rate, channels and format. A missing device's error lists the devices that exist;
    /// an unsupported configuration's error lists what the device supports.
    ///
    /// Probing opens the device once (an ALSA `file` plugin with a FIFO `infile` opens the FIFO).
    pub fn open(cfg: DeviceConfig) -> Result<Self, AudioError> {
        cfg.validate()?;
        let host = alsa_host(&cfg.name)?;
        let device = find_input_device(&host, &cfg.name)?;
        let err = |why: String| AudioError::Device {
            name: cfg.name.clone(),
            why,
        };
        let ranges: Vec<InputConfigRange> = device
            .supported_input_configs()
            .map_err(|e| {
                err(format!(
                    "cannot open it to query its formats: {}",
                    describe(&e)
                ))
            })?
            .map(|r| InputConfigRange::from_cpal(&r))
            .collect();
        let fmt = cfg.format.as_str();
        let ok = ranges.iter().any(|r| {
            r.channels == cfg.channels && r.format == fmt && r.contains_rate(cfg.sample_rate)
        });
        if !ok {
            let supported = if ranges.is_empty() {
                "nothing (no input configurations)".to_string()
            } else {
                summarize_configs(&ranges).join("; ")
            };
            return Err(err(format!(
                "does not support {} ch {} Hz {fmt} capture; it supports: {supported}",
                cfg.channels, cfg.sample_rate
            )));
        }
        Ok(Self {
            info: SourceInfo {
                name: cfg.name.clone(),
                sample_rate: cfg.sample_rate,
                channels: cfg.channels,
                channel: cfg.channel,
                format: fmt.to_string(),
            },
            cfg,
            device,
            stats: Arc::new(DeviceStats::default()),
        })
    }

    /// The configuration it was opened with.
    pub fn config(&self) -> &DeviceConfig {
        &self.cfg
    }

    /// Its counters (frames delivered, opens, xruns, stream errors, runaway frames).
    pub fn stats(&self) -> Arc<DeviceStats> {
        self.stats.clone()
    }
}

impl AudioSource for DeviceSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn start(
        self: Box<Self>,
        ring: RingProducer,
        events: EventSink,
    ) -> Result<SourceHandle, AudioError> {
        let name = self.cfg.name.clone();
        let supervisor = Supervisor {
            cfg: self.cfg,
            device: self.device,
            events,
            stats: self.stats,
        };
        let error = |why| AudioError::Device { name, why };
        spawn_delivery(
            &self.info,
            ring,
            "awm-audio-dev",
            None,
            error,
            move |ring, stop, ready| supervisor.run(ring, &stop, ready),
        )
    }
}

/// What the callbacks tell the supervisor.
struct StreamShared {
    /// A fatal stream error happened.
    failed: AtomicBool,
    /// Its message (first one wins).
    message: Mutex<Option<String>>,
    /// Overruns cpal recovered from.
    xruns: AtomicU64,
    /// Frames the data callback refused as faster than the clock ([`Pace`]).
    runaway: AtomicU64,
    stats: Arc<DeviceStats>,
    supervisor: Thread,
}

impl StreamShared {
    fn new(stats: Arc<DeviceStats>) -> Self {
        Self {
            failed: AtomicBool::new(false),
            message: Mutex::new(None),
            xruns: AtomicU64::new(0),
            runaway: AtomicU64::new(0),
            stats,
            supervisor: thread::current(),
        }
    }

    /// The error callback: not real-time, may lock.
    fn on_error(&self, e: cpal::Error) {
        if e.kind() == cpal::ErrorKind::Xrun {
            self.xruns.fetch_add(1, Ordering::Relaxed);
            self.stats.xruns.fetch_add(1, Ordering::Relaxed);
            return;
        }
        self.fail(describe(&e));
    }

    /// Records a fatal error and wakes the supervisor.
    fn fail(&self, message: String) {
        {
            let mut m = self.message.lock().unwrap_or_else(|p| p.into_inner());
            if m.is_none() {
                *m = Some(message);
            }
        }
        self.failed.store(true, Ordering::Release);
        self.supervisor.unpark();
    }

    fn take_failure(&self) -> Option<String> {
        if !self.failed.swap(false, Ordering::AcqRel) {
            return None;
        }
        let m = self
            .message
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take();
        Some(m.unwrap_or_else(|| "stream error".into()))
    }
}

/// The ring producer, lent to one stream's data callback. Dropping the callback (when the stream
/// is dropped, or when building it fails) puts the producer back in `home` for the next stream;
/// the lock is taken only then, never in the callback.
struct ProducerLease {
    producer: Option<RingProducer>,
    home: Arc<Mutex<Option<RingProducer>>>,
}

impl Drop for ProducerLease {
    fn drop(&mut self) {
        if let Some(p) = self.producer.take() {
            *self.home.lock().unwrap_or_else(|e| e.into_inner()) = Some(p);
        }
    }
}

/// The monotonic time of the first sample of a buffer of `frames` frames, handed over at `now`.
fn first_sample_stamp(
    now: Timestamp,
    frames: usize,
    rate: u64,
    info: &cpal::InputCallbackInfo,
) -> Timestamp {
    let buffer_ns = frames as u64 * 1_000_000_000 / rate.max(1);
    let ts = info.timestamp();
    let delay_ns = ts
        .callback
        .checked_duration_since(ts.capture)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX));
    let lag = delay_ns
        .max(buffer_ns)
        .min(buffer_ns.saturating_mul(MAX_LAG_BUFFERS));
    Timestamp(now.0.saturating_sub(lag))
}

fn build_typed<T>(
    device: &cpal::Device,
    cfg: &DeviceConfig,
    lease: ProducerLease,
    shared: &Arc<StreamShared>,
) -> Result<cpal::Stream, cpal::Error>
where
    T: cpal::SizedSample + IntoF32 + 'static,
{
    let mut lease = lease;
    let channels = cfg.channels as usize;
    let channel = cfg.channel as usize;
    let rate = cfg.sample_rate as u64;
    let mut pace = Pace::new(cfg.sample_rate);
    let cb_shared = shared.clone();
    let data_cb = move |data: &cpal::Data, info: &cpal::InputCallbackInfo| {
        // Real-time path: one vDSO clock read, arithmetic, atomic counters and the lock-free
        // ring push.
        let now = MonotonicClock::now();
        let (Some(samples), Some(ring)) = (data.as_slice::<T>(), lease.producer.as_mut()) else {
            return;
        };
        let frames = samples.len() / channels;
        if !pace.admit(now.0, frames) {
            // Faster than the clock: not the microphone. Refuse it, disown what the last
            // callbacks let through, and let the supervisor reopen the stream.
            if cb_shared
                .runaway
                .fetch_add(frames as u64, Ordering::Relaxed)
                == 0
            {
                ring.disown_pushed();
            }
            cb_shared
                .stats
                .runaway_frames
                .fetch_add(frames as u64, Ordering::Relaxed);
            return;
        }
        let stamp = first_sample_stamp(now, frames, rate, info);
        let n = ring.push_iter(channel_samples(samples, channels, channel), stamp);
        cb_shared
            .stats
            .frames
            .fetch_add(n as u64, Ordering::Relaxed);
    };
    let shared = shared.clone();
    let err_cb = move |e: cpal::Error| shared.on_error(e);
    device.build_input_stream_raw(
        cfg.stream_config(),
        T::FORMAT,
        data_cb,
        err_cb,
        Some(ALSA_POLL_TIMEOUT),
    )
}

struct Supervisor {
    cfg: DeviceConfig,
    device: cpal::Device,
    events: EventSink,
    stats: Arc<DeviceStats>,
}

impl Supervisor {
    fn run(self, ring: RingProducer, stop: &AtomicBool, ready: Ready) {
        let home = Arc::new(Mutex::new(Some(ring)));
        let backoff = Backoff::new(
            Duration::from_millis(self.cfg.reopen_backoff_ms),
            Duration::from_millis(self.cfg.reopen_backoff_max_ms),
        );
        supervise(
            &self.cfg.name,
            &self.events,
            stop,
            &self.stats,
            backoff,
            |r| ready.report(r),
            |shared| self.open_stream(&home, shared),
        );
    }

    fn open_stream(
        &self,
        home: &Arc<Mutex<Option<RingProducer>>>,
        shared: &Arc<StreamShared>,
    ) -> Result<cpal::Stream, AudioError> {
        let err = |why: String| AudioError::Device {
            name: self.cfg.name.clone(),
            why,
        };
        let mut producer = home
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .take()
            .ok_or_else(|| err("the previous stream still holds the ring".into()))?;
        if self.stats.opens.load(Ordering::Relaxed) > 0 {
            // A reopen: the new stream does not continue the old one's signal, so the front end
            // restarts its chain as after lost samples.
            producer.report_lost(0);
        }
        let lease = ProducerLease {
            producer: Some(producer),
            home: home.clone(),
        };
        let built = match self.cfg.format {
            DeviceFormat::I16 => build_typed::<i16>(&self.device, &self.cfg, lease, shared),
            DeviceFormat::I24 => build_typed::<cpal::I24>(&self.device, &self.cfg, lease, shared),
            DeviceFormat::I32 => build_typed::<i32>(&self.device, &self.cfg, lease, shared),
            DeviceFormat::F32 => build_typed::<f32>(&self.device, &self.cfg, lease, shared),
        };
        let stream = built.map_err(|e| {
            err(format!(
                "cannot open a {} ch {} Hz {} capture stream: {}",
                self.cfg.channels,
                self.cfg.sample_rate,
                self.cfg.format,
                describe(&e)
            ))
        })?;
        stream
            .play()
            .map_err(|e| err(format!("cannot start capture: {}", describe(&e))))?;
        Ok(stream)
    }
}

/// The supervisor loop, generic over the stream so that it can be tested without a device.
/// `open` builds and starts a stream whose callbacks report to the given [`StreamShared`]; the
/// stream stops when dropped. The first open's result goes to `ready`.
#[allow(clippy::too_many_arguments)]
fn supervise<S>(
    name: &str,
    events: &EventSink,
    stop: &AtomicBool,
    stats: &Arc<DeviceStats>,
    mut backoff: Backoff,
    ready: impl FnOnce(Result<(), AudioError>),
    mut open: impl FnMut(&Arc<StreamShared>) -> Result<S, AudioError>,
) {
    let mut shared = Arc::new(StreamShared::new(stats.clone()));
    let mut stream = match open(&shared) {
        Ok(s) => {
            stats.opens.fetch_add(1, Ordering::Relaxed);
            stats.streaming.store(true, Ordering::Relaxed);
            ready(Ok(()));
            s
        }
        Err(e) => {
            ready(Err(e));
            return;
        }
    };
    let source = || name.to_string();
    events.send(SourceEvent::Started { source: source() });
    loop {
        let since = Instant::now();
        let failure = watch(name, events, stop, &shared);
        stats.streaming.store(false, Ordering::Relaxed);
        drop(stream);
        let Some(message) = failure else {
            return;
        };
        stats.stream_errors.fetch_add(1, Ordering::Relaxed);
        events.send(SourceEvent::StreamError {
            source: source(),
            message,
        });
        if since.elapsed() >= STABLE_AFTER {
            backoff.reset();
        }
        stream = loop {
            let (attempt, delay) = backoff.next_delay();
            events.send(SourceEvent::Reopening {
                source: source(),
                attempt,
                delay,
            });
            if !sleep_unless_stopped(delay, stop) {
                return;
            }
            shared = Arc::new(StreamShared::new(stats.clone()));
            match open(&shared) {
                Ok(s) => {
                    stats.opens.fetch_add(1, Ordering::Relaxed);
                    stats.streaming.store(true, Ordering::Relaxed);
                    events.send(SourceEvent::Started { source: source() });
                    break s;
                }
                Err(e) => events.send(SourceEvent::StreamError {
                    source: source(),
                    message: e.to_string(),
                }),
            }
        };
    }
}

/// Waits while the stream runs; `None` when stop was asked, the message on a fatal error.
fn watch(
    name: &str,
    events: &EventSink,
    stop: &AtomicBool,
    shared: &StreamShared,
) -> Option<String> {
    let mut xruns_seen = 0;
    loop {
        if stop.load(Ordering::Acquire) {
            return None;
        }
        if let Some(m) = shared.take_failure() {
            return Some(m);
        }
        let runaway = shared.runaway.load(Ordering::Relaxed);
        if runaway > 0 {
            return Some(format!(
                "the device delivered {runaway} frame(s) faster than its clock allows (a broken \
                 driver, or a FIFO whose writer is gone); refused, reopening"
            ));
        }
        let xruns = shared.xruns.load(Ordering::Relaxed);
        if xruns != xruns_seen {
            events.send(SourceEvent::StreamError {
                source: name.to_string(),
                message: format!("{xruns} capture overrun(s) (xrun) so far; the backend recovered"),
            });
            xruns_seen = xruns;
        }
        thread::park_timeout(POLL);
    }
}

/// Sleeps `d` unless stopped first; `false` when stopped.
fn sleep_unless_stopped(d: Duration, stop: &AtomicBool) -> bool {
    let until = Instant::now() + d;
    loop {
        if stop.load(Ordering::Acquire) {
            return false;
        }
        let now = Instant::now();
        if now >= until {
            return true;
        }
        thread::park_timeout((until - now).min(POLL));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc::sync_channel;

    #[test]
    fn backoff_doubles_to_the_cap_and_resets() {
        let mut b = Backoff::new(Duration::from_millis(100), Duration::from_millis(500));
        let got: Vec<(u32, u64)> = (0..5)
            .map(|_| {
                let (a, d) = b.next_delay();
                (a, d.as_millis() as u64)
            })
            .collect();
        assert_eq!(got, vec![(1, 100), (2, 200), (3, 400), (4, 500), (5, 500)]);
        b.reset();
        assert_eq!(b.next_delay(), (1, Duration::from_millis(100)));
    }

    #[test]
    fn canonical_names_match_cpal() {
        assert_eq!(canonical_pcm_id("hw:1,0"), "hw:CARD=1,DEV=0");
        assert_eq!(canonical_pcm_id("hw:1"), "hw:CARD=1,DEV=0");
        assert_eq!(canonical_pcm_id("plughw:CARD=Mic"), "plughw:CARD=Mic,DEV=0");
        assert_eq!(canonical_pcm_id("hw:CARD=PCH,DEV=2"), "hw:CARD=PCH,DEV=2");
        assert_eq!(canonical_pcm_id("mic"), "mic");
        assert_eq!(canonical_pcm_id("default"), "default");
    }

    #[test]
    fn i24_sign_extends_from_bit_23() {
        let neg = cpal::I24::new(-(1 << 22)).unwrap();
        assert_eq!(neg.into_f32(), -0.5);
        let pos = cpal::I24::new(1 << 22).unwrap();
        assert_eq!(pos.into_f32(), 0.5);
    }

    #[test]
    fn config_summary_collapses_channel_runs() {
        let r = |channels, format: &str| InputConfigRange {
            channels,
            min_rate: 4000,
            max_rate: 192_000,
            format: format.into(),
        };
        let lines = summarize_configs(&[
            r(1, "i16"),
            r(2, "i16"),
            r(3, "i16"),
            r(6, "i16"),
            r(2, "f32"),
        ]);
        assert_eq!(
            lines,
            vec!["i16, 1-3,6 ch, 4000-192000 Hz", "f32, 2 ch, 4000-192000 Hz"]
        );
    }

    #[test]
    fn stamp_lag_is_at_least_the_buffer() {
        // No usable delay from the backend: the first sample is one buffer older than `now`.
        let info = cpal::InputCallbackInfo::new(cpal::InputStreamTimestamp {
            callback: cpal::StreamInstant::from_nanos(5_000_000),
            capture: cpal::StreamInstant::from_nanos(5_000_000),
        });
        let now = Timestamp(1_000_000_000);
        assert_eq!(
            first_sample_stamp(now, 441, 44_100, &info),
            Timestamp(1_000_000_000 - 10_000_000)
        );
        // A plausible delay of 1.5 buffers is believed, a bogus one is capped at 4 buffers.
        let info = cpal::InputCallbackInfo::new(cpal::InputStreamTimestamp {
            callback: cpal::StreamInstant::from_nanos(50_000_000),
            capture: cpal::StreamInstant::from_nanos(35_000_000),
        });
        assert_eq!(
            first_sample_stamp(now, 441, 44_100, &info),
            Timestamp(1_000_000_000 - 15_000_000)
        );
        let info = cpal::InputCallbackInfo::new(cpal::InputStreamTimestamp {
            callback: cpal::StreamInstant::from_nanos(900_000_000),
            capture: cpal::StreamInstant::from_nanos(0),
        });
        assert_eq!(
            first_sample_stamp(now, 441, 44_100, &info),
            Timestamp(1_000_000_000 - 40_000_000)
        );
    }

    fn ms(n: u64) -> Duration {
        Duration::from_millis(n)
    }

    /// Runs `supervise` over a fake stream (`u32` = which open made it) on its own thread.
    fn fake_supervisor(
        backoff: Backoff,
        open: impl FnMut(&Arc<StreamShared>) -> Result<u32, AudioError> + Send + 'static,
    ) -> (
        Arc<AtomicBool>,
        std::sync::mpsc::Receiver<SourceEvent>,
        Result<(), AudioError>,
        thread::JoinHandle<()>,
    ) {
        let (tx, rx) = sync_channel(64);
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = sync_channel(1);
        let stop2 = stop.clone();
        let t = thread::spawn(move || {
            supervise(
                "fake",
                &EventSink::new(tx),
                &stop2,
                &Arc::new(DeviceStats::default()),
                backoff,
                |r| {
                    let _ = ready_tx.send(r);
                },
                open,
            )
        });
        let first = ready_rx.recv().unwrap();
        (stop, rx, first, t)
    }

    #[test]
    fn supervisor_reopens_with_backoff_until_a_stream_starts() {
        let mut opens = 0u32;
        let (stop, rx, first, t) = fake_supervisor(Backoff::new(ms(10), ms(25)), move |shared| {
            opens += 1;
            match opens {
                1 => {
                    let s = shared.clone();
                    thread::spawn(move || {
                        thread::sleep(ms(30));
                        s.fail("unplugged".into());
                    });
                    Ok(opens)
                }
                2..=4 => Err(AudioError::Device {
                    name: "fake".into(),
                    why: format!("busy {opens}"),
                }),
                _ => Ok(opens),
            }
        });
        assert!(first.is_ok());
        let mut got = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(60);
        while got
            .iter()
            .filter(|e| matches!(e, SourceEvent::Started { .. }))
            .count()
            < 2
        {
            if let Ok(e) = rx.recv_timeout(ms(100)) {
                got.push(e);
            }
            assert!(Instant::now() < deadline, "{got:?}");
        }
        stop.store(true, Ordering::Release);
        t.join().unwrap();
        let source = || "fake".to_string();
        let busy = |n: u32| SourceEvent::StreamError {
            source: source(),
            message: format!("audio device \"fake\": busy {n}"),
        };
        let reopening = |attempt, delay| SourceEvent::Reopening {
            source: source(),
            attempt,
            delay: ms(delay),
        };
        assert_eq!(
            got,
            vec![
                SourceEvent::Started { source: source() },
                SourceEvent::StreamError {
                    source: source(),
                    message: "unplugged".into()
                },
                reopening(1, 10),
                busy(2),
                reopening(2, 20),
                busy(3),
                reopening(3, 25),
                busy(4),
                reopening(4, 25),
                SourceEvent::Started { source: source() },
            ]
        );
    }

    #[test]
    fn supervisor_returns_the_first_open_error() {
        let (_stop, rx, first, t) = fake_supervisor(Backoff::new(ms(10), ms(10)), |_| {
            Err(AudioError::Device {
                name: "fake".into(),
                why: "busy".into(),
            })
        });
        t.join().unwrap();
        assert!(matches!(first, Err(AudioError::Device { .. })));
        assert!(
            rx.try_recv().is_err(),
            "no events for a source that never started"
        );
    }

    #[test]
    fn supervisor_stops_during_a_long_backoff() {
        let mut opens = 0u32;
        let (stop, rx, first, t) =
            fake_supervisor(Backoff::new(ms(60_000), ms(60_000)), move |shared| {
                opens += 1;
                if opens == 1 {
                    shared.fail("gone".into());
                    Ok(1)
                } else {
                    Ok(opens)
                }
            });
        assert!(first.is_ok());
        // Wait until it is in the 60 s back-off, then stop: it must not sit the back-off out.
        loop {
            match rx.recv_timeout(Duration::from_secs(60)) {
                Ok(SourceEvent::Reopening { .. }) => break,
                Ok(_) => {}
                Err(e) => panic!("no Reopening event: {e}"),
            }
        }
        let t0 = Instant::now();
        stop.store(true, Ordering::Release);
        t.join().unwrap();
        assert!(
            t0.elapsed() < Duration::from_secs(50),
            "stop waited out the back-off"
        );
    }

    #[test]
    fn pace_admits_the_clock_and_a_start_backlog_and_trips_on_a_runaway() {
        let ms = 1_000_000u64;
        // 10 ms buffers at 44.1 kHz, on time: always admitted.
        let mut p = Pace::new(44_100);
        for k in 0..500 {
            assert!(p.admit(k * 10 * ms, 441), "buffer {k}");
        }
        // A backlog of 0.74 s right at the start (a FIFO's 64 KiB), then the clock.
        let mut p = Pace::new(44_100);
        for k in 0..74 {
            assert!(p.admit(k * 10_000, 441), "backlog buffer {k}");
        }
        for k in 1..300 {
            assert!(p.admit(k * 10 * ms, 441), "buffer {k}");
        }
        // After the first second, buffers coming every 10 µs: tripped within 100 ms of
        // frames, and refused from then on even when the clock catches up.
        let mut n = 0;
        let t0 = 3_000 * ms;
        while p.admit(t0 + n * 10_000, 441) {
            n += 1;
            assert!(n < 20, "a runaway stream was never refused");
        }
        assert!(!p.admit(t0 + 10_000 * ms, 441));
        // A device clock 1 % fast, for a long time: admitted.
        let mut p = Pace::new(44_100);
        for k in 0..100_000u64 {
            assert!(p.admit(k * 9_900_000, 441), "drifting buffer {k}");
        }
        // Jittered callbacks (two buffers at once, then a pause) stay admitted.
        let mut p = Pace::new(48_000);
        for k in 0..400u64 {
            let t = (k / 2) * 20 * ms + (k % 2) * 10_000;
            assert!(p.admit(t, 480), "jittered buffer {k}");
        }
    }

    #[test]
    fn xruns_are_reported_without_reopening() {
        let (stop, rx, first, t) = fake_supervisor(Backoff::new(ms(10), ms(10)), |shared| {
            shared.on_error(cpal::Error::new(cpal::ErrorKind::Xrun));
            Ok(1)
        });
        assert!(first.is_ok());
        let deadline = Instant::now() + Duration::from_secs(60);
        let mut got = Vec::new();
        while !got
            .iter()
            .any(|e| matches!(e, SourceEvent::StreamError { .. }))
        {
            if let Ok(e) = rx.recv_timeout(ms(100)) {
                got.push(e);
            }
            assert!(Instant::now() < deadline, "{got:?}");
        }
        stop.store(true, Ordering::Release);
        t.join().unwrap();
        got.extend(rx.try_iter());
        assert!(
            !got.iter()
                .any(|e| matches!(e, SourceEvent::Reopening { .. })),
            "{got:?}"
        );
        assert!(
            got.iter().any(|e| matches!(e, SourceEvent::StreamError { message, .. } if message.contains("xrun"))),
            "{got:?}"
        );
    }
}
