//! The contract check: no engine involved.

mod common;

use awm_onnx::proto::{self, Dim, build::fixed};
use awm_onnx::{Contract, GraphId, OnnxError};
use common::*;

fn check(g: &proto::build::Graph, name: &str) -> Result<awm_onnx::GraphMeta, OnnxError> {
    let info = proto::parse_model(&g.to_bytes()).unwrap();
    Contract::embedded()
        .unwrap()
        .check(name, &info, "test.onnx")
}

fn mismatches(r: Result<awm_onnx::GraphMeta, OnnxError>) -> Vec<String> {
    match r {
        Err(OnnxError::ContractMismatch { mismatches, .. }) => mismatches,
        other => panic!("expected ContractMismatch, got {other:?}"),
    }
}

#[test]
fn embedded_contract_has_the_graphs_of_both_profiles() {
    let c = Contract::embedded().unwrap();
    assert_eq!(c.contract_version, 1);
    let names: Vec<&str> = c.graphs.keys().map(String::as_str).collect();
    for g in GraphId::ALL.into_iter().chain(GraphId::PIANO) {
        assert!(names.contains(&g.name()), "{g} missing from contract");
        assert_eq!(GraphId::from_name(g.name()), Some(g));
    }
    assert_eq!(names.len(), GraphId::ALL.len() + GraphId::PIANO.len());
    let profile = |p: &str| c.profiles[p].iter().map(String::as_str).collect::<Vec<_>>();
    assert_eq!(profile("water"), GraphId::ALL.map(GraphId::name).to_vec());
    assert_eq!(profile("piano"), GraphId::PIANO.map(GraphId::name).to_vec());
}

#[test]
fn conforming_graphs_pass_and_metadata_is_parsed() {
    for (name, g) in [
        ("audio_encoder", audio_encoder()),
        ("world_model_field", world_model_field()),
        ("audio_decoder", audio_decoder()),
        ("image_encoder", image_encoder(false)),
        ("policy_obs", policy_obs()),
        ("policy_field", policy_field()),
    ] {
        let m = check(&g, name).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(m.graph, name);
        assert_eq!(m.dims["C"], C);
        assert!(!m.trained);
        assert_eq!(m.model_config, "test");
    }
    let m = check(&policy_field(), "policy_field").unwrap();
    assert_eq!(m.default_steps, Some(4));
    assert_eq!(m.action_frame.as_deref(), Some("tool"));
    assert_eq!(m.action_units.as_deref(), Some("m/s,rad/s"));
    assert_eq!(
        m.inputs[1],
        ("x_t".to_string(), vec![1, H as usize, A as usize])
    );
    let m = check(&image_encoder(false), "image_encoder").unwrap();
    assert_eq!(m.image_norm.unwrap().std, [0.229, 0.224, 0.225]);
    let m = check(&audio_encoder(), "audio_encoder").unwrap();
    assert_eq!(m.fbank.unwrap()["num_mel_bins"], 4);
    assert_eq!(m.normalisation.as_deref(), Some("min_max_[-1,1]"));
}

#[test]
fn symbolic_dims_named_as_in_the_contract_are_accepted() {
    let mut g = proto::build::Graph::new(13);
    g.input("latents", F32, &[Dim::Fixed(1), sym("L_out"), sym("C")])
        .output(
            "spec",
            F32,
            &[Dim::Fixed(1), Dim::Fixed(1), sym("T_out"), Dim::Fixed(M)],
        )
        .node("Identity", &["latents"], &["spec"], &[]);
    meta(&mut g, "audio_decoder");
    check(&g, "audio_decoder").unwrap();
}

#[test]
fn wrong_names_shapes_and_dtypes_are_all_listed() {
    let mut g = proto::build::Graph::new(13);
    g.input("x", F32, &fixed(&[1, H, A])) // wrong name (x_t)
        .input("t", 11, &fixed(&[1])) // float64
        .input("obs_cond", F32, &fixed(&[1, D_OBS + 1])) // wrong width
        .output("velocity", F32, &[Dim::Fixed(1), sym("s0"), Dim::Fixed(A)]) // foreign symbol
        .node("Identity", &["x"], &["velocity"], &[]);
    meta(&mut g, "policy_field");
    let err = check(&g, "policy_field").unwrap_err().to_string();
    let m = mismatches(check(&g, "policy_field"));
    assert_eq!(m.len(), 5, "{err}");
    assert!(
        err.contains("policy_field") && err.contains("test.onnx"),
        "{err}"
    );
    assert!(
        err.contains("input x_t: expected present (float32 [1, 16 (H), 6 (A)]), found missing"),
        "{err}"
    );
    assert!(
        err.contains("input t: dtype: expected float32, found float64"),
        "{err}"
    );
    assert!(
        err.contains("input obs_cond: shape: expected [1, 19 (D_obs)], found [1, 20]"),
        "{err}"
    );
    assert!(err.contains("input x: expected absent"), "{err}");
    assert!(
        err.contains("output velocity: shape: expected [1, 16 (H), 6 (A)], found [1, \"s0\", 6]"),
        "{err}"
    );
}

#[test]
fn missing_and_wrong_metadata_is_reported() {
    let mut g = proto::build::Graph::new(13);
    g.input("obs_cond", F32, &fixed(&[1, D_OBS]))
        .input("x_t", F32, &fixed(&[1, H, A]))
        .input("t", F32, &fixed(&[1]))
        .output("velocity", F32, &fixed(&[1, H, A]))
        .node("Identity", &["x_t"], &["velocity"], &[]);
    g.meta("awm.contract_version", "2")
        .meta("awm.graph", "policy_obs")
        .meta("awm.trained", "maybe")
        .meta("awm.dims", &dims_json())
        .meta("awm.default_steps", "zero");
    let m = mismatches(check(&g, "policy_field"));
    let all = m.join("\n");
    for want in [
        "metadata awm.model_config: expected present, found missing",
        "metadata awm.action_frame: expected present, found missing",
        "metadata awm.action_units: expected present, found missing",
        "metadata awm.contract_version: expected 1, found \"2\"",
        "metadata awm.graph: expected \"policy_field\", found \"policy_obs\"",
        "metadata awm.trained: expected \"true\" or \"false\", found \"maybe\"",
        "metadata awm.default_steps: expected an integer >= 1, found \"zero\"",
    ] {
        assert!(all.contains(want), "missing {want:?} in\n{all}");
    }
}

#[test]
fn dims_missing_from_metadata_are_reported() {
    let mut g = audio_encoder();
    g.meta("awm.dims", r#"{"T_in": 8, "M": 4}"#); // later entry wins: no L_in, C
    let all = mismatches(check(&g, "audio_encoder")).join("\n");
    assert!(
        all.contains("output latents: dim L_in: expected in metadata awm.dims, found missing"),
        "{all}"
    );
    assert!(
        all.contains("output latents: dim C: expected in metadata awm.dims, found missing"),
        "{all}"
    );
}

#[test]
fn missing_file_names_graph_and_path() {
    let c = Contract::embedded().unwrap();
    let e = c
        .check_file(
            "audio_encoder",
            std::path::Path::new("/nonexistent/audio_encoder.onnx"),
        )
        .unwrap_err();
    assert!(matches!(e, OnnxError::Io { .. }), "{e:?}");
    let s = e.to_string();
    assert!(
        s.contains("graph audio_encoder") && s.contains("/nonexistent/audio_encoder.onnx"),
        "{s}"
    );
}

#[test]
fn corrupt_files_are_errors_not_panics() {
    let dir = tempfile::tempdir().unwrap();
    let c = Contract::embedded().unwrap();
    let mut rng = awm_onnx::Noise::new(7);
    for len in [0usize, 1, 7, 100, 4096, 100_000] {
        let bytes: Vec<u8> = (0..len).map(|_| rng.next_u64() as u8).collect();
        let p = dir.path().join(format!("random{len}.onnx"));
        std::fs::write(&p, &bytes).unwrap();
        let e = c.check_file("policy_field", &p).unwrap_err();
        assert!(
            matches!(
                e,
                OnnxError::Corrupt { .. } | OnnxError::ContractMismatch { .. }
            ),
            "{len}: {e:?}"
        );
        assert!(e.to_string().contains("policy_field"), "{e}");
    }
    // Truncations of a valid model never panic.
    let good = policy_field().to_bytes();
    for cut in 0..good.len() {
        let _ = proto::parse_model(&good[..cut]);
    }
    let p = dir.path().join("random100.onnx");
    let e = c.check_file("policy_field", &p).unwrap_err().to_string();
    assert!(e.contains("not a valid ONNX model"), "{e}");
}

#[test]
fn parser_reads_ops_and_opsets() {
    let info = proto::parse_model(&world_model_field().to_bytes()).unwrap();
    let ops: Vec<&str> = info.ops.iter().map(|(_, o)| o.as_str()).collect();
    assert_eq!(ops, ["Sub", "Add", "ReduceMean", "Add"]);
    assert_eq!(info.opsets, [(String::new(), 13)]);
    assert_eq!(info.inputs.len(), 4);
}

#[test]
fn the_frame_condition_mode_is_read_and_checked() {
    use awm_onnx::FrameCondMode;
    let m = check(&world_model_field(), "world_model_field").unwrap();
    assert_eq!(m.frame_cond, FrameCondMode::Plan, "absent: plan");
    for (doc, want) in [
        (r#"{"token_period_s": 0.08}"#, FrameCondMode::Plan),
        (r#"{"mode": "plan"}"#, FrameCondMode::Plan),
        (
            r#"{"mode": "hold", "token_period_s": 0.08}"#,
            FrameCondMode::Hold,
        ),
    ] {
        let mut g = world_model_field();
        g.meta("awm.frame_cond", doc);
        assert_eq!(
            check(&g, "world_model_field").unwrap().frame_cond,
            want,
            "{doc}"
        );
    }
    for (doc, want) in [
        (
            r#"{"mode": "later"}"#,
            r#"metadata awm.frame_cond: expected "mode" "plan" or "hold", found "later""#,
        ),
        (
            "hold",
            "metadata awm.frame_cond: expected JSON, found \"hold\"",
        ),
    ] {
        let mut g = world_model_field();
        g.meta("awm.frame_cond", doc);
        let all = mismatches(check(&g, "world_model_field")).join("\n");
        assert!(all.contains(want), "missing {want:?} in\n{all}");
    }
}

#[test]
fn the_optional_tool_position_may_be_declared_or_not_and_is_checked_when_it_is() {
    let without = check(&policy_obs(), "policy_obs").unwrap();
    assert_eq!(without.inputs.len(), 3);
    assert!(without.inputs.iter().all(|(n, _)| n != "tool_position"));
    let with = check(&policy_obs_tool(), "policy_obs").unwrap();
    assert_eq!(
        with.inputs.last().unwrap(),
        &("tool_position".to_string(), vec![1, 3])
    );
    // Declared, it is checked like any input.
    let mut g = proto::build::Graph::new(13);
    g.input("current_latents", F32, &fixed(&[1, L_IN, C]))
        .input("future_latents", F32, &fixed(&[1, L_OUT, C]))
        .input("image_features", F32, &fixed(&[1, D_IMG]))
        .input("tool_position", F32, &fixed(&[1, 4]))
        .output("obs_cond", F32, &fixed(&[1, D_OBS]))
        .node("Identity", &["image_features"], &["obs_cond"], &[]);
    meta(&mut g, "policy_obs");
    let m = mismatches(check(&g, "policy_obs"));
    assert_eq!(m.len(), 1, "{m:?}");
    assert!(
        m[0].contains("input tool_position: shape: expected [1, 3], found [1, 4]"),
        "{m:?}"
    );
    // Optional only where the contract says so: another graph may not declare it.
    let mut g = policy_field();
    g.input("tool_position", F32, &fixed(&[1, 3]));
    let m = mismatches(check(&g, "policy_field"));
    assert!(
        m.iter()
            .any(|s| s.contains("input tool_position: expected absent")),
        "{m:?}"
    );
}
