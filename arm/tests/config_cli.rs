//! How `awm-arm` picks its backend, through the binary: it never picks one by itself. Without
//! `--config` only an explicit `--backend mock` runs; a config file must name the backend (in
//! `[driver]` or with `--backend`); the kortex backend needs the file's `[kortex]` section. Each
//! refusal is exit 1 with one `awm-arm: error: …` line naming what is missing and where.

use std::path::Path;
use std::process::Stdio;
use std::time::Duration;

use awm_tests::{ArmWatcher, IpcEnv, Proc};

const ARM: &str = env!("CARGO_BIN_EXE_awm-arm");
/// A refusal comes before any iceoryx2 set-up; this is only a bound for a hang (never a pass
/// criterion: a driver that runs instead of refusing never exits and fails here).
const EXIT_TIMEOUT: Duration = Duration::from_secs(20);

/// Runs `awm-arm args` and expects a refusal: exit status 1 and exactly one stderr line, which
/// starts with `awm-arm: error: ` and contains every one of `needles`.
fn refused(env: &IpcEnv, args: &[&str], needles: &[&str]) {
    let name = format!("arm{}", args.join("_").replace(['/', '.', '-'], ""));
    let mut p = env.spawn(ARM, args, &name, Stdio::null());
    let (status, _) = p.wait_exit(EXIT_TIMEOUT);
    let err = env.log(&name);
    assert_eq!(status.code(), Some(1), "{args:?}: exit {status}\n{err}");
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(lines.len(), 1, "{args:?}: not one line:\n{err}");
    assert!(lines[0].starts_with("awm-arm: error: "), "{args:?}: {err}");
    for n in needles {
        assert!(lines[0].contains(n), "{args:?}: {n:?} missing in: {err}");
    }
    eprintln!("{args:?} → {}", lines[0]);
}

fn path(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn no_config_and_no_backend_is_refused_instead_of_running_the_mock() {
    let env = IpcEnv::new("nocfg");
    refused(&env, &[], &["--config", "--backend mock"]);
}

#[test]
fn backend_kortex_without_a_kortex_section_is_refused_naming_the_section() {
    let env = IpcEnv::new("nokortex");
    // No file at all.
    refused(
        &env,
        &["--backend", "kortex"],
        &["`kortex`", "[kortex] section"],
    );
    // A file without [kortex]: empty, only [driver] backend = "kortex", only [mock].
    let empty = env.write("empty.toml", "");
    refused(
        &env,
        &["--config", path(&empty), "--backend", "kortex"],
        &["`kortex`", "[kortex] section", path(&empty)],
    );
    let driver_only = env.write("driver_only.toml", "[driver]\nbackend = \"kortex\"\n");
    refused(
        &env,
        &["--config", path(&driver_only)],
        &["`kortex`", "[kortex] section", path(&driver_only)],
    );
    let mock_only = env.write("mock_only.toml", "[mock]\nlatency_ms = 5\n");
    refused(
        &env,
        &["--config", path(&mock_only), "--backend", "kortex"],
        &["`kortex`", "[kortex] section", path(&mock_only)],
    );
}

#[test]
fn a_config_that_names_no_backend_is_refused_naming_the_key_and_file() {
    let env = IpcEnv::new("nobackend");
    let empty = env.write("empty.toml", "");
    refused(
        &env,
        &["--config", path(&empty)],
        &["driver.backend", path(&empty)],
    );
    let mock_only = env.write("mock_only.toml", "[mock]\nlatency_ms = 5\n");
    refused(
        &env,
        &["--config", path(&mock_only)],
        &["driver.backend", path(&mock_only)],
    );
}

/// The explicit choices still run: `--backend mock` alone, and a file naming the mock backend.
#[test]
fn an_explicit_mock_backend_runs() {
    let env = IpcEnv::new("mockok");
    let named = env.write("mock.toml", "[driver]\nbackend = \"mock\"\n");
    for (label, args) in [
        ("flag", vec!["--backend", "mock"]),
        ("file", vec!["--config", path(&named)]),
    ] {
        let watch = ArmWatcher::new(&env);
        let mut p: Proc = env.spawn(ARM, &args, label, Stdio::piped());
        assert!(
            watch.wait_for(Duration::from_secs(30), |_| true).is_some(),
            "{label}: no ArmState\n{}",
            env.log(label)
        );
        let (status, out) = p.sigterm_and_wait();
        assert!(
            status.success(),
            "{label}: exit {status}\n{}",
            env.log(label)
        );
        assert!(out.contains("backend=mock"), "{label}: {out}");
    }
}
