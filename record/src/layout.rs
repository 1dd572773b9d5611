//! Where everything lies in a dataset folder, `meta/info.json`, and the task and episode tables.
//!
//! ```text
//! DIR/meta/info.json                             LeRobot v3.0 info, plus the key "awm"
//! DIR/meta/stats.json                            per-feature min/max/mean/std/count
//! DIR/meta/tasks.parquet                         task_index, the task string as pandas index
//! DIR/meta/episodes/chunk-000/file-000.parquet   one row per finished episode (+ awm/ columns)
//! DIR/data/chunk-CCC/file-FFF.parquet            the frames, one file per episode
//! DIR/audio/chunk-CCC/file-FFF.wav               the microphone, one WAV per episode (awm)
//! DIR/awm/staging/episode-NNNNNN/                the episode being recorded
//! DIR/awm/interrupted/episode-NNNNNN[-K]/        staging folders found on open (crash)
//! ```
//!
//! Episode `e` is in chunk `e / chunks_size`, file `e % chunks_size`.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::{MapAccess, Visitor};
use serde::ser::SerializeMap;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::error::{RecordError, Result};
use crate::table::{Col, TableReader, write_table};

/// LeRobot's format version that this crate writes.
pub const CODEBASE_VERSION: &str = "v3.0";
/// Files per chunk folder (LeRobot's default).
pub const CHUNKS_SIZE: u64 = 1000;
/// `meta/info.json`.
pub const INFO_PATH: &str = "meta/info.json";
/// `meta/stats.json`.
pub const STATS_PATH: &str = "meta/stats.json";
/// `meta/tasks.parquet`.
pub const TASKS_PATH: &str = "meta/tasks.parquet";
/// The episodes table (all episodes in one file).
pub const EPISODES_PATH: &str = "meta/episodes/chunk-000/file-000.parquet";
/// LeRobot's data path template.
pub const DATA_PATH_TEMPLATE: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
/// awm's audio path template.
pub const AUDIO_PATH_TEMPLATE: &str = "audio/chunk-{chunk_index:03d}/file-{file_index:03d}.wav";
/// The folder of the episode being recorded.
pub const STAGING_DIR: &str = "awm/staging";
/// Where staging folders found on open are moved.
pub const INTERRUPTED_DIR: &str = "awm/interrupted";

/// Feature (column) names of the frames table.
pub mod col {
    /// Tool pose (x, y, z, theta_x, theta_y, theta_z) and measured tool twist.
    pub const STATE: &str = "observation.state";
    /// The teleop command twist.
    pub const ACTION: &str = "action";
    /// The camera image.
    pub const IMAGE: &str = "observation.images.camera";
    /// Seconds since the episode's frame 0 (`frame_index / fps`).
    pub const TIMESTAMP: &str = "timestamp";
    /// Frame within the episode.
    pub const FRAME_INDEX: &str = "frame_index";
    /// Episode.
    pub const EPISODE_INDEX: &str = "episode_index";
    /// Frame within the dataset.
    pub const INDEX: &str = "index";
    /// Row of `meta/tasks.parquet`.
    pub const TASK_INDEX: &str = "task_index";
    /// The executed (published) twist command (awm).
    pub const EXECUTED: &str = "awm.executed_twist";
    /// The arm driver's mode (`awm_ipc::ArmMode` wire value; awm).
    pub const ARM_MODE: &str = "awm.arm_mode";
    /// `CLOCK_MONOTONIC` nanoseconds of the frame (awm).
    pub const MONOTONIC_NS: &str = "awm.monotonic_ns";
}

/// Names of `observation.state`'s 12 values.
pub const STATE_NAMES: [&str; 12] = [
    "x", "y", "z", "theta_x", "theta_y", "theta_z", "vx", "vy", "vz", "wx", "wy", "wz",
];
/// Names of a twist's 6 values (`action`, `awm.executed_twist`).
pub const TWIST_NAMES: [&str; 6] = ["vx", "vy", "vz", "wx", "wy", "wz"];

/// One entry of `info.json`'s `features`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Feature {
    /// `float32`, `int64`, `image`, ...
    pub dtype: String,
    /// Shape (`[n]` for vectors, `[h, w, 3]` for images).
    pub shape: Vec<u64>,
    /// Names of the values (a list, or null).
    #[serde(default)]
    pub names: Option<serde_json::Value>,
}

/// `info.json`'s features, in their order (the order of the frames table's columns).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Features(pub Vec<(String, Feature)>);

impl Features {
    /// The feature `name`.
    pub fn get(&self, name: &str) -> Option<&Feature> {
        self.0.iter().find(|(n, _)| n == name).map(|(_, f)| f)
    }
}

impl Serialize for Features {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

impl<'de> Deserialize<'de> for Features {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Features;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a map of feature name to {dtype, shape, names}")
            }
            fn visit_map<A: MapAccess<'de>>(
                self,
                mut a: A,
            ) -> std::result::Result<Features, A::Error> {
                let mut v = Vec::new();
                while let Some((k, f)) = a.next_entry::<String, Feature>()? {
                    v.push((k, f));
                }
                Ok(Features(v))
            }
        }
        d.deserialize_map(V)
    }
}

/// awm's own part of `info.json` (under the key `awm`, which LeRobot does not read).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AwmInfo {
    /// Layout version of the awm additions.
    pub version: u32,
    /// Camera image width and height, pixels (RGB8).
    pub image_width: u32,
    /// See `image_width`.
    pub image_height: u32,
    /// The microphone stream, if recorded.
    pub audio: Option<AudioInfo>,
    /// Episodes moved aside as interrupted (folders under `awm/interrupted/`).
    pub interrupted_episodes: u64,
    /// A note for readers.
    pub description: String,
}

/// How the audio of every episode is stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AudioInfo {
    /// Path template of the per-episode WAV files.
    pub path: String,
    /// Sample rate, Hz.
    pub sample_rate: u32,
    /// Interleaved channels.
    pub channels: u16,
    /// `f32` or `i16`.
    pub format: SampleFormat,
}

/// Sample format of the WAV files (as delivered by the microphone; no conversion).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SampleFormat {
    /// 32-bit IEEE float.
    F32,
    /// 16-bit signed integer PCM.
    I16,
}

/// `meta/info.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Info {
    /// `v3.0`.
    pub codebase_version: String,
    /// Robot type (free text, e.g. `kinova_gen3`).
    pub robot_type: Option<String>,
    /// Finished episodes.
    pub total_episodes: u64,
    /// Frames of all finished episodes.
    pub total_frames: u64,
    /// Rows of the tasks table.
    pub total_tasks: u64,
    /// Files per chunk folder.
    pub chunks_size: u64,
    /// LeRobot's target data file size (unused here: one file per episode).
    pub data_files_size_in_mb: u64,
    /// LeRobot's target video file size (no videos here).
    pub video_files_size_in_mb: u64,
    /// Frames per second.
    pub fps: u32,
    /// `{"train": "0:N"}`.
    pub splits: BTreeMap<String, String>,
    /// The data path template.
    pub data_path: String,
    /// `null`: images are stored in the parquet files.
    pub video_path: Option<String>,
    /// The frame features.
    pub features: Features,
    /// awm's additions.
    pub awm: AwmInfo,
}

impl Info {
    /// A fresh info for `config`.
    pub fn new(config: &crate::DatasetConfig) -> Self {
        let f = |dtype: &str, shape: Vec<u64>, names: Option<serde_json::Value>| Feature {
            dtype: dtype.into(),
            shape,
            names,
        };
        let scalar = |dtype: &str| f(dtype, vec![1], None);
        let features = Features(vec![
            (
                col::STATE.into(),
                f("float32", vec![12], Some(serde_json::json!(STATE_NAMES))),
            ),
            (
                col::ACTION.into(),
                f("float32", vec![6], Some(serde_json::json!(TWIST_NAMES))),
            ),
            (
                col::IMAGE.into(),
                f(
                    "image",
                    vec![
                        u64::from(config.image_height),
                        u64::from(config.image_width),
                        3,
                    ],
                    Some(serde_json::json!(["height", "width", "channels"])),
                ),
            ),
            (col::TIMESTAMP.into(), scalar("float32")),
            (col::FRAME_INDEX.into(), scalar("int64")),
            (col::EPISODE_INDEX.into(), scalar("int64")),
            (col::INDEX.into(), scalar("int64")),
            (col::TASK_INDEX.into(), scalar("int64")),
            (
                col::EXECUTED.into(),
                f("float32", vec![6], Some(serde_json::json!(TWIST_NAMES))),
            ),
            (col::ARM_MODE.into(), scalar("int64")),
            (col::MONOTONIC_NS.into(), scalar("int64")),
        ]);
        Self {
            codebase_version: CODEBASE_VERSION.into(),
            robot_type: Some(config.robot_type.clone()),
            total_episodes: 0,
            total_frames: 0,
            total_tasks: 0,
            chunks_size: CHUNKS_SIZE,
            data_files_size_in_mb: 100,
            video_files_size_in_mb: 200,
            fps: config.fps,
            splits: BTreeMap::new(),
            data_path: DATA_PATH_TEMPLATE.into(),
            video_path: None,
            features,
            awm: AwmInfo {
                version: 1,
                image_width: config.image_width,
                image_height: config.image_height,
                audio: config.audio.map(|a| AudioInfo {
                    path: AUDIO_PATH_TEMPLATE.into(),
                    sample_rate: a.sample_rate,
                    channels: a.channels,
                    format: a.format,
                }),
                interrupted_episodes: 0,
                description: "awm recording: LeRobot v3.0 frames; per-episode lossless WAV audio \
                              under audio/ (episodes table columns awm/audio/*); awm.monotonic_ns \
                              is each frame's CLOCK_MONOTONIC time"
                    .into(),
            },
        }
    }

    /// Reads `root/meta/info.json`.
    pub fn load(root: &Path) -> Result<Self> {
        let path = root.join(INFO_PATH);
        let text = std::fs::read_to_string(&path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::NotFound {
                RecordError::Missing {
                    path: path.clone(),
                    what: "the dataset's info",
                }
            } else {
                RecordError::io(&path, "read", e)
            }
        })?;
        let info: Info = serde_json::from_str(&text).map_err(|e| RecordError::Json {
            path: path.clone(),
            source: e,
        })?;
        if info.codebase_version != CODEBASE_VERSION {
            return Err(RecordError::field(
                &path,
                "codebase_version",
                format!(
                    "{:?}, this reader knows {CODEBASE_VERSION:?}",
                    info.codebase_version
                ),
            ));
        }
        if info.fps == 0 {
            return Err(RecordError::field(&path, "fps", "0"));
        }
        if info.chunks_size == 0 {
            return Err(RecordError::field(&path, "chunks_size", "0"));
        }
        for c in [
            col::STATE,
            col::ACTION,
            col::IMAGE,
            col::MONOTONIC_NS,
            col::EXECUTED,
            col::ARM_MODE,
        ] {
            if info.features.get(c).is_none() {
                return Err(RecordError::field(
                    &path,
                    format!("features.{c}"),
                    "missing",
                ));
            }
        }
        Ok(info)
    }

    /// The data file of episode `e`, relative to the root.
    pub fn data_file(&self, e: u64) -> PathBuf {
        chunk_file("data", e, self.chunks_size, "parquet")
    }

    /// The WAV file of episode `e`, relative to the root.
    pub fn audio_file(&self, e: u64) -> PathBuf {
        chunk_file("audio", e, self.chunks_size, "wav")
    }
}

fn chunk_file(top: &str, e: u64, chunks_size: u64, ext: &str) -> PathBuf {
    PathBuf::from(format!(
        "{top}/chunk-{:03}/file-{:03}.{ext}",
        e / chunks_size,
        e % chunks_size
    ))
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Label {
    /// The operator labelled it a success.
    Success,
    /// The operator labelled it a failure.
    Failure,
    /// Stopped without a label.
    Unlabelled,
    /// Ended by the recorder because the teleop device failed or went stale mid-episode
    /// (`awm record`, record/README.md "Recorder"): the frames are complete up to the loss.
    #[serde(rename = "device_lost")]
    DeviceLost,
}

impl Label {
    /// The stored word.
    pub fn as_str(self) -> &'static str {
        match self {
            Label::Success => "success",
            Label::Failure => "failure",
            Label::Unlabelled => "unlabelled",
            Label::DeviceLost => "device_lost",
        }
    }

    /// Parses the stored word.
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "success" => Label::Success,
            "failure" => Label::Failure,
            "unlabelled" => Label::Unlabelled,
            "device_lost" => Label::DeviceLost,
            _ => return None,
        })
    }
}

/// Counts of items of the other streams lost while recording an episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Drops {
    /// Whole frames (ticks) not recorded, e.g. the writer's queue was full.
    pub frames: u64,
    /// Camera images missed (the frame reuses an older image).
    pub camera: u64,
    /// `ArmState` messages missed.
    pub arm_state: u64,
    /// Teleop messages missed.
    pub teleop: u64,
    /// Executed `TwistCommand`s missed.
    pub executed: u64,
}

/// One gap of the audio stream: `missing` sample frames were never received; the WAV goes on
/// at sample frame `at` with the next received block.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct AudioGap {
    /// Sample frame of the WAV where the samples after the gap start.
    pub at: u64,
    /// Sample frames missing there.
    pub missing: u64,
}

/// An episode's audio, as the episodes table records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeAudio {
    /// The WAV, relative to the dataset root.
    pub path: String,
    /// Hz.
    pub sample_rate: u32,
    /// `CLOCK_MONOTONIC` ns of the WAV's first sample.
    pub first_sample_ns: i64,
    /// Sample frames in the WAV.
    pub frames: u64,
    /// Sample frames missing (sum of the gaps).
    pub dropped_samples: u64,
    /// The gaps, in order.
    pub gaps: Vec<AudioGap>,
}

/// One row of the episodes table.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeMeta {
    /// Episode index.
    pub episode_index: u64,
    /// Its task(s).
    pub tasks: Vec<String>,
    /// Frames.
    pub length: u64,
    /// First dataset `index` of its frames.
    pub dataset_from_index: u64,
    /// One past its last.
    pub dataset_to_index: u64,
    /// The label.
    pub label: Label,
    /// `CLOCK_MONOTONIC` ns of frame 0 (0 for an episode without frames).
    pub start_ns: i64,
    /// Counted losses of the other streams.
    pub drops: Drops,
    /// The lag awmd injected into the executed commands during the episode, ms (`[teleop.lag]`;
    /// 0: none, and in datasets recorded before the column existed): the `action` column is the
    /// operator's command, the arm executed it this much later.
    pub lag_ms: u32,
    /// The audio, when the dataset records audio.
    pub audio: Option<EpisodeAudio>,
}

/// Episodes table column names beyond LeRobot's.
pub mod ep_col {
    /// Label word.
    pub const LABEL: &str = "awm/label";
    /// ns of frame 0.
    pub const START_NS: &str = "awm/start_monotonic_ns";
    /// WAV path ("" without audio).
    pub const AUDIO_PATH: &str = "awm/audio/path";
    /// Hz (0 without audio).
    pub const AUDIO_RATE: &str = "awm/audio/sample_rate";
    /// ns of the first sample.
    pub const AUDIO_FIRST_NS: &str = "awm/audio/first_sample_ns";
    /// Sample frames in the WAV.
    pub const AUDIO_FRAMES: &str = "awm/audio/frames";
    /// Sample frames missing.
    pub const AUDIO_DROPPED: &str = "awm/audio/dropped_samples";
    /// JSON list of `{at, missing}`.
    pub const AUDIO_GAPS: &str = "awm/audio/gaps";
    /// Drop counters.
    pub const DROPPED_FRAMES: &str = "awm/dropped/frames";
    /// See [`crate::Drops::camera`].
    pub const DROPPED_CAMERA: &str = "awm/dropped/camera";
    /// See [`crate::Drops::arm_state`].
    pub const DROPPED_ARM: &str = "awm/dropped/arm_state";
    /// See [`crate::Drops::teleop`].
    pub const DROPPED_TELEOP: &str = "awm/dropped/teleop";
    /// See [`crate::Drops::executed`].
    pub const DROPPED_EXECUTED: &str = "awm/dropped/executed";
    /// See [`crate::EpisodeMeta::lag_ms`] (optional when reading).
    pub const TELEOP_LAG_MS: &str = "awm/teleop/lag_ms";
}

/// Writes the episodes table (all rows) to `path`.
pub fn write_episodes(path: &Path, info: &Info, eps: &[EpisodeMeta]) -> Result<()> {
    let i = |f: &dyn Fn(&EpisodeMeta) -> i64| Col::I64(eps.iter().map(f).collect());
    let s = |f: &dyn Fn(&EpisodeMeta) -> String| Col::Str(eps.iter().map(f).collect());
    let chunk = |e: &EpisodeMeta| (e.episode_index / info.chunks_size) as i64;
    let file = |e: &EpisodeMeta| (e.episode_index % info.chunks_size) as i64;
    fn a(e: &EpisodeMeta) -> Option<&EpisodeAudio> {
        e.audio.as_ref()
    }
    let cols: Vec<(&str, Col)> = vec![
        ("episode_index", i(&|e| e.episode_index as i64)),
        (
            "tasks",
            Col::StrList(eps.iter().map(|e| e.tasks.clone()).collect()),
        ),
        ("length", i(&|e| e.length as i64)),
        ("data/chunk_index", i(&chunk)),
        ("data/file_index", i(&file)),
        ("dataset_from_index", i(&|e| e.dataset_from_index as i64)),
        ("dataset_to_index", i(&|e| e.dataset_to_index as i64)),
        ("meta/episodes/chunk_index", i(&|_| 0)),
        ("meta/episodes/file_index", i(&|_| 0)),
        (ep_col::LABEL, s(&|e| e.label.as_str().into())),
        (ep_col::START_NS, i(&|e| e.start_ns)),
        (
            ep_col::AUDIO_PATH,
            s(&|e| a(e).map_or(String::new(), |a| a.path.clone())),
        ),
        (
            ep_col::AUDIO_RATE,
            i(&|e| a(e).map_or(0, |a| i64::from(a.sample_rate))),
        ),
        (
            ep_col::AUDIO_FIRST_NS,
            i(&|e| a(e).map_or(0, |a| a.first_sample_ns)),
        ),
        (
            ep_col::AUDIO_FRAMES,
            i(&|e| a(e).map_or(0, |a| a.frames as i64)),
        ),
        (
            ep_col::AUDIO_DROPPED,
            i(&|e| a(e).map_or(0, |a| a.dropped_samples as i64)),
        ),
        (
            ep_col::AUDIO_GAPS,
            s(&|e| {
                a(e).map_or("[]".into(), |a| {
                    serde_json::to_string(&a.gaps).unwrap_or_default()
                })
            }),
        ),
        (ep_col::DROPPED_FRAMES, i(&|e| e.drops.frames as i64)),
        (ep_col::DROPPED_CAMERA, i(&|e| e.drops.camera as i64)),
        (ep_col::DROPPED_ARM, i(&|e| e.drops.arm_state as i64)),
        (ep_col::DROPPED_TELEOP, i(&|e| e.drops.teleop as i64)),
        (ep_col::DROPPED_EXECUTED, i(&|e| e.drops.executed as i64)),
        (ep_col::TELEOP_LAG_MS, i(&|e| i64::from(e.lag_ms))),
    ];
    write_table(path, &cols, Vec::new())
}

/// Reads the episodes table at `path` (rows in file order).
pub fn read_episodes(path: &Path, has_audio: bool) -> Result<Vec<EpisodeMeta>> {
    let t = TableReader::open(path)?;
    let has_lag = t.column_names().iter().any(|n| n == ep_col::TELEOP_LAG_MS);
    let mut eps = Vec::new();
    t.for_each_row(None, |_, r| {
        let u = |name: &str| -> Result<u64> {
            let v = r.i64(name)?;
            u64::try_from(v).map_err(|_| RecordError::field(path, name, format!("negative: {v}")))
        };
        let label = r.str(ep_col::LABEL)?;
        let audio = if has_audio {
            let gaps_text = r.str(ep_col::AUDIO_GAPS)?;
            Some(EpisodeAudio {
                path: r.str(ep_col::AUDIO_PATH)?,
                sample_rate: u32::try_from(u(ep_col::AUDIO_RATE)?)
                    .map_err(|_| RecordError::field(path, ep_col::AUDIO_RATE, "too large"))?,
                first_sample_ns: r.i64(ep_col::AUDIO_FIRST_NS)?,
                frames: u(ep_col::AUDIO_FRAMES)?,
                dropped_samples: u(ep_col::AUDIO_DROPPED)?,
                gaps: serde_json::from_str(&gaps_text).map_err(|e| {
                    RecordError::field(path, ep_col::AUDIO_GAPS, format!("not a gap list: {e}"))
                })?,
            })
        } else {
            None
        };
        eps.push(EpisodeMeta {
            episode_index: u("episode_index")?,
            tasks: r.str_list("tasks")?,
            length: u("length")?,
            dataset_from_index: u("dataset_from_index")?,
            dataset_to_index: u("dataset_to_index")?,
            label: Label::parse(&label).ok_or_else(|| {
                RecordError::field(path, ep_col::LABEL, format!("unknown label {label:?}"))
            })?,
            start_ns: r.i64(ep_col::START_NS)?,
            drops: Drops {
                frames: u(ep_col::DROPPED_FRAMES)?,
                camera: u(ep_col::DROPPED_CAMERA)?,
                arm_state: u(ep_col::DROPPED_ARM)?,
                teleop: u(ep_col::DROPPED_TELEOP)?,
                executed: u(ep_col::DROPPED_EXECUTED)?,
            },
            lag_ms: if has_lag {
                let v = u(ep_col::TELEOP_LAG_MS)?;
                if v > u64::from(awm_ipc::TELEOP_LAG_MAX_MS) {
                    return Err(RecordError::field(
                        path,
                        ep_col::TELEOP_LAG_MS,
                        format!("{v} ms: above {} ms", awm_ipc::TELEOP_LAG_MAX_MS),
                    ));
                }
                v as u32
            } else {
                0
            },
            audio,
        });
        Ok(())
    })?;
    Ok(eps)
}

/// Writes `meta/tasks.parquet` as pandas writes `DataFrame({"task_index": ..}, index=tasks)`:
/// a `task_index` column and the task strings as the (unnamed) index, described in the
/// `pandas` metadata key so that `pd.read_parquet(..).iloc[i].name` is the task string.
pub fn write_tasks(path: &Path, tasks: &[String]) -> Result<()> {
    let pandas = serde_json::json!({
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": null}
        ],
        "attributes": {},
        "creator": {"library": "awm-record", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.0"
    });
    let cols = vec![
        ("task_index", Col::I64((0..tasks.len() as i64).collect())),
        ("__index_level_0__", Col::Str(tasks.to_vec())),
    ];
    write_table(path, &cols, vec![("pandas".into(), pandas.to_string())])
}

/// Reads `meta/tasks.parquet`: the task strings by `task_index`.
pub fn read_tasks(path: &Path) -> Result<Vec<String>> {
    let t = TableReader::open(path)?;
    let mut tasks: Vec<Option<String>> = vec![None; usize::try_from(t.num_rows()).unwrap_or(0)];
    let names = t.column_names();
    let task_col = if names.iter().any(|n| n == "__index_level_0__") {
        "__index_level_0__"
    } else {
        "task"
    };
    t.for_each_row(Some(&["task_index", task_col]), |row, r| {
        let i = r.i64("task_index")?;
        let slot = usize::try_from(i)
            .ok()
            .and_then(|i| tasks.get_mut(i))
            .ok_or_else(|| {
                RecordError::field(path, "task_index", format!("row {row}: {i} out of range"))
            })?;
        *slot = Some(r.str(task_col)?);
        Ok(())
    })?;
    tasks
        .into_iter()
        .enumerate()
        .map(|(i, t)| {
            t.ok_or_else(|| RecordError::field(path, "task_index", format!("{i} missing")))
        })
        .collect()
}
