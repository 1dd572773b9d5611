//! The results of `awm eval water`, shared by the virtual-time trials (`eval.rs`) and the
//! real-time ones (`eval_rt.rs`, and `awm run`'s water demo): a trial's outcome line and JSON
//! fields from the scene's outcome, the per-trial lines in trial order, and the summary (text or
//! one JSON object). See water/README.md, "Evaluation", for the printed format.

use std::io::Write;
use std::path::Path;

use anyhow::Result;
use awm_ipc::TwistCommand;
use serde_json::{Value, json};

/// One finished trial: its outcome line, its JSON fields and whether it succeeded.
pub(crate) struct Trial {
    pub(crate) line: String,
    pub(crate) json: Value,
    pub(crate) success: bool,
    /// With --relabel: the episode's line of the dataset's index.
    pub(crate) relabelled: Option<awm_water::dataset::EpisodeSummary>,
    /// With --latency-out: the measured work of each tick that ran the models, ns.
    pub(crate) measured_ns: Vec<u64>,
}

pub(crate) fn fmt3(v: Option<f64>) -> String {
    v.map_or_else(|| "-".into(), |x| format!("{x:.3}"))
}

/// FNV-1a (64-bit) over every command's time and twist bits: equal digests = the same commands.
pub(crate) fn commands_digest(cmds: &[TwistCommand]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for c in cmds {
        let words = std::iter::once(c.header.timestamp_ns)
            .chain(c.linear.iter().chain(&c.angular).map(|x| x.to_bits()));
        for w in words {
            for b in w.to_le_bytes() {
                h ^= u64::from(b);
                h = h.wrapping_mul(0x0000_0100_0000_01b3);
            }
        }
    }
    format!("{h:016x}")
}

/// The 95 % Wilson score interval of a success rate, `(low, high)` in [0, 1] (Wilson 1927;
/// unlike the normal approximation it stays inside [0, 1] and is not empty at 0/n or n/n).
/// `None` for zero trials.
pub(crate) fn wilson95(successes: u64, trials: u64) -> Option<(f64, f64)> {
    if trials == 0 {
        return None;
    }
    // The 97.5 % quantile of the standard normal.
    const Z: f64 = 1.959_963_984_540_054;
    let n = trials as f64;
    let p = successes.min(trials) as f64 / n;
    let z2 = Z * Z;
    let denom = 1.0 + z2 / n;
    let center = (p + z2 / (2.0 * n)) / denom;
    let half = Z * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt() / denom;
    Some(((center - half).max(0.0), (center + half).min(1.0)))
}

/// `96.7 % (95 % CI 83.3-99.4 %)`, or `-` for zero trials.
pub(crate) fn fmt_rate(successes: u64, trials: u64) -> String {
    match wilson95(successes, trials) {
        None => "-".into(),
        Some((lo, hi)) => format!(
            "{:.1} % (95 % Wilson interval {:.1}-{:.1} %)",
            100.0 * successes as f64 / trials as f64,
            100.0 * lo,
            100.0 * hi
        ),
    }
}

/// What the daemon's loop did during a trial.
pub(crate) struct LoopCounts<'a> {
    pub(crate) ticks: u64,
    pub(crate) model_ticks: u64,
    pub(crate) missed: u64,
    pub(crate) commands: &'a [TwistCommand],
}

/// A trial from the scene's outcome `scene` (the object `awm-water-scene --out` writes:
/// `awm_water::dataset::outcome_json` with the eval's status words, `fill_rate_per_s`,
/// `tool_final_m` and `scene_s`, the scene's time at its end) and the loop's counts.
pub(crate) fn trial(scene: &Value, counts: &LoopCounts<'_>) -> Trial {
    let f = |k: &str| scene.get(k).cloned().unwrap_or(Value::Null);
    let num = |k: &str| scene.get(k).and_then(Value::as_f64);
    // Undecided (or no word) at the end of the run counts as the time limit.
    let status = scene
        .get("status")
        .and_then(Value::as_str)
        .unwrap_or("time-limit");
    let success = scene
        .get("success")
        .and_then(Value::as_bool)
        .unwrap_or(false);
    let line = format!(
        "{status} level_at_release={} final_level={} t_release={}",
        fmt3(num("level_at_release")),
        fmt3(num("final_level")),
        fmt3(num("release_time_s")),
    );
    let json = json!({
        "status": status,
        "success": success,
        "decided_at_s": f("decided_at_s"),
        "final_level": f("final_level"),
        "level_at_release": f("level_at_release"),
        "release_time_s": f("release_time_s"),
        "first_press_s": f("first_press_s"),
        "presses": f("presses"),
        "spilled_l": f("spilled_l"),
        "over_travel": f("over_travel"),
        "fill_rate_per_s": f("fill_rate_per_s"),
        "ticks": counts.ticks,
        "model_ticks": counts.model_ticks,
        "missed": counts.missed,
        "commands": counts.commands.len(),
        "commands_fnv1a": commands_digest(counts.commands),
        "tool_final_m": f("tool_final_m"),
        // The scene's time when it ended (in real time: the trial's wall-clock span).
        "virtual_s": f("scene_s"),
    });
    Trial {
        line,
        json,
        success,
        relabelled: None,
        measured_ns: Vec::new(),
    }
}

/// How the per-trial lines are printed.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(crate) enum Lines {
    /// `trial i seed s: <outcome>` (`awm eval water`).
    Trials,
    /// `awm run: bottle n (seed s): <outcome>` (`awm run`'s water demo).
    Bottles,
    /// None (`--json`: the trials are in the one JSON object).
    Quiet,
}

/// The trials' results so far, in trial order.
pub(crate) struct Results {
    lines: Lines,
    per_trial: Vec<Value>,
    successes: u64,
}

/// What the summary says besides the trials.
pub(crate) struct Summary<'a> {
    pub(crate) args: &'a crate::eval::WaterArgs,
    pub(crate) models: &'a Path,
    pub(crate) calib: Option<&'a Path>,
    pub(crate) time_limit_s: f64,
    pub(crate) jobs: usize,
    pub(crate) camera_size: u32,
    /// The fields of one mode in the JSON object (`real_time`, `engine`, ...).
    pub(crate) extra: Value,
    /// What the wall time covers, in the wall line: `real time` or the model load and jobs.
    pub(crate) wall_note: String,
}

impl Results {
    pub(crate) fn new(lines: Lines) -> Self {
        Self {
            lines,
            per_trial: Vec::new(),
            successes: 0,
        }
    }

    /// How many trials were added.
    pub(crate) fn len(&self) -> usize {
        self.per_trial.len()
    }

    /// Adds trial `i` of `seed` and prints its line.
    pub(crate) fn add(
        &mut self,
        out: &mut impl Write,
        i: usize,
        seed: u64,
        t: Trial,
    ) -> Result<()> {
        if t.success {
            self.successes += 1;
        }
        match self.lines {
            Lines::Trials => {
                writeln!(out, "trial {i} seed {seed}: {}", t.line)?;
                out.flush()?;
            }
            Lines::Bottles => writeln!(out, "awm run: bottle {} (seed {seed}): {}", i + 1, t.line)?,
            Lines::Quiet => {}
        }
        let mut v = json!({ "trial": i, "seed": seed });
        if let (Value::Object(dst), Value::Object(src)) = (&mut v, t.json) {
            dst.extend(src);
        }
        self.per_trial.push(v);
        Ok(())
    }

    /// Prints the summary: with `--json` the one JSON object on `out` and the successes and
    /// wall time on stderr, else the successes and the wall line (`awm run`: the bottles
    /// filled).
    pub(crate) fn finish(self, out: &mut impl Write, wall: f64, s: Summary<'_>) -> Result<()> {
        let (successes, trials) = (self.successes, s.args.trials);
        let rate = (trials > 0).then(|| successes as f64 / trials as f64);
        let wilson = wilson95(successes, trials).map(|(lo, hi)| [lo, hi]);
        if self.lines == Lines::Bottles {
            writeln!(
                out,
                "awm run: {successes}/{trials} bottles filled, wall {wall:.1} s"
            )?;
        } else if s.args.json {
            let mut v = json!({
                "format": "awm-eval-water",
                "version": 1,
                "trials": trials,
                "successes": successes,
                "success_rate": rate,
                "success_rate_wilson95": wilson,
                "baseline": s.args.baseline,
                "models": s.models.display().to_string(),
                "calib": s.calib.map(|p| p.display().to_string()),
                "seed": s.args.seed,
                "seeds": "trial i: scene seed and model noise seed = seed + i",
                "time_limit_s": s.time_limit_s,
                "jobs": s.jobs,
                "camera_size": s.camera_size,
                "per_trial": self.per_trial,
            });
            if let (Value::Object(dst), Value::Object(src)) = (&mut v, s.extra) {
                dst.extend(src);
            }
            writeln!(out, "{v}")?;
            eprintln!(
                "awm eval: {successes}/{trials} successes, wall {wall:.1} s ({})",
                s.wall_note
            );
        } else {
            writeln!(
                out,
                "successes {successes}/{trials}: {}",
                fmt_rate(successes, trials)
            )?;
            writeln!(
                out,
                "wall {wall:.1} s ({}; models {})",
                s.wall_note,
                s.models.display()
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_wilson_interval_matches_the_formula_at_known_points() {
        // 29/30: p = 0.967, [0.833, 0.994] (the score interval, computed by hand).
        let (lo, hi) = wilson95(29, 30).unwrap();
        assert!(
            (lo - 0.8333).abs() < 5e-4 && (hi - 0.9941).abs() < 5e-4,
            "{lo} {hi}"
        );
        // 0/10: [0, 0.2775], and the mirror image for 10/10.
        let (lo, hi) = wilson95(0, 10).unwrap();
        assert!(lo.abs() < 1e-12 && (hi - 0.2775).abs() < 5e-4, "{lo} {hi}");
        let (lo, hi) = wilson95(10, 10).unwrap();
        assert!(
            (lo - 0.7225).abs() < 5e-4 && (hi - 1.0).abs() < 1e-12,
            "{lo} {hi}"
        );
        // 100/200: symmetric about 0.5, half-width 0.0689.
        let (lo, hi) = wilson95(100, 200).unwrap();
        assert!(
            (lo + hi - 1.0).abs() < 1e-12 && (hi - 0.5689).abs() < 5e-4,
            "{lo} {hi}"
        );
        assert_eq!(wilson95(0, 0), None);
    }

    #[test]
    fn the_interval_narrows_with_more_trials_and_always_holds_the_rate() {
        let mut last = 1.0;
        for n in [10u64, 30, 100, 300, 1000] {
            let k = n * 9 / 10;
            let (lo, hi) = wilson95(k, n).unwrap();
            assert!(lo < 0.9 && 0.9 < hi && hi - lo < last, "{n}: {lo} {hi}");
            last = hi - lo;
        }
        assert_eq!(
            fmt_rate(29, 30),
            "96.7 % (95 % Wilson interval 83.3-99.4 %)"
        );
    }
}
