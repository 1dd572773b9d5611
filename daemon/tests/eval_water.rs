//! `awm eval water` and its world (`awm_daemon::water::WaterWorld`).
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

use awm_core::Timestamp;
use awm_daemon::sim::World;
use awm_daemon::water::{WaterWorld, WaterWorldOptions, sample_of};
use awm_ipc::{Frame, TwistCommand};
use awm_water::{Expert, ExpertConfig, Scene, SceneConfig, Status};
use serde_json::Value;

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
                Frame::Tool => tw.to_tool_frame(s.orientation),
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
                .step_samples(
                    441,
                    awm_water::ToolCommand::Twist(awm_water::ToolTwist::ZERO),
                )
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
        lines
            .iter()
            .any(|l| l.starts_with("successes ") && l.ends_with("/1")),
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
