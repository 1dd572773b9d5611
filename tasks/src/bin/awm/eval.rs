//! `awm eval water`: closed-loop trials of the water-filling scene in virtual time, through the
//! daemon's own tick and streamer code (`awm_daemon::sim::VirtualRunner` against
//! `awm_tasks::water::WaterWorld`), deterministic per seed. See water/README.md, "Evaluation".

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use awm_daemon::config::{DaemonConfig, workspace_root};
use awm_daemon::sim::{VirtualOptions, VirtualRunner};
use awm_onnx::EngineKind;
use awm_tasks::water::{WaterWorld, WaterWorldOptions};
use awm_water::{ExpertConfig, Failure, Scene, SceneConfig, Status};

use crate::eval_report::{self, Lines, LoopCounts, Results, Summary, Trial};
use crate::record::{RecordingWorld, scene_json, trial_dir};
use crate::relabel::RelabelWorld;
use serde_json::{Value, json};

/// The default first trial seed. Demonstrations for training use seeds `0..100`
/// (`train_water.py train --episodes 100 --seed 0`), its offline check `1000..1020`; the
/// evaluation starts far above both.
pub const DEFAULT_SEED: u64 = 10_000;

/// The lookahead models, the baseline models and the bundled random-weight fallback.
const WATER_MODELS: &str = "onnx/models/water";
const BASELINE_MODELS: &str = "onnx/models/water-baseline";
const FALLBACK_MODELS: &str = "onnx/models/realtime";

/// `awm eval water` options.
#[derive(clap::Args, Debug)]
pub struct WaterArgs {
    /// Number of trials.
    #[arg(long, default_value_t = 30)]
    pub trials: u64,
    /// First trial seed: trial i runs the scene episode of seed S + i, with the models' noise
    /// seeded S + i too. The default lies outside the training seeds (0..100).
    #[arg(long, default_value_t = DEFAULT_SEED)]
    pub seed: u64,
    /// Print exactly one JSON object on stdout (the wall time goes to stderr).
    #[arg(long)]
    pub json: bool,
    /// Run the no-lookahead baseline (default models: onnx/models/water-baseline).
    #[arg(long)]
    pub baseline: bool,
    /// Model folder (default: onnx/models/water, or onnx/models/realtime with a warning when it
    /// does not exist; with --baseline: onnx/models/water-baseline). A calib.toml in it is used
    /// as audio.calib; its manifest's camera.frame_size sets the camera size (default 112).
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Time limit of each trial, seconds (default: the scene's, 30 s).
    #[arg(long)]
    pub time_limit: Option<f64>,
    /// Daemon configuration (default: the embedded daemon/config/awmd.toml); its
    /// pipeline.model_dir is replaced by the models folder.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Trials run side by side, each worker with its own loaded models (default: the CPUs
    /// available, at most --trials). Results do not depend on it: every trial is seeded by
    /// itself, and the output is in trial order.
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Record every trial into DIR/trial-<i>-seed-<seed>/: the ground-truth and predicted
    /// spectrograms, the timeline of level, button and command, the outcome (for
    /// water/python/plot_water.py; water/README.md, "Pictures").
    #[arg(long, value_name = "DIR")]
    pub record: Option<PathBuf>,
    /// The engine that runs the graphs: tract (built in) or onnxruntime (libonnxruntime.so from
    /// ORT_DYLIB_PATH or the config's pipeline.engine.ort_library; scripts/setup-python
    /// --print-ort-dylib). Default: the configuration's (tract in the embedded one).
    #[arg(long, value_parser = ["tract", "onnxruntime", "ort"])]
    pub engine: Option<String>,
    /// With --record: keep the predicted spectrogram of every N-th tick (default 10: 0.5 s).
    #[arg(long, default_value_t = 10, value_name = "N")]
    pub record_every: u64,
    /// Run the trials in real time through the real processes: awmd, awm-arm (mock) and
    /// awm-water-scene on a private iceoryx2 namespace (a trial takes its wall time, up to the
    /// time limit)
    #[arg(long)]
    pub real_time: bool,
    /// DAgger: write every trial into DIR as a demonstration episode (the awm-water-demos
    /// format): the states the policy visited, each labelled with the privileged expert's
    /// chunk from that state (awm_water::Expert::resume). `train_water.py train --relabelled
    /// DIR` trains the policies on it. Not with --record
    #[arg(long, value_name = "DIR", conflicts_with = "record")]
    pub relabel: Option<PathBuf>,
    /// Execute the privileged expert's chunks instead of the policy's: at every model tick
    /// the chunk of awm_water::Expert::resume from the scene's state replaces the models'
    /// (which still run), and goes through the same streamer (ensembling, ruckig, limits). The
    /// ceiling of a learned policy on the daemon's actuation path. Virtual time only
    #[arg(long)]
    pub expert: bool,
    /// With --expert: the expert lets go once the level reaches LEVEL (the reactive rule,
    /// awm_water::ReleaseRule::React) instead of anticipating: what a policy that releases at
    /// a fixed level could reach, at best
    #[arg(long, value_name = "LEVEL", requires = "expert")]
    pub expert_react: Option<f64>,
}

/// A path as given if it exists, else under the workspace root.
fn locate(p: &Path) -> PathBuf {
    if p.is_absolute() || p.exists() {
        p.to_path_buf()
    } else {
        let w = workspace_root().join(p);
        if w.exists() { w } else { p.to_path_buf() }
    }
}

pub(crate) fn model_dir(args: &WaterArgs) -> Result<PathBuf> {
    let dir = match (&args.models, args.baseline) {
        (Some(m), _) => locate(m),
        (None, true) => {
            let d = workspace_root().join(BASELINE_MODELS);
            if !d.is_dir() {
                bail!(
                    "--baseline: the baseline models {} do not exist (train them: onnx/python/train_water.py), or name a folder with --models",
                    d.display()
                );
            }
            d
        }
        (None, false) => {
            let d = workspace_root().join(WATER_MODELS);
            if d.is_dir() {
                d
            } else {
                let f = workspace_root().join(FALLBACK_MODELS);
                eprintln!(
                    "awm eval: warning: {} does not exist; using the bundled random-weight models {} (the trials will not succeed)",
                    d.display(),
                    f.display()
                );
                f
            }
        }
    };
    if !dir.is_dir() {
        bail!("--models {}: not a folder", dir.display());
    }
    if !dir.join("manifest.json").is_file() {
        bail!(
            "--models {}: no manifest.json in it (not a model bundle)",
            dir.display()
        );
    }
    Ok(std::fs::canonicalize(&dir).unwrap_or(dir))
}

/// `camera.frame_size` of the bundle's manifest (the demonstrations' image size), else 112.
pub(crate) fn frame_size(dir: &Path) -> Result<u32> {
    let path = dir.join("manifest.json");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let v: Value =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    match v.pointer("/camera/frame_size") {
        None | Some(Value::Null) => Ok(WaterWorldOptions::default().camera_size.0),
        Some(s) => {
            let n = s
                .as_u64()
                .filter(|n| (8..=4096).contains(n))
                .with_context(|| {
                    format!(
                        "{}: camera.frame_size {s}: expected 8..=4096",
                        path.display()
                    )
                })?;
            Ok(n as u32)
        }
    }
}

pub(crate) fn status_name(s: Status) -> &'static str {
    match s {
        Status::Success => "success",
        Status::Failed(Failure::Overflow) => "overflow",
        // Undecided at the end of the run counts as the time limit.
        Status::Failed(Failure::TimeLimit) | Status::Running => "time-limit",
    }
}

/// The scene configuration of `args` (`--time-limit`).
pub(crate) fn scene_config(args: &WaterArgs) -> Result<SceneConfig> {
    let mut scene_cfg = SceneConfig::default();
    if let Some(t) = args.time_limit {
        if !(t.is_finite() && t > 0.0 && t <= 3600.0) {
            bail!("--time-limit {t}: must be in (0, 3600] seconds");
        }
        scene_cfg.time_limit_s = t;
    }
    scene_cfg.validate().context("the scene configuration")?;
    Ok(scene_cfg)
}

/// Trial `i`'s seed is `--seed + i`.
pub(crate) fn trial_seeds(args: &WaterArgs) -> Result<Vec<u64>> {
    (0..args.trials)
        .map(|i| {
            args.seed
                .checked_add(i)
                .context("--seed + --trials overflows u64")
        })
        .collect()
}

/// Runs `awm eval water`.
pub fn run(args: WaterArgs) -> Result<()> {
    if args.real_time {
        if args.relabel.is_some() {
            bail!("--relabel: virtual time only (not with --real-time)");
        }
        if args.expert {
            bail!("--expert: virtual time only (not with --real-time)");
        }
        return crate::eval_rt::run(&args);
    }
    let wall0 = Instant::now();
    let dir = model_dir(&args)?;
    let mut cfg = match &args.config {
        Some(p) => DaemonConfig::load(p)?,
        None => DaemonConfig::embedded_default()?,
    };
    cfg.pipeline.model_dir = dir.clone();
    if args.record.is_some() {
        // A recording keeps predicted spectrograms, which only the decoder makes; the commands
        // are the same either way (the policy reads the latents).
        cfg.pipeline.decode_prediction = true;
    }
    match args.engine.as_deref() {
        Some("tract") => cfg.pipeline.engine.engine = EngineKind::Tract,
        Some(_) => cfg.pipeline.engine.engine = EngineKind::OnnxRuntime,
        None => {}
    }
    let calib = dir.join("calib.toml");
    if calib.is_file() {
        cfg.audio.calib = Some(calib);
    }
    let side = frame_size(&dir)?;
    let scene_cfg = scene_config(&args)?;
    let period_s = cfg.control.period_ms as f64 * 1e-3;
    // Enough ticks that the scene is stepped past its time limit (it decides there).
    let ticks = (scene_cfg.time_limit_s / period_s).ceil() as u64 + 2;
    let wopts = WaterWorldOptions {
        camera_size: (side, side),
        camera_period: Duration::from_millis(cfg.control.period_ms),
        tick_work: Duration::from_secs_f64(cfg.virtual_time.tick_work_ms * 1e-3),
        expert_chunks: match (args.expert, args.expert_react) {
            (false, _) => None,
            (true, Some(l)) if l.is_finite() && l > 0.0 && l <= 1.0 => {
                Some(ExpertConfig::reactive(l))
            }
            (true, Some(l)) => bail!("--expert-react {l}: must be a level in (0, 1]"),
            (true, None) => Some(ExpertConfig::default()),
        },
    };

    let jobs = match args.jobs {
        Some(0) => bail!("--jobs 0: must be at least 1"),
        Some(j) => j,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    }
    .min(usize::try_from(args.trials).unwrap_or(usize::MAX))
    .max(1);
    let seeds = trial_seeds(&args)?;
    if args.record_every == 0 {
        bail!("--record-every 0: must be at least 1");
    }
    let trial = TrialSetup {
        cfg: &cfg,
        scene: &scene_cfg,
        world: wopts,
        ticks,
        record: args.record.as_deref().map(|d| (d, args.record_every)),
        relabel: args.relabel.as_deref(),
        demo: crate::relabel::demo_config(&scene_cfg, side as usize),
    };
    if let Some(root) = &args.relabel {
        std::fs::create_dir_all(root).with_context(|| format!("creating {}", root.display()))?;
        if root.join("dataset.json").exists() {
            bail!(
                "--relabel {}: already holds a dataset (dataset.json); choose an empty folder",
                root.display()
            );
        }
    }
    let mut relabelled = Vec::new();
    let mut results = Results::new(if args.json {
        Lines::Quiet
    } else {
        Lines::Trials
    });
    let mut load_s = 0.0f64;
    let mut out = std::io::stdout().lock();
    let next = AtomicUsize::new(0);
    let (tx, rx) = std::sync::mpsc::channel::<(usize, Result<Trial>)>();
    std::thread::scope(|s| -> Result<()> {
        let (load_tx, load_rx) = std::sync::mpsc::channel::<Result<f64>>();
        for _ in 0..jobs {
            let (tx, load_tx, next, seeds, trial, dir) =
                (tx.clone(), load_tx.clone(), &next, &seeds, &trial, &dir);
            s.spawn(move || {
                let runner = VirtualRunner::new(trial.cfg)
                    .with_context(|| format!("loading the models of {}", dir.display()));
                let mut runner = match runner {
                    Ok(r) => {
                        let _ = load_tx.send(Ok(wall0.elapsed().as_secs_f64()));
                        r
                    }
                    Err(e) => {
                        let _ = load_tx.send(Err(e));
                        return;
                    }
                };
                drop(load_tx);
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(&seed) = seeds.get(i) else { break };
                    let r = trial
                        .run(&mut runner, i, seed)
                        .with_context(|| format!("trial {i} (seed {seed})"));
                    let failed = r.is_err();
                    if tx.send((i, r)).is_err() || failed {
                        // Stop the others early (no trial left to take): nothing after an error
                        // is printed.
                        next.store(seeds.len(), Ordering::Relaxed);
                        break;
                    }
                }
            });
        }
        drop((tx, load_tx));
        for r in load_rx {
            load_s = load_s.max(r?);
        }
        // Print in trial order as results arrive.
        let mut pending: BTreeMap<usize, Trial> = BTreeMap::new();
        for (i, r) in rx {
            pending.insert(i, r?);
            while let Some(mut t) = pending.remove(&results.len()) {
                let i = results.len();
                relabelled.extend(t.relabelled.take());
                results.add(&mut out, i, seeds[i], t)?;
            }
        }
        Ok(())
    })?;
    if results.len() as u64 != args.trials {
        bail!("only {} of {} trials finished", results.len(), args.trials);
    }
    if let Some(root) = &args.relabel {
        let source = json!({
            "kind": "relabelled closed-loop trials (DAgger): states of the policy, labels of the expert",
            "command": std::env::args().collect::<Vec<_>>(),
            "models": dir.display().to_string(),
            "baseline": args.baseline,
            "expert": args.expert,
            "engine": cfg.pipeline.engine.engine.name(),
            "labels": "awm_water::Expert::resume from the state at each tick (tool frame)",
            "plans": "the policy's chunk at each tick (zeros where the models did not run)",
        });
        awm_water::dataset::write_index(root, &trial.demo, args.seed, &relabelled, source)
            .with_context(|| format!("writing {}/dataset.json", root.display()))?;
    }
    let wall = wall0.elapsed().as_secs_f64();
    let summary = Summary {
        args: &args,
        models: &dir,
        calib: cfg.audio.calib.as_deref(),
        time_limit_s: scene_cfg.time_limit_s,
        jobs,
        camera_size: side,
        extra: json!({
            "expert": args.expert,
            "expert_react": args.expert_react,
            "engine": cfg.pipeline.engine.engine.name(),
        }),
        wall_note: format!("model load {load_s:.1} s; {jobs} jobs"),
    };
    results.finish(&mut out, wall, summary)
}

/// What every trial shares.
struct TrialSetup<'a> {
    cfg: &'a DaemonConfig,
    scene: &'a SceneConfig,
    world: WaterWorldOptions,
    ticks: u64,
    /// `--record DIR` and `--record-every`.
    record: Option<(&'a Path, u64)>,
    /// `--relabel DIR`, and how its episodes are described.
    relabel: Option<&'a Path>,
    demo: awm_water::dataset::DemoConfig,
}

impl TrialSetup<'_> {
    /// Runs the scene episode of `seed` with the models' noise seeded by `seed` too.
    fn run(&self, runner: &mut VirtualRunner, i: usize, seed: u64) -> Result<Trial> {
        let scene =
            Scene::new(self.scene, seed).with_context(|| format!("scene of seed {seed}"))?;
        let fill_rate = scene.params().fill_rate_per_s();
        let world = WaterWorld::new(scene, self.world)?;
        let opts = VirtualOptions {
            seed: Some(seed),
            ..VirtualOptions::ticks(self.ticks)
        };
        let mut relabelled = None;
        let (report, world) = match (self.record, self.relabel) {
            (None, Some(root)) => {
                let mut rel = RelabelWorld::new(world, self.scene)?;
                let report = runner.run(&mut rel, &opts)?;
                if let Some(e) = rel.inner().error() {
                    bail!("{e}");
                }
                let (world, episode) = rel.finish()?;
                relabelled = Some(crate::relabel::write(root, &self.demo, i, &episode)?);
                (report, world)
            }
            (None, None) => {
                let mut world = world;
                (runner.run(&mut world, &opts)?, world)
            }
            (Some((root, every)), _) => {
                let mut rec = RecordingWorld::new(world, every);
                let report = runner.run(&mut rec, &opts)?;
                let dir = trial_dir(root, i, seed);
                let mut meta = scene_json(rec.inner());
                meta["trial"] = json!(i);
                meta["models"] = json!(self.cfg.pipeline.model_dir.display().to_string());
                meta["period_ms"] = json!(self.cfg.control.period_ms);
                rec.write(&dir, self.cfg, meta)
                    .with_context(|| format!("recording into {}", dir.display()))?;
                (report, rec.into_inner())
            }
        };
        if let Some(e) = world.error() {
            bail!("{e}");
        }
        let o = world.scene().outcome();
        let model_ticks = report
            .ticks
            .iter()
            .filter(|t| t.outcome.ran_pipeline())
            .count();
        // The outcome as awm-water-scene writes it (real time), with the runner's end time as
        // the scene's.
        let mut scene = awm_water::dataset::outcome_json(&o);
        scene["status"] = json!(status_name(o.status));
        scene["fill_rate_per_s"] = json!(fill_rate);
        scene["tool_final_m"] = json!(world.scene().tool_pose().position);
        scene["scene_s"] = json!(report.end.0 as f64 * 1e-9);
        let counts = LoopCounts {
            ticks: report.ticks.len() as u64,
            model_ticks: model_ticks as u64,
            missed: report.missed,
            commands: &report.commands,
        };
        Ok(Trial {
            relabelled,
            ..eval_report::trial(&scene, &counts)
        })
    }
}
