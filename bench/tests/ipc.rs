//! The `ipc` benchmark's set-up, not its timing: the publisher and the receiver processes run
//! on different CPUs when the machine has two (a receiver that inherited the publisher's CPU
//! mask measured the scheduler's tick, not the transport), and every message is accounted for
//! as received or lost.

use std::process::Command;

#[test]
fn receivers_run_on_their_own_cpu_and_every_message_is_counted() {
    let dir = std::env::temp_dir().join(format!("awm-bench-ipc-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let json = dir.join("ipc.json");
    let n = 300usize;
    let out = Command::new(env!("CARGO_BIN_EXE_ipc"))
        .args([
            "--rounds",
            "1",
            "--messages",
            &n.to_string(),
            "--gap-us",
            "200",
        ])
        .arg("--json")
        .arg(&json)
        .output()
        .expect("running the ipc benchmark");
    assert!(
        out.status.success(),
        "ipc failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let pinning = v["notes"]["pinning"].as_str().unwrap();
    if awm_bench::allowed_cpus().len() >= 2 {
        let cpu_after = |what: &str| -> usize {
            let rest =
                &pinning[pinning.find(what).unwrap_or_else(|| panic!("{pinning}")) + what.len()..];
            rest.trim_start_matches(|c: char| !c.is_ascii_digit())
                .split(|c: char| !c.is_ascii_digit())
                .next()
                .unwrap()
                .parse()
                .unwrap()
        };
        assert_ne!(
            cpu_after("publisher on CPU"),
            cpu_after("receivers on CPU"),
            "{pinning}"
        );
    }
    // "lost: iceoryx2 A, uds B of N" and the rows' sample counts add up to N per side.
    let lost = v["notes"]["lost"].as_str().unwrap();
    let nums: Vec<usize> = lost
        .split(|c: char| !c.is_ascii_digit())
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().unwrap())
        .collect();
    let (iox_lost, uds_lost, total) = (
        nums[nums.len() - 3],
        nums[nums.len() - 2],
        nums[nums.len() - 1],
    );
    assert_eq!(total, n, "{lost}");
    let rows = v["rows"].as_array().unwrap();
    let count = |side: &str| {
        rows.iter()
            .find(|r| r["side"].as_str().unwrap().starts_with(side))
            .unwrap()["n"]
            .as_u64()
            .unwrap() as usize
    };
    assert_eq!(count("uds") + uds_lost, n);
    assert_eq!(count("iceoryx2") + iox_lost, n);
    assert_eq!(uds_lost, 0, "a stream socket cannot drop: {lost}");
    let _ = std::fs::remove_dir_all(&dir);
}
