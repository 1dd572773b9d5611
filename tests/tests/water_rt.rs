//! `awm-water-scene` on its own against a stand-in arm (this test publishes the `ArmState`):
//! it refuses an arm that does not start at the scene's pose; with one that does, it publishes
//! exactly the scene's audio (bit for bit what the scene computes offline, contiguous chunk
//! timestamps) and 112×112 RGB8 frames, and exits 0 at its time limit with its outcome JSON.
//!
//! `awm eval water --real-time`: one trial of the water-filling scene through the real
//! processes — `awmd` (audio and camera over IPC, the trained `onnx/models/water` bundle),
//! `awm-arm` (mock arm at the scene's start pose) and `awm-water-scene` — on a private iceoryx2
//! root. Asserts the JSON's shape, that the trial was decided by the scene (any status, not a
//! crash), that every process exited cleanly with the arm left still, and that the arm got the
//! daemon's commands. No timing is asserted (the outcome depends on the machine's load).

use std::process::{Command, Stdio};
use std::time::Duration;

use awm_core::MonotonicClock;
use awm_ipc::{ArmMode, ArmState, MessageKind, MsgHeader, PixelFormat, services};
use awm_tests::{IpcEnv, bin, root};
use awm_water::{Scene, SceneConfig, ToolCommand, ToolPose};
use serde_json::Value;

fn arm_state(pose: ToolPose) -> ArmState {
    ArmState {
        header: MsgHeader::new(MessageKind::ArmState, MonotonicClock::now(), 0),
        position: pose.position,
        orientation: pose.orientation,
        twist_linear: [0.0; 3],
        twist_angular: [0.0; 3],
        mode: ArmMode::Idle as u32,
        fault_flags: 0,
    }
}

#[test]
fn the_scene_process_checks_the_arm_and_publishes_the_scene_exactly() {
    let scene_exe = bin("awm-water-scene");
    let env = IpcEnv::new("scene");
    let node = env.node("test-arm");
    let arm = services::publisher(&services::arm_state(&node).unwrap()).unwrap();
    let audio = services::subscriber(&services::audio(&node).unwrap()).unwrap();
    let camera = services::camera_subscriber(&services::camera(&node).unwrap()).unwrap();
    let seed = 7u64;
    let cfg = SceneConfig {
        time_limit_s: 1.0,
        ..SceneConfig::default()
    };
    let start = Scene::new(&cfg, seed).unwrap().tool_pose();
    let out = env.dir().join("scene.json");
    let args = |out: &std::path::Path| {
        vec![
            "--seed".to_string(),
            seed.to_string(),
            "--time-limit".into(),
            "1".into(),
            "--arm-timeout-s".into(),
            "5".into(),
            "--out".into(),
            out.display().to_string(),
        ]
    };

    // An arm 1 cm off the scene's start: refused, naming both poses. (The arm publishes its
    // state all the time, as awm-arm does at 200 Hz.)
    let mut off = start;
    off.position[0] += 0.01;
    let mut p = env.spawn(&scene_exe, &args(&out), "scene-off", Stdio::null());
    let status = p.wait_timeout(Duration::from_secs(30), || {
        services::send(&arm, arm_state(off)).unwrap();
    });
    let log = env.log("scene-off");
    assert!(
        !status.success(),
        "the scene accepted an arm off its start:\n{log}"
    );
    assert!(
        log.contains("start the mock arm at the scene's pose"),
        "{log}"
    );
    assert!(!out.exists());

    // At the start pose: 1 s of scene, then exit 0 with the outcome.
    let mut p = env.spawn(&scene_exe, &args(&out), "scene", Stdio::null());
    let mut samples: Vec<f32> = Vec::new();
    let mut stamps: Vec<(u64, usize)> = Vec::new();
    let mut frames = 0u64;
    let mut drain = || {
        services::send(&arm, arm_state(start)).unwrap();
        while let Some(c) = services::receive(&audio).unwrap() {
            assert_eq!((c.sample_rate_hz, c.channel), (44_100, 0));
            assert_eq!(c.header.sequence, stamps.len() as u64, "audio sequence");
            stamps.push((c.header.timestamp_ns, c.count as usize));
            samples.extend_from_slice(c.samples());
        }
        while let Some(s) = camera.receive().unwrap() {
            let h = *s.user_header();
            h.check(s.payload().len()).unwrap();
            assert_eq!((h.width, h.height), (112, 112));
            assert_eq!(h.format(), Some(PixelFormat::Rgb8));
            assert_eq!(h.header.sequence, frames, "frame sequence");
            frames += 1;
        }
    };
    let status = p.wait_timeout(Duration::from_secs(30), &mut drain);
    drain();
    assert!(
        status.success(),
        "scene failed:
{}",
        env.log("scene")
    );
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(v["format"], "awm-water-scene");
    assert_eq!(v["seed"], seed);
    assert_eq!(v["status"], "time-limit", "{v}");
    assert_eq!(v["presses"], 0);
    assert_eq!(
        v["audio_samples"].as_u64(),
        Some(samples.len() as u64),
        "{v}"
    );
    assert_eq!(v["frames"].as_u64(), Some(frames), "{v}");
    // At least the time limit (the scene decides there), in 10 ms chunks, a frame per 50 ms.
    assert!(samples.len() >= 44_100, "{} samples", samples.len());
    assert!(frames >= 20, "{frames} frames");
    // Each chunk is stamped with its first sample's time: contiguous at 44.1 kHz.
    let t0 = stamps[0].0;
    let mut n = 0u64;
    for (ts, count) in &stamps {
        assert_eq!(*ts, t0 + n * 1_000_000_000 / 44_100, "chunk at sample {n}");
        n += *count as u64;
    }
    // Bit for bit the scene's own audio (the arm did not move: the pose is the start pose).
    let mut offline = Scene::new(&cfg, seed).unwrap();
    offline
        .step_samples(samples.len() as u64, ToolCommand::Pose(start))
        .unwrap();
    let mut want = vec![0.0f32; samples.len()];
    offline.audio(&mut want).unwrap();
    assert!(samples == want, "the published audio is not the scene's");
}

/// The fields of the virtual eval's per-trial JSON, which the real-time one keeps.
const VIRTUAL_FIELDS: [&str; 22] = [
    "trial",
    "seed",
    "status",
    "success",
    "decided_at_s",
    "final_level",
    "level_at_release",
    "release_time_s",
    "first_press_s",
    "presses",
    "spilled_l",
    "over_travel",
    "fill_rate_per_s",
    "ticks",
    "model_ticks",
    "missed",
    "commands",
    "commands_fnv1a",
    "tool_final_m",
    "virtual_s",
    "real_time",
    "wall_s",
];

#[test]
fn one_real_time_trial_is_decided_with_the_arm_commanded_and_every_process_stopped() {
    let models = root().join("onnx/models/water");
    if !models.join("manifest.json").is_file() {
        awm_tests::skip_or_fail(format!(
            "{} is not there (train it: onnx/python/train_water.py): the real-time trial was NOT run",
            models.display()
        ));
        return;
    }
    // `awm` finds awmd, awm-arm and awm-water-scene next to itself.
    let awm = bin("awm");
    bin("awmd");
    bin("awm-arm");
    bin("awm-water-scene");
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(&awm)
        .args(["eval", "water", "--real-time", "--trials", "1", "--json"])
        .args(["--seed", "10000", "--time-limit", "20", "--models"])
        .arg(&models)
        .env("AWM_IPC_ROOT", dir.path().join("iceoryx2"))
        .env_remove("RUST_LOG")
        .env_remove("NOTIFY_SOCKET")
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "awm eval water --real-time failed ({}):\nstdout:\n{stdout}\nstderr:\n{stderr}",
        out.status
    );
    eprintln!("{stderr}");
    // Exactly one JSON object on stdout.
    let v: Value = serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("stdout is not one JSON object ({e}):\n{stdout}"));
    assert_eq!(v["format"], "awm-eval-water");
    assert_eq!(v["version"], 1);
    assert_eq!(v["real_time"], true);
    assert_eq!(v["trials"], 1);
    assert_eq!(v["seed"], 10000);
    assert_eq!(v["time_limit_s"], 20.0);
    assert_eq!(v["camera_size"], 112);
    assert_eq!(v["baseline"], false);
    assert!(v["models"].as_str().unwrap().ends_with("onnx/models/water"));
    assert!(v["calib"].as_str().unwrap().ends_with("calib.toml"));
    let trials = v["per_trial"].as_array().unwrap();
    assert_eq!(trials.len(), 1);
    let t = &trials[0];
    eprintln!("trial: {t}");
    for k in VIRTUAL_FIELDS {
        assert!(t.get(k).is_some(), "per_trial[0] has no {k:?}: {t}");
    }
    assert_eq!(
        (t["trial"].as_u64(), t["seed"].as_u64()),
        (Some(0), Some(10000))
    );
    // Decided by the scene: one of its outcomes, consistent with the flags and the count.
    let status = t["status"].as_str().unwrap();
    assert!(
        ["success", "overflow", "time-limit"].contains(&status),
        "status {status:?}"
    );
    let success = t["success"].as_bool().unwrap();
    assert_eq!(success, status == "success");
    assert_eq!(v["successes"].as_u64(), Some(u64::from(success)));
    // One trial: the rate is 0 or 1, and its 95 % Wilson interval [0, 0.79] or [0.21, 1].
    let rate = v["success_rate"].as_f64().expect("success_rate");
    assert_eq!(rate, if success { 1.0 } else { 0.0 });
    let ci: Vec<f64> = v["success_rate_wilson95"]
        .as_array()
        .expect("success_rate_wilson95")
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    let expect = if success {
        [0.2065, 1.0]
    } else {
        [0.0, 0.7935]
    };
    assert!(
        ci.len() == 2 && (ci[0] - expect[0]).abs() < 1e-3 && (ci[1] - expect[1]).abs() < 1e-3,
        "{ci:?}"
    );
    let scene_s = t["virtual_s"].as_f64().unwrap();
    assert!(scene_s > 0.0 && scene_s <= 21.0, "scene time {scene_s}");
    if status != "time-limit" {
        assert!(t["decided_at_s"].as_f64().is_some(), "{t}");
    }
    let level = t["final_level"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&level), "final level {level}");
    assert_eq!(t["tool_final_m"].as_array().map(Vec::len), Some(3));
    // The loop ran the models on the scene's sensors, and the arm got the daemon's commands.
    assert!(t["ticks"].as_u64().unwrap() > 0, "{t}");
    assert!(t["model_ticks"].as_u64().unwrap() > 0, "{t}");
    assert!(t["commands"].as_u64().unwrap() > 0, "{t}");
    assert!(t["arm_commands"].as_u64().unwrap() > 0, "{t}");
    assert!(t["arm_accepted"].as_u64().unwrap() > 0, "{t}");
    assert!(t["scene_audio_chunks"].as_u64().unwrap() > 0, "{t}");
    assert!(t["scene_frames"].as_u64().unwrap() > 0, "{t}");
    assert!(t["scene_arm_states"].as_u64().unwrap() > 0, "{t}");
    // Every process exited cleanly, the daemon first: its last command zero, the arm still.
    assert_eq!(t["processes_exited"], true);
    assert_eq!(t["arm_still_at_stop"], true);
    assert_eq!(t["last_command_zero"], true);
    assert!(stderr.contains("/1 successes"), "{stderr}");
}
