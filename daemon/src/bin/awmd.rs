//! `awmd`: the awm control-loop daemon (audio + camera → 50 ms model tick → 40 Hz command
//! streamer → iceoryx2 twist commands, heartbeat and telemetry). See `daemon/README.md`.
//!
//! `awmd --virtual-time --ticks N [--record FILE]` runs the same loop on a virtual clock against
//! the configured WAV microphone, synthetic camera and a kinematic arm, as fast as the models
//! run, and exits (no IPC, no signals, no systemd).

use std::io::IsTerminal as _;
use std::path::PathBuf;

use anyhow::Context as _;
use awm_core::Timestamp;
use awm_daemon::config::DaemonConfig;
use awm_daemon::sim::{DefaultWorld, RecordFormat, VirtualOptions, record_to_file, run_virtual};
use awm_daemon::tick::TickOutcome;
use clap::Parser;
use tracing_subscriber::EnvFilter;
use tracing_subscriber::prelude::*;

#[derive(Debug, Parser)]
#[command(name = "awmd", about = "The awm control-loop daemon")]
struct Args {
    /// Configuration file (TOML). Default: `daemon/config/awmd.toml` if it exists in the working
    /// directory, else the copy embedded at build time.
    #[arg(long)]
    config: Option<PathBuf>,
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

fn main() -> std::process::ExitCode {
    // One line: the error and each cause it does not already name.
    awm_core::exit_with("awmd", run())
}

fn run() -> anyhow::Result<()> {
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
    let args = Args::parse();
    let cfg = match &args.config {
        Some(p) => DaemonConfig::load(p)?,
        None => {
            let local = PathBuf::from("daemon/config/awmd.toml");
            if local.exists() {
                DaemonConfig::load(&local)?
            } else {
                DaemonConfig::embedded_default()?
            }
        }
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
