//! `Streamer::cycle_target`: a caller's target (teleoperation) through the same frames, limits,
//! workspace box and ruckig as the blended chunks.

#![allow(clippy::needless_range_loop)] // index loops over the 6 axes read best

use awm_streamer::*;

mod common;
use common::*;

/// The tool → base case with a calibration rotation, a lever arm and a box: every frame step.
fn framed() -> StreamerConfig {
    let mut c = StreamerConfig::kinova_default();
    c.frames.policy = Frame::Tool;
    c.frames.arm = Frame::Base;
    c.frames.calib_rotation_xyzw = quat([1.0, 0.0, 0.0], 0.3);
    c.frames.lever_arm_m = [0.0, 0.0, 0.12];
    c.stall.on_stall = OnStall::HoldLast;
    c.workspace = Some(WorkspaceConfig {
        min_m: [-0.3, -0.3, 0.05],
        max_m: [0.3, 0.3, 0.6],
        mode: BoxMode::Clip,
        target_lookahead_s: 0.2,
    });
    c
}

fn feedback(k: u64, pos: [f64; 3]) -> ArmFeedback {
    ArmFeedback {
        tool_position_m: pos,
        tool_orientation_xyzw: quat([0.0, 0.6, 0.8], (k as f64 * 0.01).sin()),
    }
}

#[test]
fn a_direct_target_equals_a_constant_chunk_bit_for_bit() {
    // One constant chunk blends to exactly its value (weight 1): the same target given directly
    // must give the same twists through frames, box, ruckig and the clamps.
    let v = [0.2f32, -0.1, 0.3, 0.5, -0.9, 0.25];
    let mut by_chunk = Streamer::new(framed()).unwrap();
    let mut direct = Streamer::new(framed()).unwrap();
    by_chunk.submit_chunk(&constant(v), t(0)).unwrap();
    let target = v.map(f64::from);
    let mut pos = [0.25, -0.2, 0.3];
    let mut compared = 0;
    for k in 0..30u64 {
        let now = t(k * PERIOD_NS);
        let fb = feedback(k, pos);
        let a = by_chunk.cycle(now, &fb);
        let b = direct.cycle_target(now, &fb, target);
        if by_chunk.last_cycle().source == Source::Expired {
            break;
        }
        assert_eq!(
            a.to_array().map(f32::to_bits),
            b.to_array().map(f32::to_bits),
            "cycle {k}"
        );
        assert_eq!(direct.last_cycle().source, Source::Direct);
        assert_eq!(by_chunk.last_cycle().target, direct.last_cycle().target);
        assert_eq!(by_chunk.state(), direct.state());
        for i in 0..3 {
            pos[i] += a.linear[i] as f64 * 0.025;
        }
        compared += 1;
    }
    assert!(
        compared >= 15,
        "only {compared} cycles before the chunk expired"
    );
    let st = direct.stats();
    assert_eq!((st.cycles, st.direct_cycles), (compared + 1, compared + 1));
    assert!(st.workspace_target_limited_cycles > 0 || st.velocity_clamped_cycles > 0);
}

#[test]
fn the_stored_chunks_are_neither_used_nor_changed() {
    let mut a = Streamer::new(plain()).unwrap();
    let mut b = Streamer::new(plain()).unwrap();
    for s in [&mut a, &mut b] {
        s.submit_chunk(&constant([0.3; 6]), t(0)).unwrap();
    }
    let fb = ArmFeedback::IDENTITY;
    // Zero targets on `b` while the chunk is there: it stays at rest.
    for k in 0..4 {
        let out = b.cycle_target(t(k * PERIOD_NS), &fb, [0.0; 6]);
        assert_eq!(out, awm_core::Twist::ZERO, "cycle {k}");
    }
    // Then both blend the same chunk (a from rest at 0, b from rest later): b's first blended
    // cycle is a's first, the chunk unchanged by the direct cycles.
    let first_a = a.cycle(t(4 * PERIOD_NS), &fb);
    let first_b = b.cycle(t(4 * PERIOD_NS), &fb);
    assert_eq!(first_a, first_b);
    assert_eq!(b.last_cycle().source, Source::Fresh);
    assert_eq!(b.stats().chunks_accepted, 1);
}

#[test]
fn a_zero_target_brings_the_arm_to_rest_within_the_jerk_limits() {
    let cfg = StreamerConfig::kinova_default();
    let amax = cfg.limits.max_acceleration;
    let vmax = cfg.limits.max_velocity;
    let mut s = Streamer::new(cfg).unwrap();
    let fb = ArmFeedback::IDENTITY;
    let mut prev = [0.0f64; 6];
    let mut k = 0u64;
    let step = |s: &mut Streamer, k: u64, target: [f64; 6], prev: &mut [f64; 6]| {
        let out = s.cycle_target(t(k * PERIOD_NS), &fb, target).to_array();
        for i in 0..6 {
            let v = f64::from(out[i]);
            assert!(v.abs() <= vmax[i] + 1e-6, "axis {i}: {v} over {}", vmax[i]);
            let dv = (v - prev[i]).abs();
            assert!(
                dv <= amax[i] * 0.025 * (1.0 + 1e-6) + 1e-6,
                "axis {i}: a step of {dv} in one period at cycle {k}"
            );
            prev[i] = v;
        }
    };
    // Far over the limits: clamped to them.
    while k < 40 {
        step(&mut s, k, [1.0, -1.0, 0.5, 2.0, 0.0, -2.0], &mut prev);
        k += 1;
    }
    assert!((prev[0] - vmax[0]).abs() < 1e-6, "{prev:?}");
    assert!((prev[1] + vmax[1]).abs() < 1e-6, "{prev:?}");
    // Released: zero target, decays to exactly zero.
    let stop_from = k;
    while prev.iter().any(|v| *v != 0.0) {
        assert!(k < stop_from + 40, "not at rest after 1 s: {prev:?}");
        step(&mut s, k, [0.0; 6], &mut prev);
        k += 1;
    }
    eprintln!("at rest after {} cycles", k - stop_from);
}

#[test]
fn a_non_finite_target_gives_the_zero_twist() {
    let mut s = Streamer::new(plain()).unwrap();
    let fb = ArmFeedback::IDENTITY;
    for k in 0..5 {
        s.cycle_target(t(k * PERIOD_NS), &fb, [0.1; 6]);
    }
    let out = s.cycle_target(t(5 * PERIOD_NS), &fb, [f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0]);
    assert_eq!(out, awm_core::Twist::ZERO);
    assert_eq!(s.last_cycle().source, Source::Fault);
    assert_eq!(s.stats().nonfinite_cycles, 1);
    assert_eq!(s.state(), ([0.0; 6], [0.0; 6]));
}
