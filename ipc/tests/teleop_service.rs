//! `awm/teleop` over real iceoryx2: a `TeleopState` arrives bit for bit, a subscriber that falls
//! behind loses samples (safe overflow, the publisher never blocks) but still sees every label
//! event through the running counts, and an invalid sample is refused by `receive`.

use awm_core::Timestamp;
use awm_ipc::services::{self, Message};
use awm_ipc::*;

fn settings(tag: &str) -> (tempfile::TempDir, IpcSettings) {
    let dir = tempfile::Builder::new()
        .prefix("awm-ipc-teleop-")
        .tempdir()
        .unwrap();
    let s = IpcSettings::new(
        dir.path().join("iceoryx2"),
        format!("t{}_{tag}", std::process::id()),
    );
    (dir, s)
}

fn state(seq: u64, counts: [u64; TELEOP_EVENTS], events: u32) -> TeleopState {
    let mut t = TeleopState::new(
        Timestamp(1_000 + seq),
        seq,
        TeleopDevice::Gamepad,
        [seq as f64 * 1e-3, -0.0, 1.0 / 3.0],
        [0.0, 0.0, -(seq as f64)],
    );
    t.flags = TeleopFlags::DEADMAN;
    t.events = events;
    t.event_counts = counts;
    t
}

#[test]
fn teleop_state_round_trips_and_counts_survive_overflow() {
    let (_dir, s) = settings("teleop");
    let node = AwmNode::open(&s, "teleop-test").unwrap();
    let svc = services::teleop(&node).unwrap();
    let publisher = services::publisher(&svc).unwrap();
    let sub = services::subscriber(&svc).unwrap();

    let first = state(0, [0; TELEOP_EVENTS], 0);
    services::send(&publisher, first).unwrap();
    let got = services::receive(&sub).unwrap().expect("a sample");
    assert_eq!(got, first);
    assert_eq!(got.device(), Some(TeleopDevice::Gamepad));
    assert!(services::receive(&sub).unwrap().is_none());

    // Far more polls than the subscriber's buffer, one `success` press early on (its sample is
    // overwritten before the subscriber reads) and one `stop` press near the end.
    let n = TeleopState::SPEC.subscriber_buffer as u64 * 3;
    let mut counts = [0; TELEOP_EVENTS];
    for seq in 1..=n {
        let mut events = 0;
        if seq == 2 {
            counts[teleop_event::SUCCESS] += 1;
            events |= 1 << teleop_event::SUCCESS;
        }
        if seq == n - 1 {
            counts[teleop_event::STOP] += 1;
            events |= 1 << teleop_event::STOP;
        }
        services::send(&publisher, state(seq, counts, events)).unwrap();
    }
    let mut seen = Vec::new();
    while let Some(m) = services::receive(&sub).unwrap() {
        seen.push(m);
    }
    assert_eq!(
        seen.len(),
        TeleopState::SPEC.subscriber_buffer,
        "the buffer holds the newest samples"
    );
    assert_eq!(seen.last().unwrap().header.sequence, n);
    assert!(
        seen.iter().all(|m| !m.has_event(teleop_event::SUCCESS)),
        "the sample with the success bit was overwritten"
    );
    // ... yet the counts against the last sample received before tell both presses.
    let last = seen.last().unwrap();
    let mut delta = [0; TELEOP_EVENTS];
    for (i, d) in delta.iter_mut().enumerate() {
        *d = last.event_counts[i] - got.event_counts[i];
    }
    let mut want = [0; TELEOP_EVENTS];
    want[teleop_event::SUCCESS] = 1;
    want[teleop_event::STOP] = 1;
    assert_eq!(delta, want);
    // The sequence gap shows the loss.
    assert!(seen[0].header.sequence > got.header.sequence + 1);

    // An invalid sample is consumed and refused, naming the message and field.
    let mut bad = state(n + 1, counts, 0);
    bad.angular[1] = f64::NAN;
    services::send(&publisher, bad).unwrap();
    let err = services::receive(&sub).unwrap_err();
    assert!(
        matches!(
            err,
            IpcError::NonFinite {
                message: "TeleopState",
                field: "angular",
                index: 1
            }
        ),
        "{err}"
    );
}
