//! Calibration: the numbers a deployment measures once and the daemon loads at start-up.
//!
//! Today that is the audio normalisation statistics ([`AudioCalibration`]) and the arm's motion
//! limits, workspace box and policy → arm frame transform ([`ArmCalibration`], the command
//! streamer's); the camera ROI joins the same file later. The file is TOML; its format is
//! documented in `calib/README.md` and read by the Python training code with
//! `calib/python/awm_calib.py`, so training and the daemon normalise with the same numbers.

pub mod arm;

use std::path::{Path, PathBuf};

pub use arm::{ArmCalibration, ArmFrames, BoxMode, LimitsConfig, WorkspaceConfig};

use awm_audio::frontend::Frontend;
use awm_audio::normalise::Normaliser;
use awm_audio::wav::read_wav;
use awm_audio::{AudioError, FbankConfig};
use serde::{Deserialize, Serialize};

/// The value of the `format` key.
pub const FORMAT: &str = "awm-calibration";
/// The file format version this build reads and writes.
pub const VERSION: u32 = 1;

/// Errors of calibration files and their computation.
#[derive(Debug, thiserror::Error)]
pub enum CalibError {
    /// The file could not be read or written.
    #[error("calibration file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not valid TOML for this format.
    #[error("calibration file {path}: {why}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message (with line and column).
        why: String,
    },
    /// The file parses but its values are unusable.
    #[error("calibration file {path}: {why}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        why: String,
    },
    /// The calibration was made for a different front end than the one running.
    #[error(
        "calibration file {path} was computed with fbank {field} = {file}, the front end uses {running}"
    )]
    Mismatch {
        /// The file.
        path: PathBuf,
        /// The differing parameter.
        field: &'static str,
        /// Its value in the file.
        file: String,
        /// The running value.
        running: String,
    },
    /// No input to compute statistics from.
    #[error("no WAV files under {0}")]
    NoInput(PathBuf),
    /// An input file failed in the audio front end.
    #[error(transparent)]
    Audio(#[from] AudioError),
}

/// The whole calibration file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFile {
    /// Always [`FORMAT`].
    pub format: String,
    /// [`VERSION`].
    pub version: u32,
    /// Audio front-end statistics.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub audio: Option<AudioCalibration>,
    /// The arm's limits, workspace box and frames (the command streamer's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arm: Option<ArmCalibration>,
}

/// Normalisation statistics of log-Mel features, with the front end they were computed with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AudioCalibration {
    /// The filterbank parameters the statistics belong to; checked against the running front end.
    pub fbank: FbankConfig,
    /// The statistics.
    pub stats: AudioStats,
    /// Clamp normalised values to [-1, 1].
    pub clip: bool,
}

/// Statistics over every value of every frame of the calibration set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AudioStats {
    /// Global minimum log energy (the normaliser's `min`).
    pub min: f64,
    /// Global maximum log energy (the normaliser's `max`).
    pub max: f64,
    /// Global mean.
    pub mean: f64,
    /// Global standard deviation (population).
    pub std: f64,
    /// Per-mel-bin minimum.
    pub bin_min: Vec<f64>,
    /// Per-mel-bin maximum.
    pub bin_max: Vec<f64>,
    /// Per-mel-bin mean.
    pub bin_mean: Vec<f64>,
    /// Per-mel-bin standard deviation (population).
    pub bin_std: Vec<f64>,
    /// Frames the statistics were computed from.
    pub frames: u64,
    /// The WAV files, relative to the folder given.
    pub files: Vec<String>,
}

impl CalibrationFile {
    /// A file holding audio statistics.
    pub fn with_audio(audio: AudioCalibration) -> Self {
        Self {
            format: FORMAT.into(),
            version: VERSION,
            audio: Some(audio),
            arm: None,
        }
    }

    /// A file holding the arm section only.
    pub fn with_arm(arm: ArmCalibration) -> Self {
        Self {
            format: FORMAT.into(),
            version: VERSION,
            audio: None,
            arm: Some(arm),
        }
    }

    /// Reads and validates a calibration file.
    pub fn load(path: &Path) -> Result<Self, CalibError> {
        let text = std::fs::read_to_string(path).map_err(|source| CalibError::Io {
            path: path.into(),
            source,
        })?;
        let file: CalibrationFile = toml::from_str(&text).map_err(|e| CalibError::Parse {
            path: path.into(),
            why: e.to_string(),
        })?;
        file.validate(path)?;
        Ok(file)
    }

    /// Writes the file (with a header comment pointing to the format's documentation).
    pub fn save(&self, path: &Path) -> Result<(), CalibError> {
        let body = toml::to_string(self).map_err(|e| CalibError::Invalid {
            path: path.into(),
            why: format!("cannot serialise: {e}"),
        })?;
        let text = format!("# awm calibration file; format documented in calib/README.md\n{body}");
        std::fs::write(path, text).map_err(|source| CalibError::Io {
            path: path.into(),
            source,
        })
    }

    fn validate(&self, path: &Path) -> Result<(), CalibError> {
        let invalid = |why: String| CalibError::Invalid {
            path: path.into(),
            why,
        };
        if self.format != FORMAT {
            return Err(invalid(format!(
                "format is {:?}, expected {FORMAT:?}",
                self.format
            )));
        }
        if self.version != VERSION {
            return Err(invalid(format!(
                "version {} is not supported (this build reads version {VERSION})",
                self.version
            )));
        }
        if let Some(a) = &self.audio {
            let s = &a.stats;
            let n = a.fbank.n_mels;
            for (name, v) in [
                ("bin_min", &s.bin_min),
                ("bin_max", &s.bin_max),
                ("bin_mean", &s.bin_mean),
                ("bin_std", &s.bin_std),
            ] {
                if v.len() != n {
                    return Err(invalid(format!(
                        "audio.stats.{name} has {} values, fbank.n_mels is {n}",
                        v.len()
                    )));
                }
            }
            if !(s.min.is_finite() && s.max.is_finite() && s.max > s.min) {
                return Err(invalid(format!(
                    "audio.stats min {} / max {}: need finite values with max > min",
                    s.min, s.max
                )));
            }
        }
        if let Some(a) = &self.arm {
            a.validate(path)?;
        }
        Ok(())
    }

    /// The audio section, or an error naming the file.
    pub fn audio(&self, path: &Path) -> Result<&AudioCalibration, CalibError> {
        self.audio.as_ref().ok_or_else(|| CalibError::Invalid {
            path: path.into(),
            why: "has no [audio] section".into(),
        })
    }
}

impl AudioCalibration {
    /// The normaliser for a front end running `running`; refuses statistics made for another one.
    pub fn normaliser(&self, running: &FbankConfig, path: &Path) -> Result<Normaliser, CalibError> {
        let f = &self.fbank;
        let checks: [(&'static str, String, String); 8] = [
            (
                "sample_rate",
                f.sample_rate.to_string(),
                running.sample_rate.to_string(),
            ),
            (
                "frame_length",
                f.frame_length.to_string(),
                running.frame_length.to_string(),
            ),
            (
                "frame_shift",
                f.frame_shift.to_string(),
                running.frame_shift.to_string(),
            ),
            ("n_mels", f.n_mels.to_string(), running.n_mels.to_string()),
            (
                "low_freq",
                f.low_freq.to_string(),
                running.low_freq.to_string(),
            ),
            (
                "high_freq",
                f.high_freq.to_string(),
                running.high_freq.to_string(),
            ),
            (
                "preemphasis",
                f.preemphasis.to_string(),
                running.preemphasis.to_string(),
            ),
            (
                "remove_dc_offset",
                f.remove_dc_offset.to_string(),
                running.remove_dc_offset.to_string(),
            ),
        ];
        for (field, file, run) in checks {
            if file != run {
                return Err(CalibError::Mismatch {
                    path: path.into(),
                    field,
                    file,
                    running: run,
                });
            }
        }
        Normaliser::min_max(self.stats.min as f32, self.stats.max as f32, self.clip)
            .map_err(CalibError::Audio)
    }
}

/// Loads `path` and returns its `[arm]` section (`None`: the file has none). Errors name the
/// file and, for a bad value, the field.
pub fn load_arm(path: &Path) -> Result<Option<ArmCalibration>, CalibError> {
    Ok(CalibrationFile::load(path)?.arm)
}

/// Loads `path` and returns the normaliser for a front end running `running`.
pub fn load_normaliser(path: &Path, running: &FbankConfig) -> Result<Normaliser, CalibError> {
    let file = CalibrationFile::load(path)?;
    file.audio(path)?.normaliser(running, path)
}

/// All `.wav` files under `dir` (recursively), sorted, so the statistics are reproducible.
pub fn find_wavs(dir: &Path) -> Result<Vec<PathBuf>, CalibError> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let entries = std::fs::read_dir(&d).map_err(|source| CalibError::Io {
            path: d.clone(),
            source,
        })?;
        for e in entries {
            let p = e
                .map_err(|source| CalibError::Io {
                    path: d.clone(),
                    source,
                })?
                .path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x.eq_ignore_ascii_case("wav")) {
                out.push(p);
            }
        }
    }
    out.sort();
    if out.is_empty() {
        return Err(CalibError::NoInput(dir.into()));
    }
    Ok(out)
}

/// Computes the statistics of every frame of every WAV under `dir`, through the same front end
/// (resampling included) that `awm fbank` and the daemon use. `channel` picks the channel.
pub fn compute_audio_stats(
    dir: &Path,
    cfg: &FbankConfig,
    channel: u16,
) -> Result<AudioStats, CalibError> {
    let files = find_wavs(dir)?;
    let n = cfg.n_mels;
    let mut acc = Accumulator::new(n);
    let mut names = Vec::with_capacity(files.len());
    for path in &files {
        let wav = read_wav(path, channel)?;
        let mut fe = Frontend::new(
            wav.sample_rate,
            cfg.clone(),
            None,
            &path.display().to_string(),
        )?;
        let feats = fe.process_all(&wav.samples);
        for frame in feats.chunks_exact(n) {
            acc.add(frame);
        }
        names.push(path.strip_prefix(dir).unwrap_or(path).display().to_string());
    }
    if acc.frames == 0 {
        return Err(CalibError::Invalid {
            path: dir.into(),
            why: format!(
                "the WAV files hold no complete frame ({} samples at 44.1 kHz needed)",
                cfg.frame_length
            ),
        });
    }
    Ok(acc.finish(names))
}

struct Accumulator {
    frames: u64,
    min: Vec<f64>,
    max: Vec<f64>,
    sum: Vec<f64>,
    sum_sq: Vec<f64>,
}

impl Accumulator {
    fn new(n: usize) -> Self {
        Self {
            frames: 0,
            min: vec![f64::INFINITY; n],
            max: vec![f64::NEG_INFINITY; n],
            sum: vec![0.0; n],
            sum_sq: vec![0.0; n],
        }
    }

    fn add(&mut self, frame: &[f32]) {
        self.frames += 1;
        for (i, &x) in frame.iter().enumerate() {
            let x = x as f64;
            self.min[i] = self.min[i].min(x);
            self.max[i] = self.max[i].max(x);
            self.sum[i] += x;
            self.sum_sq[i] += x * x;
        }
    }

    fn finish(self, files: Vec<String>) -> AudioStats {
        let f = self.frames as f64;
        let n = self.sum.len() as f64;
        let bin_mean: Vec<f64> = self.sum.iter().map(|s| s / f).collect();
        let bin_std = self
            .sum_sq
            .iter()
            .zip(&bin_mean)
            .map(|(sq, m)| (sq / f - m * m).max(0.0).sqrt())
            .collect();
        let mean = self.sum.iter().sum::<f64>() / (f * n);
        let var = self.sum_sq.iter().sum::<f64>() / (f * n) - mean * mean;
        AudioStats {
            min: self.min.iter().cloned().fold(f64::INFINITY, f64::min),
            max: self.max.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
            mean,
            std: var.max(0.0).sqrt(),
            bin_min: self.min,
            bin_max: self.max,
            bin_mean,
            bin_std,
            frames: self.frames,
            files,
        }
    }
}
