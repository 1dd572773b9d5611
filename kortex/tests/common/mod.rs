//! Helpers shared by the integration tests.
#![allow(dead_code)]

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::time::{Duration, Instant};

use awm_kortex::{Client, ClientConfig, SimConfig, Simulator};

pub const LOOPBACK: IpAddr = IpAddr::V4(Ipv4Addr::LOCALHOST);

/// Parses whitespace-separated hex bytes.
pub fn hex(s: &str) -> Vec<u8> {
    s.split_whitespace()
        .map(|b| u8::from_str_radix(b, 16).unwrap())
        .collect()
}

/// A simulator on ephemeral loopback ports.
pub fn sim_with(mut config: SimConfig) -> Simulator {
    config.tcp_addr = SocketAddr::new(LOOPBACK, 0);
    config.udp_addr = SocketAddr::new(LOOPBACK, 0);
    Simulator::start(config).unwrap()
}

pub fn sim() -> Simulator {
    sim_with(SimConfig::default())
}

/// Client settings for `sim` with generous timeouts.
pub fn config(sim: &Simulator) -> ClientConfig {
    let mut c = ClientConfig::for_ports(LOOPBACK, sim.tcp_addr().port(), sim.udp_addr().port());
    c.call_timeout = Duration::from_secs(5);
    c.session_inactivity_timeout = Duration::from_secs(60);
    c.connection_inactivity_timeout = Duration::from_secs(10);
    c
}

pub fn client(sim: &Simulator) -> Client {
    Client::connect(config(sim)).unwrap()
}

/// Polls `cond` until it holds or `within` passes; returns whether it held.
pub fn eventually(within: Duration, mut cond: impl FnMut() -> bool) -> bool {
    let end = Instant::now() + within;
    while Instant::now() < end {
        if cond() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    cond()
}
