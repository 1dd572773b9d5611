//! The fixed-period waker of the control loop.
//!
//! [`Periodic`] wakes on **absolute** deadlines `start + k·period` (on the real clock with
//! `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)`), so lateness never accumulates into drift.
//! Optionally it sleeps only to `deadline − spin` and spins on the clock for the rest, trading a
//! little CPU for sub-µs wake-ups.
//!
//! **Missed periods.** When a tick's work overran past the next deadline, the waker does not run
//! the missed ticks back to back ("catch up" with a burst): it skips forward to the first deadline
//! that is not yet in the past and counts how many deadlines were skipped ([`Wake::missed`],
//! [`Periodic::missed_total`]). A deadline equal to "now" is not missed; it is served at once.
//!
//! **Lateness** (wake time − deadline) of every wake goes into a [`LatencyHistogram`]: fixed
//! log-linear buckets allocated once, so recording a wake allocates nothing and p50 / p99 / p99.9 /
//! max can be read at any time.
//!
//! The waker is generic over [`WaitClock`]: [`MonotonicClock`] for production,
//! [`VirtualClock`] (waiting advances time instantly, deterministically) for evaluation and replay.

use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use awm_core::{Clock, MonotonicClock, Timestamp};

/// A clock the waker can wait on.
pub trait WaitClock {
    /// The current time.
    fn now(&self) -> Timestamp;
    /// Blocks until `now() >= deadline` (returns at once if it already is).
    fn wait_until(&self, deadline: Timestamp);
    /// Busy-waits until `now() >= deadline`. The default spins on [`WaitClock::now`]; clocks that do
    /// not move on their own (virtual ones) override it.
    fn spin_until(&self, deadline: Timestamp) {
        while self.now() < deadline {
            std::hint::spin_loop();
        }
    }
}

impl WaitClock for MonotonicClock {
    fn now(&self) -> Timestamp {
        MonotonicClock::now()
    }

    fn wait_until(&self, deadline: Timestamp) {
        let ts = libc::timespec {
            tv_sec: (deadline.0 / 1_000_000_000) as libc::time_t,
            tv_nsec: (deadline.0 % 1_000_000_000) as libc::c_long,
        };
        loop {
            // SAFETY: `ts` is a valid timespec; the remainder pointer may be null with TIMER_ABSTIME.
            let rc = unsafe {
                libc::clock_nanosleep(
                    libc::CLOCK_MONOTONIC,
                    libc::TIMER_ABSTIME,
                    &ts,
                    std::ptr::null_mut(),
                )
            };
            // clock_nanosleep returns the error number (not -1/errno). EINTR: a signal arrived;
            // the deadline is absolute, so sleeping again on the same timespec is exact.
            if rc != libc::EINTR {
                break;
            }
        }
        // Causality guard: never hand back control before the deadline, whatever the kernel did.
        self.spin_until(deadline);
    }
}

impl<C: WaitClock + ?Sized> WaitClock for &C {
    fn now(&self) -> Timestamp {
        (**self).now()
    }
    fn wait_until(&self, deadline: Timestamp) {
        (**self).wait_until(deadline)
    }
    fn spin_until(&self, deadline: Timestamp) {
        (**self).spin_until(deadline)
    }
}

impl<C: WaitClock + ?Sized> WaitClock for std::sync::Arc<C> {
    fn now(&self) -> Timestamp {
        (**self).now()
    }
    fn wait_until(&self, deadline: Timestamp) {
        (**self).wait_until(deadline)
    }
    fn spin_until(&self, deadline: Timestamp) {
        (**self).spin_until(deadline)
    }
}

/// A virtual clock: time moves only by [`VirtualClock::advance`] / [`VirtualClock::set`] (the
/// simulated work of a tick) and by waiting, which jumps straight to the deadline. Deterministic;
/// evaluation and replay run the same loop code on it.
#[derive(Debug, Default)]
pub struct VirtualClock {
    now: AtomicU64,
}

impl VirtualClock {
    /// A clock reading `start`.
    pub fn new(start: Timestamp) -> Self {
        Self {
            now: AtomicU64::new(start.0),
        }
    }

    /// Moves time forward by `ns` (simulated work).
    pub fn advance(&self, ns: u64) {
        self.now.fetch_add(ns, Ordering::AcqRel);
    }

    /// Sets the time (it may go backwards here; the waker never makes it do so).
    pub fn set(&self, t: Timestamp) {
        self.now.store(t.0, Ordering::Release);
    }
}

impl Clock for VirtualClock {
    fn now(&self) -> Timestamp {
        Timestamp(self.now.load(Ordering::Acquire))
    }
}

impl WaitClock for VirtualClock {
    fn now(&self) -> Timestamp {
        Timestamp(self.now.load(Ordering::Acquire))
    }
    fn wait_until(&self, deadline: Timestamp) {
        self.now.fetch_max(deadline.0, Ordering::AcqRel);
    }
    fn spin_until(&self, deadline: Timestamp) {
        self.wait_until(deadline);
    }
}

/// Invalid waker parameters.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum PeriodError {
    /// The period is zero.
    #[error("period waker: the period must be > 0")]
    ZeroPeriod,
    /// The spin margin is not shorter than the period.
    #[error(
        "period waker: spin margin {spin_ns} ns must be shorter than the period {period_ns} ns"
    )]
    SpinTooLong {
        /// The spin margin.
        spin_ns: u64,
        /// The period.
        period_ns: u64,
    },
}

/// One wake-up of the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wake {
    /// Index of the deadline served (`deadline = start + index·period`); skipped deadlines keep
    /// their numbers, so `index` jumps by `missed + 1`.
    pub index: u64,
    /// The deadline.
    pub deadline: Timestamp,
    /// When the waker returned (`>= deadline`).
    pub woke: Timestamp,
    /// `woke − deadline` in ns.
    pub lateness_ns: u64,
    /// Deadlines skipped just before this one because the previous tick overran.
    pub missed: u64,
}

/// The fixed-period waker. See the [module docs](self).
#[derive(Debug)]
pub struct Periodic<C: WaitClock> {
    clock: C,
    start: Timestamp,
    /// The index whose deadline is `start` (0, until [`Periodic::tick_now`] re-anchors the grid).
    base_index: u64,
    period_ns: u64,
    spin_ns: u64,
    next_index: u64,
    missed_total: u64,
    wakes: u64,
    early: u64,
    lateness: LatencyHistogram,
}

impl<C: WaitClock> Periodic<C> {
    /// A waker whose first deadline is one period from now.
    pub fn new(clock: C, period: Duration, spin: Duration) -> Result<Self, PeriodError> {
        let start = clock.now();
        Self::starting_at(clock, start, period, spin)
    }

    /// A waker with deadlines `start + k·period`, `k >= 1`.
    pub fn starting_at(
        clock: C,
        start: Timestamp,
        period: Duration,
        spin: Duration,
    ) -> Result<Self, PeriodError> {
        let period_ns = u64::try_from(period.as_nanos()).unwrap_or(u64::MAX);
        let spin_ns = u64::try_from(spin.as_nanos()).unwrap_or(u64::MAX);
        if period_ns == 0 {
            return Err(PeriodError::ZeroPeriod);
        }
        if spin_ns >= period_ns {
            return Err(PeriodError::SpinTooLong { spin_ns, period_ns });
        }
        Ok(Self {
            clock,
            start,
            base_index: 0,
            period_ns,
            spin_ns,
            next_index: 1,
            missed_total: 0,
            wakes: 0,
            early: 0,
            lateness: LatencyHistogram::new(),
        })
    }

    fn deadline_of(&self, index: u64) -> Timestamp {
        let k = index.saturating_sub(self.base_index);
        self.start.add_nanos(k.saturating_mul(self.period_ns))
    }

    /// Serves the next index now, ahead of its deadline (an event-triggered tick: the loop saw
    /// new input), and re-anchors the grid on it: the following deadline is one period after
    /// now, so the period stays the longest gap between ticks. The wake's `deadline` and `woke`
    /// are now, its lateness 0 (not recorded in the histogram), nothing missed. If the next
    /// deadline has already passed, this is [`Periodic::wait`] (which counts what was missed).
    /// Allocates nothing; one clock read.
    pub fn tick_now(&mut self) -> Wake {
        let now = self.clock.now();
        if now >= self.deadline_of(self.next_index) {
            return self.wait();
        }
        let index = self.next_index;
        self.start = now;
        self.base_index = index;
        self.next_index += 1;
        self.wakes += 1;
        self.early += 1;
        Wake {
            index,
            deadline: now,
            woke: now,
            lateness_ns: 0,
            missed: 0,
        }
    }

    /// Sleeps until the next deadline that is not already past (skipping and counting any that
    /// are), records the lateness and returns the wake. Allocates nothing.
    pub fn wait(&mut self) -> Wake {
        let now = self.clock.now();
        let mut deadline = self.deadline_of(self.next_index);
        let mut missed = 0;
        if now > deadline {
            // The previous tick overran: skip to the first deadline >= now.
            missed = (now.0 - deadline.0).div_ceil(self.period_ns);
            self.next_index += missed;
            deadline = self.deadline_of(self.next_index);
            self.missed_total += missed;
        }
        if self.spin_ns > 0 {
            let early = Timestamp(deadline.0.saturating_sub(self.spin_ns));
            self.clock.wait_until(early);
            self.clock.spin_until(deadline);
        } else {
            self.clock.wait_until(deadline);
        }
        let woke = self.clock.now();
        let lateness_ns = woke.since(deadline);
        self.lateness.record(lateness_ns);
        self.wakes += 1;
        let index = self.next_index;
        self.next_index += 1;
        Wake {
            index,
            deadline,
            woke,
            lateness_ns,
            missed,
        }
    }

    /// The deadline the next [`Periodic::wait`] aims for (before any skipping).
    pub fn next_deadline(&self) -> Timestamp {
        self.deadline_of(self.next_index)
    }

    /// The period in ns.
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// The spin margin in ns.
    pub fn spin_ns(&self) -> u64 {
        self.spin_ns
    }

    /// Deadlines skipped so far.
    pub fn missed_total(&self) -> u64 {
        self.missed_total
    }

    /// Wakes so far.
    pub fn wakes(&self) -> u64 {
        self.wakes
    }

    /// Wakes served ahead of their deadline by [`Periodic::tick_now`] (a part of [`Periodic::wakes`]).
    pub fn early_wakes(&self) -> u64 {
        self.early
    }

    /// The lateness histogram of every wake so far.
    pub fn lateness(&self) -> &LatencyHistogram {
        &self.lateness
    }

    /// Clears the lateness histogram (e.g. after warm-up); the missed count stays.
    pub fn reset_lateness(&mut self) {
        self.lateness.reset();
    }

    /// The clock.
    pub fn clock(&self) -> &C {
        &self.clock
    }
}

/// Values below `2^SUB_BITS` get a bucket each; above, each power of two is split into
/// `2^SUB_BITS` equal buckets (relative resolution 1/16 = 6.25 %).
const SUB_BITS: u32 = 4;
const SUB: usize = 1 << SUB_BITS;
/// Buckets for all of `u64`.
pub const HISTOGRAM_BUCKETS: usize = SUB + (64 - SUB_BITS as usize) * SUB;

/// A log-linear histogram of nanosecond values (HDR-style, 16 sub-buckets per power of two) with
/// exact count, sum, min and max. Allocated once in [`LatencyHistogram::new`]; recording never
/// allocates.
#[derive(Clone)]
pub struct LatencyHistogram {
    buckets: Box<[u64; HISTOGRAM_BUCKETS]>,
    count: u64,
    sum: u128,
    min: u64,
    max: u64,
}

impl fmt::Debug for LatencyHistogram {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("LatencyHistogram")
            .field("count", &self.count)
            .field("min", &self.min)
            .field("max", &self.max)
            .finish_non_exhaustive()
    }
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        Self::new()
    }
}

/// The bucket of `v`.
pub fn bucket_of(v: u64) -> usize {
    if v < SUB as u64 {
        return v as usize;
    }
    let e = 63 - v.leading_zeros(); // >= SUB_BITS
    let sub = ((v >> (e - SUB_BITS)) as usize) & (SUB - 1);
    SUB + (e - SUB_BITS) as usize * SUB + sub
}

/// The smallest and largest value of bucket `i`.
pub fn bucket_range(i: usize) -> (u64, u64) {
    if i < SUB {
        return (i as u64, i as u64);
    }
    let e = ((i - SUB) / SUB) as u32 + SUB_BITS;
    let sub = ((i - SUB) % SUB) as u64;
    let width = 1u64 << (e - SUB_BITS);
    let lo = (1u64 << e) + sub * width;
    (lo, lo + (width - 1))
}

impl LatencyHistogram {
    /// An empty histogram (the only allocation it ever makes).
    pub fn new() -> Self {
        Self {
            buckets: Box::new([0; HISTOGRAM_BUCKETS]),
            count: 0,
            sum: 0,
            min: u64::MAX,
            max: 0,
        }
    }

    /// Adds a value.
    #[inline]
    pub fn record(&mut self, v: u64) {
        self.buckets[bucket_of(v)] += 1;
        self.count += 1;
        self.sum += u128::from(v);
        self.min = self.min.min(v);
        self.max = self.max.max(v);
    }

    /// Forgets every value.
    pub fn reset(&mut self) {
        self.buckets.fill(0);
        self.count = 0;
        self.sum = 0;
        self.min = u64::MAX;
        self.max = 0;
    }

    /// Adds every value of `other`.
    pub fn merge(&mut self, other: &LatencyHistogram) {
        for (a, b) in self.buckets.iter_mut().zip(other.buckets.iter()) {
            *a += b;
        }
        self.count += other.count;
        self.sum += other.sum;
        self.min = self.min.min(other.min);
        self.max = self.max.max(other.max);
    }

    /// Number of values.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The largest value (exact), 0 when empty.
    pub fn max(&self) -> u64 {
        self.max
    }

    /// The smallest value (exact), `None` when empty.
    pub fn min(&self) -> Option<u64> {
        (self.count > 0).then_some(self.min)
    }

    /// The mean (exact), `None` when empty.
    pub fn mean(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum as f64 / self.count as f64)
    }

    /// The `q`-quantile (`0 < q <= 1`) by nearest rank: the upper edge of the bucket holding the
    /// `ceil(q·n)`-th smallest value, clamped to the exact min and max. So it is >= the true
    /// quantile and at most 6.25 % above it. `None` when empty.
    pub fn quantile(&self, q: f64) -> Option<u64> {
        if self.count == 0 {
            return None;
        }
        let rank = ((q.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).clamp(1, self.count);
        let mut seen = 0;
        for (i, &n) in self.buckets.iter().enumerate() {
            seen += n;
            if seen >= rank {
                return Some(bucket_range(i).1.clamp(self.min, self.max));
            }
        }
        Some(self.max)
    }

    /// p50, p99, p99.9 and max in one go.
    pub fn summary(&self) -> Summary {
        Summary {
            count: self.count,
            p50: self.quantile(0.50).unwrap_or(0),
            p99: self.quantile(0.99).unwrap_or(0),
            p999: self.quantile(0.999).unwrap_or(0),
            max: self.max,
            mean: self.mean().unwrap_or(0.0),
        }
    }
}

/// Percentiles of a [`LatencyHistogram`], in ns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    /// Number of values.
    pub count: u64,
    /// Median.
    pub p50: u64,
    /// 99th percentile.
    pub p99: u64,
    /// 99.9th percentile.
    pub p999: u64,
    /// Maximum (exact).
    pub max: u64,
    /// Mean (exact).
    pub mean: f64,
}

impl fmt::Display for Summary {
    /// In µs: `n=1000 p50=74.0 p99=116.0 p99.9=300.0 max=557.0 mean=80.1`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let us = |v: u64| v as f64 / 1e3;
        write!(
            f,
            "n={} p50={:.1} p99={:.1} p99.9={:.1} max={:.1} mean={:.1} (µs)",
            self.count,
            us(self.p50),
            us(self.p99),
            us(self.p999),
            us(self.max),
            self.mean / 1e3
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn waker(spin_us: u64) -> Periodic<VirtualClock> {
        Periodic::starting_at(
            VirtualClock::new(Timestamp(1_000 * MS)),
            Timestamp(1_000 * MS),
            Duration::from_millis(50),
            Duration::from_micros(spin_us),
        )
        .unwrap()
    }

    #[test]
    fn virtual_clock_wakes_exactly_on_every_deadline() {
        for spin in [0, 200] {
            let mut p = waker(spin);
            for k in 1..=100u64 {
                p.clock().advance(3 * MS); // work shorter than a period
                let w = p.wait();
                assert_eq!(w.index, k);
                assert_eq!(w.deadline, Timestamp(1_000 * MS + k * 50 * MS));
                assert_eq!(w.woke, w.deadline);
                assert_eq!(w.lateness_ns, 0);
                assert_eq!(w.missed, 0);
            }
            assert_eq!(p.missed_total(), 0);
            assert_eq!(p.lateness().summary().max, 0);
            assert_eq!(p.wakes(), 100);
        }
    }

    #[test]
    fn tick_now_serves_early_and_reanchors_the_grid_on_it() {
        let mut p = waker(0);
        let t0 = 1_000 * MS;
        assert_eq!(p.wait().deadline, Timestamp(t0 + 50 * MS)); // index 1
        p.clock().advance(12 * MS);
        let w = p.tick_now(); // 38 ms before index 2's deadline
        assert_eq!(
            (w.index, w.deadline, w.woke),
            (2, Timestamp(t0 + 62 * MS), w.deadline)
        );
        assert_eq!((w.lateness_ns, w.missed), (0, 0));
        // The period is now the longest gap: the next deadline is 50 ms after the early tick.
        assert_eq!(p.next_deadline(), Timestamp(t0 + 112 * MS));
        let w = p.wait();
        assert_eq!((w.index, w.deadline), (3, Timestamp(t0 + 112 * MS)));
        // Early ticks in a row keep the index counting and never move a deadline backwards.
        for k in 4..200u64 {
            p.clock().advance(10 * MS);
            let w = p.tick_now();
            assert_eq!(w.index, k);
            assert_eq!(p.next_deadline(), w.deadline.add_nanos(50 * MS));
        }
        assert_eq!(
            (p.early_wakes(), p.wakes(), p.missed_total()),
            (197, 199, 0)
        );
        // Past its deadline, tick_now is wait(): the overrun is counted, not hidden.
        p.clock().advance(120 * MS);
        let w = p.tick_now();
        assert_eq!(w.missed, 2);
        assert_eq!(p.missed_total(), 2);
        assert_eq!(p.early_wakes(), 197);
    }

    #[test]
    fn overrun_skips_forward_and_counts_missed_periods_without_a_burst() {
        let mut p = waker(0);
        let t0 = 1_000 * MS;
        assert_eq!(p.wait().deadline, Timestamp(t0 + 50 * MS)); // tick 1
        // Tick 1's work takes 130 ms: deadlines 2 (t0+100) and 3 (t0+150) pass during it.
        p.clock().advance(130 * MS);
        let w = p.wait();
        assert_eq!(w.missed, 2);
        assert_eq!(w.index, 4);
        assert_eq!(w.deadline, Timestamp(t0 + 200 * MS));
        assert_eq!(w.woke, w.deadline);
        // The next one is a normal period later: no catch-up burst.
        let w = p.wait();
        assert_eq!((w.index, w.missed), (5, 0));
        assert_eq!(w.deadline, Timestamp(t0 + 250 * MS));
        assert_eq!(p.missed_total(), 2);
    }

    #[test]
    fn a_deadline_exactly_now_is_served_not_missed() {
        let mut p = waker(0);
        let t0 = 1_000 * MS;
        p.wait(); // tick 1 at t0+50
        p.clock().advance(50 * MS); // now == deadline 2
        let w = p.wait();
        assert_eq!((w.index, w.missed, w.lateness_ns), (2, 0, 0));
        assert_eq!(w.deadline, Timestamp(t0 + 100 * MS));
        p.clock().advance(50 * MS + 1); // 1 ns past deadline 3
        let w = p.wait();
        assert_eq!((w.index, w.missed), (4, 1));
    }

    #[test]
    fn same_loop_code_is_deterministic_on_the_virtual_clock() {
        let run = || {
            let mut p = waker(100);
            let mut out = Vec::new();
            for k in 0..50u64 {
                p.clock().advance((k * 7_919 % 120) * MS);
                out.push(p.wait());
            }
            (out, p.missed_total())
        };
        assert_eq!(run(), run());
        assert!(run().1 > 0);
    }

    #[test]
    fn invalid_parameters_are_errors() {
        let c = VirtualClock::default();
        assert_eq!(
            Periodic::new(&c, Duration::ZERO, Duration::ZERO).unwrap_err(),
            PeriodError::ZeroPeriod
        );
        assert!(matches!(
            Periodic::new(&c, Duration::from_millis(1), Duration::from_millis(1)),
            Err(PeriodError::SpinTooLong { .. })
        ));
    }

    #[test]
    fn buckets_cover_u64_contiguously() {
        let mut expect_lo = 0u64;
        for i in 0..HISTOGRAM_BUCKETS {
            let (lo, hi) = bucket_range(i);
            assert_eq!(lo, expect_lo, "bucket {i}");
            assert!(hi >= lo);
            assert_eq!(bucket_of(lo), i);
            assert_eq!(bucket_of(hi), i);
            expect_lo = hi.wrapping_add(1);
        }
        assert_eq!(expect_lo, 0, "last bucket ends at u64::MAX");
        // Relative width <= 1/16.
        for i in SUB..HISTOGRAM_BUCKETS {
            let (lo, hi) = bucket_range(i);
            assert!((hi - lo) as f64 <= lo as f64 / 16.0 + 1.0);
        }
    }

    #[test]
    fn percentiles_of_known_samples() {
        // Small values are exact: 1..=10 ns.
        let mut h = LatencyHistogram::new();
        for v in 1..=10 {
            h.record(v);
        }
        assert_eq!(h.quantile(0.5), Some(5));
        assert_eq!(h.quantile(0.99), Some(10));
        assert_eq!(h.min(), Some(1));
        assert_eq!(h.mean(), Some(5.5));

        // 989 × 100 µs, 10 × 2 ms, 1 × 5 ms.
        let mut h = LatencyHistogram::new();
        for _ in 0..989 {
            h.record(100_000);
        }
        for _ in 0..10 {
            h.record(2_000_000);
        }
        h.record(5_000_000);
        let s = h.summary();
        let within = |got: u64, v: u64| got >= v && got as f64 <= v as f64 * 1.0625;
        assert_eq!(s.count, 1000);
        assert!(within(s.p50, 100_000), "{s:?}");
        assert!(within(s.p99, 2_000_000), "{s:?}"); // rank 990 is the first 2 ms sample
        assert!(within(s.p999, 2_000_000), "{s:?}"); // rank 999
        assert_eq!(s.max, 5_000_000);
        assert_eq!(h.quantile(1.0), Some(5_000_000));

        // 1..=1000 µs uniformly: p50 ≈ 500 µs, p99 ≈ 990 µs, p99.9 ≈ 999 µs.
        let mut h = LatencyHistogram::new();
        for v in 1..=1000u64 {
            h.record(v * 1000);
        }
        let s = h.summary();
        assert!(within(s.p50, 500_000), "{s:?}");
        assert!(within(s.p99, 990_000), "{s:?}");
        assert!(s.p999 >= 999_000 && s.p999 <= 1_000_000, "{s:?}");
        assert_eq!(s.max, 1_000_000);

        let mut m = LatencyHistogram::new();
        m.merge(&h);
        m.merge(&h);
        assert_eq!(m.summary().p50, s.p50);
        assert_eq!(m.count(), 2000);
        m.reset();
        assert_eq!(m.quantile(0.5), None);
    }
}
