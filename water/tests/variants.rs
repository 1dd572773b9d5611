//! The scene variants: bottle shapes (volume ↔ height, the resonance across the neck), flow laws
//! (head, pulsing, step), the one-press rule, the presets, old configs, determinism, the expert
//! on `hard`, no allocation in the audio path.

use awm_core::Twist;
use awm_core::alloc_count::{CountingAlloc, count};
use awm_water::math;
use awm_water::{
    BottleShape, EpisodeParams, Expert, ExpertConfig, Failure, FlowKind, FlowLaw, Phase, Physics,
    SAMPLE_RATE, Scene, SceneConfig, ShapeKind, Status, SuccessRule, ToolCommand, ToolPose,
    WaterError, resonance_hz, scene_preset, scene_presets,
};

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

const FS: f64 = SAMPLE_RATE as f64;

const SHOULDERED: BottleShape = BottleShape::Shouldered {
    shoulder_start: 0.6,
    neck_start: 0.84,
    neck_radius_ratio: 0.4,
};
const FLASK: BottleShape = BottleShape::Flask {
    neck_start: 0.78,
    neck_radius_ratio: 0.4,
};

fn cfg_all() -> SceneConfig {
    let mut c = scene_preset("hard").unwrap().config;
    c.flow.laws = vec![
        FlowKind::Constant,
        FlowKind::Head,
        FlowKind::Pulsing,
        FlowKind::Step,
    ];
    c.success_rule = SuccessRule::Window;
    c.success_level = awm_water::config::Range::new(0.9, 1.0);
    c
}

fn params(cfg: &SceneConfig, shape: BottleShape, flow: FlowLaw) -> EpisodeParams {
    let mut p = EpisodeParams {
        bottle_height_m: 0.2,
        bottle_radius_m: 0.032,
        flow_rate_l_per_s: 1.0,
        start_level: 0.1,
        valve_delay_s: 0.2,
        release_delay_s: 0.4,
        audio_gain_db: 0.0,
        tool_start_position_m: cfg.tool.start_position_m,
        shape,
        flow,
    };
    p.flow_rate_l_per_s = p.volume_l() / 5.0;
    p
}

fn on_button(cfg: &SceneConfig, depth: f64) -> ToolPose {
    ToolPose {
        position: math::add(
            cfg.dispenser.button_position_m,
            math::scale(cfg.button_axis_unit(), depth),
        ),
        orientation: cfg.tool.orientation_xyzw,
    }
}

fn press(p: &mut Physics, cfg: &SceneConfig) {
    p.step_samples(10, ToolCommand::Pose(on_button(cfg, 0.010)))
        .unwrap();
    assert!(p.button_pressed());
}

fn release(p: &mut Physics, cfg: &SceneConfig) {
    p.step_samples(10, ToolCommand::Pose(on_button(cfg, -0.01)))
        .unwrap();
    assert!(!p.button_pressed());
}

fn hold(p: &mut Physics, cfg: &SceneConfig, seconds: f64) {
    p.step(seconds, ToolCommand::Pose(on_button(cfg, 0.010)))
        .unwrap();
}

fn wait(p: &mut Physics, cfg: &SceneConfig, seconds: f64) {
    p.step(seconds, ToolCommand::Pose(on_button(cfg, -0.01)))
        .unwrap();
}

#[test]
fn volume_and_height_are_inverse_for_every_shape() {
    for shape in [BottleShape::Cylinder, SHOULDERED, FLASK] {
        let prof = shape.profile(0.2, 0.032);
        let v = prof.volume_m3();
        assert!(v > 0.0);
        assert_eq!(prof.height_of_volume(0.0), 0.0, "{shape:?}");
        assert!((prof.height_of_volume(v) - 0.2).abs() < 1e-12, "{shape:?}");
        assert_eq!(prof.height_at_level(1.0), prof.height_of_volume(v));
        assert_eq!(prof.volume_below(0.0), 0.0);
        assert!((prof.volume_below(0.2) - v).abs() < 1e-18);
        let mut last = -1.0;
        for i in 0..=2000 {
            let level = i as f64 / 2000.0;
            let h = prof.height_at_level(level);
            assert!(h > last || i == 0, "{shape:?}: not monotone at {level}");
            last = h;
            let back = prof.volume_below(h) / v;
            assert!((back - level).abs() < 1e-12, "{shape:?} {level}: {back}");
        }
    }
    // The cylinder's height is linear in the level; the volume matches π r² H.
    let p = params(
        &SceneConfig::default(),
        BottleShape::Cylinder,
        FlowLaw::Constant,
    );
    assert_eq!(
        p.volume_l(),
        std::f64::consts::PI * 0.032f64.powi(2) * 0.2 * 1000.0
    );
    // The level rises faster (in height) in the neck than in the body.
    let prof = SHOULDERED.profile(0.2, 0.032);
    let dh_body = prof.height_at_level(0.3) - prof.height_at_level(0.29);
    let dh_neck = prof.height_at_level(0.995) - prof.height_at_level(0.985);
    assert!(dh_neck > 5.0 * dh_body, "{dh_body} {dh_neck}");
    assert_eq!(prof.neck().unwrap().0, 0.84 * 0.2);
    assert!(BottleShape::Cylinder.profile(0.2, 0.032).neck().is_none());
}

#[test]
fn the_pitch_is_continuous_and_rising_across_the_neck() {
    let cfg = SceneConfig::default();
    for shape in [SHOULDERED, FLASK] {
        let p = params(&cfg_all(), shape, FlowLaw::Constant);
        let prof = shape.profile(p.bottle_height_m, p.bottle_radius_m);
        let (zn, rn) = prof.neck().unwrap();
        let neck_level = prof.volume_below(zn) / prof.volume_m3();
        let mut last = resonance_hz(&cfg.audio, &p, 0.0);
        let mut worst: f64 = 0.0;
        let steps = 100_000;
        for i in 1..=steps {
            let level = i as f64 / steps as f64;
            let f = resonance_hz(&cfg.audio, &p, level);
            assert!(f >= last, "{shape:?}: falls at {level}: {last} → {f}");
            // Within the last 1 % the quarter wave of the short neck rises steeply by itself.
            if level < 0.99 {
                worst = worst.max(f / last - 1.0);
            }
            last = f;
        }
        // No jump: at most 0.3 % per 0.001 % of the volume (a semitone is 5.9 %).
        assert!(worst < 3e-3, "{shape:?}: worst step {worst}");
        let below = resonance_hz(&cfg.audio, &p, neck_level - 1e-9);
        let above = resonance_hz(&cfg.audio, &p, neck_level + 1e-9);
        assert!((above / below - 1.0).abs() < 1e-3, "{below} {above}");
        // In the neck: its quarter wave.
        let h = prof.height_at_level(0.995);
        let q = 343.0 / (4.0 * (0.2 - h + 0.6 * rn));
        assert!((resonance_hz(&cfg.audio, &p, 0.995) / q - 1.0).abs() < 1e-12);
        // A large cavity: Helmholtz, f = c/(2π) sqrt(A / (V L_eff)), L_eff = L + 1.5 r_n.
        let level = 0.1;
        let cav = prof.volume_below(zn) - prof.volume_below(prof.height_at_level(level));
        let area = std::f64::consts::PI * rn * rn;
        let l_eff = (0.2 - zn) + 1.5 * rn;
        let helm = 343.0 / std::f64::consts::TAU * (area / (cav * l_eff)).sqrt();
        let f = resonance_hz(&cfg.audio, &p, level);
        assert!((f / helm - 1.0).abs() < 0.03, "{shape:?}: {f} vs {helm}");
        // Lower than the straight tube of the same bottle would ring at.
        assert!(f < 343.0 / (4.0 * (0.2 - prof.height_at_level(level))));
    }
}

#[test]
fn the_audio_rings_at_the_shaped_resonance() {
    // A long hold at a fixed level is not possible (the level rises), so check the pitch the
    // synthesiser uses through the audio's zero crossings at a slow fill: the fundamental
    // dominates the band-limited tone. Simpler and exact: the level track is the physics',
    // and the FFT check of the cylinder lives in tests/audio.rs; here the shaped audio must
    // differ from the cylinder's and be finite and bounded.
    let cfg = cfg_all();
    let mut outs = Vec::new();
    for shape in [BottleShape::Cylinder, SHOULDERED] {
        let p = params(&cfg, shape, FlowLaw::Constant);
        let mut s = Scene::with_params(&cfg, p, 3).unwrap();
        s.step(0.01, ToolCommand::Pose(on_button(&cfg, 0.010)))
            .unwrap();
        s.step(2.0, ToolCommand::Pose(on_button(&cfg, 0.010)))
            .unwrap();
        let mut buf = vec![0f32; s.audio_ready() as usize];
        s.audio(&mut buf).unwrap();
        assert!(buf.iter().all(|x| x.is_finite() && x.abs() <= 1.0));
        outs.push(buf);
    }
    assert_ne!(outs[0], outs[1]);
}

#[test]
fn the_head_law_slows_the_flow_as_the_tank_drains() {
    let cfg = cfg_all();
    let p = params(
        &cfg,
        BottleShape::Cylinder,
        FlowLaw::Head { head_drop: 0.5 },
    );
    let k = p.fill_rate_per_s();
    let mut ph = Physics::new(&cfg, p).unwrap();
    press(&mut ph, &cfg);
    hold(&mut ph, &cfg, 0.3);
    assert!(ph.flowing());
    let mut last_q = f64::INFINITY;
    let mut last_level = ph.level();
    for _ in 0..8 {
        hold(&mut ph, &cfg, 0.25);
        let q = ph.relative_flow();
        assert!(q < last_q, "{q} !< {last_q}");
        assert!(ph.level() > last_level);
        last_q = q;
        last_level = ph.level();
    }
    // q/q0 = sqrt(1 − β · dispensed): check against the dispensed volume.
    let dispensed = ph.level() - 0.1;
    assert!((last_q - (1.0 - 0.5 * dispensed).sqrt()).abs() < 1e-9);
    // Less than a constant flow would have filled in the same open time.
    let open = (ph.sample() - ph.events()[1].sample) as f64 / FS;
    assert!(dispensed < k * open);
    // The head keeps falling across a top-up: it is the tank's, not the press's.
    release(&mut ph, &cfg);
    wait(&mut ph, &cfg, 1.0);
    let q_closed = ph.relative_flow();
    press(&mut ph, &cfg);
    hold(&mut ph, &cfg, 0.5);
    assert!(ph.relative_flow() < q_closed);
}

#[test]
fn the_pulsing_flow_has_its_nominal_mean() {
    let cfg = cfg_all();
    let law = FlowLaw::Pulsing {
        depth: 0.5,
        freq_hz: 1.0,
        phase_rad: 0.7,
    };
    let mut p = params(&cfg, BottleShape::Cylinder, law);
    p.flow_rate_l_per_s = p.volume_l() / 10.0;
    let k = p.fill_rate_per_s();
    let mut ph = Physics::new(&cfg, p).unwrap();
    press(&mut ph, &cfg);
    hold(&mut ph, &cfg, 0.5);
    let l0 = ph.level();
    let mut qs = Vec::new();
    for _ in 0..100 {
        hold(&mut ph, &cfg, 0.02);
        qs.push(ph.relative_flow());
    }
    // Two whole periods rise by the nominal rate × 2 s.
    let rise = ph.level() - l0;
    assert!(
        (rise - 2.0 * k).abs() < 1e-9 * k.max(1.0),
        "{rise} vs {}",
        2.0 * k
    );
    let (lo, hi) = qs
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &q| (a.min(q), b.max(q)));
    assert!(lo < 0.55 && hi > 1.45, "{lo} {hi}");
}

#[test]
fn the_step_comes_at_its_time_after_the_first_flow() {
    let cfg = cfg_all();
    let law = FlowLaw::Step {
        after_s: 1.0,
        factor: 2.0,
    };
    let p = params(&cfg, BottleShape::Cylinder, law);
    let k = p.fill_rate_per_s() / FS;
    let mut ph = Physics::new(&cfg, p).unwrap();
    press(&mut ph, &cfg);
    hold(&mut ph, &cfg, 0.25);
    let start = ph.events()[1].sample;
    let step = start + SAMPLE_RATE as u64;
    // Step to just before the step, then across it.
    let now = ph.sample();
    ph.step_samples(step - now - 1, ToolCommand::Pose(on_button(&cfg, 0.010)))
        .unwrap();
    assert_eq!(ph.relative_flow(), 1.0);
    let l_before = ph.level();
    ph.step_samples(1, ToolCommand::Pose(on_button(&cfg, 0.010)))
        .unwrap();
    assert_eq!(ph.relative_flow(), 2.0);
    ph.step_samples(100, ToolCommand::Pose(on_button(&cfg, 0.010)))
        .unwrap();
    let rise = ph.level() - l_before;
    assert!((rise - (k + 100.0 * 2.0 * k)).abs() < 1e-12, "{rise}");
    assert!(((ph.level() - 0.1) - k * ((step - start) as f64 + 200.0)).abs() < 1e-12);
}

#[test]
fn overflow_is_at_the_exact_sample_for_a_varying_flow() {
    let cfg = cfg_all();
    for law in [
        FlowLaw::Head { head_drop: 0.6 },
        FlowLaw::Pulsing {
            depth: 0.5,
            freq_hz: 0.9,
            phase_rad: 2.0,
        },
        FlowLaw::Step {
            after_s: 1.5,
            factor: 0.6,
        },
    ] {
        let p = params(&cfg, SHOULDERED, law);
        let mut ph = Physics::new(&cfg, p).unwrap();
        press(&mut ph, &cfg);
        hold(&mut ph, &cfg, 20.0);
        let o = ph.outcome();
        assert_eq!(o.status, Status::Failed(Failure::Overflow), "{law:?}");
        let full = ph
            .events()
            .iter()
            .find(|e| e.kind == awm_water::EventKind::Overflow)
            .unwrap()
            .sample;
        assert_eq!(o.final_level, 1.0);
        // One sample before, the level was below the brim.
        let mut probe = Physics::new(&cfg, p).unwrap();
        press(&mut probe, &cfg);
        let now = probe.sample();
        probe
            .step_samples(full - 1 - now, ToolCommand::Pose(on_button(&cfg, 0.010)))
            .unwrap();
        assert!(probe.level() < 1.0, "{law:?}");
        assert!(ph.spilled_l() > 0.0);
    }
}

fn one_press_cfg() -> SceneConfig {
    let mut c = cfg_all();
    c.success_rule = SuccessRule::OnePress;
    c.success_level = awm_water::config::Range::new(0.90, 0.98);
    c
}

/// Holds until the level reaches `release_at`, then releases and waits for the water to stop.
fn fill_to(ph: &mut Physics, cfg: &SceneConfig, release_at: f64) {
    while ph.level() < release_at {
        hold(ph, cfg, 0.001);
    }
    release(ph, cfg);
    wait(ph, cfg, 1.0);
}

#[test]
fn one_press_rule_verdicts() {
    let cfg = one_press_cfg();
    let p = params(&cfg, BottleShape::Cylinder, FlowLaw::Constant);
    let rise = p.fill_rate_per_s() * p.release_delay_s;
    // One press into the window: success.
    let mut ph = Physics::new(&cfg, p).unwrap();
    press(&mut ph, &cfg);
    fill_to(&mut ph, &cfg, 0.94 - rise);
    let o = ph.outcome();
    assert_eq!(o.status, Status::Success, "{o:?}");
    assert_eq!(o.presses, 1);
    // Stopped short: failed at once (no top-up can follow).
    let mut ph = Physics::new(&cfg, p).unwrap();
    press(&mut ph, &cfg);
    fill_to(&mut ph, &cfg, 0.8 - rise);
    assert_eq!(ph.outcome().status, Status::Failed(Failure::OutsideWindow));
    // Stopped above 0.98 but below the brim: failed.
    let mut ph = Physics::new(&cfg, p).unwrap();
    press(&mut ph, &cfg);
    fill_to(&mut ph, &cfg, 0.99 - rise);
    let o = ph.outcome();
    assert_eq!(o.status, Status::Failed(Failure::OutsideWindow), "{o:?}");
    assert!(o.final_level > 0.98 && o.final_level < 1.0);
    // A second press (here during the release delay, water still running): failed at it.
    let mut ph = Physics::new(&cfg, p).unwrap();
    press(&mut ph, &cfg);
    hold(&mut ph, &cfg, 1.0);
    release(&mut ph, &cfg);
    wait(&mut ph, &cfg, 0.1);
    press(&mut ph, &cfg);
    let o = ph.outcome();
    assert_eq!(o.status, Status::Failed(Failure::SecondPress), "{o:?}");
    assert_eq!(o.presses, 2);
    assert_eq!(awm_water::dataset::status_name(o.status), "second_press");
    // The window rule: the same short stop decides nothing, and a top-up succeeds.
    let cfg = cfg_all();
    let mut ph = Physics::new(&cfg, p).unwrap();
    press(&mut ph, &cfg);
    fill_to(&mut ph, &cfg, 0.8 - rise);
    assert_eq!(ph.outcome().status, Status::Running);
    press(&mut ph, &cfg);
    fill_to(&mut ph, &cfg, 0.94 - rise);
    assert_eq!(ph.outcome().status, Status::Success);
}

#[test]
fn presets_by_name() {
    let all = scene_presets();
    let names: Vec<&str> = all.iter().map(|p| p.name).collect();
    assert_eq!(names, ["default", "shapes", "flow", "hard"]);
    assert_eq!(
        scene_preset("default").unwrap().config,
        SceneConfig::default()
    );
    for p in &all {
        p.config.validate().unwrap();
        assert!(!p.summary.is_empty());
        assert_eq!(scene_preset(p.name).unwrap(), *p);
        for seed in 0..50 {
            let e = p.config.draw(seed).unwrap();
            e.validate(&p.config).unwrap();
        }
    }
    let hard = scene_preset("hard").unwrap().config;
    assert_eq!(hard.success_rule, SuccessRule::OnePress);
    assert_eq!(
        (hard.success_level.min, hard.success_level.max),
        (0.90, 0.98)
    );
    assert_eq!(hard.bottle.shapes.len(), 3);
    assert_eq!(
        hard.flow.laws,
        [FlowKind::Head, FlowKind::Pulsing, FlowKind::Step]
    );
    // Every shape and flow kind comes up in 60 hard episodes.
    let draws: Vec<EpisodeParams> = (0..60).map(|s| hard.draw(s).unwrap()).collect();
    for kind in [ShapeKind::Cylinder, ShapeKind::Shouldered, ShapeKind::Flask] {
        assert!(draws.iter().any(|d| d.shape.kind() == kind), "{kind:?}");
    }
    for kind in [FlowKind::Head, FlowKind::Pulsing, FlowKind::Step] {
        assert!(draws.iter().any(|d| d.flow.kind() == kind), "{kind:?}");
    }
    let err = scene_preset("nope").unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, WaterError::InvalidParam { .. }));
    for n in ["nope", "default", "shapes", "flow", "hard"] {
        assert!(msg.contains(n), "{msg}");
    }
}

#[test]
fn old_configs_and_params_still_parse_and_serialise_as_before() {
    let cfg = SceneConfig::default();
    let mut v = serde_json::to_value(&cfg).unwrap();
    let obj = v.as_object_mut().unwrap();
    for k in ["bottle", "flow", "success_rule"] {
        assert!(obj.remove(k).is_some());
    }
    let old: SceneConfig = serde_json::from_value(v.clone()).unwrap();
    assert_eq!(old, cfg);
    // A partial variant table takes the rest from the defaults.
    v["bottle"] = serde_json::json!({ "shapes": ["cylinder", "flask"] });
    v["success_rule"] = serde_json::json!("one-press");
    let c: SceneConfig = serde_json::from_value(v.clone()).unwrap();
    assert_eq!(c.bottle.shapes, [ShapeKind::Cylinder, ShapeKind::Flask]);
    assert_eq!(c.bottle.neck_radius_ratio, cfg.bottle.neck_radius_ratio);
    assert_eq!(c.success_rule, SuccessRule::OnePress);
    // Unknown fields and names are refused.
    v["bottle"] = serde_json::json!({ "shapes": ["cylinder"], "neck": 1 });
    assert!(serde_json::from_value::<SceneConfig>(v.clone()).is_err());
    v["bottle"] = serde_json::json!({ "shapes": ["cube"] });
    assert!(serde_json::from_value::<SceneConfig>(v.clone()).is_err());
    // An episode of the default scene serialises without the new fields, and old JSON reads.
    let e = cfg.draw(5).unwrap();
    let j = serde_json::to_value(e).unwrap();
    assert!(j.get("shape").is_none() && j.get("flow").is_none());
    assert_eq!(serde_json::from_value::<EpisodeParams>(j).unwrap(), e);
    let hard = scene_preset("hard").unwrap().config;
    let h = (0..)
        .map(|seed| hard.draw(seed).unwrap())
        .find(|d| !d.shape.is_cylinder())
        .unwrap();
    let j = serde_json::to_value(h).unwrap();
    assert!(j["shape"]["kind"].is_string() && j["flow"]["kind"].is_string());
    assert_eq!(serde_json::from_value::<EpisodeParams>(j).unwrap(), h);
}

#[test]
fn bad_variant_configs_name_the_field() {
    let field_of = |c: &SceneConfig| match c.validate() {
        Err(WaterError::InvalidParam { field, .. }) => field,
        other => panic!("{other:?}"),
    };
    let base = scene_preset("hard").unwrap().config;
    let mut c = base.clone();
    c.bottle.shapes.clear();
    assert_eq!(field_of(&c), "bottle.shapes");
    let mut c = base.clone();
    c.bottle.neck_radius_ratio.max = 1.5;
    assert_eq!(field_of(&c), "bottle.neck_radius_ratio");
    let mut c = base.clone();
    c.bottle.shoulder_start.max = 0.9;
    assert_eq!(field_of(&c), "bottle.shoulder_start");
    let mut c = base.clone();
    c.flow.laws.clear();
    assert_eq!(field_of(&c), "flow.laws");
    let mut c = base.clone();
    c.flow.pulse_depth.max = 1.0;
    assert_eq!(field_of(&c), "flow.pulse_depth");
    let mut c = base.clone();
    c.flow.step_factor.min = f64::NAN;
    assert_eq!(field_of(&c), "flow.step_factor");
    // Given parameters outside the config's kinds or ranges.
    let cfg = SceneConfig::default();
    let p = params(&cfg, SHOULDERED, FlowLaw::Constant);
    match Physics::new(&cfg, p) {
        Err(WaterError::InvalidParam { field, .. }) => assert_eq!(field, "params.shape"),
        other => panic!("{other:?}"),
    }
    let cfg = cfg_all();
    let p = params(&cfg, FLASK, FlowLaw::Head { head_drop: 0.99 });
    match Physics::new(&cfg, p) {
        Err(WaterError::InvalidParam { field, .. }) => assert_eq!(field, "params.flow.head_drop"),
        other => panic!("{other:?}"),
    }
}

#[test]
fn new_draws_do_not_move_the_old_ones() {
    let old = SceneConfig::default();
    let hard = scene_preset("hard").unwrap().config;
    for seed in 0..200 {
        let a = old.draw(seed).unwrap();
        let b = hard.draw(seed).unwrap();
        assert_eq!(a.bottle_height_m, b.bottle_height_m);
        assert_eq!(a.bottle_radius_m, b.bottle_radius_m);
        assert_eq!(a.start_level, b.start_level);
        assert_eq!(a.valve_delay_s, b.valve_delay_s);
        assert_eq!(a.release_delay_s, b.release_delay_s);
        assert_eq!(a.audio_gain_db, b.audio_gain_db);
        assert_eq!(a.tool_start_position_m, b.tool_start_position_m);
        // The full-fill time is the same draw: flow = volume / time for each shape.
        let ta = a.volume_l() / a.flow_rate_l_per_s;
        let tb = b.volume_l() / b.flow_rate_l_per_s;
        assert!((ta - tb).abs() < 1e-12 * ta);
    }
}

/// The audio and events of an expert-driven episode, in irregular chunks.
fn expert_audio(cfg: &SceneConfig, seed: u64, chunk: usize) -> (Vec<u32>, Status) {
    let mut s = Scene::new(cfg, seed).unwrap();
    let ecfg = ExpertConfig::default();
    let mut e = Expert::new(ecfg, s.physics()).unwrap();
    let mut out = Vec::new();
    let mut buf = vec![0f32; chunk];
    while !(s.done() && e.phase() == Phase::Done) && s.time_s() < 12.0 {
        let tw = e.act(s.physics());
        s.step(ecfg.control_period_s, ToolCommand::Twist(tw))
            .unwrap();
        while s.audio_ready() > 0 {
            let n = (s.audio_ready() as usize).min(chunk);
            s.audio(&mut buf[..n]).unwrap();
            out.extend(buf[..n].iter().map(|x| x.to_bits()));
        }
    }
    (out, s.outcome().status)
}

#[test]
fn same_seed_same_audio_bits_on_hard() {
    let hard = scene_preset("hard").unwrap().config;
    for seed in [3u64, 11] {
        let (a, _) = expert_audio(&hard, seed, 441);
        let (b, _) = expert_audio(&hard, seed, 97);
        assert_eq!(a.len(), b.len());
        assert!(a == b, "seed {seed}: chunking changed the audio");
        let (c, _) = expert_audio(&hard, seed + 1, 441);
        assert_ne!(a[..c.len().min(a.len())], c[..c.len().min(a.len())]);
    }
}

#[test]
fn the_expert_succeeds_on_hard() {
    let hard = scene_preset("hard").unwrap().config;
    let mut ok = 0;
    let mut fails = Vec::new();
    for seed in 0..20 {
        let mut s = Scene::new(&hard, seed).unwrap();
        let ecfg = ExpertConfig::default();
        let mut e = Expert::new(ecfg, s.physics()).unwrap();
        while !(s.done() && e.phase() == Phase::Done) && s.time_s() < hard.time_limit_s + 1.0 {
            let tw = e.act(s.physics());
            s.step(ecfg.control_period_s, ToolCommand::Twist(tw))
                .unwrap();
        }
        let o = s.outcome();
        if o.success() {
            ok += 1;
            assert_eq!(o.presses, 1);
        } else {
            fails.push((seed, o));
        }
    }
    assert!(ok >= 18, "{ok}/20: {fails:?}");
}

#[test]
fn the_shaped_audio_with_a_varying_flow_does_not_allocate() {
    let cfg = cfg_all();
    for (shape, flow) in [
        (SHOULDERED, FlowLaw::Head { head_drop: 0.5 }),
        (
            FLASK,
            FlowLaw::Pulsing {
                depth: 0.5,
                freq_hz: 1.0,
                phase_rad: 0.0,
            },
        ),
        (
            SHOULDERED,
            FlowLaw::Step {
                after_s: 1.0,
                factor: 1.5,
            },
        ),
    ] {
        let p = params(&cfg, shape, flow);
        let mut s = Scene::with_params(&cfg, p, 9).unwrap();
        s.step(0.01, ToolCommand::Pose(on_button(&cfg, 0.010)))
            .unwrap();
        s.step(3.0, ToolCommand::Twist(Twist::ZERO)).unwrap();
        let mut buf = vec![0f32; 441];
        let (_, allocs) = count(|| {
            while s.audio_ready() >= 441 {
                s.audio(&mut buf).unwrap();
            }
        });
        assert_eq!(allocs, 0, "{shape:?} {flow:?}");
        assert!(buf.iter().all(|x| x.is_finite()));
    }
}
