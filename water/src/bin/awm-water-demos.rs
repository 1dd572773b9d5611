//! `awm-water-demos --episodes N --seed S --out DIR`: runs the scripted expert over N episodes
//! (seeds S, S+1, …) and writes the demonstration dataset (format: `water/README.md`).

use std::path::PathBuf;

use anyhow::{Context, bail};
use awm_water::dataset::{self, DemoConfig, status_name};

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
    let cfg = DemoConfig {
        image_size: args.image_size,
        tail_s: args.tail_s,
        ..DemoConfig::default()
    };
    let list = dataset::write_dataset(&args.out, &cfg, args.episodes, args.seed, |e| {
        let o = &e.outcome;
        println!(
            "{} seed {} {} ticks {} final level {:.3} level at release {}",
            e.dir,
            e.seed,
            status_name(o.status),
            e.ticks,
            o.final_level,
            o.level_at_release
                .map_or("-".to_string(), |l| format!("{l:.3}")),
        );
    })
    .with_context(|| format!("writing the dataset to {}", args.out.display()))?;
    let ok = list.iter().filter(|e| e.outcome.success()).count();
    println!(
        "{ok}/{} expert episodes succeeded; dataset in {}",
        list.len(),
        args.out.display()
    );
    if ok != list.len() {
        eprintln!(
            "warning: the expert failed some episodes (kept in the dataset, marked in dataset.json)"
        );
    }
    Ok(())
}
