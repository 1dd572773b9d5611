//! Reading a dataset (read-only: nothing is recovered or moved) and checking it.

use std::fs;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::error::{RecordError, Result};
use crate::layout::{
    self, Drops, EpisodeMeta, INTERRUPTED_DIR, Info, STAGING_DIR, SampleFormat, TASKS_PATH, col,
};
use crate::table::TableReader;
use crate::writer::{INTERRUPTED_MARKER, InterruptedMarker};

/// One frame as read back.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRecord {
    /// `frame_index`.
    pub frame_index: i64,
    /// `index`.
    pub index: i64,
    /// `episode_index`.
    pub episode_index: i64,
    /// `task_index`.
    pub task_index: i64,
    /// `timestamp`, s.
    pub timestamp: f64,
    /// `awm.monotonic_ns`.
    pub monotonic_ns: i64,
    /// `observation.state`.
    pub state: Vec<f32>,
    /// `action`.
    pub action: Vec<f32>,
    /// `awm.executed_twist`.
    pub executed: Vec<f32>,
    /// `awm.arm_mode`.
    pub arm_mode: i64,
    /// The PNG bytes of `observation.images.camera` (when asked for).
    pub image_png: Option<Vec<u8>>,
}

/// An episode's audio as read back.
#[derive(Debug, Clone, PartialEq)]
pub struct AudioData {
    /// Hz.
    pub sample_rate: u32,
    /// Channels.
    pub channels: u16,
    /// Samples as f32 (i16 files are returned as their integer values, unscaled).
    pub samples: Vec<f32>,
}

/// A read-only view of a dataset.
#[derive(Debug)]
pub struct DatasetReader {
    root: PathBuf,
    info: Info,
    tasks: Vec<String>,
    episodes: Vec<EpisodeMeta>,
}

/// Decodes a PNG into (width, height, RGB8 bytes).
pub fn decode_png(bytes: &[u8]) -> std::result::Result<(u32, u32, Vec<u8>), String> {
    let dec = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut r = dec.read_info().map_err(|e| e.to_string())?;
    let mut buf = vec![0; r.output_buffer_size().ok_or("image too large")?];
    let info = r.next_frame(&mut buf).map_err(|e| e.to_string())?;
    if info.color_type != png::ColorType::Rgb || info.bit_depth != png::BitDepth::Eight {
        return Err(format!(
            "{:?} {:?}, expected 8-bit RGB",
            info.color_type, info.bit_depth
        ));
    }
    buf.truncate(info.buffer_size());
    Ok((info.width, info.height, buf))
}

fn png_size(bytes: &[u8]) -> std::result::Result<(u32, u32), String> {
    let r = png::Decoder::new(std::io::Cursor::new(bytes))
        .read_info()
        .map_err(|e| e.to_string())?;
    let i = r.info();
    Ok((i.width, i.height))
}

impl DatasetReader {
    /// Reads `meta/info.json`, the tasks and the episodes table and checks that they agree.
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        let info = Info::load(&root)?;
        let info_path = root.join(layout::INFO_PATH);
        let tasks = layout::read_tasks(&root.join(TASKS_PATH))?;
        let ep_path = root.join(layout::EPISODES_PATH);
        let episodes = if info.total_episodes == 0 && !ep_path.exists() {
            Vec::new()
        } else {
            layout::read_episodes(&ep_path, info.awm.audio.is_some())?
        };
        let bad = |field: &str, msg: String| Err(RecordError::field(&info_path, field, msg));
        if episodes.len() as u64 != info.total_episodes {
            return bad(
                "total_episodes",
                format!(
                    "{} but {} has {} rows",
                    info.total_episodes,
                    ep_path.display(),
                    episodes.len()
                ),
            );
        }
        let frames: u64 = episodes.iter().map(|e| e.length).sum();
        if frames != info.total_frames {
            return bad(
                "total_frames",
                format!(
                    "{} but the episodes' lengths add up to {frames}",
                    info.total_frames
                ),
            );
        }
        if tasks.len() as u64 != info.total_tasks {
            return bad(
                "total_tasks",
                format!(
                    "{} but {} has {}",
                    info.total_tasks,
                    TASKS_PATH,
                    tasks.len()
                ),
            );
        }
        let mut next = 0;
        for (i, e) in episodes.iter().enumerate() {
            let f = |field: &str, msg: String| {
                Err(RecordError::field(
                    &ep_path,
                    field,
                    format!("row {i}: {msg}"),
                ))
            };
            if e.episode_index != i as u64 {
                return f(
                    "episode_index",
                    format!("{}, expected {i}", e.episode_index),
                );
            }
            if e.dataset_from_index != next || e.dataset_to_index != next + e.length {
                return f(
                    "dataset_from_index",
                    format!(
                        "{}..{} for {} frames, expected {next}..{}",
                        e.dataset_from_index,
                        e.dataset_to_index,
                        e.length,
                        next + e.length
                    ),
                );
            }
            if e.tasks.iter().any(|t| !tasks.contains(t)) {
                return f("tasks", format!("{:?} not in {TASKS_PATH}", e.tasks));
            }
            next = e.dataset_to_index;
        }
        Ok(Self {
            root,
            info,
            tasks,
            episodes,
        })
    }

    /// The dataset folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `meta/info.json`.
    pub fn info(&self) -> &Info {
        &self.info
    }

    /// The tasks by `task_index`.
    pub fn tasks(&self) -> &[String] {
        &self.tasks
    }

    /// The episodes table.
    pub fn episodes(&self) -> &[EpisodeMeta] {
        &self.episodes
    }

    fn episode(&self, e: u64) -> Result<&EpisodeMeta> {
        self.episodes
            .get(e as usize)
            .ok_or_else(|| RecordError::Invalid {
                what: format!("episode {e}"),
                message: format!("the dataset has {} episodes", self.episodes.len()),
            })
    }

    /// The path of episode `e`'s data file.
    pub fn data_path(&self, e: u64) -> PathBuf {
        self.root.join(self.info.data_file(e))
    }

    /// Reads episode `e`'s frames (with the PNG bytes when `images`).
    pub fn read_frames(&self, e: u64, images: bool) -> Result<Vec<FrameRecord>> {
        self.episode(e)?;
        let path = self.data_path(e);
        let t = TableReader::open(&path)?;
        let mut cols = vec![
            col::FRAME_INDEX,
            col::INDEX,
            col::EPISODE_INDEX,
            col::TASK_INDEX,
            col::TIMESTAMP,
            col::MONOTONIC_NS,
            col::STATE,
            col::ACTION,
            col::EXECUTED,
            col::ARM_MODE,
        ];
        if images {
            cols.push(col::IMAGE);
        }
        let mut out = Vec::new();
        t.for_each_row(Some(&cols), |_, r| {
            out.push(FrameRecord {
                frame_index: r.i64(col::FRAME_INDEX)?,
                index: r.i64(col::INDEX)?,
                episode_index: r.i64(col::EPISODE_INDEX)?,
                task_index: r.i64(col::TASK_INDEX)?,
                timestamp: r.f64(col::TIMESTAMP)?,
                monotonic_ns: r.i64(col::MONOTONIC_NS)?,
                state: r.f32_list(col::STATE, 12)?,
                action: r.f32_list(col::ACTION, 6)?,
                executed: r.f32_list(col::EXECUTED, 6)?,
                arm_mode: r.i64(col::ARM_MODE)?,
                image_png: if images {
                    Some(r.image_bytes(col::IMAGE)?)
                } else {
                    None
                },
            });
            Ok(())
        })?;
        Ok(out)
    }

    /// Reads episode `e`'s WAV, checking its header against the tables.
    pub fn read_audio(&self, e: u64) -> Result<AudioData> {
        let ep = self.episode(e)?;
        let (Some(a), Some(cfg)) = (ep.audio.as_ref(), self.info.awm.audio.as_ref()) else {
            return Err(RecordError::Invalid {
                what: format!("episode {e}: audio"),
                message: "the dataset has no audio".into(),
            });
        };
        let path = self.root.join(&a.path);
        if !path.exists() {
            return Err(RecordError::Missing {
                path,
                what: "the episode's audio",
            });
        }
        let wav = |source| RecordError::Wav {
            path: path.clone(),
            source,
        };
        let r = hound::WavReader::open(&path).map_err(wav)?;
        let spec = r.spec();
        let ep_path = self.root.join(layout::EPISODES_PATH);
        if spec.sample_rate != a.sample_rate {
            return Err(RecordError::field(
                &path,
                "sample_rate",
                format!(
                    "{} Hz, but {} says {} Hz (awm/audio/sample_rate)",
                    spec.sample_rate,
                    ep_path.display(),
                    a.sample_rate
                ),
            ));
        }
        if a.sample_rate != cfg.sample_rate {
            return Err(RecordError::field(
                &ep_path,
                layout::ep_col::AUDIO_RATE,
                format!(
                    "row {e}: {} Hz, info.json's awm.audio says {} Hz",
                    a.sample_rate, cfg.sample_rate
                ),
            ));
        }
        if spec.channels != cfg.channels {
            return Err(RecordError::field(
                &path,
                "channels",
                format!(
                    "{}, info.json's awm.audio says {}",
                    spec.channels, cfg.channels
                ),
            ));
        }
        let want_fmt = match cfg.format {
            SampleFormat::F32 => (hound::SampleFormat::Float, 32),
            SampleFormat::I16 => (hound::SampleFormat::Int, 16),
        };
        if (spec.sample_format, spec.bits_per_sample) != want_fmt {
            return Err(RecordError::field(
                &path,
                "format",
                format!(
                    "{:?} {} bit, info.json's awm.audio says {:?}",
                    spec.sample_format, spec.bits_per_sample, cfg.format
                ),
            ));
        }
        if u64::from(r.duration()) != a.frames {
            return Err(RecordError::field(
                &path,
                "frames",
                format!(
                    "{} sample frames, but {} says {} (awm/audio/frames): truncated?",
                    r.duration(),
                    ep_path.display(),
                    a.frames
                ),
            ));
        }
        let samples: Vec<f32> = match cfg.format {
            SampleFormat::F32 => r
                .into_samples::<f32>()
                .collect::<std::result::Result<_, _>>()
                .map_err(wav)?,
            SampleFormat::I16 => r
                .into_samples::<i16>()
                .map(|s| s.map(f32::from))
                .collect::<std::result::Result<_, _>>()
                .map_err(wav)?,
        };
        Ok(AudioData {
            sample_rate: spec.sample_rate,
            channels: spec.channels,
            samples,
        })
    }
}

/// The audio part of an episode's check.
#[derive(Debug, Clone, Serialize)]
pub struct AudioReport {
    /// Hz.
    pub sample_rate: u32,
    /// Sample frames in the WAV.
    pub frames: u64,
    /// Sample frames missing.
    pub dropped_samples: u64,
    /// Gaps.
    pub gaps: usize,
    /// First audio sample minus frame 0, ms (positive: audio starts later).
    pub start_offset_ms: f64,
    /// Audio span (received + dropped samples) minus the frames' span (`length / fps`), ms.
    pub duration_error_ms: f64,
}

/// One episode's check.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeReport {
    /// Index.
    pub episode_index: u64,
    /// Task.
    pub task: String,
    /// Label word.
    pub label: String,
    /// Frames.
    pub frames: u64,
    /// `frames / fps`, s.
    pub duration_s: f64,
    /// Last minus first frame's monotonic time plus one period, s.
    pub monotonic_span_s: f64,
    /// Largest |interval - 1/fps| between consecutive frames, ms.
    pub max_frame_interval_error_ms: f64,
    /// Intervals longer than 1.5/fps (late or missed ticks).
    pub frame_gaps: u64,
    /// Counted losses of the other streams.
    pub drops: Drops,
    /// The lag awmd injected into the executed commands, ms (0: none; `awm/teleop/lag_ms`).
    pub lag_ms: u32,
    /// Audio, when recorded.
    pub audio: Option<AudioReport>,
    /// Errors (the episode is damaged).
    pub errors: Vec<String>,
    /// Warnings (the episode is usable).
    pub warnings: Vec<String>,
}

/// A folder of `awm/interrupted/` or `awm/staging/`.
#[derive(Debug, Clone, Serialize)]
pub struct LeftoverReport {
    /// The folder.
    pub folder: PathBuf,
    /// The episode index it would have had.
    pub episode_index: Option<u64>,
    /// Its task.
    pub task: Option<String>,
}

/// The result of [`check`].
#[derive(Debug, Clone, Serialize)]
pub struct CheckReport {
    /// The dataset folder.
    pub root: PathBuf,
    /// fps (0 if unreadable).
    pub fps: u32,
    /// Finished episodes.
    pub total_episodes: u64,
    /// Their frames.
    pub total_frames: u64,
    /// Their duration, s.
    pub total_duration_s: f64,
    /// Frames noted dropped, all episodes.
    pub total_dropped_frames: u64,
    /// Audio samples dropped, all episodes.
    pub total_dropped_samples: u64,
    /// Largest |audio start offset|, ms.
    pub max_audio_sync_error_ms: f64,
    /// Per episode.
    pub episodes: Vec<EpisodeReport>,
    /// Episodes moved aside as interrupted.
    pub interrupted: Vec<LeftoverReport>,
    /// Episodes still in staging (being recorded now, or a crash not yet recovered by a writer).
    pub staging: Vec<LeftoverReport>,
    /// Dataset-level errors (and every episode's, prefixed).
    pub errors: Vec<String>,
    /// Warnings.
    pub warnings: Vec<String>,
}

impl CheckReport {
    /// Whether no error was found.
    pub fn ok(&self) -> bool {
        self.errors.is_empty()
    }
}

fn leftovers(dir: &Path) -> Vec<LeftoverReport> {
    let Ok(rd) = fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut v: Vec<LeftoverReport> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .map(|p| {
            let marker: Option<InterruptedMarker> = fs::read(p.join(INTERRUPTED_MARKER))
                .ok()
                .and_then(|b| serde_json::from_slice(&b).ok());
            let staged: Option<serde_json::Value> = fs::read(p.join("episode.json"))
                .ok()
                .and_then(|b| serde_json::from_slice(&b).ok());
            let (episode_index, task) = match (marker, staged) {
                (Some(m), _) => (m.episode_index, m.task),
                (None, Some(s)) => (
                    s.get("episode_index").and_then(serde_json::Value::as_u64),
                    s.get("task").and_then(|t| t.as_str().map(String::from)),
                ),
                _ => (None, None),
            };
            LeftoverReport {
                folder: p,
                episode_index,
                task,
            }
        })
        .collect();
    v.sort_by(|a, b| a.folder.cmp(&b.folder));
    v
}

/// Checks the dataset in `root`: the tables agree, every episode's data file and WAV are there
/// and consistent with them, frame times, drops, audio/video sync; lists interrupted episodes.
pub fn check(root: impl AsRef<Path>) -> CheckReport {
    let root = root.as_ref().to_path_buf();
    let mut rep = CheckReport {
        root: root.clone(),
        fps: 0,
        total_episodes: 0,
        total_frames: 0,
        total_duration_s: 0.0,
        total_dropped_frames: 0,
        total_dropped_samples: 0,
        max_audio_sync_error_ms: 0.0,
        episodes: Vec::new(),
        interrupted: leftovers(&root.join(INTERRUPTED_DIR)),
        staging: leftovers(&root.join(STAGING_DIR)),
        errors: Vec::new(),
        warnings: Vec::new(),
    };
    for s in &rep.staging {
        rep.warnings.push(format!(
            "{}: an episode in staging (being recorded, or interrupted and not yet moved aside)",
            s.folder.display()
        ));
    }
    let ds = match DatasetReader::open(&root) {
        Ok(d) => d,
        Err(e) => {
            rep.errors.push(e.to_string());
            return rep;
        }
    };
    let fps = ds.info.fps;
    rep.fps = fps;
    rep.total_episodes = ds.episodes.len() as u64;
    rep.total_frames = ds.info.total_frames;
    for ep in &ds.episodes {
        let r = check_episode(&ds, ep);
        for e in &r.errors {
            rep.errors
                .push(format!("episode {}: {e}", ep.episode_index));
        }
        for w in &r.warnings {
            rep.warnings
                .push(format!("episode {}: {w}", ep.episode_index));
        }
        rep.total_duration_s += r.duration_s;
        rep.total_dropped_frames += r.drops.frames;
        if let Some(a) = &r.audio {
            rep.total_dropped_samples += a.dropped_samples;
            rep.max_audio_sync_error_ms = rep.max_audio_sync_error_ms.max(a.start_offset_ms.abs());
        }
        rep.episodes.push(r);
    }
    rep
}

fn check_episode(ds: &DatasetReader, ep: &EpisodeMeta) -> EpisodeReport {
    let fps = f64::from(ds.info.fps);
    let period_ns = 1e9 / fps;
    let mut r = EpisodeReport {
        episode_index: ep.episode_index,
        task: ep.tasks.first().cloned().unwrap_or_default(),
        label: ep.label.as_str().into(),
        frames: ep.length,
        duration_s: ep.length as f64 / fps,
        monotonic_span_s: 0.0,
        max_frame_interval_error_ms: 0.0,
        frame_gaps: 0,
        drops: ep.drops,
        lag_ms: ep.lag_ms,
        audio: None,
        errors: Vec::new(),
        warnings: Vec::new(),
    };
    let path = ds.data_path(ep.episode_index);
    let field = |f: &str, msg: String| RecordError::field(&path, f, msg).to_string();
    if ep.length == 0 {
        r.errors.push(format!(
            "{}: the episode has no frames",
            ds.root.join(layout::EPISODES_PATH).display()
        ));
    }
    match ds.read_frames(ep.episode_index, false) {
        Err(e) => r.errors.push(e.to_string()),
        Ok(frames) => {
            if frames.len() as u64 != ep.length {
                r.errors.push(field(
                    "(rows)",
                    format!(
                        "{} rows, the episodes table says length {}",
                        frames.len(),
                        ep.length
                    ),
                ));
            }
            let task_index = ds.tasks.iter().position(|t| Some(t) == ep.tasks.first());
            for (i, f) in frames.iter().enumerate() {
                let mut bad = |c: &str, got: String, want: String| {
                    if r.errors.len() < 20 {
                        r.errors
                            .push(field(c, format!("row {i}: {got}, expected {want}")));
                    }
                };
                if f.frame_index != i as i64 {
                    bad(col::FRAME_INDEX, f.frame_index.to_string(), i.to_string());
                }
                if f.episode_index != ep.episode_index as i64 {
                    bad(
                        col::EPISODE_INDEX,
                        f.episode_index.to_string(),
                        ep.episode_index.to_string(),
                    );
                }
                let want_index = ep.dataset_from_index as i64 + i as i64;
                if f.index != want_index {
                    bad(col::INDEX, f.index.to_string(), want_index.to_string());
                }
                if task_index.map(|t| t as i64) != Some(f.task_index) {
                    bad(
                        col::TASK_INDEX,
                        f.task_index.to_string(),
                        format!("{task_index:?}"),
                    );
                }
                let want_ts = i as f64 / fps;
                if (f.timestamp - want_ts).abs() > 1e-4 {
                    bad(
                        col::TIMESTAMP,
                        f.timestamp.to_string(),
                        format!("{want_ts} (frame_index / fps)"),
                    );
                }
            }
            if let (Some(first), Some(last)) = (frames.first(), frames.last()) {
                if first.monotonic_ns != ep.start_ns {
                    r.errors.push(field(
                        col::MONOTONIC_NS,
                        format!(
                            "row 0: {}, the episodes table's awm/start_monotonic_ns is {}",
                            first.monotonic_ns, ep.start_ns
                        ),
                    ));
                }
                r.monotonic_span_s =
                    ((last.monotonic_ns - first.monotonic_ns) as f64 + period_ns) / 1e9;
            }
            for (i, w) in frames.windows(2).enumerate() {
                let dt = (w[1].monotonic_ns - w[0].monotonic_ns) as f64;
                if dt <= 0.0 {
                    r.errors.push(field(
                        col::MONOTONIC_NS,
                        format!("row {}: not after row {i}", i + 1),
                    ));
                    break;
                }
                r.max_frame_interval_error_ms = r
                    .max_frame_interval_error_ms
                    .max((dt - period_ns).abs() / 1e6);
                if dt > 1.5 * period_ns {
                    r.frame_gaps += 1;
                }
            }
            if r.frame_gaps > 0 {
                r.warnings.push(format!(
                    "{} frame intervals longer than 1.5/fps (largest error {:.1} ms)",
                    r.frame_gaps, r.max_frame_interval_error_ms
                ));
            }
        }
    }
    // Images: every one decodes as a PNG of the feature's size.
    let (w, h) = (ds.info.awm.image_width, ds.info.awm.image_height);
    let images = TableReader::open(&path).and_then(|t| {
        let mut errs = Vec::new();
        t.for_each_row(Some(&[col::IMAGE]), |i, row| {
            let b = row.image_bytes(col::IMAGE)?;
            match png_size(&b) {
                Ok(s) if s == (w, h) => {}
                Ok(s) => errs.push(field(
                    col::IMAGE,
                    format!("row {i}: {}x{}, info.json says {w}x{h}", s.0, s.1),
                )),
                Err(e) => errs.push(field(col::IMAGE, format!("row {i}: not a PNG: {e}"))),
            }
            Ok(())
        })?;
        Ok(errs)
    });
    match images {
        Ok(errs) => r.errors.extend(errs.into_iter().take(5)),
        Err(e) if r.errors.is_empty() => r.errors.push(e.to_string()),
        Err(_) => {}
    }
    if let Some(a) = &ep.audio {
        let start_offset_ms = (a.first_sample_ns - ep.start_ns) as f64 / 1e6;
        let audio_s = (a.frames + a.dropped_samples) as f64 / f64::from(a.sample_rate.max(1));
        let video_s = r.duration_s;
        let ar = AudioReport {
            sample_rate: a.sample_rate,
            frames: a.frames,
            dropped_samples: a.dropped_samples,
            gaps: a.gaps.len(),
            start_offset_ms,
            duration_error_ms: (audio_s - video_s) * 1e3,
        };
        if let Err(e) = ds.read_audio(ep.episode_index) {
            r.errors.push(e.to_string());
        }
        let gap_sum: u64 = a.gaps.iter().map(|g| g.missing).sum();
        if gap_sum != a.dropped_samples {
            r.errors.push(
                RecordError::field(
                    ds.root.join(layout::EPISODES_PATH),
                    layout::ep_col::AUDIO_DROPPED,
                    format!("{} but the gaps add up to {gap_sum}", a.dropped_samples),
                )
                .to_string(),
            );
        }
        let period_ms = 1e3 / fps;
        if start_offset_ms.abs() > period_ms {
            r.warnings.push(format!(
                "audio starts {start_offset_ms:.1} ms from frame 0 (more than one frame)"
            ));
        }
        // A mismatched sample clock: the audio span disagrees with the frames' monotonic span
        // by far more than a frame or two.
        if a.frames > 0 && r.monotonic_span_s > 0.0 {
            let err_s = audio_s - r.monotonic_span_s;
            if err_s.abs() > 0.05 * r.monotonic_span_s + 0.2 {
                r.errors.push(RecordError::field(
                    ds.root.join(&a.path),
                    "sample_rate",
                    format!(
                        "{} Hz makes the audio {audio_s:.3} s long, but its frames span {:.3} s: a mismatched audio clock",
                        a.sample_rate, r.monotonic_span_s
                    ),
                ).to_string());
            } else if ar.duration_error_ms.abs() > 2.0 * period_ms {
                r.warnings.push(format!(
                    "audio covers {audio_s:.3} s, frames {video_s:.3} s ({:+.1} ms)",
                    ar.duration_error_ms
                ));
            }
        }
        r.audio = Some(ar);
    }
    r
}
