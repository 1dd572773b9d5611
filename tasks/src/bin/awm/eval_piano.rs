//! `awm eval piano`: one episode of a RoboPianist song through the daemon's piano profile
//! (`awm_tasks::piano`) in virtual time: the MIDI front end and the lookahead in this process,
//! the simulator (`midi/python/sim_server.py`) in its own, over iceoryx2 in lock step. Prints
//! RoboPianist's own key-press F1, precision and recall. See midi/README.md, "Evaluation".

use std::path::PathBuf;

use anyhow::{Context, Result};
use awm_daemon::config::workspace_root;
use awm_ipc::IpcSettings;
use awm_onnx::{EngineConfig, EngineKind};
use awm_tasks::piano::{
    EpisodeOptions, Hand, Lookahead, MidiIn, PolicySpec, SimSpec, run_real_time, run_virtual,
};
use serde_json::json;

/// The bundled MIDI world model.
const MIDI_MODEL: &str = "onnx/models/midi/midi_world_model.onnx";

/// `awm eval piano` options.
#[derive(clap::Args, Debug)]
pub struct PianoArgs {
    /// The song: twinkle (Twinkle Twinkle, RoboPianist's TwinkleTwinkleRousseau) or nocturne
    /// (Chopin's Nocturne Op. 9 No. 2, NocturneRousseau).
    #[arg(long, value_parser = ["twinkle", "nocturne"])]
    pub song: String,
    /// Where the policy's lookahead comes from: the song itself (groundtruth), the MIDI world
    /// model's generated notes (worldmodel), nowhere (none), or `all`: the three, one episode
    /// each on the same seed, in one run (with --json, one object holding the three and the
    /// share of the none → groundtruth F1 gap the world model closes).
    #[arg(long, default_value = "groundtruth")]
    pub lookahead: LookaheadArg,
    /// Lookahead rows (50 ms control steps), at most 128 (6.4 s). With --actor the actor's own
    /// future goal rows set it (its awm.obs_layout). Default 20 (1 s), the scripted pianist's
    /// (midi/README.md, "Scripted policy and F1").
    #[arg(long, default_value_t = 20)]
    pub horizon: usize,
    /// The policy: scripted (the scripted pianist beside the simulator; it is not a trained SAC
    /// agent) or an imported actor graph (--actor FILE, the contract's piano_actor).
    #[arg(long, value_name = "FILE")]
    pub actor: Option<PathBuf>,
    /// The MIDI world model (default: the bundled onnx/models/midi/midi_world_model.onnx).
    #[arg(long, value_name = "FILE")]
    pub world_model: Option<PathBuf>,
    /// Episode seed (the simulator's).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// End the episode after N steps (default: the whole song).
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// Seconds the simulator may take to answer one step before the episode is stopped.
    #[arg(long, default_value_t = 10.0)]
    pub step_timeout: f64,
    /// The engine that runs the graphs: tract (built in) or onnxruntime (ORT_DYLIB_PATH).
    #[arg(long, value_parser = ["tract", "onnxruntime", "ort"], default_value = "tract")]
    pub engine: String,
    /// Print exactly one JSON object (f1, precision, recall and the run's facts).
    #[arg(long)]
    pub json: bool,
    /// Run in real time, one step per 50 ms of wall time (20 Hz), instead of virtual time.
    #[arg(long)]
    pub real_time: bool,
    /// Hear the partner through the live MIDI path and let the world model predict from what was
    /// heard (steps 0 … t−1 at step t): `replay` plays the song's file into the live input (the
    /// mock keyboard; in real time on the wall clock), `port:NAME` reads the first MIDI input port
    /// whose name contains NAME (ALSA sequencer; needs --real-time). Needs --lookahead worldmodel.
    #[arg(long, value_name = "replay|port:NAME")]
    pub midi_in: Option<MidiIn>,
    /// The duet: the robot plays this hand's part (left or right; RoboPianist's fingering says
    /// which notes are whose) and its partner the other hand's, heard through the live MIDI path
    /// (--midi-in; default replay, the mock keyboard). The world model predicts from both parts'
    /// past and the robot's lookahead keeps its own part's keys; goals and F1 are the robot's
    /// part alone.
    #[arg(long, value_name = "left|right")]
    pub duet: Option<Hand>,
    /// A fault for the simulator to act out (tests): stall@N, die@N or raise@N.
    #[arg(long, hide = true)]
    pub sim_fault: Option<String>,
}

/// `--lookahead`: one source, or all three.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LookaheadArg {
    /// One episode with this source.
    One(Lookahead),
    /// Ground truth, world model and none, in that order.
    All,
}

impl std::str::FromStr for LookaheadArg {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "all" {
            return Ok(LookaheadArg::All);
        }
        s.parse::<Lookahead>()
            .map(LookaheadArg::One)
            .map_err(|e| format!("{e}, or all"))
    }
}

/// The share of the gap between no lookahead and ground-truth lookahead that the world model's
/// lookahead closes: `(wm − none) / (gt − none)`; `None` where the gap is 0 (undefined).
pub fn gap_closed(groundtruth: f64, worldmodel: f64, none: f64) -> Option<f64> {
    let gap = groundtruth - none;
    (gap != 0.0).then(|| (worldmodel - none) / gap)
}

pub fn run(args: PianoArgs) -> Result<()> {
    let which: Vec<Lookahead> = match args.lookahead {
        LookaheadArg::One(l) => vec![l],
        LookaheadArg::All => vec![
            Lookahead::GroundTruth,
            Lookahead::WorldModel,
            Lookahead::None,
        ],
    };
    if args.midi_in.is_some() && !which.contains(&Lookahead::WorldModel) {
        anyhow::bail!("--midi-in needs --lookahead worldmodel (or all)");
    }
    let mut runs = Vec::with_capacity(which.len());
    for lookahead in which {
        let v = run_one(&args, lookahead)?;
        runs.push((lookahead, v));
    }
    if args.json {
        if let [(_, v)] = runs.as_slice() {
            println!("{v}");
        } else {
            let f1 = |l: Lookahead| {
                runs.iter()
                    .find(|(k, _)| *k == l)
                    .and_then(|(_, v)| v["f1"].as_f64())
                    .unwrap_or(f64::NAN)
            };
            let closed = gap_closed(
                f1(Lookahead::GroundTruth),
                f1(Lookahead::WorldModel),
                f1(Lookahead::None),
            );
            let mut by = serde_json::Map::new();
            for (l, v) in &runs {
                by.insert(l.name().to_string(), v.clone());
            }
            let v = json!({
                "song": args.song,
                "lookahead": "all",
                "horizon": runs[0].1["horizon"],
                "seed": args.seed,
                "policy": runs[0].1["policy"],
                "part": args.duet.map_or("both", Hand::name),
                "f1": {
                    "groundtruth": f1(Lookahead::GroundTruth),
                    "worldmodel": f1(Lookahead::WorldModel),
                    "none": f1(Lookahead::None),
                },
                "gap_closed": closed,
                "runs": by,
            });
            println!("{v}");
        }
    } else if runs.len() > 1 {
        let f1 = |l: Lookahead| {
            runs.iter()
                .find(|(k, _)| *k == l)
                .and_then(|(_, v)| v["f1"].as_f64())
                .unwrap_or(f64::NAN)
        };
        let (g, w, n) = (
            f1(Lookahead::GroundTruth),
            f1(Lookahead::WorldModel),
            f1(Lookahead::None),
        );
        match gap_closed(g, w, n) {
            Some(c) => println!(
                "f1: groundtruth {g:.4}  worldmodel {w:.4}  none {n:.4}; the world model closes {:.0} % of the none → groundtruth gap",
                c * 100.0
            ),
            None => println!(
                "f1: groundtruth {g:.4}  worldmodel {w:.4}  none {n:.4}; no gap between none and groundtruth"
            ),
        }
    }
    Ok(())
}

/// One episode; prints the human summary unless `--json`, and returns the JSON object.
fn run_one(args: &PianoArgs, lookahead: Lookahead) -> Result<serde_json::Value> {
    let root = workspace_root();
    let ns = format!("awm_piano_{}_{}", std::process::id(), lookahead.name());
    let ipc = IpcSettings::new(crate::eval_rt::ipc_root()?, ns);
    let mut sim = SimSpec::new(&root, &args.song, ipc);
    sim.seed = args.seed;
    sim.max_steps = args.max_steps;
    sim.fault = args.sim_fault.clone();
    if !(args.step_timeout.is_finite() && args.step_timeout > 0.0) {
        anyhow::bail!(
            "--step-timeout must be > 0 seconds, got {}",
            args.step_timeout
        );
    }
    sim.step_timeout = std::time::Duration::from_secs_f64(args.step_timeout);
    let engine = EngineConfig {
        engine: if args.engine == "tract" {
            EngineKind::Tract
        } else {
            EngineKind::OnnxRuntime
        },
        ..EngineConfig::default()
    };
    let opts = EpisodeOptions {
        sim,
        lookahead,
        horizon: args.horizon,
        policy: match &args.actor {
            Some(p) => PolicySpec::Actor(p.clone()),
            None => PolicySpec::Scripted,
        },
        world_model: args
            .world_model
            .clone()
            .unwrap_or_else(|| root.join(MIDI_MODEL)),
        engine,
        midi_in: if lookahead == Lookahead::WorldModel {
            args.midi_in.clone()
        } else {
            None
        },
        duet: args.duet,
    };
    let run = if args.real_time {
        run_real_time
    } else {
        run_virtual
    };
    let r = run(&opts).with_context(|| {
        format!(
            "awm eval piano --song {} --lookahead {}",
            args.song,
            lookahead.name()
        )
    })?;
    let policy = match &args.actor {
        Some(p) => format!("actor {}", p.display()),
        None => "scripted".to_string(),
    };
    let v = json!({
        "song": args.song,
        "lookahead": lookahead.name(),
        "horizon": r.horizon,
        "policy": policy,
        "part": args.duet.map_or("both", Hand::name),
        "f1": r.f1,
        "precision": r.precision,
        "recall": r.recall,
        "steps": r.steps,
        "song_steps": r.song_steps,
        "reward": r.reward,
        "real_time": args.real_time,
        "missed_periods": r.missed_periods,
        "goal_mismatches": r.goal_mismatches,
        "clipped_actions": r.clipped,
        "step_us": {"p50": r.step_ns.p50 as f64 / 1e3, "p99": r.step_ns.p99 as f64 / 1e3, "max": r.step_ns.max as f64 / 1e3},
        "lookahead_us": {"p50": r.lookahead_ns.p50 as f64 / 1e3, "p99": r.lookahead_ns.p99 as f64 / 1e3, "max": r.lookahead_ns.max as f64 / 1e3},
        "wall_s": r.wall.as_secs_f64(),
        "midi_in": r.live.map(|l| json!({
            "source": match &args.midi_in {
                Some(MidiIn::Port(p)) => format!("port:{p}"),
                _ => "replay".to_string(),
            },
            "steps_heard": l.roll.steps,
            "events": l.roll.events,
            "late_events": l.roll.late,
            "received": l.input.received,
            "dropped_queue_full": l.input.dropped_full,
            "skipped": l.input.unused + l.input.out_of_range + l.input.malformed,
            "steps_differing_from_song": l.differs_from_song,
        })),
    });
    if !args.json {
        println!(
            "{} ({} lookahead, horizon {}, policy {policy}): {} of {} steps",
            args.song,
            lookahead.name(),
            r.horizon,
            r.steps,
            r.song_steps
        );
        println!(
            "f1 {:.4}  precision {:.4}  recall {:.4}  (RoboPianist's key-press metrics)",
            r.f1, r.precision, r.recall
        );
        println!(
            "step p50 {:.2} ms p99 {:.2} ms max {:.2} ms; lookahead p50 {:.3} ms p99 {:.3} ms; wall {:.1} s",
            r.step_ns.p50 as f64 / 1e6,
            r.step_ns.p99 as f64 / 1e6,
            r.step_ns.max as f64 / 1e6,
            r.lookahead_ns.p50 as f64 / 1e6,
            r.lookahead_ns.p99 as f64 / 1e6,
            r.wall.as_secs_f64()
        );
        if let Some(l) = r.live {
            println!(
                "midi in: {} steps heard, {} events ({} late), {} dropped (queue full), {} skipped; \
                 {} steps differ from the song's roll",
                l.roll.steps,
                l.roll.events,
                l.roll.late,
                l.input.dropped_full,
                l.input.unused + l.input.out_of_range + l.input.malformed,
                l.differs_from_song
            );
        }
        if r.goal_mismatches > 0 {
            println!(
                "warning: {} steps where the simulator's goal differed from the daemon's front end",
                r.goal_mismatches
            );
        }
    }
    Ok(v)
}
