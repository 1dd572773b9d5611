//! `awmd`: the awm control-loop daemon (audio + camera → 50 ms model tick → 40 Hz command
//! streamer → iceoryx2 twist commands and heartbeat). See `daemon/README.md`.

use std::path::PathBuf;

use anyhow::Context as _;
use awm_daemon::config::DaemonConfig;
use clap::Parser;

#[derive(Debug, Parser)]
#[command(name = "awmd", about = "The awm control-loop daemon")]
struct Args {
    /// Configuration file (TOML). Default: `daemon/config/awmd.toml` if it exists in the working
    /// directory, else the copy embedded at build time.
    #[arg(long)]
    config: Option<PathBuf>,
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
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
    awm_daemon::run::run(cfg).context("awmd")?;
    Ok(())
}
