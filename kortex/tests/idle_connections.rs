//! Idle TCP connections cannot lock the simulated arm out (issue 22): `MAX_TCP_CONNECTIONS`
//! idle sockets and more, then the awm Kortex client still creates a session and drives. A
//! connection without a session is closed after `SimConfig::sessionless_timeout`, and while
//! every slot is taken a newcomer evicts the longest session-less one; a connection with a live
//! session is never given up. No timing is asserted: waits are generous upper bounds.

mod common;

use std::io::{ErrorKind, Read};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

use awm_core::Twist;
use awm_kortex::sim::MAX_TCP_CONNECTIONS;
use awm_kortex::{Client, ClientConfig, ReferenceFrame, SimConfig};
use common::{LOOPBACK, config, eventually, sim_with};

const LONG: Duration = Duration::from_secs(10);
/// More than the slots: the idle flood of the issue (64 held every slot).
const FLOOD: usize = MAX_TCP_CONNECTIONS + 8;

fn flood(addr: SocketAddr, n: usize) -> Vec<TcpStream> {
    (0..n)
        .map(|i| TcpStream::connect(addr).unwrap_or_else(|e| panic!("idle connection {i}: {e}")))
        .collect()
}

/// Whether the simulator closed `s` (EOF or reset), waiting at most `within`.
fn closed_by_peer(s: &mut TcpStream, within: Duration) -> bool {
    s.set_read_timeout(Some(within)).unwrap();
    let mut b = [0u8; 16];
    match s.read(&mut b) {
        Ok(0) => true,
        Ok(_) => false,
        Err(e) => !matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut),
    }
}

fn wx(v: f64) -> Twist {
    Twist {
        linear: [v, 0.0, 0.0],
        angular: [0.0; 3],
    }
}

/// Drives with a fresh client: CreateSession, a twist, the pose advancing along it.
fn drives(cfg: ClientConfig, label: &str) -> Client {
    let mut c =
        Client::connect(cfg).unwrap_or_else(|e| panic!("{label}: no session with the arm: {e}"));
    let x0 = c.get_measured_cartesian_pose().unwrap().position[0];
    c.send_twist(ReferenceFrame::Base, &wx(0.05)).unwrap();
    assert!(
        eventually(LONG, || c.get_measured_cartesian_pose().unwrap().position
            [0]
            > x0 + 1e-3),
        "{label}: the tool did not move"
    );
    c.stop().unwrap();
    c
}

#[test]
fn idle_connections_beyond_the_slots_do_not_lock_the_client_out() {
    // A long session-less timeout: only the eviction can make room here.
    let sim = sim_with(SimConfig {
        sessionless_timeout: Duration::from_secs(600),
        ..SimConfig::default()
    });
    let cfg = config(&sim);
    // A client with a live session before the flood.
    let mut first = Client::connect(cfg.clone()).unwrap();
    let mut idle = flood(sim.tcp_addr(), FLOOD);
    assert!(
        eventually(LONG, || sim.snapshot().tcp_connections
            == MAX_TCP_CONNECTIONS),
        "{:?}",
        sim.snapshot()
    );

    // The awm client still gets a session and drives.
    let mut second = drives(cfg.clone(), "client after the flood");
    let snap = sim.snapshot();
    assert!(snap.tcp_connections <= MAX_TCP_CONNECTIONS, "{snap:?}");
    assert_eq!(snap.connections_refused, 0, "{snap:?}");
    // The flood's excess and the newcomer's slot came from idle connections: the oldest ones.
    assert!(
        snap.idle_connections_closed >= (FLOOD + 2 - MAX_TCP_CONNECTIONS) as u64,
        "{snap:?}"
    );
    assert!(
        closed_by_peer(&mut idle[0], LONG),
        "the oldest idle connection was kept"
    );
    // The session that existed before the flood was never given up.
    assert!(
        first.get_arm_state().is_ok(),
        "the first client lost its link"
    );
    assert!(second.get_arm_state().is_ok());
    drop(idle);
}

#[test]
fn every_slot_with_a_live_session_refuses_the_newcomer_and_keeps_the_sessions() {
    let sim = sim_with(SimConfig {
        sessionless_timeout: Duration::from_secs(600),
        ..SimConfig::default()
    });
    let cfg = config(&sim);
    let mut clients: Vec<Client> = (0..MAX_TCP_CONNECTIONS)
        .map(|i| Client::connect(cfg.clone()).unwrap_or_else(|e| panic!("client {i}: {e}")))
        .collect();
    assert!(
        Client::connect(cfg).is_err(),
        "a 65th connection was served"
    );
    assert!(sim.snapshot().connections_refused >= 1);
    for (i, c) in clients.iter_mut().enumerate() {
        assert!(c.get_arm_state().is_ok(), "client {i} lost its session");
    }
}

#[test]
fn a_connection_without_a_session_is_closed_after_the_sessionless_timeout() {
    let sim = sim_with(SimConfig {
        sessionless_timeout: Duration::from_millis(300),
        ..SimConfig::default()
    });
    let mut idle = TcpStream::connect(sim.tcp_addr()).unwrap();
    assert!(
        closed_by_peer(&mut idle, LONG),
        "a session-less connection stayed open"
    );
    assert!(eventually(LONG, || sim.snapshot().tcp_connections == 0));
    assert_eq!(sim.snapshot().idle_connections_closed, 1);

    // A connection whose session expired (its own inactivity timeout) is session-less from
    // then on and closed the same way; a working client is not.
    let mut cfg = config(&sim);
    let mut quiet = cfg.clone();
    quiet.session_inactivity_timeout = Duration::from_millis(200);
    quiet.connection_inactivity_timeout = Duration::from_millis(100);
    quiet.keep_alive_interval = Duration::from_millis(50);
    let _gone = Client::connect(quiet).unwrap();
    cfg.keep_alive_interval = Duration::from_millis(50);
    let mut busy = Client::connect(cfg).unwrap();
    assert!(
        eventually(LONG, || {
            busy.keep_alive().unwrap();
            let s = sim.snapshot();
            s.session_expiries == 1 && s.tcp_connections == 1
        }),
        "{:?}",
        sim.snapshot()
    );
    assert!(busy.get_arm_state().is_ok());
}

/// The same through the `awm-kortex-sim` binary, the way the issue found it.
#[test]
fn the_binary_serves_the_client_after_an_idle_flood() {
    use std::io::BufRead;
    /// Killed and reaped on drop, also when an assertion fails.
    struct Child(std::process::Child);
    impl Drop for Child {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut child = Child(
        std::process::Command::new(env!("CARGO_BIN_EXE_awm-kortex-sim"))
            .args(["--tcp-port", "0", "--udp-port", "0"])
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut line = String::new();
    std::io::BufReader::new(child.0.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let port = |key: &str| -> u16 {
        line.split_whitespace()
            .find_map(|w| w.strip_prefix(key))
            .unwrap_or_else(|| panic!("no {key} in {line:?}"))
            .parse::<SocketAddr>()
            .unwrap()
            .port()
    };
    let (tcp, udp) = (port("tcp="), port("udp="));
    let idle = flood(SocketAddr::new(LOOPBACK, tcp), FLOOD);
    let mut cfg = ClientConfig::for_ports(LOOPBACK, tcp, udp);
    cfg.call_timeout = LONG;
    let c = drives(cfg, "client of awm-kortex-sim after the flood");
    drop(c);
    drop(idle);
    drop(child);
}
