//! The `hear_act` benchmark's plumbing, not its timing: 10 clicks into the fake ALSA microphone,
//! through awmd (device source, the click bundle of `onnx/python/click_models.py`) with each
//! `control.trigger` (`--trigger both`: period, then audio), each click answered by a command;
//! the report has the total and every part for each click and trigger, the parts add up to the
//! total, and the two sides' ratio is there. No latency is asserted (timing is measured in bench/README.md, never asserted).

use std::process::Command;

use awm_tests::{bin, root, skip_or_fail};

const CLICKS: usize = 10;

#[test]
fn every_click_is_answered_and_the_parts_add_up() {
    let python = root().join(".venv/bin/python");
    if !python.exists() {
        skip_or_fail(format!(
            "{} missing (scripts/setup-python): the click bundle cannot be made, hear_act not run",
            python.display()
        ));
        return;
    }
    let dir = std::env::temp_dir().join(format!("awm-bench-hear-act-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let models = dir.join("click");
    let out = Command::new(&python)
        .arg(root().join("onnx/python/click_models.py"))
        .arg(root().join("onnx/models/realtime"))
        .arg(&models)
        .output()
        .expect("running click_models.py");
    assert!(
        out.status.success(),
        "click_models.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Always: an awmd of another build may speak another message schema (IncompatibleTypes).
    let awmd = bin("awmd");
    let json = dir.join("hear_act.json");
    let out = Command::new(env!("CARGO_BIN_EXE_hear_act"))
        .arg("--models")
        .arg(&models)
        .arg("--awmd")
        .arg(&awmd)
        .args(["--clicks", &CLICKS.to_string(), "--gap-ms", "600"])
        .args(["--trigger", "both", "--blocks", "1"])
        .arg("--json")
        .arg(&json)
        .output()
        .expect("running hear_act");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "hear_act failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(
        rows.len(),
        14,
        "the total and six parts for each trigger:\n{stdout}"
    );
    for trigger in ["period", "audio"] {
        let note = |k: &str| -> usize {
            v["notes"][format!("{trigger}: {k}")]
                .as_str()
                .unwrap_or_else(|| panic!("no note {trigger}: {k}:\n{stdout}"))
                .parse()
                .unwrap()
        };
        assert_eq!(note("clicks_sent"), CLICKS, "{stdout}");
        assert_eq!(note("clicks_not_quiet_before"), 0, "{stdout}");
        assert_eq!(note("clicks_missed"), 0, "{stdout}");
        assert_eq!(note("clicks_without_tick"), 0, "{stdout}");
        assert_eq!(note("clicks_answered"), CLICKS, "{stdout}");
        let side: Vec<_> = rows.iter().filter(|r| r["side"] == trigger).collect();
        assert_eq!(side.len(), 7, "{trigger}:\n{stdout}");
        for r in &side {
            assert_eq!(r["n"].as_u64(), Some(CLICKS as u64), "{r}");
            for k in ["p50_us", "p99_us", "max_us", "mean_us"] {
                assert!(r[k].as_f64().is_some(), "{k} of {r}");
            }
        }
        assert!(
            side[0]["bench"]
                .as_str()
                .unwrap()
                .starts_with("hear -> act")
        );
        // The parts telescope: their means add up to the total's (exactly, up to the JSON's
        // rounding, unless a part had to be clamped at 0: then the report says so).
        if note("clock order violations (part < 0, clamped to 0)") == 0 {
            let sum: f64 = side[1..]
                .iter()
                .map(|r| r["mean_us"].as_f64().unwrap())
                .sum();
            let total = side[0]["mean_us"].as_f64().unwrap();
            assert!(
                (sum - total).abs() < 0.01,
                "{trigger}: parts {sum} µs vs total {total} µs:\n{stdout}"
            );
        }
    }
    // Both sides measured in one run: the ratio row is there.
    let ratios = v["ratios"].as_array().unwrap();
    assert_eq!(ratios.len(), 1, "{stdout}");
    assert_eq!(ratios[0]["label"], "period/audio", "{stdout}");
    let _ = std::fs::remove_dir_all(&dir);
}
