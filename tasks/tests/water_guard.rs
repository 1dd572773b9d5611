//! The bundled, trained water models' closed-loop success, guarded: `awm eval water` on fixed
//! seeds through the daemon's own tick and streamer in virtual time (deterministic on a given
//! machine kind, ~30 s per side on 2 cores). A change to the daemon, the streamer, the limits or
//! the models that costs a trial turns CI red. The counts below are what the bundled models
//! score today (water/README.md, "Evaluation"); a change that *gains* trials passes and should
//! raise them.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

const AWM: &str = env!("CARGO_BIN_EXE_awm");

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn successes(extra: &[&str]) -> (u64, u64) {
    let out = Command::new(AWM)
        .args(["eval", "water", "--trials", "30", "--seed", "10000"])
        .args(["--jobs", "2", "--json"])
        .args(extra)
        .current_dir(root())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "awm eval water failed:\n{stderr}");
    let v: Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "not one JSON object ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    });
    (
        v["successes"].as_u64().expect("successes"),
        v["trials"].as_u64().expect("trials"),
    )
}

#[test]
fn the_bundled_lookahead_policy_keeps_its_successes_on_the_fixed_seeds() {
    let (ok, n) = successes(&[]);
    assert_eq!(n, 30);
    assert!(
        ok >= 29,
        "the bundled lookahead policy scored {ok}/30 on seeds 10000.. (it scored 29/30): a change \
         cost closed-loop trials"
    );
}

#[test]
fn the_bundled_baseline_keeps_its_successes_on_the_fixed_seeds() {
    let (ok, n) = successes(&["--baseline"]);
    assert_eq!(n, 30);
    assert!(
        ok >= 28,
        "the bundled no-lookahead baseline scored {ok}/30 on seeds 10000.. (it scored 28/30): a \
         change cost closed-loop trials"
    );
}
