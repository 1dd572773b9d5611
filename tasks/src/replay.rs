//! Replay of a recorded episode (an `awm-record` dataset, `awm record`) as a virtual-time
//! [`World`]: the daemon's own front end, tick and streamer see the episode's microphone, camera
//! and arm state, and what the models command is compared with what was recorded (`awm replay`).
//!
//! It lives here, not in `awm-record`, because it is a [`World`] of awmd's virtual time: the
//! dataset crate stays free of the daemon (the recorder links it), and this crate already holds
//! the other worlds (the water scene) and the `awm` tool.
//!
//! What the world plays, with virtual time `t` equal to the recording's `CLOCK_MONOTONIC` (the
//! run starts at frame 0's `awm.monotonic_ns`, see [`Episode::start`]):
//!
//! * **audio**: the episode's WAV at its own rate (the front end resamples it as it does a live
//!   microphone). Virtual sample `i` is the microphone sample captured at `start + i / rate`:
//!   WAV sample `k` lies at `first_sample_ns + (k + missing samples before k) / rate`, rounded
//!   to the nearest sample. **A counted gap replays as silence** (zeros for its missing samples),
//!   so every later sample keeps its recorded time; so does anything before the WAV's first
//!   sample or after its last. (Live, a gap also resets the front end; a [`World`] cannot signal
//!   one, so the few frames around a gap can differ from what awmd computed live: the replay
//!   reports the gaps it filled.) i16 WAVs are scaled to full scale `[-1, 1)` as the device
//!   source does; of a multichannel WAV the configured `audio.channel` is played.
//! * **camera**: frame `k` of the episode is captured at `start + k / fps` (the camera period is
//!   `1 / fps`, the dataset's nominal rate); asked for a frame past the last, the last.
//! * **arm state**: at a streamer cycle `t`, the newest recorded `observation.state` whose
//!   `awm.monotonic_ns` is at or before `t`, stamped with that time (a new one only when a newer
//!   frame is due; the last one stays otherwise, as with a 20 Hz arm driver).
//! * **commands**: collected ([`ReplayWorld::commands`]).
//!
//! The replay ends at the episode's last frame: `floor((last − start) / period)` ticks.
//! [`compare`] then takes, at each frame's time, the newest replayed command (zero before the
//! first) against the frame's recorded `awm.executed_twist` and `action`.

use std::path::{Path, PathBuf};
use std::time::Duration;

use awm_core::Timestamp;
use awm_core::euler::euler_xyz_to_quaternion;
use awm_daemon::virtual_time::{World, WorldError};
use awm_ipc::{ArmMode, ArmState, MessageKind, MsgHeader, TwistCommand};
use awm_record::layout::{EPISODES_PATH, INFO_PATH};
use awm_record::{DatasetReader, FrameRecord, RecordError, SampleFormat, decode_png};
use serde::Serialize;

/// Why an episode cannot be replayed (every variant names the file, and the field where one
/// applies).
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The dataset could not be read.
    #[error("{0}")]
    Record(#[from] RecordError),
    /// The episode asked for is not in the dataset.
    #[error("{path}: episode {episode}: the dataset has {count} episodes{}", range(*count))]
    NoEpisode {
        /// The episodes table.
        path: PathBuf,
        /// The episode asked for.
        episode: u64,
        /// Episodes in the dataset.
        count: u64,
    },
    /// The recording does not fit the model bundle or the front end.
    #[error("{path}: field `{field}`: {message}")]
    Mismatch {
        /// The file holding the field.
        path: PathBuf,
        /// The field.
        field: String,
        /// Why it does not fit.
        message: String,
    },
}

fn range(count: u64) -> String {
    match count {
        0 => String::new(),
        n => format!(" (0..={})", n - 1),
    }
}

fn mismatch(path: impl Into<PathBuf>, field: &str, message: String) -> ReplayError {
    ReplayError::Mismatch {
        path: path.into(),
        field: field.into(),
        message,
    }
}

/// What the model bundle needs of a recording (its `manifest.json`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BundleNeeds {
    /// The bundle's `manifest.json`.
    pub manifest: PathBuf,
    /// `camera.frame_size`: the square image size the models were trained on, if declared.
    pub frame_size: Option<u32>,
}

impl BundleNeeds {
    /// Reads `BUNDLE/manifest.json`.
    pub fn of_bundle(bundle: &Path) -> Result<Self, ReplayError> {
        let manifest = bundle.join("manifest.json");
        let text = std::fs::read_to_string(&manifest).map_err(|e| RecordError::Io {
            path: manifest.clone(),
            op: "read".into(),
            source: e,
        })?;
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|source| RecordError::Json {
                path: manifest.clone(),
                source,
            })?;
        let frame_size = match v.pointer("/camera/frame_size") {
            None | Some(serde_json::Value::Null) => None,
            Some(s) => Some(
                s.as_u64()
                    .and_then(|n| u32::try_from(n).ok())
                    .filter(|n| *n > 0)
                    .ok_or_else(|| {
                        mismatch(
                            &manifest,
                            "camera.frame_size",
                            format!("{s}: expected a positive integer"),
                        )
                    })?,
            ),
        };
        Ok(Self {
            manifest,
            frame_size,
        })
    }
}

/// One recorded episode, loaded for replay.
#[derive(Debug, Clone)]
pub struct Episode {
    /// Its index in the dataset.
    pub index: u64,
    /// Its data file.
    pub data_path: PathBuf,
    /// The dataset's `fps`.
    pub fps: u32,
    /// Image size.
    pub width: u32,
    /// Image size.
    pub height: u32,
    /// Its frames, with their PNG images.
    pub frames: Vec<FrameRecord>,
    /// The WAV's rate, Hz.
    pub audio_rate: u32,
    /// The microphone on the virtual timeline: sample `i` at `start + i / audio_rate`.
    pub audio: Vec<f32>,
    /// Gaps of the WAV replayed as silence.
    pub gaps: usize,
    /// Samples of those gaps.
    pub gap_samples: u64,
}

impl Episode {
    /// Reads episode `e` of the dataset at `dir`, checking first that it fits `needs` and the
    /// front end (audio present, at a rate the front end resamples from, channel `channel`
    /// there, images of the bundle's size); nothing is read beyond the tables if not.
    pub fn load(
        dir: &Path,
        e: u64,
        needs: &BundleNeeds,
        channel: u16,
    ) -> Result<Self, ReplayError> {
        let ds = DatasetReader::open(dir)?;
        let info = ds.info();
        let info_path = dir.join(INFO_PATH);
        let ep_path = dir.join(EPISODES_PATH);
        let count = ds.episodes().len() as u64;
        let Some(meta) = ds.episodes().get(e as usize) else {
            return Err(ReplayError::NoEpisode {
                path: ep_path,
                episode: e,
                count,
            });
        };
        let (w, h) = (info.awm.image_width, info.awm.image_height);
        if let Some(fs) = needs.frame_size
            && (w, h) != (fs, fs)
        {
            return Err(mismatch(
                &info_path,
                "awm.image_width/awm.image_height",
                format!(
                    "{w}×{h}, but {} has camera.frame_size {fs} (the images the models were \
                     trained on: {fs}×{fs})",
                    needs.manifest.display()
                ),
            ));
        }
        if info.fps == 0 {
            return Err(mismatch(&info_path, "fps", "0".into()));
        }
        let Some(audio_info) = info.awm.audio.as_ref() else {
            return Err(mismatch(
                &info_path,
                "awm.audio",
                "missing: the dataset has no microphone, and the models' audio encoder needs one"
                    .into(),
            ));
        };
        let Some(ep_audio) = meta.audio.as_ref() else {
            return Err(mismatch(
                &ep_path,
                "awm/audio/path",
                format!("row {e}: the episode has no audio"),
            ));
        };
        let rate = ep_audio.sample_rate;
        if !awm_audio::resample::SUPPORTED_RATES.contains(&rate) {
            return Err(mismatch(
                &info_path,
                "awm.audio.sample_rate",
                format!(
                    "{rate} Hz: the front end resamples from {:?} Hz only",
                    awm_audio::resample::SUPPORTED_RATES
                ),
            ));
        }
        if channel >= audio_info.channels {
            return Err(mismatch(
                &info_path,
                "awm.audio.channels",
                format!(
                    "{}: audio.channel {channel} is not among them",
                    audio_info.channels
                ),
            ));
        }
        let frames = ds.read_frames(e, true)?;
        let data_path = ds.data_path(e);
        let Some(first) = frames.first() else {
            return Err(mismatch(
                &data_path,
                "awm.monotonic_ns",
                "the episode has no frames".into(),
            ));
        };
        let start_ns = first.monotonic_ns;
        if start_ns < 0 {
            return Err(mismatch(
                &data_path,
                "awm.monotonic_ns",
                format!("frame 0 at {start_ns} ns: negative"),
            ));
        }
        let wav = ds.read_audio(e)?;
        let ch = usize::from(wav.channels.max(1));
        let scale = match audio_info.format {
            SampleFormat::F32 => 1.0,
            SampleFormat::I16 => 1.0 / 32_768.0,
        };
        let last_ns = frames.last().map_or(start_ns, |f| f.monotonic_ns);
        // The timeline up to the last frame plus a second (the run never asks further).
        let span_ns = u128::try_from(last_ns - start_ns).unwrap_or(0) + 1_000_000_000;
        let len = usize::try_from(span_ns * u128::from(rate) / 1_000_000_000).unwrap_or(0) + 1;
        let mut audio = vec![0.0f32; len];
        // Timeline position of WAV sample 0 (rounded to the nearest sample).
        let offset_ns = (ep_audio.first_sample_ns - start_ns) as f64;
        let offset = (offset_ns * f64::from(rate) / 1e9).round() as i64;
        let mut gaps = ep_audio.gaps.iter().peekable();
        let mut missing: i64 = 0;
        let mut gap_samples = 0;
        let mut n_gaps = 0;
        for (k, frame) in wav.samples.chunks_exact(ch).enumerate() {
            while let Some(g) = gaps.next_if(|g| g.at <= k as u64) {
                missing += i64::try_from(g.missing).unwrap_or(i64::MAX / 4);
                gap_samples += g.missing;
                n_gaps += 1;
            }
            let pos = offset + k as i64 + missing;
            if pos < 0 {
                continue;
            }
            let Some(slot) = audio.get_mut(pos as usize) else {
                break;
            };
            *slot = frame[usize::from(channel)] * scale;
        }
        Ok(Self {
            index: e,
            data_path,
            fps: info.fps,
            width: w,
            height: h,
            frames,
            audio_rate: rate,
            audio,
            gaps: n_gaps,
            gap_samples,
        })
    }

    /// Virtual time of the start: frame 0's `awm.monotonic_ns`.
    pub fn start(&self) -> Timestamp {
        Timestamp(
            self.frames
                .first()
                .map_or(0, |f| f.monotonic_ns.max(0) as u64),
        )
    }

    /// Virtual time of the last frame.
    pub fn end(&self) -> Timestamp {
        Timestamp(
            self.frames
                .last()
                .map_or(0, |f| f.monotonic_ns.max(0) as u64),
        )
    }

    /// Ticks of a `period` loop from [`Episode::start`] whose deadlines are at or before the
    /// last frame.
    pub fn ticks(&self, period: Duration) -> u64 {
        let p = u64::try_from(period.as_nanos()).unwrap_or(u64::MAX).max(1);
        self.end().since(self.start()) / p
    }
}

/// The arm state of a recorded frame, stamped with its time.
pub fn arm_state_of(f: &FrameRecord) -> ArmState {
    let s = |i: usize| f64::from(f.state.get(i).copied().unwrap_or(0.0));
    let theta = [s(3), s(4), s(5)].map(f64::to_radians);
    ArmState {
        header: MsgHeader::new(
            MessageKind::ArmState,
            Timestamp(f.monotonic_ns.max(0) as u64),
            f.frame_index.max(0) as u64,
        ),
        position: [s(0), s(1), s(2)],
        orientation: euler_xyz_to_quaternion(theta),
        twist_linear: [s(6), s(7), s(8)],
        twist_angular: [s(9), s(10), s(11)],
        mode: u32::try_from(f.arm_mode).unwrap_or(ArmMode::Velocity as u32),
        fault_flags: 0,
    }
}

/// A recorded [`Episode`] as a [`World`] (see the module documentation).
#[derive(Debug)]
pub struct ReplayWorld<'a> {
    ep: &'a Episode,
    /// Index of the next frame whose state has not been handed out.
    next_state: usize,
    commands: Vec<TwistCommand>,
}

impl<'a> ReplayWorld<'a> {
    /// Plays `ep`.
    pub fn new(ep: &'a Episode) -> Self {
        Self {
            ep,
            next_state: 0,
            commands: Vec::new(),
        }
    }

    /// The commands received, in order.
    pub fn commands(&self) -> &[TwistCommand] {
        &self.commands
    }
}

impl World for ReplayWorld<'_> {
    fn audio_rate(&self) -> u32 {
        self.ep.audio_rate
    }

    fn audio(&mut self, first: u64, out: &mut [f32]) -> Result<(), WorldError> {
        for (i, o) in out.iter_mut().enumerate() {
            let idx = usize::try_from(first + i as u64).unwrap_or(usize::MAX);
            *o = self.ep.audio.get(idx).copied().unwrap_or(0.0);
        }
        Ok(())
    }

    fn camera_size(&self) -> (u32, u32) {
        (self.ep.width, self.ep.height)
    }

    fn camera_period(&self) -> Duration {
        Duration::from_nanos(1_000_000_000 / u64::from(self.ep.fps.max(1)))
    }

    fn camera(&mut self, index: u64, _t: Timestamp, rgb: &mut [u8]) -> Result<(), WorldError> {
        let n = self.ep.frames.len();
        let k = usize::try_from(index).unwrap_or(usize::MAX).min(n - 1);
        let where_ = || format!("{} frame {k}", self.ep.data_path.display());
        let png = self.ep.frames[k].image_png.as_deref().ok_or_else(|| {
            WorldError(format!("{}: observation.images.camera not read", where_()))
        })?;
        let (w, h, pixels) = decode_png(png)
            .map_err(|e| WorldError(format!("{}: observation.images.camera: {e}", where_())))?;
        if (w, h) != (self.ep.width, self.ep.height) || pixels.len() != rgb.len() {
            return Err(WorldError(format!(
                "{}: observation.images.camera is {w}×{h}, info.json says {}×{}",
                where_(),
                self.ep.width,
                self.ep.height
            )));
        }
        rgb.copy_from_slice(&pixels);
        Ok(())
    }

    fn arm_state(&mut self, t: Timestamp) -> Option<ArmState> {
        let frames = &self.ep.frames;
        let mut newest = None;
        while let Some(f) = frames.get(self.next_state)
            && f.monotonic_ns.max(0) as u64 <= t.0
        {
            newest = Some(f);
            self.next_state += 1;
        }
        newest.map(arm_state_of)
    }

    fn command(&mut self, cmd: &TwistCommand) {
        self.commands.push(*cmd);
    }
}

/// One recorded frame against the replay.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TickDiff {
    /// `frame_index`.
    pub frame: i64,
    /// Seconds since frame 0 (`awm.monotonic_ns`).
    pub t_s: f64,
    /// The recorded `awm.executed_twist`.
    pub recorded: [f64; 6],
    /// The recorded teleop `action`.
    pub action: [f64; 6],
    /// The newest replayed command at the frame's time (zero before the first).
    pub replayed: [f64; 6],
    /// `|replayed − recorded|` (Euclidean, over the 6 components: m/s and rad/s together).
    pub diff: f64,
    /// `|replayed − action|`.
    pub diff_action: f64,
}

fn norm_diff(a: &[f64; 6], b: &[f64; 6]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt()
}

fn six(v: &[f32]) -> [f64; 6] {
    std::array::from_fn(|i| f64::from(v.get(i).copied().unwrap_or(0.0)))
}

/// Per recorded frame: the newest of `cmds` at or before its time against what was recorded.
pub fn compare(ep: &Episode, cmds: &[TwistCommand]) -> Vec<TickDiff> {
    let start = ep.start();
    let mut next = 0;
    let mut current = [0.0f64; 6];
    ep.frames
        .iter()
        .map(|f| {
            let t = f.monotonic_ns.max(0) as u64;
            while let Some(c) = cmds.get(next)
                && c.header.timestamp_ns <= t
            {
                current = [
                    c.linear[0],
                    c.linear[1],
                    c.linear[2],
                    c.angular[0],
                    c.angular[1],
                    c.angular[2],
                ];
                next += 1;
            }
            let recorded = six(&f.executed);
            let action = six(&f.action);
            TickDiff {
                frame: f.frame_index,
                t_s: Timestamp(t).since(start) as f64 * 1e-9,
                recorded,
                action,
                replayed: current,
                diff: norm_diff(&current, &recorded),
                diff_action: norm_diff(&current, &action),
            }
        })
        .collect()
}

/// The differences of one comparison (against the executed twist or the teleop action).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DiffStats {
    /// Root mean square of the per-frame difference norms.
    pub rms: f64,
    /// The largest.
    pub max: f64,
    /// Frames over the threshold.
    pub over: u64,
    /// The first frame over it: `(frame_index, t_s)`.
    pub first_over: Option<(i64, f64)>,
}

impl DiffStats {
    /// Over `values` (each frame's `(frame, t_s, difference)`), with `threshold`.
    pub fn of(values: impl Iterator<Item = (i64, f64, f64)>, threshold: f64) -> Self {
        let (mut sum, mut n, mut max, mut over, mut first) = (0.0, 0u64, 0.0f64, 0, None);
        for (frame, t, d) in values {
            sum += d * d;
            n += 1;
            max = max.max(d);
            if d > threshold {
                over += 1;
                first.get_or_insert((frame, t));
            }
        }
        Self {
            rms: if n == 0 { 0.0 } else { (sum / n as f64).sqrt() },
            max,
            over,
            first_over: first,
        }
    }
}

/// The summary of a comparison: against the executed twist and against the teleop action.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// Frames compared.
    pub frames: usize,
    /// The threshold of `over`.
    pub threshold: f64,
    /// Against `awm.executed_twist`.
    pub executed: DiffStats,
    /// Against `action`.
    pub action: DiffStats,
}

/// Summarises `diffs` with `threshold`.
pub fn summarise(diffs: &[TickDiff], threshold: f64) -> Summary {
    Summary {
        frames: diffs.len(),
        threshold,
        executed: DiffStats::of(diffs.iter().map(|d| (d.frame, d.t_s, d.diff)), threshold),
        action: DiffStats::of(
            diffs.iter().map(|d| (d.frame, d.t_s, d.diff_action)),
            threshold,
        ),
    }
}

/// The per-frame CSV: `frame,t_s,rec_vx..rec_wz,act_vx..act_wz,rep_vx..rep_wz,diff,diff_action`,
/// numbers in the shortest form that reads back to the same `f64`.
pub fn csv(diffs: &[TickDiff]) -> String {
    use std::fmt::Write as _;
    let mut s = String::from("frame,t_s");
    for p in ["rec", "act", "rep"] {
        for c in ["vx", "vy", "vz", "wx", "wy", "wz"] {
            let _ = write!(s, ",{p}_{c}");
        }
    }
    s.push_str(",diff,diff_action\n");
    for d in diffs {
        let _ = write!(s, "{},{:?}", d.frame, d.t_s);
        for v in d.recorded.iter().chain(&d.action).chain(&d.replayed) {
            let _ = write!(s, ",{v:?}");
        }
        let _ = writeln!(s, ",{:?},{:?}", d.diff, d.diff_action);
    }
    s
}
