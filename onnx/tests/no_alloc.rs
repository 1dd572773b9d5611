//! Allocation counts of the per-run path after warm-up, on the tract engine.
//!
//! The crate's own code (integration, noise, copies, the raw `Run` call) allocates nothing: proven
//! with a pure-Rust field. ort-tract allocates inside its `Run` (it clones every input tensor into
//! a new tract tensor, returns each output as a newly boxed value, and tract's plan allocates its
//! intermediate tensors); those counts are measured and printed here, and must stay constant per
//! run (no growth). On ONNX Runtime the Rust side allocates nothing (see `ort_engine.rs`).

mod common;

use awm_core::alloc_count::{CountingAlloc, count};
use awm_onnx::{
    FlowScratch, GraphId, Integrator, Noise, Pipeline, PipelineConfig, TickInput, integrate,
};
use common::*;

#[global_allocator]
static A: CountingAlloc = CountingAlloc;

#[test]
fn integration_and_noise_allocate_nothing() {
    let mut x = vec![0.0_f32; 96];
    let mut s = FlowScratch::new(96);
    let mut noise = Noise::new(1);
    for scheme in [Integrator::Euler, Integrator::Heun, Integrator::Midpoint] {
        let ((), n) = count(|| {
            noise.fill_normal(&mut x);
            integrate::<()>(scheme, 10, &mut x, &mut s, |t, x, v, _| {
                for (vi, xi) in v.iter_mut().zip(x) {
                    *vi = -xi + t;
                }
                Ok(())
            })
            .unwrap();
        });
        assert_eq!(n, 0, "{scheme:?}");
    }
}

#[test]
fn tract_run_and_tick_allocation_counts() {
    let dir = tempfile::tempdir().unwrap();
    write_all(dir.path(), false);
    let mut p = Pipeline::load(&PipelineConfig {
        model_dir: dir.path().to_path_buf(),
        ..PipelineConfig::default()
    })
    .unwrap();
    let mut out = p.new_output();
    let spec = vec![0.1_f32; (T_IN * M) as usize];
    let fc = vec![0.0_f32; (L_OUT * C_F) as usize];
    let img = vec![0.5_f32; 3 * 224 * 224];
    let inp = TickInput {
        spec: &spec,
        image: &img,
        frame_cond: &fc,
    };
    for _ in 0..3 {
        p.tick(&inp, &mut out).unwrap();
    }
    for g in GraphId::ALL {
        let s = p.session_mut(g);
        let counts: Vec<u64> = (0..10).map(|_| count(|| s.run().unwrap()).1).collect();
        eprintln!("tract {g}: allocations per run (ort-tract/tract internals) = {counts:?}");
        assert!(
            counts.iter().all(|&c| c == counts[0]),
            "{g}: not constant: {counts:?}"
        );
    }
    let counts: Vec<u64> = (0..5)
        .map(|_| count(|| p.tick(&inp, &mut out).unwrap()).1)
        .collect();
    eprintln!("tract tick (4+4 Euler steps, 14 runs): allocations = {counts:?}");
    assert!(
        counts.iter().all(|&c| c == counts[0]),
        "tick: not constant: {counts:?}"
    );
}
