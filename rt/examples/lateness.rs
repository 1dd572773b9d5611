//! Loop lateness of the real period waker, side by side with a naive anchor.
//!
//! ```text
//! cargo run --release -p awm-rt --example lateness -- \
//!     --periods 1000 --period-ms 50 --fifo 80 --dma-latency --spin-us 200
//! ```
//!
//! Applies the requested RT settings to the measuring thread (and prints what was applied, or why
//! not), then runs, on that same thread and with the same settings:
//!
//! 1. `awm_rt::period::Periodic` on `MonotonicClock` (absolute deadlines, optional spin):
//!    lateness = wake − deadline, plus the missed-period count;
//! 2. the anchor, a naive `loop { work; thread::sleep(period) }`: its lateness against the same
//!    ideal schedule `start + k·period` (which grows without bound: every overshoot and every bit
//!    of work adds up), and its per-sleep overshoot (wake − (previous wake + work + period)).

use std::time::Duration;

use anyhow::Result;
use awm_core::MonotonicClock;
use awm_rt::period::{LatencyHistogram, Periodic};
use awm_rt::sched::{RtConfig, apply_rt};
use clap::Parser;

#[derive(Parser, Debug)]
#[command(about = "Period-waker lateness vs a naive thread::sleep loop")]
struct Args {
    /// Periods to measure (each loop).
    #[arg(long, default_value_t = 1000)]
    periods: u64,
    /// The period in ms.
    #[arg(long, default_value_t = 50)]
    period_ms: u64,
    /// Run under SCHED_FIFO at this priority.
    #[arg(long)]
    fifo: Option<u8>,
    /// Hold /dev/cpu_dma_latency at this many µs (bare flag: 0).
    #[arg(long, num_args = 0..=1, default_missing_value = "0")]
    dma_latency: Option<u32>,
    /// Sleep to deadline − this many µs, then spin (ours only).
    #[arg(long, default_value_t = 0)]
    spin_us: u32,
    /// Pin to this CPU.
    #[arg(long)]
    cpu: Option<usize>,
    /// mlockall before measuring.
    #[arg(long)]
    mlockall: bool,
    /// Busy work per tick in µs (both loops), to show the anchor's drift.
    #[arg(long, default_value_t = 0)]
    work_us: u64,
    /// Skip the anchor loop.
    #[arg(long)]
    no_anchor: bool,
}

fn busy(us: u64) {
    if us == 0 {
        return;
    }
    let end = MonotonicClock::now().add_nanos(us * 1000);
    while MonotonicClock::now() < end {
        std::hint::spin_loop();
    }
}

fn main() -> Result<()> {
    let a = Args::parse();
    let cfg = RtConfig {
        sched_fifo_priority: a.fifo,
        mlockall: a.mlockall,
        cpu_affinity: a.cpu.map(|c| vec![c]),
        cpu_dma_latency_us: a.dma_latency,
        spin_before_deadline_us: a.spin_us,
    };
    let report = apply_rt(&cfg);
    println!("RT settings:\n{report}\n");
    let period = Duration::from_millis(a.period_ms);
    println!(
        "{} periods of {} ms, work {} µs per tick; lateness in µs\n",
        a.periods, a.period_ms, a.work_us
    );

    // 1. Ours.
    let mut p = Periodic::new(
        MonotonicClock,
        period,
        Duration::from_micros(u64::from(a.spin_us)),
    )?;
    p.wait(); // first wake aligns us to the schedule; not counted
    p.reset_lateness();
    for _ in 0..a.periods {
        p.wait();
        busy(a.work_us);
    }
    println!(
        "period waker (absolute, spin {} µs): {}  missed periods: {}",
        a.spin_us,
        p.lateness().summary(),
        p.missed_total()
    );

    // 2. The anchor.
    if !a.no_anchor {
        let mut vs_schedule = LatencyHistogram::new();
        let mut overshoot = LatencyHistogram::new();
        let period_ns = period.as_nanos() as u64;
        std::thread::sleep(period); // same warm-up
        let start = MonotonicClock::now();
        let mut prev = start;
        for k in 1..=a.periods {
            busy(a.work_us);
            let before = MonotonicClock::now();
            std::thread::sleep(period);
            let woke = MonotonicClock::now();
            vs_schedule.record(woke.since(start.add_nanos(k * period_ns)));
            overshoot.record(woke.since(before.add_nanos(period_ns)));
            prev = woke;
        }
        let drift_ms = prev.since(start.add_nanos(a.periods * period_ns)) as f64 / 1e6;
        println!(
            "anchor thread::sleep vs schedule:      {}  drift after {} periods: {drift_ms:.2} ms",
            vs_schedule.summary(),
            a.periods
        );
        println!(
            "anchor thread::sleep per-sleep overshoot: {}",
            overshoot.summary()
        );
    }
    drop(report); // releases the DMA-latency request
    Ok(())
}
