//! The recorder (`awm record`): a process of its own, off awmd's real-time threads, that
//! subscribes to awmd's services and writes episodes into a [`Dataset`].
//!
//! * It drains `awm/audio`, `awm/camera`, `awm/teleop`, `awm/twist_cmd` and `awm/arm_state` every
//!   couple of milliseconds and keeps the newest sample of each; audio chunks go into the episode
//!   as they come ([`EpisodeWriter::push_audio`], which lists a late chunk as a gap).
//! * At the dataset's fps it builds one [`FrameRow`] from the newest samples (state = the arm's
//!   pose and measured twist, action = the teleop twist, executed = the newest `TwistCommand`,
//!   image = the newest camera frame), stamped with the `CLOCK_MONOTONIC` time it was taken.
//! * Episodes follow the teleop label events through the running counts of [`TeleopState`] (a
//!   missed sample loses no press). Rules: record/README.md, "Recorder".
//! * Losses are counted per stream: sequence gaps, frames for which a stream had no new sample
//!   for more than `stale_periods` frame periods, frame ticks the loop was too late for.
//!
//! The services use safe overflow: a recorder that is slow or stopped loses samples (counted),
//! never delays awmd.

use std::path::PathBuf;
use std::time::Duration;

use awm_core::MonotonicClock;
use awm_ipc::{
    ArmState, AudioChunk, AwmNode, CameraFrameHeader, IpcError, IpcSettings, PixelFormat, Svc,
    TELEOP_EVENTS, TeleopState, TwistCommand, services, teleop_event,
};
use iceoryx2::port::subscriber::Subscriber;

use crate::error::RecordError;
use crate::layout::{Drops, Label, SampleFormat};
use crate::writer::{
    AudioConfig, AudioSamples, Dataset, DatasetConfig, EpisodeWriter, FrameRow, Stream,
};

/// What went wrong while recording.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    /// An iceoryx2 service or port could not be opened or read.
    #[error("{what}: {source}")]
    Ipc {
        /// The service and what was being done.
        what: String,
        /// awm-ipc's error.
        source: IpcError,
    },
    /// The dataset refused a write.
    #[error(transparent)]
    Record(#[from] RecordError),
    /// A setting of the recorder is out of range.
    #[error("recorder setting `{field}`: {message}")]
    Config {
        /// The setting.
        field: &'static str,
        /// Why.
        message: String,
    },
}

type Result<T, E = RecorderError> = std::result::Result<T, E>;

fn ipc(what: &str) -> impl FnOnce(IpcError) -> RecorderError + '_ {
    move |source| RecorderError::Ipc {
        what: what.to_string(),
        source,
    }
}

/// The recorder's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct RecorderConfig {
    /// The dataset folder (created, or opened and appended to).
    pub out: PathBuf,
    /// The task string of every episode.
    pub task: String,
    /// Frames per second (default 20, awmd's control rate).
    pub fps: u32,
    /// `info.json`'s `robot_type`.
    pub robot_type: String,
    /// A stream with no new sample for more than this many frame periods counts one loss per
    /// frame; the teleop stream silent that long ends the episode (default 4).
    pub stale_periods: u32,
    /// How long after a stop a success/failure press still labels the stopped episode (the
    /// episode is committed when it passes, or at the next start, quit or signal).
    pub label_grace: Duration,
    /// How long a start waits for the first camera frame and arm state (default 5 s); a start
    /// that gets neither is ignored (counted, logged).
    pub start_timeout: Duration,
    /// The recorder's iceoryx2 node name.
    pub node_name: String,
}

impl RecorderConfig {
    /// Defaults: 20 fps, `kinova_gen3`, 4 periods, 2 s label grace, 5 s start timeout.
    pub fn new(out: impl Into<PathBuf>, task: impl Into<String>) -> Self {
        Self {
            out: out.into(),
            task: task.into(),
            fps: 20,
            robot_type: "kinova_gen3".into(),
            stale_periods: 4,
            label_grace: Duration::from_secs(2),
            start_timeout: Duration::from_secs(5),
            node_name: "awm-record".into(),
        }
    }

    fn check(&self) -> Result<()> {
        let bad = |field, message: &str| {
            Err(RecorderError::Config {
                field,
                message: message.into(),
            })
        };
        if self.fps == 0 || self.fps > 1000 {
            return bad("fps", "must be 1 to 1000");
        }
        if self.stale_periods == 0 {
            return bad("stale_periods", "must be > 0");
        }
        if self.task.trim().is_empty() {
            return bad("task", "must not be empty");
        }
        Ok(())
    }
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EpisodeEnd {
    /// The operator's stop.
    Stopped,
    /// The operator's quit.
    Quit,
    /// The teleop device failed, went stale under a held dead-man, or awmd's teleop stream
    /// went silent (label [`Label::DeviceLost`]).
    DeviceLost,
    /// SIGINT/SIGTERM (committed with the label it had).
    Signal,
}

impl EpisodeEnd {
    /// A word for the summary line.
    pub fn as_str(self) -> &'static str {
        match self {
            EpisodeEnd::Stopped => "stop",
            EpisodeEnd::Quit => "quit",
            EpisodeEnd::DeviceLost => "device_lost",
            EpisodeEnd::Signal => "signal",
        }
    }
}

/// One committed episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSummary {
    /// Its index in the dataset.
    pub episode_index: u64,
    /// Frames recorded.
    pub frames: u64,
    /// From the first frame to the last, s.
    pub duration_s: f64,
    /// Losses per stream.
    pub drops: Drops,
    /// Audio samples missing (gaps).
    pub audio_dropped_samples: u64,
    /// Audio gaps.
    pub audio_gaps: usize,
    /// The committed label.
    pub label: Label,
    /// Why it ended.
    pub end: EpisodeEnd,
}

impl std::fmt::Display for EpisodeSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let d = &self.drops;
        write!(
            f,
            "episode {}: frames={} duration={:.2}s label={} end={} dropped: frames={} \
             camera={} arm_state={} teleop={} executed={} audio_samples={} audio_gaps={}",
            self.episode_index,
            self.frames,
            self.duration_s,
            self.label.as_str(),
            self.end.as_str(),
            d.frames,
            d.camera,
            d.arm_state,
            d.teleop,
            d.executed,
            self.audio_dropped_samples,
            self.audio_gaps
        )
    }
}

/// The whole session.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SessionSummary {
    /// The committed episodes, in order.
    pub episodes: Vec<EpisodeSummary>,
    /// Starts ignored: no camera frame or arm state came within `start_timeout`.
    pub ignored_starts: u64,
    /// Samples refused: invalid messages, camera frames not RGB8 or of another size than the
    /// dataset's, audio of another rate or channel.
    pub refused: u64,
    /// Label presses outside an episode and its grace period (ignored).
    pub stray_labels: u64,
    /// Whether the session ended by a quit press (else a signal).
    pub quit: bool,
}

impl std::fmt::Display for SessionSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mut d = Drops::default();
        let (mut frames, mut audio) = (0, 0);
        for e in &self.episodes {
            frames += e.frames;
            audio += e.audio_dropped_samples;
            d.frames += e.drops.frames;
            d.camera += e.drops.camera;
            d.arm_state += e.drops.arm_state;
            d.teleop += e.drops.teleop;
            d.executed += e.drops.executed;
        }
        write!(
            f,
            "recorded {} episodes, {frames} frames; dropped: frames={} camera={} arm_state={} \
             teleop={} executed={} audio_samples={audio}; ignored starts={} refused samples={} \
             stray labels={}; ended by {}",
            self.episodes.len(),
            d.frames,
            d.camera,
            d.arm_state,
            d.teleop,
            d.executed,
            self.ignored_starts,
            self.refused,
            self.stray_labels,
            if self.quit { "quit" } else { "signal" }
        )
    }
}

/// The newest sample of one stream, when it was received, and the sequence bookkeeping.
#[derive(Debug, Clone)]
struct Track<T> {
    newest: Option<T>,
    /// `CLOCK_MONOTONIC` ns of the newest receive.
    received_ns: i64,
    last_seq: Option<u64>,
    /// Samples missed (sequence gaps) not yet charged to an episode.
    missed: u64,
}

impl<T> Default for Track<T> {
    fn default() -> Self {
        Self {
            newest: None,
            received_ns: 0,
            last_seq: None,
            missed: 0,
        }
    }
}

impl<T> Track<T> {
    fn take(&mut self, v: T, seq: u64, now: i64) {
        if let Some(p) = self.last_seq
            && seq > p + 1
        {
            self.missed += seq - p - 1;
        }
        self.last_seq = Some(seq);
        self.newest = Some(v);
        self.received_ns = now;
    }

    fn stale(&self, now: i64, limit_ns: i64) -> bool {
        self.newest.is_none() || now - self.received_ns > limit_ns
    }
}

/// The five subscriptions and what they last delivered.
struct Streams {
    _node: AwmNode,
    audio_sub: Subscriber<Svc, AudioChunk, ()>,
    camera_sub: Subscriber<Svc, [u8], CameraFrameHeader>,
    teleop_sub: Subscriber<Svc, TeleopState, ()>,
    twist_sub: Subscriber<Svc, TwistCommand, ()>,
    arm_sub: Subscriber<Svc, ArmState, ()>,
    /// Audio chunks received since the last [`Streams::take_audio`].
    audio: Vec<AudioChunk>,
    audio_track: Track<()>,
    /// The newest camera frame: (width, height) and packed RGB8 pixels.
    camera: Track<(u32, u32)>,
    pixels: Vec<u8>,
    teleop: Track<TeleopState>,
    twist: Track<TwistCommand>,
    arm: Track<ArmState>,
    /// Label events not yet handled (from the count differences).
    events: [u64; TELEOP_EVENTS],
    last_counts: Option<[u64; TELEOP_EVENTS]>,
    /// Whether the newest fresh teleop sample had the dead-man held.
    deadman_held: bool,
    /// The teleop device went stale while the dead-man was held (cleared by the episode).
    went_stale: bool,
    /// (width, height) a camera frame must have, once the dataset exists.
    image_size: Option<(u32, u32)>,
    /// (rate, channel) of the audio, once known.
    audio_format: Option<(u32, u32)>,
    refused: u64,
}

impl Streams {
    fn open(node: AwmNode) -> Result<Self> {
        let audio_sub =
            services::subscriber(&services::audio(&node).map_err(ipc("awm/audio: open"))?)
                .map_err(ipc("awm/audio: subscribe"))?;
        let camera_sub =
            services::camera_subscriber(&services::camera(&node).map_err(ipc("awm/camera: open"))?)
                .map_err(ipc("awm/camera: subscribe"))?;
        let teleop_sub =
            services::subscriber(&services::teleop(&node).map_err(ipc("awm/teleop: open"))?)
                .map_err(ipc("awm/teleop: subscribe"))?;
        let twist_sub =
            services::subscriber(&services::twist_cmd(&node).map_err(ipc("awm/twist_cmd: open"))?)
                .map_err(ipc("awm/twist_cmd: subscribe"))?;
        let arm_sub =
            services::subscriber(&services::arm_state(&node).map_err(ipc("awm/arm_state: open"))?)
                .map_err(ipc("awm/arm_state: subscribe"))?;
        Ok(Self {
            _node: node,
            audio_sub,
            camera_sub,
            teleop_sub,
            twist_sub,
            arm_sub,
            audio: Vec::new(),
            audio_track: Track::default(),
            camera: Track::default(),
            pixels: Vec::new(),
            teleop: Track::default(),
            twist: Track::default(),
            arm: Track::default(),
            events: [0; TELEOP_EVENTS],
            last_counts: None,
            deadman_held: false,
            went_stale: false,
            image_size: None,
            audio_format: None,
            refused: 0,
        })
    }

    /// Receives everything queued. An invalid message is counted and skipped; a receive error
    /// of iceoryx2 itself is an error.
    fn drain(&mut self) -> Result<()> {
        let now = MonotonicClock::now().0 as i64;
        loop {
            match services::receive(&self.audio_sub) {
                Ok(None) => break,
                Ok(Some(c)) => {
                    let fmt = *self
                        .audio_format
                        .get_or_insert((c.sample_rate_hz, c.channel));
                    if fmt != (c.sample_rate_hz, c.channel) {
                        self.refused += 1;
                        continue;
                    }
                    self.audio_track.take((), c.header.sequence, now);
                    self.audio.push(c);
                }
                Err(e @ IpcError::Receive { .. }) => return Err(ipc("awm/audio: receive")(e)),
                Err(e) => self.refuse("awm/audio", &e),
            }
        }
        loop {
            let s = match self.camera_sub.receive() {
                Ok(None) => break,
                Ok(Some(s)) => s,
                Err(source) => {
                    return Err(RecorderError::Ipc {
                        what: "awm/camera: receive".into(),
                        source: IpcError::Receive {
                            service: "camera".into(),
                            source,
                        },
                    });
                }
            };
            let h = *s.user_header();
            let px = s.payload();
            if let Err(e) = h.check(px.len()) {
                self.refuse("awm/camera", &e);
                continue;
            }
            let size_ok = self.image_size.is_none_or(|sz| sz == (h.width, h.height));
            if h.format() != Some(PixelFormat::Rgb8) || !size_ok {
                self.refused += 1;
                continue;
            }
            let row = h.width as usize * 3;
            self.pixels.clear();
            for r in 0..h.height as usize {
                let at = r * h.stride as usize;
                self.pixels.extend_from_slice(&px[at..at + row]);
            }
            self.camera
                .take((h.width, h.height), h.header.sequence, now);
        }
        loop {
            match services::receive(&self.teleop_sub) {
                Ok(None) => break,
                Ok(Some(t)) => {
                    match self.last_counts {
                        // A restarted publisher starts its counts again: take them as new.
                        Some(prev) if t.event_counts.iter().zip(&prev).all(|(a, b)| a >= b) => {
                            for (slot, e) in self.events.iter_mut().enumerate() {
                                *e += t.event_counts[slot] - prev[slot];
                            }
                        }
                        Some(_) => {
                            for (slot, e) in self.events.iter_mut().enumerate() {
                                *e += t.event_counts[slot];
                            }
                        }
                        // The first sample: only the presses of this very poll are new.
                        None => {
                            for (slot, e) in self.events.iter_mut().enumerate() {
                                *e += u64::from(t.has_event(slot));
                            }
                        }
                    }
                    self.last_counts = Some(t.event_counts);
                    // Stale while the dead-man was held: the device stopped reporting under
                    // the operator's hand (a puck at rest, dead-man released, going stale is
                    // normal for spacenavd and not a loss).
                    if t.stale() && self.deadman_held {
                        self.went_stale = true;
                    }
                    self.deadman_held = !t.stale() && t.deadman();
                    self.teleop.take(t, t.header.sequence, now);
                }
                Err(e @ IpcError::Receive { .. }) => return Err(ipc("awm/teleop: receive")(e)),
                Err(e) => self.refuse("awm/teleop", &e),
            }
        }
        loop {
            match services::receive(&self.twist_sub) {
                Ok(None) => break,
                Ok(Some(c)) => self.twist.take(c, c.header.sequence, now),
                Err(e @ IpcError::Receive { .. }) => {
                    return Err(ipc("awm/twist_cmd: receive")(e));
                }
                Err(e) => self.refuse("awm/twist_cmd", &e),
            }
        }
        loop {
            match services::receive(&self.arm_sub) {
                Ok(None) => break,
                Ok(Some(a)) => self.arm.take(a, a.header.sequence, now),
                Err(e @ IpcError::Receive { .. }) => {
                    return Err(ipc("awm/arm_state: receive")(e));
                }
                Err(e) => self.refuse("awm/arm_state", &e),
            }
        }
        Ok(())
    }

    fn refuse(&mut self, service: &str, e: &IpcError) {
        self.refused += 1;
        tracing::warn!(target: "awm::record", "{service}: a message refused: {e}");
    }

    /// Takes one pending event of `slot`, if any.
    fn take_event(&mut self, slot: usize) -> bool {
        if self.events[slot] > 0 {
            self.events[slot] -= 1;
            true
        } else {
            false
        }
    }

    /// Forgets the sequence gaps so far (losses outside an episode are nobody's).
    fn reset_missed(&mut self) {
        self.audio_track.missed = 0;
        self.camera.missed = 0;
        self.teleop.missed = 0;
        self.twist.missed = 0;
        self.arm.missed = 0;
    }
}

/// Records episodes from a running awmd until a quit press or `stop`.
pub struct Recorder {
    config: RecorderConfig,
    streams: Streams,
    /// `CLOCK_MONOTONIC` ns of the episode's newest frame.
    last_frame_ns: i64,
}

impl std::fmt::Debug for Recorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

/// What ended the wait between episodes.
enum Idle {
    Start,
    Quit,
    Signal,
}

/// What the episode loop asks of the session.
struct EpisodeOutcome {
    end: EpisodeEnd,
    label: Label,
    /// A start pressed during the label grace: begin the next episode at once.
    start_next: bool,
}

impl Recorder {
    /// Opens the node `config.node_name` and subscribes to the five services.
    pub fn new(settings: &IpcSettings, config: RecorderConfig) -> Result<Self> {
        config.check()?;
        let node = AwmNode::open(settings, &config.node_name).map_err(ipc("iceoryx2 node"))?;
        let streams = Streams::open(node)?;
        Ok(Self {
            config,
            streams,
            last_frame_ns: 0,
        })
    }

    fn period_ns(&self) -> i64 {
        1_000_000_000 / i64::from(self.config.fps)
    }

    fn stale_ns(&self) -> i64 {
        self.period_ns() * i64::from(self.config.stale_periods)
    }

    /// Drains the streams every 2 ms for `d` (or until `stop`).
    fn pump(&mut self, d: Duration, stop: &mut dyn FnMut() -> bool) -> Result<()> {
        let end = MonotonicClock::now().0 as i64 + d.as_nanos() as i64;
        loop {
            self.streams.drain()?;
            let now = MonotonicClock::now().0 as i64;
            if now >= end || stop() {
                return Ok(());
            }
            std::thread::sleep(Duration::from_nanos((end - now).min(2_000_000) as u64));
        }
    }

    /// Waits for a start (with a camera frame and an arm state at hand), a quit or `stop`.
    fn idle(
        &mut self,
        summary: &mut SessionSummary,
        stop: &mut dyn FnMut() -> bool,
    ) -> Result<Idle> {
        loop {
            self.pump(Duration::from_millis(2), stop)?;
            self.streams.audio.clear();
            self.streams.reset_missed();
            if stop() {
                return Ok(Idle::Signal);
            }
            for slot in [
                teleop_event::SUCCESS,
                teleop_event::FAILURE,
                teleop_event::STOP,
            ] {
                while self.streams.take_event(slot) {
                    summary.stray_labels += 1;
                    tracing::info!(
                        target: "awm::record",
                        "a {} press outside an episode: ignored",
                        awm_ipc::TELEOP_EVENT_NAMES[slot]
                    );
                }
            }
            if self.streams.take_event(teleop_event::QUIT) {
                return Ok(Idle::Quit);
            }
            if self.streams.take_event(teleop_event::START) {
                let deadline =
                    MonotonicClock::now().0 as i64 + self.config.start_timeout.as_nanos() as i64;
                while (self.streams.camera.newest.is_none() || self.streams.arm.newest.is_none())
                    && MonotonicClock::now().0 as i64 <= deadline
                    && !stop()
                {
                    self.pump(Duration::from_millis(10), stop)?;
                }
                if self.streams.camera.newest.is_some() && self.streams.arm.newest.is_some() {
                    return Ok(Idle::Start);
                }
                summary.ignored_starts += 1;
                tracing::error!(
                    target: "awm::record",
                    "start ignored: no {} within {:?} (is awmd publishing its sensors and the \
                     arm driver running?)",
                    if self.streams.camera.newest.is_none() {
                        "camera frame on awm/camera"
                    } else {
                        "arm state on awm/arm_state"
                    },
                    self.config.start_timeout
                );
            }
        }
    }

    /// The dataset's configuration from what the streams delivered.
    fn dataset_config(&self) -> DatasetConfig {
        let (w, h) = self.streams.camera.newest.unwrap_or((1, 1));
        DatasetConfig {
            fps: self.config.fps,
            robot_type: self.config.robot_type.clone(),
            image_width: w,
            image_height: h,
            audio: self.streams.audio_format.map(|(rate, _)| AudioConfig {
                sample_rate: rate,
                channels: 1,
                format: SampleFormat::F32,
            }),
        }
    }

    /// Records until a quit press or until `stop` returns true (SIGINT/SIGTERM, the daemon
    /// gone; polled every couple of ms). `on_episode` is called with each committed episode.
    pub fn run(
        &mut self,
        mut stop: impl FnMut() -> bool,
        mut on_episode: impl FnMut(&EpisodeSummary),
    ) -> Result<SessionSummary> {
        let mut summary = SessionSummary::default();
        // Before the dataset exists: the first start fixes the image size and the audio rate.
        match self.idle(&mut summary, &mut stop)? {
            Idle::Start => {}
            Idle::Quit => {
                summary.quit = true;
                summary.refused = self.streams.refused;
                return Ok(summary);
            }
            Idle::Signal => {
                summary.refused = self.streams.refused;
                return Ok(summary);
            }
        }
        let mut ds = Dataset::open_or_create(&self.config.out, self.dataset_config())?;
        for r in ds.recovered() {
            tracing::warn!(target: "awm::record", "recovered from an earlier run: {r:?}");
        }
        self.streams.image_size = Some((ds.info().awm.image_width, ds.info().awm.image_height));
        if let Some(a) = ds.info().awm.audio.as_ref() {
            let ch = self.streams.audio_format.map_or(0, |f| f.1);
            self.streams.audio_format = Some((a.sample_rate, ch));
        }
        loop {
            let ep = ds.begin_episode(&self.config.task)?;
            let index = ep.episode_index();
            tracing::info!(target: "awm::record", "episode {index}: started");
            let (out, ep) = self.episode(ep, &mut stop)?;
            let last_ns = self.last_frame_ns;
            let meta = ep.finish(out.label);
            match meta {
                Ok(meta) => {
                    let s = EpisodeSummary {
                        episode_index: meta.episode_index,
                        frames: meta.length,
                        duration_s: (last_ns - meta.start_ns).max(0) as f64 * 1e-9,
                        drops: meta.drops,
                        audio_dropped_samples: meta.audio.as_ref().map_or(0, |a| a.dropped_samples),
                        audio_gaps: meta.audio.as_ref().map_or(0, |a| a.gaps.len()),
                        label: meta.label,
                        end: out.end,
                    };
                    tracing::info!(target: "awm::record", "{s}");
                    on_episode(&s);
                    summary.episodes.push(s);
                }
                // An episode without frames (a stop at once) is discarded, not an error.
                Err(RecordError::Invalid { what, message }) => {
                    tracing::warn!(target: "awm::record", "{what}: {message}");
                }
                Err(e) => return Err(e.into()),
            }
            let next = if out.start_next {
                Idle::Start
            } else {
                match out.end {
                    EpisodeEnd::Quit => Idle::Quit,
                    EpisodeEnd::Signal => Idle::Signal,
                    EpisodeEnd::Stopped | EpisodeEnd::DeviceLost => {
                        self.idle(&mut summary, &mut stop)?
                    }
                }
            };
            match next {
                Idle::Start => {}
                Idle::Quit => {
                    summary.quit = true;
                    break;
                }
                Idle::Signal => break,
            }
        }
        summary.refused = self.streams.refused;
        Ok(summary)
    }

    /// One episode: frames at fps until stop, quit, the device lost or `stop`; then the label
    /// grace after a stop.
    fn episode<'a>(
        &mut self,
        mut ep: EpisodeWriter<'a>,
        stop: &mut dyn FnMut() -> bool,
    ) -> Result<(EpisodeOutcome, EpisodeWriter<'a>)> {
        let period = self.period_ns();
        let stale = self.stale_ns();
        let mut label = Label::Unlabelled;
        self.streams.reset_missed();
        // Audio received before the start belongs to no episode.
        self.streams.audio.clear();
        self.streams.went_stale = false;
        let mut next = MonotonicClock::now().0 as i64;
        let mut teleop_bad_since: Option<i64> = None;
        let end = loop {
            self.streams.drain()?;
            for c in self.streams.audio.drain(..) {
                ep.push_audio(c.header.timestamp_ns as i64, AudioSamples::F32(c.samples()))?;
            }
            if stop() {
                break EpisodeEnd::Signal;
            }
            // Labels during the episode: the last press wins.
            while self.streams.take_event(teleop_event::SUCCESS) {
                label = Label::Success;
            }
            while self.streams.take_event(teleop_event::FAILURE) {
                label = Label::Failure;
            }
            if self.streams.take_event(teleop_event::QUIT) {
                break EpisodeEnd::Quit;
            }
            if self.streams.take_event(teleop_event::STOP) {
                break EpisodeEnd::Stopped;
            }
            // A start during an episode is ignored (it is already running).
            while self.streams.take_event(teleop_event::START) {}
            let now = MonotonicClock::now().0 as i64;
            // The teleop device: failed, or stale under a held dead-man, at once; no
            // TeleopState at all for more than stale_ns (awmd's teleop thread gone).
            let t = &self.streams.teleop;
            if t.newest.is_some_and(|t| t.failed()) || self.streams.went_stale {
                break EpisodeEnd::DeviceLost;
            }
            let bad = t.stale(now, stale);
            match (bad, teleop_bad_since) {
                (true, None) => teleop_bad_since = Some(now),
                (true, Some(t0)) if now - t0 > stale => break EpisodeEnd::DeviceLost,
                (false, _) => teleop_bad_since = None,
                _ => {}
            }
            if now >= next {
                let late = (now - next) / period;
                if late > 0 {
                    ep.note_dropped(Stream::Frames, late as u64);
                }
                next += (late + 1) * period;
                self.push_frame(&mut ep, now, stale)?;
            }
            let now = MonotonicClock::now().0 as i64;
            let wait = (next - now).clamp(0, 2_000_000);
            std::thread::sleep(Duration::from_nanos(wait as u64));
        };
        // Sequence gaps since the last frame.
        self.charge_missed(&mut ep);
        let mut start_next = false;
        if end == EpisodeEnd::Stopped {
            // The grace: a label press right after the stop labels this episode; a start, quit
            // or signal ends the grace at once.
            let deadline =
                MonotonicClock::now().0 as i64 + self.config.label_grace.as_nanos() as i64;
            while MonotonicClock::now().0 as i64 <= deadline {
                self.pump(Duration::from_millis(2), stop)?;
                self.streams.audio.clear();
                while self.streams.take_event(teleop_event::SUCCESS) {
                    label = Label::Success;
                }
                while self.streams.take_event(teleop_event::FAILURE) {
                    label = Label::Failure;
                }
                if self.streams.take_event(teleop_event::START) {
                    start_next = true;
                    break;
                }
                if self.streams.events[teleop_event::QUIT] > 0 || stop() {
                    break;
                }
            }
        }
        if end == EpisodeEnd::DeviceLost {
            tracing::warn!(
                target: "awm::record",
                "episode {}: the teleop device failed or went stale: finished as {}",
                ep.episode_index(),
                Label::DeviceLost.as_str()
            );
            label = Label::DeviceLost;
        }
        Ok((
            EpisodeOutcome {
                end,
                label,
                start_next,
            },
            ep,
        ))
    }

    /// Charges the sequence gaps seen so far to the episode.
    fn charge_missed(&mut self, ep: &mut EpisodeWriter<'_>) {
        let s = &mut self.streams;
        for (stream, missed) in [
            (Stream::Camera, &mut s.camera.missed),
            (Stream::ArmState, &mut s.arm.missed),
            (Stream::Teleop, &mut s.teleop.missed),
            (Stream::Executed, &mut s.twist.missed),
        ] {
            if *missed > 0 {
                ep.note_dropped(stream, *missed);
                *missed = 0;
            }
        }
        // Audio gaps are the writer's (push_audio lists them from the timestamps).
        s.audio_track.missed = 0;
    }

    /// One frame from the newest samples; a stream with nothing new for more than `stale` ns
    /// counts one loss.
    fn push_frame(&mut self, ep: &mut EpisodeWriter<'_>, now: i64, stale: i64) -> Result<()> {
        self.charge_missed(ep);
        let s = &self.streams;
        for (stream, is_stale) in [
            (Stream::Camera, s.camera.stale(now, stale)),
            (Stream::ArmState, s.arm.stale(now, stale)),
            (Stream::Teleop, s.teleop.stale(now, stale)),
            (Stream::Executed, s.twist.stale(now, stale)),
        ] {
            if is_stale {
                ep.note_dropped(stream, 1);
            }
        }
        let mut state = [0f32; 12];
        let mut arm_mode = 0;
        if let Some(a) = &s.arm.newest {
            let euler = awm_core::euler::quaternion_to_euler_xyz(a.orientation);
            for i in 0..3 {
                state[i] = a.position[i] as f32;
                state[3 + i] = euler[i].to_degrees() as f32;
                state[6 + i] = a.twist_linear[i] as f32;
                state[9 + i] = a.twist_angular[i] as f32;
            }
            arm_mode = i64::from(a.mode);
        }
        let mut action = [0f32; 6];
        if let Some(t) = &s.teleop.newest {
            ep.note_lag(t.lag_ms);
            for i in 0..3 {
                action[i] = t.linear[i] as f32;
                action[3 + i] = t.angular[i] as f32;
            }
        }
        let mut executed = [0f32; 6];
        if let Some(c) = &s.twist.newest {
            for i in 0..3 {
                executed[i] = c.linear[i] as f32;
                executed[3 + i] = c.angular[i] as f32;
            }
        }
        self.last_frame_ns = now;
        ep.push_frame(&FrameRow {
            monotonic_ns: now,
            state,
            action,
            executed,
            arm_mode,
            image_rgb: &s.pixels,
        })?;
        Ok(())
    }
}
