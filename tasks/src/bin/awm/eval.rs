//! `awm eval water`: closed-loop trials of the water-filling scene in virtual time, through the
//! daemon's own tick and streamer code (`awm_daemon::virtual_time::VirtualRunner` against
//! `awm_tasks::water::WaterWorld`), deterministic per seed. See water/README.md, "Evaluation".

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use awm_daemon::config::{DaemonConfig, workspace_root};
use awm_daemon::virtual_time::{VirtualOptions, VirtualRunner};
use awm_onnx::EngineKind;
use awm_tasks::water::{ArmLag, LatencyModel, WaterWorld, WaterWorldOptions};
use awm_water::{
    ExpertConfig, Failure, ReleaseRule, Scene, SceneConfig, Status, SuccessRule, scene_presets,
};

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
/// The models trained for `--scene hard` and their no-lookahead twin.
const HARD_MODELS: &str = "onnx/models/water-hard";
const HARD_BASELINE_MODELS: &str = "onnx/models/water-hard-baseline";

/// A scene of `--scene`: awm-water's scene preset with the delays the evaluation adds and the
/// models trained for it.
pub(crate) struct EvalScene {
    pub(crate) preset: awm_water::ScenePreset,
    /// The arm's twist response (`None`: a perfect arm).
    pub(crate) arm_lag: Option<ArmLag>,
    /// The measured inference latency drawn per model tick (`None`: the configuration's
    /// `virtual.tick_work_ms`, fixed).
    pub(crate) latency: Option<&'static str>,
    /// Default model folders: the lookahead policy and the baseline (workspace-relative).
    pub(crate) models: &'static str,
    pub(crate) baseline_models: &'static str,
}

/// Every `--scene`: awm-water's presets; `hard` adds the Gen3 arm lag and tract's measured
/// latency, and has its own models.
pub(crate) fn eval_scenes() -> Vec<EvalScene> {
    scene_presets()
        .into_iter()
        .map(|preset| {
            let hard = preset.name == "hard";
            EvalScene {
                preset,
                arm_lag: hard.then_some(ArmLag::GEN3_ASSUMED),
                latency: hard.then_some("tract"),
                models: if hard { HARD_MODELS } else { WATER_MODELS },
                baseline_models: if hard {
                    HARD_BASELINE_MODELS
                } else {
                    BASELINE_MODELS
                },
            }
        })
        .collect()
}

/// The `--scene` named `name`, or an error naming the known ones.
pub(crate) fn eval_scene(name: &str) -> Result<EvalScene> {
    let mut all = eval_scenes();
    match all.iter().position(|s| s.preset.name == name) {
        Some(i) => Ok(all.swap_remove(i)),
        None => bail!(
            "--scene {name:?}: no such scene (known: {})",
            all.iter()
                .map(|s| s.preset.name)
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// The delays of a trial: the scene's, or `--arm-lag-ms` / `--latency`.
pub(crate) struct Delays {
    pub(crate) arm_lag: Option<ArmLag>,
    pub(crate) latency: LatencyModel,
    /// How the latency was chosen (`config`, `fixed:MS`, a measured name).
    pub(crate) latency_source: String,
}

impl Delays {
    /// The delays of `scene` under `args`' overrides; `tick_work` is the configuration's.
    pub(crate) fn new(args: &WaterArgs, scene: &EvalScene, tick_work: Duration) -> Result<Self> {
        let arm_lag = match args.arm_lag_ms.as_deref() {
            None => scene.arm_lag,
            Some(s) => parse_arm_lag(s)?,
        };
        let (latency, latency_source) = match (args.latency.as_deref(), scene.latency) {
            (Some(s), _) => (parse_latency(s)?, s.to_string()),
            (None, Some(name)) => (
                LatencyModel::measured(name).with_context(|| format!("--scene {}", args.scene))?,
                name.to_string(),
            ),
            (None, None) => (LatencyModel::Fixed(tick_work), "config".to_string()),
        };
        Ok(Self {
            arm_lag,
            latency,
            latency_source,
        })
    }

    /// The JSON fields `arm_lag` and `latency`.
    pub(crate) fn json(&self) -> Value {
        json!({
            "arm_lag": self.arm_lag.map(|l| json!({
                "model": "first order plus dead time (assumed Gen3 twist response unless overridden)",
                "dead_time_ms": l.dead_time.as_secs_f64() * 1e3,
                "tau_ms": l.tau.as_secs_f64() * 1e3,
            })),
            "latency": {
                "source": self.latency_source,
                "kind": match self.latency {
                    LatencyModel::Fixed(_) => "fixed",
                    LatencyModel::Empirical { .. } => "empirical",
                },
                "samples": match &self.latency {
                    LatencyModel::Fixed(_) => 1,
                    LatencyModel::Empirical { samples_ns } => samples_ns.len(),
                },
                "mean_ms": self.latency.mean_ns() * 1e-6,
                "p50_ms": self.latency.quantile_ns(0.5) as f64 * 1e-6,
                "p99_ms": self.latency.quantile_ns(0.99) as f64 * 1e-6,
            },
        })
    }

    /// One line: `arm lag 40 ms dead time + 50 ms time constant; latency tract (...)`.
    pub(crate) fn describe(&self) -> String {
        let lag = match self.arm_lag {
            None => "perfect arm".to_string(),
            Some(l) => format!(
                "arm lag {:.0} ms dead time + {:.0} ms time constant",
                l.dead_time.as_secs_f64() * 1e3,
                l.tau.as_secs_f64() * 1e3
            ),
        };
        let lat = match &self.latency {
            LatencyModel::Fixed(d) => format!("tick work fixed {:.1} ms", d.as_secs_f64() * 1e3),
            LatencyModel::Empirical { samples_ns } => format!(
                "tick work drawn from {} ({} samples: mean {:.1} ms, median {:.1} ms, p99 {:.1} ms)",
                self.latency_source,
                samples_ns.len(),
                self.latency.mean_ns() * 1e-6,
                self.latency.quantile_ns(0.5) as f64 * 1e-6,
                self.latency.quantile_ns(0.99) as f64 * 1e-6
            ),
        };
        format!("{lag}; {lat}")
    }

    /// The actuation delay the trial adds to a decision, ms: the arm lag's dead time plus its
    /// time constant (a first-order-plus-dead-time response's mean delay to a step) plus the
    /// latency model's mean tick work when the scene or `--latency` chose one (the
    /// configuration's fixed `virtual.tick_work_ms` counts as none: `default` adds no delay).
    pub(crate) fn actuation_delay_ms(&self) -> f64 {
        let lag = self
            .arm_lag
            .map_or(0.0, |l| (l.dead_time + l.tau).as_secs_f64() * 1e3);
        let work = if self.latency_source == "config" {
            0.0
        } else {
            self.latency.mean_ns() * 1e-6
        };
        lag + work
    }
}

/// The expert `--expert` runs: the reactive rule with `--expert-react`, else the anticipating
/// expert allowing for `--expert-delay-ms` (default: `delays`' actuation delay) and aiming at
/// `--expert-target` (default: on a one-press scene the centre of the success window; a window
/// rule keeps the default target 0.95). `None` without `--expert`.
pub(crate) fn expert_config(
    args: &WaterArgs,
    scene: &SceneConfig,
    delays: &Delays,
) -> Result<Option<ExpertConfig>> {
    if !args.expert {
        return Ok(None);
    }
    if let Some(l) = args.expert_react {
        if !(l.is_finite() && l > 0.0 && l <= 1.0) {
            bail!("--expert-react {l}: must be a level in (0, 1]");
        }
        return Ok(Some(ExpertConfig::reactive(l)));
    }
    let delay_ms = match args.expert_delay_ms {
        Some(ms) if !(ms.is_finite() && (0.0..=1000.0).contains(&ms)) => {
            bail!("--expert-delay-ms {ms}: must be in [0, 1000] ms")
        }
        Some(ms) => ms,
        None => delays.actuation_delay_ms(),
    };
    let mut e = ExpertConfig {
        actuation_delay_s: delay_ms * 1e-3,
        ..ExpertConfig::default()
    };
    if let Some(l) = args.expert_target {
        e.release = ReleaseRule::Anticipate { target_level: l };
    } else if scene.success_rule == SuccessRule::OnePress {
        e.release = ReleaseRule::Anticipate {
            target_level: 0.5 * (scene.success_level.min + scene.success_level.max),
        };
    }
    e.validate().context("--expert")?;
    Ok(Some(e))
}

/// `--arm-lag-ms D,TAU` (ms each), or `none`/`off`.
fn parse_arm_lag(s: &str) -> Result<Option<ArmLag>> {
    if matches!(s, "none" | "off") {
        return Ok(None);
    }
    let ms = |v: &str| -> Result<Duration> {
        let x: f64 = v
            .trim()
            .parse()
            .with_context(|| format!("--arm-lag-ms {s}: {v:?} is not a number of ms"))?;
        if !(x.is_finite() && (0.0..=1000.0).contains(&x)) {
            bail!("--arm-lag-ms {s}: {x} ms must be in [0, 1000]");
        }
        Ok(Duration::from_secs_f64(x * 1e-3))
    };
    let Some((d, tau)) = s.split_once(',') else {
        bail!("--arm-lag-ms {s}: expected D,TAU (dead time and time constant, ms), or none");
    };
    let lag = ArmLag {
        dead_time: ms(d)?,
        tau: ms(tau)?,
    };
    lag.validate()
        .with_context(|| format!("--arm-lag-ms {s}"))?;
    Ok(Some(lag))
}

/// `--latency fixed:MS` or the name of a measured distribution (`tract`).
fn parse_latency(s: &str) -> Result<LatencyModel> {
    if let Some(v) = s.strip_prefix("fixed:") {
        let x: f64 = v
            .parse()
            .with_context(|| format!("--latency {s}: {v:?} is not a number of ms"))?;
        if !(x.is_finite() && (0.0..=10_000.0).contains(&x)) {
            bail!("--latency {s}: {x} ms must be in [0, 10000]");
        }
        return Ok(LatencyModel::Fixed(Duration::from_secs_f64(x * 1e-3)));
    }
    LatencyModel::measured(s).with_context(|| format!("--latency {s} (or fixed:MS)"))
}

/// `--list-scenes`: each scene's name, summary, ranges, delays and models.
fn list_scenes(args: &WaterArgs, tick_work: Duration) -> Result<()> {
    let base = serde_json::to_value(SceneConfig::default())?;
    for s in eval_scenes() {
        println!("{}: {}", s.preset.name, s.preset.summary);
        let v = serde_json::to_value(&s.preset.config)?;
        if let Some(Value::Object(r)) = v.get("ranges") {
            let parts: Vec<String> = r
                .iter()
                .map(|(k, v)| format!("{k} {}", fmt_range(v)))
                .collect();
            println!("  ranges: {}", parts.join(", "));
        }
        if let (Value::Object(cfg), Value::Object(def)) = (&v, &base) {
            let other: Vec<String> = cfg
                .iter()
                .filter(|(k, v)| *k != "ranges" && def.get(*k) != Some(*v))
                .map(|(k, v)| format!("{k} {v}"))
                .collect();
            if !other.is_empty() {
                println!("  differs from default in: {}", other.join(", "));
            }
        }
        let scene_args = WaterArgs {
            scene: s.preset.name.to_string(),
            arm_lag_ms: None,
            latency: None,
            ..args.clone()
        };
        println!(
            "  delays: {}",
            Delays::new(&scene_args, &s, tick_work)?.describe()
        );
        println!("  models: {} (--baseline: {})", s.models, s.baseline_models);
    }
    Ok(())
}

/// A range `{min, max}` as `min..max` (or the value when fixed), anything else as JSON.
fn fmt_range(v: &Value) -> String {
    match (
        v.get("min").and_then(Value::as_f64),
        v.get("max").and_then(Value::as_f64),
    ) {
        (Some(a), Some(b)) if a == b => format!("{a}"),
        (Some(a), Some(b)) => format!("{a}..{b}"),
        _ => v.to_string(),
    }
}

/// `awm eval water` options.
#[derive(clap::Args, Debug, Clone)]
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
    /// With --expert: the actuation delay the anticipating expert allows for, ms (its rollout
    /// starts the retract that much after the decision: awm_water::ExpertConfig::
    /// actuation_delay_s). Default: the delays the trial adds — the arm lag's dead time plus
    /// its time constant, plus the mean of a --latency / scene latency model (0 on a scene
    /// without delays). 0: the naive expert, whose retract acts at once
    #[arg(long, value_name = "MS", requires = "expert")]
    pub expert_delay_ms: Option<f64>,
    /// With --expert: the level the anticipating expert aims to stop at. Default: the centre
    /// of the success window on a one-press scene (hard: 0.94), else 0.95
    #[arg(
        long,
        value_name = "LEVEL",
        requires = "expert",
        conflicts_with = "expert_react"
    )]
    pub expert_target: Option<f64>,
    /// The scene preset (--list-scenes prints them): awm-water's scene variants with the
    /// delays the evaluation adds. `default` is today's scene with no delays; `hard` adds the
    /// arm lag and the measured inference latency of tract, and its default models are
    /// onnx/models/water-hard (--baseline: onnx/models/water-hard-baseline)
    #[arg(long, default_value = "default", value_name = "NAME")]
    pub scene: String,
    /// Print every --scene with its summary, ranges, delays and default models, and exit
    #[arg(long)]
    pub list_scenes: bool,
    /// The arm's twist response, overriding the scene's: dead time and first-order time
    /// constant, ms (`40,50`), or `none` (a perfect arm). Virtual time only
    #[arg(long, value_name = "D,TAU")]
    pub arm_lag_ms: Option<String>,
    /// The simulated inference latency of each model tick, overriding the scene's: `fixed:MS`
    /// or a measured distribution drawn per tick (`tract`: tasks/data/latency-tract.json).
    /// Virtual time only
    #[arg(long, value_name = "fixed:MS|NAME")]
    pub latency: Option<String>,
    /// Write the measured work of every tick that ran the models (the sense, vision,
    /// inference, plan and other stages of its telemetry, wall clock) to FILE as a latency
    /// file (the format of tasks/data/latency-*.json; how it was measured goes with it)
    #[arg(long, value_name = "FILE", hide = true)]
    pub latency_out: Option<PathBuf>,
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
    let scene = eval_scene(&args.scene)?;
    let dir = match (&args.models, args.baseline) {
        (Some(m), _) => locate(m),
        (None, true) => {
            let d = workspace_root().join(scene.baseline_models);
            if !d.is_dir() {
                bail!(
                    "--baseline: the baseline models {} of --scene {} do not exist (train them: onnx/python/train_water.py), or name a folder with --models",
                    d.display(),
                    args.scene
                );
            }
            d
        }
        (None, false) if scene.models != WATER_MODELS => {
            let d = workspace_root().join(scene.models);
            if !d.is_dir() {
                bail!(
                    "--scene {}: its models {} do not exist (train them: onnx/python/train_water.py), or name a folder with --models",
                    args.scene,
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
        // The one-press rule's failures (`--scene` presets with it, e.g. `hard`).
        Status::Failed(Failure::SecondPress) => "second-press",
        Status::Failed(Failure::OutsideWindow) => "outside-window",
        // Undecided at the end of the run counts as the time limit.
        Status::Failed(Failure::TimeLimit) | Status::Running => "time-limit",
    }
}

/// The scene configuration of `args` (`--scene`, `--time-limit`).
pub(crate) fn scene_config(args: &WaterArgs) -> Result<SceneConfig> {
    let mut scene_cfg = eval_scene(&args.scene)?.preset.config;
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
    let scene = eval_scene(&args.scene)?;
    if args.real_time {
        if args.relabel.is_some() {
            bail!("--relabel: virtual time only (not with --real-time)");
        }
        if args.expert {
            bail!("--expert: virtual time only (not with --real-time)");
        }
        if args.scene != "default" || args.arm_lag_ms.is_some() || args.latency.is_some() {
            bail!(
                "--scene, --arm-lag-ms, --latency: virtual time only (not with --real-time, whose scene process runs the default scene and whose delays are real)"
            );
        }
        if args.latency_out.is_some() {
            bail!("--latency-out: virtual time only (not with --real-time)");
        }
        return crate::eval_rt::run(&args);
    }
    let wall0 = Instant::now();
    let mut cfg = match &args.config {
        Some(p) => DaemonConfig::load(p)?,
        None => DaemonConfig::embedded_default()?,
    };
    let tick_work = Duration::from_secs_f64(cfg.virtual_time.tick_work_ms * 1e-3);
    if args.list_scenes {
        return list_scenes(&args, tick_work);
    }
    let delays = Delays::new(&args, &scene, tick_work)?;
    let dir = model_dir(&args)?;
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
    let expert = expert_config(&args, &scene_cfg, &delays)?;
    let wopts = WaterWorldOptions {
        camera_size: (side, side),
        camera_period: Duration::from_millis(cfg.control.period_ms),
        latency: delays.latency.clone(),
        seed: 0,
        arm_lag: delays.arm_lag,
        expert_chunks: expert,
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
        measure: args.latency_out.is_some(),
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
    let mut measured_ns: Vec<u64> = Vec::new();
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
                measured_ns.append(&mut t.measured_ns);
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
    if let Some(path) = &args.latency_out {
        write_latency(path, &args, &cfg, &dir, &measured_ns)?;
    }
    let wall = wall0.elapsed().as_secs_f64();
    let mut extra = json!({
        "expert": args.expert,
        "expert_react": args.expert_react,
        // The anticipating expert's actuation delay and target (null: no --expert, or the
        // reactive rule).
        "expert_delay_ms": expert
            .filter(|e| matches!(e.release, ReleaseRule::Anticipate { .. }))
            .map(|e| e.actuation_delay_s * 1e3),
        "expert_target_level": expert.and_then(|e| match e.release {
            ReleaseRule::Anticipate { target_level } => Some(target_level),
            ReleaseRule::React { .. } => None,
        }),
        "engine": cfg.pipeline.engine.engine.name(),
        "scene": args.scene,
    });
    if let (Value::Object(dst), Value::Object(src)) = (&mut extra, delays.json()) {
        dst.extend(src);
    }
    let summary = Summary {
        args: &args,
        models: &dir,
        calib: cfg.audio.calib.as_deref(),
        time_limit_s: scene_cfg.time_limit_s,
        jobs,
        camera_size: side,
        extra,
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
    /// `--latency-out`: keep each model tick's measured work.
    measure: bool,
}

impl TrialSetup<'_> {
    /// Runs the scene episode of `seed` with the models' noise seeded by `seed` too.
    fn run(&self, runner: &mut VirtualRunner, i: usize, seed: u64) -> Result<Trial> {
        let scene =
            Scene::new(self.scene, seed).with_context(|| format!("scene of seed {seed}"))?;
        let fill_rate = scene.params().fill_rate_per_s();
        let world = WaterWorld::new(
            scene,
            WaterWorldOptions {
                seed,
                ..self.world.clone()
            },
        )?;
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
        let mut t = Trial {
            relabelled,
            ..eval_report::trial(&scene, &counts)
        };
        // The simulated work of the model ticks (the latency model's draws).
        let work_ms: Vec<f64> = report
            .ticks
            .iter()
            .filter(|t| t.outcome.ran_pipeline())
            .map(|t| t.end.0.saturating_sub(t.deadline.0) as f64 * 1e-6)
            .collect();
        t.json["tick_work_mean_ms"] =
            json!(work_ms.iter().sum::<f64>() / work_ms.len().max(1) as f64);
        t.json["tick_work_max_ms"] = json!(work_ms.iter().copied().fold(0.0, f64::max));
        if self.measure {
            // Each model tick's measured work (wall clock): what the real loop spends between
            // its deadline and the chunk's handoff; the audio front end runs on its own thread
            // in real time, the streamer's stages are not the tick's.
            use awm_ipc::stage;
            t.measured_ns = report
                .telemetry
                .iter()
                .filter(|m| m.outcome == 0)
                .map(|m| {
                    [
                        stage::SENSE,
                        stage::VISION,
                        stage::INFER,
                        stage::PLAN,
                        stage::OTHER,
                    ]
                    .iter()
                    .map(|&i| m.stage_ns[i])
                    .sum()
                })
                .collect();
        }
        Ok(t)
    }
}

/// `--latency-out FILE`: the measured work of the model ticks as a latency file.
fn write_latency(
    path: &Path,
    args: &WaterArgs,
    cfg: &DaemonConfig,
    models: &Path,
    samples_ns: &[u64],
) -> Result<()> {
    if samples_ns.is_empty() {
        bail!("--latency-out: no tick ran the models");
    }
    let m = LatencyModel::Empirical {
        samples_ns: samples_ns.to_vec(),
    };
    let cpus = std::thread::available_parallelism().map_or(0, |n| n.get());
    // The machine's load when the run ended (other processes lengthen the wall-clock work).
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let v = json!({
        "format": "awm-latency",
        "version": 1,
        "engine": cfg.pipeline.engine.engine.name(),
        "what": "wall-clock work of every tick that ran the models (telemetry stages sense + vision + infer + plan + other; not the audio front end, which has its own thread in real time, nor the streamer's stages), from awm eval water in virtual time",
        "command": std::env::args().collect::<Vec<_>>(),
        "models": models.display().to_string(),
        "trials": args.trials,
        "seed": args.seed,
        "cpus": cpus,
        "loadavg_at_end": load.trim(),
        "build": if cfg!(debug_assertions) { "dev" } else { "release" },
        "mean_ms": m.mean_ns() * 1e-6,
        "p50_ms": m.quantile_ns(0.5) as f64 * 1e-6,
        "p90_ms": m.quantile_ns(0.9) as f64 * 1e-6,
        "p99_ms": m.quantile_ns(0.99) as f64 * 1e-6,
        "max_ms": m.quantile_ns(1.0) as f64 * 1e-6,
        "samples_ns": samples_ns,
    });
    std::fs::write(path, format!("{v}\n")).with_context(|| format!("writing {}", path.display()))
}
