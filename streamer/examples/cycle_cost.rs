//! Cost of one streamer cycle, with anchors measured in the same run:
//! - `streamer.cycle`: the full cycle (blend + frames + limits + box + ruckig + checks);
//! - `shim update`: our allocation-free FFI `Otg::update` alone, on the same target sequence;
//! - `official update+pass`: the official `ruckig` crate's Rust wrapper (`update()` +
//!   `pass_to_input()`, which allocate) on the same target sequence.
//!
//! `cargo run --release -p awm-streamer --example cycle_cost [cycles]`

#![allow(clippy::needless_range_loop)] // index loops over the 6 axes read best

use std::time::Instant;

use awm_core::Timestamp;
use awm_streamer::*;

const PERIOD_NS: u64 = 25_000_000;

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        let x = self.0.wrapping_mul(0x2545_F491_4F6C_DD1D);
        (x >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }
}

fn pct(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn report(name: &str, mut ns: Vec<f64>) -> (f64, f64, f64) {
    ns.sort_by(f64::total_cmp);
    let (p50, p99, max) = (
        pct(&ns, 0.5) / 1e3,
        pct(&ns, 0.99) / 1e3,
        ns[ns.len() - 1] / 1e3,
    );
    println!("{name:<24} p50 {p50:8.3} µs   p99 {p99:8.3} µs   max {max:8.3} µs");
    (p50, p99, max)
}

fn main() {
    let cycles: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(100_000);
    let mut cfg = StreamerConfig::kinova_default();
    cfg.workspace = Some(WorkspaceConfig {
        min_m: [-0.4, -0.4, 0.05],
        max_m: [0.4, 0.4, 0.7],
        mode: BoxMode::Clip,
        target_lookahead_s: 0.25,
    });
    let sync = cfg.synchronization;
    let (amax, jmax) = (cfg.limits.max_acceleration, cfg.limits.max_jerk);
    let dt = 1.0 / cfg.rate_hz;
    let mut s = Streamer::new(cfg).unwrap();
    let mut rng = Rng(1);
    let mut pos = [0.0, 0.0, 0.3];
    let mut cycle_ns = Vec::with_capacity(cycles);
    let mut targets = Vec::with_capacity(cycles);
    let mut chunk = [[0.0f32; 6]; 16];
    for k in 0..cycles as u64 {
        let now = k * PERIOD_NS;
        if k % 2 == 0 {
            // A new chunk every 50 ms, drifting smoothly with noise.
            for (j, row) in chunk.iter_mut().enumerate() {
                for (i, v) in row.iter_mut().enumerate() {
                    let base = ((k as f64 * 0.01 + j as f64 * 0.05 + i as f64).sin()) * 0.2;
                    *v = (base + rng.next() * 0.02) as f32;
                }
            }
            s.submit_chunk(&chunk, Timestamp(now.saturating_sub(45_000_000)))
                .unwrap();
        }
        let ang = (k as f64 * 0.003).sin();
        let fb = ArmFeedback {
            tool_position_m: pos,
            tool_orientation_xyzw: [0.0, 0.0, (ang / 2.0).sin(), (ang / 2.0).cos()],
        };
        let t0 = Instant::now();
        let o = std::hint::black_box(s.cycle(Timestamp(now), std::hint::black_box(&fb)));
        cycle_ns.push(t0.elapsed().as_nanos() as f64);
        targets.push(s.last_cycle().target);
        // The tool wanders inside the box (the box engages near its walls only).
        for i in 0..3 {
            pos[i] = (pos[i] + o.linear[i] as f64 * dt) * 0.98 + [0.0, 0.0, 0.3][i] * 0.02;
        }
    }
    println!(
        "{cycles} cycles at {:.0} Hz, sync {sync:?}; {:?}",
        1.0 / dt,
        s.stats()
    );

    // Our shim alone on the same targets.
    let mut otg = Otg::new(dt, &amax, &jmax, sync).unwrap();
    let (mut v, mut a) = ([0.0; 6], [0.0; 6]);
    let mut shim_ns = Vec::with_capacity(cycles);
    for tg in &targets {
        let t0 = Instant::now();
        (v, a) = std::hint::black_box(otg.update(&v, &a, std::hint::black_box(tg))).unwrap();
        shim_ns.push(t0.elapsed().as_nanos() as f64);
    }

    // The official wrapper on the same targets.
    let mut off = ruckig::Ruckig::new_direct(6, dt);
    let mut inp = ruckig::InputParameter::new(6);
    let mut out = ruckig::OutputParameter::new_direct(6);
    inp.control_interface = ruckig::ControlInterface::Velocity;
    inp.synchronization = match sync {
        Synchronization::Time => ruckig::Synchronization::Time,
        Synchronization::TimeIfNecessary => ruckig::Synchronization::TimeIfNecessary,
        Synchronization::Phase => ruckig::Synchronization::Phase,
        Synchronization::None => ruckig::Synchronization::None,
    };
    inp.max_acceleration = amax.to_vec();
    inp.max_jerk = jmax.to_vec();
    inp.max_velocity = vec![1e9; 6];
    let mut off_ns = Vec::with_capacity(cycles);
    let mut worst = 0.0f64;
    let (mut v2, mut a2) = ([0.0; 6], [0.0; 6]);
    let mut otg2 = Otg::new(dt, &amax, &jmax, sync).unwrap();
    for tg in &targets {
        let t0 = Instant::now();
        inp.target_velocity.copy_from_slice(tg);
        std::hint::black_box(off.update(&mut inp, &mut out));
        out.pass_to_input(&mut inp);
        off_ns.push(t0.elapsed().as_nanos() as f64);
        (v2, a2) = otg2.update(&v2, &a2, tg).unwrap();
        for i in 0..6 {
            worst = worst.max((v2[i] - out.new_velocity[i]).abs());
        }
    }

    let c = report("streamer.cycle", cycle_ns);
    let sh = report("shim update (ours)", shim_ns);
    let of = report("official update+pass", off_ns);
    println!(
        "ratios p50: official/shim {:.2}x, cycle/shim {:.2}x, official/cycle {:.2}x; \
         p99: official/shim {:.2}x, cycle/shim {:.2}x",
        of.0 / sh.0,
        c.0 / sh.0,
        of.0 / c.0,
        of.1 / sh.1,
        c.1 / sh.1
    );
    println!("shim vs official max |Δv| over the run: {worst:.3e}");
}
