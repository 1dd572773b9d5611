//! The default scene, bit for bit: FNV-1a over the audio samples, the events and the level of
//! expert-driven episodes (the values were taken from the code before the scene variants).

use awm_water::{Expert, ExpertConfig, Phase, Scene, SceneConfig, ToolCommand};

fn fnv(h: &mut u64, bytes: &[u8]) {
    for b in bytes {
        *h ^= u64::from(*b);
        *h = h.wrapping_mul(0x0000_0100_0000_01B3);
    }
}

fn episode_hash(cfg: &SceneConfig, seed: u64) -> u64 {
    let mut s = Scene::new(cfg, seed).unwrap();
    let ecfg = ExpertConfig::default();
    let mut e = Expert::new(ecfg, s.physics()).unwrap();
    let mut h = 0xCBF2_9CE4_8422_2325u64;
    let mut buf = vec![0f32; 4096];
    while !(s.done() && e.phase() == Phase::Done) && s.time_s() < 15.0 {
        let tw = e.act(s.physics());
        s.step(ecfg.control_period_s, ToolCommand::Twist(tw))
            .unwrap();
        let n = s.audio_ready() as usize;
        s.audio(&mut buf[..n]).unwrap();
        for x in &buf[..n] {
            fnv(&mut h, &x.to_bits().to_le_bytes());
        }
        fnv(&mut h, &s.level().to_bits().to_le_bytes());
    }
    for ev in s.events() {
        fnv(&mut h, &ev.sample.to_le_bytes());
    }
    let o = s.outcome();
    fnv(&mut h, &o.final_level.to_bits().to_le_bytes());
    fnv(
        &mut h,
        &s.params().flow_rate_l_per_s.to_bits().to_le_bytes(),
    );
    h
}

/// Taken on 2026-12-24 from the code before the scene variants (commit 593c036, this test run
/// there): the default scene must keep every bit.
#[test]
fn the_default_scene_keeps_its_bits() {
    let golden = [
        (0u64, 0xc11b_72a2_fd99_5291u64),
        (1, 0xa522_0292_e1c8_1499),
        (7, 0x359b_528d_f14e_6bac),
        (42, 0x9a72_7079_c521_18f4),
        (10001, 0x9b52_d9b6_a40f_b347),
    ];
    let cfg = SceneConfig::default();
    for (seed, want) in golden {
        assert_eq!(episode_hash(&cfg, seed), want, "seed {seed}");
    }
    // The `default` preset is the same scene.
    let preset = awm_water::scene_preset("default").unwrap().config;
    assert_eq!(episode_hash(&preset, 7), golden[2].1);
}
