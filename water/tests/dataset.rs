//! The demonstration writer: the binary end to end, the files read back with the workspace's own
//! readers, shapes and cross-file consistency.

use std::path::Path;
use std::process::Command;

use awm_audio::npy::read_npy;
use awm_audio::wav::read_wav;
use awm_water::dataset::{
    DemoConfig, EarlyLabels, EarlyRelease, LateRelease, SAMPLES_PER_TICK, TICK_COLUMNS,
    record_episode, write_npy_u8,
};
use awm_water::math;

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn the_binary_writes_a_readable_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demos");
    let run = |extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_awm-water-demos"))
            .args([
                "--episodes",
                "2",
                "--seed",
                "40",
                "--image-size",
                "32",
                "--out",
            ])
            .arg(&out)
            .args(extra)
            .output()
            .unwrap()
    };
    let o = run(&[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("2/2 expert episodes succeeded"), "{stdout}");
    // A second run refuses to overwrite without --force.
    let o = run(&[]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--force"));
    assert!(run(&["--force"]).status.success());

    let index = json(&out.join("dataset.json"));
    assert_eq!(index["format"], "awm-water-demos");
    assert_eq!(index["version"], 1);
    assert_eq!(index["successes"], 2);
    let eps = index["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), 2);
    for (i, e) in eps.iter().enumerate() {
        let ep = out.join(e["dir"].as_str().unwrap());
        let meta = json(&ep.join("episode.json"));
        assert_eq!(meta["seed"], 40 + i as u64);
        let t = meta["ticks"].as_u64().unwrap() as usize;
        let c = meta["cycles"].as_u64().unwrap() as usize;
        assert_eq!(c, 2 * t);
        assert_eq!(e["ticks"], t as u64);
        let wav = read_wav(&ep.join("audio.wav"), 0).unwrap();
        assert_eq!(wav.sample_rate, 44_100);
        assert_eq!(wav.format, "f32");
        assert_eq!(wav.samples.len(), t * SAMPLES_PER_TICK);
        let frames = std::fs::read(ep.join("frames.npy")).unwrap();
        assert_eq!(frames.len() % 64, (32 * 32 * 3 * t) % 64);
        assert!(String::from_utf8_lossy(&frames[..128]).contains(&format!("({t}, 32, 32, 3)")));
        let actions = read_npy(&ep.join("actions.npy")).unwrap();
        assert_eq!(actions.shape, vec![t, 16, 6]);
        let twists = read_npy(&ep.join("twists.npy")).unwrap();
        assert_eq!(twists.shape, vec![c, 6]);
        let pose = read_npy(&ep.join("cycle_pose.npy")).unwrap();
        assert_eq!(pose.shape, vec![c, 7]);
        let ticks = read_npy(&ep.join("ticks.npy")).unwrap();
        assert_eq!(ticks.shape, vec![t, TICK_COLUMNS.len()]);
        assert_eq!(
            meta["tick_columns"].as_array().unwrap().len(),
            TICK_COLUMNS.len()
        );
        assert_eq!(meta["outcome"]["status"], "success");
        let events = meta["events"].as_array().unwrap();
        let kinds: Vec<&str> = events.iter().map(|e| e["kind"].as_str().unwrap()).collect();
        assert_eq!(kinds, ["press", "flow_start", "release", "flow_stop"]);
        // The level column never falls and ends where the outcome says.
        let level: Vec<f64> = (0..t)
            .map(|r| ticks.data[r * TICK_COLUMNS.len() + 1])
            .collect();
        assert!(level.windows(2).all(|w| w[1] >= w[0]));
        let final_level = meta["outcome"]["final_level"].as_f64().unwrap();
        assert!((level[t - 1] - final_level).abs() < 1e-6);
    }
}

#[test]
fn records_are_consistent_across_their_arrays() {
    let cfg = DemoConfig {
        image_size: 16,
        ..DemoConfig::default()
    };
    let d = record_episode(&cfg, 77).unwrap();
    assert!(d.outcome.success());
    assert_eq!(d.audio.len(), d.ticks * SAMPLES_PER_TICK);
    assert_eq!(d.frames.len(), d.ticks * 16 * 16 * 3);
    assert_eq!(d.actions.len(), d.ticks * 16 * 6);
    assert_eq!(d.twists.len(), d.cycles * 6);
    assert_eq!(d.state.len(), d.ticks * TICK_COLUMNS.len());
    let cols = TICK_COLUMNS.len();
    for i in 0..d.ticks {
        // Tick i's state is at i · 50 ms and its tool pose is the pose of control period 2i.
        let row = &d.state[i * cols..(i + 1) * cols];
        assert!((f64::from(row[0]) - 0.05 * i as f64).abs() < 1e-5);
        assert_eq!(row[6..13], d.cycle_pose[2 * i * 7..2 * i * 7 + 7]);
        // Chunk step 0 = the mean of the tick's two executed twists, in the tool frame.
        let q = [9, 10, 11, 12].map(|c| f64::from(row[c]));
        let q = math::qnormalize(q);
        let tw = |j: usize| {
            let v = &d.twists[6 * j..6 * j + 6];
            let lin = math::rotate_inv(q, [0, 1, 2].map(|a| f64::from(v[a])));
            let ang = math::rotate_inv(q, [3, 4, 5].map(|a| f64::from(v[a])));
            [lin[0], lin[1], lin[2], ang[0], ang[1], ang[2]]
        };
        let (a, b) = (tw(2 * i), tw(2 * i + 1));
        for k in 0..6 {
            let step0 = f64::from(d.actions[i * 96 + k]);
            assert!(
                (step0 - 0.5 * (a[k] + b[k])).abs() < 1e-5,
                "tick {i} axis {k}"
            );
        }
    }
    // The level column says when the button is pressed and the water flows.
    assert!(d.state.chunks(cols).any(|r| r[2] == 1.0 && r[3] == 1.0));
    assert_eq!(d.state.chunks(cols).last().unwrap()[13], 5.0, "expert done");
    // The same seed records the same episode.
    let e = record_episode(&cfg, 77).unwrap();
    assert_eq!(d.audio, e.audio);
    assert_eq!(d.frames, e.frames);
    assert_eq!(d.actions, e.actions);
}

#[test]
fn npy_u8_header() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x.npy");
    write_npy_u8(&p, &[2, 3], &[1, 2, 3, 4, 5, 6]).unwrap();
    let b = std::fs::read(&p).unwrap();
    assert_eq!(&b[..8], b"\x93NUMPY\x01\x00");
    let hlen = u16::from_le_bytes([b[8], b[9]]) as usize;
    assert_eq!((10 + hlen) % 64, 0);
    let h = std::str::from_utf8(&b[10..10 + hlen]).unwrap();
    assert!(h.contains("'descr': '|u1'") && h.contains("(2, 3)") && h.ends_with('\n'));
    assert_eq!(&b[10 + hlen..], &[1, 2, 3, 4, 5, 6]);
    assert!(write_npy_u8(&p, &[2, 2], &[1, 2, 3]).is_err());
    let bad = DemoConfig {
        image_size: 3,
        ..DemoConfig::default()
    };
    let e = record_episode(&bad, 1).unwrap_err().to_string();
    assert!(e.contains("image_size"), "{e}");
}

/// The time (s) of the first event of `kind`.
fn first_event(d: &awm_water::dataset::EpisodeData, kind: awm_water::physics::EventKind) -> f64 {
    let e = d.events.iter().find(|e| e.kind == kind).expect("event");
    e.sample as f64 / 44_100.0
}

#[test]
fn a_late_release_holds_on_while_the_labels_say_retract() {
    use awm_water::physics::EventKind;
    let clean_cfg = DemoConfig {
        image_size: 16,
        ..DemoConfig::default()
    };
    let late = LateRelease {
        fraction: 1.0,
        min_s: 0.5,
        max_s: 0.5,
    };
    let late_cfg = DemoConfig {
        late_release: late,
        ..clean_cfg.clone()
    };
    let seed = 77;
    assert_eq!(late.delay_for(seed), Some(0.5));
    assert_eq!(LateRelease::OFF.delay_for(seed), None);
    let clean = record_episode(&clean_cfg, seed).unwrap();
    let d = record_episode(&late_cfg, seed).unwrap();
    assert_eq!(clean.late_release_s, None);
    assert_eq!(clean.plans, clean.actions, "unperturbed: executed = labels");
    assert_eq!(d.late_release_s, Some(0.5));

    // The executed release is 0.5 s (± one control period) after the expert's.
    let (r0, r1) = (
        first_event(&clean, EventKind::Release),
        first_event(&d, EventKind::Release),
    );
    assert!(
        (r1 - r0 - 0.5).abs() <= 0.026,
        "release at {r0:.3} s clean, {r1:.3} s late"
    );
    // Everything before the expert's decision is the same episode.
    let before = ((r0 - 0.1) / 0.05) as usize;
    assert_eq!(d.actions[..before * 96], clean.actions[..before * 96]);
    assert_eq!(d.plans[..before * 96], d.actions[..before * 96]);

    // During the delay the arm holds (the executed plan presses on: +z in the tool frame, or
    // zero) while the label backs off the button (-z), and the bottle ends fuller than clean.
    // The clean release event comes after the decision by the back-off time (< 0.25 s), so
    // (r0, r0 + 0.25) lies inside the 0.5 s delay.
    let cols = TICK_COLUMNS.len();
    let mut differing = 0;
    for i in 0..d.ticks {
        let t = f64::from(d.state[i * cols]);
        if t > r0 && t < r0 + 0.25 {
            let label_vz = d.actions[i * 96 + 2];
            let plan_vz = d.plans[i * 96 + 2];
            assert!(label_vz < -1e-3, "tick {i} (t {t:.2}): label vz {label_vz}");
            assert!(
                plan_vz > -1e-4,
                "tick {i} (t {t:.2}): executed vz {plan_vz}"
            );
            assert_eq!(d.state[i * cols + 2], 1.0, "tick {i}: still pressed");
            differing += 1;
        }
    }
    assert!(differing >= 4, "{differing} ticks inside the delay");
    assert!(d.outcome.final_level > clean.outcome.final_level);
    // Deterministic.
    let e = record_episode(&late_cfg, seed).unwrap();
    assert_eq!(d.actions, e.actions);
    assert_eq!(d.plans, e.plans);

    // A fraction picks some episodes, seeded, and bad ranges are refused by name.
    let some = LateRelease {
        fraction: 0.35,
        min_s: 0.1,
        max_s: 0.8,
    };
    let n = (0..200).filter(|s| some.delay_for(*s).is_some()).count();
    assert!((50..=90).contains(&n), "{n} of 200 perturbed");
    assert!(
        (0..200)
            .filter_map(|s| some.delay_for(s))
            .all(|d| (0.1..=0.8).contains(&d))
    );
    let bad = DemoConfig {
        late_release: LateRelease {
            fraction: 0.5,
            min_s: 0.9,
            max_s: 0.2,
        },
        ..clean_cfg
    };
    let err = record_episode(&bad, 1).unwrap_err().to_string();
    assert!(err.contains("late_release"), "{err}");
}

#[test]
fn an_early_release_lets_go_below_the_band_then_the_expert_tops_up() {
    use awm_water::physics::EventKind;
    let clean_cfg = DemoConfig {
        image_size: 16,
        ..DemoConfig::default()
    };
    let early = EarlyRelease {
        fraction: 1.0,
        min_level: 0.8,
        max_level: 0.8,
        labels: EarlyLabels::Resumed,
    };
    let early_cfg = DemoConfig {
        early_release: early,
        ..clean_cfg.clone()
    };
    let seed = 77;
    assert_eq!(early.level_for(seed, &LateRelease::OFF), Some(0.8));
    let clean = record_episode(&clean_cfg, seed).unwrap();
    let d = record_episode(&early_cfg, seed).unwrap();
    assert_eq!(clean.early_release_level, None);
    assert_eq!(d.early_release_level, Some(0.8));
    assert_eq!(d.late_release_s, None);

    // Two presses: the first let go early, with the water stopping near 0.8 (it is the level
    // "backing off now" would give, up to one control period's rise), the second a top-up that
    // the expert ends in the success band.
    let presses: Vec<_> = d
        .events
        .iter()
        .filter(|e| e.kind == EventKind::Press)
        .collect();
    let stops: Vec<_> = d
        .events
        .iter()
        .filter(|e| e.kind == EventKind::FlowStop)
        .collect();
    assert_eq!(presses.len(), 2, "{:?}", d.events);
    assert_eq!(stops.len(), 2, "{:?}", d.events);
    assert!(d.outcome.success(), "{:?}", d.outcome);
    assert!((0.9..=1.0).contains(&d.outcome.final_level));
    let cols = TICK_COLUMNS.len();
    let stop1 = stops[0].sample as f64 / 44_100.0;
    let level_after_first = (0..d.ticks)
        .map(|i| {
            (
                f64::from(d.state[i * cols]),
                f64::from(d.state[i * cols + 1]),
            )
        })
        .find(|&(t, _)| t > stop1)
        .expect("a tick after the first stop")
        .1;
    assert!(
        (0.79..=0.83).contains(&level_after_first),
        "level {level_after_first} after the early release"
    );
    let r1 = first_event(&d, EventKind::Release);
    let r0 = first_event(&clean, EventKind::Release);
    assert!(
        r1 < r0 - 0.2,
        "early release at {r1:.2} s, the expert's at {r0:.2} s"
    );

    // Until the early release the episode is the expert's own; between it and the second press
    // the executed chunk backs off (-z in the tool frame) and goes home, while the label says
    // "push back in" or "press again" (+z).
    let before = ((r1 - 0.1) / 0.05) as usize;
    assert_eq!(d.actions[..before * 96], clean.actions[..before * 96]);
    assert_eq!(d.plans[..before * 96], d.actions[..before * 96]);
    let p2 = presses[1].sample as f64 / 44_100.0;
    let mut opposed = 0;
    for i in 0..d.ticks {
        let t = f64::from(d.state[i * cols]);
        let differs = d.plans[i * 96..(i + 1) * 96] != d.actions[i * 96..(i + 1) * 96];
        if t > r1 && t < p2 && differs {
            assert!(
                d.plans[i * 96 + 2] < -1e-3,
                "tick {i}: the executed chunk backs off"
            );
            // The label starts from the velocity in force (the expert's acceleration limit),
            // so it turns back within the chunk: its last step heads in.
            let label_end = d.actions[i * 96 + 15 * 6 + 2];
            assert!(
                label_end > 1e-3,
                "tick {i} (t {t:.2}): label ends at vz {label_end}"
            );
            opposed += 1;
        }
    }
    assert!(
        opposed >= 2,
        "{opposed} ticks backing off against the label"
    );
    // Outside that stretch the executed chunks are the labels.
    let first_differing = (0..d.ticks)
        .find(|&i| d.plans[i * 96..(i + 1) * 96] != d.actions[i * 96..(i + 1) * 96])
        .unwrap();
    let last_differing = (0..d.ticks)
        .rev()
        .find(|&i| d.plans[i * 96..(i + 1) * 96] != d.actions[i * 96..(i + 1) * 96])
        .unwrap();
    assert!(f64::from(d.state[last_differing * cols]) < p2);
    // (the button lets go < 0.25 s after the arm starts backing off)
    assert!(f64::from(d.state[first_differing * cols]) > r1 - 0.3);

    // With the executed chunks as labels the episode is the same, and the labels are its plans:
    // backing off, then (from the ticks whose chunk reaches the take-over) heading back in.
    let exec_cfg = DemoConfig {
        early_release: EarlyRelease {
            labels: EarlyLabels::Executed,
            ..early
        },
        ..clean_cfg.clone()
    };
    let x = record_episode(&exec_cfg, seed).unwrap();
    assert_eq!(x.events, d.events);
    assert_eq!(x.plans, d.plans);
    assert_eq!(x.actions, x.plans);
    let turning = (0..x.ticks)
        .filter(|&i| {
            let t = f64::from(x.state[i * cols]);
            t > r1 && t < p2 && x.plans[i * 96 + 2] < -1e-3 && x.plans[i * 96 + 15 * 6 + 2] > 1e-3
        })
        .count();
    assert!(turning >= 1, "no back-off chunk plans the take-over");

    // Late and early releases never share an episode; the late ones do not change.
    let late = LateRelease {
        fraction: 0.35,
        min_s: 0.1,
        max_s: 0.8,
    };
    let some = EarlyRelease {
        fraction: 0.25,
        min_level: 0.7,
        max_level: 0.88,
        labels: EarlyLabels::Executed,
    };
    let mut n = 0;
    for s in 0..200 {
        if let Some(level) = some.level_for(s, &late) {
            n += 1;
            assert!(late.delay_for(s).is_none(), "seed {s} has both");
            assert!((0.7..=0.88).contains(&level));
        }
    }
    assert!((30..=70).contains(&n), "{n} of 200 early");
    // Bad ranges and fractions are refused by name.
    for (fraction, lo, hi) in [(0.5, 0.8, 0.95), (0.5, 0.85, 0.8), (0.7, 0.7, 0.8)] {
        let bad = DemoConfig {
            late_release: late,
            early_release: EarlyRelease {
                fraction,
                min_level: lo,
                max_level: hi,
                labels: EarlyLabels::Executed,
            },
            ..clean_cfg.clone()
        };
        let err = record_episode(&bad, 1).unwrap_err().to_string();
        assert!(err.contains("early_release"), "{err}");
    }
}

/// Demonstrations for a scene with a decision-to-tool delay (`DemoConfig::execution_delay_s`,
/// `--expert-delay-ms`): the expert decides that much ahead, the executed release lags its
/// decision by it, and the recorded chunks are the decision. The water then stops where the
/// expert aims, as it would through the delayed arm; the undelayed expert aiming alike stops
/// about as high, and the delay-aware decision comes earlier.
#[test]
fn an_execution_delay_labels_the_decision_and_releases_that_much_later() {
    use awm_water::physics::EventKind;
    use awm_water::{ExpertConfig, ReleaseRule, scene_preset};
    let scene = scene_preset("hard").unwrap().config;
    let aim = ExpertConfig {
        release: ReleaseRule::Anticipate { target_level: 0.94 },
        ..ExpertConfig::default()
    };
    let plain = DemoConfig {
        scene: scene.clone(),
        expert: aim,
        image_size: 16,
        ..DemoConfig::default()
    };
    let delay = 0.1;
    let delayed = DemoConfig {
        expert: ExpertConfig {
            actuation_delay_s: delay,
            ..aim
        },
        execution_delay_s: delay,
        ..plain.clone()
    };
    let mut label_leads = 0;
    for seed in [3u64, 11, 12] {
        let p = record_episode(&plain, seed).unwrap();
        let d = record_episode(&delayed, seed).unwrap();
        assert!(p.outcome.success() && d.outcome.success(), "seed {seed}");
        for o in [&p.outcome, &d.outcome] {
            assert!(
                (o.final_level - 0.94).abs() < 0.02,
                "seed {seed}: stops at {}",
                o.final_level
            );
        }
        // The delay-aware expert decides ~0.1 s (2 ticks) ahead: its label retracts (-z) that
        // much before the plain expert's (1 to 3 ticks: the release's rounding to 25 ms periods).
        let first_retract = |e: &awm_water::dataset::EpisodeData| {
            (0..e.ticks)
                .find(|&i| e.actions[i * 96 + 2] < -1e-3)
                .unwrap()
        };
        let (lp, ld) = (first_retract(&p), first_retract(&d));
        assert!(
            (1..=3).contains(&(lp - ld)),
            "seed {seed}: labels retract at tick {lp} plain, {ld} delayed"
        );
        label_leads += lp - ld;
        // ... and its executed release lags that decision by the delay, so the button comes out
        // when the plain expert's does (within two control periods); the same expert without
        // the execution delay lets go ~0.1 s earlier.
        let early = record_episode(
            &DemoConfig {
                execution_delay_s: 0.0,
                ..delayed.clone()
            },
            seed,
        )
        .unwrap();
        let (rp, rd, re) = (
            first_event(&p, EventKind::Release),
            first_event(&d, EventKind::Release),
            first_event(&early, EventKind::Release),
        );
        assert!(
            (rd - rp).abs() <= 0.051,
            "seed {seed}: release {rp:.3} plain, {rd:.3} delayed"
        );
        assert!(
            rd - re >= 0.075,
            "seed {seed}: release {re:.3} without the execution delay"
        );
    }
    assert!(
        label_leads >= 3,
        "{label_leads} ticks label the early decision"
    );
    let bad = DemoConfig {
        execution_delay_s: 1.5,
        ..plain
    };
    let e = record_episode(&bad, 1).unwrap_err().to_string();
    assert!(e.contains("execution_delay_s"), "{e}");
}

#[test]
fn the_binary_records_a_scene_preset_with_the_delay() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("hard");
    let run = |extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_awm-water-demos"))
            .args([
                "--episodes",
                "1",
                "--seed",
                "5",
                "--image-size",
                "16",
                "--out",
            ])
            .arg(&out)
            .args(extra)
            .output()
            .unwrap()
    };
    let o = run(&["--scene", "hard", "--expert-delay-ms", "102.5"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let index = json(&out.join("dataset.json"));
    assert_eq!(index["scene_config"]["success_rule"], "one-press");
    assert!((index["execution_delay_s"].as_f64().unwrap() - 0.1025).abs() < 1e-12);
    assert!((index["expert"]["actuation_delay_s"].as_f64().unwrap() - 0.1025).abs() < 1e-12);
    // One press: the expert aims at the centre of [0.90, 0.98].
    assert_eq!(
        index["expert"]["release"]["anticipate"]["target_level"],
        0.94
    );
    for (args, what) in [
        (&["--scene", "nope", "--force"][..], "unknown scene `nope`"),
        (
            &["--expert-delay-ms=-1", "--force"][..],
            "--expert-delay-ms -1",
        ),
    ] {
        let o = run(args);
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains(what), "{args:?}: {err}");
    }
}
