//! Writing: [`Dataset`] (create/open, crash recovery) and [`EpisodeWriter`] (one episode in its
//! staging folder, committed at [`EpisodeWriter::finish`]).
//!
//! Commit protocol (crash-safe at every step):
//! 1. the episode's parquet and WAV are finished and fsynced in `awm/staging/episode-N/`;
//! 2. the new meta files are written beside their targets as `*.tmp` and fsynced;
//! 3. `COMMIT.json` (the list of renames) is written into the staging folder (tmp, fsync,
//!    rename): from here on the episode is part of the dataset;
//! 4. the renames are done (data, audio, episodes, tasks, stats, info last), folders fsynced;
//! 5. the staging folder is removed.
//!
//! [`Dataset::open`] finds what a crash left: a staging folder with `COMMIT.json` has its renames
//! redone (each is idempotent); one without is moved to `awm/interrupted/` with an
//! `INTERRUPTED.json` marker, and stray `*.tmp` meta files are removed. Files of earlier
//! episodes are never written again, only the small meta files are replaced (atomically).

use std::fs::{self, File};
use std::io::{BufWriter, Write as _};
use std::os::fd::AsRawFd as _;
use std::path::{Path, PathBuf};

use hound::{WavSpec, WavWriter};
use serde::{Deserialize, Serialize};

use crate::error::{RecordError, Result};
use crate::layout::{
    self, AudioGap, Drops, EpisodeAudio, EpisodeMeta, INFO_PATH, INTERRUPTED_DIR, Info, Label,
    STAGING_DIR, STATS_PATH, SampleFormat, TASKS_PATH, col,
};
use crate::stats::{self, Acc, Stats};
use crate::table::{Col, TableWriter};

/// The microphone stream of a dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AudioConfig {
    /// Hz.
    pub sample_rate: u32,
    /// Interleaved channels (awmd publishes mono: 1).
    pub channels: u16,
    /// The format the samples arrive in, stored as is.
    pub format: SampleFormat,
}

/// What a dataset records; fixed when it is created.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DatasetConfig {
    /// Frames per second (awmd's control loop: 20).
    pub fps: u32,
    /// `info.json`'s `robot_type`.
    pub robot_type: String,
    /// Camera image width, pixels (RGB8).
    pub image_width: u32,
    /// Camera image height, pixels.
    pub image_height: u32,
    /// The microphone, or `None` for a dataset without audio.
    pub audio: Option<AudioConfig>,
}

impl DatasetConfig {
    fn check(&self) -> Result<()> {
        let bad = |what: &str, message: &str| {
            Err(RecordError::Invalid {
                what: format!("dataset config: {what}"),
                message: message.into(),
            })
        };
        if self.fps == 0 {
            return bad("fps", "must be > 0");
        }
        if self.image_width == 0 || self.image_height == 0 {
            return bad("image size", "must be > 0");
        }
        if let Some(a) = self.audio
            && (a.sample_rate == 0 || a.channels == 0)
        {
            return bad("audio", "sample rate and channels must be > 0");
        }
        Ok(())
    }

    fn from_info(info: &Info) -> Self {
        Self {
            fps: info.fps,
            robot_type: info.robot_type.clone().unwrap_or_default(),
            image_width: info.awm.image_width,
            image_height: info.awm.image_height,
            audio: info.awm.audio.as_ref().map(|a| AudioConfig {
                sample_rate: a.sample_rate,
                channels: a.channels,
                format: a.format,
            }),
        }
    }
}

/// What [`Dataset::open`] did with a staging folder it found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Recovered {
    /// The episode had been committed; its interrupted renames were finished.
    Completed {
        /// Its index.
        episode_index: u64,
    },
    /// The episode was being recorded; its folder was moved aside and marked.
    Interrupted {
        /// The folder under `awm/interrupted/`.
        moved_to: PathBuf,
    },
}

/// An open dataset, for writing. Holds an exclusive lock (`awm/lock`) while alive.
#[derive(Debug)]
pub struct Dataset {
    root: PathBuf,
    info: Info,
    tasks: Vec<String>,
    episodes: Vec<EpisodeMeta>,
    stats: Stats,
    recovered: Vec<Recovered>,
    _lock: File,
}

#[derive(Debug, Serialize, Deserialize)]
struct StagingInfo {
    episode_index: u64,
    task: String,
}

#[derive(Debug, Serialize, Deserialize)]
struct Commit {
    episode_index: u64,
    /// (from, to), relative to the root.
    renames: Vec<(PathBuf, PathBuf)>,
}

/// The marker written into a folder moved to `awm/interrupted/`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct InterruptedMarker {
    /// The index the episode would have had.
    pub episode_index: Option<u64>,
    /// Its task.
    pub task: Option<String>,
    /// Why it is here.
    pub reason: String,
}

/// The name of the marker file in an interrupted folder.
pub const INTERRUPTED_MARKER: &str = "INTERRUPTED.json";

fn io(path: &Path, op: &str) -> impl FnOnce(std::io::Error) -> RecordError {
    let path = path.to_path_buf();
    let op = op.to_string();
    move |e| RecordError::io(path, op, e)
}

fn fsync_dir(dir: &Path) -> Result<()> {
    File::open(dir)
        .and_then(|f| f.sync_all())
        .map_err(io(dir, "fsync folder"))
}

fn mkdirs(dir: &Path) -> Result<()> {
    fs::create_dir_all(dir).map_err(io(dir, "create folder"))
}

/// Writes `bytes` to `path.tmp`, fsyncs it; returns the tmp path (renamed by the caller).
fn write_tmp(path: &Path, bytes: &[u8]) -> Result<PathBuf> {
    let tmp = tmp_path(path);
    let mut f = File::create(&tmp).map_err(io(&tmp, "create"))?;
    f.write_all(bytes).map_err(io(&tmp, "write"))?;
    f.sync_all().map_err(io(&tmp, "fsync"))?;
    Ok(tmp)
}

fn tmp_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".tmp");
    PathBuf::from(s)
}

/// Replaces `path` atomically with `bytes` (tmp, fsync, rename, fsync folder).
fn replace_file(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = write_tmp(path, bytes)?;
    fs::rename(&tmp, path).map_err(io(&tmp, &format!("rename to {}", path.display())))?;
    fsync_dir(path.parent().unwrap_or(Path::new(".")))
}

fn info_json(info: &Info) -> Vec<u8> {
    let mut v = serde_json::to_vec_pretty(info).unwrap_or_default();
    v.push(b'\n');
    v
}

fn lock(root: &Path) -> Result<File> {
    let dir = root.join("awm");
    mkdirs(&dir)?;
    let path = dir.join("lock");
    let f = fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(io(&path, "open"))?;
    // SAFETY: flock on a valid, open descriptor.
    let r = unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if r != 0 {
        return Err(RecordError::io(
            &path,
            "lock (is another recorder writing this dataset?)",
            std::io::Error::last_os_error(),
        ));
    }
    Ok(f)
}

impl Dataset {
    /// Creates a new dataset in `root` (which may exist but must not hold a dataset).
    pub fn create(root: impl AsRef<Path>, config: DatasetConfig) -> Result<Self> {
        config.check()?;
        let root = root.as_ref().to_path_buf();
        if root.join(INFO_PATH).exists() {
            return Err(RecordError::Invalid {
                what: root.join(INFO_PATH).display().to_string(),
                message: "a dataset already exists here (use open)".into(),
            });
        }
        mkdirs(&root.join("meta/episodes/chunk-000"))?;
        let lock = lock(&root)?;
        let info = Info::new(&config);
        let tasks = Vec::new();
        layout::write_tasks(&root.join(TASKS_PATH), &tasks)?;
        replace_file(&root.join(INFO_PATH), &info_json(&info))?;
        Ok(Self {
            root,
            info,
            tasks,
            episodes: Vec::new(),
            stats: Stats::new(),
            recovered: Vec::new(),
            _lock: lock,
        })
    }

    /// Opens an existing dataset for writing, first recovering what a crash left (see the
    /// module doc; [`recovered`](Self::recovered) says what was done).
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        Info::load(&root)?;
        let lock = lock(&root)?;
        let recovered = recover(&root)?;
        let mut info = Info::load(&root)?;
        let n_interrupted = recovered
            .iter()
            .filter(|r| matches!(r, Recovered::Interrupted { .. }))
            .count() as u64;
        if n_interrupted > 0 {
            info.awm.interrupted_episodes += n_interrupted;
            replace_file(&root.join(INFO_PATH), &info_json(&info))?;
        }
        let has_audio = info.awm.audio.is_some();
        let episodes_path = root.join(layout::EPISODES_PATH);
        let episodes = if episodes_path.exists() {
            layout::read_episodes(&episodes_path, has_audio)?
        } else {
            Vec::new()
        };
        if episodes.len() as u64 != info.total_episodes {
            return Err(RecordError::field(
                root.join(INFO_PATH),
                "total_episodes",
                format!(
                    "{} but {} lists {}",
                    info.total_episodes,
                    episodes_path.display(),
                    episodes.len()
                ),
            ));
        }
        let tasks = layout::read_tasks(&root.join(TASKS_PATH))?;
        let stats = stats::load(&root.join(STATS_PATH))?;
        Ok(Self {
            root,
            info,
            tasks,
            episodes,
            stats,
            recovered,
            _lock: lock,
        })
    }

    /// Opens the dataset in `root` if there is one (its configuration must equal `config`),
    /// else creates it.
    pub fn open_or_create(root: impl AsRef<Path>, config: DatasetConfig) -> Result<Self> {
        let root = root.as_ref();
        if !root.join(INFO_PATH).exists() {
            return Self::create(root, config);
        }
        let ds = Self::open(root)?;
        let have = DatasetConfig::from_info(&ds.info);
        if have != config {
            return Err(RecordError::Invalid {
                what: root.join(INFO_PATH).display().to_string(),
                message: format!("the dataset was recorded with {have:?}, not {config:?}"),
            });
        }
        Ok(ds)
    }

    /// The dataset folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `meta/info.json` as it is now.
    pub fn info(&self) -> &Info {
        &self.info
    }

    /// The finished episodes.
    pub fn episodes(&self) -> &[EpisodeMeta] {
        &self.episodes
    }

    /// What [`open`](Self::open) recovered.
    pub fn recovered(&self) -> &[Recovered] {
        &self.recovered
    }

    /// Starts recording episode number [`Info::total_episodes`] of `task` in a staging folder.
    pub fn begin_episode(&mut self, task: &str) -> Result<EpisodeWriter<'_>> {
        if task.is_empty() {
            return Err(RecordError::Invalid {
                what: "episode task".into(),
                message: "empty".into(),
            });
        }
        let episode_index = self.info.total_episodes;
        let staging = self
            .root
            .join(STAGING_DIR)
            .join(format!("episode-{episode_index:06}"));
        if staging.exists() {
            return Err(RecordError::Invalid {
                what: staging.display().to_string(),
                message: "an episode is already being recorded".into(),
            });
        }
        mkdirs(&staging)?;
        replace_file(
            &staging.join("episode.json"),
            &serde_json::to_vec(&StagingInfo {
                episode_index,
                task: task.into(),
            })
            .unwrap_or_default(),
        )?;
        fsync_dir(&self.root.join(STAGING_DIR))?;
        let task_index = self
            .tasks
            .iter()
            .position(|t| t == task)
            .unwrap_or(self.tasks.len()) as i64;
        let data_path = staging.join("data.parquet");
        let table = TableWriter::create(&data_path, &frame_schema(), Vec::new())?;
        let audio = match self.info.awm.audio.as_ref() {
            None => None,
            Some(a) => {
                let path = staging.join("audio.wav");
                let spec = WavSpec {
                    channels: a.channels,
                    sample_rate: a.sample_rate,
                    bits_per_sample: match a.format {
                        SampleFormat::F32 => 32,
                        SampleFormat::I16 => 16,
                    },
                    sample_format: match a.format {
                        SampleFormat::F32 => hound::SampleFormat::Float,
                        SampleFormat::I16 => hound::SampleFormat::Int,
                    },
                };
                let file = File::create(&path).map_err(io(&path, "create"))?;
                let wav =
                    WavWriter::new(BufWriter::new(file), spec).map_err(|e| RecordError::Wav {
                        path: path.clone(),
                        source: e,
                    })?;
                Some(AudioState {
                    path,
                    wav,
                    rate: a.sample_rate,
                    channels: a.channels,
                    format: a.format,
                    first_ns: None,
                    frames: 0,
                    dropped: 0,
                    gaps: Vec::new(),
                })
            }
        };
        let mut acc = Stats::new();
        for (name, f) in &self.info.features.0 {
            let image = f.dtype == "image";
            let dim = if image {
                3
            } else {
                f.shape.first().copied().unwrap_or(1) as usize
            };
            acc.insert(name.clone(), Acc::new(dim, image));
        }
        Ok(EpisodeWriter {
            ds: self,
            staging,
            data_path,
            task: task.into(),
            task_index,
            episode_index,
            table: Some(table),
            buf: empty_frame_cols(),
            buf_bytes: 0,
            frames: 0,
            start_ns: 0,
            last_ns: None,
            drops: Drops::default(),
            lag_ms: 0,
            audio,
            stats: acc,
            rows_per_group: DEFAULT_ROWS_PER_GROUP,
        })
    }
}

/// Frames per row group unless [`EpisodeWriter::set_rows_per_group`] says otherwise (a row
/// group is also flushed once its images pass 16 MiB).
pub const DEFAULT_ROWS_PER_GROUP: usize = 64;
const MAX_GROUP_BYTES: usize = 16 << 20;

fn frame_schema() -> Vec<(&'static str, Col)> {
    let names = [
        col::STATE,
        col::ACTION,
        col::IMAGE,
        col::TIMESTAMP,
        col::FRAME_INDEX,
        col::EPISODE_INDEX,
        col::INDEX,
        col::TASK_INDEX,
        col::EXECUTED,
        col::ARM_MODE,
        col::MONOTONIC_NS,
    ];
    names.into_iter().zip(empty_frame_cols()).collect()
}

fn empty_frame_cols() -> Vec<Col> {
    let list = |width| Col::F32List {
        width,
        values: Vec::new(),
    };
    vec![
        list(12),
        list(6),
        Col::Image(Vec::new()),
        Col::F32(Vec::new()),
        Col::I64(Vec::new()),
        Col::I64(Vec::new()),
        Col::I64(Vec::new()),
        Col::I64(Vec::new()),
        list(6),
        Col::I64(Vec::new()),
        Col::I64(Vec::new()),
    ]
}

fn recover(root: &Path) -> Result<Vec<Recovered>> {
    let staging_root = root.join(STAGING_DIR);
    let mut out = Vec::new();
    let mut dirs: Vec<PathBuf> = match fs::read_dir(&staging_root) {
        Ok(rd) => rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir())
            .collect(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(e) => return Err(RecordError::io(&staging_root, "list", e)),
    };
    dirs.sort();
    for dir in dirs {
        let commit_path = dir.join("COMMIT.json");
        let commit: Option<Commit> = fs::read(&commit_path)
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok());
        if let Some(c) = commit {
            apply_renames(root, &c.renames)?;
            fs::remove_dir_all(&dir).map_err(io(&dir, "remove"))?;
            tracing::warn!(
                episode = c.episode_index,
                "finished the commit of an episode a crash interrupted"
            );
            out.push(Recovered::Completed {
                episode_index: c.episode_index,
            });
            continue;
        }
        let staged: Option<StagingInfo> = fs::read(dir.join("episode.json"))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok());
        let inter_root = root.join(INTERRUPTED_DIR);
        mkdirs(&inter_root)?;
        let base = dir
            .file_name()
            .map_or("episode".into(), |n| n.to_string_lossy().into_owned());
        let mut target = inter_root.join(&base);
        let mut k = 1;
        while target.exists() {
            target = inter_root.join(format!("{base}-{k}"));
            k += 1;
        }
        let marker = InterruptedMarker {
            episode_index: staged.as_ref().map(|s| s.episode_index),
            task: staged.map(|s| s.task),
            reason: "found in awm/staging when the dataset was opened: the recorder stopped \
                     (crash, kill, power) before the episode was finished; its files may be \
                     incomplete and it is not part of the dataset"
                .into(),
        };
        replace_file(
            &dir.join(INTERRUPTED_MARKER),
            &serde_json::to_vec_pretty(&marker).unwrap_or_default(),
        )?;
        fs::rename(&dir, &target).map_err(io(&dir, &format!("rename to {}", target.display())))?;
        fsync_dir(&inter_root)?;
        tracing::warn!(folder = %target.display(), "moved an interrupted episode aside");
        out.push(Recovered::Interrupted { moved_to: target });
    }
    if !out.is_empty() {
        fsync_dir(&staging_root)?;
    }
    // Meta files half-written by a commit that never reached COMMIT.json.
    for p in [INFO_PATH, STATS_PATH, TASKS_PATH, layout::EPISODES_PATH] {
        let tmp = tmp_path(&root.join(p));
        if tmp.exists() {
            fs::remove_file(&tmp).map_err(io(&tmp, "remove"))?;
        }
    }
    Ok(out)
}

fn apply_renames(root: &Path, renames: &[(PathBuf, PathBuf)]) -> Result<()> {
    for (from, to) in renames {
        let (from, to) = (root.join(from), root.join(to));
        if from.exists() {
            if let Some(parent) = to.parent() {
                mkdirs(parent)?;
            }
            fs::rename(&from, &to).map_err(io(&from, &format!("rename to {}", to.display())))?;
            fsync_dir(to.parent().unwrap_or(root))?;
        }
    }
    Ok(())
}

struct AudioState {
    path: PathBuf,
    wav: WavWriter<BufWriter<File>>,
    rate: u32,
    channels: u16,
    format: SampleFormat,
    first_ns: Option<i64>,
    frames: u64,
    dropped: u64,
    gaps: Vec<AudioGap>,
}

/// Audio samples as they arrive (interleaved when there are several channels).
#[derive(Debug, Clone, Copy)]
pub enum AudioSamples<'a> {
    /// 32-bit float.
    F32(&'a [f32]),
    /// 16-bit integer.
    I16(&'a [i16]),
}

impl AudioSamples<'_> {
    fn len(&self) -> usize {
        match self {
            AudioSamples::F32(s) => s.len(),
            AudioSamples::I16(s) => s.len(),
        }
    }
}

/// One frame (one control tick) of the recording.
#[derive(Debug, Clone, Copy)]
pub struct FrameRow<'a> {
    /// `CLOCK_MONOTONIC` ns of the tick (strictly increasing within an episode).
    pub monotonic_ns: i64,
    /// Tool pose x, y, z (m), theta_x, theta_y, theta_z (Kortex's Euler angles, degrees as the
    /// arm reports them) and the measured tool twist (m/s, rad/s).
    pub state: [f32; 12],
    /// The teleop command twist.
    pub action: [f32; 6],
    /// The twist awmd executed (published).
    pub executed: [f32; 6],
    /// `awm_ipc::ArmMode` wire value.
    pub arm_mode: i64,
    /// The latest camera image, RGB8, `width * height * 3` bytes, row-major.
    pub image_rgb: &'a [u8],
}

/// Which stream lost items ([`EpisodeWriter::note_dropped`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// Whole frames.
    Frames,
    /// Camera images.
    Camera,
    /// `ArmState` messages.
    ArmState,
    /// Teleop messages.
    Teleop,
    /// Executed twist commands.
    Executed,
}

/// One episode being recorded into its staging folder. Dropping it without
/// [`finish`](Self::finish) or [`abort`](Self::abort) leaves the folder as a crash would: the next
/// [`Dataset::open`] marks it interrupted.
pub struct EpisodeWriter<'a> {
    ds: &'a mut Dataset,
    staging: PathBuf,
    data_path: PathBuf,
    task: String,
    task_index: i64,
    episode_index: u64,
    table: Option<TableWriter>,
    buf: Vec<Col>,
    buf_bytes: usize,
    frames: u64,
    start_ns: i64,
    last_ns: Option<i64>,
    drops: Drops,
    lag_ms: u32,
    audio: Option<AudioState>,
    stats: Stats,
    rows_per_group: usize,
}

impl std::fmt::Debug for EpisodeWriter<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EpisodeWriter")
            .field("staging", &self.staging)
            .field("episode_index", &self.episode_index)
            .field("frames", &self.frames)
            .finish_non_exhaustive()
    }
}

fn encode_png(rgb: &[u8], w: u32, h: u32) -> std::result::Result<Vec<u8>, png::EncodingError> {
    let mut out = Vec::with_capacity(rgb.len() / 2);
    let mut enc = png::Encoder::new(&mut out, w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    let mut wr = enc.write_header()?;
    wr.write_image_data(rgb)?;
    wr.finish()?;
    Ok(out)
}

impl EpisodeWriter<'_> {
    /// The episode's index.
    pub fn episode_index(&self) -> u64 {
        self.episode_index
    }

    /// Whether the dataset records audio.
    pub fn has_audio(&self) -> bool {
        self.audio.is_some()
    }

    /// Frames pushed so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Frames per row group (default [`DEFAULT_ROWS_PER_GROUP`], at least 1).
    pub fn set_rows_per_group(&mut self, rows: usize) {
        self.rows_per_group = rows.max(1);
    }

    /// Appends one frame (encodes its image as PNG; written to disk a row group at a time).
    pub fn push_frame(&mut self, f: &FrameRow<'_>) -> Result<()> {
        let what = |field: &str| {
            format!(
                "episode {} frame {}: {field}",
                self.episode_index, self.frames
            )
        };
        let (w, h) = (self.ds.info.awm.image_width, self.ds.info.awm.image_height);
        let want = w as usize * h as usize * 3;
        if f.image_rgb.len() != want {
            return Err(RecordError::Invalid {
                what: what("image_rgb"),
                message: format!(
                    "{} bytes, a {w}x{h} RGB8 image has {want}",
                    f.image_rgb.len()
                ),
            });
        }
        for (field, v) in [
            ("state", &f.state[..]),
            ("action", &f.action[..]),
            ("executed", &f.executed[..]),
        ] {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(RecordError::Invalid {
                    what: what(&format!("{field}[{i}]")),
                    message: format!("not finite: {}", v[i]),
                });
            }
        }
        if let Some(last) = self.last_ns {
            if f.monotonic_ns <= last {
                return Err(RecordError::Invalid {
                    what: what("monotonic_ns"),
                    message: format!(
                        "{} is not after the previous frame's {last}",
                        f.monotonic_ns
                    ),
                });
            }
        } else {
            self.start_ns = f.monotonic_ns;
        }
        let png = encode_png(f.image_rgb, w, h).map_err(|e| RecordError::Png {
            path: self.data_path.clone(),
            what: what("image_rgb"),
            message: e.to_string(),
        })?;
        let fi = self.frames as i64;
        let index = self.ds.info.total_frames as i64 + fi;
        let ts = (self.frames as f64 / f64::from(self.ds.info.fps)) as f32;
        self.buf_bytes += png.len();
        let [
            state,
            action,
            image,
            tcol,
            fcol,
            ecol,
            icol,
            kcol,
            exec,
            mode,
            mono,
        ] = &mut self.buf[..]
        else {
            unreachable!("the frame schema has 11 columns")
        };
        let push_list = |c: &mut Col, v: &[f32]| {
            if let Col::F32List { values, .. } = c {
                values.extend_from_slice(v);
            }
        };
        let push_i = |c: &mut Col, v: i64| {
            if let Col::I64(values) = c {
                values.push(v);
            }
        };
        push_list(state, &f.state);
        push_list(action, &f.action);
        push_list(exec, &f.executed);
        if let Col::Image(v) = image {
            v.push(png);
        }
        if let Col::F32(v) = tcol {
            v.push(ts);
        }
        push_i(fcol, fi);
        push_i(ecol, self.episode_index as i64);
        push_i(icol, index);
        push_i(kcol, self.task_index);
        push_i(mode, f.arm_mode);
        push_i(mono, f.monotonic_ns);
        self.accumulate(f, ts, fi, index);
        self.frames += 1;
        self.last_ns = Some(f.monotonic_ns);
        if self.buf[0].rows() >= self.rows_per_group || self.buf_bytes >= MAX_GROUP_BYTES {
            self.flush()?;
        }
        Ok(())
    }

    fn accumulate(&mut self, f: &FrameRow<'_>, ts: f32, fi: i64, index: i64) {
        let to64 = |v: &[f32]| v.iter().map(|&x| f64::from(x)).collect::<Vec<_>>();
        let mut put = |name: &str, v: &[f64]| {
            if let Some(a) = self.stats.get_mut(name) {
                a.push(v);
            }
        };
        put(col::STATE, &to64(&f.state));
        put(col::ACTION, &to64(&f.action));
        put(col::EXECUTED, &to64(&f.executed));
        put(col::TIMESTAMP, &[f64::from(ts)]);
        put(col::FRAME_INDEX, &[fi as f64]);
        put(col::EPISODE_INDEX, &[self.episode_index as f64]);
        put(col::INDEX, &[index as f64]);
        put(col::TASK_INDEX, &[self.task_index as f64]);
        put(col::ARM_MODE, &[f.arm_mode as f64]);
        put(col::MONOTONIC_NS, &[f.monotonic_ns as f64]);
        // Images: per channel in [0, 1], over a subsample of about 4096 pixels per frame.
        if let Some(a) = self.stats.get_mut(col::IMAGE) {
            let px = f.image_rgb.len() / 3;
            let step = (px / 4096).max(1);
            for p in (0..px).step_by(step) {
                let c = &f.image_rgb[3 * p..3 * p + 3];
                a.push(&[
                    f64::from(c[0]) / 255.0,
                    f64::from(c[1]) / 255.0,
                    f64::from(c[2]) / 255.0,
                ]);
            }
        }
    }

    fn flush(&mut self) -> Result<()> {
        if self.buf[0].rows() == 0 {
            return Ok(());
        }
        let cols = std::mem::replace(&mut self.buf, empty_frame_cols());
        self.buf_bytes = 0;
        if let Some(t) = self.table.as_mut() {
            t.write(&cols)?;
        }
        if let Some(a) = self.audio.as_mut() {
            a.wav.flush().map_err(|e| RecordError::Wav {
                path: a.path.clone(),
                source: e,
            })?;
        }
        Ok(())
    }

    /// Appends an audio block whose first sample was captured at `first_sample_ns`
    /// (`CLOCK_MONOTONIC`). The WAV holds only received samples: a block that starts later than
    /// the sample clock expects by more than half its own length is a gap, counted as dropped
    /// samples and listed (`awm/audio/gaps`), never filled with silence. A block that starts
    /// early (clock jitter) is appended as is.
    pub fn push_audio(&mut self, first_sample_ns: i64, samples: AudioSamples<'_>) -> Result<()> {
        let ep = self.episode_index;
        let Some(a) = self.audio.as_mut() else {
            return Err(RecordError::Invalid {
                what: format!("episode {ep}: audio"),
                message: "the dataset was created without audio".into(),
            });
        };
        let ch = usize::from(a.channels);
        if !samples.len().is_multiple_of(ch) {
            return Err(RecordError::Invalid {
                what: format!("episode {ep}: audio block"),
                message: format!(
                    "{} samples is not a whole number of {ch}-channel frames",
                    samples.len()
                ),
            });
        }
        let n = (samples.len() / ch) as u64;
        if n == 0 {
            return Ok(());
        }
        match (a.format, samples) {
            (SampleFormat::F32, AudioSamples::F32(_))
            | (SampleFormat::I16, AudioSamples::I16(_)) => {}
            _ => {
                return Err(RecordError::Invalid {
                    what: format!("episode {ep}: audio block"),
                    message: format!("the dataset stores {:?} samples", a.format),
                });
            }
        }
        let rate = f64::from(a.rate);
        match a.first_ns {
            None => a.first_ns = Some(first_sample_ns),
            Some(t0) => {
                let expected = t0 as f64 + (a.frames + a.dropped) as f64 * 1e9 / rate;
                let late_ns = first_sample_ns as f64 - expected;
                let block_ns = n as f64 * 1e9 / rate;
                if late_ns > block_ns / 2.0 {
                    let missing = (late_ns * rate / 1e9).round() as u64;
                    a.dropped += missing;
                    a.gaps.push(AudioGap {
                        at: a.frames,
                        missing,
                    });
                }
            }
        }
        let path = a.path.clone();
        let wav = |e| RecordError::Wav {
            path: path.clone(),
            source: e,
        };
        match samples {
            AudioSamples::F32(s) => {
                for &x in s {
                    a.wav.write_sample(x).map_err(wav)?;
                }
            }
            AudioSamples::I16(s) => {
                for &x in s {
                    a.wav.write_sample(x).map_err(wav)?;
                }
            }
        }
        a.frames += n;
        Ok(())
    }

    /// Counts `n` items of `stream` lost (a full queue, a slow writer).
    pub fn note_dropped(&mut self, stream: Stream, n: u64) {
        let d = &mut self.drops;
        match stream {
            Stream::Frames => d.frames += n,
            Stream::Camera => d.camera += n,
            Stream::ArmState => d.arm_state += n,
            Stream::Teleop => d.teleop += n,
            Stream::Executed => d.executed += n,
        }
    }

    /// Notes the lag awmd injected into the executed commands (`TeleopState::lag_ms`, ms); the
    /// episode records the largest noted (`awm/teleop/lag_ms`; 0 when none).
    pub fn note_lag(&mut self, lag_ms: u32) {
        self.lag_ms = self.lag_ms.max(lag_ms);
    }

    /// Discards the episode (its staging folder is removed).
    pub fn abort(mut self) -> Result<()> {
        self.table = None;
        self.audio = None;
        fs::remove_dir_all(&self.staging).map_err(io(&self.staging, "remove"))?;
        fsync_dir(&self.ds.root.join(STAGING_DIR))
    }

    /// Finishes the episode with `label` and commits it to the dataset (module doc). An episode
    /// without frames is refused (and discarded).
    pub fn finish(mut self, label: Label) -> Result<EpisodeMeta> {
        if self.frames == 0 {
            let what = format!("episode {}", self.episode_index);
            self.abort()?;
            return Err(RecordError::Invalid {
                what,
                message: "no frames were recorded; the episode is discarded".into(),
            });
        }
        self.flush()?;
        if let Some(t) = self.table.take() {
            t.finish()?;
        }
        let root = self.ds.root.clone();
        let e = self.episode_index;
        let rel_data = self.ds.info.data_file(e);
        let rel_audio = self.ds.info.audio_file(e);
        let audio_meta = match self.audio.take() {
            None => None,
            Some(a) => {
                let path = a.path.clone();
                a.wav.finalize().map_err(|er| RecordError::Wav {
                    path: path.clone(),
                    source: er,
                })?;
                File::open(&path)
                    .and_then(|f| f.sync_all())
                    .map_err(io(&path, "fsync"))?;
                Some(EpisodeAudio {
                    path: rel_audio.to_string_lossy().into_owned(),
                    sample_rate: a.rate,
                    first_sample_ns: a.first_ns.unwrap_or(self.start_ns),
                    frames: a.frames,
                    dropped_samples: a.dropped,
                    gaps: a.gaps,
                })
            }
        };
        let has_audio = audio_meta.is_some();
        let meta = EpisodeMeta {
            episode_index: e,
            tasks: vec![self.task.clone()],
            length: self.frames,
            dataset_from_index: self.ds.info.total_frames,
            dataset_to_index: self.ds.info.total_frames + self.frames,
            label,
            start_ns: self.start_ns,
            drops: self.drops,
            lag_ms: self.lag_ms,
            audio: audio_meta,
        };
        // The new meta state.
        let mut tasks = self.ds.tasks.clone();
        if self.task_index as usize == tasks.len() {
            tasks.push(self.task.clone());
        }
        let mut episodes = self.ds.episodes.clone();
        episodes.push(meta.clone());
        let mut stats = self.ds.stats.clone();
        for (k, a) in &self.stats {
            stats
                .entry(k.clone())
                .or_insert_with(|| Acc::new(a.mean.len(), a.image))
                .merge(a);
        }
        let mut info = self.ds.info.clone();
        info.total_episodes += 1;
        info.total_frames += self.frames;
        info.total_tasks = tasks.len() as u64;
        info.splits = [("train".to_string(), format!("0:{}", info.total_episodes))].into();

        // 2. tmp files beside their targets.
        let ep_path = root.join(layout::EPISODES_PATH);
        mkdirs(ep_path.parent().unwrap_or(&root))?;
        layout::write_episodes(&tmp_path(&ep_path), &info, &episodes)?;
        let tasks_path = root.join(TASKS_PATH);
        layout::write_tasks(&tmp_path(&tasks_path), &tasks)?;
        write_tmp(&root.join(STATS_PATH), stats::to_json(&stats).as_bytes())?;
        write_tmp(&root.join(INFO_PATH), &info_json(&info))?;
        fsync_dir(&root.join("meta"))?;
        fsync_dir(ep_path.parent().unwrap_or(&root))?;

        // 3. the commit record.
        let rel = |p: &Path| p.strip_prefix(&root).unwrap_or(p).to_path_buf();
        let mut renames = vec![(rel(&self.data_path), rel_data)];
        if has_audio {
            renames.push((rel(&self.staging.join("audio.wav")), rel_audio));
        }
        for p in [layout::EPISODES_PATH, TASKS_PATH, STATS_PATH, INFO_PATH] {
            renames.push((rel(&tmp_path(&root.join(p))), PathBuf::from(p)));
        }
        let commit = Commit {
            episode_index: e,
            renames,
        };
        replace_file(
            &self.staging.join("COMMIT.json"),
            &serde_json::to_vec_pretty(&commit).unwrap_or_default(),
        )?;
        if testing::CRASH_AFTER_COMMIT.load(std::sync::atomic::Ordering::Relaxed) {
            // SAFETY: _exit ends the process at once (no destructors, no flush: as a crash).
            unsafe { libc::_exit(99) };
        }

        // 4. and 5.
        apply_renames(&root, &commit.renames)?;
        fs::remove_dir_all(&self.staging).map_err(io(&self.staging, "remove"))?;
        fsync_dir(&root.join(STAGING_DIR))?;

        self.ds.info = info;
        self.ds.tasks = tasks;
        self.ds.episodes = episodes;
        self.ds.stats = stats;
        tracing::info!(
            episode = e,
            frames = meta.length,
            label = label.as_str(),
            "episode recorded"
        );
        Ok(meta)
    }
}

/// Fault injection for the crash tests (not for use outside them).
#[doc(hidden)]
pub mod testing {
    use std::sync::atomic::AtomicBool;

    /// When set, [`EpisodeWriter::finish`](super::EpisodeWriter::finish) ends the process (`_exit`)
    /// right after its commit point (`COMMIT.json` written, no rename done yet).
    pub static CRASH_AFTER_COMMIT: AtomicBool = AtomicBool::new(false);
}
