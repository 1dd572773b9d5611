//! `awm replay DIR`: a recorded episode through the daemon's own front end, tick and streamer in
//! virtual time (`awm_tasks::replay::ReplayWorld` on `awm_daemon::virtual_time::VirtualRunner`),
//! deterministic (the commands' FNV-1a digest is printed: two runs give the same), and where the
//! models' commands differ from the recorded ones, per tick (`--out`) and in a summary.
//!
//! `--record OUTDIR` keeps what `awm eval water --record` keeps of a trial, for pictures:
//! `features.npy` (the episode's microphone through the front end with the bundle's
//! normalisation, frame `k` at `10 k ms` after frame 0), `predictions.npy` and `predictions.csv`
//! (the predicted spectrogram of every `--record-every`-th model tick and which frames of
//! `features.npy` it predicts), plus `replay.json` (the summary).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use awm_audio::npy::write_npy_f32;
use awm_audio::{FbankConfig, Frontend};
use awm_daemon::config::{DaemonConfig, workspace_root};
use awm_daemon::tick::normaliser;
use awm_daemon::virtual_time::{TickView, VirtualOptions, VirtualRunner, WorldWrapper};
use awm_tasks::replay::{self, BundleNeeds, Episode, ReplayWorld};
use serde_json::json;

use crate::eval_report::commands_digest;

/// The bundled models of the water scene, the default `--models`.
const DEFAULT_MODELS: &str = "onnx/models/water";

#[derive(clap::Args, Debug)]
pub struct ReplayArgs {
    /// The dataset folder (`awm record --out DIR`).
    pub dir: PathBuf,
    /// The episode to replay.
    #[arg(long, default_value_t = 0)]
    pub episode: u64,
    /// The model bundle (default: onnx/models/water). A calib.toml in it is used.
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// The daemon configuration (default: the embedded awmd.toml); pipeline.model_dir is
    /// replaced by the bundle.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Seed of the models' noise (default: the configuration's pipeline.seed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// A tick differs when the norm of (replayed − recorded) twist exceeds this (m/s and rad/s
    /// together).
    #[arg(long, default_value_t = 0.01)]
    pub threshold: f64,
    /// One JSON object instead of text.
    #[arg(long)]
    pub json: bool,
    /// Write the per-tick comparison here (CSV).
    #[arg(long, value_name = "FILE.csv")]
    pub out: Option<PathBuf>,
    /// Keep the features and the predicted spectrograms in this folder.
    #[arg(long, value_name = "OUTDIR")]
    pub record: Option<PathBuf>,
    /// With --record: keep every N-th model tick's prediction.
    #[arg(long, default_value_t = 1)]
    pub record_every: u64,
}

/// A [`ReplayWorld`] that keeps the predicted spectrograms.
struct Predictions<'a> {
    inner: ReplayWorld<'a>,
    every: u64,
    values: Vec<f32>,
    rows: String,
    t_out: usize,
    /// Virtual time of frame 0, ns.
    start: u64,
}

impl<'a> WorldWrapper for Predictions<'a> {
    type Inner = ReplayWorld<'a>;
    fn wrapped(&self) -> &ReplayWorld<'a> {
        &self.inner
    }
    fn wrapped_mut(&mut self) -> &mut ReplayWorld<'a> {
        &mut self.inner
    }
    fn tick_output(&mut self, tick: &TickView<'_>) {
        if !tick.index.is_multiple_of(self.every) {
            return;
        }
        let spec = &tick.output.predicted_spec;
        self.t_out = spec.len() / awm_audio::N_MELS;
        let row = self.values.len() / spec.len().max(1);
        self.values.extend_from_slice(spec);
        let _ = writeln!(
            self.rows,
            "{row},{},{:.4},{}",
            tick.index,
            tick.deadline.0.saturating_sub(self.start) as f64 * 1e-9,
            tick.frames_written
        );
    }
}

fn locate(p: &Path) -> PathBuf {
    if p.is_absolute() || p.exists() {
        p.to_path_buf()
    } else {
        let w = workspace_root().join(p);
        if w.exists() { w } else { p.to_path_buf() }
    }
}

pub fn run(args: ReplayArgs) -> Result<()> {
    if !(args.threshold.is_finite() && args.threshold >= 0.0) {
        bail!("--threshold {}: must be a finite value ≥ 0", args.threshold);
    }
    if args.record_every == 0 {
        bail!("--record-every 0: must be at least 1");
    }
    let mut cfg = match &args.config {
        Some(p) => DaemonConfig::load(p)?,
        None => DaemonConfig::embedded_default()?,
    };
    let bundle = locate(args.models.as_deref().unwrap_or(Path::new(DEFAULT_MODELS)));
    if !bundle.join("manifest.json").is_file() {
        bail!(
            "--models {}: no manifest.json in it (not a model bundle)",
            bundle.display()
        );
    }
    let bundle = std::fs::canonicalize(&bundle).unwrap_or(bundle);
    cfg.pipeline.model_dir = bundle.clone();
    let calib = bundle.join("calib.toml");
    if calib.is_file() {
        cfg.audio.calib = Some(calib);
    }
    if args.record.is_some() {
        cfg.pipeline.decode_prediction = true;
    }
    // The recording against the bundle and the front end, before any model is loaded.
    let needs = BundleNeeds::of_bundle(&bundle)?;
    let ep = Episode::load(&args.dir, args.episode, &needs, cfg.audio.channel)?;
    let mut runner = VirtualRunner::new(&cfg)?;
    let period = Duration::from_millis(cfg.control.period_ms);
    let ticks = ep.ticks(period);
    let opts = VirtualOptions {
        ticks,
        seed: args.seed,
        start: ep.start(),
    };
    let mut world = Predictions {
        inner: ReplayWorld::new(&ep),
        every: args.record_every,
        values: Vec::new(),
        rows: String::from("row,tick,deadline_s,frames_written\n"),
        t_out: 0,
        start: ep.start().0,
    };
    let report = runner
        .run(&mut world, &opts)
        .with_context(|| format!("replaying episode {} of {}", ep.index, args.dir.display()))?;
    let diffs = replay::compare(&ep, world.inner.commands());
    let summary = replay::summarise(&diffs, args.threshold);
    let model_ticks = report
        .ticks
        .iter()
        .filter(|t| t.outcome.ran_pipeline())
        .count();
    let digest = commands_digest(&report.commands);
    let out = json!({
        "dataset": args.dir.display().to_string(),
        "episode": ep.index,
        "models": bundle.display().to_string(),
        "seed": report.seed,
        "frames": ep.frames.len(),
        "duration_s": ep.end().since(ep.start()) as f64 * 1e-9,
        "ticks": report.ticks.len(),
        "model_ticks": model_ticks,
        "missed": report.missed,
        "commands": report.commands.len(),
        "commands_fnv1a": digest,
        "audio": {
            "sample_rate": ep.audio_rate,
            "gaps_as_silence": ep.gaps,
            "gap_samples": ep.gap_samples,
        },
        "threshold": summary.threshold,
        "executed": summary.executed,
        "action": summary.action,
    });
    if let Some(path) = &args.out {
        std::fs::write(path, replay::csv(&diffs))
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(dir) = &args.record {
        write_record(dir, &cfg, &ep, &world, &out)
            .with_context(|| format!("recording into {}", dir.display()))?;
    }
    if args.json {
        println!("{out}");
        return Ok(());
    }
    println!(
        "episode {} of {}: {} frames, {:.2} s, {} Hz audio ({} gaps replayed as silence, {} samples)",
        ep.index,
        args.dir.display(),
        ep.frames.len(),
        ep.end().since(ep.start()) as f64 * 1e-9,
        ep.audio_rate,
        ep.gaps,
        ep.gap_samples
    );
    println!(
        "models {}: {} ticks ({model_ticks} ran the models, {} missed), {} commands, digest {digest}",
        bundle.display(),
        report.ticks.len(),
        report.missed,
        report.commands.len()
    );
    for (what, s) in [
        ("executed twist", &summary.executed),
        ("teleop action", &summary.action),
    ] {
        let first = s
            .first_over
            .map_or_else(|| "none".into(), |(f, t)| format!("frame {f} at {t:.3} s"));
        println!(
            "vs recorded {what}: rms {:.6}, max {:.6}, {} of {} ticks over {}, first: {first}",
            s.rms, s.max, s.over, summary.frames, summary.threshold
        );
    }
    Ok(())
}

fn write_record(
    dir: &Path,
    cfg: &DaemonConfig,
    ep: &Episode,
    world: &Predictions<'_>,
    summary: &serde_json::Value,
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let fbank = FbankConfig::default();
    let bins = fbank.n_mels;
    let norm = normaliser(cfg, &fbank).context("the replay's normaliser")?;
    let mut fe = Frontend::new(ep.audio_rate, fbank, Some(norm), "replay")
        .context("the replay's front end")?;
    // The microphone up to the last frame, as the run heard it.
    let n = usize::try_from(
        u128::from(ep.end().since(ep.start())) * u128::from(ep.audio_rate) / 1_000_000_000,
    )
    .unwrap_or(usize::MAX)
    .min(ep.audio.len());
    let mut features = Vec::new();
    fe.push(&ep.audio[..n], |_, frame| features.extend_from_slice(frame));
    write_npy_f32(
        &dir.join("features.npy"),
        &[features.len() / bins, bins],
        &features,
    )?;
    let k = world
        .values
        .len()
        .checked_div(world.t_out * bins)
        .unwrap_or(0);
    write_npy_f32(
        &dir.join("predictions.npy"),
        &[k, world.t_out, bins],
        &world.values,
    )?;
    let summary = format!("{summary:#}\n");
    for (name, text) in [
        ("predictions.csv", world.rows.as_str()),
        ("replay.json", summary.as_str()),
    ] {
        let p = dir.join(name);
        std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}
