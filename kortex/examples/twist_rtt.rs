//! SendTwistCommand round trip over loopback against the in-process simulator.
//!
//! * Default: `--calls N` (5000) timed calls, p50/p99/max in µs, and in the same run an anchor:
//!   a raw TCP echo of the same message size on loopback, with the ratio.
//! * `--minutes M --rate 40`: streams twists at the given rate for M minutes (the shape of the
//!   awm-arm backend: twist over TCP + feedback over UDP each cycle, keep-alive hook called
//!   every iteration) and counts missed (failed) and late (not answered within their cycle)
//!   commands.
//!
//! `cargo run --release -p awm-kortex --example twist_rtt -- [--calls 5000] [--minutes 2 --rate 40]`

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::time::{Duration, Instant};

use anyhow::Context;
use awm_core::Twist;
use awm_kortex::codes::rpc;
use awm_kortex::frame::{self, Frame};
use awm_kortex::messages as wire;
use awm_kortex::{
    Client, ClientConfig, CyclicClient, ReferenceFrame, SimConfig, Simulator, twist_to_wire,
};
use clap::Parser;
use prost::Message;

#[derive(Debug, Parser)]
struct Args {
    /// Timed calls in RTT mode.
    #[arg(long, default_value_t = 5000)]
    calls: usize,
    /// Stream for this many minutes instead of the RTT benchmark.
    #[arg(long)]
    minutes: Option<f64>,
    /// Streaming rate, Hz.
    #[arg(long, default_value_t = 40.0)]
    rate: f64,
}

fn percentiles(mut v: Vec<Duration>) -> (f64, f64, f64) {
    v.sort_unstable();
    let us = |d: Duration| d.as_secs_f64() * 1e6;
    let at = |q: f64| us(v[((v.len() - 1) as f64 * q).round() as usize]);
    (at(0.5), at(0.99), us(*v.last().unwrap_or(&Duration::ZERO)))
}

fn start() -> anyhow::Result<(Simulator, ClientConfig)> {
    let lo = std::net::Ipv4Addr::LOCALHOST.into();
    let sim = Simulator::start(SimConfig {
        tcp_addr: SocketAddr::new(lo, 0),
        udp_addr: SocketAddr::new(lo, 0),
        ..SimConfig::default()
    })
    .context("starting the simulator")?;
    let cfg = ClientConfig::for_ports(lo, sim.tcp_addr().port(), sim.udp_addr().port());
    Ok((sim, cfg))
}

fn twist_at(t: f64) -> Twist {
    let s = (t * std::f64::consts::TAU / 4.0).sin();
    Twist {
        linear: [0.05 * s, 0.0, 0.02 * s],
        angular: [0.0, 0.0, 0.2 * s],
    }
}

/// Raw TCP echo of `req_len` bytes answered with `resp_len` bytes: the loopback floor.
fn echo_anchor(req: &[u8], resp_len: usize, calls: usize) -> anyhow::Result<Vec<Duration>> {
    let listener = TcpListener::bind("127.0.0.1:0").context("binding the echo server")?;
    let addr = listener.local_addr()?;
    let n = req.len();
    let server = std::thread::spawn(move || -> std::io::Result<()> {
        let (mut s, _) = listener.accept()?;
        s.set_nodelay(true)?;
        let mut buf = vec![0u8; n];
        let out = vec![0u8; resp_len];
        while s.read_exact(&mut buf).is_ok() {
            s.write_all(&out)?;
        }
        Ok(())
    });
    let mut c = TcpStream::connect(addr)?;
    c.set_nodelay(true)?;
    let mut back = vec![0u8; resp_len];
    let mut times = Vec::with_capacity(calls);
    for i in 0..calls + 200 {
        let t0 = Instant::now();
        c.write_all(req)?;
        c.read_exact(&mut back)?;
        if i >= 200 {
            times.push(t0.elapsed());
        }
    }
    drop(c);
    let _ = server.join();
    Ok(times)
}

fn rtt(calls: usize) -> anyhow::Result<()> {
    let (sim, cfg) = start()?;
    let mut c = Client::connect(cfg).context("connecting")?;
    let mut times = Vec::with_capacity(calls);
    for i in 0..calls + 200 {
        let t = twist_at(i as f64 * 0.025);
        let t0 = Instant::now();
        c.send_twist(ReferenceFrame::Base, &t)?;
        if i >= 200 {
            times.push(t0.elapsed());
        }
    }
    c.halt()?;
    // Same sizes as a SendTwistCommand exchange: request with a full twist, Empty response.
    let cmd = wire::TwistCommand {
        reference_frame: ReferenceFrame::Base.to_wire() as i32,
        twist: Some(twist_to_wire(&twist_at(1.0))),
        duration: 0,
    };
    let req = frame::encode_tcp(&Frame::request(
        1,
        1,
        rpc::SEND_TWIST_COMMAND,
        cmd.encode_to_vec(),
    ))?;
    let resp = frame::encode_tcp(&Frame::new(
        frame::HeaderFields::new(
            awm_kortex::codes::frame_type::RESPONSE,
            1,
            1,
            rpc::SEND_TWIST_COMMAND,
        ),
        Vec::new(),
    ))?;
    let anchor = echo_anchor(&req, resp.len(), calls)?;
    let (p50, p99, max) = percentiles(times);
    let (a50, a99, amax) = percentiles(anchor);
    println!(
        "SendTwistCommand RTT over loopback, {calls} calls ({} B request, {} B response)",
        req.len(),
        resp.len()
    );
    println!("  kortex client <-> sim : p50 {p50:8.1} us  p99 {p99:8.1} us  max {max:8.1} us");
    println!("  raw TCP echo (anchor) : p50 {a50:8.1} us  p99 {a99:8.1} us  max {amax:8.1} us");
    println!(
        "  ratio                 : p50 {:8.2} x   p99 {:8.2} x",
        p50 / a50,
        p99 / a99
    );
    drop(sim);
    Ok(())
}

fn stream(minutes: f64, rate: f64) -> anyhow::Result<()> {
    anyhow::ensure!(rate > 0.0 && rate <= 1000.0, "rate {rate} Hz out of range");
    let (sim, cfg) = start()?;
    let mut c = Client::connect(cfg.clone()).context("connecting over TCP")?;
    let mut u = CyclicClient::connect(cfg).context("connecting over UDP")?;
    let period = Duration::from_secs_f64(1.0 / rate);
    let total = Duration::from_secs_f64(minutes * 60.0);
    let ticks = (total.as_secs_f64() * rate).round() as u64;
    let (mut missed, mut late, mut fb_missed, mut keep_alives) = (0u64, 0u64, 0u64, 0u64);
    let mut times = Vec::with_capacity(ticks as usize);
    let mut max_start_lag = Duration::ZERO;
    let t_start = Instant::now();
    for k in 0..ticks {
        let slot = t_start + period * k as u32;
        let now = Instant::now();
        if now < slot {
            std::thread::sleep(slot - now);
        }
        let begun = Instant::now();
        max_start_lag = max_start_lag.max(begun - slot);
        let t = twist_at(k as f64 / rate);
        match c.send_twist(ReferenceFrame::Base, &t) {
            Ok(()) => {
                let done = Instant::now();
                times.push(done - begun);
                if done > slot + period {
                    late += 1;
                }
            }
            Err(e) => {
                missed += 1;
                eprintln!("tick {k}: {e}");
            }
        }
        if u.refresh_feedback().is_err() {
            fb_missed += 1;
        }
        if c.keep_alive_if_due(Instant::now())? {
            keep_alives += 1;
        }
    }
    c.halt()?;
    let wall = t_start.elapsed();
    let snap = sim.snapshot();
    let (p50, p99, max) = percentiles(times);
    println!(
        "streamed {ticks} twists at {rate} Hz for {:.1} s (TCP twist + UDP feedback per cycle)",
        wall.as_secs_f64()
    );
    println!("  missed (failed) commands : {missed}");
    println!("  late (> one cycle)       : {late}");
    println!("  feedback misses (UDP)    : {fb_missed}");
    println!("  keep-alives needed       : {keep_alives}");
    println!("  sim connection timeouts  : {}", snap.connection_timeouts);
    println!(
        "  max cycle start lag      : {:.1} us",
        max_start_lag.as_secs_f64() * 1e6
    );
    println!("  twist RTT                : p50 {p50:.1} us  p99 {p99:.1} us  max {max:.1} us");
    anyhow::ensure!(
        missed == 0 && late == 0,
        "{missed} missed, {late} late commands"
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    match args.minutes {
        Some(m) => stream(m, args.rate),
        None => rtt(args.calls.max(1)),
    }
}
