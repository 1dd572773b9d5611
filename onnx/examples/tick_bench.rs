//! Per-graph and per-tick latency of the bundled graphs on one engine (one engine per process:
//! run it once per engine).
//!
//!     cargo run --release -p awm-onnx --example tick_bench -- [tract|onnxruntime] [models_dir] [iters]
//!
//! `onnxruntime` takes the library from ORT_DYLIB_PATH. Prints p50/p99/max in µs, one line per graph
//! and one for the whole tick (default step counts), after the sessions' warm-up.

use std::time::Instant;

use awm_onnx::{EngineConfig, EngineKind, GraphId, Noise, Pipeline, PipelineConfig, TickInput};

fn stats(name: &str, mut v: Vec<f64>) {
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    println!(
        "{name:20} n={:5} p50={:9.1} p99={:9.1} max={:9.1} µs",
        v.len(),
        q(0.5),
        q(0.99),
        v[v.len() - 1]
    );
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let engine = match args.get(1).map(String::as_str) {
        None | Some("tract") => EngineKind::Tract,
        Some("onnxruntime" | "ort") => EngineKind::OnnxRuntime,
        Some(other) => return Err(format!("unknown engine {other:?} (tract | onnxruntime)").into()),
    };
    let models = args
        .get(2)
        .cloned()
        .unwrap_or_else(|| "onnx/models/realtime".into());
    let iters: usize = args.get(3).map_or(Ok(200), |s| s.parse())?;
    let mut p = Pipeline::load(&PipelineConfig {
        engine: EngineConfig {
            engine,
            ..EngineConfig::default()
        },
        model_dir: models.into(),
        ..PipelineConfig::default()
    })?;
    let d = p.dims();
    println!(
        "engine {} ({}), steps world {} policy {}, {iters} iterations",
        engine.name(),
        awm_onnx::Runtime::current().map_or("?", |r| r.version()),
        p.world_steps(),
        p.policy_steps()
    );
    let mut noise = Noise::new(1);
    let mut spec = vec![0.0; d.t_in * d.m];
    let mut image = vec![0.0; 3 * 224 * 224];
    let mut fc = vec![0.0; d.l_out * d.c_f];
    noise.fill_normal(&mut spec);
    noise.fill_normal(&mut image);
    noise.fill_normal(&mut fc);
    let inp = TickInput {
        spec: &spec,
        image: &image,
        frame_cond: &fc,
    };
    let mut out = p.new_output();
    p.tick(&inp, &mut out)?; // fills every session's inputs with realistic values
    for g in GraphId::ALL {
        let s = p.session_mut(g);
        let v: Vec<f64> = (0..iters)
            .map(|_| {
                let t = Instant::now();
                let _ = s.run();
                t.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        stats(g.name(), v);
    }
    let v: Vec<f64> = (0..iters)
        .map(|_| {
            let t = Instant::now();
            let _ = p.tick(&inp, &mut out);
            t.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    stats("tick", v);
    Ok(())
}
