//! `awm-arm`: the arm driver (mock backend). See `arm/README.md`.

use std::path::PathBuf;

use anyhow::Context as _;
use awm_arm::{Config, config, driver, signal};
use awm_ipc::IpcSettings;
use clap::Parser;

/// The awm arm driver: twist commands + heartbeat in, ArmState out, dead-man in between.
#[derive(Debug, Parser)]
#[command(name = "awm-arm")]
struct Args {
    /// TOML configuration (`[driver]`, `[mock]`); built-in defaults when absent.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Backend (only `mock` exists yet).
    #[arg(long, default_value = "mock")]
    backend: String,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    if args.backend != "mock" {
        anyhow::bail!("--backend {}: only `mock` is implemented", args.backend);
    }
    let cfg = match &args.config {
        Some(p) => Config::load(p)?,
        None => {
            let c = Config::defaults();
            c.validate(&config::builtin_path())?;
            c
        }
    };
    let terminate = signal::install_termination_handler()?;
    let settings = IpcSettings::from_env();
    let report = driver::run(&cfg, &settings, terminate, |line| {
        eprintln!("awm-arm: {line}")
    })
    .context("awm-arm driver loop")?;
    let c = report.counters;
    println!(
        "awm-arm stats: ticks={} late_ticks={} commands={} accepted={} stale={} replayed={} \
         invalid={} no_heartbeat={} heartbeats={} invalid_heartbeats={} trips={} still_at_exit={}",
        report.ticks,
        report.late_ticks,
        c.commands,
        c.accepted,
        c.stale,
        c.replayed,
        c.invalid,
        c.no_heartbeat,
        c.heartbeats,
        c.invalid_heartbeats,
        c.trips,
        report.still_at_exit
    );
    Ok(())
}
