//! The shipped numbers fit the stop budget (issue 22): awmd's streamer limits (the `[arm]`
//! calibration `daemon/config/awmd.toml` points at), the command frame and rate there, and the
//! arm driver's shipped dead-man and mock-arm settings must bring the arm to rest within
//! `STOP_BUDGET_MS` of the daemon's death, with each axis' `max_velocity / deceleration` within
//! `MAX_BRAKING_MS`. The files are read as shipped, so changing one number in any of them turns
//! this red.

use std::path::{Path, PathBuf};

use awm_arm::stop_budget::{MAX_BRAKING_MS, STOP_BUDGET_MS, worst_stop_time};
use awm_arm::{BackendKind, Config, MockConfig};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// `[command]` of the shipped awmd config: (calibration file, frame, rate in Hz).
fn awmd_command() -> (PathBuf, String, f64) {
    let path = root().join("daemon/config/awmd.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    let t: toml::Table = text.parse().unwrap();
    let c = t["command"].as_table().expect("[command] in awmd.toml");
    let calib = c["calib"].as_str().expect("command.calib");
    let frame = c["frame"].as_str().expect("command.frame");
    let rate = c["rate_hz"].as_float().expect("command.rate_hz");
    (root().join(calib), frame.to_string(), rate)
}

struct ArmLimits {
    max_velocity: [f64; 6],
}

/// `[arm.limits] max_velocity` of the calibration file (format: calib/README.md; awm-calib
/// checks the rest of it).
fn calib_max_velocity(path: &Path) -> [f64; 6] {
    let text = std::fs::read_to_string(path).unwrap();
    let t: toml::Table = text.parse().unwrap();
    let v = t["arm"]["limits"]["max_velocity"]
        .as_array()
        .unwrap_or_else(|| panic!("{}: no [arm.limits] max_velocity", path.display()));
    let v: Vec<f64> = v.iter().map(|x| x.as_float().unwrap()).collect();
    v.try_into().unwrap()
}

#[test]
fn the_shipped_limits_stop_the_arm_within_the_budget() {
    let (calib, frame, rate_hz) = awmd_command();
    let limits = ArmLimits {
        max_velocity: calib_max_velocity(&calib),
    };
    // The driver as shipped for the Gen3 (arm/config/kortex.toml; its [driver] is the built-in
    // one) and the mock arm's built-in model, which stands for the Gen3's braking.
    let shipped = Config::load(&root().join("arm/config/kortex.toml")).unwrap();
    assert_eq!(shipped.driver.backend, Some(BackendKind::Kortex));
    let driver = shipped.driver;
    let mock = MockConfig::default();
    // The dead-man's age limit is 2 of awmd's periods: the two must agree.
    assert_eq!(
        1e3 / rate_hz,
        driver.streamer_period_ms as f64,
        "awmd's command.rate_hz and awm-arm's driver.streamer_period_ms disagree"
    );
    let rotated = frame == "tool";
    let s = worst_stop_time(&driver, &mock, limits.max_velocity, rotated);
    eprintln!(
        "limits {:?} ({} frame) from {}; mock deceleration {:?} m/s², {:?} rad/s²: per axis \
         {:.1?} ms of braking; worst case {:.1} ms = {:.1} detect + {:.1} latency + {:.1} \
         braking + {:.1} report",
        limits.max_velocity,
        frame,
        calib.display(),
        mock.max_linear_acceleration,
        mock.max_angular_acceleration,
        s.per_axis_braking_ms,
        s.total_ms(),
        s.detect_ms,
        s.latency_ms,
        s.braking_ms,
        s.report_ms
    );
    for (i, ms) in s.per_axis_braking_ms.iter().enumerate() {
        assert!(
            *ms <= MAX_BRAKING_MS,
            "axis {i}: max_velocity {} / deceleration = {ms:.1} ms > {MAX_BRAKING_MS} ms \
             (lower the limit in {} or raise the deadline)",
            limits.max_velocity[i],
            calib.display()
        );
    }
    assert!(
        s.total_ms() <= STOP_BUDGET_MS,
        "worst-case stop {:.1} ms > {STOP_BUDGET_MS} ms: {s:?}",
        s.total_ms()
    );
}
