//! `awm-arm`: the arm driver (mock or Kortex backend). See `arm/README.md`.

use std::path::PathBuf;

use awm_arm::{BackendKind, Config, config, driver, signal};
use awm_ipc::IpcSettings;
use clap::Parser;

/// The awm arm driver: twist commands + heartbeat in, ArmState out, dead-man in between.
#[derive(Debug, Parser)]
#[command(name = "awm-arm")]
struct Args {
    /// TOML configuration (`[driver]`, `[mock]`, `[kortex]`); built-in defaults when absent.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Backend, `mock` or `kortex`; overrides `[driver] backend` of the config (default `mock`).
    #[arg(long)]
    backend: Option<BackendKind>,
}

fn main() -> std::process::ExitCode {
    // One line: the error and each cause it does not already name.
    awm_core::exit_with("awm-arm", run())
}

fn run() -> anyhow::Result<()> {
    let args = Args::parse();
    let mut cfg = match &args.config {
        Some(p) => Config::load(p)?,
        None => {
            let c = Config::defaults();
            c.validate(&config::builtin_path())?;
            c
        }
    };
    if let Some(b) = args.backend {
        cfg.driver.backend = b;
    }
    let terminate = signal::install_termination_handler()?;
    let settings = IpcSettings::from_env();
    let report = driver::run(&cfg, &settings, terminate, |line| {
        eprintln!("awm-arm: {line}")
    })?;
    let c = report.counters;
    println!(
        "awm-arm stats: backend={} ticks={} late_ticks={} commands={} accepted={} stale={} \
         replayed={} invalid={} no_heartbeat={} unavailable={} heartbeats={} \
         invalid_heartbeats={} trips={} backend_errors={} disconnected_ticks={} still_at_exit={}",
        cfg.driver.backend.name(),
        report.ticks,
        report.late_ticks,
        c.commands,
        c.accepted,
        c.stale,
        c.replayed,
        c.invalid,
        c.no_heartbeat,
        c.unavailable,
        c.heartbeats,
        c.invalid_heartbeats,
        c.trips,
        report.backend_errors,
        report.disconnected_ticks,
        report.still_at_exit
    );
    Ok(())
}
