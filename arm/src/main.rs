//! `awm-arm`: the arm driver (mock or Kortex backend). See `arm/README.md`.

use std::path::PathBuf;

use awm_arm::{BackendKind, Config, config, driver};
use awm_ipc::IpcSettings;
use clap::Parser;

/// The awm arm driver: twist commands + heartbeat in, ArmState out, dead-man in between.
#[derive(Debug, Parser)]
#[command(name = "awm-arm")]
struct Args {
    /// TOML configuration (`[driver]`, `[mock]`, `[kortex]`). Without it only `--backend mock`
    /// runs (the built-in mock arm): the driver never picks a backend by itself.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Backend, `mock` or `kortex`; overrides `[driver] backend` of the config. Required
    /// without --config; kortex needs a config with a `[kortex]` section.
    #[arg(long)]
    backend: Option<BackendKind>,
}

fn main() -> std::process::ExitCode {
    // One line: the error and each cause it does not already name.
    awm_core::exit_with("awm-arm", run())
}

fn run() -> anyhow::Result<()> {
    let args = Args::parse();
    let (mut cfg, file) = match &args.config {
        Some(p) => (Config::load(p)?, p.clone()),
        None if args.backend.is_none() => anyhow::bail!(
            "no --config FILE and no --backend: awm-arm does not choose a backend by itself; \
             pass --config FILE (the installed service: /etc/awm/awm-arm.toml) or --backend mock \
             for the built-in mock arm"
        ),
        None => {
            let c = Config::defaults();
            c.validate(&config::builtin_path())?;
            (c, config::builtin_path())
        }
    };
    if let Some(b) = args.backend {
        cfg.driver.backend = Some(b);
    }
    let backend = cfg.check_backend(&file)?;
    let terminate = &awm_rt::signals::install(awm_rt::signals::Reload::No)?.terminate;
    let settings = IpcSettings::from_env();
    let report = driver::run(&cfg, &settings, terminate, |line| {
        eprintln!("awm-arm: {line}")
    })?;
    let c = report.counters;
    println!(
        "awm-arm stats: backend={} ticks={} late_ticks={} commands={} accepted={} stale={} \
         replayed={} invalid={} no_heartbeat={} unavailable={} guided={} heartbeats={} \
         invalid_heartbeats={} trips={} backend_errors={} disconnected_ticks={} still_at_exit={}",
        backend.name(),
        report.ticks,
        report.late_ticks,
        c.commands,
        c.accepted,
        c.stale,
        c.replayed,
        c.invalid,
        c.no_heartbeat,
        c.unavailable,
        c.guided,
        c.heartbeats,
        c.invalid_heartbeats,
        c.trips,
        report.backend_errors,
        report.disconnected_ticks,
        report.still_at_exit
    );
    Ok(())
}
