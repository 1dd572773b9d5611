//! The tract engine (this test binary's process installs tract; ort's API is process-global).

mod common;

use std::path::Path;

use awm_onnx::{
    Contract, EngineConfig, EngineKind, GraphId, GraphSession, Integrator, Noise, NoiseMode,
    OnnxError, Pipeline, PipelineConfig, Runtime, TickError, TickInput,
};
use common::*;

fn rt() -> &'static Runtime {
    Runtime::init(&EngineConfig::default()).unwrap()
}

/// The pipeline of the synthetic graphs (`common::write_all`), with its folder.
fn synthetic_pipeline() -> (tempfile::TempDir, Pipeline) {
    let dir = tempfile::tempdir().unwrap();
    write_all(dir.path(), true);
    let p = Pipeline::load(&PipelineConfig {
        model_dir: dir.path().to_path_buf(),
        ..PipelineConfig::default()
    })
    .unwrap();
    (dir, p)
}

fn load(id: GraphId, path: &Path) -> Result<GraphSession, OnnxError> {
    GraphSession::load(
        rt(),
        &EngineConfig::default(),
        &Contract::embedded().unwrap(),
        id,
        path,
        None,
    )
}

#[test]
fn tract_is_the_default_and_the_other_engine_is_refused() {
    let r = rt();
    assert_eq!(r.kind(), EngineKind::Tract);
    assert!(r.version().contains("tract"), "{}", r.version());
    let e = Runtime::init(&EngineConfig {
        engine: EngineKind::OnnxRuntime,
        ..EngineConfig::default()
    })
    .unwrap_err();
    assert!(
        matches!(
            e,
            OnnxError::EngineConflict {
                active: "tract",
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn graphs_run_and_outputs_are_right() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "audio_encoder", &audio_encoder());
    let mut s = load(GraphId::AudioEncoder, &p).unwrap();
    assert!(s.runs() >= 3, "warm-up runs");
    let x: Vec<f32> = (0..(T_IN * M)).map(|i| i as f32).collect();
    s.set_input(0, &x).unwrap();
    s.run().unwrap();
    let want: Vec<f32> = x.iter().map(|v| v * 0.5).collect();
    assert_eq!(s.output(0), &want[..]);
    // A wrong-length buffer is an error value, not a panic.
    assert_eq!(
        s.set_input(0, &x[1..]),
        Err(TickError::BadBuffer(GraphId::AudioEncoder))
    );
}

fn analytic_run(s: &mut GraphSession, scheme: Integrator, steps: u32, x0: &[f32]) -> Vec<f32> {
    let mut x = x0.to_vec();
    let mut scratch = awm_onnx::FlowScratch::new(x.len());
    awm_onnx::integrate(scheme, steps, &mut x, &mut scratch, |t, x, v, k| {
        s.set_input(1, x)?;
        s.input_mut(2).fill(t);
        s.run_step(k)?;
        v.copy_from_slice(s.output(0));
        Ok::<(), TickError>(())
    })
    .unwrap();
    x
}

#[test]
fn euler_and_heun_through_a_graph_on_an_analytic_field() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "policy_field", &policy_field_analytic());
    let mut s = load(GraphId::PolicyField, &p).unwrap();
    let n = (H * A) as usize;
    let x0: Vec<f32> = (0..n).map(|i| (i as f32 / n as f32) - 0.5).collect();
    let exact: Vec<f64> = x0
        .iter()
        .map(|&x| (x as f64 + 1.0) * std::f64::consts::E - 2.0)
        .collect();
    let err = |x: &[f32]| -> f64 {
        x.iter()
            .zip(&exact)
            .map(|(&a, &b)| (a as f64 - b).abs())
            .fold(0.0, f64::max)
    };
    // Euler through the graph equals Euler in plain Rust, bit for bit.
    let steps = 8;
    let mut want = x0.clone();
    for k in 0..steps {
        let t = (k as f64 / steps as f64) as f32;
        for x in want.iter_mut() {
            *x += (1.0 / steps as f32) * (*x + t);
        }
    }
    let euler = analytic_run(&mut s, Integrator::Euler, steps, &x0);
    assert_eq!(euler, want);
    let heun = analytic_run(&mut s, Integrator::Heun, steps, &x0);
    let mid = analytic_run(&mut s, Integrator::Midpoint, steps, &x0);
    let (ee, eh, em) = (err(&euler), err(&heun), err(&mid));
    eprintln!("max error at 8 steps: euler {ee:.2e}, heun {eh:.2e}, midpoint {em:.2e}");
    assert!(ee > 0.05 && eh < 0.01 && em < 0.01, "{ee} {eh} {em}");
}

#[test]
fn nan_and_inf_outputs_are_error_values_naming_the_graph() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "image_encoder", &image_encoder(true));
    let mut s = load(GraphId::ImageEncoder, &p).unwrap();
    s.input_mut(0).fill(-1.0); // log(-1) = NaN
    match s.run() {
        Err(TickError::NonFinite(n)) => {
            assert_eq!(n.graph, GraphId::ImageEncoder);
            assert_eq!(n.index, 0);
        }
        other => panic!("expected NonFinite, got {other:?}"),
    }
    s.input_mut(0).fill(0.0); // log(0) = -inf
    assert!(matches!(s.run(), Err(TickError::NonFinite(_))));
    s.input_mut(0).fill(2.0);
    s.run().unwrap();
    assert!((s.output(0)[0] - 2f32.ln()).abs() < 1e-6);
}

#[test]
fn nan_in_a_tick_leaves_the_callers_outputs_untouched() {
    let (_dir, mut p) = synthetic_pipeline();
    let mut out = p.new_output();
    let spec = vec![0.1_f32; (T_IN * M) as usize];
    let fc = vec![0.0_f32; (L_OUT * C_F) as usize];
    let good = vec![1.5_f32; 3 * 224 * 224];
    p.tick(
        &TickInput {
            spec: &spec,
            image: &good,
            frame_cond: &fc,
        },
        &mut out,
    )
    .unwrap();
    let before = out.clone();
    let bad = vec![-1.0_f32; 3 * 224 * 224];
    let e = p
        .tick(
            &TickInput {
                spec: &spec,
                image: &bad,
                frame_cond: &fc,
            },
            &mut out,
        )
        .unwrap_err();
    assert!(
        matches!(e, TickError::NonFinite(n) if n.graph == GraphId::ImageEncoder),
        "{e}"
    );
    assert_eq!(
        e.to_string(),
        "graph image_encoder: non-finite output at element 0 (step 0)"
    );
    assert_eq!(out, before);
}

/// Writes `g` as the image encoder, loads it on tract and returns the load error's text and the
/// file (the error must be an `OnnxError::Load` of the tract engine).
fn tract_load_error(
    g: &awm_onnx::proto::build::Graph,
) -> (String, tempfile::TempDir, std::path::PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "image_encoder", g);
    let e = load(GraphId::ImageEncoder, &p).unwrap_err();
    assert!(
        matches!(
            e,
            OnnxError::Load {
                engine: "tract",
                ..
            }
        ),
        "{e:?}"
    );
    (e.to_string(), dir, p)
}

#[test]
fn unsupported_operator_names_graph_and_op() {
    let (s, _dir, _) = tract_load_error(&image_encoder_det());
    assert!(
        s.contains("graph image_encoder") && s.contains("Det"),
        "{s}"
    );
}

#[test]
fn a_graph_that_makes_tracts_analysis_panic_is_an_error_not_an_abort() {
    // Through ort-tract this graph aborts the process (a panic in an `extern "C"` function);
    // the loader's own analysis catches it first and names the graph, the file and the cause.
    let (s, _dir, p) = tract_load_error(&image_encoder_empty_sum());
    assert!(
        s.contains("graph image_encoder")
            && s.contains(&p.display().to_string())
            && s.contains("tract panicked analysing the graph")
            && s.contains("divide by zero"),
        "{s}"
    );
    // The same analysis passes the bundle's own graphs.
    assert_eq!(
        awm_onnx::engine::tract_analysis_panics(&image_encoder(false).to_bytes()),
        None
    );
}

#[test]
fn missing_and_corrupt_files_fail_pipeline_load() {
    let dir = tempfile::tempdir().unwrap();
    write_all(dir.path(), false);
    std::fs::remove_file(dir.path().join("policy_obs.onnx")).unwrap();
    let cfg = PipelineConfig {
        model_dir: dir.path().to_path_buf(),
        ..PipelineConfig::default()
    };
    let e = Pipeline::load(&cfg).unwrap_err().to_string();
    assert!(
        e.contains("graph policy_obs") && e.contains("policy_obs.onnx"),
        "{e}"
    );
    std::fs::write(
        dir.path().join("policy_obs.onnx"),
        b"\x08\x07garbage that is not protobuf",
    )
    .unwrap();
    // The manifest's digest catches it first ...
    let e = Pipeline::load(&cfg).unwrap_err().to_string();
    assert!(
        e.contains("graph policy_obs") && e.contains("integrity check") && e.contains("size"),
        "{e}"
    );
    // ... and without the check the parser does.
    let unchecked = PipelineConfig {
        integrity: awm_onnx::Integrity::Unchecked,
        ..cfg.clone()
    };
    let e = Pipeline::load(&unchecked).unwrap_err().to_string();
    assert!(
        e.contains("graph policy_obs") && e.contains("not a valid ONNX model"),
        "{e}"
    );
}

#[test]
fn a_bundle_without_a_valid_manifest_or_with_a_changed_graph_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    write_all(dir.path(), false);
    let cfg = PipelineConfig {
        model_dir: dir.path().to_path_buf(),
        ..PipelineConfig::default()
    };
    Pipeline::load(&cfg).unwrap();
    let manifest = dir.path().join("manifest.json");
    let sealed = std::fs::read_to_string(&manifest).unwrap();

    // A graph replaced by another valid one (same contract, other weights): its digest differs.
    std::fs::write(
        dir.path().join("policy_field.onnx"),
        policy_field_mean().to_bytes(),
    )
    .unwrap();
    let e = Pipeline::load(&cfg).unwrap_err().to_string();
    assert!(
        e.contains("graph policy_field")
            && e.contains("integrity check")
            && e.contains("manifest.json"),
        "{e}"
    );
    // With the check off it loads (the development opt-out).
    Pipeline::load(&PipelineConfig {
        integrity: awm_onnx::Integrity::Unchecked,
        ..cfg.clone()
    })
    .unwrap();

    // A wrong sha256 in the manifest.
    write(dir.path(), "policy_field", &policy_field());
    let good = std::fs::read_to_string(&manifest).unwrap();
    assert_eq!(good, sealed);
    let v: serde_json::Value = serde_json::from_str(&good).unwrap();
    let sha = v["graphs"]["audio_encoder"]["sha256"]
        .as_str()
        .unwrap()
        .to_owned();
    let flipped = format!(
        "{}{}",
        if sha.starts_with('0') { "1" } else { "0" },
        &sha[1..]
    );
    std::fs::write(&manifest, good.replace(&sha, &flipped)).unwrap();
    let e = Pipeline::load(&cfg).unwrap_err().to_string();
    assert!(
        e.contains("graph audio_encoder") && e.contains(&format!("expected {flipped}")),
        "{e}"
    );

    // Invalid, then deleted.
    std::fs::write(&manifest, "{\"graphs\": 3}").unwrap();
    let e = Pipeline::load(&cfg).unwrap_err().to_string();
    assert!(
        e.contains("manifest.json") && e.contains("\"graphs\""),
        "{e}"
    );
    std::fs::remove_file(&manifest).unwrap();
    let e = Pipeline::load(&cfg).unwrap_err().to_string();
    assert!(e.contains("manifest.json") && e.contains("missing"), "{e}");
}

/// A spectrogram, an image and a frame condition for the synthetic graphs.
fn tick_inputs() -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let spec = (0..(T_IN * M)).map(|i| (i as f32 * 0.37).sin()).collect();
    let img = (0..3 * 224 * 224).map(|i| (i % 7) as f32 * 0.1).collect();
    let fc = (0..(L_OUT * C_F))
        .map(|i| (i as f32 * 0.11).cos() * 0.05)
        .collect();
    (spec, img, fc)
}

/// A folder of the synthetic graphs (`write_all`, unfused) and [`tick_inputs`].
type Inputs = (Vec<f32>, Vec<f32>, Vec<f32>);
fn synthetic_tick() -> (tempfile::TempDir, Inputs) {
    let dir = tempfile::tempdir().unwrap();
    write_all(dir.path(), false);
    (dir, tick_inputs())
}

fn input(t: &Inputs) -> TickInput<'_> {
    TickInput {
        spec: &t.0,
        image: &t.1,
        frame_cond: &t.2,
    }
}

#[test]
fn tick_is_deterministic_per_seed_and_rollout_chains_context() {
    let dir = tempfile::tempdir().unwrap();
    write_all(dir.path(), false);
    let cfg = PipelineConfig {
        model_dir: dir.path().to_path_buf(),
        seed: 9,
        ..PipelineConfig::default()
    };
    let mut p = Pipeline::load(&cfg).unwrap();
    assert_eq!((p.world_steps(), p.policy_steps()), (4, 4));
    assert_eq!(p.dims().d_obs, D_OBS as usize);
    let (spec, img, fc) = tick_inputs();
    let inp = TickInput {
        spec: &spec,
        image: &img,
        frame_cond: &fc,
    };
    let (mut a, mut b) = (p.new_output(), p.new_output());
    p.tick(&inp, &mut a).unwrap();
    p.reseed(9);
    p.tick(&inp, &mut b).unwrap();
    assert_eq!(a, b);
    p.tick(&inp, &mut b).unwrap();
    assert_ne!(a.actions, b.actions, "the noise moves on between ticks");
    assert!(a.actions.iter().all(|v| v.is_finite()));
    // current latents are 0.5·spec (the tiny encoder)
    assert_eq!(a.current_latents[5], spec[5] * 0.5);

    // Rollout: window 0 equals the tick's prediction with the same noise; window 1 uses the last
    // L_in latents of window 0 as context (the tiny field adds mean(context) to the velocity).
    let w = 3;
    let mut lat = vec![0.0; w * (L_OUT * C) as usize];
    let mut sp = vec![0.0; w * (T_OUT * M) as usize];
    let fcs: Vec<f32> = fc.iter().cycle().take(w * fc.len()).copied().collect();
    p.reseed(9);
    p.rollout(&spec, &fcs, w, &mut lat, &mut sp).unwrap();
    let nl = (L_OUT * C) as usize;
    assert_eq!(&lat[..nl], &a.future_latents[..]);
    assert_eq!(&sp[..(T_OUT * M) as usize], &a.predicted_spec[..]);
    assert_ne!(&lat[nl..2 * nl], &lat[..nl]);
    assert!(p.rollout(&spec, &fcs, w + 1, &mut lat, &mut sp).is_err());
}

/// `decode_prediction = false`: the tick skips the audio decoder and changes nothing else (the
/// actions, latents and observation are those of a decoding pipeline with the same seed); the
/// spectrogram buffer keeps what it held and `decoded` says so. Switched on at run time, the
/// next tick decodes exactly what the always-decoding pipeline does.
#[test]
fn decoder_off_changes_no_action_and_leaves_the_spectrogram_alone() {
    let (dir, t) = synthetic_tick();
    let inp = input(&t);
    let load = |decode: bool| {
        Pipeline::load(&PipelineConfig {
            model_dir: dir.path().to_path_buf(),
            seed: 4,
            decode_prediction: decode,
            ..PipelineConfig::default()
        })
        .unwrap()
    };
    let (mut on, mut off) = (load(true), load(false));
    assert!(on.decodes_prediction() && !off.decodes_prediction());
    let (mut a, mut b) = (on.new_output(), off.new_output());
    b.predicted_spec.fill(7.0);
    for tick in 0..3 {
        on.tick(&inp, &mut a).unwrap();
        off.tick(&inp, &mut b).unwrap();
        assert!(a.decoded && !b.decoded, "tick {tick}");
        assert!(
            a.predicted_spec.iter().any(|&v| v != 0.0 && v != 7.0),
            "the decoding pipeline wrote a spectrogram"
        );
        assert!(b.predicted_spec.iter().all(|&v| v == 7.0), "tick {tick}");
        assert_eq!(a.actions, b.actions, "tick {tick}");
        assert_eq!(a.current_latents, b.current_latents);
        assert_eq!(a.future_latents, b.future_latents);
        assert_eq!(a.image_features, b.image_features);
        assert_eq!(a.obs_cond, b.obs_cond);
    }
    off.set_decode_prediction(true);
    assert!(off.decodes_prediction());
    on.tick(&inp, &mut a).unwrap();
    off.tick(&inp, &mut b).unwrap();
    assert_eq!(a, b, "switched on: the same outputs, spectrogram included");
}

/// `world_noise` / `policy_noise`: fresh noise moves on every tick; fixed noise is one draw per
/// seed, reused (the same observation gives the same chunk, another seed another); zero noise
/// is deterministic whatever the seed.
#[test]
fn noise_modes_fresh_fixed_and_zero() {
    let (dir, t) = synthetic_tick();
    let inp = input(&t);
    let load = |mode: NoiseMode, seed: u64| {
        Pipeline::load(&PipelineConfig {
            model_dir: dir.path().to_path_buf(),
            seed,
            world_noise: mode,
            policy_noise: mode,
            ..PipelineConfig::default()
        })
        .unwrap()
    };
    let two_ticks = |p: &mut Pipeline| {
        let (mut a, mut b) = (p.new_output(), p.new_output());
        p.tick(&inp, &mut a).unwrap();
        p.tick(&inp, &mut b).unwrap();
        (a, b)
    };
    let (fresh0, fresh1) = two_ticks(&mut load(NoiseMode::Fresh, 9));
    assert_ne!(fresh0.actions, fresh1.actions);

    let mut p = load(NoiseMode::Fixed, 9);
    let (a, b) = two_ticks(&mut p);
    assert_eq!(a, b, "fixed noise: the same observation, the same outputs");
    assert_eq!(a, fresh0, "the fixed draw is the first fresh tick's noise");
    p.reseed(4);
    let (c, _) = two_ticks(&mut p);
    assert_ne!(c.actions, a.actions, "another seed, another draw");
    p.reseed(9);
    assert_eq!(two_ticks(&mut p).0, a);

    let (z0, z1) = two_ticks(&mut load(NoiseMode::Zero, 9));
    let (z2, _) = two_ticks(&mut load(NoiseMode::Zero, 123));
    assert_eq!(z0, z1);
    assert_eq!(z0, z2, "zero noise does not depend on the seed");
    assert_ne!(z0.actions, fresh0.actions);

    // Only the policy fixed: the world model's prediction still moves on.
    let mut p = Pipeline::load(&PipelineConfig {
        model_dir: dir.path().to_path_buf(),
        seed: 9,
        policy_noise: NoiseMode::Fixed,
        ..PipelineConfig::default()
    })
    .unwrap();
    let (a, b) = two_ticks(&mut p);
    assert_ne!(a.future_latents, b.future_latents);
    let c: PipelineConfig =
        serde_json::from_str(r#"{"world_noise": "zero", "policy_noise": "fixed"}"#).unwrap();
    assert_eq!(
        (c.world_noise, c.policy_noise),
        (NoiseMode::Zero, NoiseMode::Fixed)
    );
    assert!(serde_json::from_str::<PipelineConfig>(r#"{"policy_noise": "cold"}"#).is_err());
}

/// `policy_samples = 3`: the tick's chunk is the element-wise median of three chunks, each
/// integrated from the next fresh draw of the generator through the same observation (checked
/// against three single-sample ticks given those draws). Bad counts and non-fresh noise are
/// refused at load.
#[test]
fn several_policy_samples_give_their_elementwise_median() {
    let (dir, t) = synthetic_tick();
    let inp = input(&t);
    let cfg = |samples: u32| PipelineConfig {
        model_dir: dir.path().to_path_buf(),
        seed: 5,
        policy_samples: samples,
        ..PipelineConfig::default()
    };
    let mut three = Pipeline::load(&cfg(3)).unwrap();
    let mut got = three.new_output();
    three.tick(&inp, &mut got).unwrap();

    let mut one = Pipeline::load(&cfg(1)).unwrap();
    let d = one.dims();
    let mut noise = Noise::new(5);
    let mut fut = vec![0.0f32; d.l_out * d.c];
    noise.fill_normal(&mut fut);
    let mut chunks = Vec::new();
    for _ in 0..3 {
        let mut act = vec![0.0f32; d.h * d.a];
        noise.fill_normal(&mut act);
        let mut out = one.new_output();
        one.tick_with_noise(&inp, &fut, &act, &mut out).unwrap();
        assert_eq!(
            out.future_latents, got.future_latents,
            "one world-model prediction"
        );
        chunks.push(out.actions);
    }
    assert_ne!(chunks[0], chunks[1]);
    let want: Vec<f32> = (0..d.h * d.a)
        .map(|i| {
            let mut v = [chunks[0][i], chunks[1][i], chunks[2][i]];
            v.sort_by(f32::total_cmp);
            v[1]
        })
        .collect();
    assert_eq!(got.actions, want);
    // Not any one sample: the median mixes them.
    assert!(chunks.iter().all(|c| *c != got.actions));

    for bad in [0, 16] {
        let e = Pipeline::load(&cfg(bad)).unwrap_err();
        assert!(e.to_string().contains("pipeline.policy_samples"), "{e}");
    }
    let e = Pipeline::load(&PipelineConfig {
        policy_noise: NoiseMode::Fixed,
        ..cfg(3)
    })
    .unwrap_err();
    assert!(
        e.to_string().contains("needs policy_noise = \"fresh\""),
        "{e}"
    );
}

#[test]
fn config_rejects_unknown_fields() {
    let e =
        serde_json::from_str::<EngineConfig>(r#"{"engine": "tract", "threads": 2}"#).unwrap_err();
    assert!(e.to_string().contains("unknown field `threads`"), "{e}");
    let c: PipelineConfig = serde_json::from_str(
        r#"{"engine": {"engine": "onnxruntime", "ort_library": "/x/libonnxruntime.so"}, "world_steps": 8, "policy_integrator": "heun"}"#,
    )
    .unwrap();
    assert_eq!(c.engine.engine, EngineKind::OnnxRuntime);
    assert_eq!(c.policy_integrator, Integrator::Heun);
    assert!(!c.engine.allow_spinning);
}

#[test]
fn an_image_written_in_place_gives_the_same_tick_as_one_passed_in() {
    let (_dir, mut p) = synthetic_pipeline();
    let spec = vec![0.1_f32; (T_IN * M) as usize];
    let fc = vec![0.0_f32; (L_OUT * C_F) as usize];
    let image: Vec<f32> = (0..3 * 224 * 224).map(|i| 1.0 + (i % 7) as f32).collect();
    let mut passed = p.new_output();
    p.reseed(3);
    p.tick(
        &TickInput {
            spec: &spec,
            image: &image,
            frame_cond: &fc,
        },
        &mut passed,
    )
    .unwrap();
    let mut in_place = p.new_output();
    p.image_input_mut().fill(9.0); // whatever the last tick left is overwritten
    p.image_input_mut().copy_from_slice(&image);
    p.reseed(3);
    p.tick_image_in_place(&spec, &fc, &mut in_place).unwrap();
    assert_eq!(in_place, passed);
    // And a different image in place gives a different tick.
    p.image_input_mut().fill(2.0);
    p.reseed(3);
    p.tick_image_in_place(&spec, &fc, &mut in_place).unwrap();
    assert_ne!(in_place.image_features, passed.image_features);
}

/// `policy_prefix_steps = 2`: the new chunk's first two steps are the previous chunk's steps
/// `shift, shift + 1` exactly; while integrating, those entries lie on the straight path from
/// their noise to the kept actions, which is what the free entries' field sees (checked against
/// Euler by hand with a field that couples all entries); the prefix serves one tick only; a
/// shift past the horizon keeps nothing; bad settings and buffers are refused.
#[test]
fn a_policy_prefix_keeps_the_previous_chunk_and_the_field_sees_it_on_the_path() {
    let (dir, t) = synthetic_tick();
    write(dir.path(), "policy_field", &policy_field_mean());
    let inp = input(&t);
    let cfg = |d: u32| PipelineConfig {
        model_dir: dir.path().to_path_buf(),
        policy_prefix_steps: d,
        ..PipelineConfig::default()
    };
    let mut p = Pipeline::load(&cfg(2)).unwrap();
    let d = p.dims();
    let (n, a) = (d.h * d.a, d.a);
    let mut noise = Noise::new(11);
    let mut fut = vec![0.0f32; d.l_out * d.c];
    let mut act = vec![0.0f32; n];
    noise.fill_normal(&mut fut);
    noise.fill_normal(&mut act);
    let prev: Vec<f32> = (0..n).map(|i| 0.01 * i as f32 - 0.3).collect();

    p.set_policy_prefix(&prev, 1).unwrap();
    let mut got = p.new_output();
    p.tick_with_noise(&inp, &fut, &act, &mut got).unwrap();
    assert_eq!(&got.actions[..2 * a], &prev[a..3 * a], "kept steps exactly");

    // Euler by hand: kept entries on the path, the rest driven by the mean of all.
    let steps = p.policy_steps();
    let dt = 1.0 / steps as f32;
    let mut x = act.clone();
    for i in 0..steps {
        let tt = i as f32 / steps as f32;
        for (k, xk) in x[..2 * a].iter_mut().enumerate() {
            *xk = (1.0 - tt) * act[k] + tt * prev[a + k];
        }
        let mean = x.iter().sum::<f32>() / n as f32;
        for xk in &mut x[2 * a..] {
            *xk += dt * mean;
        }
    }
    for (k, (g, w)) in got.actions[2 * a..].iter().zip(&x[2 * a..]).enumerate() {
        assert!((g - w).abs() < 1e-5, "free entry {k}: {g} vs {w}");
    }
    // Without the prefix the free entries come out differently (the field saw other values).
    let mut plain = p.new_output();
    p.tick_with_noise(&inp, &fut, &act, &mut plain).unwrap();
    assert!(
        plain.actions[2 * a..]
            .iter()
            .zip(&got.actions[2 * a..])
            .any(|(u, v)| (u - v).abs() > 1e-4),
        "the prefix changed what the field saw"
    );
    // ... and that second tick had no prefix: it equals a pipeline without the setting.
    let mut off = Pipeline::load(&cfg(0)).unwrap();
    off.set_policy_prefix(&prev, 1).unwrap(); // does nothing when off
    let mut want = off.new_output();
    off.tick_with_noise(&inp, &fut, &act, &mut want).unwrap();
    assert_eq!(plain.actions, want.actions);

    // The kept steps stop at the previous chunk's horizon.
    p.set_policy_prefix(&prev, d.h - 1).unwrap();
    let mut one = p.new_output();
    p.tick_with_noise(&inp, &fut, &act, &mut one).unwrap();
    assert_eq!(&one.actions[..a], &prev[(d.h - 1) * a..]);
    assert_ne!(&one.actions[a..2 * a], &prev[..a]);
    p.set_policy_prefix(&prev, d.h + 3).unwrap();
    p.tick_with_noise(&inp, &fut, &act, &mut one).unwrap();
    assert_eq!(one.actions, want.actions, "nothing kept past the horizon");

    assert_eq!(
        p.set_policy_prefix(&prev[1..], 1),
        Err(TickError::BadBuffer(GraphId::PolicyField))
    );
    let e = Pipeline::load(&cfg(awm_onnx::MAX_POLICY_PREFIX + 1)).unwrap_err();
    assert!(
        e.to_string().contains("pipeline.policy_prefix_steps"),
        "{e}"
    );
}

#[test]
fn a_policy_obs_with_tool_position_needs_one_every_tick_and_reads_it() {
    let (dir, t) = synthetic_tick();
    let inp = input(&t);
    let cfg = PipelineConfig {
        model_dir: dir.path().to_path_buf(),
        ..PipelineConfig::default()
    };
    // Without the input declared, a position given is ignored.
    let mut plain = Pipeline::load(&cfg).unwrap();
    assert!(!plain.wants_tool_position());
    let mut a = plain.new_output();
    plain.reseed(3);
    plain.tick(&inp, &mut a).unwrap();
    let mut b = plain.new_output();
    plain.reseed(3);
    plain.set_tool_position([1.0, 2.0, 3.0]);
    plain.tick(&inp, &mut b).unwrap();
    assert_eq!(a, b);

    write(dir.path(), "policy_obs", &policy_obs_tool());
    let mut p = Pipeline::load(&cfg).unwrap();
    assert!(p.wants_tool_position());
    let mut out = p.new_output();
    let before = out.clone();
    assert_eq!(
        p.tick(&inp, &mut out),
        Err(TickError::MissingInput(GraphId::PolicyObs))
    );
    assert_eq!(out, before, "nothing written without a position");
    p.reseed(3);
    p.set_tool_position([0.25, -0.5, 1.0]);
    p.tick(&inp, &mut out).unwrap();
    // obs_cond = [mean current | mean future | image features + Σ position].
    let (c, d_img) = (C as usize, D_IMG as usize);
    for (k, (v, f)) in out.obs_cond[2 * c..]
        .iter()
        .zip(&out.image_features)
        .enumerate()
    {
        assert!(
            (v - (f + 0.75)).abs() < 1e-6,
            "obs_cond[{}]: {v} vs {f} + 0.75",
            2 * c + k
        );
    }
    assert_eq!(out.obs_cond.len(), 2 * c + d_img);
    // The same tick without the position term is `a`'s: only the image part moved.
    assert_eq!(out.obs_cond[..2 * c], a.obs_cond[..2 * c]);
    assert_ne!(out.actions, a.actions, "the policy sees the position");
    // A position lasts one tick.
    assert_eq!(
        p.tick(&inp, &mut out),
        Err(TickError::MissingInput(GraphId::PolicyObs))
    );
}
