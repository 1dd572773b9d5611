//! Every byte-exact test vector of PROTOCOL.md section 11, encoded and decoded, plus a scripted
//! fake arm that checks the bytes the real client writes and feeds it the vector responses.

mod common;

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::time::Duration;

use awm_core::Twist;
use awm_kortex::codes::{frame_type, rpc};
use awm_kortex::frame::{self, Frame, FrameDecoder, HeaderFields};
use awm_kortex::messages as wire;
use awm_kortex::units::{deg_to_rad, twist_from_wire, twist_to_wire};
use awm_kortex::{AdmittanceMode, Client, ClientConfig, KortexError, Notification, ReferenceFrame};
use common::{LOOPBACK, hex};
use prost::Message;

const V1: &str = "07 78 45 74 52 6f 4b 07 00 00 00 26 0a 14 0d 00 00 00 11 15 2a 00 01 00
1d 79 00 02 10 25 0e 00 00 00 12 0e 08 02 12 0a 15 8f c2 f5 3c 35 00 00
a0 40";
const V2: &str = "07 78 45 74 52 6f 4b 07 00 00 00 2d 0a 14 0d 00 00 00 11 15 01 00 00 00
1d 01 00 01 10 25 15 00 00 00 12 15 0a 05 61 64 6d 69 6e 10 e0 d4 03 1a
05 61 64 6d 69 6e 20 d0 0f";
const V3: &str = "07 78 45 74 52 6f 4b 07 00 00 00 11 0a 0f 0d 00 00 00 13 15 01 00 07 00
1d 01 00 01 10";
const V4_REQ: &str = "07 78 45 74 52 6f 4b 07 00 00 00 11 0a 0f 0d 00 00 00 11 15 05 00 07 00
1d 3f 00 02 10";
const V4_RESP: &str = "07 78 45 74 52 6f 4b 07 00 00 00 29 0a 14 0d 05 10 00 13 15 05 00 07 00
1d 3f 00 02 10 25 11 00 00 00 12 11 08 01 10 05 1a 0b 75 6e 73 75 70 70
6f 72 74 65 64";
const N1: &str = "07 78 45 74 52 6f 4b 07 00 00 00 26 0a 14 0d 00 00 00 15 15 03 00 07 00
1d b0 00 02 10 25 0e 00 00 00 12 0e 08 04 12 0a 08 80 e2 cf aa 06 10 90
a1 0f";
const SUB_REQ: &str =
    "07 78 45 74 52 6f 4b 07 00 00 00 11 0a 0f 0d 00 00 00 11 15 0a 00 07 00 1d b0 00 02 10";
const SUB_RESP: &str = "07 78 45 74 52 6f 4b 07 00 00 00 1a 0a 14 0d 00 00 00 13 15 0a 00 07 00 1d b0 00 02 10 25 02 00 00 00 12 02 08 03";

fn decode_one(bytes: &[u8]) -> Frame {
    let mut d = FrameDecoder::default();
    d.push(bytes);
    let f = d.next_frame().unwrap().expect("one complete frame");
    assert_eq!(d.buffered(), 0);
    f
}

fn response(session: u16, id: u16, uid: u32, payload: Vec<u8>) -> Frame {
    Frame::new(
        HeaderFields::new(frame_type::RESPONSE, session, id, uid),
        payload,
    )
}

#[test]
fn v1_send_twist_encode_decode() {
    // Encode from SI: 0.03 m/s and 5 deg/s given as rad/s.
    let twist = Twist {
        linear: [0.0, 0.03, 0.0],
        angular: [0.0, 0.0, deg_to_rad(5.0)],
    };
    let cmd = wire::TwistCommand {
        reference_frame: ReferenceFrame::Tool.to_wire() as i32,
        twist: Some(twist_to_wire(&twist)),
        duration: 0,
    };
    let f = Frame::request(1, 42, rpc::SEND_TWIST_COMMAND, cmd.encode_to_vec());
    assert_eq!(frame::encode_tcp(&f).unwrap(), hex(V1));
    // UDP form: everything after the 12-byte prefix.
    assert_eq!(frame::encode_udp(&f).unwrap(), hex(V1)[12..]);

    let d = decode_one(&hex(V1));
    let h = d.fields();
    assert_eq!(
        (h.version, h.frame_type, h.device_id, h.error_code),
        (1, 1, 0, 0)
    );
    assert_eq!((h.session_id, h.message_id), (1, 42));
    assert_eq!((h.service_id(), h.rpc_id(), h.uid), (2, 121, 0x20079));
    assert_eq!(d.header.unwrap().service_info, 0x1002_0079);
    assert_eq!(h.payload_len, 14);
    let c = wire::TwistCommand::decode(d.payload.as_slice()).unwrap();
    assert_eq!(
        ReferenceFrame::from_wire(c.reference_frame),
        Some(ReferenceFrame::Tool)
    );
    let t = c.twist.unwrap();
    assert_eq!(t.linear_y.to_bits(), 0x3cf5_c28f);
    assert_eq!(t.angular_z, 5.0);
    let si = twist_from_wire(&t);
    assert!((si.angular[2] - deg_to_rad(5.0)).abs() < 1e-9);
    assert_eq!(frame::decode_udp(&hex(V1)[12..]).unwrap(), d);
}

#[test]
fn v2_create_session_encode_decode() {
    let info = wire::CreateSessionInfo {
        username: "admin".into(),
        session_inactivity_timeout: 60000,
        password: "admin".into(),
        connection_inactivity_timeout: 2000,
    };
    let f = Frame::request(0, 1, rpc::CREATE_SESSION, info.encode_to_vec());
    assert_eq!(frame::encode_tcp(&f).unwrap(), hex(V2));
    let d = decode_one(&hex(V2));
    assert_eq!(d.header.unwrap().frame_info, 0x1100_0000);
    assert_eq!(d.header.unwrap().message_info, 0x0000_0001);
    assert_eq!(d.header.unwrap().service_info, 0x1001_0001);
    assert_eq!(d.fields().payload_len, 21);
    assert_eq!(
        wire::CreateSessionInfo::decode(d.payload.as_slice()).unwrap(),
        info
    );
}

#[test]
fn v3_create_session_response_encode_decode() {
    let f = response(7, 1, rpc::CREATE_SESSION, Vec::new());
    assert_eq!(frame::encode_tcp(&f).unwrap(), hex(V3));
    let d = decode_one(&hex(V3));
    let h = d.fields();
    assert_eq!(h.frame_type, frame_type::RESPONSE);
    assert_eq!((h.session_id, h.message_id, h.uid), (7, 1, 0x10001));
    assert_eq!(d.header.unwrap().payload_info, 0);
    assert!(d.payload.is_empty());
}

#[test]
fn v4_unsupported_method_encode_decode() {
    let req = Frame::request(7, 5, rpc::GET_AVAILABLE_WIFI, Vec::new());
    assert_eq!(frame::encode_tcp(&req).unwrap(), hex(V4_REQ));
    assert_eq!(decode_one(&hex(V4_REQ)), req);

    let mut h = HeaderFields::new(frame_type::RESPONSE, 7, 5, rpc::GET_AVAILABLE_WIFI);
    h.error_code = 1;
    h.error_sub_code = 5;
    let e = wire::ErrorInfo {
        error_code: 1,
        error_sub_code: 5,
        error_sub_string: "unsupported".into(),
    };
    let resp = Frame::new(h, e.encode_to_vec());
    assert_eq!(frame::encode_tcp(&resp).unwrap(), hex(V4_RESP));
    let d = decode_one(&hex(V4_RESP));
    assert_eq!(d.header.unwrap().frame_info, 0x1300_1005);
    let f = d.fields();
    assert_eq!((f.error_code, f.error_sub_code), (1, 5));
    assert_eq!(wire::ErrorInfo::decode(d.payload.as_slice()).unwrap(), e);
}

#[test]
fn n1_arm_state_notification_encode_decode() {
    let sub = Frame::request(7, 10, rpc::ARM_STATE_TOPIC, Vec::new());
    assert_eq!(frame::encode_tcp(&sub).unwrap(), hex(SUB_REQ));
    let sub_resp = response(
        7,
        10,
        rpc::ARM_STATE_TOPIC,
        wire::NotificationHandle { identifier: 3 }.encode_to_vec(),
    );
    assert_eq!(frame::encode_tcp(&sub_resp).unwrap(), hex(SUB_RESP));

    let n = wire::ArmStateNotification {
        active_state: wire::ArmState::InFault as i32,
        timestamp: Some(wire::Timestamp {
            sec: 1_700_000_000,
            usec: 250_000,
        }),
        connection: None,
    };
    let f = Frame::new(
        HeaderFields::new(frame_type::NOTIFICATION, 7, 3, rpc::ARM_STATE_TOPIC),
        n.encode_to_vec(),
    );
    assert_eq!(frame::encode_tcp(&f).unwrap(), hex(N1));
    let d = decode_one(&hex(N1));
    assert_eq!(d.header.unwrap().frame_info, 0x1500_0000);
    assert_eq!(d.header.unwrap().message_info, 0x0007_0003);
    assert_eq!(
        wire::ArmStateNotification::decode(d.payload.as_slice()).unwrap(),
        n
    );
    // All vectors back to back in one stream decode in order.
    let mut dec = FrameDecoder::default();
    let all: Vec<u8> = [V1, V2, V3, V4_REQ, V4_RESP, N1, SUB_REQ, SUB_RESP]
        .iter()
        .flat_map(|v| hex(v))
        .collect();
    for chunk in all.chunks(7) {
        dec.push(chunk);
    }
    let mut n = 0;
    while dec.next_frame().unwrap().is_some() {
        n += 1;
    }
    assert_eq!(n, 8);
}

/// Reads exactly one TCP message from a raw socket.
fn read_message(s: &mut TcpStream) -> Vec<u8> {
    let mut prefix = [0u8; 12];
    s.read_exact(&mut prefix).unwrap();
    assert_eq!(prefix[..8], frame::MAGIC);
    let len = u32::from_be_bytes(prefix[8..12].try_into().unwrap()) as usize;
    let mut body = vec![0u8; len];
    s.read_exact(&mut body).unwrap();
    [prefix.to_vec(), body].concat()
}

/// The real client against a scripted arm: it must write V2 byte for byte, adopt session 7 from
/// V3, number its requests 2, 3, ..., map V4 to a typed error, and deliver N1.
#[test]
fn client_speaks_the_vectors() {
    let listener = TcpListener::bind(SocketAddr::new(LOOPBACK, 0)).unwrap();
    let port = listener.local_addr().unwrap().port();
    let arm = std::thread::spawn(move || {
        let (mut s, _) = listener.accept().unwrap();
        assert_eq!(read_message(&mut s), hex(V2), "CreateSession bytes");
        s.write_all(&hex(V3)).unwrap();
        for id in 2..=4u16 {
            let m = read_message(&mut s);
            let f = decode_one(&m);
            assert_eq!(f.header.unwrap().message_info, 0x0007_0000 | u32::from(id));
            assert_eq!(f.fields().uid, rpc::KEEP_ALIVE);
            s.write_all(&frame::encode_tcp(&response(7, id, rpc::KEEP_ALIVE, vec![])).unwrap())
                .unwrap();
        }
        assert_eq!(read_message(&mut s), hex(V4_REQ), "GetAvailableWifi bytes");
        s.write_all(&hex(V4_RESP)).unwrap();
        for id in 6..=9u16 {
            let f = decode_one(&read_message(&mut s));
            assert_eq!(f.fields().message_id, id);
            s.write_all(&frame::encode_tcp(&response(7, id, rpc::KEEP_ALIVE, vec![])).unwrap())
                .unwrap();
        }
        assert_eq!(read_message(&mut s), hex(SUB_REQ), "subscribe bytes");
        // Notification may arrive right behind the response, in the same segment.
        let mut both = hex(SUB_RESP);
        both.extend(hex(N1));
        s.write_all(&both).unwrap();
        // Keep the socket open until the client is done.
        let mut rest = Vec::new();
        let _ = s.read_to_end(&mut rest);
    });

    let mut c = ClientConfig::for_ports(LOOPBACK, port, port);
    c.session_inactivity_timeout = Duration::from_millis(60000);
    c.connection_inactivity_timeout = Duration::from_millis(2000);
    c.call_timeout = Duration::from_secs(5);
    let mut client = Client::connect(c).unwrap();
    assert_eq!(client.session_id(), 7);
    for _ in 2..=4 {
        client.keep_alive().unwrap();
    }
    let err = client
        .call_raw(rpc::GET_AVAILABLE_WIFI, &wire::Empty {})
        .unwrap_err();
    match &err {
        KortexError::Server {
            code,
            sub_code,
            text,
            ..
        } => assert_eq!((*code, *sub_code, text.as_str()), (1, 5, "unsupported")),
        other => panic!("expected a server error, got {other:?}"),
    }
    assert!(err.to_string().contains("UNSUPPORTED_METHOD"), "{err}");
    for _ in 6..=9 {
        client.keep_alive().unwrap();
    }
    assert_eq!(client.subscribe_arm_state().unwrap(), 3);
    let n = client.poll_notifications(Duration::from_secs(5)).unwrap();
    assert_eq!(
        n,
        vec![Notification::ArmState {
            handle: 3,
            state: 4,
            timestamp: Some((1_700_000_000, 250_000)),
        }]
    );
    drop(client);
    arm.join().unwrap();
}

/// PROTOCOL.md section 12: `Base.SetAdmittance` (rpc 139, uid 0x2008b) with `Base.Admittance`,
/// payload `08 01` for CARTESIAN; session 7, message id 2. Written by hand from sections 2 and
/// 12 (header: frame_info 0x11000000, message_info 0x00070002, service_info 0x1002008b,
/// payload_info 2).
const SET_ADMITTANCE_CARTESIAN: &str = "07 78 45 74 52 6f 4b 07 00 00 00 1a 0a 14 0d 00 00 00 11
15 02 00 07 00 1d 8b 00 02 10 25 02 00 00 00 12 02 08 01";
/// The same with UNSPECIFIED (0, the proto3 default: empty payload, no payload field), message
/// id 3.
const SET_ADMITTANCE_UNSPECIFIED: &str = "07 78 45 74 52 6f 4b 07 00 00 00 11 0a 0f 0d 00 00 00 11
15 03 00 07 00 1d 8b 00 02 10";

#[test]
fn set_admittance_encode_decode() {
    assert_eq!(rpc::SET_ADMITTANCE, 0x2008b);
    assert_eq!(rpc::name(rpc::SET_ADMITTANCE), "Base.SetAdmittance");
    let msg = wire::Admittance {
        admittance_mode: AdmittanceMode::Cartesian.to_wire(),
    };
    assert_eq!(msg.encode_to_vec(), [0x08, 0x01]);
    let f = Frame::request(7, 2, rpc::SET_ADMITTANCE, msg.encode_to_vec());
    assert_eq!(
        frame::encode_tcp(&f).unwrap(),
        hex(SET_ADMITTANCE_CARTESIAN)
    );
    let d = decode_one(&hex(SET_ADMITTANCE_CARTESIAN));
    let h = d.fields();
    assert_eq!((h.service_id(), h.rpc_id(), h.uid), (2, 139, 0x2008b));
    assert_eq!(wire::Admittance::decode(d.payload.as_slice()).unwrap(), msg);
    for (m, v) in [
        (AdmittanceMode::Unspecified, 0),
        (AdmittanceMode::Cartesian, 1),
        (AdmittanceMode::Joint, 2),
        (AdmittanceMode::NullSpace, 3),
    ] {
        assert_eq!(m.to_wire(), v);
        assert_eq!(AdmittanceMode::from_wire(v), Some(m));
    }
    assert_eq!(AdmittanceMode::from_wire(4), None);
}

/// The real client writes SetAdmittance byte for byte as section 12 gives it (and the empty
/// UNSPECIFIED form), and maps the Common.Empty response to `Ok`.
#[test]
fn client_writes_set_admittance_byte_for_byte() {
    let listener = TcpListener::bind(SocketAddr::new(LOOPBACK, 0)).unwrap();
    let port = listener.local_addr().unwrap().port();
    let arm = std::thread::spawn(move || {
        let (mut s, _) = listener.accept().unwrap();
        assert_eq!(read_message(&mut s), hex(V2), "CreateSession bytes");
        s.write_all(&hex(V3)).unwrap();
        for (want, id) in [
            (SET_ADMITTANCE_CARTESIAN, 2u16),
            (SET_ADMITTANCE_UNSPECIFIED, 3),
        ] {
            assert_eq!(read_message(&mut s), hex(want), "SetAdmittance bytes");
            let empty = response(7, id, rpc::SET_ADMITTANCE, Vec::new());
            s.write_all(&frame::encode_tcp(&empty).unwrap()).unwrap();
        }
        let mut rest = Vec::new();
        let _ = s.read_to_end(&mut rest);
    });
    let mut c = ClientConfig::for_ports(LOOPBACK, port, port);
    c.session_inactivity_timeout = Duration::from_millis(60000);
    c.connection_inactivity_timeout = Duration::from_millis(2000);
    c.call_timeout = Duration::from_secs(5);
    let mut client = Client::connect(c).unwrap();
    client.set_admittance(AdmittanceMode::Cartesian).unwrap();
    client.set_admittance(AdmittanceMode::Unspecified).unwrap();
    drop(client);
    arm.join().unwrap();
}
