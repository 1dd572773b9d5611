//! `awm-arm-fake-daemon`: stands in for `awmd` in the driver's tests. Publishes a heartbeat and
//! a constant twist at `--rate-hz` (40) until killed. `--stale-ms N` back-dates every command by
//! N ms (heartbeat stays fresh); `--nan` sends NaN in `linear[0]`.

use std::time::Duration;

use anyhow::Context as _;
use awm_core::MonotonicClock;
use awm_ipc::{AwmNode, DaemonState, Frame, Heartbeat, IpcSettings, TwistCommand, services};
use clap::Parser;

#[derive(Debug, Parser)]
#[command(name = "awm-arm-fake-daemon")]
struct Args {
    /// Publish rate, Hz.
    #[arg(long, default_value_t = 40.0)]
    rate_hz: f64,
    /// Linear velocity x,y,z, m/s.
    #[arg(long, value_delimiter = ',', num_args = 3, default_values_t = [0.02, 0.0, 0.0])]
    linear: Vec<f64>,
    /// Angular velocity x,y,z, rad/s.
    #[arg(long, value_delimiter = ',', num_args = 3, default_values_t = [0.0, 0.0, 0.05])]
    angular: Vec<f64>,
    /// Back-date each command by this many ms.
    #[arg(long, default_value_t = 0)]
    stale_ms: u64,
    /// Send NaN in `linear[0]`.
    #[arg(long)]
    nan: bool,
    /// First sequence number.
    #[arg(long, default_value_t = 0)]
    seq_start: u64,
    /// iceoryx2 node name.
    #[arg(long, default_value = "fake-awmd")]
    node_name: String,
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let node = AwmNode::open(&IpcSettings::from_env(), &a.node_name).context("opening the node")?;
    let hb_pub = services::publisher(&services::heartbeat(&node)?)?;
    let tw_pub = services::publisher(&services::twist_cmd(&node)?)?;
    let period = (1e9 / a.rate_hz) as u64;
    let mut linear = [a.linear[0], a.linear[1], a.linear[2]];
    if a.nan {
        linear[0] = f64::NAN;
    }
    let angular = [a.angular[0], a.angular[1], a.angular[2]];
    let mut seq = a.seq_start;
    let mut next = MonotonicClock::now();
    eprintln!(
        "fake-daemon: pid {} publishing at {} Hz",
        std::process::id(),
        a.rate_hz
    );
    loop {
        let now = MonotonicClock::now();
        services::send(&hb_pub, Heartbeat::new(now, seq, DaemonState::Running, seq))?;
        let ts = awm_core::Timestamp(now.nanos().saturating_sub(a.stale_ms * 1_000_000));
        services::send(
            &tw_pub,
            TwistCommand::new(ts, seq, Frame::Base, linear, angular),
        )?;
        seq += 1;
        next = next.add_nanos(period);
        let after = MonotonicClock::now();
        if next > after {
            std::thread::sleep(Duration::from_nanos(next.since(after)));
        } else {
            next = after;
        }
    }
}
