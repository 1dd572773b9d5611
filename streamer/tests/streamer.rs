//! Behaviour of the streamer: blending, stall handling, ruckig limits, clamps, box, frames,
//! NaN rejection, determinism, config.

#![allow(clippy::needless_range_loop)] // index loops over the 6 axes read best

mod common;

use awm_core::{Timestamp, Twist};
use awm_streamer::*;
use common::*;

const FB: ArmFeedback = ArmFeedback::IDENTITY;

fn approx(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * (1.0 + b.abs())
}

// ---------------------------------------------------------------------------------------------
// Blending.

#[test]
fn chunk_is_indexed_by_absolute_time_not_arrival() {
    let mut s = Streamer::new(plain()).unwrap();
    let t0 = 1_000 * MS;
    s.submit_chunk(&chunk(|k| k as f32 * 0.01), t(t0)).unwrap();
    // Before the observation time: nothing covers now.
    s.cycle(t(t0 - 5 * MS), &FB);
    assert_eq!(s.last_cycle().source, Source::NoChunk);
    for k in [0usize, 1, 5, 15] {
        for off in [0u64, 10, 49] {
            s.cycle(t(t0 + k as u64 * 50 * MS + off * MS), &FB);
            let r = s.last_cycle();
            assert_eq!(
                r.source,
                if k as u64 * 50 + off > 150 {
                    Source::Stalled
                } else {
                    Source::Fresh
                }
            );
            assert_eq!(r.chunks_blended, 1);
            for i in 0..6 {
                let want = (k as f32 * 0.01 * (i as f32 + 1.0)) as f64;
                assert!(
                    approx(r.target[i], want, 1e-12),
                    "k {k} off {off} axis {i}: {:?}",
                    r.target
                );
            }
        }
    }
    // Past the 16 × 50 ms horizon (max age 800 ms not yet exceeded at exactly 800 ms).
    s.cycle(t(t0 + 800 * MS), &FB);
    assert_eq!(s.last_cycle().source, Source::Uncovered);
    assert_eq!(s.last_cycle().target, [0.0; 6]);
}

#[test]
fn step0_offset_shifts_coverage() {
    let mut c = plain();
    c.chunk.step0_offset_ms = 50.0;
    let mut s = Streamer::new(c).unwrap();
    s.submit_chunk(&chunk(|k| 0.01 * (k + 1) as f32), t(0))
        .unwrap();
    s.cycle(t(20 * MS), &FB);
    assert_eq!(s.last_cycle().source, Source::Uncovered);
    s.cycle(t(60 * MS), &FB);
    assert!(approx(s.last_cycle().target[0], 0.01f32 as f64, 1e-9));
}

#[test]
fn ensembling_weights_follow_exp_minus_m_age() {
    for m in [5.0, 0.0, -3.0, 40.0] {
        let mut c = plain();
        c.blend.decay_per_s = m;
        let mut s = Streamer::new(c).unwrap();
        let (a, b, cc) = (0.1f32, -0.2f32, 0.05f32);
        // Three overlapping chunks observed at 0, 50 and 100 ms, submitted out of order.
        s.submit_chunk(&constant([b; 6]), t(50 * MS)).unwrap();
        s.submit_chunk(&constant([cc; 6]), t(100 * MS)).unwrap();
        s.submit_chunk(&constant([a; 6]), t(0)).unwrap();
        let now = 130 * MS;
        s.cycle(t(now), &FB);
        let r = s.last_cycle();
        assert_eq!(r.chunks_blended, 3);
        let w = |age_ms: f64| (-m * age_ms * 1e-3).exp();
        let (wa, wb, wc) = (w(130.0), w(80.0), w(30.0));
        let want = (wa * a as f64 + wb * b as f64 + wc * cc as f64) / (wa + wb + wc);
        assert!(
            approx(r.target[0], want, 1e-12),
            "m {m}: {} vs {want}",
            r.target[0]
        );
        assert_eq!(r.source, Source::Fresh);
    }
}

#[test]
fn ensemble_uses_each_chunks_own_step_for_now() {
    // Chunk A (obs 0): step k = k; chunk B (obs 50 ms): step k = 100 + k. At 120 ms: A's step 2,
    // B's step 1.
    let mut c = plain();
    c.blend.decay_per_s = 0.0;
    c.limits.max_velocity = [1000.0; 6];
    let mut s = Streamer::new(c).unwrap();
    let mk = |base: f32| {
        let mut ch = [[0.0f32; 6]; 16];
        for (k, row) in ch.iter_mut().enumerate() {
            *row = [base + k as f32; 6];
        }
        ch
    };
    s.submit_chunk(&mk(0.0), t(0)).unwrap();
    s.submit_chunk(&mk(100.0), t(50 * MS)).unwrap();
    s.cycle(t(120 * MS), &FB);
    assert!(approx(s.last_cycle().target[0], (2.0 + 101.0) / 2.0, 1e-12));
}

#[test]
fn linear_sampling_interpolates_between_steps() {
    let mut c = plain();
    c.chunk.sample = Sample::Linear;
    let mut s = Streamer::new(c).unwrap();
    s.submit_chunk(&chunk(|k| 0.01 * k as f32), t(0)).unwrap();
    s.cycle(t(75 * MS), &FB); // halfway between step 1 and 2
    assert!(approx(s.last_cycle().target[0], 0.015, 1e-6));
    s.cycle(t(790 * MS), &FB); // last step held
    assert!(approx(s.last_cycle().target[0], 0.15, 1e-6));
}

#[test]
fn ring_replaces_same_obs_and_evicts_oldest() {
    let mut c = plain();
    c.blend.capacity = 2;
    let mut s = Streamer::new(c).unwrap();
    s.submit_chunk(&constant([0.1; 6]), t(0)).unwrap();
    s.submit_chunk(&constant([0.3; 6]), t(0)).unwrap(); // replaces
    assert_eq!(s.stats().chunks_replaced, 1);
    s.submit_chunk(&constant([0.2; 6]), t(50 * MS)).unwrap();
    s.submit_chunk(&constant([0.4; 6]), t(100 * MS)).unwrap(); // evicts obs 0
    assert_eq!(
        s.submit_chunk(&constant([0.5; 6]), t(10 * MS)),
        Err(ChunkRejected::Outdated { obs_ns: 10 * MS })
    );
    let mut c2 = plain();
    c2.blend.capacity = 2;
    let mut s2 = Streamer::new(c2).unwrap();
    s2.submit_chunk(&constant([0.2; 6]), t(50 * MS)).unwrap();
    s2.submit_chunk(&constant([0.4; 6]), t(100 * MS)).unwrap();
    s.cycle(t(120 * MS), &FB);
    s2.cycle(t(120 * MS), &FB);
    assert_eq!(s.last_cycle().target, s2.last_cycle().target);
    assert_eq!(s.last_cycle().chunks_blended, 2);
}

// ---------------------------------------------------------------------------------------------
// Stall handling.

fn stall_run(on_stall: OnStall) -> Vec<(u64, Source, f64, f32)> {
    let mut c = plain();
    c.stall.on_stall = on_stall;
    c.stall.stale_after_ms = 100.0;
    c.stall.decay_tau_ms = 80.0;
    c.stall.max_age_ms = 400.0;
    let mut s = Streamer::new(c).unwrap();
    s.submit_chunk(&constant([0.2; 6]), t(0)).unwrap();
    (0..40)
        .map(|i| {
            let now = i * PERIOD_NS;
            let out = s.cycle(t(now), &FB);
            let r = s.last_cycle();
            (now / MS, r.source, r.target[0], out.linear[0])
        })
        .collect()
}

#[test]
fn stall_hold_last_keeps_executing_remaining_steps() {
    for (ms, src, target, _) in stall_run(OnStall::HoldLast) {
        match ms {
            0..=100 => assert_eq!((src, target), (Source::Fresh, 0.2f32 as f64), "{ms}"),
            101..=400 => assert_eq!((src, target), (Source::Stalled, 0.2f32 as f64), "{ms}"),
            _ => assert_eq!((src, target), (Source::Expired, 0.0), "{ms}"),
        }
    }
}

#[test]
fn stall_decay_goes_to_zero_with_time_constant() {
    for (ms, src, target, _) in stall_run(OnStall::Decay) {
        match ms {
            0..=100 => assert_eq!(src, Source::Fresh),
            101..=400 => {
                assert_eq!(src, Source::Stalled);
                let want = 0.2f32 as f64 * (-((ms - 100) as f64) / 80.0).exp();
                assert!(approx(target, want, 1e-9), "{ms}: {target} vs {want}");
            }
            _ => assert_eq!((src, target), (Source::Expired, 0.0)),
        }
    }
}

#[test]
fn max_age_brings_output_to_exact_zero() {
    let run = stall_run(OnStall::HoldLast);
    let (_, _, _, last_out) = *run.last().unwrap();
    // 575 ms after expiry at 400 ms, ruckig has braked from 0.2 m/s to rest.
    assert_eq!(last_out, 0.0, "{run:?}");
    let s = Streamer::new(plain()).unwrap();
    assert_eq!(s.stats().expired_cycles, 0);
}

// ---------------------------------------------------------------------------------------------
// Ruckig: limits respected, target reached.

#[test]
fn ruckig_respects_acceleration_and_jerk_and_reaches_target() {
    for sync in [
        Synchronization::Phase,
        Synchronization::Time,
        Synchronization::None,
    ] {
        let mut c = plain();
        c.synchronization = sync;
        // Velocity clamp out of the way (it is a hard safety net that may cut an overshoot).
        let vrange = [0.5, 0.5, 0.5, 1.0, 1.0, 1.0];
        c.limits.max_acceleration = [1.0, 1.5, 2.0, 3.0, 3.0, 4.0];
        c.limits.max_jerk = [8.0, 10.0, 12.0, 30.0, 20.0, 40.0];
        c.stall.stale_after_ms = 10_000.0;
        c.stall.max_age_ms = 10_000.0;
        c.chunk.step_ms = 1000.0; // one chunk covers 16 s
        let lim = c.limits;
        let mut s = Streamer::new(c).unwrap();
        let mut rng = Rng(7);
        let dt = PERIOD_NS as f64 * 1e-9;
        let mut outs: Vec<[f64; 6]> = vec![[0.0; 6]];
        let mut now = 0;
        // Segments: random targets (some beyond the velocity limit), held 1 s, plus fast
        // switching every cycle.
        for seg in 0..12 {
            let v: [f32; 6] = std::array::from_fn(|i| (rng.next() * vrange[i]) as f32);
            s.submit_chunk(&constant(v), t(now)).unwrap();
            let cycles = if seg % 3 == 2 { 4 } else { 60 };
            for _ in 0..cycles {
                now += PERIOD_NS;
                let o = s.cycle(t(now), &FB).to_array();
                outs.push(std::array::from_fn(|i| o[i] as f64));
            }
            if cycles == 60 {
                let want = s.last_cycle().target;
                let got = outs.last().unwrap();
                for i in 0..6 {
                    assert!(
                        (got[i] - want[i]).abs() < 1e-5,
                        "{sync:?} seg {seg} axis {i}: {got:?} vs {want:?}"
                    );
                }
            }
        }
        assert_eq!(s.stats().velocity_clamped_cycles, 0);
        let (mut amax, mut jmax) = ([0.0f64; 6], [0.0f64; 6]);
        for w in outs.windows(3) {
            for i in 0..6 {
                let a1 = (w[1][i] - w[0][i]) / dt;
                let a2 = (w[2][i] - w[1][i]) / dt;
                let j = (a2 - a1) / dt;
                amax[i] = amax[i].max(a1.abs());
                jmax[i] = jmax[i].max(j.abs());
                assert!(
                    a1.abs() <= lim.max_acceleration[i] * 1.001 + 1e-4,
                    "{sync:?} axis {i}: acc {a1}"
                );
                assert!(
                    j.abs() <= lim.max_jerk[i] * 1.001 + 1e-1,
                    "{sync:?} axis {i}: jerk {j}"
                );
            }
        }
        // The limits are actually used (not a trivially slow trajectory): every axis when the axes
        // are independent, the limiting axis when they are synchronised.
        let use_a: Vec<f64> = (0..6).map(|i| amax[i] / lim.max_acceleration[i]).collect();
        let use_j: Vec<f64> = (0..6).map(|i| jmax[i] / lim.max_jerk[i]).collect();
        if sync == Synchronization::None {
            assert!(use_a.iter().all(|&u| u > 0.8), "{sync:?}: {use_a:?}");
            assert!(use_j.iter().all(|&u| u > 0.5), "{sync:?}: {use_j:?}");
        } else {
            assert!(
                use_a.iter().cloned().fold(0.0, f64::max) > 0.95,
                "{sync:?}: {use_a:?}"
            );
            assert!(
                use_j.iter().cloned().fold(0.0, f64::max) > 0.5,
                "{sync:?}: {use_j:?}"
            );
        }
    }
}

#[test]
fn shim_matches_the_official_ruckig_wrapper() {
    let dt = 0.025;
    let amax = [1.0, 1.5, 2.0, 3.0, 3.0, 4.0];
    let jmax = [8.0, 10.0, 12.0, 30.0, 20.0, 40.0];
    let mut ours = Otg::new(dt, &amax, &jmax, Synchronization::Time).unwrap();
    let mut otg = ruckig::Ruckig::new_direct(6, dt);
    let mut inp = ruckig::InputParameter::new(6);
    let mut out = ruckig::OutputParameter::new_direct(6);
    inp.control_interface = ruckig::ControlInterface::Velocity;
    inp.synchronization = ruckig::Synchronization::Time;
    inp.max_acceleration = amax.to_vec();
    inp.max_jerk = jmax.to_vec();
    inp.max_velocity = vec![1e9; 6];
    let (mut v, mut a) = ([0.0; 6], [0.0; 6]);
    let mut rng = Rng(3);
    let mut target = [0.0; 6];
    let mut worst = 0.0f64;
    for k in 0..2000 {
        if k % 7 == 0 {
            target = std::array::from_fn(|_| rng.next() * 0.5);
        }
        inp.target_velocity.copy_from_slice(&target);
        let r = otg.update(&mut inp, &mut out);
        assert!(
            matches!(r, ruckig::Result::Working | ruckig::Result::Finished),
            "{r:?}"
        );
        out.pass_to_input(&mut inp);
        (v, a) = ours.update(&v, &a, &target).unwrap();
        for i in 0..6 {
            worst = worst.max((v[i] - out.new_velocity[i]).abs());
            worst = worst.max((a[i] - out.new_acceleration[i]).abs());
        }
    }
    assert!(worst < 1e-9, "shim and official wrapper differ by {worst}");
}

// ---------------------------------------------------------------------------------------------
// Limits, box, frames.

#[test]
fn per_axis_velocity_clamp() {
    let mut c = plain();
    c.limits.max_velocity = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6];
    let vmax = c.limits.max_velocity;
    let mut s = Streamer::new(c).unwrap();
    s.submit_chunk(&constant([5.0, -5.0, 5.0, -5.0, 5.0, -5.0]), t(0))
        .unwrap();
    let mut last = [0.0f32; 6];
    for k in 0..40 {
        last = s.cycle(t(k * PERIOD_NS / 8), &FB).to_array();
        for i in 0..6 {
            assert!((last[i] as f64).abs() <= vmax[i] * (1.0 + 1e-6));
        }
    }
    let want = [0.1, -0.2, 0.3, -0.4, 0.5, -0.6];
    for i in 0..6 {
        assert!((last[i] as f64 - want[i]).abs() < 1e-6, "{last:?}");
        assert!((s.last_cycle().target[i] - want[i]).abs() < 1e-12);
    }
}

fn boxed(mode: BoxMode) -> StreamerConfig {
    let mut c = plain();
    c.workspace = Some(WorkspaceConfig {
        min_m: [-0.5, -0.5, 0.0],
        max_m: [0.5, 0.5, 0.8],
        mode,
        target_lookahead_s: 0.25,
    });
    c
}

#[test]
fn workspace_box_zero_and_clip_on_target() {
    for mode in [BoxMode::Zero, BoxMode::Clip] {
        let mut s = Streamer::new(boxed(mode)).unwrap();
        s.submit_chunk(&constant([0.2, 0.2, -0.2, 0.1, 0.0, 0.0]), t(0))
            .unwrap();
        // x 1 mm from the upper wall, y mid-box, z 2 mm above the floor.
        let fb = ArmFeedback {
            tool_position_m: [0.499, 0.0, 0.002],
            tool_orientation_xyzw: [0.0, 0.0, 0.0, 1.0],
        };
        s.cycle(t(0), &fb);
        let tg = s.last_cycle().target;
        let h = 0.025 + 0.25;
        match mode {
            BoxMode::Zero => assert_eq!([tg[0], tg[2]], [0.0, 0.0]),
            BoxMode::Clip => {
                assert!(approx(tg[0], 0.001 / h, 1e-9), "{tg:?}");
                assert!(approx(tg[2], -0.002 / h, 1e-9), "{tg:?}");
            }
        }
        assert!(approx(tg[1], 0.2f32 as f64, 1e-12));
        assert!(approx(tg[3], 0.1f32 as f64, 1e-12), "angular untouched");
        assert_eq!(s.stats().workspace_target_limited_cycles, 1);
        // Moving inwards is never limited.
        let mut s = Streamer::new(boxed(mode)).unwrap();
        s.submit_chunk(&constant([-0.2, 0.0, 0.2, 0.0, 0.0, 0.0]), t(0))
            .unwrap();
        s.cycle(t(0), &fb);
        assert!(approx(s.last_cycle().target[0], -0.2f32 as f64, 1e-12));
        // Outside the box already: outward stays blocked, nothing pulls inward.
        let out_fb = ArmFeedback {
            tool_position_m: [0.6, 0.0, 0.4],
            ..fb
        };
        let mut s = Streamer::new(boxed(mode)).unwrap();
        s.submit_chunk(&constant([0.2, 0.0, 0.0, 0.0, 0.0, 0.0]), t(0))
            .unwrap();
        s.cycle(t(0), &out_fb);
        assert_eq!(s.last_cycle().target[0], 0.0);
    }
}

#[test]
fn workspace_box_stops_output_within_one_period() {
    let mut s = Streamer::new(boxed(BoxMode::Zero)).unwrap();
    s.submit_chunk(&constant([0.3, 0.0, 0.0, 0.0, 0.0, 0.0]), t(0))
        .unwrap();
    let far = ArmFeedback::IDENTITY;
    let mut now = 0;
    for _ in 0..30 {
        now += PERIOD_NS / 8;
        s.cycle(t(now), &far);
    }
    assert!((s.last_cycle().output.linear[0] - 0.3).abs() < 1e-6);
    // Suddenly 2 mm from the wall: 0.3 m/s × 25 ms = 7.5 mm would cross it.
    let near = ArmFeedback {
        tool_position_m: [0.498, 0.0, 0.4],
        ..far
    };
    let out = s.cycle(t(now + PERIOD_NS), &near);
    assert_eq!(out.linear[0], 0.0);
    assert_eq!(s.stats().workspace_output_limited_cycles, 1);
    let mut s = Streamer::new(boxed(BoxMode::Clip)).unwrap();
    s.submit_chunk(&constant([0.3, 0.0, 0.0, 0.0, 0.0, 0.0]), t(0))
        .unwrap();
    for k in 0..30 {
        s.cycle(t(k * PERIOD_NS / 8), &far);
    }
    let out = s.cycle(t(40 * PERIOD_NS / 8), &near);
    assert!(approx(out.linear[0] as f64, 0.002 / 0.025, 1e-6), "{out:?}");
}

#[test]
fn frames_tool_to_base_uses_measured_orientation() {
    let mut c = plain();
    c.frames.policy = Frame::Tool;
    c.frames.arm = Frame::Base;
    let mut s = Streamer::new(c.clone()).unwrap();
    s.submit_chunk(&constant([0.1, 0.0, 0.0, 0.0, 0.0, 0.2]), t(0))
        .unwrap();
    // Tool rotated +90° about base z: tool x = base y.
    let fb = ArmFeedback {
        tool_position_m: [0.0; 3],
        tool_orientation_xyzw: quat([0.0, 0.0, 1.0], std::f64::consts::FRAC_PI_2),
    };
    s.cycle(t(0), &fb);
    let tg = s.last_cycle().target;
    let want = [0.0, 0.1, 0.0, 0.0, 0.0, 0.2];
    for i in 0..6 {
        assert!((tg[i] - want[i] as f32 as f64).abs() < 1e-7, "{tg:?}");
    }
    // Base → tool: the inverse.
    c.frames.policy = Frame::Base;
    c.frames.arm = Frame::Tool;
    let mut s = Streamer::new(c).unwrap();
    s.submit_chunk(&constant([0.0, 0.1, 0.0, 0.0, 0.0, 0.0]), t(0))
        .unwrap();
    s.cycle(t(0), &fb);
    let tg = s.last_cycle().target;
    assert!(
        (tg[0] - 0.1f32 as f64).abs() < 1e-7 && tg[1].abs() < 1e-7,
        "{tg:?}"
    );
}

#[test]
fn frames_calibration_rotation_and_lever_arm() {
    let mut c = plain();
    // Policy axes rotated +90° about x relative to base: policy y = base z.
    c.frames.calib_rotation_xyzw = quat([1.0, 0.0, 0.0], std::f64::consts::FRAC_PI_2);
    let mut s = Streamer::new(c.clone()).unwrap();
    s.submit_chunk(&constant([0.0, 0.1, 0.0, 0.0, 0.0, 0.0]), t(0))
        .unwrap();
    s.cycle(t(0), &FB);
    let tg = s.last_cycle().target;
    assert!(
        tg[1].abs() < 1e-7 && (tg[2] - 0.1f32 as f64).abs() < 1e-7,
        "{tg:?}"
    );
    // Lever arm: the policy commands a point 0.1 m along x of the tool point, spinning about z
    // at 1 rad/s with that point still: the tool point moves at r × ω = (0, -0.1, 0).
    c.frames.calib_rotation_xyzw = [0.0, 0.0, 0.0, 1.0];
    c.frames.lever_arm_m = [0.1, 0.0, 0.0];
    let mut s = Streamer::new(c).unwrap();
    s.submit_chunk(&constant([0.0, 0.0, 0.0, 0.0, 0.0, 1.0]), t(0))
        .unwrap();
    s.cycle(t(0), &FB);
    let tg = s.last_cycle().target;
    assert!(
        approx(tg[1], -0.1, 1e-12) && tg[0] == 0.0 && tg[5] == 1.0,
        "{tg:?}"
    );
}

// ---------------------------------------------------------------------------------------------
// NaN / Inf, faults.

#[test]
fn non_finite_chunk_is_rejected_and_never_reaches_output() {
    let mut s = Streamer::new(plain()).unwrap();
    s.submit_chunk(&constant([0.1; 6]), t(0)).unwrap();
    for (k, bad) in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY]
        .into_iter()
        .enumerate()
    {
        let mut ch = constant([0.5; 6]);
        ch[3 + k][2] = bad;
        assert_eq!(
            s.submit_chunk(&ch, t(50 * MS)),
            Err(ChunkRejected::NonFinite {
                step: 3 + k,
                axis: 2
            })
        );
    }
    assert_eq!(s.stats().chunks_rejected_nonfinite, 3);
    assert_eq!(
        s.submit_flat(&[0.0; 10], t(50 * MS)),
        Err(ChunkRejected::WrongLength {
            got: 10,
            expected: 96
        })
    );
    for k in 0..40 {
        let o = s.cycle(t(k * PERIOD_NS), &FB).to_array();
        assert!(o.iter().all(|v| v.is_finite()));
        // Only the good chunk (0.1·axis scale... constant 0.1) can ever be approached.
        assert!(o.iter().all(|v| v.abs() <= 0.1 + 1e-6), "{o:?}");
    }
    // A NaN-only history: output stays exactly zero.
    let mut s = Streamer::new(plain()).unwrap();
    let mut ch = constant([0.5; 6]);
    ch[0][0] = f32::NAN;
    assert!(s.submit_chunk(&ch, t(0)).is_err());
    for k in 0..10 {
        assert_eq!(s.cycle(t(k * PERIOD_NS), &FB), Twist::ZERO);
    }
}

#[test]
fn invalid_feedback_gives_zero_twist() {
    let mut c = plain();
    c.frames.policy = Frame::Tool;
    let mut s = Streamer::new(c).unwrap();
    s.submit_chunk(&constant([0.2; 6]), t(0)).unwrap();
    for k in 0..10 {
        s.cycle(t(k * PERIOD_NS), &FB);
    }
    let bad = ArmFeedback {
        tool_orientation_xyzw: [f64::NAN, 0.0, 0.0, 1.0],
        ..FB
    };
    assert_eq!(s.cycle(t(10 * PERIOD_NS), &bad), Twist::ZERO);
    let bad = ArmFeedback {
        tool_orientation_xyzw: [0.0; 4],
        ..FB
    };
    assert_eq!(s.cycle(t(11 * PERIOD_NS), &bad), Twist::ZERO);
    assert_eq!(s.stats().feedback_invalid_cycles, 2);
    assert_eq!(s.last_cycle().source, Source::Fault);
    // Box enabled: a NaN position is a fault too.
    let mut s = Streamer::new(boxed(BoxMode::Zero)).unwrap();
    s.submit_chunk(&constant([0.2; 6]), t(0)).unwrap();
    let bad = ArmFeedback {
        tool_position_m: [f64::NAN, 0.0, 0.3],
        ..FB
    };
    assert_eq!(s.cycle(t(0), &bad), Twist::ZERO);
}

// ---------------------------------------------------------------------------------------------
// Determinism.

fn scripted_run(seed: u64) -> Vec<u32> {
    let mut c = boxed(BoxMode::Clip);
    c.frames.policy = Frame::Tool;
    c.limits.max_velocity = [0.3, 0.3, 0.3, 1.0, 1.0, 1.0];
    c.limits.max_acceleration = [1.0; 6];
    c.limits.max_jerk = [10.0; 6];
    let mut s = Streamer::new(c).unwrap();
    let mut rng = Rng(seed);
    let mut bits = Vec::new();
    let mut pos = [0.0f64; 3];
    for k in 0u64..4000 {
        let now = k * PERIOD_NS + (rng.next().abs() * 2e6) as u64; // jitter
        if k % 2 == 0 && !(600..700).contains(&k) {
            let ch: [[f32; 6]; 16] =
                std::array::from_fn(|_| std::array::from_fn(|_| (rng.next() * 0.4) as f32));
            let _ = s.submit_chunk(&ch, Timestamp(now.saturating_sub(30 * MS)));
        }
        let ang = rng.next() * 3.0;
        let fb = ArmFeedback {
            tool_position_m: pos,
            tool_orientation_xyzw: quat([0.0, 0.6, 0.8], ang),
        };
        let o = s.cycle(Timestamp(now), &fb);
        for i in 0..3 {
            pos[i] += o.linear[i] as f64 * 0.025;
        }
        bits.extend(o.to_array().map(f32::to_bits));
    }
    bits
}

#[test]
fn deterministic_bit_for_bit() {
    let a = scripted_run(11);
    let b = scripted_run(11);
    assert_eq!(a, b);
    assert_ne!(a, scripted_run(12));
}

// ---------------------------------------------------------------------------------------------
// Config.

#[test]
fn config_toml_roundtrip_and_unknown_fields() {
    let c = StreamerConfig::kinova_default();
    let text = toml::to_string(&c).unwrap();
    let back: StreamerConfig = toml::from_str(&text).unwrap();
    assert_eq!(back, c);
    let bad = text.replace("rate_hz", "rate_hertz");
    assert!(toml::from_str::<StreamerConfig>(&bad).is_err());
    let bad = format!("{text}\n[limits.extra]\nx = 1\n");
    assert!(toml::from_str::<StreamerConfig>(&bad).is_err());
}

#[test]
fn config_validation_names_the_field() {
    let mut c = StreamerConfig::kinova_default();
    c.limits.max_jerk[3] = 0.0;
    let e = Streamer::new(c).unwrap_err().to_string();
    assert!(e.contains("limits.max_jerk"), "{e}");
    let mut c = StreamerConfig::kinova_default();
    c.frames.calib_rotation_xyzw = [0.0, 0.0, 0.0, 2.0];
    assert!(
        Streamer::new(c)
            .unwrap_err()
            .to_string()
            .contains("calib_rotation_xyzw")
    );
    let mut c = StreamerConfig::kinova_default();
    c.chunk.steps = 65;
    assert!(
        Streamer::new(c)
            .unwrap_err()
            .to_string()
            .contains("chunk.steps")
    );
}
