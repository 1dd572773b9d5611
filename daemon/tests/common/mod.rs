//! Shared by the daemon's test binaries: the realtime bundle with a `policy_obs` that reads the
//! tool position (the contract's optional input), in a temporary folder.

use std::path::Path;

use awm_daemon::config::{DaemonConfig, EMBEDDED_DEFAULT, workspace_root};
use awm_onnx::proto::build::{Attr, Graph, fixed};

const F32: i32 = 1;

/// policy_obs at the bundle's dims: `obs_cond = image_features + Σ tool_position` (D_img =
/// D_obs in the realtime configuration).
fn policy_obs_tool(dims: &serde_json::Value) -> Graph {
    let d = |k: &str| dims[k].as_i64().unwrap();
    assert_eq!(d("D_img"), d("D_obs"));
    let mut g = Graph::new(13);
    g.input("current_latents", F32, &fixed(&[1, d("L_in"), d("C")]))
        .input("future_latents", F32, &fixed(&[1, d("L_out"), d("C")]))
        .input("image_features", F32, &fixed(&[1, d("D_img")]))
        .input("tool_position", F32, &fixed(&[1, 3]))
        .output("obs_cond", F32, &fixed(&[1, d("D_obs")]))
        .init_i64("axes", &[1], &[1])
        .node(
            "ReduceSum",
            &["tool_position", "axes"],
            &["s"],
            &[("keepdims", Attr::Int(1))],
        )
        .node("Add", &["image_features", "s"], &["obs_cond"], &[]);
    g.meta("awm.contract_version", "1")
        .meta("awm.graph", "policy_obs")
        .meta("awm.model_config", "realtime")
        .meta("awm.trained", "false")
        .meta("awm.dims", &dims.to_string());
    g
}

/// The realtime bundle with the tool-position policy_obs, and a config that runs it on
/// `engine` ("tract" or "onnxruntime"). Keep the folder alive while the config is used.
pub fn tool_bundle(engine: &str) -> (tempfile::TempDir, DaemonConfig) {
    let root = workspace_root();
    let src = root.join("onnx/models/realtime");
    let dir = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(&src).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "onnx") {
            std::fs::copy(&p, dir.path().join(p.file_name().unwrap())).unwrap();
        }
    }
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("manifest.json")).unwrap()).unwrap();
    std::fs::write(
        dir.path().join("policy_obs.onnx"),
        policy_obs_tool(&manifest["dims"]).to_bytes(),
    )
    .unwrap();
    // A bundle of its own: its manifest lists the replaced policy_obs.
    awm_onnx::Manifest::seal(dir.path()).unwrap();
    let text = EMBEDDED_DEFAULT
        .replace(
            "model_dir = \"onnx/models/realtime\"",
            &format!("model_dir = \"{}\"", dir.path().display()),
        )
        .replace("engine = \"tract\"", &format!("engine = \"{engine}\""));
    assert!(text.contains(&format!("engine = \"{engine}\"")));
    assert!(!text.contains("\"onnx/models/realtime\""));
    let cfg = DaemonConfig::parse(&text, Path::new("tool.toml"), &root).unwrap();
    assert_eq!(cfg.control.arm_state_max_age_ms, 100);
    (dir, cfg)
}
