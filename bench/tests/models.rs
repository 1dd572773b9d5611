//! The model benchmark's workers, not their timing: `models serve` runs the tick it is asked for
//! (with or without the audio decoder, the step counts given), and `bench_models.py` drives the
//! Rust and Python workers of every kind of side to a report (a worker that cannot start, as
//! when the contract grew graphs the Python worker then asked fixtures for, fails it).
//! `bench_node_cost.py` counts the nodes a tick runs from the bundle it is given.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use serde_json::Value;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// The project's Python (scripts/setup-python), or None with a SKIP line where it is missing (a
/// failure under `CI=true`: `awm_tests::skip_or_fail`).
fn venv_python() -> Option<PathBuf> {
    let py = root().join(".venv/bin/python");
    if py.exists() {
        Some(py)
    } else {
        awm_tests::skip_or_fail(format!(
            "{} missing (scripts/setup-python): the bench script was NOT run",
            py.display()
        ));
        None
    }
}

/// Runs `bench/python/SCRIPT ARGS` with `py` from the repository root; panics with its output
/// unless it succeeds; returns its stdout.
fn run_script(py: &Path, script: &str, args: &[&str]) -> String {
    let out = Command::new(py)
        .arg(root().join("bench/python").join(script))
        .args(args)
        .env("AWM_BENCH_MODELS_BIN", env!("CARGO_BIN_EXE_models"))
        .current_dir(root())
        .output()
        .unwrap_or_else(|e| panic!("running {script}: {e}"));
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{script} failed:\n{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    text
}

/// Starts `models serve --engine tract ARGS`, sends `cmds`, returns the ready line and the answers.
fn serve(args: &[&str], cmds: &[&str]) -> (Value, Vec<Value>) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_models"))
        .args(["serve", "--engine", "tract"])
        .args(args)
        .current_dir(root())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("starting models serve");
    let mut stdin = child.stdin.take().unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let mut next = || -> Value {
        let l = lines.next().expect("an answer").unwrap();
        serde_json::from_str(&l).unwrap_or_else(|e| panic!("{e}: {l}"))
    };
    let ready = next();
    let mut out = Vec::new();
    for c in cmds {
        writeln!(stdin, "{c}").unwrap();
        stdin.flush().unwrap();
        out.push(next());
    }
    writeln!(stdin, "quit").unwrap();
    drop(stdin);
    assert!(child.wait().unwrap().success());
    (ready, out)
}

fn nums(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap_or_else(|| panic!("not a list: {v}"))
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

#[test]
fn the_worker_runs_the_decoder_only_when_asked_and_the_steps_given() {
    let (ready, with) = serve(&[], &["tick 3", "split 3"]);
    assert_eq!(ready["decode"], true);
    assert_eq!(
        (ready["world_steps"].clone(), ready["policy_steps"].clone()),
        (4.into(), 8.into())
    );
    assert_eq!(nums(&with[0]["tick"]).len(), 3);
    assert!(nums(&with[1]["audio_decoder"]).iter().all(|&t| t > 0.0));

    let (ready, without) = serve(
        &["--no-decode", "--world-steps", "1", "--policy-steps", "4"],
        &["split 3"],
    );
    assert_eq!(ready["decode"], false);
    assert_eq!(
        (ready["world_steps"].clone(), ready["policy_steps"].clone()),
        (1.into(), 4.into())
    );
    let split = &without[0];
    assert!(nums(&split["audio_decoder"]).iter().all(|&t| t == 0.0));
    for g in [
        "audio_encoder",
        "world_model_field",
        "image_encoder",
        "policy_obs",
        "policy_field",
    ] {
        assert!(nums(&split[g]).iter().all(|&t| t > 0.0), "{g}: {split}");
    }
    // Every run is inside the tick.
    for (total, runs) in nums(&split["total"]).iter().zip(nums(&split["runs"])) {
        assert!(runs > 0.0 && runs <= *total, "{runs} of {total}");
    }
}

#[test]
fn the_orchestrator_drives_rust_and_python_sides_and_their_variants_to_a_report() {
    let Some(py) = venv_python() else { return };
    let text = run_script(
        &py,
        "bench_models.py",
        &[
            "--quick",
            "--sides",
            "rust-tract,rust-tract-nodec,py-tract,py-tract-nodec-w1-p4,rust-tract-nodec-w1-p4",
        ],
    );
    for line in [
        "py-tract / rust-tract",
        "rust-tract / rust-tract-nodec",
        "py-tract-nodec-w1-p4 / rust-tract-nodec-w1-p4",
        "Where the time goes, rust-tract-nodec-w1-p4",
    ] {
        assert!(text.contains(line), "no {line:?} in:\n{text}");
    }
    // The lean side's decoder row: no calls.
    let lean = &text[text
        .find("Where the time goes, rust-tract-nodec-w1-p4")
        .unwrap()..];
    let row = lean
        .lines()
        .find(|l| l.trim_start().starts_with("audio_decoder"))
        .unwrap();
    assert_eq!(row.split_whitespace().nth(1), Some("0"), "{row}");
    // The ceiling for a caller with no cost outside the runs: printed where the Python side of the
    // same variant ran (a positive ratio), not where it did not (no py-tract-nodec side).
    let ceiling = |rust: &str| {
        text.lines()
            .find(|l| l.contains(&format!("/ {rust} for any caller")))
            .map(|l| {
                let v = l
                    .split("): ")
                    .nth(1)
                    .unwrap()
                    .split_whitespace()
                    .next()
                    .unwrap();
                v.parse::<f64>().unwrap_or_else(|e| panic!("{l}: {e}"))
            })
    };
    let c = ceiling("rust-tract-nodec-w1-p4").expect("no ceiling line for rust-tract-nodec-w1-p4");
    assert!(c.is_finite() && c > 0.0, "{c}");
    assert!(ceiling("rust-tract").is_some());
    assert_eq!(ceiling("rust-tract-nodec"), None);

    let bad = Command::new(&py)
        .arg(root().join("bench/python/bench_models.py"))
        .args(["--quick", "--sides", "torch-nodec"])
        .current_dir(root())
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown side 'torch-nodec'"));
}

/// `bench_node_cost.py` counts the nodes ONNX Runtime runs per graph after its optimisations (no
/// more than were exported, none missing), multiplies by the bundle's calls per tick, and prices
/// a node from its Mul chains.
#[test]
fn the_node_cost_script_counts_the_ticks_nodes_from_the_bundle() {
    let Some(py) = venv_python() else { return };
    let text = run_script(
        &py,
        "bench_node_cost.py",
        &["--rounds", "1", "--calls", "5"],
    );
    let manifest: Value = serde_json::from_str(
        &std::fs::read_to_string(root().join("onnx/models/realtime/manifest.json")).unwrap(),
    )
    .unwrap();
    let steps = |g: &str| manifest["default_steps"][g].as_u64().unwrap();
    let graphs = [
        ("audio_encoder", 1),
        ("world_model_field", steps("world_model_field")),
        ("audio_decoder", 1),
        ("image_encoder", 1),
        ("policy_obs", 1),
        ("policy_field", steps("policy_field")),
    ];
    let word = |l: &str, i: usize| -> u64 { l.split_whitespace().nth(i).unwrap().parse().unwrap() };
    let mut with = 0;
    let mut without = 0;
    for (g, calls) in graphs {
        let l = text
            .lines()
            .find(|l| l.starts_with(&format!("{g} ")))
            .unwrap_or_else(|| panic!("no {g} line in:\n{text}"));
        let (exported, run) = (word(l, 1), word(l, 4));
        assert!(run > 0 && run <= exported, "{l}");
        assert!(l.ends_with(&format!("x {calls} per tick")), "{l}");
        with += run * calls;
        if g != "audio_decoder" {
            without += run * calls;
        }
    }
    for (which, n) in [("with", with), ("without", without)] {
        let l = text
            .lines()
            .find(|l| l.contains(&format!("{which} the decoder)")))
            .unwrap_or_else(|| panic!("no tick line {which} the decoder in:\n{text}"));
        assert!(
            l.contains(&format!("): {n} nodes run")),
            "{l} (expected {n})"
        );
    }
    let chains: Vec<&str> = text
        .lines()
        .filter(|l| l.starts_with("Mul chain"))
        .collect();
    assert_eq!(chains.len(), 2, "{text}");
    for l in chains {
        let per: f64 = l
            .rsplit("-> ")
            .next()
            .unwrap()
            .split_whitespace()
            .next()
            .unwrap()
            .parse()
            .unwrap();
        // A number, not its sign: timing is never asserted in a test (on a loaded machine the
        // 101-node chain has measured faster than the 1-node one, -0.28 us per node).
        assert!(per.is_finite(), "{l}");
    }
}
