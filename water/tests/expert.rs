//! The scripted expert and the reactive baseline: anticipation is necessary; the expert's twists
//! are within the arm's limits; its chunks are its own future.

use awm_core::Twist;
use awm_water::math;
use awm_water::{
    ActionFrame, CHUNK_STEPS, Expert, ExpertConfig, Failure, Outcome, Phase, ReleaseRule, Resume,
    Scene, SceneConfig, Status, ToolCommand, ToolPose,
};

/// Runs an episode to the end (outcome decided and the expert back home, or the time limit).
fn run(seed: u64, ecfg: ExpertConfig) -> (Outcome, Vec<Twist>) {
    let cfg = SceneConfig::default();
    let mut s = Scene::new(&cfg, seed).unwrap();
    let mut e = Expert::new(ecfg, s.physics()).unwrap();
    let mut twists = Vec::new();
    while !(s.done() && e.phase() == Phase::Done) && s.time_s() < cfg.time_limit_s + 1.0 {
        let tw = e.act(s.physics());
        twists.push(tw);
        s.step(ecfg.control_period_s, ToolCommand::Twist(tw))
            .unwrap();
    }
    (s.outcome(), twists)
}

#[test]
fn the_anticipating_expert_succeeds_on_100_seeds() {
    let mut levels = Vec::new();
    for seed in 0..100 {
        let (o, _) = run(seed, ExpertConfig::default());
        assert_eq!(o.status, Status::Success, "seed {seed}: {o:?}");
        assert!((0.9..=1.0).contains(&o.final_level));
        assert_eq!(o.presses, 1);
        assert_eq!(o.spilled_l, 0.0);
        // It presses to the button's full travel and holds it against the dispenser's face,
        // which stops it there.
        assert!(o.over_travel);
        assert!(
            (o.max_depth_m.unwrap() - 0.012).abs() < 1e-9,
            "seed {seed}: {o:?}"
        );
        // It lets go well before the level is high: the release delay is anticipated.
        assert!(o.level_at_release.unwrap() < 0.93, "seed {seed}: {o:?}");
        levels.push(o.final_level);
    }
    let lo = levels.iter().copied().fold(1.0, f64::min);
    assert!(lo > 0.93, "stops within one period's rise below 0.95: {lo}");
}

#[test]
fn releasing_on_hearing_full_overflows() {
    let tally = |threshold: f64| {
        let (mut ok, mut over) = (0, 0);
        for seed in 0..100 {
            let (o, _) = run(seed, ExpertConfig::reactive(threshold));
            match o.status {
                Status::Success => ok += 1,
                Status::Failed(Failure::Overflow) => over += 1,
                _ => {}
            }
        }
        (ok, over)
    };
    // Hearing "full" (100 %), or nearly full (95 %): the release delay overflows the bottle.
    assert_eq!(tally(1.0), (0, 100));
    let (_, over95) = tally(0.95);
    assert!(over95 >= 90, "{over95}");
    // No fixed "sounds full" threshold works: the rise during the release delay varies with the
    // flow rate, so every threshold either overflows fast fills or stops slow ones short.
    for threshold in [0.84, 0.86, 0.88, 0.90] {
        let (ok, over) = tally(threshold);
        eprintln!("react at {threshold}: {ok} successes, {over} overflows of 100");
        assert!(ok <= 85, "threshold {threshold}: {ok} successes");
        assert!(over >= 5, "threshold {threshold}: {over} overflows");
    }
}

#[test]
fn twists_stay_within_the_gen3_and_streamer_limits() {
    let cfg = ExpertConfig::default();
    for seed in 0..10 {
        let (o, twists) = run(seed, cfg);
        assert!(o.success());
        let mut prev = Twist::ZERO;
        for tw in &twists {
            assert!(math::norm(tw.linear) <= awm_water::expert::GEN3_MAX_LINEAR_M_S);
            assert!(math::norm(tw.angular) <= awm_water::expert::GEN3_MAX_ANGULAR_RAD_S);
            // The streamer's defaults: 0.25 m/s and 0.8 rad/s per axis.
            assert!(tw.linear.iter().all(|v| v.abs() <= 0.25));
            assert!(tw.angular.iter().all(|v| v.abs() <= 0.8));
            let dv = math::norm(math::sub(tw.linear, prev.linear)) / cfg.control_period_s;
            // The streamer's default acceleration limit is 1 m/s² per axis.
            let limit = cfg.max_accel_m_s2.max(cfg.retract_accel_m_s2);
            assert!(
                dv <= limit * (1.0 + 1e-9) && limit <= 1.0,
                "acceleration {dv}"
            );
            prev = *tw;
        }
        assert_eq!(*twists.last().unwrap(), Twist::ZERO, "ends at rest");
    }
}

#[test]
fn a_chunk_is_the_experts_own_next_800_ms() {
    let cfg = SceneConfig::default();
    let ecfg = ExpertConfig::default();
    let mut s = Scene::new(&cfg, 4).unwrap();
    let mut e = Expert::new(ecfg, s.physics()).unwrap();
    let mut chunks = Vec::new();
    let mut executed = Vec::new(); // tool-frame twists of every control period
    for _ in 0..200 {
        // 10 s at 20 Hz: approach, press, hold, release (seed 4 releases before 8 s).
        chunks.push(e.chunk(s.physics(), ActionFrame::Tool));
        let base = e.chunk(s.physics(), ActionFrame::Base);
        for _ in 0..2 {
            let tw = e.act(s.physics());
            executed.push(tw.rotated_inv(s.tool_pose().orientation));
            s.step(0.025, ToolCommand::Twist(tw)).unwrap();
        }
        // Base and tool chunks are the same motion in two frames (constant orientation here).
        let last = chunks.last().unwrap();
        let q = cfg.tool.orientation_xyzw;
        for k in 0..CHUNK_STEPS {
            let b = Twist {
                linear: [0, 1, 2].map(|i| f64::from(base[k][i])),
                angular: [3, 4, 5].map(|i| f64::from(base[k][i])),
            };
            let t = b.rotated_inv(q).to_array();
            for i in 0..6 {
                assert!((t[i] - f64::from(last[k][i])).abs() < 1e-6);
            }
        }
    }
    assert!(
        s.events().len() >= 4,
        "pressed and released: {:?}",
        s.events()
    );
    for (i, chunk) in chunks.iter().enumerate() {
        for (k, step) in chunk.iter().enumerate() {
            let j = 2 * (i + k);
            if j + 1 >= executed.len() {
                break;
            }
            let mean = [0, 1, 2, 3, 4, 5].map(|a| {
                let x = (executed[j].to_array()[a] + executed[j + 1].to_array()[a]) / 2.0;
                x as f32
            });
            assert_eq!(*step, mean, "tick {i} step {k}");
        }
    }
}

#[test]
fn the_expert_also_works_from_measured_poses_at_a_finer_rate() {
    // As a driver would run it: the arm integrates the twist in 5 ms steps and the scene is
    // stepped with the measured poses (measured where the dispenser's face stopped the tool).
    let cfg = SceneConfig::default();
    for seed in 100..110 {
        let mut s = Scene::new(&cfg, seed).unwrap();
        let mut e = Expert::new(ExpertConfig::default(), s.physics()).unwrap();
        let mut pose = s.tool_pose();
        while !(s.done() && e.phase() == Phase::Done) && s.time_s() < cfg.time_limit_s {
            let tw = e.act(s.physics());
            for _ in 0..5 {
                pose = ToolPose {
                    position: math::add(pose.position, math::scale(tw.linear, 0.005)),
                    orientation: math::integrate_orientation(pose.orientation, tw.angular, 0.005),
                };
                s.step(0.005, ToolCommand::Pose(pose)).unwrap();
                pose = s.tool_pose();
            }
        }
        assert!(s.outcome().success(), "seed {seed}: {:?}", s.outcome());
    }
}

#[test]
fn expert_config_is_validated() {
    let s = Scene::new(&SceneConfig::default(), 1).unwrap();
    let bad = |c: ExpertConfig| Expert::new(c, s.physics()).unwrap_err().to_string();
    let e = bad(ExpertConfig {
        control_period_s: 0.03,
        ..ExpertConfig::default()
    });
    assert!(e.contains("expert.control_period_s"), "{e}");
    let e = bad(ExpertConfig {
        approach_speed_m_s: 0.6,
        ..ExpertConfig::default()
    });
    assert!(e.contains("Gen3"), "{e}");
    let e = bad(ExpertConfig::reactive(1.5));
    assert!(e.contains("expert.release"), "{e}");
    let e = bad(ExpertConfig {
        max_accel_m_s2: f64::NAN,
        ..ExpertConfig::default()
    });
    assert!(e.contains("expert.max_accel_m_s2"), "{e}");
}

/// Drives the scene with an expert re-made by [`Expert::resume`] from the state at every control
/// period (what DAgger's labels would make the arm do) until the outcome is decided.
fn drive_resumed(s: &mut Scene, home: &Expert, mut in_force: Twist) -> Outcome {
    let cfg = SceneConfig::default();
    let dt = home.config().control_period_s;
    while !s.done() && s.time_s() < cfg.time_limit_s + 1.0 {
        let mut e = home.resume(s.physics(), in_force, Resume::for_scene(&cfg));
        in_force = e.act(s.physics());
        s.step(dt, ToolCommand::Twist(in_force)).unwrap();
    }
    s.outcome()
}

#[test]
fn resumed_on_its_own_states_the_expert_plans_what_it_does() {
    // From the first hold on, the phase read from the state is the expert's own (or leads to it
    // at the first act): the resumed chunk is the running expert's, bit for bit.
    let cfg = SceneConfig::default();
    let ecfg = ExpertConfig::default();
    for seed in [3, 11, 27] {
        let mut s = Scene::new(&cfg, seed).unwrap();
        let mut e = Expert::new(ecfg, s.physics()).unwrap();
        let home = e.clone();
        let (mut compared, mut held) = (0, false);
        while !(s.done() && e.phase() == Phase::Done) {
            held |= e.phase() == Phase::Hold;
            if held {
                let r = home.resume(s.physics(), e.last_twist(), Resume::for_scene(&cfg));
                assert_eq!(
                    r.chunk(s.physics(), ActionFrame::Tool),
                    e.chunk(s.physics(), ActionFrame::Tool),
                    "seed {seed} at {:.3} s, phase {:?}",
                    s.time_s(),
                    e.phase()
                );
                compared += 1;
            }
            let tw = e.act(s.physics());
            s.step(ecfg.control_period_s, ToolCommand::Twist(tw))
                .unwrap();
        }
        assert!(compared > 40, "seed {seed}: {compared} states compared");
    }
}

#[test]
fn resumed_after_an_early_release_the_expert_tops_up_to_success() {
    // A policy that let go at 60 %: once the water has stopped, the expert resumed from the
    // state (retracting, bottle short) goes back, presses again and releases in the band.
    let cfg = SceneConfig::default();
    let early = ExpertConfig {
        release: ReleaseRule::React { threshold: 0.6 },
        ..ExpertConfig::default()
    };
    for seed in [2, 8, 15] {
        let mut s = Scene::new(&cfg, seed).unwrap();
        let mut e = Expert::new(early, s.physics()).unwrap();
        let home = Expert::new(ExpertConfig::default(), s.physics()).unwrap();
        // Backing off (the retract is quicker than the release delay: it may be on its way
        // home by the time the water stops).
        while !(matches!(e.phase(), Phase::Retract | Phase::Return) && s.physics().settled()) {
            let tw = e.act(s.physics());
            s.step(early.control_period_s, ToolCommand::Twist(tw))
                .unwrap();
        }
        let level = s.level();
        assert!(
            (0.6..0.9).contains(&level),
            "seed {seed}: stopped at {level}"
        );
        let mut r = home.resume(s.physics(), e.last_twist(), Resume::for_scene(&cfg));
        r.act(s.physics());
        assert!(
            matches!(r.phase(), Phase::Approach | Phase::Press),
            "seed {seed}: resumed at {level:.3} in {:?}",
            r.phase()
        );
        let o = drive_resumed(&mut s, &home, e.last_twist());
        assert_eq!(o.status, Status::Success, "seed {seed}: {o:?}");
        assert_eq!(o.presses, 2, "seed {seed}: {o:?}");
    }
}

#[test]
fn resumed_past_its_release_point_the_expert_retracts_at_once() {
    // A policy still holding 0.3 s after the expert would have let go: the resumed expert's
    // first act is the retraction, its chunk backs away from the button (tool z is along the
    // button's axis), and a state before the release point keeps holding.
    let cfg = SceneConfig::default();
    let ecfg = ExpertConfig::default();
    let seed = 5;
    let mut s = Scene::new(&cfg, seed).unwrap();
    let mut e = Expert::new(ecfg, s.physics()).unwrap();
    let home = e.clone();
    let mut delayed = false;
    let mut before = None;
    loop {
        if e.phase() == Phase::Hold && s.level() > 0.5 && before.is_none() {
            before = Some((s.physics().clone(), e.last_twist()));
        }
        if !delayed && e.release_due(s.physics()) {
            e.delay_release(12);
            delayed = true;
        }
        let tw = e.act(s.physics());
        s.step(ecfg.control_period_s, ToolCommand::Twist(tw))
            .unwrap();
        if delayed && e.phase() == Phase::Hold && e.release_due(s.physics()) {
            break;
        }
    }
    let (early_ph, early_tw) = before.unwrap();
    let mut keep = home.resume(&early_ph, early_tw, Resume::for_scene(&cfg));
    keep.act(&early_ph);
    assert_eq!(keep.phase(), Phase::Hold);
    for _ in 0..11 {
        let tw = e.act(s.physics());
        s.step(ecfg.control_period_s, ToolCommand::Twist(tw))
            .unwrap();
    }
    assert!(s.button_pressed());
    let r = home.resume(s.physics(), e.last_twist(), Resume::for_scene(&cfg));
    let chunk = r.chunk(s.physics(), ActionFrame::Tool);
    let mut first = r.clone();
    first.act(s.physics());
    assert_eq!(first.phase(), Phase::Retract);
    assert!(
        chunk[4][2] < -0.01,
        "tool-z velocity 200 ms on: {}",
        chunk[4][2]
    );
}

#[test]
fn resumed_with_the_bottle_done_the_expert_goes_home_without_pressing() {
    let cfg = SceneConfig::default();
    let ecfg = ExpertConfig::default();
    let mut s = Scene::new(&cfg, 9).unwrap();
    let mut e = Expert::new(ecfg, s.physics()).unwrap();
    let home = e.clone();
    while !s.done() {
        let tw = e.act(s.physics());
        s.step(ecfg.control_period_s, ToolCommand::Twist(tw))
            .unwrap();
    }
    assert_eq!(s.outcome().status, Status::Success);
    let mut r = home.resume(s.physics(), e.last_twist(), Resume::for_scene(&cfg));
    r.act(s.physics());
    assert!(
        matches!(r.phase(), Phase::Retract | Phase::Return),
        "{:?}",
        r.phase()
    );
    let presses = s.outcome().presses;
    let mut tw = e.last_twist();
    for _ in 0..200 {
        let mut r = home.resume(s.physics(), tw, Resume::for_scene(&cfg));
        tw = r.act(s.physics());
        s.step(ecfg.control_period_s, ToolCommand::Twist(tw))
            .unwrap();
    }
    assert_eq!(
        s.events()
            .iter()
            .filter(|e| e.kind == awm_water::EventKind::Press)
            .count() as u32,
        presses
    );
    let start = Scene::new(&cfg, 9).unwrap().tool_pose().position;
    assert!(math::norm(math::sub(s.tool_pose().position, start)) < 0.005);
}

#[test]
fn holding_the_expert_keeps_pushing_the_button_against_its_stop() {
    // The dispenser's face stops the tool at the button's 12 mm travel. Resumed in a state
    // pressed to 9 mm and at rest, the expert pushes on to the stop and keeps pushing there
    // (8 mm/s into the face): a policy imitating it cannot drift out of the button.
    let cfg = SceneConfig::default();
    let ecfg = ExpertConfig::default();
    let mut s = Scene::new(&cfg, 21).unwrap();
    let home = Expert::new(ecfg, s.physics()).unwrap();
    let (button, axis) = s.physics().button_frame();
    let p = s.tool_pose().position;
    let d = math::sub([button[0] + 0.009, button[1], button[2]], p);
    s.step(
        1.0,
        ToolCommand::Twist(Twist {
            linear: d,
            angular: [0.0; 3],
        }),
    )
    .unwrap();
    assert!(s.button_pressed());
    let mut e = home.resume(s.physics(), Twist::ZERO, Resume::for_scene(&cfg));
    let mut twist = Twist::ZERO;
    for _ in 0..40 {
        twist = e.act(s.physics());
        s.step(ecfg.control_period_s, ToolCommand::Twist(twist))
            .unwrap();
    }
    assert_eq!(e.phase(), Phase::Hold);
    assert!((s.physics().button_depth_m() - 0.012).abs() < 1e-9);
    let push = math::dot(twist.linear, axis);
    assert!((push - 0.008).abs() < 1e-3, "pushing at {push} m/s");
    // A twist straight into the face moves nothing.
    s.step(
        0.5,
        ToolCommand::Twist(Twist {
            linear: math::scale(axis, 0.1),
            angular: [0.0; 3],
        }),
    )
    .unwrap();
    assert!((s.physics().button_depth_m() - 0.012).abs() < 1e-9);
    assert!(s.outcome().over_travel);
}

/// Runs `ecfg` on `seed` of the default scene, its retract acting `lag` periods after each
/// decision (the arm holds on that long: [`Expert::delay_release`]); every chunk on the way
/// and the outcome.
fn run_lagged(seed: u64, ecfg: ExpertConfig, lag: u32) -> (Outcome, Vec<[[f32; 6]; CHUNK_STEPS]>) {
    let cfg = SceneConfig::default();
    let mut s = Scene::new(&cfg, seed).unwrap();
    let mut e = Expert::new(ecfg, s.physics()).unwrap();
    let mut chunks = Vec::new();
    let mut delayed = false;
    while !(s.done() && e.phase() == Phase::Done) && s.time_s() < cfg.time_limit_s + 1.0 {
        if e.phase() == Phase::Hold {
            chunks.push(e.chunk(s.physics(), ActionFrame::Tool));
        }
        if !delayed && e.release_due(s.physics()) {
            e.delay_release(lag);
            delayed = true;
        }
        let tw = e.act(s.physics());
        s.step(ecfg.control_period_s, ToolCommand::Twist(tw))
            .unwrap();
    }
    (s.outcome(), chunks)
}

#[test]
fn without_an_actuation_delay_the_expert_is_unchanged() {
    let naive = ExpertConfig::default();
    assert_eq!(naive.actuation_delay_s, 0.0);
    // Left out of the JSON when 0 (a dataset's `expert` is as before); parsed as 0 when absent.
    let j = serde_json::to_value(naive).unwrap();
    assert!(j.get("actuation_delay_s").is_none(), "{j}");
    assert_eq!(serde_json::from_value::<ExpertConfig>(j).unwrap(), naive);
    // Under half a control period rounds to none: the same chunks, state for state.
    let small = ExpertConfig {
        actuation_delay_s: 0.01,
        ..naive
    };
    for seed in [0, 7] {
        let (a, ca) = run_lagged(seed, naive, 0);
        let (b, cb) = run_lagged(seed, small, 0);
        assert_eq!(a, b, "seed {seed}");
        assert!(ca.len() > 20);
        assert_eq!(ca, cb, "seed {seed}");
    }
}

#[test]
fn an_expert_allowing_for_an_actuation_delay_releases_earlier_and_stops_at_its_target() {
    let dt = ExpertConfig::default().control_period_s;
    let lag = 4u32;
    let aware = ExpertConfig {
        actuation_delay_s: lag as f64 * dt,
        ..ExpertConfig::default()
    };
    assert_eq!(aware.actuation_delay_periods(), lag);
    for seed in 0..10 {
        // The naive expert under the lag runs on past its target; the aware one decides
        // `lag` periods earlier, at a lower level, and stops as the naive one does unlagged.
        let (naive, _) = run_lagged(seed, ExpertConfig::default(), lag);
        let (unlagged, _) = run_lagged(seed, ExpertConfig::default(), 0);
        let (o, _) = run_lagged(seed, aware, lag);
        assert!(naive.final_level > 0.955, "seed {seed}: {naive:?}");
        assert!(
            o.level_at_release.unwrap() < naive.level_at_release.unwrap() - 0.01,
            "seed {seed}: {o:?} against {naive:?}"
        );
        assert_eq!(o.status, Status::Success, "seed {seed}: {o:?}");
        assert!(
            (0.93..=0.95).contains(&o.final_level),
            "seed {seed}: stops within one period's rise below 0.95: {o:?} (unlagged {})",
            unlagged.final_level
        );
    }
    // Its chunk already backs off at the state where the naive expert still holds on.
    let cfg = SceneConfig::default();
    let mut s = Scene::new(&cfg, 3).unwrap();
    let mut e = Expert::new(aware, s.physics()).unwrap();
    while !e.release_due(s.physics()) {
        let tw = e.act(s.physics());
        s.step(dt, ToolCommand::Twist(tw)).unwrap();
    }
    let mut naive = Expert::new(ExpertConfig::default(), s.physics()).unwrap();
    naive = naive.resume(s.physics(), e.last_twist(), Resume::for_scene(&cfg));
    assert!(!naive.release_due(s.physics()));
    assert_eq!(naive.phase(), Phase::Hold);
}
