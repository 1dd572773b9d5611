//! Client ↔ simulator over real loopback sockets: every RPC, the error paths, units at the
//! boundary, inactivity timeouts, garbage, several clients. No timing is asserted: waits are
//! generous upper bounds.

mod common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use awm_core::Twist;
use awm_kortex::codes::{frame_type, rpc, sub_code, uid};
use awm_kortex::frame::{self, Frame};
use awm_kortex::messages as wire;
use awm_kortex::units::{deg_to_rad, rad_to_deg};
use awm_kortex::{
    Client, CyclicClient, KortexError, Notification, OverLimit, ReferenceFrame, ServoingMode,
    SimConfig,
};
use common::{client, config, eventually, sim, sim_with};
use prost::Message;

const LONG: Duration = Duration::from_secs(5);

fn codes(e: &KortexError) -> (u32, u32) {
    e.server_codes()
        .unwrap_or_else(|| panic!("expected an error response, got {e:?}"))
}

fn wz(rad_s: f64) -> Twist {
    Twist {
        linear: [0.0; 3],
        angular: [0.0, 0.0, rad_s],
    }
}

#[test]
fn session_lifecycle() {
    let sim = sim();
    let c = client(&sim);
    assert_ne!(c.session_id(), 0);
    assert!(eventually(LONG, || sim.snapshot().sessions == 1));
    c.close().unwrap();
    assert!(eventually(LONG, || sim.snapshot().sessions == 0));
}

#[test]
fn bad_credentials_are_refused() {
    let sim = sim();
    let mut cfg = config(&sim);
    cfg.password = "nope".into();
    let e = Client::connect(cfg.clone()).unwrap_err();
    assert_eq!(codes(&e), (1, sub_code::INVALID_PASSWORD));
    cfg.username = "mallory".into();
    let e = Client::connect(cfg).unwrap_err();
    assert_eq!(codes(&e), (1, sub_code::USER_NOT_FOUND));
    assert!(e.to_string().contains("CreateSession"), "{e}");
}

#[test]
fn units_converted_at_the_boundary() {
    let sim = sim();
    let mut c = client(&sim);
    let p0 = c.get_measured_cartesian_pose().unwrap();
    // The sim starts at theta (90, 0, 90) deg: the client must report rad.
    assert!(
        (p0.orientation[0] - deg_to_rad(90.0)).abs() < 1e-5,
        "{p0:?}"
    );
    assert!(
        (p0.orientation[2] - deg_to_rad(90.0)).abs() < 1e-5,
        "{p0:?}"
    );

    c.send_twist(ReferenceFrame::Base, &wz(0.5)).unwrap();
    let wire_twist = sim.snapshot().last_wire_twist.unwrap().twist.unwrap();
    assert!(
        (wire_twist.angular_z - 28.647_89).abs() < 1e-3,
        "wire carries deg/s: {wire_twist:?}"
    );
    std::thread::sleep(Duration::from_millis(100));
    c.send_twist(ReferenceFrame::Base, &Twist::ZERO).unwrap();
    let p1 = c.get_measured_cartesian_pose().unwrap();
    let sim_pose = sim.snapshot().pose;
    // Client pose (rad) equals the sim's internal pose (rad) to f32 precision.
    for i in 0..3 {
        assert!((p1.orientation[i] - sim_pose.orientation[i]).abs() < 1e-4);
        assert!((p1.position[i] - sim_pose.position[i]).abs() < 1e-5);
    }
    // It rotated about base z, by 0.5 rad/s × (at least 0.1 s): more than 2.8 deg, in rad.
    let turned = p1.orientation[2] - p0.orientation[2];
    assert!(turned > 0.04 && turned < 1.0, "turned {turned} rad");

    // Joint speeds: 0.5 rad/s on the wire is 28.65 deg/s; angles come back in rad.
    let a0 = c.get_measured_joint_angles().unwrap();
    assert_eq!(a0.len(), 7);
    assert!((a0[2] - deg_to_rad(180.0)).abs() < 1e-5);
    c.send_joint_speeds(&[0.5, 0.0, 0.0, 0.0, 0.0, 0.0, -0.25])
        .unwrap();
    let js = sim.snapshot().joint_speeds_deg.unwrap();
    assert!((js[0] - 28.647_89).abs() < 1e-3 && (js[6] + 14.323_94).abs() < 1e-3);
    std::thread::sleep(Duration::from_millis(50));
    c.stop().unwrap();
    let a1 = c.get_measured_joint_angles().unwrap();
    assert!(a1[0] > a0[0] && a1[0] - a0[0] < 1.0, "{a0:?} -> {a1:?}");
    assert!(!sim.snapshot().is_moving());
}

#[test]
fn twist_persists_until_replaced_or_stopped() {
    let sim = sim();
    let mut c = client(&sim);
    let v = Twist {
        linear: [0.05, 0.0, 0.0],
        angular: [0.0; 3],
    };
    c.send_twist(ReferenceFrame::Base, &v).unwrap();
    let x0 = c.get_measured_cartesian_pose().unwrap().position[0];
    // No further commands: only keep-alives. The arm keeps moving.
    let end = Instant::now() + Duration::from_millis(200);
    while Instant::now() < end {
        c.keep_alive_if_due(Instant::now()).unwrap();
        std::thread::sleep(Duration::from_millis(10));
    }
    let x1 = c.get_measured_cartesian_pose().unwrap().position[0];
    assert!(x1 > x0, "kept moving: {x0} -> {x1}");
    assert!(sim.snapshot().is_moving());
    // Zero twist stops it.
    c.send_twist(ReferenceFrame::Base, &Twist::ZERO).unwrap();
    assert!(!sim.snapshot().is_moving());
    // Stop stops it too, and succeeds while nothing moves.
    c.send_twist(ReferenceFrame::Tool, &v).unwrap();
    assert!(sim.snapshot().is_moving());
    c.stop().unwrap();
    assert!(!sim.snapshot().is_moving());
    c.stop().unwrap();
    // halt() = zero twist + Stop.
    c.send_twist(ReferenceFrame::Mixed, &v).unwrap();
    c.halt().unwrap();
    assert!(!sim.snapshot().is_moving());
}

#[test]
fn over_limit_twist_is_saturated_by_default() {
    let sim = sim();
    let mut c = client(&sim);
    let t = Twist {
        linear: [3.0, 4.0, 0.0],
        angular: [0.0, 0.0, deg_to_rad(300.0)],
    };
    c.send_twist(ReferenceFrame::Base, &t).unwrap();
    let (_, s) = sim.snapshot().twist.unwrap();
    assert!((s.linear_norm() - 0.5).abs() < 1e-6);
    assert!(
        (s.linear[0] / s.linear[1] - 0.75).abs() < 1e-6,
        "direction kept"
    );
    assert!((rad_to_deg(s.angular_norm()) - 100.0).abs() < 1e-3);
    std::thread::sleep(Duration::from_millis(50));
    c.stop().unwrap();
    let snap = sim.snapshot();
    assert!(
        snap.max_linear_speed <= 0.5 + 1e-9,
        "{}",
        snap.max_linear_speed
    );
    assert!(
        snap.max_angular_speed <= 100.0 + 1e-6,
        "{}",
        snap.max_angular_speed
    );
}

#[test]
fn over_limit_twist_refused_when_configured() {
    let sim = sim_with(SimConfig {
        over_limit: OverLimit::Reject,
        ..SimConfig::default()
    });
    let mut c = client(&sim);
    let ok = Twist {
        linear: [0.1, 0.0, 0.0],
        angular: [0.0; 3],
    };
    c.send_twist(ReferenceFrame::Base, &ok).unwrap();
    let fast = Twist {
        linear: [0.6, 0.0, 0.0],
        angular: [0.0; 3],
    };
    let e = c.send_twist(ReferenceFrame::Base, &fast).unwrap_err();
    assert_eq!(codes(&e), (3, sub_code::VALUE_IS_ABOVE_MAXIMUM));
    // The previous motion is kept.
    let (_, s) = sim.snapshot().twist.unwrap();
    assert!((s.linear[0] - 0.1).abs() < 1e-6);
    // A client configured to clamp never trips the refusal.
    let mut cfg = config(&sim);
    cfg.twist_limits = Some((0.5, deg_to_rad(100.0)));
    let mut c2 = Client::connect(cfg).unwrap();
    c2.send_twist(ReferenceFrame::Base, &fast).unwrap();
    let (_, s) = sim.snapshot().twist.unwrap();
    assert!((s.linear[0] - 0.5).abs() < 1e-6);
    c2.stop().unwrap();
}

#[test]
fn servoing_mode_and_wrong_mode_error() {
    let sim = sim();
    let mut c = client(&sim);
    assert_eq!(
        c.get_servoing_mode().unwrap(),
        Some(ServoingMode::SingleLevel)
    );
    c.send_twist(ReferenceFrame::Base, &wz(0.1)).unwrap();
    c.set_servoing_mode(ServoingMode::LowLevel).unwrap();
    assert!(!sim.snapshot().is_moving(), "mode change stops motion");
    assert_eq!(c.get_servoing_mode().unwrap(), Some(ServoingMode::LowLevel));
    assert_eq!(
        c.get_arm_state().unwrap(),
        wire::ArmState::ServoingLowLevel as i32
    );
    let e = c.send_twist(ReferenceFrame::Base, &wz(0.1)).unwrap_err();
    assert_eq!(codes(&e), (3, sub_code::WRONG_SERVOING_MODE));
    assert!(e.is_wrong_servoing_mode());
    let e = c.send_joint_speeds(&[0.0; 7]).unwrap_err();
    assert!(e.is_wrong_servoing_mode(), "{e}");
    c.set_servoing_mode(ServoingMode::SingleLevel).unwrap();
    assert_eq!(
        c.get_arm_state().unwrap(),
        wire::ArmState::ServoingReady as i32
    );
    c.send_twist(ReferenceFrame::Base, &wz(0.1)).unwrap();
    c.stop().unwrap();
    // Unspecified mode is an invalid parameter.
    let e = c
        .call_raw(
            rpc::SET_SERVOING_MODE,
            &wire::ServoingModeInformation { servoing_mode: 0 },
        )
        .unwrap_err();
    assert_eq!(codes(&e), (3, sub_code::INVALID_PARAM));
    // Refresh needs low-level servoing.
    let e = c
        .call_raw(rpc::REFRESH, &wire::CyclicCommand::default())
        .unwrap_err();
    assert_eq!(codes(&e), (3, sub_code::WRONG_SERVOING_MODE));
}

#[test]
fn emergency_stop_then_clear_faults_with_notifications() {
    let sim = sim();
    let mut c = client(&sim);
    let mut watcher = client(&sim);
    let h = watcher.subscribe_arm_state().unwrap();
    assert_eq!(h, 1);
    c.send_twist(ReferenceFrame::Base, &wz(0.2)).unwrap();
    c.apply_emergency_stop().unwrap();
    assert!(!sim.snapshot().is_moving());
    assert_eq!(c.get_arm_state().unwrap(), wire::ArmState::InFault as i32);
    let e = c.send_twist(ReferenceFrame::Base, &wz(0.2)).unwrap_err();
    assert_eq!(codes(&e), (3, sub_code::ROBOT_IN_FAULT));
    assert!(e.is_in_fault());
    let n = watcher.poll_notifications(LONG).unwrap();
    assert!(
        matches!(
            n.as_slice(),
            [Notification::ArmState {
                handle: 1,
                state: 4,
                timestamp: Some(_)
            }]
        ),
        "{n:?}"
    );
    c.clear_faults().unwrap();
    assert_eq!(
        c.get_arm_state().unwrap(),
        wire::ArmState::ServoingReady as i32
    );
    let n = watcher.poll_notifications(LONG).unwrap();
    assert!(
        matches!(n.as_slice(), [Notification::ArmState { state: 7, .. }]),
        "{n:?}"
    );
    c.send_twist(ReferenceFrame::Base, &wz(0.2)).unwrap();
    c.stop().unwrap();
    // Feedback shows the fault banks: an injected fault, then cleared.
    sim.inject_fault(0x10);
    let f = c.refresh_feedback().unwrap();
    assert_eq!(f.arm_state, wire::ArmState::InFault as i32);
    assert_eq!(f.fault_banks[0], 0x10);
    c.clear_faults().unwrap();
    assert_eq!(c.refresh_feedback().unwrap().fault_banks[0], 0);
    // Unsubscribe, then an unknown handle.
    // The fault and its clearing were published too (drain them before unsubscribing).
    let mut seen = Vec::new();
    assert!(eventually(LONG, || {
        seen.extend(
            watcher
                .poll_notifications(Duration::from_millis(20))
                .unwrap(),
        );
        seen.len() >= 2
    }));
    assert!(matches!(
        seen.as_slice(),
        [
            Notification::ArmState { state: 4, .. },
            Notification::ArmState { state: 7, .. }
        ]
    ));
    watcher.unsubscribe(h).unwrap();
    let e = watcher.unsubscribe(h).unwrap_err();
    assert_eq!(codes(&e), (3, sub_code::ENTITY_NOT_FOUND));
    c.apply_emergency_stop().unwrap();
    c.clear_faults().unwrap();
    let n = watcher
        .poll_notifications(Duration::from_millis(100))
        .unwrap();
    assert!(n.is_empty(), "no notifications after unsubscribe: {n:?}");
}

#[test]
fn unsupported_method_and_service() {
    let sim = sim();
    let mut c = client(&sim);
    let e = c
        .call_raw(rpc::GET_AVAILABLE_WIFI, &wire::Empty {})
        .unwrap_err();
    assert_eq!(codes(&e), (1, sub_code::UNSUPPORTED_METHOD));
    let e = c.call_raw(uid(99, 1), &wire::Empty {}).unwrap_err();
    assert_eq!(codes(&e), (1, sub_code::UNSUPPORTED_SERVICE));
    // Undecodable payload.
    let bad = wire::ErrorInfo {
        error_code: 0,
        error_sub_code: 0,
        error_sub_string: "x".repeat(3),
    }; // field 3 as a string, but TwistCommand field 3 is a varint: wrong wire type
    let e = c.call_raw(rpc::SEND_TWIST_COMMAND, &bad).unwrap_err();
    assert_eq!(codes(&e), (1, sub_code::PAYLOAD_DECODING_ERR));
    // Unspecified reference frame.
    let e = c
        .call_raw(
            rpc::SEND_TWIST_COMMAND,
            &wire::TwistCommand {
                reference_frame: 0,
                twist: None,
                duration: 0,
            },
        )
        .unwrap_err();
    assert_eq!(codes(&e), (3, sub_code::INVALID_PARAM));
    // Non-finite twists never leave the client.
    let e = c
        .send_twist(ReferenceFrame::Base, &wz(f64::NAN))
        .unwrap_err();
    assert!(matches!(e, KortexError::InvalidArgument { .. }));
    // The connection is still fine.
    c.keep_alive().unwrap();
}

#[test]
fn timeout_when_the_arm_does_not_answer() {
    let sim = sim();
    let mut c = client(&sim);
    sim.set_unresponsive(true);
    let e = c
        .call_raw_timeout(
            rpc::GET_ARM_STATE,
            &wire::Empty {},
            Duration::from_millis(200),
        )
        .unwrap_err();
    assert!(e.is_timeout(), "{e}");
    assert!(!e.is_connection_lost());
    assert!(e.to_string().contains("Base.GetArmState"), "{e}");
    sim.set_unresponsive(false);
    assert_eq!(
        c.get_arm_state().unwrap(),
        wire::ArmState::ServoingReady as i32
    );
}

#[test]
fn connection_inactivity_stops_the_arm_unless_the_loop_keeps_it_alive() {
    let sim = sim();
    let mut cfg = config(&sim);
    cfg.connection_inactivity_timeout = Duration::from_millis(300);
    cfg.keep_alive_interval = Duration::from_millis(50);
    let mut c = Client::connect(cfg).unwrap();
    c.send_twist(ReferenceFrame::Base, &wz(0.1)).unwrap();
    // A live control loop (keep_alive_if_due each iteration) keeps the motion going.
    let end = Instant::now() + Duration::from_millis(700);
    let mut sent = 0;
    while Instant::now() < end {
        if c.keep_alive_if_due(Instant::now()).unwrap() {
            sent += 1;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(sent >= 2, "keep-alives sent: {sent}");
    assert!(
        sim.snapshot().is_moving(),
        "a live loop keeps the session active"
    );
    // The loop hangs (no calls at all): the sim stops the arm.
    assert!(eventually(Duration::from_secs(10), || !sim
        .snapshot()
        .is_moving()));
    assert_eq!(sim.snapshot().connection_timeouts, 1);
    // The session outlives the connection timeout: the client can carry on.
    assert_eq!(
        c.get_arm_state().unwrap(),
        wire::ArmState::ServoingReady as i32
    );
}

#[test]
fn dead_client_is_stopped_by_connection_timeout() {
    let sim = sim();
    let mut cfg = config(&sim);
    cfg.connection_inactivity_timeout = Duration::from_millis(300);
    cfg.keep_alive_interval = Duration::from_millis(50);
    let mut c = Client::connect(cfg).unwrap();
    c.send_twist(ReferenceFrame::Base, &wz(0.1)).unwrap();
    drop(c); // the process "dies": socket closed without CloseSession
    assert!(sim.snapshot().is_moving() || sim.snapshot().connection_timeouts == 1);
    assert!(eventually(Duration::from_secs(10), || !sim
        .snapshot()
        .is_moving()));
    assert!(eventually(LONG, || sim.snapshot().sessions == 0));
}

#[test]
fn session_inactivity_timeout_closes_the_session() {
    let sim = sim();
    let mut cfg = config(&sim);
    cfg.session_inactivity_timeout = Duration::from_millis(300);
    cfg.connection_inactivity_timeout = Duration::from_millis(200);
    cfg.keep_alive_interval = Duration::from_millis(50);
    let mut c = Client::connect(cfg).unwrap();
    c.send_twist(ReferenceFrame::Base, &wz(0.1)).unwrap();
    assert!(eventually(Duration::from_secs(10), || sim
        .snapshot()
        .session_expiries
        == 1));
    assert!(!sim.snapshot().is_moving(), "the arm stopped");
    let e = c.get_arm_state().unwrap_err();
    assert_eq!(codes(&e), (1, sub_code::INVALID_SESSION));
    assert!(
        e.is_connection_lost(),
        "a driver reconnects on INVALID_SESSION"
    );
}

#[test]
fn limits_hard_and_soft() {
    let sim = sim();
    let mut c = client(&sim);
    let hard = c.get_kinematic_hard_limits().unwrap();
    assert!((hard.twist_linear - 0.5).abs() < 1e-6);
    assert!(
        (hard.twist_angular - deg_to_rad(100.0)).abs() < 1e-6,
        "rad/s"
    );
    let expect = [80.0, 80.0, 80.0, 80.0, 70.0, 70.0, 70.0].map(deg_to_rad);
    assert_eq!(hard.joint_speed.len(), 7);
    for (a, b) in hard.joint_speed.iter().zip(expect) {
        assert!((a - b).abs() < 1e-6);
    }
    let soft = c.get_all_kinematic_soft_limits().unwrap();
    let cj = wire::ControlMode::CartesianJoystick;
    assert!(
        soft.iter()
            .any(|l| l.control_mode == cj as i32 && l.twist_linear == hard.twist_linear)
    );

    c.set_twist_linear_soft_limit(cj, 0.2).unwrap();
    c.set_twist_angular_soft_limit(cj, deg_to_rad(30.0))
        .unwrap();
    let t = Twist {
        linear: [1.0, 0.0, 0.0],
        angular: [0.0, 0.0, 1.0],
    };
    c.send_twist(ReferenceFrame::Base, &t).unwrap();
    let (_, s) = sim.snapshot().twist.unwrap();
    assert!((s.linear_norm() - 0.2).abs() < 1e-6);
    assert!((rad_to_deg(s.angular_norm()) - 30.0).abs() < 1e-3);
    c.stop().unwrap();
    let soft = c.get_all_kinematic_soft_limits().unwrap();
    let l = soft.iter().find(|l| l.control_mode == cj as i32).unwrap();
    assert!((l.twist_angular - deg_to_rad(30.0)).abs() < 1e-6);

    let e = c.set_twist_linear_soft_limit(cj, 0.6).unwrap_err();
    assert_eq!(codes(&e), (3, sub_code::VALUE_IS_ABOVE_MAXIMUM));
    let e = c.set_twist_angular_soft_limit(cj, 0.0).unwrap_err();
    assert_eq!(codes(&e), (3, sub_code::VALUE_IS_BELOW_MINIMUM));
    // Joint speeds: wrong count, and saturation at 80 deg/s.
    let e = c.send_joint_speeds(&[0.1, 0.1, 0.1]).unwrap_err();
    assert_eq!(codes(&e), (3, sub_code::CONTROL_ACTUATOR_COUNT_MISMATCH));
    c.send_joint_speeds(&[10.0, 0.0, 0.0, 0.0, 0.0, 0.0, -10.0])
        .unwrap();
    let js = sim.snapshot().joint_speeds_deg.unwrap();
    assert!(
        (js[0] - 80.0).abs() < 1e-9 && (js[6] + 70.0).abs() < 1e-9,
        "{js:?}"
    );
    c.stop().unwrap();
    assert_eq!(c.get_actuator_count().unwrap(), 7);
}

#[test]
fn cyclic_feedback_over_udp() {
    let sim = sim();
    let mut c = client(&sim);
    let mut u = CyclicClient::connect(config(&sim)).unwrap();
    assert_ne!(u.session_id(), 0);
    let pose = c.get_measured_cartesian_pose().unwrap();
    let f = u.refresh_feedback().unwrap();
    assert_eq!(f.arm_state, wire::ArmState::ServoingReady as i32);
    for i in 0..3 {
        assert!((f.tool_pose.orientation[i] - pose.orientation[i]).abs() < 1e-4);
        assert!((f.tool_pose.position[i] - pose.position[i]).abs() < 1e-5);
    }
    assert_eq!(f.joint_positions.len(), 7);
    assert!(
        (f.joint_positions[2] - deg_to_rad(180.0)).abs() < 1e-5,
        "rad"
    );
    // Measured tool twist comes back in rad/s.
    c.send_twist(ReferenceFrame::Base, &wz(0.5)).unwrap();
    assert!(eventually(LONG, || {
        let f = u.refresh_feedback().unwrap();
        (f.tool_twist.angular[2] - 0.5).abs() < 1e-4
    }));
    c.stop().unwrap();
    let id1 = u.refresh_feedback().unwrap().frame_id;
    let id2 = u.refresh_feedback().unwrap().frame_id;
    assert_ne!(id1, id2, "frame_id is a counter");
    assert!(!u.keep_alive_if_due(Instant::now()).unwrap());
    u.keep_alive().unwrap();
    // TCP feedback works too.
    assert_eq!(c.refresh_feedback().unwrap().joint_positions.len(), 7);
    u.close().unwrap();
}

#[test]
fn udp_serves_only_session_and_base_cyclic() {
    let sim = sim();
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    sock.set_read_timeout(Some(LONG)).unwrap();
    let info = wire::CreateSessionInfo {
        username: "admin".into(),
        session_inactivity_timeout: 60000,
        password: "admin".into(),
        connection_inactivity_timeout: 0,
    };
    let req = Frame::request(0, 1, rpc::CREATE_SESSION, info.encode_to_vec());
    sock.send_to(&frame::encode_udp(&req).unwrap(), sim.udp_addr())
        .unwrap();
    let mut buf = vec![0u8; 65536];
    let (n, _) = sock.recv_from(&mut buf).unwrap();
    let resp = frame::decode_udp(&buf[..n]).unwrap().fields();
    assert_eq!(
        (resp.frame_type, resp.error_code, resp.message_id),
        (3, 0, 1)
    );
    let sid = resp.session_id;
    // Garbage datagram: dropped, nothing breaks.
    sock.send_to(&[0xff; 40], sim.udp_addr()).unwrap();
    let req = Frame::request(sid, 2, rpc::GET_ARM_STATE, Vec::new());
    sock.send_to(&frame::encode_udp(&req).unwrap(), sim.udp_addr())
        .unwrap();
    let (n, _) = sock.recv_from(&mut buf).unwrap();
    let f = frame::decode_udp(&buf[..n]).unwrap().fields();
    assert_eq!((f.message_id, f.session_id), (2, sid));
    assert_eq!(
        (u32::from(f.error_code), u32::from(f.error_sub_code)),
        (1, sub_code::UNSUPPORTED_SERVICE)
    );
}

/// Writes `bytes` to a fresh raw connection and reports whether the sim closed it.
fn closed_after(sim: &awm_kortex::Simulator, bytes: &[u8]) -> bool {
    let mut s = TcpStream::connect(sim.tcp_addr()).unwrap();
    s.set_read_timeout(Some(LONG)).unwrap();
    s.write_all(bytes).unwrap();
    let mut buf = [0u8; 64];
    matches!(s.read(&mut buf), Ok(0) | Err(_))
}

#[test]
fn garbage_closes_that_connection_only() {
    let sim = sim();
    let mut good = client(&sim);
    good.send_twist(ReferenceFrame::Base, &wz(0.1)).unwrap();
    assert!(closed_after(&sim, b"GET / HTTP/1.1\r\nHost: arm\r\n\r\n"));
    let mut huge = frame::MAGIC.to_vec();
    huge.extend(u32::MAX.to_be_bytes());
    assert!(closed_after(&sim, &huge), "hostile length");
    let mut zero = frame::MAGIC.to_vec();
    zero.extend(0u32.to_be_bytes());
    assert!(closed_after(&sim, &zero), "zero length");
    // Random bytes, many connections.
    let mut x: u32 = 0x1234_5678;
    for _ in 0..50 {
        let junk: Vec<u8> = (0..200)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                x as u8
            })
            .collect();
        let mut s = TcpStream::connect(sim.tcp_addr()).unwrap();
        let _ = s.write_all(&junk);
    }
    // A well-framed but undecodable frame is dropped; the connection stays in sync.
    let mut s = TcpStream::connect(sim.tcp_addr()).unwrap();
    s.set_read_timeout(Some(LONG)).unwrap();
    let mut bad = frame::MAGIC.to_vec();
    bad.extend(3u32.to_be_bytes());
    bad.extend([0x0a, 0xff, 0xff]); // header length runs past the frame
    let info = wire::CreateSessionInfo {
        username: "admin".into(),
        session_inactivity_timeout: 0,
        password: "admin".into(),
        connection_inactivity_timeout: 0,
    };
    bad.extend(
        frame::encode_tcp(&Frame::request(
            0,
            0,
            rpc::CREATE_SESSION,
            info.encode_to_vec(),
        ))
        .unwrap(),
    );
    s.write_all(&bad).unwrap();
    let mut dec = frame::FrameDecoder::default();
    let mut buf = [0u8; 256];
    let resp = loop {
        let n = s.read(&mut buf).unwrap();
        assert_ne!(n, 0, "connection kept");
        dec.push(&buf[..n]);
        if let Some(f) = dec.next_frame().unwrap() {
            break f.fields();
        }
    };
    // Message id 0 is an ordinary id.
    assert_eq!(
        (resp.frame_type, resp.message_id, resp.error_code),
        (3, 0, 0)
    );
    // A request without a session, and a non-request frame.
    let req = Frame::request(0, 9, rpc::GET_ARM_STATE, Vec::new());
    let mut ping = Frame::request(0, 10, rpc::GET_ARM_STATE, Vec::new());
    let mut h = ping.fields();
    h.frame_type = frame_type::RESPONSE;
    ping.header = Some(h.pack());
    s.write_all(
        &[
            frame::encode_tcp(&ping).unwrap(),
            frame::encode_tcp(&req).unwrap(),
        ]
        .concat(),
    )
    .unwrap();
    let resp = loop {
        if let Some(f) = dec.next_frame().unwrap() {
            break f.fields();
        }
        let n = s.read(&mut buf).unwrap();
        assert_ne!(n, 0);
        dec.push(&buf[..n]);
    };
    assert_eq!(resp.message_id, 9, "the RESPONSE-type frame was ignored");
    assert_eq!(u32::from(resp.error_sub_code), sub_code::INVALID_SESSION);
    // The good client was never disturbed.
    assert!(sim.snapshot().is_moving());
    good.stop().unwrap();
    assert_eq!(
        good.get_arm_state().unwrap(),
        wire::ArmState::ServoingReady as i32
    );
}

#[test]
fn several_clients_at_once() {
    let sim = sim();
    let cfg = config(&sim);
    let handles: Vec<_> = (0..4)
        .map(|i| {
            let cfg = cfg.clone();
            std::thread::spawn(move || {
                let mut c = Client::connect(cfg).unwrap();
                for k in 0..100 {
                    let t = Twist {
                        linear: [0.001 * f64::from(i), 0.0, 0.0],
                        angular: [0.0, 0.0, 0.001 * f64::from(k)],
                    };
                    c.send_twist(ReferenceFrame::Base, &t).unwrap();
                    c.get_measured_cartesian_pose().unwrap();
                }
                let id = c.session_id();
                c.stop().unwrap();
                (id, c)
            })
        })
        .collect();
    let mut clients: Vec<_> = handles.into_iter().map(|h| h.join().unwrap()).collect();
    let mut ids: Vec<_> = clients.iter().map(|c| c.0).collect();
    ids.sort_unstable();
    ids.dedup();
    assert_eq!(ids.len(), 4, "distinct session ids");
    assert_eq!(sim.snapshot().sessions, 4);
    let conns = clients[0].1.get_connections().unwrap();
    assert_eq!(conns.connection.len(), 4);
    // Pipelined requests answered out of wait order.
    let c = &mut clients[1].1;
    let a = c.submit(rpc::GET_ARM_STATE, &wire::Empty {}).unwrap();
    let b = c.submit(rpc::GET_SERVOING_MODE, &wire::Empty {}).unwrap();
    let rb = c.wait(b, LONG).unwrap();
    let ra = c.wait(a, LONG).unwrap();
    assert_eq!(
        wire::ServoingModeInformation::decode(rb.as_slice())
            .unwrap()
            .servoing_mode,
        2
    );
    assert_eq!(
        wire::ArmStateInformation::decode(ra.as_slice())
            .unwrap()
            .active_state,
        7
    );
}

#[test]
fn session_belongs_to_its_connection() {
    let sim = sim();
    let a = client(&sim);
    let mut s = TcpStream::connect(sim.tcp_addr()).unwrap();
    s.set_read_timeout(Some(LONG)).unwrap();
    // Borrow a's session id on another connection.
    let req = Frame::request(a.session_id(), 1, rpc::GET_ARM_STATE, Vec::new());
    s.write_all(&frame::encode_tcp(&req).unwrap()).unwrap();
    let mut dec = frame::FrameDecoder::default();
    let mut buf = [0u8; 256];
    let f = loop {
        let n = s.read(&mut buf).unwrap();
        assert_ne!(n, 0);
        dec.push(&buf[..n]);
        if let Some(f) = dec.next_frame().unwrap() {
            break f;
        }
    };
    let h = f.fields();
    assert_eq!(u32::from(h.error_sub_code), sub_code::INVALID_SESSION);
    assert_eq!(
        h.session_id,
        a.session_id(),
        "echoes the request's session id"
    );
    assert_eq!(
        f.header.unwrap().service_info,
        0x1000_0000 | rpc::GET_ARM_STATE
    );
    let e = wire::ErrorInfo::decode(f.payload.as_slice()).unwrap();
    assert_eq!(
        (e.error_code, e.error_sub_code),
        (1, sub_code::INVALID_SESSION)
    );
}

#[test]
fn binary_prints_ephemeral_ports() {
    use std::io::BufRead;
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_awm-kortex-sim"))
        .args(["--tcp-port", "0", "--udp-port", "0"])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let parse = |key: &str| -> std::net::SocketAddr {
        line.split_whitespace()
            .find_map(|w| w.strip_prefix(key))
            .unwrap_or_else(|| panic!("no {key} in {line:?}"))
            .parse()
            .unwrap()
    };
    let (tcp, udp) = (parse("tcp="), parse("udp="));
    let mut cfg = awm_kortex::ClientConfig::for_ports(common::LOOPBACK, tcp.port(), udp.port());
    cfg.call_timeout = LONG;
    let mut c = Client::connect(cfg.clone()).unwrap();
    assert_eq!(
        c.get_arm_state().unwrap(),
        wire::ArmState::ServoingReady as i32
    );
    let mut u = CyclicClient::connect(cfg).unwrap();
    u.refresh_feedback().unwrap();
    child.kill().unwrap();
    child.wait().unwrap();
}
