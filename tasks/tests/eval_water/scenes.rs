//! The delays of the water world and `awm eval water --scene` (issue 24):
//!
//! * the arm lag through `WaterWorld`: nothing moves during the dead time, then the twist rises
//!   as a first-order step (63 % one time constant after the dead time) and the tool's path is
//!   its integral; without it the world is today's perfect arm, and `--scene default` gives
//!   today's commands bit for bit;
//! * the inference latency: drawn from the distribution at each model tick, the same for the
//!   same seed, different for another, and it changes the timing of the model ticks;
//! * the CLI: `--list-scenes` lists the four presets, `--scene nosuch` names the known ones,
//!   `--scene hard` without its models names the folder, and runs on another bundle.
//!
//! Nothing here asserts wall-clock timing.

use std::process::Output;
use std::time::Duration;

use awm_core::{Timestamp, Twist};
use awm_daemon::virtual_time::World;
use awm_ipc::{Frame, TwistCommand};
use awm_tasks::water::{ArmLag, LatencyModel, WaterWorld, WaterWorldOptions};
use awm_water::{Scene, SceneConfig, ToolCommand};

use serde_json::Value;

use super::{eval, json, ok, realtime, root};

fn err(out: &Output) -> String {
    assert!(!out.status.success(), "awm eval should have failed");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn ms(t: u64) -> Timestamp {
    Timestamp(t * 1_000_000)
}

/// A base-frame command at `t`.
fn base_cmd(t: Timestamp, seq: u64, v: [f64; 3]) -> TwistCommand {
    TwistCommand::new(t, seq, Frame::Base, v, [0.0; 3])
}

#[test]
fn the_arm_lag_is_a_dead_time_then_a_first_order_step() {
    let lag = ArmLag {
        dead_time: Duration::from_millis(40),
        tau: Duration::from_millis(50),
    };
    let scene = Scene::new(&SceneConfig::default(), 1).unwrap();
    let opts = WaterWorldOptions {
        arm_lag: Some(lag),
        ..WaterWorldOptions::default()
    };
    let mut w = WaterWorld::new(scene, opts).unwrap();
    let x0 = w.arm_state(ms(25)).unwrap().position[0];
    // Away from the button (−x), 2 cm/s, from t = 25 ms.
    let v = -0.02;
    w.command(&base_cmd(ms(25), 1, [v, 0.0, 0.0]));
    assert_eq!(
        w.commanded_twist().linear[0],
        v,
        "the command is received at once"
    );
    for t in 26..=400u64 {
        let s = w.arm_state(ms(t)).unwrap();
        let since = (t as f64 - 25.0 - 40.0) * 1e-3;
        if since <= 0.0 {
            assert_eq!(s.twist_linear[0], 0.0, "dead time: nothing at {t} ms");
            assert_eq!(s.position[0], x0, "dead time: the tool stands at {t} ms");
            continue;
        }
        let rise = 1.0 - (-since / 0.05).exp();
        let tw = s.twist_linear[0];
        assert!(
            (tw - v * rise).abs() < 1e-3 * v.abs(),
            "{t} ms: twist {tw}, expected {}",
            v * rise
        );
        // The path is the lagged twist's integral: v·(s − τ(1 − e^(−s/τ))).
        let dx = v * (since - 0.05 * rise);
        assert!(
            (s.position[0] - x0 - dx).abs() < 2e-6,
            "{t} ms: moved {} m, expected {dx}",
            s.position[0] - x0
        );
        if t == 25 + 40 + 50 {
            let frac = tw / v;
            assert!((frac - 0.632).abs() < 0.002, "63 % at tau: {frac}");
        }
    }
    // The step down: the same dead time first.
    w.command(&base_cmd(ms(400), 2, [0.0; 3]));
    let before = w.arm_state(ms(439)).unwrap().twist_linear[0];
    assert!((before - v).abs() < 0.002 * v.abs(), "{before}");
    let after = w.arm_state(ms(440 + 150)).unwrap().twist_linear[0];
    assert!(
        (after - v * (-3.0f64).exp()).abs() < 1e-3 * v.abs(),
        "5 % left after 3 tau: {after}"
    );
    assert!(w.error().is_none());

    // Pure dead time (tau 0): the command acts exactly D later.
    let scene = Scene::new(&SceneConfig::default(), 1).unwrap();
    let opts = WaterWorldOptions {
        arm_lag: Some(ArmLag {
            dead_time: Duration::from_millis(30),
            tau: Duration::ZERO,
        }),
        ..WaterWorldOptions::default()
    };
    let mut w = WaterWorld::new(scene, opts).unwrap();
    w.arm_state(ms(25));
    w.command(&base_cmd(ms(25), 1, [v, 0.0, 0.0]));
    assert_eq!(w.arm_state(ms(54)).unwrap().twist_linear[0], 0.0);
    assert_eq!(w.arm_state(ms(55)).unwrap().twist_linear[0], v);

    // Out of range: refused.
    let scene = Scene::new(&SceneConfig::default(), 1).unwrap();
    let bad = WaterWorldOptions {
        arm_lag: Some(ArmLag {
            dead_time: Duration::from_secs(2),
            tau: Duration::ZERO,
        }),
        ..WaterWorldOptions::default()
    };
    let e = WaterWorld::new(scene, bad).unwrap_err();
    assert!(e.to_string().contains("arm lag"), "{e}");
}

#[test]
fn without_the_arm_lag_the_world_is_the_perfect_arm() {
    // A scripted series of twists (tool and base frame) through the world, against the scene
    // stepped by hand with each command held until the next: the same poses, bit for bit.
    let cfg = SceneConfig::default();
    let scene = Scene::new(&cfg, 4).unwrap();
    let mut by_hand = scene.clone();
    let mut w = WaterWorld::new(scene, WaterWorldOptions::default()).unwrap();
    let mut held = Twist::ZERO;
    for cycle in 1..=120u64 {
        let t = Timestamp(cycle * 25_000_000);
        let s = w.arm_state(t).unwrap();
        let target = awm_tasks::water::sample_of(t);
        by_hand
            .step_samples(target - by_hand.sample(), ToolCommand::Twist(held))
            .unwrap();
        let p = by_hand.tool_pose();
        assert_eq!(s.position, p.position, "cycle {cycle}");
        assert_eq!(s.orientation, p.orientation, "cycle {cycle}");
        assert_eq!(s.twist_linear, held.linear, "cycle {cycle}");
        let k = cycle as f64;
        let lin = [0.01 * (k * 0.3).sin(), 0.005 * (k * 0.2).cos(), -0.003];
        let ang = [0.0, 0.01 * (k * 0.1).sin(), 0.0];
        let frame = if cycle % 2 == 0 {
            Frame::Tool
        } else {
            Frame::Base
        };
        w.command(&TwistCommand::new(t, cycle, frame, lin, ang));
        let tw = Twist {
            linear: lin,
            angular: ang,
        };
        held = match frame {
            Frame::Tool => tw.rotated(p.orientation),
            Frame::Base => tw,
        };
        assert_eq!(w.twist(), held);
        assert_eq!(w.commanded_twist(), held);
    }
}

#[test]
fn the_default_scene_gives_todays_commands_bit_for_bit() {
    let m = realtime().to_str().unwrap().to_string();
    let base = ["--trials", "2", "--seed", "5", "--json", "--models", &m];
    let plain = json(&ok(&eval(&base)));
    let named = json(&ok(&eval(&[&base[..], &["--scene", "default"]].concat())));
    let explicit = json(&ok(&eval(
        &[
            &base[..],
            &[
                "--scene",
                "default",
                "--arm-lag-ms",
                "none",
                "--latency",
                "fixed:0",
            ],
        ]
        .concat(),
    )));
    assert_eq!(plain["scene"], "default");
    assert_eq!(plain["arm_lag"], Value::Null);
    assert_eq!(plain["latency"]["kind"], "fixed");
    assert_eq!(plain["latency"]["source"], "config");
    assert_eq!(plain["per_trial"], named["per_trial"]);
    assert_eq!(plain["per_trial"], explicit["per_trial"]);
    for t in plain["per_trial"].as_array().unwrap() {
        assert_eq!(t["tick_work_mean_ms"], 0.0, "{t}");
    }
}

#[test]
fn the_latency_is_drawn_per_model_tick_deterministically_per_seed() {
    let samples = vec![10_000_000, 20_000_000, 30_000_000, 60_000_000];
    let draws = |seed: u64, skips: bool| -> Vec<Duration> {
        let scene = Scene::new(&SceneConfig::default(), 1).unwrap();
        let opts = WaterWorldOptions {
            latency: LatencyModel::Empirical {
                samples_ns: samples.clone(),
            },
            seed,
            ..WaterWorldOptions::default()
        };
        let mut w = WaterWorld::new(scene, opts).unwrap();
        let mut out = Vec::new();
        for i in 0..200u64 {
            if skips {
                // A tick that did not run the models takes nothing and draws nothing.
                assert_eq!(w.tick_work(i, Timestamp(0), false), Duration::ZERO);
            }
            out.push(w.tick_work(i, Timestamp(0), true));
        }
        out
    };
    let a = draws(7, false);
    assert_eq!(a, draws(7, false), "the same seed, the same draws");
    assert_eq!(a, draws(7, true), "only model ticks draw");
    assert_ne!(a, draws(8, false), "another seed, other draws");
    for s in &samples {
        let n = a.iter().filter(|d| d.as_nanos() as u64 == *s).count();
        assert!(n > 20, "each sample is drawn ({s} ns: {n} of 200)");
    }
    assert_eq!(a.len(), 200);
    assert!(a.iter().all(|d| samples.contains(&(d.as_nanos() as u64))));

    // The shipped measurement loads; a name it does not know is refused.
    let tract = LatencyModel::measured("tract").unwrap();
    match &tract {
        LatencyModel::Empirical { samples_ns } => assert!(samples_ns.len() >= 100),
        other => panic!("{other:?}"),
    }
    assert!(tract.mean_ns() > 1e6, "more than a millisecond a tick");
    let e = LatencyModel::measured("nosuch").unwrap_err().to_string();
    assert!(e.contains("tract"), "{e}");

    // Through the eval: the draws set the model ticks' work, deterministically per seed, and
    // change the commands.
    let m = realtime().to_str().unwrap().to_string();
    let base = ["--trials", "1", "--seed", "5", "--json", "--models", &m];
    let drawn = [&base[..], &["--latency", "tract"]].concat();
    let a = json(&ok(&eval(&drawn)));
    let b = json(&ok(&eval(&drawn)));
    assert_eq!(a, b, "the same seed, the same draws");
    assert_eq!(a["latency"]["source"], "tract");
    assert_eq!(a["latency"]["kind"], "empirical");
    let t = &a["per_trial"][0];
    let mean = t["tick_work_mean_ms"].as_f64().unwrap();
    let max = t["tick_work_max_ms"].as_f64().unwrap();
    assert!(mean > 1.0 && max >= mean, "{t}");
    let fixed = json(&ok(&eval(&base)));
    assert_ne!(
        t["commands_fnv1a"], fixed["per_trial"][0]["commands_fnv1a"],
        "the latency changes when the chunks arrive"
    );
    let other = json(&ok(&eval(&[
        "--trials",
        "1",
        "--seed",
        "6",
        "--json",
        "--models",
        &m,
        "--latency",
        "tract",
    ])));
    assert_ne!(
        other["per_trial"][0]["tick_work_mean_ms"],
        t["tick_work_mean_ms"]
    );
    let f = json(&ok(&eval(
        &[&base[..], &["--latency", "fixed:12.5"]].concat(),
    )));
    assert_eq!(f["per_trial"][0]["tick_work_mean_ms"], 12.5);
    assert_eq!(f["per_trial"][0]["tick_work_max_ms"], 12.5);
    for bad in ["fixed:-1", "nosuch", "fixed:x"] {
        let e = err(&eval(&[&base[..], &["--latency", bad]].concat()));
        assert!(e.contains("--latency"), "{bad}: {e}");
    }
    for bad in ["40", "40,x", "2000,10"] {
        let e = err(&eval(&[&base[..], &["--arm-lag-ms", bad]].concat()));
        assert!(e.contains("--arm-lag-ms"), "{bad}: {e}");
    }
}

#[test]
fn list_scenes_prints_the_four_presets_with_their_delays() {
    let out = ok(&eval(&["--list-scenes"]));
    for name in ["default", "shapes", "flow", "hard"] {
        assert!(
            out.lines().any(|l| l.starts_with(&format!("{name}: "))),
            "{name}: {out}"
        );
    }
    let hard = out.split("hard: ").nth(1).unwrap();
    assert!(hard.contains("ranges: "), "{hard}");
    assert!(
        hard.contains("arm lag 40 ms dead time + 50 ms time constant"),
        "{hard}"
    );
    assert!(hard.contains("drawn from tract"), "{hard}");
    assert!(hard.contains("onnx/models/water-hard"), "{hard}");
    let default = out.split("shapes: ").next().unwrap();
    assert!(
        default.contains("perfect arm; tick work fixed 0.0 ms"),
        "{default}"
    );
}

#[test]
fn an_unknown_scene_names_the_known_ones() {
    let e = err(&eval(&["--trials", "1", "--scene", "nosuch"]));
    assert!(e.contains("nosuch"), "{e}");
    for name in ["default", "shapes", "flow", "hard"] {
        assert!(e.contains(name), "{name}: {e}");
    }
}

#[test]
fn the_hard_scene_needs_its_models_or_runs_on_a_named_bundle() {
    // Its default models are the bundles trained for it (committed), --baseline their
    // no-lookahead twin; without them the error names the folder.
    for (extra, folder) in [
        (&[][..], "onnx/models/water-hard"),
        (&["--baseline"][..], "onnx/models/water-hard-baseline"),
    ] {
        let mut args = vec!["--trials", "1", "--seed", "3", "--json", "--scene", "hard"];
        args.extend_from_slice(extra);
        if root().join(folder).is_dir() {
            let v = json(&ok(&eval(&args)));
            let models = v["models"].as_str().unwrap();
            assert!(models.ends_with(folder), "{folder}: {models}");
            assert_eq!(v["per_trial"].as_array().unwrap().len(), 1);
        } else {
            let e = err(&eval(&args));
            assert!(e.contains(folder), "{e}");
        }
    }
    let m = realtime().to_str().unwrap().to_string();
    let v = json(&ok(&eval(&[
        "--trials", "2", "--seed", "3", "--json", "--scene", "hard", "--models", &m,
    ])));
    assert_eq!(v["scene"], "hard");
    assert_eq!(v["trials"], 2);
    assert_eq!(v["per_trial"].as_array().unwrap().len(), 2);
    assert_eq!(v["arm_lag"]["dead_time_ms"], 40.0);
    assert_eq!(v["arm_lag"]["tau_ms"], 50.0);
    assert_eq!(v["latency"]["source"], "tract");
    for t in v["per_trial"].as_array().unwrap() {
        assert!(t["tick_work_mean_ms"].as_f64().unwrap() > 1.0, "{t}");
    }
    // The overrides apply to it too.
    let v = json(&ok(&eval(&[
        "--trials",
        "1",
        "--seed",
        "3",
        "--json",
        "--scene",
        "hard",
        "--models",
        &m,
        "--arm-lag-ms",
        "10,20",
        "--latency",
        "fixed:5",
    ])));
    assert_eq!(v["arm_lag"]["dead_time_ms"], 10.0);
    assert_eq!(v["arm_lag"]["tau_ms"], 20.0);
    assert_eq!(v["per_trial"][0]["tick_work_mean_ms"], 5.0);
    // Virtual time only.
    let e = err(&eval(&["--trials", "1", "--scene", "hard", "--real-time"]));
    assert!(e.contains("--scene"), "{e}");
}

#[test]
fn the_expert_allows_for_the_scenes_delays_unless_told_otherwise() {
    let m = realtime().to_str().unwrap().to_string();
    let base = [
        "--trials", "1", "--seed", "3", "--json", "--scene", "hard", "--models", &m, "--expert",
    ];
    // Default: the arm lag's dead time + time constant + the latency model's mean; the
    // one-press window's centre as the target.
    let v = json(&ok(&eval(&base)));
    let mean = v["latency"]["mean_ms"].as_f64().unwrap();
    let d = v["expert_delay_ms"].as_f64().unwrap();
    assert!(
        (d - (40.0 + 50.0 + mean)).abs() < 1e-9,
        "{d} (latency {mean})"
    );
    assert!((v["expert_target_level"].as_f64().unwrap() - 0.94).abs() < 1e-12);
    // The override reaches the JSON (0: the naive expert).
    for (flag, want) in [("0", 0.0), ("75", 75.0)] {
        let v = json(&ok(&eval(
            &[&base[..], &["--expert-delay-ms", flag]].concat(),
        )));
        assert_eq!(v["expert_delay_ms"], want, "--expert-delay-ms {flag}");
    }
    // No delays: none to allow for; the window rule keeps the target 0.95.
    let v = json(&ok(&eval(&[
        "--trials", "1", "--seed", "3", "--json", "--models", &m, "--expert",
    ])));
    assert_eq!(v["expert_delay_ms"], 0.0);
    assert_eq!(v["expert_target_level"], 0.95);
    // Without --expert (or with the reactive rule) there is no delay to report.
    let v = json(&ok(&eval(&[
        "--trials", "1", "--seed", "3", "--json", "--models", &m,
    ])));
    assert_eq!(v["expert_delay_ms"], Value::Null);
    let v = json(&ok(&eval(
        &[&base[..], &["--expert-react", "0.85"]].concat(),
    )));
    assert_eq!(v["expert_delay_ms"], Value::Null);
    // It needs --expert, and a delay in [0, 1000] ms.
    let e = err(&eval(&[
        "--trials",
        "1",
        "--models",
        &m,
        "--expert-delay-ms",
        "50",
    ]));
    assert!(e.contains("--expert"), "{e}");
    let e = err(&eval(&[&base[..], &["--expert-delay-ms", "2000"]].concat()));
    assert!(e.contains("--expert-delay-ms"), "{e}");
}
