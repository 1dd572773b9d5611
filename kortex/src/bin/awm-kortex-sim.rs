//! `awm-kortex-sim`: a protocol-level Kinova Gen3 on a TCP and a UDP socket.
//!
//! Prints `tcp=<addr> udp=<addr>` as its first stdout line once both sockets are bound (so a
//! test can start it with `--tcp-port 0 --udp-port 0` and read the ephemeral ports), then serves
//! until killed.

use std::io::Write;
use std::net::{IpAddr, SocketAddr};
use std::path::PathBuf;

use anyhow::Context;
use awm_kortex::{HandScript, OverLimit, SimConfig, Simulator};
use clap::Parser;

/// A simulated Kinova Gen3 speaking the Kortex protocol.
#[derive(Debug, Parser)]
#[command(name = "awm-kortex-sim", version)]
struct Args {
    /// TCP port (every service); 0 picks a free port.
    #[arg(long, default_value_t = 10000)]
    tcp_port: u16,
    /// UDP port (Session and BaseCyclic); 0 picks a free port.
    #[arg(long, default_value_t = 10001)]
    udp_port: u16,
    /// Address to bind; loopback by default.
    #[arg(long, default_value = "127.0.0.1")]
    bind: IpAddr,
    /// Accepted user name.
    #[arg(long, default_value = "admin")]
    username: String,
    /// Accepted password.
    #[arg(long, default_value = "admin")]
    password: String,
    /// Refuse over-limit twists (ERROR_DEVICE / VALUE_IS_ABOVE_MAXIMUM) instead of saturating.
    #[arg(long)]
    reject_over_limit: bool,
    /// Append every set-point change (twist, Stop, e-stop, timeouts, sessions) to this file, one
    /// line each, stamped with CLOCK_MONOTONIC ns (for hardware-in-the-loop tests).
    #[arg(long)]
    motion_log: Option<PathBuf>,
    /// Close a TCP connection that holds no session for this long, ms (0: never; while every
    /// slot is taken a newcomer evicts the longest session-less connection anyway).
    #[arg(long, default_value_t = 5000)]
    sessionless_timeout_ms: u64,
    /// The scripted hand of CARTESIAN admittance: rows `t_s, vx, vy, vz, wx, wy, wz` (seconds
    /// since entering admittance; base-frame twist in m/s and rad/s; each row holds until the
    /// next, the last for ever). Without it the arm stays still in admittance. See
    /// kortex/README.md, "Admittance".
    #[arg(long, value_name = "FILE")]
    hand: Option<PathBuf>,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let hand = args.hand.as_deref().map(HandScript::load).transpose()?;
    let config = SimConfig {
        tcp_addr: SocketAddr::new(args.bind, args.tcp_port),
        udp_addr: SocketAddr::new(args.bind, args.udp_port),
        username: args.username,
        password: args.password,
        over_limit: if args.reject_over_limit {
            OverLimit::Reject
        } else {
            OverLimit::Saturate
        },
        motion_log: args.motion_log,
        sessionless_timeout: std::time::Duration::from_millis(args.sessionless_timeout_ms),
        hand,
        ..SimConfig::default()
    };
    let sim = Simulator::start(config).context("starting the simulator")?;
    let mut out = std::io::stdout().lock();
    writeln!(out, "tcp={} udp={}", sim.tcp_addr(), sim.udp_addr()).context("writing stdout")?;
    out.flush().context("flushing stdout")?;
    drop(out);
    loop {
        std::thread::park();
    }
}
