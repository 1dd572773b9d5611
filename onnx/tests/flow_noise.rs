//! Integrators on analytic fields in pure Rust, and the seeded noise.

use awm_onnx::{FlowScratch, Integrator, Noise, integrate};

/// dx/dt = x + t, x(0) = x0  →  x(1) = (x0 + 1)e − 2.
fn solve(scheme: Integrator, steps: u32, x0: f32) -> f32 {
    let mut x = [x0];
    let mut s = FlowScratch::new(1);
    integrate::<()>(scheme, steps, &mut x, &mut s, |t, x, v, _| {
        v[0] = x[0] + t;
        Ok(())
    })
    .unwrap();
    x[0]
}

#[test]
fn euler_matches_its_recurrence_and_converges_first_order() {
    let x0 = 0.3_f32;
    for steps in [1u32, 2, 4, 10] {
        let mut x = x0;
        let dt = 1.0 / steps as f32;
        for k in 0..steps {
            let t = (k as f64 / steps as f64) as f32;
            x += dt * (x + t);
        }
        assert_eq!(solve(Integrator::Euler, steps, x0), x);
    }
    let exact = (x0 as f64 + 1.0) * std::f64::consts::E - 2.0;
    let e10 = (solve(Integrator::Euler, 10, x0) as f64 - exact).abs();
    let e20 = (solve(Integrator::Euler, 20, x0) as f64 - exact).abs();
    assert!((e10 / e20 - 2.0).abs() < 0.2, "Euler order: {e10} / {e20}");
}

#[test]
fn heun_and_midpoint_converge_second_order() {
    let x0 = -0.7_f32;
    let exact = (x0 as f64 + 1.0) * std::f64::consts::E - 2.0;
    for scheme in [Integrator::Heun, Integrator::Midpoint] {
        let e5 = (solve(scheme, 5, x0) as f64 - exact).abs();
        let e10 = (solve(scheme, 10, x0) as f64 - exact).abs();
        let eu = (solve(Integrator::Euler, 10, x0) as f64 - exact).abs();
        assert!(
            (e5 / e10 - 4.0).abs() < 0.6,
            "{scheme:?} order: {e5} / {e10}"
        );
        assert!(e10 * 10.0 < eu, "{scheme:?} {e10} vs Euler {eu}");
    }
    assert_eq!(Integrator::Heun.evals_per_step(), 2);
}

#[test]
fn integration_stops_at_the_first_error() {
    let mut x = [0.0_f32; 3];
    let mut s = FlowScratch::new(3);
    let mut calls = 0;
    let r = integrate(Integrator::Heun, 8, &mut x, &mut s, |_, _, _, k| {
        calls += 1;
        if k == 3 { Err(k) } else { Ok(()) }
    });
    assert_eq!(r, Err(3));
    assert_eq!(calls, 4);
}

#[test]
fn noise_is_deterministic_and_standard_normal() {
    let mut a = Noise::new(42);
    let mut b = Noise::new(42);
    let mut c = Noise::new(43);
    let mut va = vec![0.0_f32; 100_000];
    let mut vb = vec![0.0_f32; 100_000];
    let mut vc = vec![0.0_f32; 100_000];
    a.fill_normal(&mut va);
    b.fill_normal(&mut vb);
    c.fill_normal(&mut vc);
    assert_eq!(va, vb);
    assert_ne!(va, vc);
    let n = va.len() as f64;
    let mean = va.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = va.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    assert!(
        mean.abs() < 0.02 && (var - 1.0).abs() < 0.02,
        "{mean} {var}"
    );
    // Pinned values: the sequence must never change across platforms or releases (replays).
    let mut g = Noise::new(0);
    let first: Vec<u64> = (0..3).map(|_| g.next_u64()).collect();
    assert_eq!(
        first,
        [0x99EC5F36CB75F2B4, 0xBF6E1F784956452A, 0x1A5F849D4933E6E0]
    );
}
