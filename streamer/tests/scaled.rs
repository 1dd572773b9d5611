//! `Streamer::cycle_scaled` (a caller's target scale before limits and ruckig) and
//! `Streamer::continue_from` (a reconfigured streamer taking over the motion state).

mod common;

use awm_streamer::*;
use common::*;

const FB: ArmFeedback = ArmFeedback::IDENTITY;

#[test]
fn scale_one_is_bit_identical_to_cycle_and_scales_the_target() {
    let mut a = Streamer::new(plain()).unwrap();
    let mut b = Streamer::new(plain()).unwrap();
    let c = chunk(|k| 0.01 + k as f32 * 0.002);
    a.submit_chunk(&c, t(0)).unwrap();
    b.submit_chunk(&c, t(0)).unwrap();
    for k in 1..30 {
        let now = t(k * PERIOD_NS);
        assert_eq!(a.cycle(now, &FB), b.cycle_scaled(now, &FB, 1.0));
        assert_eq!(a.last_cycle(), b.last_cycle());
    }
    let mut s = Streamer::new(plain()).unwrap();
    s.submit_chunk(&constant([0.1, 0.0, -0.2, 0.0, 0.3, 0.0]), t(0))
        .unwrap();
    s.cycle_scaled(t(PERIOD_NS), &FB, 0.25);
    let target = s.last_cycle().target;
    for (got, want) in target.iter().zip([0.1f32, 0.0, -0.2, 0.0, 0.3, 0.0]) {
        assert!((got - want as f64 * 0.25).abs() < 1e-9, "{target:?}");
    }
    // Out-of-range scales are clamped; NaN is zero.
    s.cycle_scaled(t(2 * PERIOD_NS), &FB, f64::NAN);
    assert_eq!(s.last_cycle().target, [0.0; 6]);
    s.cycle_scaled(t(3 * PERIOD_NS), &FB, 7.0);
    assert!((s.last_cycle().target[0] - 0.1f32 as f64).abs() < 1e-9);
    // A decaying scale takes ruckig to rest without exceeding its limits.
    let mut prev = s.state().0;
    for k in 4..200u64 {
        let tw = s.cycle_scaled(t(k * PERIOD_NS), &FB, (-(k as f64) / 10.0).exp());
        let (v, _) = s.state();
        for i in 0..6 {
            let dv = (v[i] - prev[i]).abs();
            assert!(dv <= 50.0 * 0.025 + 1e-9, "axis {i}: Δv {dv}");
        }
        prev = v;
        assert!(tw.linear.iter().all(|x| x.is_finite()));
    }
    assert!(prev.iter().all(|v| v.abs() < 1e-6), "not at rest: {prev:?}");
}

#[test]
fn continue_from_carries_chunks_and_motion_state_over() {
    let mut old = Streamer::new(plain()).unwrap();
    for k in 0..5u64 {
        old.submit_chunk(
            &chunk(|s| 0.02 + (s + k as usize) as f32 * 0.001),
            t(k * 50 * MS),
        )
        .unwrap();
        old.cycle(t(k * 50 * MS + PERIOD_NS), &FB);
        old.cycle(t(k * 50 * MS + 2 * PERIOD_NS), &FB);
    }
    // Same configuration: the new one continues exactly like the old one would.
    let mut same = Streamer::new(plain()).unwrap();
    assert!(same.continue_from(&old));
    assert_eq!(same.state(), old.state());
    assert_eq!(same.stats(), old.stats());
    let mut reference = Streamer::new(plain()).unwrap();
    assert!(reference.continue_from(&old));
    for k in 10..40u64 {
        let now = t(k * PERIOD_NS);
        assert_eq!(same.cycle(now, &FB), reference.cycle(now, &FB));
    }
    // Lower limits and a smaller ring: the newest chunks are kept, the output obeys the new
    // clamp from the first cycle on, and the velocity continues from the old state.
    let mut cfg = plain();
    cfg.blend.capacity = 2;
    cfg.limits.max_velocity = [0.03; 6];
    let mut small = Streamer::new(cfg).unwrap();
    assert!(small.continue_from(&old));
    assert_eq!(small.state().0, old.state().0);
    let tw = small.cycle(t(250 * MS), &FB);
    assert!(
        tw.to_array().iter().all(|v| v.abs() <= 0.03 + 1e-7),
        "{tw:?}"
    );
    assert_eq!(small.last_cycle().chunks_blended, 2);
    // Another chunk shape: refused, nothing copied.
    let mut other = plain();
    other.chunk.steps = 8;
    let mut o = Streamer::new(other).unwrap();
    assert!(!o.continue_from(&old));
    assert_eq!(o.state(), ([0.0; 6], [0.0; 6]));
}
