//! CI guard of the soak (`scripts/soak`, bench/README.md "Soak"): a one-minute run of awmd on
//! the FIFO-fed ALSA microphone and the images camera with `awm-arm --backend mock`, every
//! fault injected at least once (microphone writer killed, camera folder emptied, awmd
//! SIGSTOPped past the stall limit, awm-arm restarted). The soak's own safety verdicts must
//! pass: every fault's time-to-safe within its limit (detection + the 100 ms stop budget), the
//! arm moving again after each, no command from a stale plan, both processes exiting cleanly.
//! First the soak's analysis is checked against fabricated recordings (`--self-test`), so the
//! verdicts this test relies on are known to fail on a stale command or a slow stop.
//!
//! No timing is asserted here beyond those verdicts; the RSS slope is not judged in one minute.

use std::path::Path;
use std::process::Command;

use awm_tests::{bin, root, skip_or_fail};

fn output_text(out: &std::process::Output) -> String {
    format!(
        "{}\n--- stderr ---\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

#[test]
fn a_one_minute_soak_with_every_fault_passes_its_safety_verdicts() {
    let python = root().join(".venv/bin/python");
    let has_iceoryx2 = Command::new(&python)
        .args(["-c", "import iceoryx2"])
        .status()
        .is_ok_and(|s| s.success());
    if !has_iceoryx2 {
        skip_or_fail(format!(
            "{} with the iceoryx2 package is missing (scripts/setup-python): the soak was not run",
            python.display()
        ));
        return;
    }
    let soak = root().join("scripts/soak");

    let out = Command::new(&python)
        .arg(&soak)
        .arg("--self-test")
        .output()
        .expect("running scripts/soak --self-test");
    assert!(
        out.status.success(),
        "the soak's analysis does not flag fabricated faults:\n{}",
        output_text(&out)
    );

    let awmd = bin("awmd");
    let _ = bin("awm-arm");
    let bin_dir = awmd.parent().unwrap_or(Path::new("."));
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(&python)
        .arg(&soak)
        .args(["--minutes", "1", "--gap", "3"])
        // Twice the stop budget: this guard runs on a shared CI machine without RT settings,
        // beside other tests, and checks that every fault is made safe and recovered with no
        // stale command; the 100 ms budget itself is the hour's verdict (bench/README.md, "Soak":
        // 1 of 70 SIGSTOPs took 101.2 ms there) and tests/tests/hil.rs's.
        .args(["--stop-budget-ms", "200"])
        .arg("--bin-dir")
        .arg(bin_dir)
        .arg("--out")
        .arg(dir.path())
        .env_remove("AWM_IPC_ROOT")
        .env_remove("AWM_IPC_NAMESPACE")
        .output()
        .expect("running scripts/soak");
    let text = output_text(&out);
    let awmd_log = std::fs::read_to_string(dir.path().join("awmd.log")).unwrap_or_default();
    let tail: String = {
        let lines: Vec<&str> = awmd_log.lines().collect();
        lines[lines.len().saturating_sub(40)..].join("\n")
    };
    assert!(
        out.status.success(),
        "the soak failed ({}):\n{text}\n--- awmd.log (tail) ---\n{tail}",
        out.status
    );
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("report.json")).expect("report.json"),
    )
    .expect("report.json is JSON");
    assert_eq!(report["passed"], true, "{text}");
    assert_eq!(report["stale_total"], 0, "{text}");
    let faults = report["faults"].as_array().expect("faults");
    for kind in ["mic", "camera", "sigstop", "arm"] {
        let done: Vec<_> = faults
            .iter()
            .filter(|f| f["kind"] == kind && f["safe_ms"].is_number())
            .collect();
        assert!(!done.is_empty(), "no {kind} fault was injected:\n{text}");
        for f in done {
            assert!(
                f["recover_ms"].is_number() && f["ok"] == true,
                "{kind} fault: {f}\n{text}"
            );
        }
    }
    assert!(text.contains("SOAK PASSED"), "{text}");
}
