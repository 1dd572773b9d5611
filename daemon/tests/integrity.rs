//! `awmd` refuses a model bundle that is not the one its manifest describes: a graph whose
//! SHA-256 differs from `manifest.json`'s, an invalid manifest, a missing one. Each case runs the
//! real daemon with the bundled config pointed at a copy of the bundled models, and checks that
//! it exits with an error naming the file, and that it never published a command. The
//! development opt-out (`[pipeline] integrity = "unchecked"`) starts, and says so in its log.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use awm_ipc::services;
use awm_tests::{IpcEnv, Proc};

const AWMD: &str = env!("CARGO_BIN_EXE_awmd");
const TIMEOUT: Duration = Duration::from_secs(60);

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A copy of the bundled realtime models and a config that uses them (absolute paths).
fn bundle(env: &IpcEnv, extra_pipeline: &str) -> (PathBuf, PathBuf) {
    let src = root().join("onnx/models/realtime");
    let dir = env.dir().join("models");
    std::fs::create_dir_all(&dir).unwrap();
    for e in std::fs::read_dir(&src).unwrap() {
        let p = e.unwrap().path();
        if p.is_file() {
            std::fs::copy(&p, dir.join(p.file_name().unwrap())).unwrap();
        }
    }
    let text = std::fs::read_to_string(root().join("daemon/config/awmd.toml")).unwrap();
    let text = text
        .replace(
            "model_dir = \"onnx/models/realtime\"",
            &format!("model_dir = \"{}\"\n{extra_pipeline}", dir.display()),
        )
        .replace("\"audio/", &format!("\"{}/audio/", root().display()))
        .replace("\"calib/", &format!("\"{}/calib/", root().display()));
    assert!(text.contains(&dir.display().to_string()));
    (dir, env.write("awmd.toml", &text))
}

fn awmd(env: &IpcEnv, config: &Path) -> Proc {
    env.spawn(
        AWMD,
        &["--config".as_ref(), config.as_os_str()],
        "awmd",
        Stdio::null(),
    )
}

/// Runs awmd on `config`, expects it to refuse to start; returns its log. A watcher on the twist
/// service checks that no command was ever published.
fn refused(env: &IpcEnv, config: &Path) -> String {
    let node = env.node("watcher");
    let twist = services::subscriber(&services::twist_cmd(&node).unwrap()).unwrap();
    let mut d = awmd(env, config);
    let status = d.wait_timeout(TIMEOUT, || {});
    let log = env.log("awmd");
    assert!(!status.success(), "awmd started on a bad bundle:\n{log}");
    assert!(
        services::receive(&twist).unwrap().is_none(),
        "awmd published a command before refusing:\n{log}"
    );
    log
}

#[test]
fn a_graph_that_is_not_the_manifests_refuses_the_start() {
    let env = IpcEnv::new("integrity-sha");
    let (dir, cfg) = bundle(&env, "");
    // Another valid graph in place of policy_field: the audio decoder's bytes would fail the
    // contract; a byte appended to the real one keeps it a parseable model but not the export.
    let pf = dir.join("policy_field.onnx");
    let mut bytes = std::fs::read(&pf).unwrap();
    bytes.extend_from_slice(&[0x00]);
    std::fs::write(&pf, &bytes).unwrap();
    let log = refused(&env, &cfg);
    assert!(
        log.contains("graph policy_field") && log.contains("integrity check"),
        "{log}"
    );
    assert!(log.contains(&pf.display().to_string()), "{log}");
}

#[test]
fn a_wrong_digest_an_invalid_or_a_missing_manifest_refuses_the_start() {
    let env = IpcEnv::new("integrity-manifest");
    let (dir, cfg) = bundle(&env, "");
    let manifest = dir.join("manifest.json");
    let text = std::fs::read_to_string(&manifest).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let sha = v["graphs"]["image_encoder"]["sha256"]
        .as_str()
        .unwrap()
        .to_owned();
    let wrong: String = sha
        .chars()
        .map(|c| if c == 'a' { 'b' } else { 'a' })
        .collect();

    std::fs::write(&manifest, text.replace(&sha, &wrong)).unwrap();
    let log = refused(&env, &cfg);
    assert!(
        log.contains("graph image_encoder") && log.contains(&format!("expected {wrong}")),
        "{log}"
    );

    std::fs::write(&manifest, "{ not json").unwrap();
    let log = refused(&env, &cfg);
    assert!(
        log.contains(&manifest.display().to_string()) && log.contains("not valid JSON"),
        "{log}"
    );

    std::fs::remove_file(&manifest).unwrap();
    let log = refused(&env, &cfg);
    assert!(
        log.contains(&manifest.display().to_string()) && log.contains("missing"),
        "{log}"
    );
}

#[test]
fn the_unchecked_opt_out_starts_and_says_so() {
    let env = IpcEnv::new("integrity-off");
    let (dir, cfg) = bundle(&env, "integrity = \"unchecked\"");
    std::fs::remove_file(dir.join("manifest.json")).unwrap();
    let node = env.node("watcher");
    let twist = services::subscriber(&services::twist_cmd(&node).unwrap()).unwrap();
    let mut d = awmd(&env, &cfg);
    let got = awm_tests::eventually(TIMEOUT, || {
        assert!(d.try_wait().is_none(), "awmd exited:\n{}", env.log("awmd"));
        services::receive(&twist).unwrap()
    });
    assert!(
        got.is_some(),
        "no command within {TIMEOUT:?}:\n{}",
        env.log("awmd")
    );
    let (st, _) = d.sigterm_and_wait();
    assert!(st.success(), "awmd exit {st}:\n{}", env.log("awmd"));
    let log = env.log("awmd");
    assert!(
        log.contains("integrity") && log.contains("NOT checked"),
        "the opt-out is not in the log:\n{log}"
    );
}
