//! systemd's notify protocol against real Unix datagram sockets, the watchdog environment, the
//! watchdog gate, and `scripts/check-units`.
//!
//! `NOTIFY_SOCKET` and `WATCHDOG_*` are process-global, so the tests that read them from the
//! environment re-execute this test binary as a child with the variables set (the child runs only
//! the one test, sees `AWM_NOTIFY_CHILD` and plays the daemon).

use std::os::linux::net::SocketAddrExt;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use awm_core::Timestamp;
use awm_rt::notify::{
    Notifier, NotifyError, NotifyTarget, WatchdogGate, parse_watchdog, reloading_message,
    watchdog_interval,
};

const CHILD: &str = "AWM_NOTIFY_CHILD";

fn is_child() -> bool {
    std::env::var_os(CHILD).is_some()
}

/// Runs test `name` of this binary in a child with `env` set (and `NOTIFY_SOCKET`, `WATCHDOG_*`
/// removed unless given); returns its stdout.
fn run_child(name: &str, env: &[(&str, &str)]) -> String {
    let mut cmd = Command::new(std::env::current_exe().unwrap());
    cmd.args([name, "--exact", "--nocapture", "--test-threads=1"])
        .env(CHILD, "1")
        .env_remove("NOTIFY_SOCKET")
        .env_remove("WATCHDOG_USEC")
        .env_remove("WATCHDOG_PID");
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "child {name} failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

fn recv_all(sock: &UnixDatagram) -> Vec<String> {
    sock.set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let mut buf = [0u8; 4096];
    let mut out = Vec::new();
    while let Ok(n) = sock.recv(&mut buf) {
        out.push(String::from_utf8(buf[..n].to_vec()).unwrap());
    }
    out
}

/// What the child daemon sends, in order.
fn send_everything(n: &Notifier) {
    assert!(n.is_enabled());
    assert!(n.ready().unwrap());
    assert!(n.reloading(Timestamp(123_456_789_000)).unwrap());
    assert!(n.ready().unwrap());
    assert!(n.status("tick 42, 0 missed").unwrap());
    assert!(n.watchdog().unwrap());
    assert!(n.mainpid(4242).unwrap());
    assert!(n.extend_timeout(Duration::from_secs(3)).unwrap());
    assert!(n.stopping().unwrap());
}

const EXPECTED: [&str; 8] = [
    "READY=1",
    "RELOADING=1\nMONOTONIC_USEC=123456789",
    "READY=1",
    "STATUS=tick 42, 0 missed",
    "WATCHDOG=1",
    "MAINPID=4242",
    "EXTEND_TIMEOUT_USEC=3000000",
    "STOPPING=1",
];

#[test]
fn explicit_path_sends_the_exact_datagrams() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("notify.sock");
    let sock = UnixDatagram::bind(&path).unwrap();
    let n = Notifier::to_path(&path).unwrap();
    assert_eq!(n.target(), Some(&NotifyTarget::Path(path.clone())));
    send_everything(&n);
    assert_eq!(recv_all(&sock), EXPECTED);
}

#[test]
fn env_path_socket_in_a_child_process() {
    if is_child() {
        let n = Notifier::from_env().unwrap();
        send_everything(&n);
        println!("CHILD sent to {}", n.target().unwrap());
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("notify.sock");
    let sock = UnixDatagram::bind(&path).unwrap();
    let out = run_child(
        "env_path_socket_in_a_child_process",
        &[("NOTIFY_SOCKET", path.to_str().unwrap())],
    );
    assert!(out.contains("CHILD sent to"), "{out}");
    assert_eq!(recv_all(&sock), EXPECTED);
}

#[test]
fn env_abstract_socket_in_a_child_process() {
    if is_child() {
        let n = Notifier::from_env().unwrap();
        assert!(matches!(n.target(), Some(NotifyTarget::Abstract(_))));
        send_everything(&n);
        return;
    }
    let name = format!("awm-notify-test-{}", std::process::id());
    let addr = SocketAddr::from_abstract_name(name.as_bytes()).unwrap();
    let sock = UnixDatagram::bind_addr(&addr).unwrap();
    run_child(
        "env_abstract_socket_in_a_child_process",
        &[("NOTIFY_SOCKET", &format!("@{name}"))],
    );
    assert_eq!(recv_all(&sock), EXPECTED);
    // And the explicit constructor.
    let n = Notifier::to_abstract(name.as_bytes()).unwrap();
    n.ready().unwrap();
    assert_eq!(recv_all(&sock), ["READY=1"]);
}

#[test]
fn unset_socket_is_a_reported_no_op() {
    if is_child() {
        let n = Notifier::from_env().unwrap();
        assert!(!n.is_enabled());
        assert!(n.target().is_none());
        assert!(!n.ready().unwrap());
        assert!(!n.watchdog().unwrap());
        assert!(!n.stopping().unwrap());
        println!("CHILD no-op");
        return;
    }
    let out = run_child("unset_socket_is_a_reported_no_op", &[]);
    assert!(out.contains("CHILD no-op"), "{out}");
    assert!(!Notifier::disabled().is_enabled());
}

#[test]
fn bad_addresses_and_messages_are_errors() {
    for v in ["", "@", "relative/path", "vsock:2:1234"] {
        let e = NotifyTarget::parse(v.as_ref()).unwrap_err();
        assert!(e.to_string().contains("NOTIFY_SOCKET"), "{e}");
    }
    assert_eq!(
        NotifyTarget::parse("@x".as_ref()).unwrap(),
        NotifyTarget::Abstract(b"x".to_vec())
    );
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s");
    let _sock = UnixDatagram::bind(&path).unwrap();
    let n = Notifier::to_path(&path).unwrap();
    assert!(matches!(
        n.status("two\nlines"),
        Err(NotifyError::BadMessage { .. })
    ));
    assert!(matches!(
        n.send("A=\0"),
        Err(NotifyError::BadMessage { .. })
    ));
    // Nobody listening: the send error names the socket.
    let gone = Notifier::to_path(dir.path().join("nobody")).unwrap();
    let e = gone.ready().unwrap_err();
    assert!(e.to_string().contains("nobody"), "{e}");
    assert_eq!(
        reloading_message(Timestamp(1_999)),
        "RELOADING=1\nMONOTONIC_USEC=1"
    );
}

#[test]
fn watchdog_interval_parsing_and_pid_check() {
    let me = 1234;
    assert_eq!(parse_watchdog(None, None, me).unwrap(), None);
    assert_eq!(
        parse_watchdog(Some("2000000"), None, me).unwrap(),
        Some(Duration::from_secs(2))
    );
    assert_eq!(
        parse_watchdog(Some("2000000"), Some("1234"), me).unwrap(),
        Some(Duration::from_secs(2))
    );
    // Meant for another process (e.g. inherited by a child): off for us.
    assert_eq!(
        parse_watchdog(Some("2000000"), Some("999"), me).unwrap(),
        None
    );
    for (u, p) in [
        ("abc", None),
        ("0", None),
        ("-5", None),
        ("100", Some("x")),
        ("100", Some("0")),
    ] {
        let e = parse_watchdog(Some(u), p, me).unwrap_err();
        assert!(e.to_string().contains("WATCHDOG_"), "{e}");
    }
}

#[test]
fn watchdog_interval_from_the_environment_in_a_child_process() {
    if is_child() {
        let expect = std::env::var("AWM_EXPECT").unwrap();
        let got = watchdog_interval().unwrap();
        assert_eq!(format!("{got:?}"), expect);
        println!("CHILD watchdog {got:?}");
        return;
    }
    let name = "watchdog_interval_from_the_environment_in_a_child_process";
    run_child(name, &[("AWM_EXPECT", "None")]);
    run_child(
        name,
        &[("WATCHDOG_USEC", "1500000"), ("AWM_EXPECT", "Some(1.5s)")],
    );
    // The child's PID is not known in advance; a PID that is surely not the child's gives None.
    run_child(
        name,
        &[
            ("WATCHDOG_USEC", "1500000"),
            ("WATCHDOG_PID", "1"),
            ("AWM_EXPECT", "None"),
        ],
    );
}

#[test]
fn watchdog_gate_pings_only_while_the_loop_advances() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("wd.sock");
    let sock = UnixDatagram::bind(&path).unwrap();
    let n = Notifier::to_path(&path).unwrap();

    let mut gate = WatchdogGate::new(0);
    assert!(!gate.should_ping(0), "no tick yet: no ping");
    assert!(gate.should_ping(1));
    assert!(!gate.should_ping(1), "stuck at 1: no ping");
    assert!(!gate.should_ping(1));
    assert!(gate.should_ping(50), "advanced by many ticks: one ping");
    assert_eq!((gate.pings(), gate.refusals()), (2, 3));

    // Through a notifier: a loop that advances for 3 checks then hangs for 3.
    let mut gate = WatchdogGate::new(10);
    let ticks = [11, 12, 13, 13, 13, 13];
    let pinged: Vec<bool> = ticks
        .iter()
        .map(|&t| gate.ping_if_advanced(t, &n).unwrap())
        .collect();
    assert_eq!(pinged, [true, true, true, false, false, false]);
    assert_eq!(recv_all(&sock), ["WATCHDOG=1"; 3]);
}

#[test]
fn unit_files_pass_check_units() {
    if is_child() {
        return;
    }
    if !Path::new("/usr/bin/systemd-analyze").exists()
        && Command::new("systemd-analyze")
            .arg("--version")
            .output()
            .is_err()
    {
        awm_tests::skip_or_fail(
            "systemd-analyze is not installed: unit_files_pass_check_units NOT tested",
        );
        return;
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/check-units");
    let out = Command::new(&script).output().unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    println!("{text}");
    assert!(out.status.success(), "scripts/check-units failed:\n{text}");
}
