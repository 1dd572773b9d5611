//! The physics: press/release at exact samples, the valve and release delays, the level, the
//! outcome rules, the clock, input validation.

use awm_core::Twist;
use awm_water::math;
use awm_water::{
    EpisodeParams, EventKind, Failure, Physics, SAMPLE_RATE, Scene, SceneConfig, Status,
    ToolCommand, ToolPose, WaterError,
};

const FS: f64 = SAMPLE_RATE as f64;

fn params(cfg: &SceneConfig) -> EpisodeParams {
    // A mid-range episode, far from the button at the start.
    let h = 0.2;
    let r = 0.032;
    let volume = std::f64::consts::PI * r * r * h * 1000.0;
    EpisodeParams {
        bottle_height_m: h,
        bottle_radius_m: r,
        flow_rate_l_per_s: volume / 5.0,
        start_level: 0.1,
        valve_delay_s: 0.2,
        release_delay_s: 0.4,
        audio_gain_db: 0.0,
        tool_start_position_m: cfg.tool.start_position_m,
        shape: Default::default(),
        flow: Default::default(),
    }
}

/// The pose `depth` metres past the button's face on its axis (plus `lateral` sideways).
fn on_button(cfg: &SceneConfig, depth: f64, lateral: f64) -> ToolPose {
    let d = &cfg.dispenser;
    let p = math::add(
        d.button_position_m,
        math::add(
            math::scale(cfg.button_axis_unit(), depth),
            [0.0, lateral, 0.0],
        ),
    );
    ToolPose {
        position: p,
        orientation: cfg.tool.orientation_xyzw,
    }
}

fn kinds(p: &Physics) -> Vec<(u64, EventKind)> {
    p.events().iter().map(|e| (e.sample, e.kind)).collect()
}

#[test]
fn press_valve_release_delays_are_sample_exact() {
    let cfg = SceneConfig::default();
    let prm = params(&cfg);
    let mut p = Physics::new(&cfg, prm).unwrap();
    // Sit in front of the button, then move in over 100 samples to 9 mm deep: the depth
    // reaches 5 mm at 5/9 of the step (linear interpolation inside the step).
    p.step_samples(1000, ToolCommand::Pose(on_button(&cfg, 0.0, 0.0)))
        .unwrap();
    assert!(!p.button_pressed());
    p.step_samples(100, ToolCommand::Pose(on_button(&cfg, 0.009, 0.0)))
        .unwrap();
    assert!(p.button_pressed());
    let press = 1056;
    assert_eq!(kinds(&p), vec![(press, EventKind::Press)]);
    // The valve opens exactly valve_delay later.
    let valve = (0.2 * FS).round() as u64;
    p.step(1.0, ToolCommand::Pose(on_button(&cfg, 0.010, 0.0)))
        .unwrap();
    assert_eq!(p.events()[1].sample, press + valve);
    assert_eq!(p.events()[1].kind, EventKind::FlowStart);
    assert!(p.flowing());
    // The level rises at flow_rate / volume per second.
    let k = prm.fill_rate_per_s();
    let t_flow = (p.sample() - (press + valve)) as f64 / FS;
    assert!((p.level() - (0.1 + k * t_flow)).abs() < 1e-12);
    // Back out: released when shallower than 3 mm; water stops release_delay later.
    let n0 = p.sample();
    p.step_samples(100, ToolCommand::Pose(on_button(&cfg, -0.009, 0.0)))
        .unwrap();
    assert!(!p.button_pressed());
    let release = n0 + 37; // depth 10 → −9 mm over 100 samples: < 3 mm from 7/19 on
    assert_eq!(p.events()[2].sample, release);
    assert_eq!(p.events()[2].kind, EventKind::Release);
    assert!(p.flowing(), "still flowing during the release delay");
    p.step(1.0, ToolCommand::Twist(Twist::ZERO)).unwrap();
    let stop = release + (0.4 * FS).round() as u64;
    assert_eq!(p.events()[3].sample, stop);
    assert_eq!(p.events()[3].kind, EventKind::FlowStop);
    assert!(!p.flowing() && p.settled());
    let expected = 0.1 + k * (stop - press - valve) as f64 / FS;
    assert!(
        (p.level() - expected).abs() < 1e-12,
        "{} vs {expected}",
        p.level()
    );
    // 0.1 + 5 s fill-rate... well below 90 %: not decided, the policy may press again.
    assert_eq!(p.outcome().status, Status::Running);
    assert_eq!(p.outcome().presses, 1);
    assert!(p.outcome().level_at_release.is_some());
}

#[test]
fn off_axis_does_not_press_and_hysteresis_holds() {
    let cfg = SceneConfig::default();
    let r = cfg.dispenser.button_radius_m;
    let mut p = Physics::new(&cfg, params(&cfg)).unwrap();
    p.step(0.1, ToolCommand::Pose(on_button(&cfg, 0.008, r + 0.002)))
        .unwrap();
    assert!(!p.button_pressed(), "off the button");
    p.step(0.1, ToolCommand::Pose(on_button(&cfg, 0.008, r - 0.001)))
        .unwrap();
    assert!(p.button_pressed(), "on the button");
    // Between the release and the press depth: stays engaged.
    p.step(0.1, ToolCommand::Pose(on_button(&cfg, 0.004, r - 0.001)))
        .unwrap();
    assert!(p.button_pressed());
    // Slightly off-axis but within the 1 mm hysteresis: stays engaged.
    p.step(0.1, ToolCommand::Pose(on_button(&cfg, 0.004, r + 0.0005)))
        .unwrap();
    assert!(p.button_pressed());
    p.step(0.1, ToolCommand::Pose(on_button(&cfg, 0.002, r - 0.001)))
        .unwrap();
    assert!(!p.button_pressed());
    let presses = p
        .events()
        .iter()
        .filter(|e| e.kind == EventKind::Press)
        .count();
    assert_eq!(presses, 1);
}

#[test]
fn a_tap_shorter_than_the_delays_never_opens_the_valve() {
    let mut cfg = SceneConfig::default();
    cfg.ranges.valve_delay_s = awm_water::Range::new(0.0, 1.0);
    cfg.ranges.release_delay_s = awm_water::Range::new(0.0, 1.0);
    let mut prm = params(&cfg);
    prm.valve_delay_s = 0.5;
    prm.release_delay_s = 0.1;
    let mut p = Physics::new(&cfg, prm).unwrap();
    p.step(0.1, ToolCommand::Pose(on_button(&cfg, 0.008, 0.0)))
        .unwrap();
    p.step(0.2, ToolCommand::Pose(on_button(&cfg, 0.008, 0.0)))
        .unwrap();
    p.step(0.1, ToolCommand::Pose(on_button(&cfg, -0.01, 0.0)))
        .unwrap();
    p.step(2.0, ToolCommand::Twist(Twist::ZERO)).unwrap();
    let k: Vec<EventKind> = p.events().iter().map(|e| e.kind).collect();
    assert_eq!(k, vec![EventKind::Press, EventKind::Release]);
    assert_eq!(p.level(), 0.1);
    assert!(p.settled());
}

#[test]
fn holding_too_long_overflows_and_never_pressing_times_out() {
    let cfg = SceneConfig::default();
    let prm = params(&cfg);
    let mut p = Physics::new(&cfg, prm).unwrap();
    p.step(0.05, ToolCommand::Pose(on_button(&cfg, 0.008, 0.0)))
        .unwrap();
    for _ in 0..400 {
        p.step(0.025, ToolCommand::Pose(on_button(&cfg, 0.008, 0.0)))
            .unwrap();
    }
    let o = p.outcome();
    assert_eq!(o.status, Status::Failed(Failure::Overflow));
    assert_eq!(o.final_level, 1.0);
    assert_eq!(o.level_at_release, None, "never released");
    assert_eq!(p.level(), 1.0);
    // 10 s of holding, 0.9 of the bottle fills in 4.5 s after 0.2 s valve delay.
    let t_full = 0.05 + 0.2 + 0.9 * 5.0;
    assert!((o.decided_at_s.unwrap() - t_full).abs() < 0.03, "{o:?}");
    assert!(p.spilled_l() > 0.0);
    assert!(p.events().iter().any(|e| e.kind == EventKind::Overflow));

    let mut q = Physics::new(&cfg, prm).unwrap();
    for _ in 0..(cfg.time_limit_s / 0.5) as usize + 1 {
        q.step(0.5, ToolCommand::Twist(Twist::ZERO)).unwrap();
    }
    let o = q.outcome();
    assert_eq!(o.status, Status::Failed(Failure::TimeLimit));
    assert_eq!(o.decided_at_s, Some(cfg.time_limit_s));
    assert_eq!(o.presses, 0);
}

#[test]
fn topping_up_after_an_early_release_succeeds() {
    let cfg = SceneConfig::default();
    let prm = params(&cfg);
    let mut p = Physics::new(&cfg, prm).unwrap();
    let on = ToolCommand::Pose(on_button(&cfg, 0.008, 0.0));
    let off = ToolCommand::Pose(on_button(&cfg, -0.01, 0.0));
    // First fill to about 50 %, released, stopped: still running.
    p.step(0.05, on).unwrap();
    p.step(2.0, on).unwrap();
    p.step(0.05, off).unwrap();
    p.step(1.0, off).unwrap();
    assert_eq!(p.outcome().status, Status::Running);
    let l1 = p.level();
    assert!((0.3..0.7).contains(&l1), "{l1}");
    // Top up: 0.95 − l1 of the bottle takes (0.95 − l1) · 5 s, minus the release delay's share.
    let hold = (0.95 - l1) * 5.0 - 0.4 + 0.2;
    p.step(0.05, on).unwrap();
    p.step(hold, on).unwrap();
    p.step(0.05, off).unwrap();
    p.step(1.0, off).unwrap();
    let o = p.outcome();
    assert_eq!(o.status, Status::Success, "{o:?}");
    assert!((0.9..=1.0).contains(&o.final_level));
    assert_eq!(o.presses, 2);
    assert!(o.level_at_release.unwrap() < o.final_level);
    // Frozen: pressing again afterwards changes the level but not the outcome.
    p.step(0.05, on).unwrap();
    p.step(3.0, on).unwrap();
    assert_eq!(p.level(), 1.0);
    assert_eq!(p.outcome(), o);
}

#[test]
fn twist_and_pose_commands_agree() {
    let cfg = SceneConfig::default();
    let prm = params(&cfg);
    let mut a = Physics::new(&cfg, prm).unwrap();
    let mut b = Physics::new(&cfg, prm).unwrap();
    let start = a.tool_pose();
    // Towards the button's stand-off, in then out, 40 Hz.
    let target = on_button(&cfg, -0.02, 0.0).position;
    let v = math::scale(math::sub(target, start.position), 1.0 / 2.0);
    let mut pos = start.position;
    let mut push = |tw: Twist, steps: usize| {
        for _ in 0..steps {
            a.step(0.025, ToolCommand::Twist(tw)).unwrap();
            pos = math::add(pos, math::scale(tw.linear, 0.025));
            b.step(
                0.025,
                ToolCommand::Pose(ToolPose {
                    position: pos,
                    orientation: start.orientation,
                }),
            )
            .unwrap();
        }
    };
    let twist = |v| Twist {
        linear: v,
        angular: [0.0; 3],
    };
    push(twist(v), 80);
    let axis = cfg.button_axis_unit();
    push(twist(math::scale(axis, 0.045)), 25);
    push(Twist::ZERO, 40);
    push(twist(math::scale(axis, -0.045)), 25);
    push(Twist::ZERO, 40);
    assert_eq!(a.events(), b.events());
    assert_eq!(a.events().len(), 4, "{:?}", a.events());
    assert!((a.tool_pose().position[0] - b.tool_pose().position[0]).abs() < 1e-12);
    assert_eq!(a.level(), b.level());
}

#[test]
fn the_clock_is_the_sample_clock_without_drift() {
    let cfg = SceneConfig::default();
    let mut s = Scene::new(&cfg, 3).unwrap();
    for i in 1..=400u64 {
        s.step(0.025, ToolCommand::Twist(Twist::ZERO)).unwrap();
        if i % 2 == 0 {
            assert_eq!(s.sample(), i / 2 * 2205, "50 ms = 2205 samples");
        }
    }
    assert_eq!(s.sample(), 441_000);
    s.step_samples(7, ToolCommand::Twist(Twist::ZERO)).unwrap();
    assert_eq!(s.sample(), 441_007);
    s.step(0.001, ToolCommand::Twist(Twist::ZERO)).unwrap();
    assert_eq!(s.sample(), 441_007 + 44);
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let cfg = SceneConfig::default();
    let mut s = Scene::new(&cfg, 1).unwrap();
    let zero = ToolCommand::Twist(Twist::ZERO);
    for dt in [0.0, -1.0, f64::NAN, f64::INFINITY, 61.0] {
        let e = s.step(dt, zero).unwrap_err();
        assert!(matches!(e, WaterError::InvalidInput { .. }), "{e}");
    }
    assert!(s.step_samples(0, zero).is_err());
    let nan = Twist {
        linear: [f64::NAN, 0.0, 0.0],
        angular: [0.0; 3],
    };
    assert!(s.step(0.025, ToolCommand::Twist(nan)).is_err());
    let bad_q = ToolPose {
        position: [0.5, 0.0, 0.4],
        orientation: [0.0, 0.0, 0.0, 2.0],
    };
    let e = s.step(0.025, ToolCommand::Pose(bad_q)).unwrap_err();
    assert!(e.to_string().contains("norm"), "{e}");
    assert_eq!(s.sample(), 0, "nothing moved");

    // Configuration errors name the field.
    let mut c = SceneConfig::default();
    c.dispenser.release_depth_m = 0.006;
    let e = Scene::new(&c, 1).unwrap_err().to_string();
    assert!(e.contains("dispenser.release_depth_m"), "{e}");
    let mut c = SceneConfig::default();
    c.ranges.full_fill_time_s = awm_water::Range::new(5.0, 2.0);
    let e = Scene::new(&c, 1).unwrap_err().to_string();
    assert!(e.contains("ranges.full_fill_time_s"), "{e}");
    let mut c = SceneConfig::default();
    c.camera.look_at_m = c.camera.position_m;
    assert!(Scene::new(&c, 1).is_err());
    let mut prm = params(&cfg);
    prm.start_level = 0.5;
    let e = Scene::with_params(&cfg, prm, 1).unwrap_err().to_string();
    assert!(e.contains("params.start_level"), "{e}");
    let mut prm = params(&cfg);
    prm.flow_rate_l_per_s *= 10.0;
    let e = Scene::with_params(&cfg, prm, 1).unwrap_err().to_string();
    assert!(e.contains("full_fill_time_s"), "{e}");
    prm.flow_rate_l_per_s = f64::NAN;
    assert!(Scene::with_params(&cfg, prm, 1).is_err());
}

#[test]
fn episodes_are_drawn_within_the_ranges_and_per_seed() {
    let cfg = SceneConfig::default();
    let r = &cfg.ranges;
    let mut distinct = std::collections::BTreeSet::new();
    for seed in 0..1000 {
        let p = cfg.draw(seed).unwrap();
        p.validate(&cfg).unwrap();
        assert_eq!(p, cfg.draw(seed).unwrap(), "same seed, same episode");
        let fill = p.volume_l() / p.flow_rate_l_per_s;
        assert!(fill >= r.full_fill_time_s.min - 1e-9 && fill <= r.full_fill_time_s.max + 1e-9);
        for (i, &v) in p.tool_start_position_m.iter().enumerate() {
            assert!((v - cfg.tool.start_position_m[i]).abs() <= r.tool_start_jitter_m);
        }
        distinct.insert(p.flow_rate_l_per_s.to_bits());
    }
    assert_eq!(distinct.len(), 1000);
}
