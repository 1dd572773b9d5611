//! The configuration of `awmd`: TOML (`deny_unknown_fields` everywhere), validated at start-up
//! into [`DaemonConfig`].
//!
//! # Paths
//!
//! Every path of a configuration (`audio.wav`, `audio.calib`, `camera.path`,
//! `pipeline.model_dir`, `command.calib`) is resolved once, against one base, and must exist:
//!
//! - an absolute path is taken as is;
//! - in a config file, a relative path is taken against that file's folder, and nothing else:
//!   not the working directory (a systemd unit has none worth the name) and not the tree awmd
//!   was built in. A path missing there is a [`ConfigError::Missing`] naming the file, the
//!   field and the one path tried;
//! - the embedded default ([`EMBEDDED_DEFAULT`], used by `awmd` without `--config`) names the
//!   bundled WAV, models and arm calibration relative to the workspace root of the build
//!   ([`workspace_root`]), and is the only configuration resolved there. The bundled file
//!   itself (`daemon/config/awmd.toml` in that build tree, the embedded default's source) reads
//!   the same way when loaded as a file; a copy of it anywhere else is an ordinary config file.
//!
//! An installed `awmd` run without `--config` on a machine without its build tree therefore
//! fails at start-up with a [`ConfigError::Missing`] that names the missing path and says to pass
//! `--config FILE`; `scripts/install` writes `/etc/awm/awmd.toml` with absolute paths into the
//! share dir, and the systemd unit passes it.

use std::path::{Path, PathBuf};

use awm_audio::device::{DeviceConfig, DeviceFormat};
use awm_audio::frontend::LevelWatch;
use awm_audio::source::Pacing;
use awm_calib::{ArmCalibration, ArmFrames, LimitsConfig};
use awm_camera::PixelFormat;
/// The frame of the published twist (`[command] frame`) and of the arm calibration: awm-core's.
pub use awm_core::Frame;
use awm_onnx::PipelineConfig;
use awm_streamer::{OnStall, StreamerConfig};
use serde::{Deserialize, Serialize};

use awm_rt::sched::RtConfig;

/// The bundled default configuration (`daemon/config/awmd.toml`), embedded at build time.
pub const EMBEDDED_DEFAULT: &str = include_str!("../config/awmd.toml");

/// The `source` of the embedded default.
pub const EMBEDDED_SOURCE: &str = "<embedded daemon/config/awmd.toml>";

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
    /// A value outside its range.
    #[error("config {}: field `{field}`: {why}", path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// The dotted field.
        field: &'static str,
        /// What is wrong.
        why: String,
    },
    /// A `[teleop]` value awm-teleop refuses (the field is a dotted path built at run time).
    #[error("config {}: field `{field}`: {why}", path.display())]
    InvalidTeleop {
        /// The file.
        path: PathBuf,
        /// The dotted field (`teleop.mapping.vx.scale`).
        field: String,
        /// What is wrong.
        why: String,
    },
    /// A path the config names does not exist where it resolves to (the module doc, "Paths").
    #[error("config {}: field `{field}`: {} does not exist ({hint})", path.display(), tried.display())]
    Missing {
        /// The file (or [`EMBEDDED_SOURCE`]).
        path: PathBuf,
        /// The dotted field.
        field: &'static str,
        /// The one path tried: the absolute path, or the relative one joined to its base.
        tried: PathBuf,
        /// How relative paths of this configuration resolve, and what to do.
        hint: String,
    },
    /// The calibration file the config names was refused (its message names that file and
    /// the field in it).
    #[error("config {}: field `{field}`: {source}", path.display())]
    Calib {
        /// The config file.
        path: PathBuf,
        /// The config field naming the calibration file.
        field: &'static str,
        /// Why the calibration file was refused.
        source: Box<awm_calib::CalibError>,
    },
    /// A reload changed a field that only a restart may change.
    #[error(
        "config {}: field `{field}` changed, but it is not reloadable (restart awmd to change it); \
         the running configuration is kept",
        path.display()
    )]
    NotReloadable {
        /// The file.
        path: PathBuf,
        /// The dotted field (or section).
        field: &'static str,
    },
}

/// `audio.source`: where the microphone's samples come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum AudioSourceKind {
    /// `audio.wav`, played as the microphone (the default).
    #[default]
    Wav,
    /// `awm_ipc::AudioChunk`s on the `awm/audio` service (a capture or scene process).
    Ipc,
    /// An ALSA capture device (`audio.device`), through cpal (`awm_audio::device`).
    Device,
}

/// `camera.source`: where the camera's frames come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraSourceKind {
    /// The synthetic test pattern at `camera.fps`.
    Synthetic,
    /// RGB8 frames on the `awm/camera` service (a camera or scene process).
    Ipc,
    /// PNG/JPEG files (`camera.path`: a file, a folder or a glob), at `camera.fps`.
    Images,
    /// A V4L2 capture node (`camera.path`, `camera.format`, `camera.width × camera.height`,
    /// `camera.fps`).
    V4l2,
}

/// Sample rates an IPC audio publisher may announce (the front end's input rates).
pub const IPC_AUDIO_RATES: [u32; 4] = [44_100, 48_000, 96_000, 192_000];

/// The validated microphone source.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum AudioInput {
    /// This WAV file (resolved, exists), `audio.channel`, `audio.pacing`, `audio.looped`.
    Wav(PathBuf),
    /// `awm/audio` chunks of channel `channel` at `sample_rate` Hz; chunks of another rate or
    /// channel are counted and dropped, a sequence gap restarts the front end (counted).
    Ipc {
        /// `audio.sample_rate`: what every chunk must announce.
        sample_rate: u32,
        /// `audio.channel`: the `AudioChunk::channel` taken.
        channel: u32,
    },
    /// An ALSA capture device opened with this configuration (validated without the device;
    /// the device itself is checked when awmd opens it).
    Device(DeviceConfig),
}

/// The validated camera source.
#[derive(Debug, Clone, PartialEq)]
pub enum CameraInput {
    /// The synthetic pattern, `width × height` at `fps`.
    Synthetic {
        /// Frame width.
        width: u32,
        /// Frame height.
        height: u32,
        /// Frame rate.
        fps: f64,
    },
    /// `awm/camera` frames, which must be RGB8 of exactly `width × height` (others are
    /// counted and dropped).
    Ipc {
        /// `camera.width`.
        width: u32,
        /// `camera.height`.
        height: u32,
    },
    /// `camera.path` (resolved, exists): PNG/JPEG files played at `fps`, looped or ending
    /// (then the camera stops delivering and the frames go stale).
    Images {
        /// File, folder or glob.
        path: PathBuf,
        /// `camera.fps`.
        fps: f64,
        /// `camera.looped`.
        looped: bool,
    },
    /// A V4L2 capture node.
    V4l2 {
        /// `camera.path` (e.g. `/dev/video0`; not checked until awmd opens it).
        path: PathBuf,
        /// `camera.format`: YUYV or MJPEG.
        format: PixelFormat,
        /// Requested width.
        width: u32,
        /// Requested height.
        height: u32,
        /// Requested frame rate.
        fps: f64,
    },
}

/// `camera.format` of a V4L2 camera.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum V4l2Format {
    /// YUYV 4:2:2.
    Yuyv,
    /// Motion JPEG.
    Mjpeg,
}

/// `[audio]`: the microphone (a WAV file stands in for it, or audio chunks over IPC).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct AudioToml {
    /// `wav` (default), `ipc` or `device`.
    #[serde(default)]
    pub source: AudioSourceKind,
    /// WAV file played as the microphone (required with `source = "wav"`, ignored otherwise).
    #[serde(default)]
    pub wav: Option<PathBuf>,
    /// `source = "ipc"` / `"device"` only (required there): the sample rate of the chunks / the
    /// device, Hz (44100, 48000, 96000, 192000).
    #[serde(default)]
    pub sample_rate: Option<u32>,
    /// Channel of the WAV file; with `source = "ipc"`, the `AudioChunk` channel taken; with
    /// `"device"`, the device channel taken (0-based, < `channels`).
    #[serde(default)]
    pub channel: u16,
    /// `source = "device"` only (required there): the ALSA PCM name (`hw:1,0`, `default`, an
    /// asoundrc PCM), as `awm devices` lists it.
    #[serde(default)]
    pub device: Option<String>,
    /// `source = "device"` only: sample format to open the device with (default `i16`).
    #[serde(default)]
    pub format: Option<DeviceFormat>,
    /// `source = "device"` only: channels to open the device with (default 1).
    #[serde(default)]
    pub channels: Option<u16>,
    /// `source = "device"` only: the device period in frames (default: the driver's).
    #[serde(default)]
    pub buffer_frames: Option<u32>,
    /// `source = "device"` only: first reopen back-off after a stream failure, ms (default
    /// 100; doubles per failed attempt).
    #[serde(default)]
    pub reopen_backoff_ms: Option<u64>,
    /// `source = "device"` only: largest reopen back-off, ms (default 5000).
    #[serde(default)]
    pub reopen_backoff_max_ms: Option<u64>,
    /// Seconds of silence (every 10 ms block's peak at or below `silence_level`) after which
    /// the microphone is warned about and counted; 0 = never.
    #[serde(default = "default_silence_max_s")]
    pub silence_max_s: f64,
    /// Peak (full scale 1.0) at or below which a block is silent.
    #[serde(default = "default_silence_level")]
    pub silence_level: f32,
    /// Seconds of clipping (every 10 ms block's peak at or above `clip_level`) after which the
    /// microphone is warned about and counted; 0 = never.
    #[serde(default = "default_clip_max_s")]
    pub clip_max_s: f64,
    /// Peak at or above which a block is clipped.
    #[serde(default = "default_clip_level")]
    pub clip_level: f32,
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

/// `[camera]`: the synthetic source, image files, a V4L2 camera or frames over IPC.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct CameraToml {
    /// `"synthetic"`, `"images"`, `"v4l2"` or `"ipc"`.
    pub source: CameraSourceKind,
    /// Frame width (`ipc`: what every frame must have; `v4l2`: requested; `images`: ignored,
    /// the files have their size).
    #[serde(default = "default_width")]
    pub width: u32,
    /// Frame height (as `width`).
    #[serde(default = "default_height")]
    pub height: u32,
    /// Frame rate (synthetic, images, v4l2 (requested); an IPC camera's frames come when they
    /// come).
    #[serde(default = "default_fps")]
    pub fps: f64,
    /// `images`: a PNG/JPEG file, a folder of them or a glob (`frames/cam_*.png`); `v4l2`: the
    /// device node (`/dev/video0`). Required with those two, refused with the others.
    #[serde(default)]
    pub path: Option<PathBuf>,
    /// `v4l2` only: `yuyv` (default) or `mjpeg`.
    #[serde(default)]
    pub format: Option<V4l2Format>,
    /// `images` only: start again after the last image (default); `false`: the camera stops
    /// delivering after it (its frames go stale).
    #[serde(default)]
    pub looped: Option<bool>,
}

/// `[control]`: the 50 ms loop.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ControlToml {
    /// Loop period.
    #[serde(default = "default_period_ms")]
    pub period_ms: u64,
    /// A camera frame older than this skips the tick.
    #[serde(default = "default_camera_max_age_ms")]
    pub camera_max_age_ms: u64,
    /// A spectrogram window whose newest frame's first sample is older than this skips the
    /// tick (`StaleAudio`): the microphone stopped delivering.
    #[serde(default = "default_audio_max_age_ms")]
    pub audio_max_age_ms: u64,
    /// For a policy that reads the tool position: an arm state older than this skips the tick.
    #[serde(default = "default_arm_state_max_age_ms")]
    pub arm_state_max_age_ms: u64,
    /// When a tick starts (awmd's real-time loop; the virtual-time runners keep the period).
    #[serde(default)]
    pub trigger: Trigger,
    /// What drives the arm: the policy (the default) or a teleoperation device (`[teleop]`).
    #[serde(default)]
    pub mode: ControlMode,
}

/// `control.mode`: where the streamer's target comes from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ControlMode {
    /// The models: each tick's action chunk, blended by the streamer (the paper's loop).
    #[default]
    Policy,
    /// The `[teleop]` device's twist, read by the `awm-teleop` thread: no inference runs and no
    /// chunk is submitted; the same frames, limits, workspace box and ruckig apply
    /// (daemon/README.md, "Teleop mode").
    Teleop,
}

impl std::fmt::Display for ControlMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ControlMode::Policy => "policy",
            ControlMode::Teleop => "teleop",
        })
    }
}

/// `[teleop]`: awm-teleop's `TeleopConfig` (the device, its settings and the mapping) plus what
/// the daemon adds. Required with `control.mode = "teleop"`; validated (not used) otherwise.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TeleopToml {
    /// Which device to open (`"spacenav"`, `"gamepad"`, `"keyboard"`).
    pub device: awm_teleop::DeviceKind,
    /// `[teleop.spacenav]` (defaults when absent).
    #[serde(default)]
    pub spacenav: Option<awm_teleop::spacenav::SpaceNavConfig>,
    /// `[teleop.gamepad]` (required for `device = "gamepad"`).
    #[serde(default)]
    pub gamepad: Option<awm_teleop::evdev::GamepadConfig>,
    /// `[teleop.keyboard]` (defaults when absent).
    #[serde(default)]
    pub keyboard: Option<awm_teleop::keyboard::KeyboardConfig>,
    /// `[teleop.mapping]` (the device's default mapping when absent).
    #[serde(default)]
    pub mapping: Option<awm_teleop::Mapping>,
    /// A teleop state older than this (ms) when a streamer cycle reads it gives a zero target:
    /// the teleop thread stopped publishing (starved, stuck in a read).
    #[serde(default = "default_teleop_max_age_ms")]
    pub max_age_ms: u64,
    /// How often the teleop thread polls the device, ms.
    #[serde(default = "default_teleop_poll_ms")]
    pub poll_ms: u64,
    /// After a device error, the first reopen is tried this long after (ms), doubling up to
    /// `reopen_backoff_max_ms`.
    #[serde(default = "default_teleop_reopen_ms")]
    pub reopen_backoff_ms: u64,
    /// The longest wait between two reopen attempts, ms.
    #[serde(default = "default_teleop_reopen_max_ms")]
    pub reopen_backoff_max_ms: u64,
    /// `[teleop.lag]`: DART-style lag injection for recording demonstrations (off when absent).
    #[serde(default)]
    pub lag: Option<TeleopLagToml>,
}

/// `[teleop.lag]`: in a drawn fraction of the episodes (a `start` press to the next `stop`,
/// `quit` or device failure) the streamer is given the device's twist of `lag` ago, `lag` drawn
/// uniformly from `[min_ms, max_ms]` per episode, while `awm/teleop` carries the device's twist
/// now and the lag (`TeleopState::lag_ms`): the demonstrations then visit the states a late
/// policy finds itself in (the button still held after the operator let go), labelled with the
/// operator's correction (DART, Laskey et al. 2017). The dead-man is never delayed: released, the
/// target is zero at once and nothing from before it is replayed. Draws are keyed by `seed` and
/// the episode number `first_episode + k` (the `k`-th start this daemon saw); `awm record` sets
/// `first_episode` to the number of episodes its dataset already holds.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct TeleopLagToml {
    /// The fraction of episodes that are lagged, 0..=1.
    pub episode_fraction: f64,
    /// The shortest lag, ms (at least `teleop.poll_ms`).
    pub min_ms: u32,
    /// The longest lag, ms (at most `awm_ipc::TELEOP_LAG_MAX_MS`).
    pub max_ms: u32,
    /// The draws' seed.
    #[serde(default)]
    pub seed: u64,
    /// The episode number of this daemon's first start.
    #[serde(default)]
    pub first_episode: u64,
}

impl TeleopToml {
    /// The table awm-teleop opens the device from.
    pub fn device_config(&self) -> awm_teleop::TeleopConfig {
        awm_teleop::TeleopConfig {
            device: self.device,
            spacenav: self.spacenav.clone(),
            gamepad: self.gamepad.clone(),
            keyboard: self.keyboard.clone(),
            mapping: self.mapping.clone(),
        }
    }
}

/// `control.trigger`: what starts a tick of the real-time loop.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Trigger {
    /// On the fixed grid of `period_ms` (the paper's loop).
    #[default]
    Period,
    /// As soon as the front end has written a new spectrogram frame and the inference worker
    /// is idle (about one tick per frame hop, bounded by the inference time), and at the latest
    /// `period_ms` after the previous tick. Cuts the wait between a sound and the tick that
    /// hears it from up to a period to up to one inference; costs inference on every frame.
    Audio,
}

/// What the streamer does while the control loop owes it a chunk (a tick overran its period,
/// or skipped).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum OverrunPolicy {
    /// Keep executing what the stored chunks still cover (the previous chunk's remaining steps)
    /// until the newest is older than the streamer's max age, then zero.
    HoldLast,
    /// The same, with the target multiplied by `exp(-t / overrun_decay_tau_ms)`, `t` = time
    /// since the chunk was due: decays to zero, jerk-limited.
    Decay,
}

/// `[command]`: the streamer thread.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct CommandToml {
    /// Frame of the published `TwistCommand`.
    #[serde(default = "default_frame")]
    pub frame: Frame,
    /// Zero twists published on shutdown.
    #[serde(default = "default_stop_repeats")]
    pub stop_repeats: u32,
    /// Streamer (arm command) rate, Hz.
    #[serde(default = "default_rate_hz")]
    pub rate_hz: f64,
    /// Calibration file whose `[arm]` section gives the limits, workspace box and frames;
    /// absent (or a file without `[arm]`) = the built-in Kinova defaults.
    #[serde(default)]
    pub calib: Option<PathBuf>,
    /// What the streamer does on a control-loop overrun.
    #[serde(default = "default_on_overrun")]
    pub on_overrun: OverrunPolicy,
    /// Time constant of [`OverrunPolicy::Decay`], ms.
    #[serde(default = "default_overrun_tau_ms")]
    pub overrun_decay_tau_ms: f64,
    /// Temporal ensembling of the overlapping chunks: weight `exp(-m · age)` per chunk, `m` in
    /// 1/s (`> 0` favours the newest chunk, `0` the plain mean, `< 0` the oldest).
    #[serde(default = "default_ensemble_decay_per_s")]
    pub ensemble_decay_per_s: f64,
    /// A gap between two streamer cycles longer than this (ms) is a stall (the process was
    /// stopped, the VM paused, the thread starved): the arm driver's dead-man has stopped the
    /// arm meanwhile, so the streamer restarts from rest and moves only on a chunk from a tick
    /// whose deadline is after the stall (daemon/README.md, "Stalls").
    #[serde(default = "default_stall_reset_ms")]
    pub stall_reset_ms: f64,
}

/// `[log]`.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogToml {
    /// `tracing` filter directives (`info`, `awm::rt=debug,info`); `RUST_LOG` overrides it.
    pub level: String,
}

impl Default for LogToml {
    fn default() -> Self {
        Self {
            level: "info".into(),
        }
    }
}

/// `[telemetry]`: the per-tick `awm/telemetry` message.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct TelemetryToml {
    /// Budget of each stage (`awm_ipc::TELEMETRY_STAGE_NAMES` order), µs; a tick whose stage
    /// takes longer counts in that stage's `stage_overruns`.
    pub stage_budget_us: [u64; awm_ipc::TELEMETRY_STAGES],
}

impl Default for TelemetryToml {
    fn default() -> Self {
        // sense, audio, vision, infer, plan, smooth, publish, other
        Self {
            stage_budget_us: [300, 2_000, 2_000, 45_000, 300, 300, 300, 1_000],
        }
    }
}

/// `[virtual]`: the virtual-time mode (`awmd --virtual-time`, `awm_daemon::virtual_time`).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct VirtualToml {
    /// Simulated work of every tick, ms: the virtual clock advances by it inside the tick, so
    /// the chunk reaches the streamer that much after the deadline (0: at the deadline).
    pub tick_work_ms: f64,
    /// Start position of the default world's kinematic arm (base frame), m.
    pub arm_initial_position: [f64; 3],
    /// Start orientation of the default world's arm, unit quaternion `[x, y, z, w]`.
    pub arm_initial_orientation: [f64; 4],
}

impl Default for VirtualToml {
    fn default() -> Self {
        Self {
            tick_work_ms: 0.0,
            arm_initial_position: [0.4, 0.0, 0.3],
            arm_initial_orientation: [0.0, 0.0, 0.0, 1.0],
        }
    }
}

/// Where the arm section in use came from (logged at start-up and on reload).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ArmSource {
    /// `command.calib` is absent: the built-in Kinova defaults.
    BuiltIn,
    /// `command.calib` names a file without an `[arm]` section: the built-in defaults.
    FileWithoutArm(PathBuf),
    /// The `[arm]` section of this file.
    File(PathBuf),
}

impl std::fmt::Display for ArmSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ArmSource::BuiltIn => write!(f, "built-in Kinova defaults (no command.calib)"),
            ArmSource::FileWithoutArm(p) => write!(
                f,
                "built-in Kinova defaults ({} has no [arm] section)",
                p.display()
            ),
            ArmSource::File(p) => write!(f, "[arm] of {}", p.display()),
        }
    }
}

/// `[ipc]`.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct IpcToml {
    /// iceoryx2 node name.
    #[serde(default = "default_node_name")]
    pub node_name: String,
    /// Publish the sensors awmd owns (an ALSA or WAV microphone, a synthetic, image-file or V4L2
    /// camera) on `awm/audio` and `awm/camera`, from the front-end and camera threads (never the
    /// loop or the streamer). Default true: a recorder or a viewer then subscribes to the same
    /// service whatever the source, nobody has to remember to switch it on before the episode
    /// it wants to keep, and with no subscriber it costs a read of the service's subscriber
    /// count per chunk and frame (a copy into shared memory while someone subscribes); the
    /// services' safe overflow means a slow subscriber never blocks awmd.
    /// `false` turns it off (e.g. a second awmd on the same namespace, or a frame budget that
    /// cannot spare the copy). A source that is `ipc` is never republished.
    #[serde(default = "yes")]
    pub publish_sensors: bool,
}

/// The file as written.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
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
    /// `[log]`.
    #[serde(default)]
    pub log: LogToml,
    /// `[telemetry]`.
    #[serde(default)]
    pub telemetry: TelemetryToml,
    /// `[virtual]`.
    #[serde(default, rename = "virtual")]
    pub virtual_time: VirtualToml,
    /// `[teleop]` (required with `control.mode = "teleop"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teleop: Option<TeleopToml>,
}

impl DaemonToml {
    /// The file as TOML text, for a program that writes a configuration (`awm eval water
    /// --real-time`): parse a base file into this struct, change fields, write this text.
    /// [`DaemonConfig::parse`] reads it back (absent optional fields are left out).
    pub fn to_toml_string(&self) -> Result<String, toml::ser::Error> {
        toml::to_string(self)
    }

    /// Joins every relative path (`audio.wav`, `audio.calib`, an image camera's `camera.path`,
    /// `pipeline.model_dir`, `command.calib`) to `base`, as [`DaemonConfig::parse`] resolves
    /// them, without checking that they exist: for a copy of a file written elsewhere, with
    /// `base` = [`base_of`] the original (or [`workspace_root`] for the embedded default).
    pub fn make_paths_absolute(&mut self, base: &Path) {
        let images = self.camera.source == CameraSourceKind::Images;
        let paths = [
            self.audio.wav.as_mut(),
            self.audio.calib.as_mut(),
            self.camera.path.as_mut().filter(|_| images),
            Some(&mut self.pipeline.model_dir),
            self.command.calib.as_mut(),
        ];
        for p in paths.into_iter().flatten() {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        }
    }
}

/// The validated configuration; paths are resolved and exist.
#[derive(Debug, Clone, PartialEq)]
pub struct DaemonConfig {
    /// Where it came from (`<embedded default>` without a file).
    pub source: PathBuf,
    /// `[audio]`, `wav` and `calib` resolved.
    pub audio: AudioToml,
    /// The microphone source, validated from `[audio]`.
    pub audio_input: AudioInput,
    /// `[camera]`.
    pub camera: CameraToml,
    /// The camera source, validated from `[camera]`.
    pub camera_input: CameraInput,
    /// `[pipeline]`, `model_dir` resolved.
    pub pipeline: PipelineConfig,
    /// `[control]`.
    pub control: ControlToml,
    /// `[command]`, `calib` resolved.
    pub command: CommandToml,
    /// The arm section in use (`command.calib`'s `[arm]` or the built-in defaults).
    pub arm: ArmCalibration,
    /// Where `arm` came from.
    pub arm_source: ArmSource,
    /// `[ipc]`.
    pub ipc: IpcToml,
    /// `[rt]`.
    pub rt: RtConfig,
    /// `[log]`.
    pub log: LogToml,
    /// `[telemetry]`.
    pub telemetry: TelemetryToml,
    /// `[virtual]`.
    pub virtual_time: VirtualToml,
    /// `[teleop]`, validated (required with `control.mode = "teleop"`).
    pub teleop: Option<TeleopToml>,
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
fn default_silence_max_s() -> f64 {
    5.0
}
fn default_silence_level() -> f32 {
    1e-4
}
fn default_clip_max_s() -> f64 {
    1.0
}
fn default_clip_level() -> f32 {
    0.999
}
fn default_audio_max_age_ms() -> u64 {
    300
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
fn default_arm_state_max_age_ms() -> u64 {
    100
}
fn default_frame() -> Frame {
    Frame::Tool
}
fn default_stop_repeats() -> u32 {
    5
}
fn default_node_name() -> String {
    "awmd".to_owned()
}
fn default_rate_hz() -> f64 {
    40.0
}
fn default_ensemble_decay_per_s() -> f64 {
    StreamerConfig::kinova_default().blend.decay_per_s
}
fn default_on_overrun() -> OverrunPolicy {
    OverrunPolicy::Decay
}
fn default_overrun_tau_ms() -> f64 {
    100.0
}
fn default_teleop_max_age_ms() -> u64 {
    // Four streamer periods at 40 Hz, twenty teleop polls.
    100
}
fn default_teleop_poll_ms() -> u64 {
    5
}
fn default_teleop_reopen_ms() -> u64 {
    200
}
fn default_teleop_reopen_max_ms() -> u64 {
    5_000
}
fn default_stall_reset_ms() -> f64 {
    // Three 40 Hz periods: above the arm driver's command-age dead-man (two periods, 50 ms),
    // so every gap the arm has reacted to restarts the plan from rest.
    75.0
}

/// The built-in per-axis velocity limits `[vx, vy, vz, wx, wy, wz]` (m/s, rad/s): the shipped
/// calibration's, set by the 100 ms stop budget (tested equal in this module).
pub const BUILTIN_MAX_VELOCITY: [f64; 6] = [0.05, 0.05, 0.05, 0.1, 0.1, 0.1];

/// The arm section the streamer uses without a calibration file: the limits and frames of
/// `StreamerConfig::kinova_default()` (tool-frame policy), no workspace box.
pub fn builtin_arm() -> ArmCalibration {
    let k = StreamerConfig::kinova_default();
    ArmCalibration {
        limits: LimitsConfig {
            // The stop budget's velocity limits (those of calib/arm/kinova_gen3.toml; arm/README.md,
            // "Why these thresholds"), not the streamer library's generic 0.25 m/s / 0.8 rad/s:
            // awmd without a calibration file must stop the arm as fast as with the shipped one.
            max_velocity: BUILTIN_MAX_VELOCITY,
            max_acceleration: k.limits.max_acceleration,
            max_jerk: k.limits.max_jerk,
        },
        workspace: None,
        frames: ArmFrames {
            policy: Frame::Tool,
            calib_rotation_xyzw: k.frames.calib_rotation_xyzw,
            lever_arm_m: k.frames.lever_arm_m,
        },
    }
}

impl DaemonConfig {
    /// Reads and validates `path`; its relative paths resolve against its folder (made absolute
    /// from the working directory when `path` is relative), or against the workspace root when
    /// `path` is the bundled `daemon/config/awmd.toml` of the build tree (see [`base_of`]).
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path, &base_of(path))
    }

    /// The embedded default, relative paths under the build's workspace root (and only there:
    /// without that tree this fails, naming the missing path, and `--config FILE` is needed).
    pub fn embedded_default() -> Result<Self, ConfigError> {
        Self::parse(
            EMBEDDED_DEFAULT,
            Path::new(EMBEDDED_SOURCE),
            &workspace_root(),
        )
    }

    /// Parses and validates `text` (named `path` in errors); relative paths resolve against
    /// `base` and nothing else.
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
        let resolve = |field: &'static str, p: &Path| resolve(path, base, field, p);
        let mut audio = raw.audio;
        if audio.source != AudioSourceKind::Device {
            let device_only: [(&'static str, bool); 6] = [
                ("audio.device", audio.device.is_some()),
                ("audio.format", audio.format.is_some()),
                ("audio.channels", audio.channels.is_some()),
                ("audio.buffer_frames", audio.buffer_frames.is_some()),
                ("audio.reopen_backoff_ms", audio.reopen_backoff_ms.is_some()),
                (
                    "audio.reopen_backoff_max_ms",
                    audio.reopen_backoff_max_ms.is_some(),
                ),
            ];
            if let Some((field, _)) = device_only.iter().find(|(_, set)| *set) {
                return Err(invalid(field, "only with source = \"device\"".into()));
            }
        }
        let rate_of = |audio: &AudioToml, source: &str| -> Result<u32, ConfigError> {
            let rate = audio.sample_rate.ok_or_else(|| {
                invalid(
                    "audio.sample_rate",
                    format!("required with source = \"{source}\": one of {IPC_AUDIO_RATES:?}"),
                )
            })?;
            if !IPC_AUDIO_RATES.contains(&rate) {
                return Err(invalid(
                    "audio.sample_rate",
                    format!("{rate} Hz: must be one of {IPC_AUDIO_RATES:?}"),
                ));
            }
            Ok(rate)
        };
        let audio_input = match audio.source {
            AudioSourceKind::Wav => {
                if audio.sample_rate.is_some() {
                    return Err(invalid(
                        "audio.sample_rate",
                        "only with source = \"ipc\" or \"device\" (a WAV file has its own rate)"
                            .into(),
                    ));
                }
                let wav = audio
                    .wav
                    .as_ref()
                    .ok_or_else(|| invalid("audio.wav", "required with source = \"wav\"".into()))?;
                let wav = resolve("audio.wav", wav)?;
                audio.wav = Some(wav.clone());
                AudioInput::Wav(wav)
            }
            AudioSourceKind::Ipc => AudioInput::Ipc {
                sample_rate: rate_of(&audio, "ipc")?,
                channel: u32::from(audio.channel),
            },
            AudioSourceKind::Device => {
                let name = match audio.device.as_deref().map(str::trim) {
                    Some(n) if !n.is_empty() => n.to_owned(),
                    Some(_) => return Err(invalid("audio.device", "must not be empty".into())),
                    None => {
                        return Err(invalid(
                            "audio.device",
                            "required with source = \"device\": an ALSA PCM name such as \
                             \"hw:1,0\" or \"default\" (awm devices lists them)"
                                .into(),
                        ));
                    }
                };
                let rate = rate_of(&audio, "device")?;
                let channels = audio.channels.unwrap_or(1);
                if channels == 0 || channels > 64 {
                    return Err(invalid(
                        "audio.channels",
                        format!("{channels}: must be 1..=64"),
                    ));
                }
                if audio.channel >= channels {
                    return Err(invalid(
                        "audio.channel",
                        format!(
                            "{}: must be below audio.channels ({channels}; channels are 0-based)",
                            audio.channel
                        ),
                    ));
                }
                if let Some(b) = audio.buffer_frames
                    && !(1..=65_536).contains(&b)
                {
                    return Err(invalid(
                        "audio.buffer_frames",
                        format!("{b}: must be 1..=65536"),
                    ));
                }
                let mut dev = DeviceConfig::new(
                    name,
                    rate,
                    channels,
                    audio.format.unwrap_or(DeviceFormat::I16),
                );
                dev.channel = audio.channel;
                dev.buffer_frames = audio.buffer_frames;
                if let Some(b) = audio.reopen_backoff_ms {
                    if !(1..=60_000).contains(&b) {
                        return Err(invalid(
                            "audio.reopen_backoff_ms",
                            format!("{b}: must be 1..=60000"),
                        ));
                    }
                    dev.reopen_backoff_ms = b;
                    dev.reopen_backoff_max_ms = dev.reopen_backoff_max_ms.max(b);
                }
                if let Some(b) = audio.reopen_backoff_max_ms {
                    if b < dev.reopen_backoff_ms || b > 600_000 {
                        return Err(invalid(
                            "audio.reopen_backoff_max_ms",
                            format!(
                                "{b}: must be at least audio.reopen_backoff_ms ({}) and at most \
                                 600000",
                                dev.reopen_backoff_ms
                            ),
                        ));
                    }
                    dev.reopen_backoff_max_ms = b;
                }
                dev.validate()
                    .map_err(|e| invalid("audio.device", e.to_string()))?;
                AudioInput::Device(dev)
            }
        };
        for (field, secs) in [
            ("audio.silence_max_s", audio.silence_max_s),
            ("audio.clip_max_s", audio.clip_max_s),
        ] {
            if !(secs.is_finite() && (0.0..=3600.0).contains(&secs)) {
                return Err(invalid(
                    field,
                    format!("{secs}: must be in [0, 3600] (0 = off)"),
                ));
            }
        }
        if !(audio.silence_level.is_finite() && (0.0..1.0).contains(&audio.silence_level)) {
            return Err(invalid(
                "audio.silence_level",
                format!("{}: must be in [0, 1)", audio.silence_level),
            ));
        }
        if !(audio.clip_level.is_finite()
            && audio.clip_level > audio.silence_level
            && audio.clip_level <= 1.0)
        {
            return Err(invalid(
                "audio.clip_level",
                format!("{}: must be in (audio.silence_level, 1]", audio.clip_level),
            ));
        }
        if let Some(c) = &audio.calib {
            audio.calib = Some(resolve("audio.calib", c)?);
        }
        if audio.window_frames == 0 || audio.window_frames > 4096 {
            return Err(invalid("audio.window_frames", "must be 1..=4096".into()));
        }
        if audio.poll_ms == 0 || audio.poll_ms > 100 {
            return Err(invalid("audio.poll_ms", "must be 1..=100".into()));
        }
        let camera = raw.camera;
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
        let mut camera = camera;
        let kind = camera.source;
        if camera.path.is_some()
            && !matches!(kind, CameraSourceKind::Images | CameraSourceKind::V4l2)
        {
            return Err(invalid(
                "camera.path",
                "only with source = \"images\" or \"v4l2\"".into(),
            ));
        }
        if camera.format.is_some() && kind != CameraSourceKind::V4l2 {
            return Err(invalid(
                "camera.format",
                "only with source = \"v4l2\"".into(),
            ));
        }
        if camera.looped.is_some() && kind != CameraSourceKind::Images {
            return Err(invalid(
                "camera.looped",
                "only with source = \"images\"".into(),
            ));
        }
        let camera_input = match camera.source {
            CameraSourceKind::Images => {
                let p = camera.path.clone().ok_or_else(|| {
                    invalid(
                        "camera.path",
                        "required with source = \"images\": a PNG/JPEG file, a folder or a glob"
                            .into(),
                    )
                })?;
                // A glob resolves by its folder.
                let is_glob = p
                    .file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.contains(['*', '?']));
                let path = if is_glob {
                    let dir = p.parent().unwrap_or(Path::new(""));
                    let dir = if dir.as_os_str().is_empty() {
                        base.to_path_buf()
                    } else {
                        resolve("camera.path", dir)?
                    };
                    dir.join(p.file_name().unwrap_or_default())
                } else {
                    resolve("camera.path", &p)?
                };
                camera.path = Some(path.clone());
                CameraInput::Images {
                    path,
                    fps: camera.fps,
                    looped: camera.looped.unwrap_or(true),
                }
            }
            CameraSourceKind::V4l2 => {
                let path = camera.path.clone().ok_or_else(|| {
                    invalid(
                        "camera.path",
                        "required with source = \"v4l2\": the device node, e.g. /dev/video0".into(),
                    )
                })?;
                // A device node: never looked up relative to a folder or the working directory.
                if !path.is_absolute() {
                    return Err(invalid(
                        "camera.path",
                        format!(
                            "{}: a V4L2 device must be an absolute path (e.g. /dev/video0 or \
                             /dev/v4l/by-id/...)",
                            path.display()
                        ),
                    ));
                }
                CameraInput::V4l2 {
                    path,
                    format: match camera.format.unwrap_or(V4l2Format::Yuyv) {
                        V4l2Format::Yuyv => PixelFormat::Yuyv,
                        V4l2Format::Mjpeg => PixelFormat::Mjpeg,
                    },
                    width: camera.width,
                    height: camera.height,
                    fps: camera.fps,
                }
            }
            CameraSourceKind::Synthetic => CameraInput::Synthetic {
                width: camera.width,
                height: camera.height,
                fps: camera.fps,
            },
            CameraSourceKind::Ipc => {
                let bytes = u64::from(camera.width) * u64::from(camera.height) * 3;
                if bytes > awm_ipc::CAMERA_MAX_BYTES as u64 {
                    return Err(invalid(
                        "camera.width",
                        format!(
                            "{}×{} RGB8 is {bytes} bytes, more than awm/camera carries ({})",
                            camera.width,
                            camera.height,
                            awm_ipc::CAMERA_MAX_BYTES
                        ),
                    ));
                }
                CameraInput::Ipc {
                    width: camera.width,
                    height: camera.height,
                }
            }
        };
        let mut pipeline = raw.pipeline;
        pipeline.model_dir = resolve("pipeline.model_dir", &pipeline.model_dir)?;
        let control = raw.control;
        if control.period_ms == 0 || control.period_ms > 10_000 {
            return Err(invalid("control.period_ms", "must be 1..=10000".into()));
        }
        if control.camera_max_age_ms == 0 {
            return Err(invalid("control.camera_max_age_ms", "must be > 0".into()));
        }
        if control.audio_max_age_ms == 0 || control.audio_max_age_ms > 60_000 {
            return Err(invalid(
                "control.audio_max_age_ms",
                "must be 1..=60000".into(),
            ));
        }
        if control.arm_state_max_age_ms == 0 {
            return Err(invalid(
                "control.arm_state_max_age_ms",
                "must be > 0".into(),
            ));
        }
        let mut command = raw.command;
        if command.stop_repeats > 1000 {
            return Err(invalid("command.stop_repeats", "must be ≤ 1000".into()));
        }
        if !(command.rate_hz.is_finite() && command.rate_hz > 0.0 && command.rate_hz <= 1000.0) {
            return Err(invalid(
                "command.rate_hz",
                format!("{}: must be in (0, 1000]", command.rate_hz),
            ));
        }
        let m = command.ensemble_decay_per_s;
        if !(m.is_finite() && m.abs() <= 200.0) {
            return Err(invalid(
                "command.ensemble_decay_per_s",
                format!("{m}: must be finite with |m| ≤ 200"),
            ));
        }
        let tau = command.overrun_decay_tau_ms;
        if !(tau.is_finite() && tau > 0.0 && tau <= 60_000.0) {
            return Err(invalid(
                "command.overrun_decay_tau_ms",
                format!("{tau}: must be in (0, 60000]"),
            ));
        }
        let gap = command.stall_reset_ms;
        let period_ms = 1000.0 / command.rate_hz;
        if !(gap.is_finite() && gap >= 2.0 * period_ms && gap <= 60_000.0) {
            return Err(invalid(
                "command.stall_reset_ms",
                format!(
                    "{gap}: must be in [2 streamer periods = {:.1}, 60000]",
                    2.0 * period_ms
                ),
            ));
        }
        let (arm, arm_source) = match &command.calib {
            None => (builtin_arm(), ArmSource::BuiltIn),
            Some(c) => {
                let file = resolve("command.calib", c)?;
                command.calib = Some(file.clone());
                match awm_calib::load_arm(&file).map_err(|source| ConfigError::Calib {
                    path: path.to_path_buf(),
                    field: "command.calib",
                    source: Box::new(source),
                })? {
                    Some(a) => (a, ArmSource::File(file)),
                    None => (builtin_arm(), ArmSource::FileWithoutArm(file)),
                }
            }
        };
        if raw.ipc.node_name.is_empty() {
            return Err(invalid("ipc.node_name", "must not be empty".into()));
        }
        if let Err(e) = tracing_subscriber::EnvFilter::builder().parse(&raw.log.level) {
            return Err(invalid(
                "log.level",
                format!("{:?}: not a tracing filter: {e}", raw.log.level),
            ));
        }
        if let Some((i, b)) = raw
            .telemetry
            .stage_budget_us
            .iter()
            .enumerate()
            .find(|(_, b)| **b == 0 || **b > 10_000_000)
        {
            return Err(invalid(
                "telemetry.stage_budget_us",
                format!(
                    "stage {i} ({}) = {b}: must be 1..=10000000",
                    awm_ipc::TELEMETRY_STAGE_NAMES[i]
                ),
            ));
        }
        let v = &raw.virtual_time;
        if !(v.tick_work_ms.is_finite() && (0.0..=60_000.0).contains(&v.tick_work_ms)) {
            return Err(invalid(
                "virtual.tick_work_ms",
                format!("{}: must be in [0, 60000]", v.tick_work_ms),
            ));
        }
        if v.arm_initial_position.iter().any(|x| !x.is_finite()) {
            return Err(invalid(
                "virtual.arm_initial_position",
                "must be finite".into(),
            ));
        }
        let qn = v
            .arm_initial_orientation
            .iter()
            .map(|x| x * x)
            .sum::<f64>()
            .sqrt();
        if !(qn.is_finite() && (qn - 1.0).abs() <= 1e-3) {
            return Err(invalid(
                "virtual.arm_initial_orientation",
                format!("must be a unit quaternion [x, y, z, w] (norm {qn})"),
            ));
        }
        let teleop = raw.teleop;
        if control.mode == ControlMode::Teleop && teleop.is_none() {
            return Err(invalid(
                "teleop",
                "control.mode = \"teleop\" needs a [teleop] table naming the device \
                 (device = \"spacenav\", \"gamepad\" or \"keyboard\")"
                    .into(),
            ));
        }
        if let Some(t) = &teleop {
            if t.poll_ms == 0 || t.poll_ms > 100 {
                return Err(invalid(
                    "teleop.poll_ms",
                    format!("{}: must be 1..=100", t.poll_ms),
                ));
            }
            if t.max_age_ms <= t.poll_ms || t.max_age_ms > 10_000 {
                return Err(invalid(
                    "teleop.max_age_ms",
                    format!(
                        "{}: must be above teleop.poll_ms ({}) and at most 10000",
                        t.max_age_ms, t.poll_ms
                    ),
                ));
            }
            if !(1..=60_000).contains(&t.reopen_backoff_ms) {
                return Err(invalid(
                    "teleop.reopen_backoff_ms",
                    format!("{}: must be 1..=60000", t.reopen_backoff_ms),
                ));
            }
            if t.reopen_backoff_max_ms < t.reopen_backoff_ms || t.reopen_backoff_max_ms > 600_000 {
                return Err(invalid(
                    "teleop.reopen_backoff_max_ms",
                    format!(
                        "{}: must be at least teleop.reopen_backoff_ms ({}) and at most 600000",
                        t.reopen_backoff_max_ms, t.reopen_backoff_ms
                    ),
                ));
            }
            if let Some(l) = &t.lag {
                if !(0.0..=1.0).contains(&l.episode_fraction) {
                    return Err(invalid(
                        "teleop.lag.episode_fraction",
                        format!("{}: must be in [0, 1]", l.episode_fraction),
                    ));
                }
                if u64::from(l.min_ms) < t.poll_ms || l.min_ms > l.max_ms {
                    return Err(invalid(
                        "teleop.lag.min_ms",
                        format!(
                            "{}: must be at least teleop.poll_ms ({}) and at most \
                             teleop.lag.max_ms ({})",
                            l.min_ms, t.poll_ms, l.max_ms
                        ),
                    ));
                }
                if l.max_ms > awm_ipc::TELEOP_LAG_MAX_MS {
                    return Err(invalid(
                        "teleop.lag.max_ms",
                        format!(
                            "{}: must be at most {} (awm_ipc::TELEOP_LAG_MAX_MS)",
                            l.max_ms,
                            awm_ipc::TELEOP_LAG_MAX_MS
                        ),
                    ));
                }
            }
            // awm-teleop's own checks; its message names the field (`mapping.vx.scale`, ...).
            if let Err(e) = t.device_config().validate() {
                let awm_teleop::ConfigError::Invalid { field, why } = e;
                let field = field.strip_prefix("teleop.").unwrap_or(&field).to_owned();
                return Err(ConfigError::InvalidTeleop {
                    path: path.to_path_buf(),
                    field: format!("teleop.{field}"),
                    why,
                });
            }
        }
        let cfg = Self {
            source: path.to_path_buf(),
            audio,
            audio_input,
            camera,
            camera_input,
            pipeline,
            control,
            command,
            arm,
            arm_source,
            ipc: raw.ipc,
            rt: raw.rt,
            log: raw.log,
            telemetry: raw.telemetry,
            virtual_time: raw.virtual_time,
            teleop,
        };
        // The streamer's own validation, with the field it names.
        if let Err(e) = awm_streamer::Streamer::new(cfg.streamer_config()) {
            return Err(invalid("command", format!("the streamer refuses it: {e}")));
        }
        Ok(cfg)
    }

    /// The microphone level checks of `[audio]` (silence and clipping).
    pub fn level_watch(&self) -> LevelWatch {
        LevelWatch {
            silence_level: self.audio.silence_level,
            silence_after_s: self.audio.silence_max_s,
            clip_level: self.audio.clip_level,
            clip_after_s: self.audio.clip_max_s,
        }
    }

    /// Reloads this configuration's file (the embedded default re-parses itself).
    pub fn reload(&self) -> Result<Self, ConfigError> {
        if self.source == Path::new(EMBEDDED_SOURCE) {
            Self::embedded_default()
        } else {
            Self::load(&self.source)
        }
    }

    /// The command streamer's configuration: Kinova's 40 Hz defaults with `command.rate_hz`,
    /// the arm section's limits, box and frames, the arm frame = `command.frame`. The streamer's
    /// own stall decay is off (`hold_last`): the daemon applies `command.on_overrun` itself,
    /// timed from the loop's deadlines (see `stream::StreamCore`); a chunk older than the
    /// streamer's `max_age_ms` still gives zero.
    pub fn streamer_config(&self) -> StreamerConfig {
        let mut s = StreamerConfig::kinova_default();
        s.rate_hz = self.command.rate_hz;
        s.blend.decay_per_s = self.command.ensemble_decay_per_s;
        let a = &self.arm;
        s.limits = a.limits;
        s.workspace = a.workspace;
        s.frames.policy = a.frames.policy;
        s.frames.arm = self.command.frame;
        s.frames.calib_rotation_xyzw = a.frames.calib_rotation_xyzw;
        s.frames.lever_arm_m = a.frames.lever_arm_m;
        s.stall.on_stall = OnStall::HoldLast;
        s
    }

    /// Refuses `new` as a reload of `self` if it changes anything only a restart may change:
    /// `[audio]`, `[camera]`, `[pipeline]` (models, engine, seed), `[control]` (the period),
    /// `[ipc]`, `[rt]`, `[teleop]`, `command.frame`, `command.rate_hz`. Reloadable: the rest of
    /// `[command]` (the arm calibration file and its content: limits, workspace box, frames;
    /// the overrun policy and its decay; stop repeats), `[log]`, `[telemetry]`, `[virtual]`.
    pub fn check_reload(&self, new: &DaemonConfig) -> Result<(), ConfigError> {
        let refuse = |field: &'static str| ConfigError::NotReloadable {
            path: new.source.clone(),
            field,
        };
        let checks: [(&'static str, bool); 9] = [
            ("audio", self.audio == new.audio),
            ("teleop", self.teleop == new.teleop),
            ("camera", self.camera == new.camera),
            ("pipeline", self.pipeline == new.pipeline),
            ("control", self.control == new.control),
            ("ipc", self.ipc == new.ipc),
            ("rt", self.rt == new.rt),
            ("command.frame", self.command.frame == new.command.frame),
            (
                "command.rate_hz",
                self.command.rate_hz == new.command.rate_hz,
            ),
        ];
        match checks.iter().find(|(_, same)| !same) {
            Some((field, _)) => Err(refuse(field)),
            None => Ok(()),
        }
    }
}

/// The bundled configuration file in the build tree (the embedded default's source).
fn bundled_file() -> PathBuf {
    workspace_root().join("daemon/config/awmd.toml")
}

/// The base of the relative paths of the config file `file`: the bundled
/// `daemon/config/awmd.toml` of the build tree resolves against [`workspace_root`] (as the
/// embedded default, its copy, does); any other file against its own folder, made absolute.
pub fn base_of(file: &Path) -> PathBuf {
    let bundled = std::fs::canonicalize(bundled_file());
    if bundled.is_ok() && std::fs::canonicalize(file).ok() == bundled.ok() {
        return workspace_root();
    }
    let file = std::path::absolute(file).unwrap_or_else(|_| file.to_path_buf());
    file.parent().map(Path::to_path_buf).unwrap_or_default()
}

/// `p` of `field` in the configuration `source`: as is when absolute, else `base.join(p)`; the
/// one candidate must exist.
fn resolve(
    source: &Path,
    base: &Path,
    field: &'static str,
    p: &Path,
) -> Result<PathBuf, ConfigError> {
    let tried = if p.is_absolute() {
        p.to_path_buf()
    } else {
        base.join(p)
    };
    if tried.exists() {
        return Ok(tried);
    }
    let hint = if p.is_absolute() {
        "an absolute path is taken as is".to_owned()
    } else if source == Path::new(EMBEDDED_SOURCE) {
        format!(
            "the embedded default's relative paths are under the workspace root of the build, {}; \
             without that tree pass --config FILE (scripts/install writes /etc/awm/awmd.toml)",
            base.display()
        )
    } else {
        format!(
            "relative paths in this file are taken against {} only",
            base.display()
        )
    };
    Err(ConfigError::Missing {
        path: source.to_path_buf(),
        field,
        tried,
        hint,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_default_is_valid() {
        let c = DaemonConfig::embedded_default().unwrap();
        assert!(matches!(&c.audio_input, AudioInput::Wav(p) if p.exists()));
        assert_eq!(
            c.audio.wav.as_deref(),
            Some(match &c.audio_input {
                AudioInput::Wav(p) => p.as_path(),
                AudioInput::Ipc { .. } | AudioInput::Device(_) => Path::new(""),
            })
        );
        assert!(c.pipeline.model_dir.exists());
        assert_eq!(c.command.frame, Frame::Tool);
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
    fn the_trigger_is_period_by_default_audio_on_request_and_nothing_else() {
        assert_eq!(
            DaemonConfig::embedded_default().unwrap().control.trigger,
            Trigger::Period
        );
        let audio =
            EMBEDDED_DEFAULT.replace("period_ms = 50\n", "period_ms = 50\ntrigger = \"audio\"\n");
        let c = DaemonConfig::parse(&audio, Path::new("x.toml"), &workspace_root()).unwrap();
        assert_eq!(c.control.trigger, Trigger::Audio);
        let bad = audio.replace("\"audio\"", "\"clap\"");
        let e = DaemonConfig::parse(&bad, Path::new("x.toml"), &workspace_root())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("x.toml") && e.contains("trigger") && e.contains("clap"),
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

    fn parse(text: &str) -> Result<DaemonConfig, ConfigError> {
        DaemonConfig::parse(text, Path::new("t.toml"), &workspace_root())
    }

    #[test]
    fn the_embedded_default_uses_the_bundled_arm_calibration() {
        let c = DaemonConfig::embedded_default().unwrap();
        match &c.arm_source {
            ArmSource::File(p) => assert!(p.ends_with("calib/arm/kinova_gen3.toml"), "{p:?}"),
            other => panic!("{other:?}"),
        }
        let s = c.streamer_config();
        assert_eq!(s.rate_hz, 40.0);
        assert_eq!(s.limits.max_velocity, [0.05, 0.05, 0.05, 0.1, 0.1, 0.1]);
        assert!(s.workspace.is_some());
        assert_eq!(s.stall.on_stall, OnStall::HoldLast);
        assert_eq!(
            (s.frames.policy, s.frames.arm),
            (awm_streamer::Frame::Tool, awm_streamer::Frame::Tool)
        );
        assert_eq!(c.command.on_overrun, OverrunPolicy::Decay);
        assert_eq!(s.blend.decay_per_s, 5.0);
        let text =
            EMBEDDED_DEFAULT.replace("ensemble_decay_per_s = 5.0", "ensemble_decay_per_s = 20.0");
        assert_eq!(
            parse(&text).unwrap().streamer_config().blend.decay_per_s,
            20.0
        );
        let text = EMBEDDED_DEFAULT.replace("ensemble_decay_per_s = 5.0\n", "");
        assert_eq!(
            parse(&text).unwrap().streamer_config().blend.decay_per_s,
            5.0
        );
    }

    #[test]
    fn without_command_calib_the_builtin_defaults_apply() {
        let text = EMBEDDED_DEFAULT.replace("calib = \"calib/arm/kinova_gen3.toml\"", "");
        let c = parse(&text).unwrap();
        assert_eq!(c.arm_source, ArmSource::BuiltIn);
        assert_eq!(c.arm, builtin_arm());
        // The built-in limits are the shipped calibration's (the stop budget's).
        let shipped = awm_calib::load_arm(&workspace_root().join("calib/arm/kinova_gen3.toml"))
            .unwrap()
            .unwrap();
        assert_eq!(c.arm.limits.max_velocity, shipped.limits.max_velocity);
        let k = StreamerConfig::kinova_default();
        let s = c.streamer_config();
        assert_eq!(s.limits.max_velocity, BUILTIN_MAX_VELOCITY);
        assert_eq!(s.limits.max_acceleration, k.limits.max_acceleration);
        assert_eq!(s.limits.max_jerk, k.limits.max_jerk);
        assert_eq!(s.workspace, None);
        let e = parse(&EMBEDDED_DEFAULT.replace("calib/arm/kinova_gen3.toml", "nope.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("command.calib") && e.contains("nope.toml"),
            "{e}"
        );
    }

    #[test]
    fn new_fields_are_validated_naming_the_field() {
        for (from, to, field) in [
            ("rate_hz = 40.0", "rate_hz = 0.0", "command.rate_hz"),
            (
                "ensemble_decay_per_s = 5.0",
                "ensemble_decay_per_s = inf",
                "command.ensemble_decay_per_s",
            ),
            (
                "overrun_decay_tau_ms = 100.0",
                "overrun_decay_tau_ms = nan",
                "command.overrun_decay_tau_ms",
            ),
            ("level = \"info\"", "level = \"info,[=\"", "log.level"),
            (
                "stage_budget_us = [300, 2000,",
                "stage_budget_us = [0, 2000,",
                "telemetry.stage_budget_us",
            ),
            (
                "tick_work_ms = 0.0",
                "tick_work_ms = -1.0",
                "virtual.tick_work_ms",
            ),
            (
                "arm_initial_orientation = [0.0, 0.0, 0.0, 1.0]",
                "arm_initial_orientation = [0.0, 0.0, 0.0, 2.0]",
                "virtual.arm_initial_orientation",
            ),
            (
                "on_overrun = \"decay\"",
                "on_overrun = \"panic\"",
                "on_overrun",
            ),
        ] {
            assert!(EMBEDDED_DEFAULT.contains(from), "{from}");
            let e = parse(&EMBEDDED_DEFAULT.replace(from, to))
                .unwrap_err()
                .to_string();
            assert!(e.contains(field) && e.contains("t.toml"), "{field}: {e}");
        }
    }

    #[test]
    fn reload_refuses_only_what_needs_a_restart() {
        let old = parse(EMBEDDED_DEFAULT).unwrap();
        for ok in [
            EMBEDDED_DEFAULT.replace("on_overrun = \"decay\"", "on_overrun = \"hold_last\""),
            EMBEDDED_DEFAULT.replace("overrun_decay_tau_ms = 100.0", "overrun_decay_tau_ms = 7.0"),
            EMBEDDED_DEFAULT.replace("level = \"info\"", "level = \"debug\""),
            EMBEDDED_DEFAULT.replace("stop_repeats = 5", "stop_repeats = 2"),
            EMBEDDED_DEFAULT.replace("calib = \"calib/arm/kinova_gen3.toml\"", ""),
        ] {
            let new = parse(&ok).unwrap();
            old.check_reload(&new).unwrap();
        }
        for (from, to, field) in [
            ("period_ms = 50", "period_ms = 40", "`control`"),
            ("frame = \"tool\"", "frame = \"base\"", "`command.frame`"),
            ("rate_hz = 40.0", "rate_hz = 50.0", "`command.rate_hz`"),
            ("seed = 0", "seed = 3", "`pipeline`"),
            ("node_name = \"awmd\"", "node_name = \"awmd2\"", "`ipc`"),
            ("fps = 30.0", "fps = 15.0", "`camera`"),
            ("poll_ms = 5", "poll_ms = 6", "`audio`"),
            (
                "spin_before_deadline_us = 0",
                "spin_before_deadline_us = 5",
                "`rt`",
            ),
        ] {
            assert!(EMBEDDED_DEFAULT.contains(from), "{from}");
            let new = parse(&EMBEDDED_DEFAULT.replace(from, to)).unwrap();
            let e = old.check_reload(&new).unwrap_err().to_string();
            assert!(e.contains(field) && e.contains("not reloadable"), "{e}");
        }
    }

    #[test]
    fn publish_sensors_defaults_on_and_can_be_turned_off() {
        assert!(parse(EMBEDDED_DEFAULT).unwrap().ipc.publish_sensors);
        let without = EMBEDDED_DEFAULT.replace("publish_sensors = true\n", "");
        assert_ne!(without, EMBEDDED_DEFAULT);
        assert!(parse(&without).unwrap().ipc.publish_sensors, "default true");
        let off = EMBEDDED_DEFAULT.replace("publish_sensors = true", "publish_sensors = false");
        assert!(!parse(&off).unwrap().ipc.publish_sensors);
        let typo = EMBEDDED_DEFAULT.replace("publish_sensors = true", "publish_sensor = true");
        let e = parse(&typo).unwrap_err().to_string();
        assert!(e.contains("publish_sensor"), "{e}");
        // Not reloadable (it decides which ports the threads open at start-up).
        let e = parse(EMBEDDED_DEFAULT)
            .unwrap()
            .check_reload(&parse(&off).unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains("`ipc`") && e.contains("not reloadable"), "{e}");
    }

    /// The embedded default in `mode` with `teleop` appended (a `[teleop]` table or nothing).
    fn with_mode(mode: &str, teleop: &str) -> String {
        let t = EMBEDDED_DEFAULT.replace(
            "period_ms = 50\n",
            &format!("period_ms = 50\nmode = \"{mode}\"\n"),
        );
        assert_ne!(t, EMBEDDED_DEFAULT);
        format!("{t}\n{teleop}\n")
    }

    #[test]
    fn the_mode_is_policy_by_default_and_teleop_needs_a_valid_teleop_table() {
        let c = parse(EMBEDDED_DEFAULT).unwrap();
        assert_eq!(
            (c.control.mode, c.teleop.as_ref()),
            (ControlMode::Policy, None)
        );
        assert_eq!(
            parse(&with_mode("policy", "")).unwrap().control.mode,
            ControlMode::Policy
        );

        let spnav =
            "[teleop]\ndevice = \"spacenav\"\n[teleop.spacenav]\nsocket = \"/tmp/s.sock\"\n";
        let c = parse(&with_mode("teleop", spnav)).unwrap();
        assert_eq!(c.control.mode, ControlMode::Teleop);
        let t = c.teleop.as_ref().unwrap();
        assert_eq!((t.max_age_ms, t.poll_ms), (100, 5));
        let d = t.device_config();
        assert_eq!(d.device, awm_teleop::DeviceKind::Spacenav);
        assert_eq!(
            d.spacenav.unwrap().socket,
            std::path::PathBuf::from("/tmp/s.sock")
        );
        // The table round-trips through the file's TOML text.
        let raw: DaemonToml = toml::from_str(&with_mode("teleop", spnav)).unwrap();
        let back: DaemonToml = toml::from_str(&raw.to_toml_string().unwrap()).unwrap();
        assert_eq!(back, raw);
        // A [teleop] table in policy mode is validated and kept (unused).
        assert!(parse(&with_mode("policy", spnav)).unwrap().teleop.is_some());

        let err = |text: String| parse(&text).unwrap_err().to_string();
        let e = err(with_mode("teleop", ""));
        assert!(
            e.contains("t.toml") && e.contains("`teleop`") && e.contains("control.mode"),
            "{e}"
        );
        let e = err(with_mode("remote", ""));
        assert!(e.contains("t.toml") && e.contains("remote"), "{e}");
        for (table, field) in [
            (spnav.to_string(), ""),
            ("[teleop]\ndevice = \"spacenav\"\nmax_age_ms = 5\n".into(), "`teleop.max_age_ms`"),
            ("[teleop]\ndevice = \"spacenav\"\npoll_ms = 0\n".into(), "`teleop.poll_ms`"),
            (
                "[teleop]\ndevice = \"spacenav\"\nreopen_backoff_ms = 500\nreopen_backoff_max_ms = 100\n"
                    .into(),
                "`teleop.reopen_backoff_max_ms`",
            ),
            ("[teleop]\ndevice = \"gamepad\"\n".into(), "`teleop.gamepad`"),
            (
                format!("{spnav}[teleop.lag]\nepisode_fraction = 0.35\nmin_ms = 100\nmax_ms = 800\nseed = 3\n"),
                "",
            ),
            (
                format!("{spnav}[teleop.lag]\nepisode_fraction = 1.5\nmin_ms = 100\nmax_ms = 800\n"),
                "`teleop.lag.episode_fraction`",
            ),
            (
                format!("{spnav}[teleop.lag]\nepisode_fraction = 0.5\nmin_ms = 900\nmax_ms = 800\n"),
                "`teleop.lag.min_ms`",
            ),
            (
                format!("{spnav}[teleop.lag]\nepisode_fraction = 0.5\nmin_ms = 2\nmax_ms = 800\n"),
                "`teleop.lag.min_ms`",
            ),
            (
                format!("{spnav}[teleop.lag]\nepisode_fraction = 0.5\nmin_ms = 100\nmax_ms = 2001\n"),
                "`teleop.lag.max_ms`",
            ),
            (
                format!("{spnav}[teleop.lag]\nepisode_fraction = 0.5\nmin_ms = 100\nmax_ms = 800\nlag = 3\n"),
                "lag",
            ),
            (
                "[teleop]\ndevice = \"spacenav\"\n[teleop.spacenav]\nfull_scale = -1.0\n".into(),
                "`teleop.spacenav.full_scale`",
            ),
            (
                "[teleop]\ndevice = \"spacenav\"\n[teleop.mapping]\nmax_linear = 0.1\nmax_angular = 0.5\ndeadman = 0\nvx = { source = 0, scale = 0.1, dead_band = 1.5 }\n"
                    .into(),
                "`teleop.mapping.vx",
            ),
        ] {
            if field.is_empty() {
                parse(&with_mode("teleop", &table)).unwrap();
                continue;
            }
            let e = err(with_mode("teleop", &table));
            assert!(e.contains("t.toml") && e.contains(field), "{field}: {e}");
        }
        // Unknown keys, in the daemon's part of the table and in awm-teleop's.
        let e = err(with_mode(
            "teleop",
            "[teleop]\ndevice = \"spacenav\"\nmax_age = 5\n",
        ));
        assert!(e.contains("t.toml") && e.contains("max_age"), "{e}");
        let e = err(with_mode(
            "teleop",
            "[teleop]\ndevice = \"spacenav\"\n[teleop.spacenav]\nsock = \"/x\"\n",
        ));
        assert!(e.contains("t.toml") && e.contains("sock"), "{e}");

        // Neither the mode nor the table is reloadable.
        let old = parse(&with_mode("teleop", spnav)).unwrap();
        let e = old
            .check_reload(&parse(&with_mode("policy", spnav)).unwrap())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`control`") && e.contains("not reloadable"),
            "{e}"
        );
        let other = spnav.replace("/tmp/s.sock", "/tmp/t.sock");
        let e = old
            .check_reload(&parse(&with_mode("teleop", &other)).unwrap())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`teleop`") && e.contains("not reloadable"),
            "{e}"
        );
    }

    /// The embedded default with `audio.source = "ipc"` plus `audio` in place of its `wav`
    /// line, and `camera` in place of the camera's source, width and height.
    fn ipc_config(audio: &str, camera: &str) -> String {
        EMBEDDED_DEFAULT
            .replace(
                "wav = \"audio/tests/golden/chirp_200_4000_2s.f32.wav\"",
                &format!("source = \"ipc\"\n{audio}"),
            )
            .replace("source = \"synthetic\"\nwidth = 640\nheight = 480", camera)
    }

    #[test]
    fn ipc_sources_are_validated_into_typed_inputs() {
        let c = parse(&ipc_config(
            "sample_rate = 44100",
            "source = \"ipc\"\nwidth = 112\nheight = 112",
        ))
        .unwrap();
        assert_eq!(
            c.audio_input,
            AudioInput::Ipc {
                sample_rate: 44_100,
                channel: 0
            }
        );
        assert_eq!(c.audio.wav, None);
        assert!(matches!(
            c.camera_input,
            CameraInput::Ipc {
                width: 112,
                height: 112
            }
        ));
        // The default stays the WAV file and the synthetic camera.
        let d = parse(EMBEDDED_DEFAULT).unwrap();
        assert!(matches!(d.audio_input, AudioInput::Wav(_)));
        assert!(matches!(
            d.camera_input,
            CameraInput::Synthetic { width: 640, .. }
        ));
    }

    /// The embedded default with `audio` in place of its `wav` line.
    fn with_audio(audio: &str) -> String {
        EMBEDDED_DEFAULT.replace(
            "wav = \"audio/tests/golden/chirp_200_4000_2s.f32.wav\"",
            audio,
        )
    }

    #[test]
    fn a_device_source_is_validated_into_its_device_config() {
        let c = parse(&with_audio(
            "source = \"device\"\ndevice = \"hw:1,0\"\nsample_rate = 48000\nformat = \"i24\"\n\
             channels = 2\nbuffer_frames = 480",
        ))
        .unwrap();
        let AudioInput::Device(d) = &c.audio_input else {
            panic!("{:?}", c.audio_input);
        };
        assert_eq!(
            (
                d.name.as_str(),
                d.sample_rate,
                d.format,
                d.channels,
                d.channel
            ),
            ("hw:1,0", 48_000, DeviceFormat::I24, 2, 0)
        );
        assert_eq!(d.buffer_frames, Some(480));
        for (audio, field) in [
            ("source = \"device\"\nsample_rate = 48000", "audio.device"),
            (
                "source = \"device\"\ndevice = \" \"\nsample_rate = 48000",
                "audio.device",
            ),
            ("source = \"device\"\ndevice = \"mic\"", "audio.sample_rate"),
            (
                "source = \"device\"\ndevice = \"mic\"\nsample_rate = 22050",
                "audio.sample_rate",
            ),
            (
                "source = \"device\"\ndevice = \"mic\"\nsample_rate = 48000\nformat = \"u8\"",
                "format",
            ),
            (
                "source = \"device\"\ndevice = \"mic\"\nsample_rate = 48000\nchannels = 0",
                "audio.channels",
            ),
            (
                "source = \"device\"\ndevice = \"mic\"\nsample_rate = 48000\nbuffer_frames = 0",
                "audio.buffer_frames",
            ),
            (
                "source = \"device\"\ndevice = \"mic\"\nsample_rate = 48000\n\
                 reopen_backoff_ms = 500\nreopen_backoff_max_ms = 100",
                "audio.reopen_backoff_max_ms",
            ),
            // Device-only keys with another source.
            (
                "wav = \"audio/tests/golden/chirp_200_4000_2s.f32.wav\"\ndevice = \"mic\"",
                "audio.device",
            ),
            (
                "source = \"ipc\"\nsample_rate = 44100\nbuffer_frames = 441",
                "audio.buffer_frames",
            ),
        ] {
            let e = parse(&with_audio(audio)).unwrap_err().to_string();
            assert!(e.contains(field) && e.contains("t.toml"), "{field}: {e}");
        }
        // The channel must exist on the device (named `audio.channel`).
        let text =
            with_audio("source = \"device\"\ndevice = \"mic\"\nsample_rate = 48000\nchannels = 2")
                .replace("channel = 0", "channel = 2");
        let e = parse(&text).unwrap_err().to_string();
        assert!(e.contains("audio.channel") && e.contains("below"), "{e}");
        // Level checks and the audio age.
        for (from, to, field) in [
            (
                "silence_max_s = 5.0",
                "silence_max_s = -1.0",
                "audio.silence_max_s",
            ),
            ("clip_level = 0.999", "clip_level = 1.5", "audio.clip_level"),
            (
                "audio_max_age_ms = 300",
                "audio_max_age_ms = 0",
                "control.audio_max_age_ms",
            ),
        ] {
            assert!(EMBEDDED_DEFAULT.contains(from), "{from}");
            let e = parse(&EMBEDDED_DEFAULT.replace(from, to))
                .unwrap_err()
                .to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
    }

    #[test]
    fn images_and_v4l2_cameras_are_validated_naming_the_field() {
        let cam = |camera: &str| {
            EMBEDDED_DEFAULT.replace("source = \"synthetic\"\nwidth = 640\nheight = 480", camera)
        };
        let c = parse(&cam(
            "source = \"images\"\npath = \"camera/tests\"\nlooped = false\nwidth = 640\nheight = 480",
        ))
        .unwrap();
        assert!(
            matches!(&c.camera_input, CameraInput::Images { path, looped: false, .. } if path.is_dir()),
            "{:?}",
            c.camera_input
        );
        let c = parse(&cam(
            "source = \"v4l2\"\npath = \"/dev/video7\"\nformat = \"mjpeg\"\nwidth = 1280\nheight = 720",
        ))
        .unwrap();
        assert_eq!(
            c.camera_input,
            CameraInput::V4l2 {
                path: PathBuf::from("/dev/video7"),
                format: PixelFormat::Mjpeg,
                width: 1280,
                height: 720,
                fps: 30.0
            }
        );
        for (camera, field) in [
            ("source = \"images\"", "camera.path"),
            (
                "source = \"images\"\npath = \"no/such/folder\"",
                "camera.path",
            ),
            ("source = \"v4l2\"", "camera.path"),
            ("source = \"v4l2\"\npath = \"video0\"", "absolute path"),
            (
                "source = \"v4l2\"\npath = \"/dev/video0\"\nformat = \"h264\"",
                "format",
            ),
            ("source = \"synthetic\"\npath = \"x\"", "camera.path"),
            (
                "source = \"images\"\npath = \"camera/tests\"\nformat = \"yuyv\"",
                "camera.format",
            ),
            ("source = \"synthetic\"\nlooped = true", "camera.looped"),
        ] {
            let e = parse(&cam(camera)).unwrap_err().to_string();
            assert!(e.contains(field) && e.contains("t.toml"), "{field}: {e}");
        }
    }

    #[test]
    fn ipc_source_errors_name_the_field() {
        let synthetic = "source = \"synthetic\"\nwidth = 640\nheight = 480";
        for (audio, camera, field) in [
            ("", synthetic, "audio.sample_rate"),
            ("sample_rate = 22050", synthetic, "audio.sample_rate"),
            ("sample_rate = 44100", "source = \"webcam\"", "source"),
            (
                "sample_rate = 44100",
                "source = \"ipc\"\nwidth = 4096\nheight = 4096",
                "camera.width",
            ),
        ] {
            let e = parse(&ipc_config(audio, camera)).unwrap_err().to_string();
            assert!(e.contains(field) && e.contains("t.toml"), "{field}: {e}");
        }
        // A WAV source needs its file and takes no sample rate.
        let no_wav =
            EMBEDDED_DEFAULT.replace("wav = \"audio/tests/golden/chirp_200_4000_2s.f32.wav\"", "");
        let e = parse(&no_wav).unwrap_err().to_string();
        assert!(e.contains("audio.wav") && e.contains("required"), "{e}");
        let rate = EMBEDDED_DEFAULT.replace("channel = 0", "channel = 0\nsample_rate = 44100");
        let e = parse(&rate).unwrap_err().to_string();
        assert!(e.contains("audio.sample_rate"), "{e}");
    }

    #[test]
    fn the_raw_file_round_trips_through_its_toml_text() {
        let raw: DaemonToml = toml::from_str(EMBEDDED_DEFAULT).unwrap();
        let text = raw.to_toml_string().unwrap();
        let again: DaemonToml = toml::from_str(&text).unwrap();
        assert_eq!(again, raw, "{text}");
        let written = DaemonConfig::parse(&text, Path::new(EMBEDDED_SOURCE), &workspace_root());
        assert_eq!(written.unwrap(), DaemonConfig::embedded_default().unwrap());
    }

    /// The embedded default with `model_dir` and `command.calib` absolute (into the workspace)
    /// and `[audio]` given by `audio`: a config file to write anywhere.
    fn file_text(audio: &str) -> String {
        let root = workspace_root();
        let text = EMBEDDED_DEFAULT
            .replace(
                "model_dir = \"onnx/models/realtime\"",
                &format!(
                    "model_dir = \"{}\"",
                    root.join("onnx/models/realtime").display()
                ),
            )
            .replace(
                "calib = \"calib/arm/kinova_gen3.toml\"",
                &format!(
                    "calib = \"{}\"",
                    root.join("calib/arm/kinova_gen3.toml").display()
                ),
            )
            .replace(
                "wav = \"audio/tests/golden/chirp_200_4000_2s.f32.wav\"",
                audio,
            );
        assert!(text.contains(audio));
        text
    }

    const WAV: &str = "audio/tests/golden/chirp_200_4000_2s.f32.wav";

    #[test]
    fn a_relative_path_in_a_config_file_resolves_beside_the_file() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join("sounds")).unwrap();
        let wav = dir.path().join("sounds/mic.wav");
        std::fs::copy(workspace_root().join(WAV), &wav).unwrap();
        let file = dir.path().join("awmd.toml");
        std::fs::write(&file, file_text("wav = \"sounds/mic.wav\"")).unwrap();
        let c = DaemonConfig::load(&file).unwrap();
        assert_eq!(c.audio_input, AudioInput::Wav(wav.clone()));
        assert_eq!(c.audio.wav.as_deref(), Some(wav.as_path()));
        assert_eq!(base_of(&file), dir.path());
        // A copy written elsewhere through DaemonToml, its paths made absolute against the
        // original's base, names the same files.
        let mut raw: DaemonToml = toml::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
        raw.make_paths_absolute(&base_of(&file));
        let elsewhere = tempfile::tempdir().unwrap();
        let copy = elsewhere.path().join("copy.toml");
        std::fs::write(&copy, raw.to_toml_string().unwrap()).unwrap();
        let again = DaemonConfig::load(&copy).unwrap();
        assert_eq!(again.audio_input, c.audio_input);
        assert_eq!(again.pipeline, c.pipeline);
        assert_eq!(again.command, c.command);
    }

    #[test]
    fn a_relative_path_only_under_the_workspace_root_or_the_cwd_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("awmd.toml");
        // Under the workspace root only (the old second candidate).
        assert!(workspace_root().join(WAV).exists());
        std::fs::write(&file, file_text(&format!("wav = \"{WAV}\""))).unwrap();
        let e = DaemonConfig::load(&file).unwrap_err();
        match &e {
            ConfigError::Missing {
                path, field, tried, ..
            } => {
                assert_eq!(path, &file);
                assert_eq!(*field, "audio.wav");
                assert_eq!(tried, &dir.path().join(WAV));
            }
            other => panic!("{other:?}"),
        }
        let msg = e.to_string();
        for part in [
            file.display().to_string(),
            "`audio.wav`".into(),
            dir.path().join(WAV).display().to_string(),
        ] {
            assert!(msg.contains(&part), "{part}: {msg}");
        }
        // Under the working directory (the crate's folder under cargo test) and the workspace
        // root, not beside the file: refused as well.
        assert!(Path::new("Cargo.toml").is_file());
        let abs_wav = workspace_root().join(WAV);
        let text = file_text(&format!(
            "wav = \"{}\"\ncalib = \"Cargo.toml\"",
            abs_wav.display()
        ));
        std::fs::write(&file, text).unwrap();
        let e = DaemonConfig::load(&file).unwrap_err();
        assert!(
            matches!(&e, ConfigError::Missing { field: "audio.calib", tried, .. }
                if tried == &dir.path().join("Cargo.toml")),
            "{e:?}"
        );
        let msg = e.to_string();
        assert!(
            msg.contains(&file.display().to_string()) && msg.contains("`audio.calib`"),
            "{msg}"
        );
        // An absolute path that does not exist: the path itself.
        let gone = dir.path().join("gone.wav");
        std::fs::write(&file, file_text(&format!("wav = \"{}\"", gone.display()))).unwrap();
        let e = DaemonConfig::load(&file).unwrap_err();
        assert!(
            matches!(&e, ConfigError::Missing { field: "audio.wav", tried, .. } if tried == &gone),
            "{e:?}"
        );
    }

    #[test]
    fn the_bundled_file_resolves_against_the_workspace_root_and_a_copy_of_it_does_not() {
        let bundled = workspace_root().join("daemon/config/awmd.toml");
        assert_eq!(base_of(&bundled), workspace_root());
        let c = DaemonConfig::load(&bundled).unwrap();
        let embedded = DaemonConfig::embedded_default().unwrap();
        assert_eq!(c.audio_input, embedded.audio_input);
        assert_eq!(c.pipeline, embedded.pipeline);
        let dir = tempfile::tempdir().unwrap();
        let copy = dir.path().join("awmd.toml");
        std::fs::copy(&bundled, &copy).unwrap();
        let e = DaemonConfig::load(&copy).unwrap_err();
        assert!(
            matches!(&e, ConfigError::Missing { path, .. } if path == &copy),
            "{e:?}"
        );
    }

    #[test]
    fn the_embedded_default_without_its_build_tree_says_to_pass_a_config_file() {
        let gone = Path::new("/nonexistent/awm-build-tree");
        let e =
            DaemonConfig::parse(EMBEDDED_DEFAULT, Path::new(EMBEDDED_SOURCE), gone).unwrap_err();
        assert!(
            matches!(&e, ConfigError::Missing { field: "audio.wav", tried, .. }
                if tried == &gone.join(WAV)),
            "{e:?}"
        );
        let msg = e.to_string();
        assert!(msg.contains(EMBEDDED_SOURCE), "{msg}");
        assert!(msg.contains("pass --config FILE"), "{msg}");
        assert!(msg.contains(&gone.join(WAV).display().to_string()), "{msg}");
    }
}
