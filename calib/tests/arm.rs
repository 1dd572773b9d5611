//! The `[arm]` section: the bundled file loads, round-trips, and every bad value is refused with
//! the file and the field named.

use std::path::{Path, PathBuf};

use awm_calib::{
    ArmCalibration, ArmFrames, BoxMode, CalibError, CalibrationFile, LimitsConfig, WorkspaceConfig,
    load_arm,
};
use awm_core::Frame;

fn bundled() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("arm/kinova_gen3.toml")
}

fn sample() -> ArmCalibration {
    ArmCalibration {
        limits: LimitsConfig {
            max_velocity: [0.2, 0.2, 0.2, 0.5, 0.5, 0.5],
            max_acceleration: [1.0; 6],
            max_jerk: [9.0; 6],
        },
        workspace: Some(WorkspaceConfig {
            min_m: [0.1, -0.4, 0.0],
            max_m: [0.7, 0.4, 0.6],
            mode: BoxMode::Zero,
            target_lookahead_s: 0.1,
        }),
        frames: ArmFrames {
            policy: Frame::Base,
            calib_rotation_xyzw: [
                0.0,
                0.0,
                std::f64::consts::FRAC_1_SQRT_2,
                std::f64::consts::FRAC_1_SQRT_2,
            ],
            lever_arm_m: [0.0, 0.0, 0.12],
        },
    }
}

#[test]
fn the_bundled_arm_file_loads() {
    let arm = load_arm(&bundled())
        .unwrap()
        .expect("bundled file has [arm]");
    assert_eq!(arm.limits.max_velocity, [0.05, 0.05, 0.05, 0.1, 0.1, 0.1]);
    assert_eq!(arm.frames.policy, Frame::Tool);
    let w = arm.workspace.unwrap();
    assert_eq!(w.mode, BoxMode::Clip);
    // The box contains the mock arm's start pose and the origin.
    for p in [[0.4, 0.0, 0.3], [0.0; 3]] {
        assert!((0..3).all(|i| w.min_m[i] < p[i] && p[i] < w.max_m[i]));
    }
    // Its audio section is absent, and asking for one says so.
    let file = CalibrationFile::load(&bundled()).unwrap();
    assert!(file.audio.is_none());
    let e = file.audio(&bundled()).unwrap_err().to_string();
    assert!(e.contains("no [audio] section"), "{e}");
}

#[test]
fn arm_section_round_trips_and_optional_parts_default() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("arm.toml");
    let file = CalibrationFile::with_arm(sample());
    file.save(&p).unwrap();
    assert_eq!(CalibrationFile::load(&p).unwrap(), file);

    std::fs::write(
        &p,
        "format = \"awm-calibration\"\nversion = 1\n[arm.limits]\n\
         max_velocity = [1, 1, 1, 1, 1, 1]\nmax_acceleration = [2, 2, 2, 2, 2, 2]\n\
         max_jerk = [3, 3, 3, 3, 3, 3]\n",
    )
    .unwrap();
    let arm = load_arm(&p).unwrap().unwrap();
    assert_eq!(arm.workspace, None);
    assert_eq!(arm.frames, ArmFrames::default());
    assert_eq!(arm.frames.calib_rotation_xyzw, [0.0, 0.0, 0.0, 1.0]);

    std::fs::write(&p, "format = \"awm-calibration\"\nversion = 1\n").unwrap();
    assert_eq!(load_arm(&p).unwrap(), None);
}

fn refused(text: &str) -> String {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("cell7.toml");
    std::fs::write(&p, text).unwrap();
    let e = load_arm(&p).unwrap_err();
    assert!(
        matches!(e, CalibError::Invalid { .. } | CalibError::Parse { .. }),
        "{e:?}"
    );
    let e = e.to_string();
    assert!(e.contains("cell7.toml"), "file not named: {e}");
    e
}

#[test]
fn bad_values_name_file_and_field() {
    let good = std::fs::read_to_string(bundled()).unwrap();
    let cases: [(&str, &str, &str); 7] = [
        (
            "max_velocity = [0.05, 0.05, 0.05, 0.1, 0.1, 0.1]",
            "max_velocity = [0.05, 0.05, -1.0, 0.1, 0.1, 0.1]",
            "arm.limits.max_velocity[2]",
        ),
        (
            "max_jerk = [10.0, 10.0, 10.0, 30.0, 30.0, 30.0]",
            "max_jerk = [10.0, 10.0, 10.0, 30.0, 30.0, nan]",
            "arm.limits.max_jerk[5]",
        ),
        (
            "max_m = [0.9, 0.9, 1.2]",
            "max_m = [0.9, -0.95, 1.2]",
            "arm.workspace.max_m[1]",
        ),
        (
            "target_lookahead_s = 0.25",
            "target_lookahead_s = -1.0",
            "arm.workspace.target_lookahead_s",
        ),
        (
            "calib_rotation_xyzw = [0.0, 0.0, 0.0, 1.0]",
            "calib_rotation_xyzw = [0.0, 0.0, 0.5, 1.0]",
            "arm.frames.calib_rotation_xyzw",
        ),
        (
            "lever_arm_m = [0.0, 0.0, 0.0]",
            "lever_arm_m = [0.0, inf, 0.0]",
            "arm.frames.lever_arm_m[1]",
        ),
        // Unknown keys: toml's message names the key.
        ("mode = \"clip\"", "mode = \"clip\"\nmargin = 3", "margin"),
    ];
    for (from, to, field) in cases {
        assert!(good.contains(from), "{from}");
        let e = refused(&good.replace(from, to));
        assert!(e.contains(field), "field {field} not named: {e}");
    }
    // A wrong enum value and a wrong array length are parse errors naming the key.
    let e = refused(&good.replace("policy = \"tool\"", "policy = \"camera\""));
    assert!(e.contains("camera") || e.contains("policy"), "{e}");
    let e = refused(&good.replace(
        "max_acceleration = [1.0, 1.0, 1.0, 3.0, 3.0, 3.0]",
        "max_acceleration = [1.0, 1.0, 1.0]",
    ));
    assert!(e.contains("max_acceleration"), "{e}");
}
