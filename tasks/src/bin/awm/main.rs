//! `awm`: the user-facing tool of the awm controller.
//!
//! * `awm fbank IN.wav --out OUT.npy [--calib FILE]`: log-Mel features exactly as the daemon computes
//!   them (same resampler, filterbank and normaliser code), for training.
//! * `awm calib audio DIR --out FILE`: normalisation statistics of a folder of WAVs.
//! * `awm devices`: capture devices (audio and video) and their configurations.
//! * `awm run`: the whole chain (daemon + mock arm driver) with a status line per second.
//! * `awm capture --device NAME --rate R --out OUT.npy`: features of a live device through the
//!   daemon's real-time front end.
//! * `awm eval water --trials N --seed S [--json] [--baseline] [--models DIR]`: closed-loop
//!   trials of the water-filling scene in virtual time (`eval.rs`); with `--real-time`, through
//!   the real processes in wall-clock time (`eval_rt.rs`).
//! * `awm replay DIR [--episode N] [--models BUNDLE]`: a recorded episode through the daemon's
//!   chain in virtual time against the recorded commands (`replay.rs`).
//! * `awm view DIR | --live`: a recording, its replay or a running daemon in Rerun (`view.rs`).

mod chain;
mod dataset;
mod eval;
mod eval_piano;
mod eval_report;
mod eval_rt;
mod record;
mod record_cmd;
mod relabel;
mod replay;
mod view;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use awm_audio::FbankConfig;
use awm_audio::device::{DeviceConfig, DeviceFormat, DeviceSource};
use awm_audio::frontend::{Frontend, FrontendWorker};
use awm_audio::npy::write_npy_f32;
use awm_audio::ring::sample_ring;
use awm_audio::source::{AudioSource, EventSink};
use awm_audio::wav::read_wav;
use awm_audio::window::spectrogram_window;
use awm_calib::{AudioCalibration, CalibrationFile, compute_audio_stats, load_normaliser};
use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(
    name = "awm",
    version,
    about = "awm: a real-time robot controller that listens"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Run the whole chain: the daemon (awmd: microphone, camera, models, 50 ms loop, streamer)
    /// and the arm driver (awm-arm, mock arm by default) as processes, with a status line each
    /// second; Ctrl-C stops the daemon (arm commanded to zero), then the driver.
    Run(chain::RunArgs),
    /// Compute Kaldi log-Mel features of a WAV file into a float32 .npy of shape [frames, 128].
    ///
    /// Input of any supported rate (44.1, 48, 96, 192 kHz) and sample format is resampled to
    /// 44.1 kHz first. Values are raw log energies unless --calib is given.
    Fbank {
        /// The WAV file.
        input: PathBuf,
        /// Where to write the .npy.
        #[arg(long)]
        out: PathBuf,
        /// Normalise to [-1, 1] with the statistics of this calibration file.
        #[arg(long)]
        calib: Option<PathBuf>,
        /// Channel of a multichannel file (0-based).
        #[arg(long, default_value_t = 0)]
        channel: u16,
    },
    /// Compute calibration data.
    Calib {
        #[command(subcommand)]
        what: CalibCommand,
    },
    /// List audio capture devices and video devices with their supported configurations.
    Devices,
    /// Closed-loop evaluation in virtual time, through the daemon's tick and streamer code.
    Eval {
        #[command(subcommand)]
        what: EvalCommand,
    },
    /// Record teleoperated episodes (sound, images, arm state, teleop and executed commands)
    /// into a LeRobot-format dataset: starts awmd in teleop mode (or --attach to a running one).
    Record(record_cmd::RecordArgs),
    /// A recorded dataset (`awm record`): `info DIR`, `check DIR [--json]`.
    Dataset {
        #[command(subcommand)]
        what: dataset::DatasetCommand,
    },
    /// Replay a recorded episode (`awm record`) through the daemon's own front end, tick and
    /// streamer in virtual time, deterministically, and report per tick where the models'
    /// commands differ from the recorded ones.
    Replay(replay::ReplayArgs),
    /// A recorded episode (with its `awm replay --record` predictions) or a running daemon
    /// (--live) on one timeline in Rerun: saves a .rrd (--spawn opens the viewer), --png renders a
    /// picture. Runs view/python's awm_view with the project's .venv python; `awm view --help`.
    View(view::ViewArgs),
    /// Capture from a live ALSA device through the daemon's real-time front end (ring, resampler,
    /// fbank, normaliser) and write every frame to a float32 .npy of shape [frames, 128].
    Capture {
        /// ALSA device name, as `awm devices` lists it (e.g. "hw:1,0", "default").
        #[arg(long)]
        device: String,
        /// Sample rate to open the device at (44100, 48000, 96000, 192000).
        #[arg(long)]
        rate: u32,
        /// Channels to open the device with.
        #[arg(long, default_value_t = 1)]
        channels: u16,
        /// The channel to take (0-based).
        #[arg(long, default_value_t = 0)]
        channel: u16,
        /// Sample format: i16, i24, i32 or f32.
        #[arg(long, default_value = "i16")]
        format: String,
        /// Device period in frames (default: the driver's).
        #[arg(long)]
        buffer_frames: Option<u32>,
        /// How long to capture.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        /// Where to write the .npy.
        #[arg(long)]
        out: PathBuf,
        /// Normalise with the statistics of this calibration file.
        #[arg(long)]
        calib: Option<PathBuf>,
    },
}

#[derive(Subcommand, Debug)]
enum EvalCommand {
    /// N trials of the water-filling scene (awm-water), deterministic per seed: per trial the
    /// outcome and the level at release, then the success count.
    Water(eval::WaterArgs),
    /// One episode of a RoboPianist song through the piano profile in virtual time: the MIDI
    /// front end and the lookahead (ground truth, the MIDI world model, or none) in the daemon,
    /// the simulator in its own process over iceoryx2; prints RoboPianist's F1, precision, recall.
    Piano(eval_piano::PianoArgs),
}

#[derive(Subcommand, Debug)]
enum CalibCommand {
    /// Audio normalisation statistics (min/max, mean/std, global and per bin) of every WAV under DIR.
    Audio {
        /// Folder of WAV files (searched recursively).
        dir: PathBuf,
        /// The calibration file to write.
        #[arg(long)]
        out: PathBuf,
        /// Channel of multichannel files (0-based).
        #[arg(long, default_value_t = 0)]
        channel: u16,
        /// Do not clamp normalised values to [-1, 1] in the daemon.
        #[arg(long)]
        no_clip: bool,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    awm_core::exit_with("awm", run(cli))
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Run(args) => chain::run(args),
        Command::Fbank {
            input,
            out,
            calib,
            channel,
        } => fbank(&input, &out, calib.as_deref(), channel),
        Command::Calib {
            what:
                CalibCommand::Audio {
                    dir,
                    out,
                    channel,
                    no_clip,
                },
        } => {
            let cfg = FbankConfig::default();
            let stats = compute_audio_stats(&dir, &cfg, channel)?;
            println!(
                "{} files, {} frames: min {:.4}, max {:.4}, mean {:.4}, std {:.4}",
                stats.files.len(),
                stats.frames,
                stats.min,
                stats.max,
                stats.mean,
                stats.std
            );
            CalibrationFile::with_audio(AudioCalibration {
                fbank: cfg,
                stats,
                clip: !no_clip,
            })
            .save(&out)?;
            println!("wrote {}", out.display());
            Ok(())
        }
        Command::Devices => devices(),
        Command::Record(args) => record_cmd::run(args),
        Command::Dataset { what } => dataset::run(what),
        Command::Replay(args) => replay::run(args),
        Command::View(args) => view::run(args),
        Command::Eval {
            what: EvalCommand::Water(args),
        } => eval::run(args),
        Command::Eval {
            what: EvalCommand::Piano(args),
        } => eval_piano::run(args),
        Command::Capture {
            device,
            rate,
            channels,
            channel,
            format,
            buffer_frames,
            seconds,
            out,
            calib,
        } => {
            let format = DeviceFormat::ALL
                .into_iter()
                .find(|f| f.as_str() == format)
                .with_context(|| format!("--format {format:?}: expected i16, i24, i32 or f32"))?;
            let mut cfg = DeviceConfig::new(device, rate, channels, format);
            cfg.channel = channel;
            cfg.buffer_frames = buffer_frames;
            capture(cfg, seconds, &out, calib.as_deref())
        }
    }
}

fn capture(
    cfg: DeviceConfig,
    seconds: f64,
    out: &std::path::Path,
    calib: Option<&std::path::Path>,
) -> Result<()> {
    let fbank_cfg = FbankConfig::default();
    let norm = calib.map(|p| load_normaliser(p, &fbank_cfg)).transpose()?;
    let rate = cfg.sample_rate;
    let name = cfg.name.clone();
    let source = DeviceSource::open(cfg)?;
    let (tx, rx) = sample_ring(rate as usize, rate);
    let (window_tx, _window_rx) = spectrogram_window(128, fbank_cfg.n_mels, 64);
    let frontend = Frontend::new(rate, fbank_cfg, norm, &name)?;
    let mut worker = FrontendWorker::new(rx, frontend, window_tx, (rate / 100) as usize);
    let (etx, erx) = std::sync::mpsc::sync_channel(64);
    let handle = Box::new(source).start(tx, EventSink::new(etx))?;
    let want = (seconds * 100.0).round().max(1.0) as usize;
    let mut frames: Vec<f32> = Vec::with_capacity(want * 128);
    let mut got = 0usize;
    let mut last_progress = std::time::Instant::now();
    while got < want {
        std::thread::sleep(std::time::Duration::from_millis(5));
        let n = worker.poll_each(|_, _, f| {
            if got < want {
                frames.extend_from_slice(f);
                got += 1;
            }
        });
        for ev in erx.try_iter() {
            eprintln!("awm: {name}: {ev:?}");
        }
        if n > 0 {
            last_progress = std::time::Instant::now();
        } else if last_progress.elapsed() > std::time::Duration::from_secs(5) {
            anyhow::bail!("{name}: no audio for 5 s after {got} frames");
        }
    }
    handle.stop();
    let stats = worker.stats();
    write_npy_f32(out, &[got, 128], &frames)?;
    println!(
        "{name}: {got} frames ({} gaps, {} samples dropped) → {}",
        stats.gaps,
        stats.dropped_samples,
        out.display()
    );
    Ok(())
}

fn fbank(
    input: &std::path::Path,
    out: &std::path::Path,
    calib: Option<&std::path::Path>,
    channel: u16,
) -> Result<()> {
    let cfg = FbankConfig::default();
    let norm = calib.map(|p| load_normaliser(p, &cfg)).transpose()?;
    let wav = read_wav(input, channel)?;
    let mut fe = Frontend::new(wav.sample_rate, cfg, norm, &input.display().to_string())?;
    let feats = fe.process_all(&wav.samples);
    let n_mels = fe.fbank_config().n_mels;
    let frames = feats.len() / n_mels;
    write_npy_f32(out, &[frames, n_mels], &feats)?;
    println!(
        "{}: {} Hz {} x{} → {} frames x {} mel bins{} → {}",
        input.display(),
        wav.sample_rate,
        wav.format,
        wav.channels,
        frames,
        n_mels,
        if calib.is_some() { " (normalised)" } else { "" },
        out.display()
    );
    if frames == 0 {
        eprintln!(
            "awm: warning: {} is shorter than one 25 ms frame; the .npy is empty",
            input.display()
        );
    }
    Ok(())
}

fn devices() -> Result<()> {
    println!("audio capture devices (ALSA):");
    let audio = awm_audio::device::list_input_devices().context("listing audio devices")?;
    if audio.is_empty() {
        println!("  (none)");
    }
    for d in &audio {
        println!("  {d}");
    }
    println!("video devices (V4L2):");
    let video = awm_camera::list_video_devices();
    if video.is_empty() {
        println!("  (none)");
    }
    for v in &video {
        let name = v.card.as_deref().unwrap_or("?");
        let driver = v.driver.as_deref().unwrap_or("?");
        let kind = if v.capture {
            "capture"
        } else {
            "not a capture node"
        };
        println!("  {}: {name} ({driver}, {kind})", v.path.display());
        for f in &v.formats {
            println!("      {} {}", f.fourcc, f.description);
        }
        if let Some(e) = &v.error {
            println!("      cannot query: {e}");
        }
    }
    Ok(())
}
