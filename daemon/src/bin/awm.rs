//! `awm`: the user-facing tool of the awm controller.
//!
//! * `awm fbank IN.wav --out OUT.npy [--calib FILE]`: log-Mel features exactly as the daemon computes
//!   them (same resampler, filterbank and normaliser code), for training.
//! * `awm calib audio DIR --out FILE`: normalisation statistics of a folder of WAVs.
//! * `awm devices`: capture devices (audio and video) and their configurations.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use awm_audio::FbankConfig;
use awm_audio::frontend::Frontend;
use awm_audio::npy::write_npy_f32;
use awm_audio::wav::read_wav;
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
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("awm: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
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
    }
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
