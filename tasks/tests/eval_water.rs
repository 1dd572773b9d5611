//! `awm eval water` and its world (`awm_tasks::water::WaterWorld`).
//!
//! * the world: driven by the scripted expert through its `World` calls (tool- and base-frame
//!   commands), the episode succeeds and `finished()` turns true; its audio is the scene's;
//! * the binary, on the bundled random-weight models, 1–2 trials of a few seconds: the same seed
//!   gives the same JSON bit for bit (and a trial's result does not depend on its position in
//!   the run), another seed differs, the JSON has its fields, the text report has its lines,
//!   `--baseline` uses the baseline folder (or fails naming it), a bad `--models` is a clear
//!   error.
//!
//! Nothing here asserts timing.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use awm_core::{Timestamp, Twist};
use awm_daemon::virtual_time::World;
use awm_ipc::{Frame, TwistCommand};
use awm_tasks::water::{WaterWorld, WaterWorldOptions, sample_of};
use awm_water::{Expert, ExpertConfig, Scene, SceneConfig, Status};
use serde_json::Value;

/// The scene presets and the delays (`scenes.rs`), in this test binary to share its helpers.
#[path = "eval_water/scenes.rs"]
mod scenes;

const AWM: &str = env!("CARGO_BIN_EXE_awm");

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn realtime() -> PathBuf {
    root().join("onnx/models/realtime")
}

/// `awm eval water ARGS`, with `--time-limit 2` unless ARGS set one.
fn eval(args: &[&str]) -> Output {
    let limit: &[&str] = if args.iter().any(|a| a.starts_with("--time-limit")) {
        &[]
    } else {
        &["--time-limit", "2"]
    };
    Command::new(AWM)
        .args(["eval", "water"])
        .args(limit)
        .args(args)
        .current_dir(root())
        .output()
        .unwrap()
}

fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "awm eval failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout.clone()).unwrap()
}

fn json(stdout: &str) -> Value {
    assert_eq!(stdout.lines().count(), 1, "one JSON object: {stdout}");
    serde_json::from_str(stdout).unwrap()
}

/// Drives `world` like the runner does (audio to each 50 ms deadline, then per 25 ms cycle the
/// arm state and a command) with the expert's twists, in `frame`.
fn drive_with_expert(world: &mut WaterWorld, frame: Frame) -> Vec<f32> {
    let mut expert = Expert::new(ExpertConfig::default(), world.scene().physics()).unwrap();
    let mut audio = Vec::new();
    let mut block = [0f32; 441];
    let mut cycle = 0u64;
    for tick in 1..=800u64 {
        if world.finished() {
            break;
        }
        let deadline = tick * 50_000_000;
        while sample_of(Timestamp(deadline)) >= audio.len() as u64 + 441 {
            world.audio(audio.len() as u64, &mut block).unwrap();
            audio.extend_from_slice(&block);
        }
        let mut rgb = vec![0u8; 112 * 112 * 3];
        world.camera(tick, Timestamp(deadline), &mut rgb).unwrap();
        while (cycle + 1) * 25_000_000 < deadline + 50_000_000 {
            cycle += 1;
            let t = Timestamp(cycle * 25_000_000);
            let s = world.arm_state(t).unwrap();
            let tw = expert.act(world.scene().physics());
            let tw = match frame {
                Frame::Tool => tw.rotated_inv(s.orientation),
                Frame::Base => tw,
            };
            world.command(&TwistCommand::new(t, cycle, frame, tw.linear, tw.angular));
        }
    }
    assert!(world.error().is_none(), "{:?}", world.error());
    audio
}

#[test]
fn the_expert_succeeds_through_the_world_in_both_frames() {
    for frame in [Frame::Tool, Frame::Base] {
        for seed in [3u64, 10_001] {
            let scene = Scene::new(&SceneConfig::default(), seed).unwrap();
            let mut world = WaterWorld::new(scene, WaterWorldOptions::default()).unwrap();
            let audio = drive_with_expert(&mut world, frame);
            assert!(world.finished());
            let o = world.scene().outcome();
            assert_eq!(o.status, Status::Success, "seed {seed} {frame:?}: {o:?}");
            let l = o.final_level;
            assert!((0.9..=1.0).contains(&l), "{l}");
            // The microphone is the scene's own audio: a scene stepped the same way (the world
            // steps on sample boundaries only) gives the same samples.
            let mut again = Scene::new(&SceneConfig::default(), seed).unwrap();
            let mut direct = vec![0f32; 441];
            again
                .step_samples(441, awm_water::ToolCommand::Twist(Twist::ZERO))
                .unwrap();
            again.audio(&mut direct).unwrap();
            assert_eq!(direct, audio[..441], "the first, motionless 10 ms");
        }
    }
}

#[test]
fn the_world_refuses_bad_options_and_reading_ahead() {
    let scene = Scene::new(&SceneConfig::default(), 1).unwrap();
    let bad = WaterWorldOptions {
        camera_size: (4, 4),
        ..WaterWorldOptions::default()
    };
    assert!(WaterWorld::new(scene.clone(), bad).is_err());
    let mut w = WaterWorld::new(scene, WaterWorldOptions::default()).unwrap();
    let mut b = [0f32; 441];
    let e = w.audio(441, &mut b).unwrap_err();
    assert!(e.to_string().contains("sample 441"), "{e}");
    w.audio(0, &mut b).unwrap();
    assert_eq!(w.scene().sample(), 441);
}

#[test]
fn the_same_seed_gives_the_same_json_and_another_seed_differs() {
    let models = realtime();
    let m = models.to_str().unwrap();
    let args = ["--trials", "2", "--seed", "5", "--json", "--models", m];
    let a = ok(&eval(&args));
    let b = ok(&eval(&args));
    assert_eq!(a, b, "same seed, same JSON, bit for bit");
    let v = json(&a);
    assert_eq!(v["trials"], 2);
    assert!(v["successes"].as_u64().unwrap() <= 2);
    assert_eq!(v["baseline"], false);
    assert_eq!(v["seed"], 5);
    assert!(v["models"].as_str().unwrap().ends_with("realtime"), "{v}");
    let per = v["per_trial"].as_array().unwrap();
    assert_eq!(per.len(), 2);
    for (i, t) in per.iter().enumerate() {
        assert_eq!(t["seed"], 5 + i as u64);
        assert!(
            ["success", "overflow", "time-limit"].contains(&t["status"].as_str().unwrap()),
            "{t}"
        );
        assert!(t["final_level"].is_f64());
        assert!(
            t["model_ticks"].as_u64().unwrap() > 0,
            "the models ran: {t}"
        );
        assert!(t.get("level_at_release").is_some());
    }
    // Trial 1 of seed 5 is the episode of seed 6: the same when it runs first.
    let c = json(&ok(&eval(&[
        "--trials", "1", "--seed", "6", "--json", "--models", m,
    ])));
    assert_eq!(c["per_trial"][0]["seed"], 6);
    let strip = |t: &Value| {
        let mut t = t.clone();
        t["trial"] = Value::Null;
        t
    };
    assert_eq!(strip(&c["per_trial"][0]), strip(&per[1]));
    // Another seed: other episodes, other commands.
    assert_ne!(
        c["per_trial"][0]["commands_fnv1a"],
        per[0]["commands_fnv1a"]
    );
    assert_ne!(c["per_trial"][0]["final_level"], per[0]["final_level"]);
}

#[test]
fn the_text_report_has_a_line_per_trial_and_the_count() {
    let m = realtime();
    let out = ok(&eval(&[
        "--trials",
        "1",
        "--seed",
        "7",
        "--models",
        m.to_str().unwrap(),
    ]));
    let lines: Vec<&str> = out.lines().collect();
    assert!(lines[0].starts_with("trial 0 seed 7: "), "{out}");
    for key in ["level_at_release=", "final_level=", "t_release="] {
        assert!(lines[0].contains(key), "{out}");
    }
    assert!(
        lines.iter().any(|l| l.starts_with("successes ")
            && (l.contains("/1: 0.0 % (95 % Wilson interval 0.0-79.3 %)")
                || l.contains("/1: 100.0 % (95 % Wilson interval 20.7-100.0 %)"))),
        "{out}"
    );
    assert!(lines.iter().any(|l| l.starts_with("wall ")), "{out}");
}

#[test]
fn baseline_uses_the_baseline_folder_or_says_it_is_missing() {
    let dir = root().join("onnx/models/water-baseline");
    let out = eval(&[
        "--trials",
        "1",
        "--json",
        "--baseline",
        "--time-limit",
        "1.5",
    ]);
    if dir.join("manifest.json").is_file() {
        let v = json(&ok(&out));
        assert_eq!(v["baseline"], true);
        assert!(
            v["models"].as_str().unwrap().ends_with("water-baseline"),
            "{v}"
        );
    } else {
        assert!(!out.status.success());
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(
            e.contains("--baseline") && e.contains("water-baseline"),
            "{e}"
        );
    }
    // With an explicit folder it is that folder, marked as the baseline.
    let m = realtime();
    let v = json(&ok(&eval(&[
        "--trials",
        "1",
        "--json",
        "--baseline",
        "--models",
        m.to_str().unwrap(),
    ])));
    assert_eq!(v["baseline"], true);
    assert!(v["models"].as_str().unwrap().ends_with("realtime"));
}

#[test]
fn a_bad_models_folder_is_a_clear_error() {
    let out = eval(&["--trials", "1", "--models", "/nonexistent/awm-models"]);
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        e.contains("/nonexistent/awm-models") && e.contains("not a folder"),
        "{e}"
    );
    let empty = tempfile::tempdir().unwrap();
    let out = eval(&["--trials", "1", "--models", empty.path().to_str().unwrap()]);
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("manifest.json"), "{e}");
    let out = eval(&["--trials", "1", "--time-limit=-1"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--time-limit"));
}

#[test]
fn jobs_run_trials_side_by_side_with_the_same_results() {
    let m = realtime();
    let m = m.to_str().unwrap();
    let run = |jobs: &str| {
        let mut v = json(&ok(&eval(&[
            "--trials", "3", "--seed", "20", "--json", "--models", m, "--jobs", jobs,
        ])));
        assert_eq!(v["jobs"].as_u64().unwrap(), jobs.parse::<u64>().unwrap());
        v["jobs"] = Value::Null;
        v
    };
    let one = run("1");
    let three = run("3");
    assert_eq!(one, three, "the results do not depend on --jobs");
    let seeds: Vec<u64> = one["per_trial"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["seed"].as_u64().unwrap())
        .collect();
    assert_eq!(seeds, [20, 21, 22], "in trial order");
    let out = eval(&["--trials", "1", "--models", m, "--jobs", "0"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--jobs 0"));
}

/// The shape and the data of a little-endian f32 .npy file (as `awm_audio::npy` writes it).
fn read_npy_f32(path: &Path) -> (Vec<usize>, Vec<f32>) {
    let bytes = std::fs::read(path).unwrap();
    assert_eq!(&bytes[..6], b"\x93NUMPY", "{}", path.display());
    let len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = std::str::from_utf8(&bytes[10..10 + len]).unwrap();
    assert!(header.contains("'descr': '<f4'"), "{header}");
    let dims = header.split('(').nth(1).unwrap().split(')').next().unwrap();
    let shape: Vec<usize> = dims
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().unwrap())
        .collect();
    let data: Vec<f32> = bytes[10 + len..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    assert_eq!(
        data.len(),
        shape.iter().product::<usize>(),
        "{}",
        path.display()
    );
    (shape, data)
}

#[test]
fn a_recording_holds_the_trials_spectrograms_predictions_and_timeline() {
    let tmp = tempfile::tempdir().unwrap();
    let m = realtime();
    let rec = tmp.path().join("rec");
    let v = json(&ok(&eval(&[
        "--trials",
        "1",
        "--seed",
        "5",
        "--json",
        "--models",
        m.to_str().unwrap(),
        "--time-limit",
        "3",
        "--record",
        rec.to_str().unwrap(),
        "--record-every",
        "5",
    ])));
    let trial = &v["per_trial"][0];
    let dir = rec.join("trial-000-seed-5");
    // Ground truth: 10 ms frames of the audio the world produced (the run's virtual time).
    let (fshape, features) = read_npy_f32(&dir.join("features.npy"));
    assert_eq!(fshape[1], 128);
    let virtual_s = trial["virtual_s"].as_f64().unwrap();
    let expect = virtual_s * 100.0;
    assert!(
        (fshape[0] as f64) > expect - 10.0 && (fshape[0] as f64) <= expect + 1.0,
        "{} frames for {virtual_s} s",
        fshape[0]
    );
    assert!(
        features
            .iter()
            .all(|x| x.is_finite() && x.abs() <= 1.0 + 1e-6)
    );
    // Predictions: every 5th tick that ran the models, each [256, 128], finite.
    let (pshape, preds) = read_npy_f32(&dir.join("predictions.npy"));
    assert_eq!(&pshape[1..], &[256, 128]);
    assert!(preds.iter().all(|x| x.is_finite()));
    // Decoded on every recorded tick, though the shipped configuration skips the decoder.
    for (k, p) in preds.chunks(256 * 128).enumerate() {
        assert!(p.iter().any(|&x| x != 0.0), "prediction {k} is all zeros");
    }
    let rows: Vec<Vec<f64>> = std::fs::read_to_string(dir.join("predictions.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), pshape[0]);
    let model_ticks = trial["model_ticks"].as_u64().unwrap() as usize;
    assert!(rows.len() >= model_ticks / 5 && rows.len() <= model_ticks.div_ceil(5) + 1);
    for (k, r) in rows.iter().enumerate() {
        assert_eq!(r[0] as usize, k);
        assert_eq!(r[1] as u64 % 5, 0, "tick {}", r[1]);
        assert!(
            (r[2] - r[1] * 0.05).abs() < 1e-3,
            "deadline of tick {}",
            r[1]
        );
        assert!(r[3] as usize <= fshape[0]);
    }
    for w in rows.windows(2) {
        // 5 ticks of 50 ms are 25 frames of 10 ms.
        assert_eq!(w[1][3] - w[0][3], 25.0 * (w[1][1] - w[0][1]) / 5.0);
    }
    // The timeline: one line per published command.
    let timeline = std::fs::read_to_string(dir.join("timeline.csv")).unwrap();
    let mut lines = timeline.lines();
    assert!(
        lines
            .next()
            .unwrap()
            .starts_with("t_s,level,button_pressed,")
    );
    let n = lines.clone().count();
    assert_eq!(n as u64, trial["commands"].as_u64().unwrap());
    let last: Vec<f64> = lines
        .last()
        .unwrap()
        .split(',')
        .map(|x| x.parse().unwrap())
        .collect();
    assert_eq!(last.len(), 13);
    assert!((last[1] - trial["final_level"].as_f64().unwrap()).abs() < 0.01);
    let meta: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("trial.json")).unwrap()).unwrap();
    assert_eq!(meta["seed"], 5);
    assert_eq!(meta["trial"], 0);
    assert!(meta["params"]["bottle_height_m"].is_f64());
    assert_eq!(meta["outcome"]["final_level"], trial["final_level"]);
}

#[test]
fn the_engine_can_be_chosen() {
    let m = realtime();
    let m = m.to_str().unwrap();
    let v = json(&ok(&eval(&[
        "--trials", "1", "--json", "--models", m, "--engine", "tract",
    ])));
    assert_eq!(v["engine"], "tract");
    if std::env::var_os("ORT_DYLIB_PATH").is_some() {
        let o = json(&ok(&eval(&[
            "--trials",
            "1",
            "--json",
            "--models",
            m,
            "--engine",
            "onnxruntime",
        ])));
        assert_eq!(o["engine"], "onnxruntime");
        assert_eq!(o["per_trial"][0]["seed"], v["per_trial"][0]["seed"]);
    } else {
        awm_tests::skip_or_fail(
            "(partial) ORT_DYLIB_PATH is not set: `--engine onnxruntime` NOT tested",
        );
    }
    let bad = eval(&["--trials", "1", "--models", m, "--engine", "cuda"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--engine"));
}

#[test]
fn relabelling_writes_each_trial_as_a_demonstration_and_leaves_the_trials_as_they_were() {
    let tmp = tempfile::tempdir().unwrap();
    let m = realtime();
    let m = m.to_str().unwrap();
    let rel = tmp.path().join("rel");
    let args = [
        "--trials", "2", "--seed", "40", "--json", "--models", m, "--jobs", "2",
    ];
    let plain = json(&ok(&eval(&args)));
    let mut with = args.to_vec();
    with.extend(["--relabel", rel.to_str().unwrap()]);
    let relabelled = json(&ok(&eval(&with)));
    assert_eq!(plain["per_trial"], relabelled["per_trial"]);

    let index: Value =
        serde_json::from_str(&std::fs::read_to_string(rel.join("dataset.json")).unwrap()).unwrap();
    assert_eq!(index["format"], "awm-water-demos");
    assert_eq!(index["tail_s"], 0.0);
    assert_eq!(index["source"]["baseline"], false);
    let eps = index["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), 2);
    for (k, e) in eps.iter().enumerate() {
        let trial = &plain["per_trial"][k];
        assert_eq!(e["seed"], trial["seed"]);
        assert_eq!(
            e["status"].as_str().unwrap().replace('_', "-"),
            trial["status"]
        );
        let dir = rel.join(e["dir"].as_str().unwrap());
        let meta: Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("episode.json")).unwrap())
                .unwrap();
        let t = meta["ticks"].as_u64().unwrap() as usize;
        // A 2 s trial: 40 ticks of 50 ms, two 25 ms streamer cycles each.
        assert_eq!(t, 40);
        assert_eq!(meta["cycles"], 80);
        assert_eq!(meta["outcome"]["final_level"], trial["final_level"]);
        let (ashape, actions) = read_npy_f32(&dir.join("actions.npy"));
        let (pshape, plans) = read_npy_f32(&dir.join("plans.npy"));
        assert_eq!(ashape, [t, 16, 6]);
        assert_eq!(pshape, [t, 16, 6]);
        let (sshape, state) = read_npy_f32(&dir.join("ticks.npy"));
        assert_eq!(sshape, [t, 14]);
        for i in 0..t {
            assert!(
                (state[i * 14] - i as f32 * 0.05).abs() < 1e-4,
                "tick {i} time"
            );
        }
        // The expert's label at the start: approach, along the tool's z axis (the button's).
        assert_eq!(state[13], 0.0);
        assert!(actions[4 * 6 + 2] > 0.05, "label vz {}", actions[4 * 6 + 2]);
        // The policy's chunks where the models ran (not before the window filled), and they
        // are not the labels.
        let ran = |i: usize| plans[i * 96..(i + 1) * 96].iter().any(|&x| x != 0.0);
        assert!(!ran(0) && ran(t - 1));
        assert_ne!(&plans[(t - 1) * 96..], &actions[(t - 1) * 96..]);
        let wav = std::fs::metadata(dir.join("audio.wav")).unwrap().len();
        assert!(wav >= (t * 2205 * 4) as u64 && wav < (t * 2205 * 4 + 200) as u64);
    }
    // Not into a folder that holds a dataset, not with --record, not in real time.
    let again = eval(&with);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("already holds a dataset"));
    let rec = tmp.path().join("rec");
    let mut both = with.clone();
    both.extend(["--record", rec.to_str().unwrap()]);
    let both = eval(&both);
    assert!(!both.status.success());
    assert!(String::from_utf8_lossy(&both.stderr).contains("cannot be used with"));
}

/// `--expert`: the privileged expert's chunks replace the models' at every tick and go through
/// the daemon's own streamer (ensembling, ruckig, limits). On the random-weight models, which
/// never press, the expert fills every bottle into the success band: the actuation path the
/// policies use can do the task.
#[test]
fn the_expert_through_the_streamer_fills_every_bottle() {
    let models = realtime();
    let m = models.to_str().unwrap();
    let args = [
        "--trials",
        "3",
        "--seed",
        "10000",
        "--json",
        "--models",
        m,
        "--time-limit",
        "20",
    ];
    let expert = json(&ok(&eval(&[&args[..], &["--expert"]].concat())));
    assert_eq!(expert["expert"], true);
    assert_eq!(expert["successes"], 3, "{expert}");
    for e in expert["per_trial"].as_array().unwrap() {
        assert_eq!(e["status"], "success", "{e}");
        assert_eq!(e["presses"], 1, "{e}");
        let level = e["final_level"].as_f64().unwrap();
        assert!((0.93..=0.96).contains(&level), "{e}");
        // The models still ran (the same timing); their chunks were not used.
        assert!(e["model_ticks"].as_u64().unwrap() > 0, "{e}");
    }
    // The same trial with the models' own chunks: they never press.
    let policy = json(&ok(&eval(&[
        "--trials",
        "1",
        "--seed",
        "10000",
        "--json",
        "--models",
        m,
        "--time-limit",
        "8",
    ])));
    assert_eq!(policy["expert"], false);
    assert_eq!(policy["per_trial"][0]["presses"], 0, "{policy}");
    // Virtual time only.
    let rt = eval(&[&args[..], &["--expert", "--real-time"]].concat());
    assert!(!rt.status.success());
    let err = String::from_utf8_lossy(&rt.stderr);
    assert!(err.contains("--expert"), "{err}");

    // The reactive rule: letting go once the level reads 0.97 is too late on every bottle (the
    // water runs on for the release delay), where the anticipating expert filled all three.
    let react = json(&ok(&eval(
        &[&args[..], &["--expert", "--expert-react", "0.97"]].concat(),
    )));
    assert_eq!(react["expert_react"], 0.97);
    assert_eq!(react["successes"], 0, "{react}");
    for e in react["per_trial"].as_array().unwrap() {
        assert_eq!(e["status"], "overflow", "{e}");
        assert!(e["level_at_release"].as_f64().unwrap() >= 0.97, "{e}");
    }
    for bad in [
        &["--expert-react", "0.9"][..],
        &["--expert", "--expert-react", "1.5"],
    ] {
        let out = eval(&[&args[..], bad].concat());
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains("--expert"), "{err}");
    }
}
