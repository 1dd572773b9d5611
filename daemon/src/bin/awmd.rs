//! `awmd`: the awm control-loop daemon (audio + camera → 50 ms model tick → 40 Hz command
//! streamer → iceoryx2 twist commands, heartbeat and telemetry). See `daemon/README.md`.
//!
//! `awmd --virtual-time --ticks N [--record FILE]` runs the same loop on a virtual clock against
//! the configured WAV microphone, synthetic camera and a kinematic arm, as fast as the models
//! run, and exits (no IPC, no signals, no systemd).
//!
//! `awmd --check-config FILE` loads and validates FILE and checks what can be checked without
//! running the loop (the microphone and camera sources, the audio calibration, the model bundle
//! against its manifest, the arm calibration), one `ok …` line per check; the first failure is
//! one `Error: …` line on stderr and exit status 2 (a runtime failure of the daemon is 1).

use std::io::IsTerminal as _;
use std::path::{Path, PathBuf};

use anyhow::Context as _;
use awm_audio::device::DeviceSource;
use awm_audio::source::{AudioSource as _, WavSource};
use awm_camera::{SourceSpec, open_source};
use awm_core::Timestamp;
use awm_daemon::config::{AudioInput, CameraInput, DaemonConfig};
use awm_daemon::ipc_sensors::source_spec;
use awm_daemon::stream::StreamSettings;
use awm_daemon::tick::TickOutcome;
use awm_daemon::tick::{SensorSpec, TickCore, camera_chain, normaliser};
use awm_daemon::virtual_time::{
    DefaultWorld, RecordFormat, VirtualOptions, record_to_file, run_virtual,
};
use awm_onnx::{GraphId, Integrity};
use clap::Parser;
use tracing_subscriber::EnvFilter;
use tracing_subscriber::prelude::*;

#[derive(Debug, Parser)]
#[command(name = "awmd", about = "The awm control-loop daemon")]
struct Args {
    /// Configuration file (TOML). Default: the copy of `daemon/config/awmd.toml` embedded at
    /// build time (its relative paths resolve in the build tree; an installed service passes
    /// --config).
    #[arg(long, conflicts_with = "check_config")]
    config: Option<PathBuf>,
    /// Load and validate FILE, check its sources, calibration files and model bundle without
    /// running the loop, print one `ok` line per check and exit: 0 if all pass, 2 on the first
    /// failure (`Error: …` on stderr).
    #[arg(long, value_name = "FILE", conflicts_with = "virtual_time")]
    check_config: Option<PathBuf>,
    /// Run the loop on a virtual clock (deterministic, as fast as the models run) for `--ticks`
    /// ticks, then exit.
    #[arg(long, requires = "ticks")]
    virtual_time: bool,
    /// Ticks of a virtual-time run (the ticks while the spectrogram window fills count).
    #[arg(long, requires = "virtual_time")]
    ticks: Option<u64>,
    /// Write every published TwistCommand of a virtual-time run to FILE.
    #[arg(long, requires = "virtual_time")]
    record: Option<PathBuf>,
    /// Format of `--record`: `jsonl` (one JSON object per line) or `bin` (80-byte TwistCommand
    /// records, little-endian); see daemon/README.md.
    #[arg(long, default_value = "jsonl", requires = "record")]
    record_format: RecordFormat,
    /// Seed of the models' noise for a virtual-time run (default: `pipeline.seed`).
    #[arg(long, requires = "virtual_time")]
    seed: Option<u64>,
}

/// Exit status of a failed `--check-config` (a runtime failure is 1).
const CHECK_FAILED: u8 = 2;

fn main() -> std::process::ExitCode {
    let args = Args::parse();
    if let Some(file) = &args.check_config {
        return match check_config(file, &mut |line| println!("{line}")) {
            Ok(()) => std::process::ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("Error: {}", awm_core::error_text(&*e));
                std::process::ExitCode::from(CHECK_FAILED)
            }
        };
    }
    // One line: the error and each cause it does not already name.
    awm_core::exit_with("awmd", run(args))
}

/// `--check-config FILE`: every check awmd's start-up makes before its loop runs, without IPC,
/// threads or signals; `ok` reports one line per check passed. Errors name the file and field.
fn check_config(file: &Path, ok: &mut dyn FnMut(String)) -> anyhow::Result<()> {
    let cfg = DaemonConfig::load(file)?;
    let src = file.display();
    ok(format!("ok config {src}"));
    EnvFilter::builder().parse(&cfg.log.level).map_err(|e| {
        anyhow::anyhow!("config {src}: field `log.level`: {:?}: {e}", cfg.log.level)
    })?;
    ok(format!("ok log.level {:?}", cfg.log.level));

    // The microphone: what awmd opens at start-up.
    let field = |f: &str| format!("config {src}: field `{f}`");
    match &cfg.audio_input {
        AudioInput::Wav(p) => {
            let w = WavSource::open(
                p.clone(),
                cfg.audio.channel,
                cfg.audio.pacing,
                cfg.audio.looped,
            )
            .with_context(|| field("audio.wav"))?;
            let i = w.info();
            ok(format!(
                "ok audio.wav {} ({} Hz, {} channel(s), {}, channel {} taken)",
                p.display(),
                i.sample_rate,
                i.channels,
                i.format,
                i.channel
            ));
        }
        AudioInput::Device(dev) => {
            let d = DeviceSource::open(dev.clone()).with_context(|| field("audio.device"))?;
            let i = d.info();
            ok(format!(
                "ok audio.device {} opened ({} Hz, {} channel(s), {})",
                i.name, i.sample_rate, i.channels, i.format
            ));
        }
        AudioInput::Ipc {
            sample_rate,
            channel,
        } => ok(format!(
            "skip audio: source = \"ipc\" ({sample_rate} Hz, channel {channel}): another process \
             publishes awm/audio, nothing to open here"
        )),
    }
    // What the bundle declares of its inputs (awm.fbank, the image size and awm.image_norm).
    let sensors = SensorSpec::from_bundle(&cfg).with_context(|| field("pipeline.model_dir"))?;
    normaliser(&cfg, &sensors.fbank).with_context(|| field("audio.calib"))?;
    match &cfg.audio.calib {
        Some(p) => ok(format!("ok audio.calib {}", p.display())),
        None => ok("ok audio.calib (none: the built-in min/max normaliser)".to_owned()),
    }

    // The camera.
    match &cfg.camera_input {
        CameraInput::Ipc { width, height } => ok(format!(
            "skip camera: source = \"ipc\" ({width}x{height}): another process publishes \
             awm/camera, nothing to open here"
        )),
        input => {
            let spec =
                source_spec(input).map_err(|e| anyhow::anyhow!("{}: {e}", field("camera")))?;
            let (what, key) = match &spec {
                SourceSpec::V4l2(_) => ("v4l2", "camera.path"),
                SourceSpec::Images { .. } => ("images", "camera.path"),
                SourceSpec::Synthetic(_) => ("synthetic", "camera"),
            };
            let cam = open_source(&spec).with_context(|| field(key))?;
            let i = cam.info();
            ok(format!(
                "ok camera {what}: {} opened ({}x{}, {})",
                i.name, i.width, i.height, i.native_format
            ));
        }
    }

    // The model bundle: the manifest, every graph's digest and contract, their dimensions
    // against the window, the camera input and the streamer's chunks.
    let image_len = camera_chain(&sensors)
        .with_context(|| field("camera"))?
        .image_len;
    TickCore::load(
        &cfg,
        cfg.audio.window_frames,
        sensors.fbank.n_mels,
        image_len,
    )
    .with_context(|| field("pipeline.model_dir"))?;
    ok(format!(
        "ok models {} ({} graphs, {})",
        cfg.pipeline.model_dir.display(),
        GraphId::ALL.len(),
        match cfg.pipeline.integrity {
            Integrity::Manifest => "manifest verified",
            Integrity::Unchecked => "integrity = \"unchecked\": NOT verified against a manifest",
        }
    ));

    // The streamer: the arm calibration's limits, workspace box and frames.
    StreamSettings::from_config(&cfg).with_context(|| field("command"))?;
    ok(format!("ok command.calib {}", cfg.arm_source));
    Ok(())
}

fn run(args: Args) -> anyhow::Result<()> {
    let rust_log = std::env::var_os("RUST_LOG").is_some();
    let initial = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let (filter, handle) = tracing_subscriber::reload::Layer::new(initial);
    tracing_subscriber::registry()
        .with(filter)
        .with(
            tracing_subscriber::fmt::layer()
                .with_writer(std::io::stderr)
                // Colour codes only for a terminal (not for journald, files or pipes).
                .with_ansi(std::io::stderr().is_terminal()),
        )
        .init();
    let cfg = match &args.config {
        Some(p) => DaemonConfig::load(p)?,
        // The embedded default, whatever the working directory holds (an installed service
        // passes --config; daemon/src/config.rs says where the default's paths resolve).
        None => DaemonConfig::embedded_default()?,
    };
    let apply = move |level: &str| -> Result<bool, String> {
        if rust_log {
            tracing::info!(level, "RUST_LOG is set and overrides log.level");
            return Ok(false);
        }
        let f = EnvFilter::builder()
            .parse(level)
            .map_err(|e| format!("log.level {level:?}: {e}"))?;
        handle.reload(f).map_err(|e| e.to_string())?;
        Ok(true)
    };
    if let Err(e) = apply(&cfg.log.level) {
        anyhow::bail!("{}: {e}", cfg.source.display());
    }
    if args.virtual_time {
        return virtual_time(&args, &cfg);
    }
    let hooks = awm_daemon::run::RunHooks {
        log_filter: Some(Box::new(apply)),
    };
    awm_daemon::run::run_with(cfg, hooks).context("awmd")?;
    Ok(())
}

fn virtual_time(args: &Args, cfg: &DaemonConfig) -> anyhow::Result<()> {
    let ticks = args.ticks.unwrap_or(0);
    let mut world = DefaultWorld::from_config(cfg)?;
    let opts = VirtualOptions {
        ticks,
        seed: args.seed,
        start: Timestamp(0),
    };
    tracing::info!(ticks, seed = ?args.seed, config = %cfg.source.display(), "virtual time");
    awm_daemon::run::log_arm(cfg);
    let r = run_virtual(cfg, &mut world, &opts).context("awmd --virtual-time")?;
    if let Some(path) = &args.record {
        record_to_file(path, args.record_format, &r.commands)
            .with_context(|| format!("--record {}", path.display()))?;
    }
    let failed = r
        .ticks
        .iter()
        .filter(|t| matches!(t.outcome, TickOutcome::Failed(_)))
        .count();
    println!(
        "virtual time: ticks={} ok={} filling={} stale={} stale_arm={} failed={} missed={} commands={} \
         chunks_rejected={} seed={} virtual_s={:.3} wall_s={:.3}{}",
        r.ticks.len(),
        r.count(TickOutcome::Chunk),
        r.count(TickOutcome::Filling),
        r.count(TickOutcome::StaleCamera),
        r.count(TickOutcome::StaleArm),
        failed,
        r.missed,
        r.commands.len(),
        r.chunks_rejected,
        r.seed,
        r.end.as_secs_f64(),
        r.wall.as_secs_f64(),
        match &args.record {
            Some(p) => format!(" record={}", p.display()),
            None => String::new(),
        }
    );
    Ok(())
}
