//! `awmd`'s sensor sources over iceoryx2 (`[audio] source = "ipc"`, `[camera] source = "ipc"`),
//! for a capture process or a simulated scene (`awm-water-scene`) in another process.
//!
//! * **Audio** ([`IpcAudioSource`]): an [`AudioSource`] like the WAV source. Its delivery thread
//!   (`awm-audio-ipc`) takes the [`AudioChunk`]s of `awm/audio` and pushes their samples into
//!   the same sample ring, stamped with the chunk's header timestamp (the capture time of its
//!   first sample); from there the front-end worker, resampler, fbank, normaliser and window are
//!   the ones every source feeds ([`crate::tick::audio_chain`]). A chunk with another sample
//!   rate or channel than configured is counted and dropped; an invalid one (NaN, bad count,
//!   schema) is counted and dropped; a sequence gap (or a sequence that restarts: a new
//!   publisher) is counted and reported to the ring as lost samples
//!   ([`RingProducer::report_lost`]), so the front end restarts its chain exactly as after a
//!   ring overrun. A silent publisher delivers nothing: the window stops filling (the loop's
//!   ticks skip while it fills, as with any source).
//! * **Camera** ([`IpcCamera`]): `awm/camera` frames through the same preprocessing and
//!   latest-frame handoff as the synthetic camera ([`crate::tick::publish_frame`]), stamped with
//!   the frame header's timestamp, so a tick pairs the frame with its audio window exactly as it
//!   does for the other sources. Frames must be RGB8 of exactly `camera.width × camera.height`
//!   (so the preprocessor never rebuilds its tables, i.e. never allocates); others, invalid
//!   frames and sequence gaps are counted.
//!
//! * **Publishing awmd's own sensors** ([`AudioTee`], [`CameraTee`], `[ipc] publish_sensors`):
//!   when awmd owns the microphone (ALSA device, WAV file) or the camera (synthetic, image files,
//!   V4L2), it publishes what it captured on the same services, `awm/audio` and `awm/camera`, so
//!   that a recorder or a viewer subscribes to one service whatever the source. The audio tee
//!   runs on the front-end thread (`awm-frontend`): every block the front end takes from the
//!   sample ring ([`awm_audio::frontend::InputBlock`]) goes into [`AudioChunk`]s of
//!   [`AUDIO_MAX_SAMPLES`] samples (the last before a gap may be shorter), timestamp = capture
//!   time of the chunk's first sample, sequence +1 per chunk, and +2 where samples were lost
//!   before it (the ring overran), so that a subscriber sees the loss as a sequence gap, exactly
//!   as [`ChunkSink`] reads one. The camera
//!   tee runs on the camera thread: each captured RGB8 frame, as captured (before the model's
//!   crop, resize and normalisation), with the source's timestamp and a sequence +1 per frame. A
//!   frame larger than [`CAMERA_MAX_BYTES`] (640×480 RGB8) cannot travel on `awm/camera`: the tee
//!   is not opened and awmd says so at start-up. Neither tee ever runs on `awm-loop` or
//!   `awm-streamer`; the services use safe overflow, so a slow subscriber never blocks a send,
//!   and with no subscriber at all (the service's subscriber count, read from its shared
//!   dynamic config) the tee skips the copy: an unwatched sensor costs that read. A source that is `ipc` is never republished (its publisher already is on the
//!   service). Send errors are counted ([`PublishStats`]), not logged.
//!
//! Both threads allocate nothing after start-up, take no lock and never call `tracing`: every
//! anomaly is an atomic counter ([`IpcAudioStats`], [`IpcCameraStats`]) that the supervisor
//! reports ([`SensorReporter`]). Each thread opens its own iceoryx2 node (`<ipc.node_name>-audio`,
//! `<ipc.node_name>-camera`; iceoryx2 ports are single-threaded) and reports whether that
//! worked before the daemon goes on, so a failure is a start-up error naming the service.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::Duration;

use awm_audio::AudioError;
use awm_audio::device::{DeviceCounts, DeviceStats};
use awm_audio::frontend::InputBlock;
use awm_audio::frontend::WorkerStats;
use awm_audio::ring::RingProducer;
use awm_audio::source::{AudioSource, EventSink, Ready, SourceHandle, SourceInfo, spawn_delivery};
use awm_camera::v4l2::V4l2Config;
use awm_camera::{
    CameraError, CameraSource, FrameMeta, FrameWriter, ImageSequenceConfig, Preprocessor,
    SourceSpec, SyntheticConfig, open_source,
};
use awm_core::{MonotonicClock, Timestamp};
use awm_ipc::{
    AUDIO_MAX_SAMPLES, AudioChunk, AwmNode, CAMERA_MAX_BYTES, CameraFrameHeader, IpcError,
    IpcSettings, PixelFormat, Svc, services,
};
use awm_rt::cells::SeqCell;
use iceoryx2::prelude::PortFactory as _;

use crate::config::CameraInput;
use crate::tick::publish_frame;

/// How long a sensor thread may take to open its node and subscriber.
const OPEN_TIMEOUT: Duration = Duration::from_secs(10);
/// Poll interval of the sensor threads when nothing is queued.
const POLL: Duration = Duration::from_millis(1);

fn load(a: &AtomicU64) -> u64 {
    a.load(Ordering::Relaxed)
}

fn bump(a: &AtomicU64, n: u64) {
    a.fetch_add(n, Ordering::Relaxed);
}

// ---------------------------------------------------------------------------------------------
// Audio

awm_core::counters! {
    /// Counters of an [`IpcAudioSource`] (shared with the supervisor).
    pub struct IpcAudioStats {
        /// Chunks pushed into the ring.
        pub chunks: u64,
        /// Samples the ring accepted.
        pub samples: u64,
        /// Chunks with another `sample_rate_hz` than `audio.sample_rate` (dropped).
        pub wrong_rate: u64,
        /// Chunks of another channel than `audio.channel` (dropped).
        pub other_channel: u64,
        /// Chunks that failed `AudioChunk::check` (dropped).
        pub invalid: u64,
        /// Sequence gaps or restarts (each restarts the front end's chain).
        pub gaps: u64,
        /// Samples missing at those gaps (from the timestamps), reported to the ring as lost.
        pub lost_samples: u64,
        /// Failed receives.
        pub receive_errors: u64,
    }
    /// A snapshot of [`IpcAudioStats`].
    pub struct IpcAudioCounts;
}

/// What the audio thread does with each received chunk: the rate / channel / sequence checks
/// and the push into the ring. Allocation-free.
#[derive(Debug)]
pub struct ChunkSink {
    ring: RingProducer,
    rate: u32,
    channel: u32,
    stats: Arc<IpcAudioStats>,
    /// Sequence and end time (ns) of the previous valid chunk.
    last: Option<(u64, u64)>,
}

impl ChunkSink {
    /// Chunks of `rate` Hz and `channel` go into `ring`.
    pub fn new(ring: RingProducer, rate: u32, channel: u32, stats: Arc<IpcAudioStats>) -> Self {
        Self {
            ring,
            rate,
            channel,
            stats,
            last: None,
        }
    }

    /// One receive result of `awm/audio`: a valid chunk is checked and pushed, an invalid one
    /// counted. Returns whether to keep receiving now (false: the queue is empty or failed).
    pub fn on_receive(&mut self, r: Result<Option<AudioChunk>, IpcError>) -> bool {
        match r {
            Ok(Some(c)) => {
                self.on_chunk(&c);
                true
            }
            Ok(None) => false,
            Err(IpcError::Receive { .. }) => {
                bump(&self.stats.receive_errors, 1);
                false
            }
            // Consumed but refused by `AudioChunk::check`.
            Err(_) => {
                bump(&self.stats.invalid, 1);
                true
            }
        }
    }

    /// A chunk that passed `AudioChunk::check`.
    pub fn on_chunk(&mut self, c: &AudioChunk) {
        let seq = c.header.sequence;
        let ts = c.header.timestamp_ns;
        let rate = u64::from(c.sample_rate_hz.max(1));
        let end = ts.saturating_add(c.count as u64 * 1_000_000_000 / rate);
        // The sequence is the publisher's, over all its chunks (whatever their channel).
        let gap = self.last.filter(|(s, _)| seq != s.wrapping_add(1));
        self.last = Some((seq, end));
        if c.sample_rate_hz != self.rate {
            bump(&self.stats.wrong_rate, 1);
            return;
        }
        if c.channel != self.channel {
            bump(&self.stats.other_channel, 1);
            return;
        }
        if let Some((_, prev_end)) = gap {
            let lost = ts.saturating_sub(prev_end) * u64::from(self.rate) / 1_000_000_000;
            bump(&self.stats.gaps, 1);
            bump(&self.stats.lost_samples, lost);
            self.ring.report_lost(lost);
        }
        let n = self.ring.push(c.samples(), Timestamp(ts));
        bump(&self.stats.chunks, 1);
        bump(&self.stats.samples, n as u64);
    }
}

/// `awm/audio` as an [`AudioSource`] (see the module documentation).
#[derive(Debug)]
pub struct IpcAudioSource {
    info: SourceInfo,
    settings: IpcSettings,
    node_name: String,
    channel: u32,
    stats: Arc<IpcAudioStats>,
}

impl IpcAudioSource {
    /// Chunks of `sample_rate` Hz, channel `channel`, on `awm/audio` of `settings`; the thread's
    /// node is `node_name`.
    pub fn new(settings: IpcSettings, node_name: &str, sample_rate: u32, channel: u32) -> Self {
        let service = settings.service_name(services::AUDIO.suffix);
        Self {
            info: SourceInfo {
                name: format!("ipc:{service}"),
                sample_rate,
                channels: 1,
                channel: u16::try_from(channel).unwrap_or(u16::MAX),
                format: "f32".into(),
            },
            settings,
            node_name: node_name.to_owned(),
            channel,
            stats: Arc::new(IpcAudioStats::default()),
        }
    }

    /// Its counters.
    pub fn stats(&self) -> Arc<IpcAudioStats> {
        self.stats.clone()
    }
}

impl AudioSource for IpcAudioSource {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn start(
        self: Box<Self>,
        ring: RingProducer,
        events: EventSink,
    ) -> Result<SourceHandle, AudioError> {
        let IpcAudioSource {
            info,
            settings,
            node_name,
            channel,
            stats,
        } = *self;
        let config = |why| AudioError::Config {
            what: "audio source",
            why,
        };
        let (name, rate) = (info.name.clone(), info.sample_rate);
        let body = move |ring, stop: Arc<AtomicBool>, ready: Ready| {
            let opened = AwmNode::open(&settings, &node_name).and_then(|node| {
                let sub = services::subscriber(&services::audio(&node)?)?;
                Ok((node, sub))
            });
            let (_node, sub) = match opened {
                Ok(x) => x,
                Err(e) => return ready.report(Err(config(format!("{name}: {e}")))),
            };
            ready.started(&events, &name);
            let mut sink = ChunkSink::new(ring, rate, channel, stats);
            while !stop.load(Ordering::Acquire) {
                while sink.on_receive(services::receive(&sub)) {}
                std::thread::sleep(POLL);
            }
        };
        spawn_delivery(
            &info,
            ring,
            "awm-audio-ipc",
            Some(OPEN_TIMEOUT),
            config,
            body,
        )
    }
}

// ---------------------------------------------------------------------------------------------
// Publishing awmd's own sensors (`[ipc] publish_sensors`)

awm_core::counters! {
    /// Counters of the sensor tees (shared with the supervisor's status line).
    pub struct PublishStats {
        /// `AudioChunk`s sent on `awm/audio`.
        pub audio_chunks: u64,
        /// Samples in them.
        pub audio_samples: u64,
        /// Places where input was lost before a chunk (the sequence skips one there).
        pub audio_gaps: u64,
        /// Frames sent on `awm/camera`.
        pub camera_frames: u64,
        /// Loans or sends that failed (the sample is dropped; the thread goes on).
        pub send_errors: u64,
    }
    /// A snapshot of [`PublishStats`].
    pub struct PublishCounts;
}

/// Where a tee publishes: the iceoryx2 root and namespace, its own node's name, its counters.
#[derive(Debug, Clone)]
pub struct TeeSpec {
    /// The iceoryx2 root and namespace.
    pub settings: IpcSettings,
    /// The publishing thread's own node.
    pub node_name: String,
    /// Counters.
    pub stats: Arc<PublishStats>,
}

type AudioPub = iceoryx2::port::publisher::Publisher<Svc, AudioChunk, ()>;
type CameraPub = iceoryx2::port::publisher::Publisher<Svc, [u8], CameraFrameHeader>;

/// Publishes the microphone's input blocks on `awm/audio` (create it on the front-end thread):
/// the samples are gathered into full chunks of [`AUDIO_MAX_SAMPLES`] (23 ms at 44.1 kHz), so
/// that the service's 64-chunk buffer holds 1.5 s for a subscriber; a chunk is sent early only
/// before a gap (and at the end, [`AudioTee::flush`]).
pub struct AudioTee {
    _node: AwmNode,
    service: services::Service<AudioChunk>,
    publisher: AudioPub,
    /// The chunk being filled (its header timestamp = its first sample's capture time).
    pending: AudioChunk,
    /// Sequence of the next chunk.
    seq: u64,
    ns_per_sample: f64,
    stats: Arc<PublishStats>,
}

impl std::fmt::Debug for AudioTee {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AudioTee")
            .field("rate", &self.pending.sample_rate_hz)
            .field("channel", &self.pending.channel)
            .field("seq", &self.seq)
            .finish_non_exhaustive()
    }
}

impl AudioTee {
    /// Opens `spec`'s node and a publisher on `awm/audio` for samples of `rate` Hz from input
    /// channel `channel`.
    pub fn open(spec: &TeeSpec, rate: u32, channel: u32) -> Result<Self, IpcError> {
        let node = AwmNode::open(&spec.settings, &spec.node_name)?;
        let service = services::audio(&node)?;
        let publisher = services::publisher(&service)?;
        let pending = AudioChunk::new(Timestamp(0), 0, rate, channel, &[])?;
        Ok(Self {
            _node: node,
            service,
            publisher,
            pending,
            seq: 0,
            ns_per_sample: 1e9 / f64::from(rate.max(1)),
            stats: spec.stats.clone(),
        })
    }

    /// Adds one input block; sends every chunk that became full.
    pub fn publish(&mut self, b: &InputBlock<'_>) {
        if b.after_gap && self.seq + u64::from(self.pending.count) > 0 {
            // Samples are missing before this block: what came before goes out as it is, and
            // the sequence skips one, the subscriber's sign of the hole (timestamps tell its
            // length).
            self.flush();
            self.seq += 1;
            bump(&self.stats.audio_gaps, 1);
        }
        let mut rest = b.samples;
        let mut offset = 0usize;
        while !rest.is_empty() {
            let have = self.pending.count as usize;
            if have == 0 {
                let ns = (offset as f64 * self.ns_per_sample).round() as u64;
                self.pending.header.timestamp_ns = b.timestamp.add_nanos(ns).0;
            }
            let take = rest.len().min(AUDIO_MAX_SAMPLES - have);
            self.pending.samples[have..have + take].copy_from_slice(&rest[..take]);
            self.pending.count += take as u32;
            rest = &rest[take..];
            offset += take;
            if self.pending.count as usize == AUDIO_MAX_SAMPLES {
                self.flush();
            }
        }
    }

    /// Sends the partly filled chunk, if any.
    pub fn flush(&mut self) {
        let n = self.pending.count;
        if n == 0 {
            return;
        }
        self.pending.header.sequence = self.seq;
        self.seq += 1;
        // Nobody subscribes: skip the copy (the sequence still counts the chunk).
        if self.service.dynamic_config().number_of_subscribers() == 0 {
            self.pending.count = 0;
            return;
        }
        match services::send(&self.publisher, self.pending) {
            Ok(()) => {
                bump(&self.stats.audio_chunks, 1);
                bump(&self.stats.audio_samples, u64::from(n));
            }
            Err(_) => bump(&self.stats.send_errors, 1),
        }
        self.pending.count = 0;
    }
}

impl Drop for AudioTee {
    fn drop(&mut self) {
        self.flush();
    }
}

/// Publishes the camera's captured frames on `awm/camera` (create it on the camera thread).
pub struct CameraTee {
    _node: AwmNode,
    service: services::CameraService,
    publisher: CameraPub,
    seq: u64,
    stats: Arc<PublishStats>,
}

impl std::fmt::Debug for CameraTee {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CameraTee")
            .field("seq", &self.seq)
            .finish_non_exhaustive()
    }
}

impl CameraTee {
    /// Opens `spec`'s node and a camera publisher (its samples preallocated).
    pub fn open(spec: &TeeSpec) -> Result<Self, IpcError> {
        let node = AwmNode::open(&spec.settings, &spec.node_name)?;
        let service = services::camera(&node)?;
        let publisher = services::camera_publisher(&service)?;
        Ok(Self {
            _node: node,
            service,
            publisher,
            seq: 0,
            stats: spec.stats.clone(),
        })
    }

    /// Publishes one tightly packed RGB8 frame of `meta.width × meta.height`.
    pub fn publish(&mut self, rgb: &[u8], meta: &FrameMeta) {
        let h = CameraFrameHeader::new(
            meta.ts,
            self.seq,
            meta.width,
            meta.height,
            PixelFormat::Rgb8,
        );
        self.seq += 1;
        // Nobody subscribes: skip the 900 KB copy (the sequence still counts the frame).
        if self.service.dynamic_config().number_of_subscribers() == 0 {
            return;
        }
        match services::send_camera_frame(&self.publisher, h, rgb) {
            Ok(()) => bump(&self.stats.camera_frames, 1),
            Err(_) => bump(&self.stats.send_errors, 1),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Camera

awm_core::counters! {
    /// Counters of an [`IpcCamera`] (shared with the supervisor).
    pub struct IpcCameraStats {
        /// Frames preprocessed into the handoff.
        pub frames: u64,
        /// Frames of another pixel format than RGB8 (dropped).
        pub wrong_format: u64,
        /// Frames of another size than `camera.width × camera.height` (dropped).
        pub wrong_size: u64,
        /// Frames that failed `CameraFrameHeader::check` (dropped).
        pub invalid: u64,
        /// Sequence gaps or restarts.
        pub gaps: u64,
        /// Frames the preprocessing refused.
        pub preprocess_errors: u64,
        /// Failed receives.
        pub receive_errors: u64,
    }
    /// A snapshot of [`IpcCameraStats`].
    pub struct IpcCameraCounts;
}

type CameraSub = iceoryx2::port::subscriber::Subscriber<Svc, [u8], CameraFrameHeader>;

/// The `awm/camera` subscriber of the camera thread (create it on that thread).
pub struct IpcCamera {
    _node: AwmNode,
    sub: CameraSub,
    width: u32,
    height: u32,
    /// Packed copy of a frame whose rows are padded (stride > width × 3).
    packed: Vec<u8>,
    delivered: u64,
    last_seq: Option<u64>,
    stats: Arc<IpcCameraStats>,
}

impl std::fmt::Debug for IpcCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IpcCamera")
            .field("width", &self.width)
            .field("height", &self.height)
            .field("delivered", &self.delivered)
            .finish_non_exhaustive()
    }
}

impl IpcCamera {
    /// Opens node `node_name` and a subscriber of `awm/camera` for RGB8 frames of
    /// `width × height`.
    pub fn open(
        settings: &IpcSettings,
        node_name: &str,
        width: u32,
        height: u32,
        stats: Arc<IpcCameraStats>,
    ) -> Result<Self, IpcError> {
        let node = AwmNode::open(settings, node_name)?;
        let sub = services::camera_subscriber(&services::camera(&node)?)?;
        Ok(Self {
            _node: node,
            sub,
            width,
            height,
            packed: vec![0; width as usize * height as usize * 3],
            delivered: 0,
            last_seq: None,
            stats,
        })
    }

    /// Takes every queued frame, checks it and preprocesses the good ones into `tx`; returns how
    /// many were handed over. Allocation-free (the preprocessor sees one frame size only).
    pub fn poll(
        &mut self,
        pre: &mut Preprocessor,
        tensor: &mut [f32],
        tx: &mut FrameWriter,
    ) -> u64 {
        let mut handed = 0;
        loop {
            let sample = match self.sub.receive() {
                Ok(Some(s)) => s,
                Ok(None) => break,
                Err(_) => {
                    bump(&self.stats.receive_errors, 1);
                    break;
                }
            };
            let h = *sample.user_header();
            let px = sample.payload();
            if h.check(px.len()).is_err() {
                bump(&self.stats.invalid, 1);
                continue;
            }
            let seq = h.header.sequence;
            if self.last_seq.is_some_and(|s| seq != s.wrapping_add(1)) {
                bump(&self.stats.gaps, 1);
            }
            self.last_seq = Some(seq);
            if h.format() != Some(PixelFormat::Rgb8) {
                bump(&self.stats.wrong_format, 1);
                continue;
            }
            if (h.width, h.height) != (self.width, self.height) {
                bump(&self.stats.wrong_size, 1);
                continue;
            }
            let row = self.width as usize * 3;
            let stride = h.stride as usize;
            let rgb: &[u8] = if stride == row {
                px
            } else {
                for (dst, src) in self.packed.chunks_exact_mut(row).zip(px.chunks(stride)) {
                    dst.copy_from_slice(&src[..row]);
                }
                &self.packed
            };
            let meta = FrameMeta {
                ts: Timestamp(h.header.timestamp_ns),
                seq: self.delivered,
                width: self.width,
                height: self.height,
            };
            match publish_frame(pre, tensor, tx, rgb, meta) {
                Ok(()) => {
                    self.delivered += 1;
                    handed += 1;
                    bump(&self.stats.frames, 1);
                }
                Err(_) => bump(&self.stats.preprocess_errors, 1),
            }
        }
        handed
    }
}

/// Which camera the camera thread runs (opened on that thread).
#[derive(Debug, Clone)]
pub enum CameraSpec {
    /// A [`CameraSource`]: the synthetic pattern, image files or a V4L2 node
    /// ([`CameraInput`] other than `Ipc`).
    Source(CameraInput),
    /// `awm/camera` RGB8 frames of `width × height`.
    Ipc {
        /// The iceoryx2 root and namespace.
        settings: IpcSettings,
        /// The thread's own node.
        node_name: String,
        /// Frame width every frame must have.
        width: u32,
        /// Frame height every frame must have.
        height: u32,
        /// The IPC-specific counters.
        stats: Arc<IpcCameraStats>,
    },
}

/// Counters of the camera thread, whatever its source (shared with the supervisor).
#[derive(Debug, Default)]
pub struct CameraStats {
    /// Frames handed to the loop.
    pub frames: AtomicU64,
    /// Errors of the source or the preprocessing (the thread goes on).
    pub errors: AtomicU64,
    /// A finite source (images with `looped = false`) delivered its last frame.
    pub ended: AtomicBool,
    /// The newest error's text (written with `try_lock`: the camera thread never waits).
    last_error: std::sync::Mutex<String>,
}

impl CameraStats {
    /// The newest error's text (empty before the first).
    pub fn last_error(&self) -> String {
        self.last_error
            .lock()
            .map(|s| s.clone())
            .unwrap_or_default()
    }

    fn error(&self, e: &CameraError) {
        bump(&self.errors, 1);
        if let Ok(mut s) = self.last_error.try_lock() {
            use std::fmt::Write as _;
            s.clear();
            let _ = write!(s, "{e}");
        }
    }
}

/// What the camera thread pumps: a [`CameraSource`] or the IPC subscriber.
enum Pump {
    Source {
        source: Box<dyn CameraSource>,
        rgb: Vec<u8>,
        tee: Option<CameraTee>,
    },
    Ipc(IpcCamera),
}

impl Pump {
    fn open(spec: CameraSpec, tee: Option<TeeSpec>) -> Result<(Self, u32, u32), String> {
        match spec {
            CameraSpec::Ipc {
                settings,
                node_name,
                width,
                height,
                stats,
            } => {
                let service = settings.service_name(services::CAMERA.suffix);
                let cam = IpcCamera::open(&settings, &node_name, width, height, stats)
                    .map_err(|e| format!("ipc:{service}: {e}"))?;
                Ok((Pump::Ipc(cam), width, height))
            }
            CameraSpec::Source(input) => {
                let spec = source_spec(&input)?;
                let source = open_source(&spec).map_err(|e| match &input {
                    CameraInput::V4l2 { path, .. } => {
                        format!("camera.path {}: {e}", path.display())
                    }
                    CameraInput::Images { path, .. } => {
                        format!("camera.path {}: {e}", path.display())
                    }
                    _ => e.to_string(),
                })?;
                let info = source.info();
                let (w, h) = (info.width, info.height);
                let rgb = vec![0; info.rgb_len()];
                let tee = match tee {
                    Some(_) if info.rgb_len() > CAMERA_MAX_BYTES => {
                        tracing::warn!(
                            "camera: {w}×{h} RGB8 frames ({} bytes) are larger than awm/camera                              carries ({CAMERA_MAX_BYTES} bytes, 640×480): they are not published                              (ipc.publish_sensors)",
                            info.rgb_len()
                        );
                        None
                    }
                    Some(t) => {
                        let service = t.settings.service_name(services::CAMERA.suffix);
                        Some(
                            CameraTee::open(&t)
                                .map_err(|e| format!("publishing on {service}: {e}"))?,
                        )
                    }
                    None => None,
                };
                Ok((Pump::Source { source, rgb, tee }, w, h))
            }
        }
    }

    /// Waits briefly for frames and hands them over; the frames handed over.
    fn pump(
        &mut self,
        pre: &mut Preprocessor,
        tensor: &mut [f32],
        tx: &mut FrameWriter,
    ) -> Result<u64, CameraError> {
        match self {
            Pump::Ipc(cam) => {
                let n = cam.poll(pre, tensor, tx);
                std::thread::sleep(POLL);
                Ok(n)
            }
            Pump::Source { source, rgb, tee } => {
                match source.next_frame(&MonotonicClock, Duration::from_millis(100), rgb)? {
                    Some(meta) => {
                        if let Some(t) = tee {
                            t.publish(rgb, &meta);
                        }
                        publish_frame(pre, tensor, tx, rgb, meta)?;
                        Ok(1)
                    }
                    None => Ok(0),
                }
            }
        }
    }
}

/// The camera source `input` as `awm_camera` opens it.
pub fn source_spec(input: &CameraInput) -> Result<SourceSpec, String> {
    Ok(match input {
        CameraInput::Synthetic { width, height, fps } => SourceSpec::Synthetic(SyntheticConfig {
            width: *width,
            height: *height,
            fps: *fps,
        }),
        CameraInput::Images { path, fps, looped } => SourceSpec::Images {
            path: path.clone(),
            config: ImageSequenceConfig {
                fps: *fps,
                looped: *looped,
            },
        },
        CameraInput::V4l2 {
            path,
            format,
            width,
            height,
            fps,
        } => SourceSpec::V4l2(V4l2Config {
            path: path.clone(),
            width: *width,
            height: *height,
            format: *format,
            fps: Some(fps.round().max(1.0) as u32),
            ..V4l2Config::default()
        }),
        CameraInput::Ipc { .. } => {
            return Err("an IPC camera is not a CameraSource (CameraSpec::Ipc)".into());
        }
    })
}

/// Spawns the camera thread `awm-camera`, the one camera path of awmd for every source: it
/// opens `spec` there (an IPC subscriber must live on its thread; a V4L2 node is opened where
/// it is read), prepares the preprocessing tables for the source's one frame size, reports
/// whether that worked (an error names the device path, the files or the service), then hands
/// every frame through the same preprocessing and latest-frame handoff until `stop` says so.
/// Source errors are counted in `stats` (the supervisor warns); a finite source's end sets
/// `stats.ended` and the thread idles: its frames go stale and the ticks skip. With `tee`, a
/// source that is not IPC also publishes each captured frame on `awm/camera` ([`CameraTee`]).
pub fn spawn_camera(
    spec: CameraSpec,
    tee: Option<TeeSpec>,
    stats: Arc<CameraStats>,
    mut pre: Preprocessor,
    mut tensor: Vec<f32>,
    mut tx: FrameWriter,
    stop: impl Fn() -> bool + Send + 'static,
) -> Result<JoinHandle<()>, String> {
    let (ready_tx, ready_rx) = mpsc::sync_channel::<Result<(), String>>(1);
    let thread = std::thread::Builder::new()
        .name("awm-camera".into())
        .spawn(move || {
            let (mut pump, w, h) = match Pump::open(spec, tee) {
                Ok(x) => x,
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            // The preprocessing tables for the one frame size, before the loop.
            if let Err(e) = pre.prepare(w, h) {
                let _ = ready_tx.send(Err(format!("{w}×{h} frames: {e}")));
                return;
            }
            let _ = ready_tx.send(Ok(()));
            while !stop() {
                if stats.ended.load(Ordering::Relaxed) {
                    std::thread::sleep(Duration::from_millis(20));
                    continue;
                }
                match pump.pump(&mut pre, &mut tensor, &mut tx) {
                    Ok(n) => bump(&stats.frames, n),
                    Err(CameraError::EndOfStream { .. }) => {
                        stats.ended.store(true, Ordering::Relaxed);
                    }
                    Err(e) => {
                        stats.error(&e);
                        std::thread::sleep(Duration::from_millis(100));
                    }
                }
            }
        })
        .map_err(|e| format!("spawning awm-camera: {e}"))?;
    match ready_rx.recv_timeout(OPEN_TIMEOUT) {
        Ok(Ok(())) => Ok(thread),
        Ok(Err(e)) => {
            let _ = thread.join();
            Err(e)
        }
        Err(_) => Err(format!(
            "the camera thread did not open its source within {OPEN_TIMEOUT:?}"
        )),
    }
}

// ---------------------------------------------------------------------------------------------
// The audio front end's counters (front-end thread → supervisor)

/// FNV-1a (64 bit) over the bits of every frame since the chain's last (re)start, in order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FeatureDigest {
    /// Frames hashed.
    pub frames: u64,
    /// The hash.
    pub hash: u64,
}

impl Default for FeatureDigest {
    fn default() -> Self {
        Self {
            frames: 0,
            hash: FNV_OFFSET,
        }
    }
}

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;

impl FeatureDigest {
    /// Adds frame `index` (index 0 starts over: a new chain).
    pub fn add(&mut self, index: u64, frame: &[f32]) {
        if index == 0 {
            *self = Self::default();
        }
        for v in frame {
            for b in v.to_bits().to_le_bytes() {
                self.hash = (self.hash ^ u64::from(b)).wrapping_mul(FNV_PRIME);
            }
        }
        self.frames += 1;
    }

    /// The digest of `frames` (row-major, `bins` values each) from index 0.
    pub fn of(frames: &[f32], bins: usize) -> Self {
        let mut d = Self::default();
        for (i, f) in frames.chunks_exact(bins.max(1)).enumerate() {
            d.add(i as u64, f);
        }
        d
    }
}

impl std::fmt::Display for FeatureDigest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{:016x}", self.frames, self.hash)
    }
}

/// What the front-end thread publishes after each poll: the worker's counters
/// ([`WorkerStats`]) and the digest of the features since the chain's last restart, as one
/// consistent snapshot in a [`SeqCell`] (awm-rt's, model-checked with loom).
#[derive(Debug)]
pub struct AudioFrontStats {
    cell: SeqCell,
}

/// Words of an [`AudioFrontStats`] snapshot: ten counters, then the digest's frames and hash.
const FRONT_WORDS: usize = 12;

impl Default for AudioFrontStats {
    fn default() -> Self {
        let cell = SeqCell::new(FRONT_WORDS);
        // All zero (0 frames, digest hash 0) until the first publish.
        cell.write([0; FRONT_WORDS]);
        Self { cell }
    }
}

impl AudioFrontStats {
    /// Publishes the worker's counters and the digest (front-end thread; atomics only).
    pub fn publish(&self, w: &WorkerStats, d: &FeatureDigest) {
        self.cell.write([
            w.frames,
            w.gaps,
            w.dropped_samples,
            w.nonfinite_samples,
            w.bad_frames,
            w.disowned,
            w.silence_episodes,
            w.clip_episodes,
            u64::from(w.silent_now),
            u64::from(w.clipping_now),
            d.frames,
            d.hash,
        ]);
    }

    /// The newest snapshot (the supervisor's; retries while a write is in progress).
    fn snapshot(&self) -> [u64; FRONT_WORDS] {
        let mut w = [0u64; FRONT_WORDS];
        while self.cell.read(0, &mut w).is_none() {
            std::hint::spin_loop();
        }
        w
    }

    /// The counters now.
    pub fn counts(&self) -> WorkerStats {
        let w = self.snapshot();
        WorkerStats {
            frames: w[0],
            gaps: w[1],
            dropped_samples: w[2],
            nonfinite_samples: w[3],
            bad_frames: w[4],
            disowned: w[5],
            silence_episodes: w[6],
            clip_episodes: w[7],
            silent_now: w[8] != 0,
            clipping_now: w[9] != 0,
        }
    }

    /// The newest published digest.
    pub fn digest(&self) -> FeatureDigest {
        let w = self.snapshot();
        FeatureDigest {
            frames: w[10],
            hash: w[11],
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Reporting (supervisor thread)

/// Logs the IPC sensors' counters from the supervisor: a warning whenever an anomaly counter
/// grew since the last call, and the totals at the end.
#[derive(Debug, Default)]
pub struct SensorReporter {
    audio: Option<(Arc<IpcAudioStats>, IpcAudioCounts)>,
    camera: Option<(Arc<IpcCameraStats>, IpcCameraCounts)>,
    front: Option<(Arc<AudioFrontStats>, WorkerStats)>,
    device: Option<(Arc<DeviceStats>, DeviceCounts)>,
    /// The camera thread's counters, its frame count at the last change and when that was.
    cam_thread: Option<(Arc<CameraStats>, u64, u64, std::time::Instant, bool)>,
    /// The sensor tees' counters and their send errors at the last report.
    publish: Option<(Arc<PublishStats>, u64)>,
}

impl SensorReporter {
    /// Watches `audio` and `camera` (either may be absent: that source is not IPC).
    pub fn new(audio: Option<Arc<IpcAudioStats>>, camera: Option<Arc<IpcCameraStats>>) -> Self {
        Self {
            audio: audio.map(|a| (a, IpcAudioCounts::default())),
            camera: camera.map(|c| (c, IpcCameraCounts::default())),
            ..Self::default()
        }
    }

    /// Also watches the audio front end (non-finite samples, bad frames, silence, clipping).
    pub fn with_front_end(mut self, front: Arc<AudioFrontStats>) -> Self {
        self.front = Some((front, WorkerStats::default()));
        self
    }

    /// Also watches an ALSA capture device (stream errors, xruns, runaway frames, reopens).
    pub fn with_device(mut self, device: Option<Arc<DeviceStats>>) -> Self {
        self.device = device.map(|d| (d, DeviceCounts::default()));
        self
    }

    /// Also watches the camera thread (errors, end of a finite source, a stall).
    pub fn with_camera(mut self, camera: Arc<CameraStats>) -> Self {
        self.cam_thread = Some((camera, 0, 0, std::time::Instant::now(), false));
        self
    }

    /// Also reports the sensor tees (`[ipc] publish_sensors`).
    pub fn with_publish(mut self, publish: Option<Arc<PublishStats>>) -> Self {
        self.publish = publish.map(|p| (p, 0));
        self
    }

    /// The audio fields of the status line: `features=N/digest` (frames since the chain's last
    /// restart and their FNV-1a digest), the device's frames and state.
    pub fn status_fields(&self) -> String {
        let mut out = String::new();
        if let Some((f, _)) = &self.front {
            let c = f.counts();
            out.push_str(&format!(
                " audio_frames={} features={} nonfinite_samples={} bad_audio_frames={}",
                c.frames,
                f.digest(),
                c.nonfinite_samples,
                c.bad_frames
            ));
        }
        if let Some((d, _)) = &self.device {
            let c = d.counts();
            out.push_str(&format!(
                " device_frames={} device_opens={} device_errors={} xruns={} streaming={}",
                c.frames, c.opens, c.stream_errors, c.xruns, c.streaming
            ));
        }
        if let Some((c, ..)) = &self.cam_thread {
            out.push_str(&format!(
                " camera_frames={} camera_errors={}",
                load(&c.frames),
                load(&c.errors)
            ));
        }
        if let Some((p, _)) = &self.publish {
            let c = p.counts();
            out.push_str(&format!(
                " published_audio_chunks={} published_audio_gaps={} published_camera_frames={} \
                 publish_errors={}",
                c.audio_chunks, c.audio_gaps, c.camera_frames, c.send_errors
            ));
        }
        out
    }

    /// Warns about anomalies since the last call.
    pub fn check(&mut self) {
        if let Some((stats, last)) = &mut self.publish {
            let now = stats.counts();
            if now.send_errors > *last {
                tracing::warn!("publishing the sensors: sends failed: {now}");
            }
            *last = now.send_errors;
        }
        if let Some((stats, last)) = &mut self.front {
            let now = stats.counts();
            if now.nonfinite_samples > last.nonfinite_samples {
                tracing::warn!(
                    "microphone: {} non-finite (NaN/Inf) samples since the last report; the \
                     windows holding their frames are not given to the models: {now}",
                    now.nonfinite_samples - last.nonfinite_samples
                );
            }
            if now.disowned > last.disowned {
                tracing::warn!("microphone: the source disowned its recent samples: {now}");
            }
            if now.silence_episodes > last.silence_episodes {
                tracing::warn!("microphone: silent for longer than audio.silence_max_s: {now}");
            }
            if now.clip_episodes > last.clip_episodes {
                tracing::warn!("microphone: clipping for longer than audio.clip_max_s: {now}");
            }
            *last = now;
        }
        if let Some((stats, last)) = &mut self.device {
            let now = stats.counts();
            if now.stream_errors > last.stream_errors
                || now.xruns > last.xruns
                || now.runaway_frames > last.runaway_frames
            {
                tracing::warn!("audio device: stream errors, xruns or runaway frames: {now}");
            }
            if now.opens > last.opens && last.opens > 0 {
                tracing::info!("audio device: reopened: {now}");
            }
            *last = now;
        }
        if let Some((stats, errors, frames, since, stalled)) = &mut self.cam_thread {
            let e = load(&stats.errors);
            if e > *errors {
                tracing::warn!(
                    "camera: {} source error(s) since the last report ({e} in all); the newest: {}",
                    e - *errors,
                    stats.last_error()
                );
                *errors = e;
            }
            let f = load(&stats.frames);
            if f != *frames {
                if *stalled {
                    tracing::info!("camera: delivering again ({f} frames)");
                }
                *frames = f;
                *since = std::time::Instant::now();
                *stalled = false;
            } else if !*stalled && since.elapsed() >= Duration::from_secs(1) {
                *stalled = true;
                if stats.ended.load(Ordering::Relaxed) {
                    tracing::warn!(
                        "camera: the image sequence ended (looped = false) after {f} frames; \
                         its frames go stale and the ticks skip"
                    );
                } else {
                    tracing::warn!(
                        "camera: no frame for 1 s ({f} so far); its frames go stale and the ticks \
                         skip"
                    );
                }
            }
        }
        if let Some((stats, last)) = &mut self.audio {
            let now = stats.counts();
            let bad = |c: &IpcAudioCounts| {
                c.wrong_rate + c.other_channel + c.invalid + c.gaps + c.receive_errors
            };
            if bad(&now) > bad(last) {
                tracing::warn!("ipc audio: chunks refused or missing: {now}");
            }
            *last = now;
        }
        if let Some((stats, last)) = &mut self.camera {
            let now = stats.counts();
            let bad = |c: &IpcCameraCounts| {
                c.wrong_format
                    + c.wrong_size
                    + c.invalid
                    + c.gaps
                    + c.preprocess_errors
                    + c.receive_errors
            };
            if bad(&now) > bad(last) {
                tracing::warn!("ipc camera: frames refused or missing: {now}");
            }
            *last = now;
        }
    }

    /// Logs the totals.
    pub fn totals(&self) {
        if let Some((stats, _)) = &self.front {
            tracing::info!("audio front end totals: {}", stats.counts());
        }
        if let Some((stats, _)) = &self.device {
            tracing::info!("audio device totals: {}", stats.counts());
        }
        if let Some((stats, _)) = &self.audio {
            tracing::info!("ipc audio totals: {}", stats.counts());
        }
        if let Some((stats, _)) = &self.camera {
            tracing::info!("ipc camera totals: {}", stats.counts());
        }
        if let Some((stats, _)) = &self.publish {
            tracing::info!("published sensor totals: {}", stats.counts());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use awm_audio::ring::sample_ring;

    fn chunk(seq: u64, ts_ns: u64, rate: u32, channel: u32, n: usize) -> AudioChunk {
        let s: Vec<f32> = (0..n).map(|i| (seq as f32) + i as f32 * 1e-4).collect();
        AudioChunk::new(Timestamp(ts_ns), seq, rate, channel, &s).unwrap()
    }

    #[test]
    fn the_front_end_snapshot_returns_what_was_published() {
        let f = AudioFrontStats::default();
        assert_eq!(f.counts(), WorkerStats::default());
        assert_eq!((f.digest().frames, f.digest().hash), (0, 0));
        let w = WorkerStats {
            frames: 1,
            gaps: 2,
            dropped_samples: 3,
            nonfinite_samples: 4,
            bad_frames: 5,
            disowned: 6,
            silence_episodes: 7,
            clip_episodes: 8,
            silent_now: true,
            clipping_now: false,
        };
        let d = FeatureDigest {
            frames: 9,
            hash: 0xfeed_beef,
        };
        f.publish(&w, &d);
        assert_eq!(f.counts(), w);
        assert_eq!((f.digest().frames, f.digest().hash), (9, 0xfeed_beef));
        assert_eq!(
            w.to_string(),
            "frames=1 gaps=2 dropped_samples=3 nonfinite_samples=4 bad_frames=5 disowned=6 \
             silence_episodes=7 clip_episodes=8 silent_now=true clipping_now=false"
        );
    }

    #[test]
    fn the_sink_pushes_good_chunks_and_counts_the_rest() {
        let (tx, mut rx) = sample_ring(1 << 14, 44_100);
        let stats = Arc::new(IpcAudioStats::default());
        let mut sink = ChunkSink::new(tx, 44_100, 0, stats.clone());
        // 441 samples = 10 ms per chunk.
        sink.on_chunk(&chunk(0, 1_000_000_000, 44_100, 0, 441));
        sink.on_chunk(&chunk(1, 1_010_000_000, 44_100, 0, 441));
        sink.on_chunk(&chunk(2, 1_020_000_000, 48_000, 0, 480)); // wrong rate
        sink.on_chunk(&chunk(3, 1_020_000_000, 44_100, 1, 441)); // other channel
        let c = stats.counts();
        assert_eq!(
            (c.chunks, c.samples, c.wrong_rate, c.other_channel),
            (2, 882, 1, 1)
        );
        assert_eq!((c.gaps, c.lost_samples), (0, 0));
        let mut out = vec![0.0; 2000];
        let (n, first) = rx.pop(&mut out);
        assert_eq!((n, first), (882, 0));
        assert_eq!(out[0], 0.0);
        assert_eq!(out[441], 1.0);
        // Sample 441 is stamped with the second chunk's header time.
        assert_eq!(rx.timestamp_of(441), Timestamp(1_010_000_000));
        assert_eq!(rx.overruns().events, 0);
        // Two chunks (seq 4, 5) lost: a gap of 882 samples, reported to the ring.
        sink.on_chunk(&chunk(6, 1_050_000_000, 44_100, 0, 441));
        let c = stats.counts();
        assert_eq!((c.chunks, c.gaps, c.lost_samples), (3, 1, 882));
        assert_eq!(rx.overruns().events, 1);
        assert_eq!(rx.timestamp_of(882), Timestamp(1_050_000_000));
        // A publisher restart (sequence back to 0) is a gap too.
        sink.on_chunk(&chunk(0, 2_000_000_000, 44_100, 0, 441));
        assert_eq!(stats.counts().gaps, 2);
        // Receive results: empty queue stops, an invalid chunk is counted and receiving goes on.
        assert!(!sink.on_receive(Ok(None)));
        let invalid = Err(IpcError::Invalid {
            message: "AudioChunk",
            field: "sample_rate_hz",
            why: "is zero",
        });
        assert!(sink.on_receive(invalid));
        assert_eq!(stats.counts().invalid, 1);
        assert!(sink.on_receive(Ok(Some(chunk(1, 2_010_000_000, 44_100, 0, 10)))));
        assert_eq!(stats.counts().chunks, 5);
    }
}
