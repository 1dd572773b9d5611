//! The bundled MIDI world model (`models/midi/midi_world_model.onnx`, graph `midi_world_model`)
//! through awm-onnx: the inputs of `models/midi/parity.json`, rebuilt from its control-grid rows by
//! the grid rule of CONTRACT.md ("The MIDI grid"), must give onnxruntime's outputs (written by
//! `onnx/python/train_midi.py train`) within 1e-4, on tract and, when `ORT_DYLIB_PATH` names the
//! library, on ONNX Runtime.
//!
//! ort's backend is process-global, so the parent test re-runs this test binary once per engine
//! (`child_run`, driven by environment variables), as `parity.rs` does.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use awm_onnx::{Contract, EngineConfig, EngineKind, GraphId, GraphSession, Runtime};

const TOL: f64 = 1e-4;
const K_KEYS: usize = 88;
/// RoboPianist's control timestep (s).
const CONTROL_DT: f64 = 0.05;

fn models() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("models/midi")
}

fn fixture() -> serde_json::Value {
    let p = models().join("parity.json");
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap()
}

fn uint(v: &serde_json::Value, key: &str) -> usize {
    v[key]
        .as_u64()
        .unwrap_or_else(|| panic!("parity.json: {key} is not an integer")) as usize
}

fn floats(v: &serde_json::Value, key: &str) -> Vec<f32> {
    v[key]
        .as_array()
        .unwrap_or_else(|| panic!("parity.json: {key} is not a list"))
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

/// The world model's input at control step `t`, by the grid rule: past block `b` (0 = oldest)
/// covers control steps `t - (P-1-b)*k - k + 1 ..= t - (P-1-b)*k`; a key is on in the block if it
/// is on in any of them; steps before 0 are off. `keys_on(s)` lists the keys on at step `s >= 0`.
fn past_blocks(keys_on: impl Fn(usize) -> Vec<usize>, t: usize, p: usize, k: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; p * K_KEYS];
    for b in 0..p {
        let hi = t as i64 - ((p - 1 - b) * k) as i64;
        for s in (hi - k as i64 + 1).max(0)..=hi {
            for key in keys_on(s as usize) {
                out[b * K_KEYS + key] = 1.0;
            }
        }
    }
    out
}

/// A case's past input from its control rows (`control_rows_keys_on[i]` is step
/// `control_rows_start + i`; earlier steps lie before the song's start).
fn case_past(case: &serde_json::Value, p: usize, k: usize) -> Vec<f32> {
    let start = uint(case, "control_rows_start");
    let t = uint(case, "t");
    let rows = case["control_rows_keys_on"].as_array().unwrap();
    assert_eq!(
        rows.len(),
        t + 1 - start,
        "rows cover control_rows_start ..= t"
    );
    assert!(
        start == 0 || start + p * k == t + 1,
        "the rows reach back P*k steps"
    );
    past_blocks(
        |s| {
            if s < start {
                return Vec::new();
            }
            rows[s - start]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_u64().unwrap() as usize)
                .collect()
        },
        t,
        p,
        k,
    )
}

fn max_diff(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y as f64).abs())
        .fold(0.0, f64::max)
}

fn ort_path() -> Option<PathBuf> {
    std::env::var_os("ORT_DYLIB_PATH")
        .filter(|p| !p.is_empty())
        .map(PathBuf::from)
}

#[test]
fn the_grid_rule_rebuilds_the_fixture_inputs() {
    let f = fixture();
    let (p, k) = (uint(&f, "P"), uint(&f, "k"));
    assert_eq!(uint(&f, "K"), K_KEYS);
    let cases = f["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 3);
    for case in cases {
        let want = floats(case, "past_roll");
        let got = case_past(case, p, k);
        assert_eq!(got, want, "{} t = {}", case["song"], case["t"]);
        assert!(want.contains(&1.0), "a case hears some notes");
    }
    // The rule on a hand-made roll: k = 2, P = 3, key 5 on at steps 0 and 3, key 7 at step 4.
    let on = |s: usize| match s {
        0 | 3 => vec![5],
        4 => vec![7],
        _ => vec![],
    };
    let got = past_blocks(on, 4, 3, 2);
    // blocks: steps -1..0 (key 5), 1..2 (none), 3..4 (keys 5 and 7)
    let mut want = vec![0.0; 3 * K_KEYS];
    want[5] = 1.0;
    want[2 * K_KEYS + 5] = 1.0;
    want[2 * K_KEYS + 7] = 1.0;
    assert_eq!(got, want);
}

/// Child: load the model on the engine in AWM_MIDI_ENGINE, run every case, compare.
#[test]
fn child_run() {
    let Some(engine) = std::env::var_os("AWM_MIDI_ENGINE") else {
        return; // not a child run
    };
    let cfg = EngineConfig {
        engine: if engine == "tract" {
            EngineKind::Tract
        } else {
            EngineKind::OnnxRuntime
        },
        ort_library: ort_path(),
        warmup_runs: 1,
        ..EngineConfig::default()
    };
    let rt = Runtime::init(&cfg).unwrap();
    let f = fixture();
    let (p, k, fs) = (uint(&f, "P"), uint(&f, "k"), uint(&f, "F"));
    let path = models().join(f["model"].as_str().unwrap());
    let t0 = Instant::now();
    let mut s = GraphSession::load(
        rt,
        &cfg,
        &Contract::embedded().unwrap(),
        GraphId::MidiWorldModel,
        &path,
        None,
    )
    .unwrap();
    eprintln!(
        "{}: loaded {} in {:.1} s (one warm-up run included)",
        rt.version(),
        path.display(),
        t0.elapsed().as_secs_f64()
    );
    let meta = s.meta().clone();
    assert_eq!(meta.graph, "midi_world_model");
    assert!(meta.trained);
    assert_eq!(meta.dims["P"] as usize, p);
    assert_eq!(meta.dims["F"] as usize, fs);
    assert_eq!(meta.dims["K"] as usize, K_KEYS);
    assert_eq!(
        meta.inputs,
        vec![("past_roll".to_string(), vec![1, p, K_KEYS])]
    );
    assert_eq!(
        meta.outputs,
        vec![("future_prob".to_string(), vec![1, fs, K_KEYS])]
    );
    let step_s: f64 = meta.raw["awm.midi_step_s"].parse().unwrap();
    assert_eq!((step_s / CONTROL_DT).round() as usize, k, "awm.midi_step_s");
    assert_eq!(
        meta.raw["awm.midi_step_s"],
        f["midi_step_s"].as_str().unwrap()
    );
    for case in f["cases"].as_array().unwrap() {
        s.set_input(0, &case_past(case, p, k)).unwrap();
        let t1 = Instant::now();
        s.run().unwrap();
        let run_ms = t1.elapsed().as_secs_f64() * 1e3;
        let want = floats(case, "future_prob");
        let d = max_diff(s.output(0), &want);
        eprintln!(
            "{engine:?} {} t = {}: max|diff| vs onnxruntime (Python) = {d:.2e}, run {run_ms:.1} ms",
            case["song"], case["t"]
        );
        assert!(d <= TOL, "{engine:?} {}: {d:.3e} > {TOL}", case["song"]);
        assert!(s.output(0).iter().all(|v| (0.0..=1.0).contains(v)));
    }
}

fn run_child(engine: &str) {
    let st = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "child_run", "--nocapture", "--test-threads=1"])
        .env("AWM_MIDI_ENGINE", engine)
        .status()
        .unwrap();
    assert!(st.success(), "{engine} child failed");
}

#[test]
fn bundled_midi_world_model_matches_onnxruntime_on_both_engines() {
    if std::env::var_os("AWM_MIDI_ENGINE").is_some() {
        return;
    }
    run_child("tract");
    if ort_path().is_some() {
        run_child("onnxruntime");
    } else {
        awm_tests::skip_or_fail(
            "(partial) ORT_DYLIB_PATH is not set: the MIDI world model ran on tract only; \
             ONNX Runtime NOT tested",
        );
    }
}
