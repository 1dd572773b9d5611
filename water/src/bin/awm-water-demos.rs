//! `awm-water-demos --episodes N --seed S --out DIR`: runs the scripted expert over N episodes
//! (seeds S, S+1, …) and writes the demonstration dataset (format: `water/README.md`).

use std::path::PathBuf;

use anyhow::{Context, bail};
use awm_water::dataset::{self, DemoConfig, EarlyLabels, EarlyRelease, LateRelease, status_name};
use awm_water::{ExpertConfig, ReleaseRule, SuccessRule, scene_preset};

fn parse_range(s: &str) -> Result<(f64, f64), String> {
    let (a, b) = s
        .split_once(',')
        .ok_or_else(|| format!("{s:?}: expected MIN,MAX"))?;
    let p = |x: &str| {
        x.trim()
            .parse::<f64>()
            .map_err(|e| format!("{x:?} in {s:?}: {e}"))
    };
    Ok((p(a)?, p(b)?))
}

#[derive(Debug, clap::Parser)]
#[command(about = "Record scripted-expert demonstrations of the water-filling scene")]
struct Args {
    /// Number of episodes.
    #[arg(long)]
    episodes: usize,
    /// Seed of the first episode; episode i uses seed + i.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output folder (created; must not already hold a dataset unless --force).
    #[arg(long)]
    out: PathBuf,
    /// Side of the square camera frames, pixels.
    #[arg(long, default_value_t = 112)]
    image_size: usize,
    /// Seconds recorded after the expert is back at its start.
    #[arg(long, default_value_t = 0.25)]
    tail_s: f64,
    /// Fraction of episodes with a late release (the arm holds on past the expert's decision
    /// while the recorded chunks say "retract now"; water/README.md, "Demonstrations").
    #[arg(long, default_value_t = 0.0)]
    late_release_fraction: f64,
    /// The late release's delay range, s: MIN,MAX.
    #[arg(long, default_value = "0.1,0.8", value_parser = parse_range)]
    late_release_s: (f64, f64),
    /// Fraction of other episodes with an early release and a top-up (the arm lets go below the
    /// success band, then the expert presses again; water/README.md, "Demonstrations").
    #[arg(long, default_value_t = 0.0)]
    early_release_fraction: f64,
    /// The early release's range of the level the water would stop at: MIN,MAX (below 0.9).
    #[arg(long, default_value = "0.7,0.88", value_parser = parse_range)]
    early_release_level: (f64, f64),
    /// The labels while an early release backs off: "executed" (the back-off and the top-up as
    /// they happen) or "resumed" (the resumed expert's decision: push back in).
    #[arg(long, default_value = "executed", value_parser = ["executed", "resumed"])]
    early_release_labels: String,
    /// The scene preset (`default`, `shapes`, `flow`, `hard`: `awm eval water --list-scenes`).
    #[arg(long, default_value = "default")]
    scene: String,
    /// The delay between a decision and the tool's response in the scene the demonstrations are
    /// for, ms (`awm eval water --scene hard --expert` uses 102.5: the assumed arm lag's dead
    /// time and time constant plus the measured mean inference latency). The expert decides
    /// that much ahead and the executed release lags its decision by it; the chunks recorded
    /// are the decision. Default 0.
    #[arg(long, default_value_t = 0.0)]
    expert_delay_ms: f64,
    /// The level the expert aims the water to stop at (default: the centre of the success
    /// window on a one-press scene, as `awm eval water --expert`; else the expert's 0.95).
    #[arg(long)]
    expert_target: Option<f64>,
    /// Overwrite an existing dataset in --out.
    #[arg(long)]
    force: bool,
}

fn main() -> anyhow::Result<()> {
    let args: Args = clap::Parser::parse();
    if args.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if args.out.join("dataset.json").exists() && !args.force {
        bail!(
            "{} already holds a dataset (dataset.json); pass --force to overwrite",
            args.out.display()
        );
    }
    if !(args.expert_delay_ms.is_finite() && (0.0..=1000.0).contains(&args.expert_delay_ms)) {
        bail!(
            "--expert-delay-ms {}: must be in [0, 1000] ms",
            args.expert_delay_ms
        );
    }
    let scene = scene_preset(&args.scene)
        .with_context(|| format!("--scene {}", args.scene))?
        .config;
    let mut expert = ExpertConfig {
        actuation_delay_s: args.expert_delay_ms * 1e-3,
        ..ExpertConfig::default()
    };
    if let Some(l) = args.expert_target {
        expert.release = ReleaseRule::Anticipate { target_level: l };
    } else if scene.success_rule == SuccessRule::OnePress {
        expert.release = ReleaseRule::Anticipate {
            target_level: 0.5 * (scene.success_level.min + scene.success_level.max),
        };
    }
    expert
        .validate()
        .context("--expert-delay-ms / --expert-target")?;
    let cfg = DemoConfig {
        scene,
        expert,
        execution_delay_s: args.expert_delay_ms * 1e-3,
        image_size: args.image_size,
        tail_s: args.tail_s,
        late_release: LateRelease {
            fraction: args.late_release_fraction,
            min_s: args.late_release_s.0,
            max_s: args.late_release_s.1,
        },
        early_release: EarlyRelease {
            fraction: args.early_release_fraction,
            min_level: args.early_release_level.0,
            max_level: args.early_release_level.1,
            labels: if args.early_release_labels == "resumed" {
                EarlyLabels::Resumed
            } else {
                EarlyLabels::Executed
            },
        },
    };
    let list = dataset::write_dataset(&args.out, &cfg, args.episodes, args.seed, |e| {
        let o = &e.outcome;
        println!(
            "{} seed {} {} ticks {} final level {:.3} level at release {}{}{}",
            e.dir,
            e.seed,
            status_name(o.status),
            e.ticks,
            o.final_level,
            o.level_at_release
                .map_or("-".to_string(), |l| format!("{l:.3}")),
            e.late_release_s
                .map_or(String::new(), |d| format!(" (late release +{d:.2} s)")),
            e.early_release_level
                .map_or(String::new(), |l| format!(" (early release at {l:.3})")),
        );
    })
    .with_context(|| format!("writing the dataset to {}", args.out.display()))?;
    let ok = list.iter().filter(|e| e.outcome.success()).count();
    let perturbed: Vec<_> = list.iter().filter(|e| e.late_release_s.is_some()).collect();
    let unperturbed = |e: &&dataset::EpisodeSummary| {
        e.late_release_s.is_none() && e.early_release_level.is_none()
    };
    let clean = list.iter().filter(unperturbed).count();
    let clean_ok = list
        .iter()
        .filter(unperturbed)
        .filter(|e| e.outcome.success())
        .count();
    let early = list
        .iter()
        .filter(|e| e.early_release_level.is_some())
        .count();
    if early > 0 {
        let ok = list
            .iter()
            .filter(|e| e.early_release_level.is_some() && e.outcome.success())
            .count();
        println!(
            "{early} episodes with an early release and a top-up ({ok} topped up into the band; \
             a fast fill's top-up can overflow)"
        );
    }
    if !perturbed.is_empty() {
        println!(
            "{} episodes with a late release (labels: the expert's decision; outcomes: as executed)",
            perturbed.len()
        );
    }
    println!(
        "{ok}/{} expert episodes succeeded; dataset in {}",
        list.len(),
        args.out.display()
    );
    if clean_ok != clean {
        eprintln!(
            "warning: the expert failed some episodes (kept in the dataset, marked in dataset.json)"
        );
    }
    Ok(())
}
