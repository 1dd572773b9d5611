//! Admittance (PROTOCOL.md section 12) between the real client and the simulator over loopback:
//! SetAdmittance, the tool following the scripted hand, commanded motion refused while in it,
//! and UNSPECIFIED / Stop / CloseSession / the session's inactivity timeout leaving it (the arm
//! holds). No timing is asserted: the pose after the script ends is timing-independent, waits
//! are generous upper bounds.

mod common;

use std::path::Path;
use std::time::Duration;

use awm_core::Twist;
use awm_kortex::codes::{error_code, sub_code};
use awm_kortex::messages as wire;
use awm_kortex::{
    AdmittanceMode, Client, HandScript, KortexError, Pose, ReferenceFrame, ServoingMode, SimConfig,
    Simulator,
};
use common::{client, config, eventually, sim_with};

const LONG: Duration = Duration::from_secs(10);

fn codes(e: &KortexError) -> (u32, u32) {
    e.server_codes()
        .unwrap_or_else(|| panic!("expected an error response, got {e:?}"))
}

fn vx(v: f64) -> Twist {
    Twist {
        linear: [v, 0.0, 0.0],
        angular: [0.0; 3],
    }
}

/// 2 cm/s along base +x for 0.4 s, then 0.2 rad/s about base z for 0.4 s, then let go.
const HAND: &str = "# t_s vx vy vz wx wy wz
0.0, 0.02, 0, 0, 0, 0, 0
0.4, 0,    0, 0, 0, 0, 0.2
0.8, 0,    0, 0, 0, 0, 0
";

fn sim_with_hand(text: &str) -> Simulator {
    sim_with(SimConfig {
        hand: Some(HandScript::parse(text, Path::new("hand.csv")).unwrap()),
        ..SimConfig::default()
    })
}

fn same_pose(a: &Pose, b: &Pose) -> bool {
    (0..3).all(|i| {
        (a.position[i] - b.position[i]).abs() < 1e-6
            && (a.orientation[i] - b.orientation[i]).abs() < 1e-5
    })
}

#[test]
fn in_cartesian_admittance_the_tool_follows_the_hand_and_twists_are_refused() {
    let sim = sim_with_hand(HAND);
    let mut c = client(&sim);
    let p0 = c.get_measured_cartesian_pose().unwrap();
    assert_eq!(
        c.get_control_mode().unwrap(),
        wire::ControlMode::Idle as i32
    );

    c.set_admittance(AdmittanceMode::Cartesian).unwrap();
    assert_eq!(
        c.get_control_mode().unwrap(),
        wire::ControlMode::CartesianAdmittance as i32
    );
    assert_eq!(sim.snapshot().admittance, Some(1));
    assert_eq!(sim.snapshot().motion_owner, Some(c.session_id()));

    // Commanded motion is refused while the hand guides: ERROR_DEVICE / ROBOT_MOVEMENT_IN_PROGRESS.
    let e = c.send_twist(ReferenceFrame::Base, &vx(0.01)).unwrap_err();
    assert_eq!(
        codes(&e),
        (error_code::DEVICE, sub_code::ROBOT_MOVEMENT_IN_PROGRESS)
    );
    assert!(e.to_string().contains("admittance"), "{e}");
    let e = c.send_joint_speeds(&[0.0; 7]).unwrap_err();
    assert_eq!(
        codes(&e),
        (error_code::DEVICE, sub_code::ROBOT_MOVEMENT_IN_PROGRESS)
    );
    assert!(sim.snapshot().last_wire_twist.is_none());

    // While the script runs, the feedback's measured twist is always one of the script's rows
    // (the simulator reports the last 1 ms step's twist), and at least one moving row is seen.
    let rows = [
        vx(0.02),
        Twist {
            linear: [0.0; 3],
            angular: [0.0, 0.0, 0.2],
        },
        Twist::ZERO,
    ];
    let mut seen = [false; 3];
    let mut udp = awm_kortex::CyclicClient::connect(config(&sim)).unwrap();
    while sim.snapshot().pose.orientation[2] < p0.orientation[2] + 0.079 {
        let fb = udp.refresh_feedback().unwrap();
        let t = fb.tool_twist;
        let i = rows
            .iter()
            .position(|r| {
                (0..3).all(|k| {
                    (t.linear[k] - r.linear[k]).abs() < 1e-6
                        && (t.angular[k] - r.angular[k]).abs() < 1e-6
                })
            })
            .unwrap_or_else(|| panic!("measured twist {t:?} is none of the hand's rows"));
        seen[i] = true;
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(seen[0] || seen[1], "never saw the hand move: {seen:?}");

    // After the script: moved 0.02 × 0.4 = 8 mm along x and turned 0.2 × 0.4 = 0.08 rad about
    // base z (θz), exactly up to one 1 ms step at each row boundary (sampled at its midpoint).
    assert!(eventually(LONG, || sim.snapshot().pose.orientation[2]
        >= p0.orientation[2] + 0.08 - 1e-4));
    std::thread::sleep(Duration::from_millis(100));
    let p1 = c.get_measured_cartesian_pose().unwrap();
    let tol = 0.02 * 0.001 + 1e-6;
    assert!(
        (p1.position[0] - p0.position[0] - 0.008).abs() < tol,
        "{p0:?} → {p1:?}"
    );
    assert!((p1.position[1] - p0.position[1]).abs() < 1e-6);
    assert!((p1.position[2] - p0.position[2]).abs() < 1e-6);
    assert!(
        (p1.orientation[2] - p0.orientation[2] - 0.08).abs() < 0.2 * 0.001 + 1e-5,
        "{p0:?} → {p1:?}"
    );
    assert!((p1.orientation[0] - p0.orientation[0]).abs() < 1e-5);
    // The last row (zero) holds: still in admittance, not moving.
    let fb = c.refresh_feedback().unwrap();
    assert_eq!(fb.tool_twist, Twist::ZERO);
    assert!(
        same_pose(&fb.tool_pose, &p1),
        "{:?} vs {p1:?}",
        fb.tool_pose
    );
    assert_eq!(sim.snapshot().admittance, Some(1));

    // UNSPECIFIED leaves admittance: control mode back to idle, twists accepted again.
    c.set_admittance(AdmittanceMode::Unspecified).unwrap();
    assert_eq!(sim.snapshot().admittance, None);
    assert_eq!(
        c.get_control_mode().unwrap(),
        wire::ControlMode::Idle as i32
    );
    c.send_twist(ReferenceFrame::Base, &vx(0.01)).unwrap();
    c.stop().unwrap();
    // UNSPECIFIED outside admittance is a no-op success.
    c.set_admittance(AdmittanceMode::Unspecified).unwrap();
}

/// The simulator's pose, read twice 100 ms apart, asserting it holds.
fn holds(sim: &Simulator) -> Pose {
    let a = sim.snapshot().pose;
    std::thread::sleep(Duration::from_millis(100));
    let b = sim.snapshot().pose;
    assert_eq!(a, b, "the arm moved after leaving admittance");
    b
}

/// A hand that pushes for ever: leaving admittance is the only thing that stops the tool.
const PUSHING: &str = "0 0.01 0 0 0 0 0\n";

#[test]
fn stop_leaves_admittance_and_holds() {
    let sim = sim_with_hand(PUSHING);
    let mut c = client(&sim);
    c.set_admittance(AdmittanceMode::Cartesian).unwrap();
    let p0 = sim.snapshot().pose;
    assert!(eventually(LONG, || sim.snapshot().pose.position[0]
        > p0.position[0] + 1e-3));
    c.stop().unwrap();
    assert_eq!(sim.snapshot().admittance, None);
    holds(&sim);
    assert_eq!(
        c.get_control_mode().unwrap(),
        wire::ControlMode::Idle as i32
    );
    // Entering again restarts the hand's clock from the current pose.
    c.set_admittance(AdmittanceMode::Cartesian).unwrap();
    let p1 = sim.snapshot().pose;
    assert!(eventually(LONG, || sim.snapshot().pose.position[0]
        > p1.position[0] + 1e-3));
    c.set_admittance(AdmittanceMode::Unspecified).unwrap();
    holds(&sim);
}

#[test]
fn losing_the_session_leaves_admittance_and_holds() {
    let sim = sim_with_hand(PUSHING);
    // Connection inactivity timeout: a silent client loses its motion after 200 ms.
    let mut cfg = config(&sim);
    cfg.connection_inactivity_timeout = Duration::from_millis(200);
    cfg.keep_alive_interval = Duration::from_millis(50);
    let mut quiet = Client::connect(cfg).unwrap();
    quiet.set_admittance(AdmittanceMode::Cartesian).unwrap();
    assert_eq!(sim.snapshot().admittance, Some(1));
    // It goes silent (no keep-alive): the timeout leaves admittance.
    assert!(eventually(LONG, || sim.snapshot().admittance.is_none()));
    assert_eq!(sim.snapshot().connection_timeouts, 1);
    holds(&sim);
    // Another session may move the arm again.
    let mut other = client(&sim);
    other.send_twist(ReferenceFrame::Base, &vx(0.01)).unwrap();
    other.stop().unwrap();

    // CloseSession of the session that entered admittance leaves it too.
    other.set_admittance(AdmittanceMode::Cartesian).unwrap();
    assert_eq!(sim.snapshot().admittance, Some(1));
    other.close().unwrap();
    assert!(eventually(LONG, || sim.snapshot().admittance.is_none()));
    holds(&sim);
}

#[test]
fn without_a_hand_the_arm_stays_still_in_admittance() {
    let sim = sim_with(SimConfig::default());
    let mut c = client(&sim);
    c.set_admittance(AdmittanceMode::Cartesian).unwrap();
    let p0 = c.get_measured_cartesian_pose().unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let fb = c.refresh_feedback().unwrap();
    assert_eq!(fb.tool_twist, Twist::ZERO);
    assert!(same_pose(&fb.tool_pose, &p0));
    assert_eq!(
        c.get_control_mode().unwrap(),
        wire::ControlMode::CartesianAdmittance as i32
    );
}

#[test]
fn joint_and_null_space_are_refused_and_the_mode_rules_apply() {
    let sim = sim_with_hand(PUSHING);
    let mut c = client(&sim);
    for m in [AdmittanceMode::Joint, AdmittanceMode::NullSpace] {
        let e = c.set_admittance(m).unwrap_err();
        assert_eq!(
            codes(&e),
            (error_code::DEVICE, sub_code::UNIMPLEMENTED),
            "{m:?}"
        );
    }
    let e = c
        .call_raw(
            awm_kortex::codes::rpc::SET_ADMITTANCE,
            &wire::Admittance { admittance_mode: 9 },
        )
        .unwrap_err();
    assert_eq!(codes(&e), (error_code::DEVICE, sub_code::INVALID_PARAM));
    assert_eq!(sim.snapshot().admittance, None);

    // Admittance needs single-level servoing, like twists; a servoing-mode change leaves it.
    c.set_servoing_mode(ServoingMode::LowLevel).unwrap();
    let e = c.set_admittance(AdmittanceMode::Cartesian).unwrap_err();
    assert_eq!(
        codes(&e),
        (error_code::DEVICE, sub_code::WRONG_SERVOING_MODE)
    );
    c.set_servoing_mode(ServoingMode::SingleLevel).unwrap();
    c.set_admittance(AdmittanceMode::Cartesian).unwrap();
    c.set_servoing_mode(ServoingMode::LowLevel).unwrap();
    assert_eq!(sim.snapshot().admittance, None);
    holds(&sim);
    c.set_servoing_mode(ServoingMode::SingleLevel).unwrap();

    // In fault it is refused; an emergency stop leaves it.
    c.set_admittance(AdmittanceMode::Cartesian).unwrap();
    c.apply_emergency_stop().unwrap();
    assert_eq!(sim.snapshot().admittance, None);
    holds(&sim);
    let e = c.set_admittance(AdmittanceMode::Cartesian).unwrap_err();
    assert_eq!(codes(&e), (error_code::DEVICE, sub_code::ROBOT_IN_FAULT));
    c.clear_faults().unwrap();
    c.set_admittance(AdmittanceMode::Cartesian).unwrap();
}

/// `awm-kortex-sim --hand FILE` refuses a bad file at start, naming the file and the line.
#[test]
fn the_binary_refuses_a_bad_hand_file_naming_file_and_line() {
    let dir = std::env::temp_dir().join(format!("awm-kortex-hand-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("hand.csv");
    std::fs::write(&bad, "0 0 0 0 0 0 0\n0.5 0.01 0 0 0 0\n").unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_awm-kortex-sim"))
        .args(["--tcp-port", "0", "--udp-port", "0", "--hand"])
        .arg(&bad)
        .env_remove("RUST_BACKTRACE")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains(&format!("hand file {}, line 2: 6 fields", bad.display())),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
