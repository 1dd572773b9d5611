//! Property tests: the frame decoder never panics and never holds more than the cap plus one
//! push, whatever bytes arrive; valid frames round-trip through any chunking.

mod common;

use std::io::Write;
use std::net::TcpStream;

use awm_kortex::codes::rpc;
use awm_kortex::frame::{self, Frame, FrameDecoder, FrameError, HeaderFields, MAGIC};
use awm_kortex::messages as wire;
use common::hex;
use proptest::prelude::*;
use prost::Message;

const V1: &str = "07 78 45 74 52 6f 4b 07 00 00 00 26 0a 14 0d 00 00 00 11 15 2a 00 01 00
1d 79 00 02 10 25 0e 00 00 00 12 0e 08 02 12 0a 15 8f c2 f5 3c 35 00 00 a0 40";

const CAP: usize = 4096;

/// Feeds `bytes` in chunks of `chunk` and drains frames after each push, checking the memory
/// bound. Returns how many frames decoded.
fn feed(bytes: &[u8], chunk: usize) -> usize {
    let mut d = FrameDecoder::new(CAP);
    let mut frames = 0;
    for c in bytes.chunks(chunk.max(1)) {
        d.push(c);
        assert!(d.buffered() <= CAP + frame::TCP_PREFIX_LEN + c.len());
        loop {
            match d.next_frame() {
                Ok(Some(f)) => {
                    frames += 1;
                    let _ = f.fields();
                }
                Ok(None) => break,
                Err(e) if e.is_fatal() => {
                    // Poisoned: stays an error, holds nothing.
                    assert!(d.next_frame().is_err());
                    assert_eq!(d.buffered(), 0);
                    return frames;
                }
                Err(_) => {}
            }
        }
    }
    frames
}

fn arb_fields() -> impl Strategy<Value = HeaderFields> {
    (
        0u8..16,
        0u8..16,
        any::<u8>(),
        0u8..16,
        0u16..4096,
        any::<u16>(),
        any::<u16>(),
        0u32..(1 << 28),
    )
        .prop_map(|(v, t, d, e, s, sid, mid, uid)| HeaderFields {
            version: v,
            frame_type: t,
            device_id: d,
            error_code: e,
            error_sub_code: s,
            session_id: sid,
            message_id: mid,
            service_version: 1,
            uid,
            payload_len: 0,
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, .. ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..2048), chunk in 1usize..300) {
        feed(&bytes, chunk);
        let _ = frame::decode_udp(&bytes);
    }

    #[test]
    fn magic_then_random_bytes_never_panic(len in any::<u32>(), rest in proptest::collection::vec(any::<u8>(), 0..1024), chunk in 1usize..64) {
        let mut b = MAGIC.to_vec();
        b.extend(len.to_be_bytes());
        b.extend(rest);
        feed(&b, chunk);
    }

    #[test]
    fn mutated_valid_frames_never_panic(
        edits in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>(), 0u8..3), 1..8),
        copies in 1usize..4,
        chunk in 1usize..80,
    ) {
        let mut b: Vec<u8> = (0..copies).flat_map(|_| hex(V1)).collect();
        for (i, v, op) in edits {
            if b.is_empty() { break; }
            let at = i.index(b.len());
            match op {
                0 => b[at] = v,
                1 => { b.remove(at); }
                _ => b.insert(at, v),
            }
        }
        feed(&b, chunk);
        let _ = frame::decode_udp(&b[12.min(b.len())..]);
    }

    #[test]
    fn valid_frames_round_trip_through_any_chunking(
        fields in proptest::collection::vec(arb_fields(), 1..6),
        payload in proptest::collection::vec(any::<u8>(), 0..300),
        chunk in 1usize..50,
    ) {
        let frames: Vec<Frame> = fields.iter().map(|f| Frame::new(*f, payload.clone())).collect();
        let bytes: Vec<u8> = frames.iter().flat_map(|f| frame::encode_tcp(f).unwrap()).collect();
        let mut d = FrameDecoder::new(CAP);
        let mut got = Vec::new();
        for c in bytes.chunks(chunk) {
            d.push(c);
            while let Some(f) = d.next_frame().unwrap() { got.push(f); }
        }
        prop_assert_eq!(&got, &frames);
        for (g, f) in got.iter().zip(&fields) {
            let mut want = *f;
            want.payload_len = payload.len() as u32;
            prop_assert_eq!(g.fields(), want);
        }
    }
}

#[test]
fn hostile_length_is_refused_before_allocating() {
    let mut d = FrameDecoder::default();
    let mut b = MAGIC.to_vec();
    b.extend(u32::MAX.to_be_bytes());
    d.push(&b);
    assert!(matches!(d.next_frame(), Err(FrameError::TooLarge { .. })));
    // Largest allowed length with only a few bytes: waits, holding only what arrived.
    let mut d = FrameDecoder::new(1 << 20);
    let mut b = MAGIC.to_vec();
    b.extend((1u32 << 20).to_be_bytes());
    b.extend([0u8; 10]);
    d.push(&b);
    assert_eq!(d.next_frame(), Ok(None));
    assert_eq!(d.buffered(), 22);
    // Bad magic is reported from the first wrong byte, without waiting for 12 bytes.
    let mut d = FrameDecoder::default();
    d.push(b"\x07x");
    assert_eq!(d.next_frame(), Ok(None));
    d.push(b"Q");
    assert!(matches!(d.next_frame(), Err(FrameError::BadMagic { .. })));
}

/// Mutated frames thrown at a running simulator over many connections: it keeps serving.
#[test]
fn simulator_survives_mutated_frames() {
    let sim = common::sim();
    let mut good = common::client(&sim);
    let base = {
        let info = wire::CreateSessionInfo {
            username: "admin".into(),
            session_inactivity_timeout: 1000,
            password: "admin".into(),
            connection_inactivity_timeout: 0,
        };
        let mut b = frame::encode_tcp(&Frame::request(
            0,
            1,
            rpc::CREATE_SESSION,
            info.encode_to_vec(),
        ))
        .unwrap();
        b.extend(hex(V1));
        b
    };
    let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
    let mut rnd = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    };
    for _ in 0..100 {
        let mut b = base.clone();
        for _ in 0..(rnd() % 4 + 1) {
            let at = (rnd() as usize) % b.len();
            b[at] = rnd() as u8;
        }
        let mut s = TcpStream::connect(sim.tcp_addr()).unwrap();
        let _ = s.write_all(&b);
    }
    assert_eq!(
        good.get_arm_state().unwrap(),
        wire::ArmState::ServoingReady as i32
    );
}
