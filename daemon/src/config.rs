//! The configuration of `awmd`: TOML (`deny_unknown_fields` everywhere), validated at start-up
//! into [`DaemonConfig`]. Relative paths are resolved against the config file's folder first,
//! then the workspace root (where the bundled WAV and models live), then the working directory.

use std::path::{Path, PathBuf};

use awm_audio::source::Pacing;
use awm_onnx::PipelineConfig;
use serde::Deserialize;

use crate::rt::RtConfig;

/// The bundled default configuration (`daemon/config/awmd.toml`), embedded at build time.
pub const EMBEDDED_DEFAULT: &str = include_str!("../config/awmd.toml");

/// The workspace root at build time (the base of the embedded default's relative paths).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."))
}

/// Why the configuration was refused. Every message names the file and the field.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("config {}: cannot read: {source}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Malformed TOML, wrong type or unknown key (toml's message names the key and line).
    #[error("config {}: {message}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// toml's message.
        message: String,
    },
    /// A value outside its range, or a path that does not exist.
    #[error("config {}: field `{field}`: {why}", path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// The dotted field.
        field: &'static str,
        /// What is wrong.
        why: String,
    },
}

/// `[audio]`: the microphone (a WAV file stands in for it).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AudioToml {
    /// WAV file played as the microphone.
    pub wav: PathBuf,
    /// Channel of the WAV file.
    #[serde(default)]
    pub channel: u16,
    /// `real_time` or `as_fast_as_possible`.
    #[serde(default = "default_pacing")]
    pub pacing: Pacing,
    /// Loop the file.
    #[serde(default = "yes")]
    pub looped: bool,
    /// Calibration file (normalisation statistics); absent = the built-in min/max.
    #[serde(default)]
    pub calib: Option<PathBuf>,
    /// Frames of the spectrogram window (the model's T_in).
    #[serde(default = "default_window_frames")]
    pub window_frames: usize,
    /// Front-end worker poll interval.
    #[serde(default = "default_poll_ms")]
    pub poll_ms: u64,
}

/// `[camera]`: only the synthetic source for now.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraToml {
    /// `"synthetic"`.
    pub source: String,
    /// Frame width.
    #[serde(default = "default_width")]
    pub width: u32,
    /// Frame height.
    #[serde(default = "default_height")]
    pub height: u32,
    /// Frame rate.
    #[serde(default = "default_fps")]
    pub fps: f64,
}

/// `[control]`: the 50 ms loop.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlToml {
    /// Loop period.
    #[serde(default = "default_period_ms")]
    pub period_ms: u64,
    /// A camera frame older than this skips the tick.
    #[serde(default = "default_camera_max_age_ms")]
    pub camera_max_age_ms: u64,
}

/// Frame of the published twist (and of the streamer's arm side).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TwistFrame {
    /// Tool frame.
    Tool,
    /// Base frame.
    Base,
}

/// `[command]`: the streamer thread.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommandToml {
    /// Frame of the published `TwistCommand`.
    #[serde(default = "default_frame")]
    pub frame: TwistFrame,
    /// Zero twists published on shutdown.
    #[serde(default = "default_stop_repeats")]
    pub stop_repeats: u32,
}

/// `[ipc]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IpcToml {
    /// iceoryx2 node name.
    #[serde(default = "default_node_name")]
    pub node_name: String,
}

/// The file as written.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DaemonToml {
    /// `[audio]`.
    pub audio: AudioToml,
    /// `[camera]`.
    pub camera: CameraToml,
    /// `[pipeline]` (`awm_onnx::PipelineConfig`).
    #[serde(default)]
    pub pipeline: PipelineConfig,
    /// `[control]`.
    pub control: ControlToml,
    /// `[command]`.
    pub command: CommandToml,
    /// `[ipc]`.
    pub ipc: IpcToml,
    /// `[rt]`, applied on the control-loop thread.
    #[serde(default)]
    pub rt: RtConfig,
}

/// The validated configuration; paths are resolved and exist.
#[derive(Debug, Clone, PartialEq)]
pub struct DaemonConfig {
    /// Where it came from (`<embedded default>` without a file).
    pub source: PathBuf,
    /// `[audio]`, `wav` and `calib` resolved.
    pub audio: AudioToml,
    /// `[camera]`.
    pub camera: CameraToml,
    /// `[pipeline]`, `model_dir` resolved.
    pub pipeline: PipelineConfig,
    /// `[control]`.
    pub control: ControlToml,
    /// `[command]`.
    pub command: CommandToml,
    /// `[ipc]`.
    pub ipc: IpcToml,
    /// `[rt]`.
    pub rt: RtConfig,
}

fn yes() -> bool {
    true
}
fn default_pacing() -> Pacing {
    Pacing::RealTime
}
fn default_window_frames() -> usize {
    128
}
fn default_poll_ms() -> u64 {
    5
}
fn default_width() -> u32 {
    640
}
fn default_height() -> u32 {
    480
}
fn default_fps() -> f64 {
    30.0
}
fn default_period_ms() -> u64 {
    50
}
fn default_camera_max_age_ms() -> u64 {
    200
}
fn default_frame() -> TwistFrame {
    TwistFrame::Tool
}
fn default_stop_repeats() -> u32 {
    5
}
fn default_node_name() -> String {
    "awmd".to_owned()
}

impl DaemonConfig {
    /// Reads and validates `path`.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let base = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        Self::parse(&text, path, base)
    }

    /// The embedded default, relative paths under the build's workspace root.
    pub fn embedded_default() -> Result<Self, ConfigError> {
        Self::parse(
            EMBEDDED_DEFAULT,
            Path::new("<embedded daemon/config/awmd.toml>"),
            &workspace_root(),
        )
    }

    /// Parses and validates `text` (named `path` in errors); relative paths resolve against `base`.
    pub fn parse(text: &str, path: &Path, base: &Path) -> Result<Self, ConfigError> {
        let raw: DaemonToml = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_path_buf(),
            message: e.to_string().trim_end().to_owned(),
        })?;
        let invalid = |field: &'static str, why: String| ConfigError::Invalid {
            path: path.to_path_buf(),
            field,
            why,
        };
        let mut audio = raw.audio;
        audio.wav =
            resolve(base, &audio.wav).ok_or_else(|| invalid("audio.wav", not_found(&audio.wav)))?;
        if let Some(c) = &audio.calib {
            audio.calib =
                Some(resolve(base, c).ok_or_else(|| invalid("audio.calib", not_found(c)))?);
        }
        if audio.window_frames == 0 || audio.window_frames > 4096 {
            return Err(invalid("audio.window_frames", "must be 1..=4096".into()));
        }
        if audio.poll_ms == 0 || audio.poll_ms > 100 {
            return Err(invalid("audio.poll_ms", "must be 1..=100".into()));
        }
        let camera = raw.camera;
        if camera.source != "synthetic" {
            return Err(invalid(
                "camera.source",
                format!("{:?}: only \"synthetic\" is supported", camera.source),
            ));
        }
        if camera.width < 4 || camera.height < 1 || camera.width > 4096 || camera.height > 4096 {
            return Err(invalid(
                "camera.width",
                format!(
                    "{}×{}: must be 4..=4096 × 1..=4096",
                    camera.width, camera.height
                ),
            ));
        }
        if !(camera.fps.is_finite() && camera.fps > 0.0 && camera.fps <= 1000.0) {
            return Err(invalid(
                "camera.fps",
                format!("{}: must be in (0, 1000]", camera.fps),
            ));
        }
        let mut pipeline = raw.pipeline;
        pipeline.model_dir = resolve(base, &pipeline.model_dir)
            .ok_or_else(|| invalid("pipeline.model_dir", not_found(&pipeline.model_dir)))?;
        let control = raw.control;
        if control.period_ms == 0 || control.period_ms > 10_000 {
            return Err(invalid("control.period_ms", "must be 1..=10000".into()));
        }
        if control.camera_max_age_ms == 0 {
            return Err(invalid("control.camera_max_age_ms", "must be > 0".into()));
        }
        if raw.command.stop_repeats > 1000 {
            return Err(invalid("command.stop_repeats", "must be ≤ 1000".into()));
        }
        if raw.ipc.node_name.is_empty() {
            return Err(invalid("ipc.node_name", "must not be empty".into()));
        }
        Ok(Self {
            source: path.to_path_buf(),
            audio,
            camera,
            pipeline,
            control,
            command: raw.command,
            ipc: raw.ipc,
            rt: raw.rt,
        })
    }
}

fn not_found(p: &Path) -> String {
    format!(
        "{} not found (relative paths are tried against the config file's folder, {} and the working directory)",
        p.display(),
        workspace_root().display()
    )
}

/// An absolute path as is if it exists; a relative one against `base`, the workspace root, then
/// the working directory, the first that exists.
fn resolve(base: &Path, p: &Path) -> Option<PathBuf> {
    if p.is_absolute() {
        return p.exists().then(|| p.to_path_buf());
    }
    [base.join(p), workspace_root().join(p), p.to_path_buf()]
        .into_iter()
        .find(|c| c.exists())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_default_is_valid() {
        let c = DaemonConfig::embedded_default().unwrap();
        assert!(c.audio.wav.exists());
        assert!(c.pipeline.model_dir.exists());
        assert_eq!(c.command.frame, TwistFrame::Tool);
        assert_eq!(c.rt, RtConfig::default());
    }

    #[test]
    fn unknown_key_names_key_and_file() {
        let text = format!("{EMBEDDED_DEFAULT}\n[bogus]\nzzz_key = 1\n");
        let e = DaemonConfig::parse(&text, Path::new("/etc/awm/awmd.toml"), &workspace_root())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/etc/awm/awmd.toml") && e.contains("bogus"),
            "{e}"
        );
    }

    #[test]
    fn range_error_names_field() {
        let text = EMBEDDED_DEFAULT.replace("period_ms = 50", "period_ms = 0");
        let e = DaemonConfig::parse(&text, Path::new("x.toml"), &workspace_root())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("control.period_ms") && e.contains("x.toml"),
            "{e}"
        );
    }
}
