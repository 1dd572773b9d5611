//! The spacenavd client against a stand-in daemon: a thread that binds a Unix socket in a
//! temporary directory and writes protocol-0 events (8 native-endian int32) step by step.

use std::io::Write;
use std::os::unix::net::{UnixListener, UnixStream};
use std::sync::mpsc;
use std::thread;
use std::time::{Duration, Instant};

use awm_core::Timestamp;
use awm_teleop::spacenav::{EVENT_BYTES, SpaceNav, SpaceNavConfig, SpnavEvent};
use awm_teleop::{AxisMap, Device, DeviceError, Mapping, Teleop, TeleopError, TeleopState};

fn ms(t: u64) -> Timestamp {
    Timestamp(t * 1_000_000)
}

/// Scale 0.1 m/s / 0.5 rad/s, 10 % dead band, norms not limiting; button 0 dead-man, 1 start.
fn mapping() -> Mapping {
    let mut m = awm_teleop::spacenav::default_mapping();
    m.max_linear = 10.0;
    m.max_angular = 10.0;
    m.stale_after_ms = 0;
    m
}

fn db(x: f64) -> f64 {
    // The dead band written out: 0 up to 0.1, then (|x| - 0.1) / 0.9.
    if x.abs() <= 0.1 {
        0.0
    } else {
        x.signum() * (x.abs() - 0.1) / 0.9
    }
}

fn close(a: [f64; 6], b: [f64; 6]) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-9)
}

/// Polls (1 ms apart in virtual time, really every 1 ms) until `f` holds; panics after 5 s.
fn poll_until<D: Device>(
    t: &mut Teleop<D>,
    now: &mut u64,
    what: &str,
    f: impl Fn(&TeleopState) -> bool,
) -> TeleopState {
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        *now += 1;
        let s = t.poll(ms(*now)).unwrap_or_else(|e| panic!("{what}: {e}"));
        if f(&s) {
            return s;
        }
        assert!(
            Instant::now() < deadline,
            "timed out waiting for {what}; last {s:?}"
        );
        thread::sleep(Duration::from_millis(1));
    }
}

fn standin(dir: &tempfile::TempDir) -> (std::path::PathBuf, UnixListener) {
    let path = dir.path().join("spnav.sock");
    let l = UnixListener::bind(&path).unwrap();
    (path, l)
}

#[test]
fn motion_buttons_partial_writes_then_disconnected() {
    let dir = tempfile::tempdir().unwrap();
    let (path, listener) = standin(&dir);
    let (go_tx, go_rx) = mpsc::channel::<()>();
    let daemon = thread::spawn(move || {
        let (mut s, _) = listener.accept().unwrap();
        let send = |s: &mut UnixStream, e: SpnavEvent| s.write_all(&e.encode()).unwrap();
        // 1: dead-man down, then a motion.
        go_rx.recv().unwrap();
        send(&mut s, SpnavEvent::Press(0));
        send(&mut s, SpnavEvent::Motion([175, 0, -350, 0, 0, 70], 16));
        // 2: start pressed and released before the client reads.
        go_rx.recv().unwrap();
        send(&mut s, SpnavEvent::Press(1));
        send(&mut s, SpnavEvent::Release(1));
        // 3: a motion split across two writes.
        go_rx.recv().unwrap();
        let m = SpnavEvent::Motion([0, -700, 0, 35, 0, 0], 8).encode();
        s.write_all(&m[..13]).unwrap();
        go_rx.recv().unwrap();
        s.write_all(&m[13..]).unwrap();
        // 4: dead-man released.
        go_rx.recv().unwrap();
        send(&mut s, SpnavEvent::Release(0));
        // 5: a protocol-1 device event (skipped), a last motion, then the daemon goes away.
        go_rx.recv().unwrap();
        send(&mut s, SpnavEvent::Other(3));
        send(&mut s, SpnavEvent::Motion([350, 0, 0, 0, 0, 0], 8));
        drop(s);
    });

    let cfg = SpaceNavConfig {
        socket: path.clone(),
        full_scale: 350.0,
    };
    let mut t = Teleop::new(SpaceNav::connect(&cfg).unwrap(), mapping()).unwrap();
    let mut now = 0;

    let s = t.poll(ms(now)).unwrap();
    assert_eq!(s.twist.to_array(), [0.0; 6]);
    assert!(!s.deadman);

    go_tx.send(()).unwrap();
    let s = poll_until(&mut t, &mut now, "first motion", |s| {
        s.twist.linear[0] != 0.0
    });
    assert!(s.deadman);
    let want = [0.1 * db(0.5), 0.0, 0.1 * db(-1.0), 0.0, 0.0, 0.5 * db(0.2)];
    assert!(close(s.twist.to_array(), want), "{:?} vs {want:?}", s.twist);
    assert_eq!(t.device().last_period_ms(), 16);

    go_tx.send(()).unwrap();
    let s = poll_until(&mut t, &mut now, "start edge", |s| s.events.start);
    assert!(!s.buttons.contains(1), "start was released again");
    now += 1;
    assert!(
        !t.poll(ms(now)).unwrap().events.start,
        "an edge is reported once"
    );

    go_tx.send(()).unwrap();
    // The first 13 bytes alone change nothing.
    thread::sleep(Duration::from_millis(20));
    now += 1;
    let s = t.poll(ms(now)).unwrap();
    assert!(
        close(s.twist.to_array(), want),
        "half an event must not apply: {:?}",
        s.twist
    );
    go_tx.send(()).unwrap();
    let s = poll_until(&mut t, &mut now, "split motion", |s| {
        s.twist.linear[1] != 0.0
    });
    let want2 = [0.0, 0.1 * db(-1.0), 0.0, 0.5 * db(0.1), 0.0, 0.0];
    assert!(
        close(s.twist.to_array(), want2),
        "{:?} vs {want2:?}",
        s.twist
    );

    go_tx.send(()).unwrap();
    let s = poll_until(&mut t, &mut now, "dead-man release", |s| !s.deadman);
    assert_eq!(s.twist.to_array(), [0.0; 6], "released dead-man gives zero");

    go_tx.send(()).unwrap();
    daemon.join().unwrap();
    // The events before the close are delivered first...
    now += 1;
    let s = t.poll(ms(now)).unwrap();
    assert_eq!(s.twist.to_array(), [0.0; 6]);
    assert_eq!(t.device().inputs().axes[0], 1.0);
    let c = t.device().counts();
    assert_eq!((c.motion, c.buttons, c.skipped), (3, 4, 1));
    // ...then the disconnection, naming the socket.
    now += 1;
    let e = t.poll(ms(now)).unwrap_err();
    assert!(
        matches!(e, TeleopError::Device(DeviceError::Disconnected { .. })),
        "{e:?}"
    );
    assert!(e.to_string().contains("spnav.sock"), "{e}");
    let (z, e2) = t.poll_or_zero(ms(now + 1));
    assert_eq!(z, TeleopState::zero(ms(now + 1)));
    assert!(matches!(e2, Some(TeleopError::Failed { .. })), "{e2:?}");
}

#[test]
fn daemon_closing_mid_event_is_truncated() {
    let dir = tempfile::tempdir().unwrap();
    let (path, listener) = standin(&dir);
    let daemon = thread::spawn(move || {
        let (mut s, _) = listener.accept().unwrap();
        s.write_all(&SpnavEvent::Press(0).encode()[..20]).unwrap();
    });
    let cfg = SpaceNavConfig {
        socket: path,
        full_scale: 350.0,
    };
    let mut dev = SpaceNav::connect(&cfg).unwrap();
    daemon.join().unwrap();
    let e = dev.poll(ms(1)).unwrap_err();
    match &e {
        DeviceError::Truncated { have, need, .. } => assert_eq!((*have, *need), (20, EVENT_BYTES)),
        other => panic!("{other:?}"),
    }
    assert!(e.to_string().contains("20 of 32"), "{e}");
}

#[test]
fn connection_reset_is_disconnected() {
    // Linux resets the peer (ECONNRESET) when a Unix stream socket is closed with unread data:
    // the client writes 4 bytes (as an old client sets its sensitivity) that the daemon never
    // reads.
    let dir = tempfile::tempdir().unwrap();
    let (path, listener) = standin(&dir);
    let client = UnixStream::connect(&path).unwrap();
    let (server, _) = listener.accept().unwrap();
    let mut writer = client.try_clone().unwrap();
    writer.write_all(&1.0f32.to_ne_bytes()).unwrap();
    let mut dev = SpaceNav::from_stream(client, &path, 350.0).unwrap();
    drop(server);
    let e = dev.poll(ms(1)).unwrap_err();
    match &e {
        DeviceError::Disconnected { why, .. } => {
            assert!(why.to_lowercase().contains("reset"), "{why}")
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn no_daemon_names_the_socket() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SpaceNavConfig {
        socket: dir.path().join("absent.sock"),
        full_scale: 350.0,
    };
    let e = SpaceNav::connect(&cfg).unwrap_err();
    assert!(matches!(e, DeviceError::Open { .. }), "{e:?}");
    assert!(e.to_string().contains("absent.sock"), "{e}");
}

#[test]
fn stale_without_reports_zeroes_and_releases() {
    let dir = tempfile::tempdir().unwrap();
    let (path, listener) = standin(&dir);
    let daemon = thread::spawn(move || {
        let (mut s, _) = listener.accept().unwrap();
        s.write_all(&SpnavEvent::Press(0).encode()).unwrap();
        s.write_all(&SpnavEvent::Motion([350, 0, 0, 0, 0, 0], 8).encode())
            .unwrap();
        s // kept open: a daemon that stops sending
    });
    let mut m = mapping();
    m.stale_after_ms = 100;
    m.vx = Some(AxisMap::new(0, 0.1));
    let cfg = SpaceNavConfig {
        socket: path,
        full_scale: 350.0,
    };
    let mut t = Teleop::new(SpaceNav::connect(&cfg).unwrap(), m).unwrap();
    let _s = daemon.join().unwrap();
    let mut now = 1000;
    let s = poll_until(&mut t, &mut now, "motion", |s| s.twist.linear[0] != 0.0);
    assert!((s.twist.linear[0] - 0.1).abs() < 1e-12 && s.deadman && !s.stale);
    let t0 = now;
    let s = t.poll(ms(t0 + 100)).unwrap();
    assert!(s.deadman && !s.stale, "not stale at the limit");
    let s = t.poll(ms(t0 + 101)).unwrap();
    assert!(s.stale && !s.deadman);
    assert_eq!(s.twist.to_array(), [0.0; 6]);
}
