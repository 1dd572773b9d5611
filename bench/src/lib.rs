//! awm benchmarks: shared statistics, reporting, CPU pinning and the kaldi-native-fbank anchor.
//!
//! Every benchmark binary under `src/bin/` measures awm side by side with an anchor in the same
//! process and run, so that machine noise hits both; see `bench/README.md`.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Instant;

#[cfg(have_knf)]
pub mod knf;

/// Whether the kaldi-native-fbank anchor was compiled in (see `build.rs`).
pub const HAVE_KNF: bool = cfg!(have_knf);

/// How to get the anchor when it is missing.
pub const KNF_HINT: &str = "kaldi-native-fbank anchor not built: run scripts/bench-frontend \
     (it pip-installs the wheel into bench/.venv-knf and rebuilds), or point AWM_BENCH_PYTHON at a \
     Python with `pip install kaldi-native-fbank` and a shared libpython";

/// Percentile summary of latencies in nanoseconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    /// Samples.
    pub n: usize,
    /// Smallest.
    pub min: u64,
    /// Median (nearest rank).
    pub p50: u64,
    /// 99th percentile (nearest rank).
    pub p99: u64,
    /// Largest.
    pub max: u64,
    /// Arithmetic mean.
    pub mean: f64,
}

/// The nearest-rank `p`-th percentile (`0 < p <= 100`) of sorted values; 0 for an empty slice.
pub fn percentile_sorted(sorted: &[u64], p: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

impl Summary {
    /// Sorts `ns` in place and summarises it.
    pub fn of(ns: &mut [u64]) -> Self {
        ns.sort_unstable();
        let n = ns.len();
        let mean = if n == 0 {
            0.0
        } else {
            ns.iter().map(|&x| x as f64).sum::<f64>() / n as f64
        };
        Self {
            n,
            min: ns.first().copied().unwrap_or(0),
            p50: percentile_sorted(ns, 50.0),
            p99: percentile_sorted(ns, 99.0),
            max: ns.last().copied().unwrap_or(0),
            mean,
        }
    }
}

/// `anchor / ours`, formatted as `5.61x` ("ours is 5.61 times faster"); `-` when undefined.
pub fn ratio(anchor: f64, ours: f64) -> String {
    if ours > 0.0 && anchor.is_finite() && ours.is_finite() {
        format!("{:.2}x", anchor / ours)
    } else {
        "-".into()
    }
}

/// Nanoseconds as microseconds with enough digits for the range.
pub fn fmt_us(ns: f64) -> String {
    let us = ns / 1000.0;
    if us < 10.0 {
        format!("{us:.2}")
    } else if us < 1000.0 {
        format!("{us:.1}")
    } else {
        format!("{us:.0}")
    }
}

/// Runs `f` once and returns its duration in nanoseconds.
#[inline(always)]
pub fn time_ns(f: impl FnOnce()) -> u64 {
    let t = Instant::now();
    f();
    t.elapsed().as_nanos() as u64
}

/// The median cost of an empty timed region (two `Instant::now` calls), to read small numbers by.
pub fn timer_overhead_ns() -> u64 {
    let mut v: Vec<u64> = (0..10_000).map(|_| time_ns(|| {})).collect();
    Summary::of(&mut v).p50
}

/// One line of a report: a benchmark, which side (awm or an anchor) and its latencies.
#[derive(Debug, Clone)]
pub struct Row {
    /// What is measured, e.g. `fbank hop (441 samples)`.
    pub bench: String,
    /// `awm`, `knf`, `memcpy`, …
    pub side: String,
    /// The latencies.
    pub summary: Summary,
}

/// A ratio line: `anchor / ours` at p50, p99 and max.
#[derive(Debug, Clone)]
pub struct RatioRow {
    /// The benchmark.
    pub bench: String,
    /// `knf/awm` and the like.
    pub label: String,
    /// Ratios at p50, p99, max, mean.
    pub p50: f64,
    /// p99 ratio.
    pub p99: f64,
    /// max ratio.
    pub max: f64,
    /// mean ratio.
    pub mean: f64,
}

impl RatioRow {
    /// `anchor / ours` at each statistic.
    pub fn new(bench: &str, label: &str, anchor: &Summary, ours: &Summary) -> Self {
        let r = |a: f64, o: f64| if o > 0.0 { a / o } else { f64::NAN };
        Self {
            bench: bench.into(),
            label: label.into(),
            p50: r(anchor.p50 as f64, ours.p50 as f64),
            p99: r(anchor.p99 as f64, ours.p99 as f64),
            max: r(anchor.max as f64, ours.max as f64),
            mean: r(anchor.mean, ours.mean),
        }
    }
}

/// A benchmark report: context lines, rows and ratios; printed as a table or as JSON.
#[derive(Debug, Clone, Default)]
pub struct Report {
    /// Name of the benchmark binary.
    pub name: String,
    /// `key: value` context (CPU pinning, anchor, checks).
    pub notes: Vec<(String, String)>,
    /// Latency rows.
    pub rows: Vec<Row>,
    /// Ratio rows.
    pub ratios: Vec<RatioRow>,
}

impl Report {
    /// An empty report for the binary `name`.
    pub fn new(name: &str) -> Self {
        Self {
            name: name.into(),
            ..Self::default()
        }
    }

    /// Adds a context line.
    pub fn note(&mut self, key: &str, value: impl Into<String>) {
        self.notes.push((key.into(), value.into()));
    }

    /// Adds a latency row and returns its summary.
    pub fn row(&mut self, bench: &str, side: &str, ns: &mut [u64]) -> Summary {
        let summary = Summary::of(ns);
        self.rows.push(Row {
            bench: bench.into(),
            side: side.into(),
            summary,
        });
        summary
    }

    /// Adds an `anchor / ours` ratio row.
    pub fn ratio(&mut self, bench: &str, label: &str, anchor: &Summary, ours: &Summary) {
        self.ratios.push(RatioRow::new(bench, label, anchor, ours));
    }

    /// The plain-text table.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "== {} ==", self.name);
        for (k, v) in &self.notes {
            let _ = writeln!(s, "{k}: {v}");
        }
        let w = self
            .rows
            .iter()
            .map(|r| r.bench.len())
            .chain(self.ratios.iter().map(|r| r.bench.len()))
            .max()
            .unwrap_or(10)
            .max(10);
        let _ = writeln!(
            s,
            "\n{:<w$}  {:<10} {:>7} {:>9} {:>9} {:>9} {:>9}",
            "benchmark", "side", "n", "p50 µs", "p99 µs", "max µs", "mean µs"
        );
        for r in &self.rows {
            let m = &r.summary;
            let _ = writeln!(
                s,
                "{:<w$}  {:<10} {:>7} {:>9} {:>9} {:>9} {:>9}",
                r.bench,
                r.side,
                m.n,
                fmt_us(m.p50 as f64),
                fmt_us(m.p99 as f64),
                fmt_us(m.max as f64),
                fmt_us(m.mean),
            );
        }
        if !self.ratios.is_empty() {
            let _ = writeln!(
                s,
                "\n{:<w$}  {:<14} {:>9} {:>9} {:>9} {:>9}",
                "ratio", "anchor/ours", "p50", "p99", "max", "mean"
            );
            let f = |x: f64| {
                if x.is_finite() {
                    format!("{x:.2}x")
                } else {
                    "-".into()
                }
            };
            for r in &self.ratios {
                let _ = writeln!(
                    s,
                    "{:<w$}  {:<14} {:>9} {:>9} {:>9} {:>9}",
                    r.bench,
                    r.label,
                    f(r.p50),
                    f(r.p99),
                    f(r.max),
                    f(r.mean)
                );
            }
        }
        s
    }

    /// The report as one JSON object (latencies in microseconds).
    pub fn json(&self) -> String {
        let num = |x: f64| {
            if x.is_finite() {
                format!("{x:.4}")
            } else {
                "null".into()
            }
        };
        let mut s = String::new();
        let _ = write!(s, "{{\"benchmark\":{},\"notes\":{{", json_str(&self.name));
        for (i, (k, v)) in self.notes.iter().enumerate() {
            let _ = write!(
                s,
                "{}{}:{}",
                if i > 0 { "," } else { "" },
                json_str(k),
                json_str(v)
            );
        }
        s.push_str("},\"rows\":[");
        for (i, r) in self.rows.iter().enumerate() {
            let m = &r.summary;
            let _ = write!(
                s,
                "{}{{\"bench\":{},\"side\":{},\"n\":{},\"min_us\":{},\"p50_us\":{},\"p99_us\":{},\"max_us\":{},\"mean_us\":{}}}",
                if i > 0 { "," } else { "" },
                json_str(&r.bench),
                json_str(&r.side),
                m.n,
                num(m.min as f64 / 1e3),
                num(m.p50 as f64 / 1e3),
                num(m.p99 as f64 / 1e3),
                num(m.max as f64 / 1e3),
                num(m.mean / 1e3),
            );
        }
        s.push_str("],\"ratios\":[");
        for (i, r) in self.ratios.iter().enumerate() {
            let _ = write!(
                s,
                "{}{{\"bench\":{},\"label\":{},\"p50\":{},\"p99\":{},\"max\":{},\"mean\":{}}}",
                if i > 0 { "," } else { "" },
                json_str(&r.bench),
                json_str(&r.label),
                num(r.p50),
                num(r.p99),
                num(r.max),
                num(r.mean),
            );
        }
        s.push_str("]}");
        s
    }

    /// Prints the table, or the JSON object with `json`.
    pub fn print(&self, json: bool) {
        if json {
            println!("{}", self.json());
        } else {
            print!("{}", self.table());
        }
    }
}

/// A JSON string literal.
pub fn json_str(v: &str) -> String {
    let mut s = String::with_capacity(v.len() + 2);
    s.push('"');
    for c in v.chars() {
        match c {
            '"' => s.push_str("\\\""),
            '\\' => s.push_str("\\\\"),
            '\n' => s.push_str("\\n"),
            c if (c as u32) < 0x20 => {
                let _ = write!(s, "\\u{:04x}", c as u32);
            }
            c => s.push(c),
        }
    }
    s.push('"');
    s
}

/// The CPUs the calling thread may run on now, ascending (at least one: `[0]` when the mask
/// cannot be read).
pub fn allowed_cpus() -> Vec<usize> {
    // SAFETY: cpu_set_t is plain data; sched_getaffinity gets a valid pointer and size.
    let v: Vec<usize> = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return vec![0];
        }
        (0..libc::CPU_SETSIZE as usize)
            .filter(|&c| libc::CPU_ISSET(c, &set))
            .collect()
    };
    if v.is_empty() { vec![0] } else { v }
}

/// Pins the calling thread to `cpu`, or by default to the last CPU it may run on now (CPU 0
/// takes most interrupts). Returns the CPU, or why pinning failed (the benchmark then runs unpinned).
pub fn pin_thread(cpu: Option<usize>) -> Result<usize, String> {
    let allowed = allowed_cpus();
    // An explicit CPU may lie outside the current mask: a child process inherits the mask of
    // the thread that spawned it, so a receiver spawned by a pinned publisher starts pinned to
    // the publisher's CPU. The kernel still refuses CPUs outside the cpuset.
    let target = match cpu {
        Some(c) if c < libc::CPU_SETSIZE as usize => c,
        Some(c) => return Err(format!("CPU {c} is beyond CPU_SETSIZE")),
        None => *allowed.last().ok_or("no CPU allowed")?,
    };
    // SAFETY: cpu_set_t is plain data; sched_setaffinity gets a valid pointer and size.
    unsafe {
        let mut one: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(target, &mut one);
        if libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &one) != 0 {
            return Err(format!(
                "sched_setaffinity to CPU {target} (this thread may run on {allowed:?}): {}",
                std::io::Error::last_os_error()
            ));
        }
    }
    Ok(target)
}

/// Command-line options shared by the benchmark binaries.
#[derive(Debug, Clone, Default)]
pub struct Args {
    /// `--json`: print one JSON object instead of the table.
    pub json: bool,
    /// `--quick`: a tenth of the iterations (a smoke run).
    pub quick: bool,
    /// `--cpu N`: pin to CPU N (default: the last allowed CPU); `--no-pin` leaves it unpinned.
    pub cpu: Option<usize>,
    /// `--no-pin`.
    pub no_pin: bool,
}

impl Args {
    /// Parses `std::env::args`; exits with usage on anything unknown.
    pub fn parse(usage: &str) -> Self {
        let mut a = Self::default();
        let mut it = std::env::args().skip(1);
        while let Some(arg) = it.next() {
            match arg.as_str() {
                "--json" => a.json = true,
                "--quick" => a.quick = true,
                "--no-pin" => a.no_pin = true,
                "--cpu" => {
                    a.cpu = it.next().and_then(|v| v.parse().ok());
                    if a.cpu.is_none() {
                        eprintln!("--cpu needs a CPU number\n{usage}");
                        std::process::exit(2);
                    }
                }
                "-h" | "--help" => {
                    println!("{usage}");
                    std::process::exit(0);
                }
                other => {
                    eprintln!("unknown argument {other}\n{usage}");
                    std::process::exit(2);
                }
            }
        }
        a
    }

    /// Scales an iteration count by `--quick`.
    pub fn iters(&self, n: usize) -> usize {
        if self.quick { (n / 10).max(10) } else { n }
    }

    /// Pins as asked and records the outcome in `report`.
    pub fn pin(&self, report: &mut Report) {
        let msg = if self.no_pin {
            "no (--no-pin)".to_string()
        } else {
            match pin_thread(self.cpu) {
                Ok(c) => format!("benchmark thread pinned to CPU {c} (sched_setaffinity)"),
                Err(e) => format!("not pinned: {e}"),
            }
        };
        report.note("pinning", msg);
    }
}

/// A file of the audio crate's golden data (`audio/tests/golden/`).
pub fn golden(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../audio/tests/golden")
        .join(name)
}

/// Largest |a - b| over all elements, and over those where `b >= floor_split` (Kaldi's log energies
/// near the log floor differ more between float32 implementations; see the golden README).
pub fn max_abs_diff(a: &[f32], b: &[f32], floor_split: f32) -> (f32, f32) {
    let (mut all, mut above) = (0.0f32, 0.0f32);
    for (&x, &y) in a.iter().zip(b) {
        let d = (x - y).abs();
        all = all.max(d);
        if y >= floor_split {
            above = above.max(d);
        }
    }
    (all, above)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let mut v: Vec<u64> = (1..=100).rev().collect();
        let s = Summary::of(&mut v);
        assert_eq!((s.min, s.p50, s.p99, s.max), (1, 50, 99, 100));
        assert!((s.mean - 50.5).abs() < 1e-9);
        assert_eq!(percentile_sorted(&[7], 99.0), 7);
        assert_eq!(percentile_sorted(&[], 50.0), 0);
        assert_eq!(Summary::of(&mut []).n, 0);
    }

    #[test]
    fn ratio_formatting() {
        assert_eq!(ratio(28.0, 5.0), "5.60x");
        assert_eq!(ratio(1.0, 0.0), "-");
        assert_eq!(fmt_us(4_321.0), "4.32");
        assert_eq!(fmt_us(612_345.0), "612.3");
    }

    #[test]
    fn json_is_escaped_and_shaped() {
        let mut r = Report::new("t");
        r.note("a\"b", "c\nd");
        let mut ns = vec![1000, 2000, 3000];
        let s = r.row("x", "awm", &mut ns);
        r.ratio("x", "knf/awm", &s, &s);
        let j = r.json();
        assert!(j.starts_with("{\"benchmark\":\"t\""));
        assert!(j.contains("\"a\\\"b\":\"c\\nd\""));
        assert!(j.contains("\"p50_us\":2.0000"));
        assert!(j.contains("\"p50\":1.0000"));
        assert!(r.table().contains("knf/awm"));
    }
}
