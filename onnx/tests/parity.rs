//! Engine parity (tract vs ONNX Runtime) and PyTorch parity, within 1e-4.
//!
//! ort's backend is process-global, so the parent test re-executes this test binary once per engine
//! (`child_dump`, driven by environment variables); each child loads every graph, runs it on the
//! PyTorch fixture inputs (or seeded inputs for the tiny graphs) plus the whole tick, and writes the
//! outputs as .npy; the parent compares them.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use awm_audio::npy::{read_npy, write_npy_f32};
use awm_onnx::{
    Contract, EngineConfig, EngineKind, GraphId, GraphSession, Noise, Pipeline, PipelineConfig,
    Runtime, TickInput,
};

const TOL: f64 = 1e-4;

fn bundled() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("models/realtime")
}

fn ort_path() -> Option<PathBuf> {
    std::env::var_os("ORT_DYLIB_PATH")
        .filter(|p| !p.is_empty())
        .map(PathBuf::from)
}

/// graph name -> file, from `<dir>/manifest.json`.
fn manifest(dir: &Path) -> Option<(BTreeMap<String, PathBuf>, serde_json::Value)> {
    let text = std::fs::read_to_string(dir.join("manifest.json")).ok()?;
    let m: serde_json::Value = serde_json::from_str(&text).ok()?;
    let mut files = BTreeMap::new();
    for (g, v) in m["graphs"].as_object()? {
        let f = v["file"]
            .as_str()
            .map_or_else(|| format!("{g}.onnx"), str::to_string);
        files.insert(g.clone(), dir.join(f));
    }
    Some((files, m))
}

fn read_f32(p: &Path) -> Vec<f32> {
    read_npy(p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .data
        .iter()
        .map(|&v| v as f32)
        .collect()
}

/// Child: dump every graph's outputs and the tick's outputs for the engine in AWM_PARITY_ENGINE.
#[test]
fn child_dump() {
    let (Some(engine), Some(models), Some(out)) = (
        std::env::var_os("AWM_PARITY_ENGINE"),
        std::env::var_os("AWM_PARITY_MODELS"),
        std::env::var_os("AWM_PARITY_OUT"),
    ) else {
        return; // not a child run
    };
    let (models, out) = (PathBuf::from(models), PathBuf::from(out));
    let kind = if engine == "tract" {
        EngineKind::Tract
    } else {
        EngineKind::OnnxRuntime
    };
    let cfg = EngineConfig {
        engine: kind,
        ort_library: ort_path(),
        ..EngineConfig::default()
    };
    let rt = Runtime::init(&cfg).unwrap();
    let contract = Contract::embedded().unwrap();
    let (files, _) = manifest(&models).expect("manifest.json");
    let fixtures = models.join("parity");
    for (g, path) in &files {
        let id = GraphId::from_name(g).expect("graph name");
        let mut s = GraphSession::load(rt, &cfg, &contract, id, path, None).unwrap();
        let mut noise = Noise::new(id as u64 + 1);
        for (i, (name, shape)) in s.meta().inputs.clone().iter().enumerate() {
            let f = fixtures.join(format!("{g}.{name}.in.npy"));
            let data = if f.exists() {
                read_f32(&f)
            } else {
                let mut v = vec![0.0; shape.iter().product()];
                noise.fill_normal(&mut v);
                v
            };
            s.set_input(i, &data).unwrap();
        }
        s.run().unwrap();
        for (i, (name, shape)) in s.meta().outputs.iter().enumerate() {
            write_npy_f32(&out.join(format!("{g}.{name}.out.npy")), shape, s.output(i)).unwrap();
        }
    }
    // The whole tick on the PyTorch tick fixture, with its noise and step counts.
    let tick_in = |n: &str| fixtures.join(format!("tick.{n}.in.npy"));
    if tick_in("spec").exists() {
        let pj: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(fixtures.join("parity.json")).unwrap())
                .unwrap();
        let mut p = Pipeline::load(&PipelineConfig {
            engine: cfg.clone(),
            model_dir: models.clone(),
            world_steps: pj["world_model_steps"].as_u64().map(|v| v as u32),
            policy_steps: pj["policy_steps"].as_u64().map(|v| v as u32),
            ..PipelineConfig::default()
        })
        .unwrap();
        let (spec, image, fc) = (
            read_f32(&tick_in("spec")),
            read_f32(&tick_in("image")),
            read_f32(&tick_in("frame_cond")),
        );
        let mut o = p.new_output();
        p.tick_with_noise(
            &TickInput {
                spec: &spec,
                image: &image,
                frame_cond: &fc,
            },
            &read_f32(&tick_in("noise_wm")),
            &read_f32(&tick_in("noise_policy")),
            &mut o,
        )
        .unwrap();
        for (name, v) in [
            ("actions", &o.actions),
            ("current_latents", &o.current_latents),
            ("future_latents", &o.future_latents),
            ("predicted_spec", &o.predicted_spec),
            ("image_features", &o.image_features),
            ("obs_cond", &o.obs_cond),
        ] {
            write_npy_f32(&out.join(format!("tick.{name}.out.npy")), &[v.len()], v).unwrap();
        }
    }
}

fn run_child(engine: &str, models: &Path, out: &Path) {
    let exe = std::env::current_exe().unwrap();
    let st = Command::new(exe)
        .args(["--exact", "child_dump", "--nocapture", "--test-threads=1"])
        .env("AWM_PARITY_ENGINE", engine)
        .env("AWM_PARITY_MODELS", models)
        .env("AWM_PARITY_OUT", out)
        .status()
        .unwrap();
    assert!(
        st.success(),
        "{engine} child failed on {}",
        models.display()
    );
}

fn max_diff(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y as f64).abs())
        .fold(0.0, f64::max)
}

/// Compares every `.out.npy` of `a` with the same file in `b`; returns how many were compared.
fn compare_dirs(what: &str, a: &Path, b: &Path) -> usize {
    let mut n = 0;
    let mut bad = Vec::new();
    for e in std::fs::read_dir(a).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        if !name.ends_with(".out.npy") {
            continue;
        }
        let q = b.join(&name);
        if !q.exists() {
            continue;
        }
        let d = max_diff(&read_f32(&p), &read_f32(&q));
        eprintln!("{what}: {name:45} max|diff| = {d:.3e}");
        if d.is_nan() || d > TOL {
            bad.push(format!("{name}: {d:.3e}"));
        }
        n += 1;
    }
    assert!(bad.is_empty(), "{what}: over {TOL}: {bad:?}");
    n
}

fn engines() -> Vec<&'static str> {
    if ort_path().is_some() {
        vec!["tract", "onnxruntime"]
    } else {
        awm_tests::skip_or_fail(
            "(partial) ORT_DYLIB_PATH is not set: only tract is checked; \
             tract vs ONNX Runtime parity NOT tested",
        );
        vec!["tract"]
    }
}

#[test]
fn engines_agree_on_the_tiny_graphs() {
    if std::env::var_os("AWM_PARITY_ENGINE").is_some() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    // Writes the graphs and their manifest (file names and SHA-256).
    common::write_all(dir.path(), false);
    let engines = engines();
    let outs: Vec<tempfile::TempDir> = engines
        .iter()
        .map(|_| tempfile::tempdir().unwrap())
        .collect();
    for (e, o) in engines.iter().zip(&outs) {
        run_child(e, dir.path(), o.path());
    }
    if outs.len() == 2 {
        assert_eq!(
            compare_dirs("tiny tract vs ort", outs[0].path(), outs[1].path()),
            6
        );
    }
}

#[test]
fn bundled_graphs_match_pytorch_and_each_other() {
    if std::env::var_os("AWM_PARITY_ENGINE").is_some() {
        return;
    }
    let models = bundled();
    let Some((files, _)) = manifest(&models) else {
        awm_tests::skip_or_fail(format!(
            "{} has no manifest.json: bundled-graph parity NOT tested",
            models.display()
        ));
        return;
    };
    eprintln!("bundled graphs: {:?}", files.keys().collect::<Vec<_>>());
    let fixtures = models.join("parity");
    let engines = engines();
    let outs: Vec<tempfile::TempDir> = engines
        .iter()
        .map(|_| tempfile::tempdir().unwrap())
        .collect();
    for (e, o) in engines.iter().zip(&outs) {
        run_child(e, &models, o.path());
        if fixtures.join("parity.json").exists() {
            let n = compare_dirs(&format!("{e} vs torch"), o.path(), &fixtures);
            eprintln!("{e}: {n} outputs compared with the PyTorch fixtures");
            assert!(n >= files.len(), "{e}: only {n} fixtures compared");
            if fixtures.join("tick.spec.in.npy").exists() {
                assert!(o.path().join("tick.actions.out.npy").exists());
            }
        } else {
            awm_tests::skip_or_fail(format!(
                "(partial) no {}/parity.json: PyTorch parity NOT tested",
                fixtures.display()
            ));
        }
    }
    if outs.len() == 2 {
        compare_dirs("bundled tract vs ort", outs[0].path(), outs[1].path());
    }
}
