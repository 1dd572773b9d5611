//! The ONNX Runtime engine (needs `ORT_DYLIB_PATH`; without it every test here prints a loud SKIP
//! and passes, or fails under `CI=true`: `awm_tests::skip_or_fail`). This process installs ONNX
//! Runtime; ort's API is process-global.

mod common;

use std::path::PathBuf;

use awm_core::alloc_count::{CountingAlloc, count};
use awm_onnx::{
    Contract, EngineConfig, EngineKind, GraphId, GraphSession, OnnxError, Pipeline, PipelineConfig,
    Provider, Runtime, TickError, TickInput,
};
use common::*;

#[global_allocator]
static A: CountingAlloc = CountingAlloc;

fn cfg() -> Option<EngineConfig> {
    match std::env::var_os("ORT_DYLIB_PATH") {
        Some(p) if !p.is_empty() => Some(EngineConfig {
            engine: EngineKind::OnnxRuntime,
            ort_library: Some(PathBuf::from(p)),
            ..EngineConfig::default()
        }),
        _ => {
            awm_tests::skip_or_fail(
                "ORT_DYLIB_PATH is not set: the ONNX Runtime engine was NOT tested \
                 (set it to libonnxruntime.so.1.31.1 from the PyPI wheel onnxruntime==1.31.1)",
            );
            None
        }
    }
}

#[test]
fn onnx_runtime_installs_and_tract_is_refused() {
    let Some(c) = cfg() else { return };
    let rt = Runtime::init(&c).unwrap();
    assert_eq!(rt.kind(), EngineKind::OnnxRuntime);
    eprintln!(
        "ONNX Runtime {} from {:?}, CUDA EP: {}",
        rt.version(),
        rt.library(),
        rt.cuda_available()
    );
    assert!(rt.version().starts_with("1."), "{}", rt.version());
    let e = Runtime::init(&EngineConfig::default()).unwrap_err();
    assert!(
        matches!(
            e,
            OnnxError::EngineConflict {
                active: "onnxruntime",
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn graphs_run_nan_is_detected_and_det_is_supported() {
    let Some(c) = cfg() else { return };
    let rt = Runtime::init(&c).unwrap();
    let contract = Contract::embedded().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "audio_encoder", &audio_encoder());
    let mut s = GraphSession::load(rt, &c, &contract, GraphId::AudioEncoder, &p, None).unwrap();
    assert_eq!(s.provider(), &Provider::Cpu);
    let x: Vec<f32> = (0..(T_IN * M)).map(|i| i as f32).collect();
    s.set_input(0, &x).unwrap();
    s.run().unwrap();
    assert_eq!(s.output(0)[7], 3.5);
    let p = write(dir.path(), "image_encoder", &image_encoder(true));
    let mut s = GraphSession::load(rt, &c, &contract, GraphId::ImageEncoder, &p, None).unwrap();
    s.input_mut(0).fill(-1.0);
    assert!(matches!(s.run(), Err(TickError::NonFinite(n)) if n.graph == GraphId::ImageEncoder));
    // tract rejects Det at load; ONNX Runtime runs it.
    let p = write(dir.path(), "image_encoder_det", &image_encoder_det());
    GraphSession::load(rt, &c, &contract, GraphId::ImageEncoder, &p, None).unwrap();
}

#[test]
fn cuda_is_tried_and_falls_back_to_cpu() {
    let Some(mut c) = cfg() else { return };
    c.cuda = true;
    let rt = Runtime::init(&c).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "policy_obs", &policy_obs());
    let s = GraphSession::load(
        rt,
        &c,
        &Contract::embedded().unwrap(),
        GraphId::PolicyObs,
        &p,
        None,
    )
    .unwrap();
    eprintln!("provider with cuda = true: {:?}", s.provider());
    if !rt.cuda_available() {
        assert!(
            matches!(s.provider(), Provider::CpuFallback(_)),
            "{:?}",
            s.provider()
        );
    }
}

#[test]
fn run_and_tick_allocate_nothing_on_the_rust_side() {
    let Some(c) = cfg() else { return };
    let dir = tempfile::tempdir().unwrap();
    write_all(dir.path(), false);
    let mut p = Pipeline::load(&PipelineConfig {
        engine: c,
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
        let ((), n) = count(|| {
            for _ in 0..10 {
                s.run().unwrap();
            }
        });
        assert_eq!(n, 0, "{g}: Rust allocations in 10 runs");
    }
    let ((), n) = count(|| {
        for _ in 0..10 {
            p.tick(&inp, &mut out).unwrap();
        }
    });
    assert_eq!(n, 0, "Rust allocations in 10 ticks");

    // Three policy samples and their median, each with a kept prefix of the previous chunk,
    // and a policy_obs that reads the tool position: the buffers are the load's.
    write(dir.path(), "policy_obs", &policy_obs_tool());
    let mut p = Pipeline::load(&PipelineConfig {
        engine: cfg().unwrap(),
        model_dir: dir.path().to_path_buf(),
        policy_samples: 3,
        policy_prefix_steps: 2,
        ..PipelineConfig::default()
    })
    .unwrap();
    assert!(p.wants_tool_position());
    let mut prev = out.actions.clone();
    for _ in 0..3 {
        p.set_policy_prefix(&prev, 1).unwrap();
        p.set_tool_position([0.4, 0.0, 0.3]);
        p.tick(&inp, &mut out).unwrap();
        prev.copy_from_slice(&out.actions);
    }
    let ((), n) = count(|| {
        for k in 0..10 {
            p.set_policy_prefix(&prev, 1).unwrap();
            p.set_tool_position([0.4, 0.0, 0.3 + 0.001 * k as f32]);
            p.tick(&inp, &mut out).unwrap();
            prev.copy_from_slice(&out.actions);
        }
    });
    assert_eq!(
        n, 0,
        "Rust allocations in 10 ticks of 3 policy samples with a prefix and the tool position"
    );
}
