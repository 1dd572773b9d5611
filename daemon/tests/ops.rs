//! `awmd` in operation, as a child process with the bundled configuration (each test with its
//! own iceoryx2 root and namespace):
//!
//! * `awm/telemetry`: a subscriber receives one message per tick with sane values;
//! * SIGHUP reload against a real notify datagram socket: `RELOADING=1` + `MONOTONIC_USEC`, then
//!   `READY=1`; the new streamer limits from the calibration file take effect; a bad config, a
//!   bad calibration file and a non-reloadable change are refused naming the file and the field,
//!   and the running configuration stays in force.
//!
//! No timing assertions: every wait is a generous timeout, never a pass criterion.

use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use awm_core::MonotonicClock;
use awm_ipc::{DaemonState, Telemetry, TwistCommand, services};
use awm_tests::{IpcEnv, Proc};

static SERIAL: Mutex<()> = Mutex::new(());

const AWMD: &str = env!("CARGO_BIN_EXE_awmd");
const TIMEOUT: Duration = Duration::from_secs(90);

fn bundled_config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("config/awmd.toml")
}

fn bundled_calib() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../calib/arm/kinova_gen3.toml")
}

/// `awmd --config CONFIG` without a watchdog, with `NOTIFY_SOCKET` if given; stderr into
/// `awmd.log`.
fn awmd(env: &IpcEnv, config: &Path, notify: Option<&Path>) -> Proc {
    let mut cmd = env.command(AWMD);
    cmd.arg("--config")
        .arg(config)
        .env_remove("WATCHDOG_USEC")
        .env_remove("WATCHDOG_PID");
    if let Some(n) = notify {
        cmd.env("NOTIFY_SOCKET", n);
    }
    env.spawn_command(cmd, "awmd", Stdio::null())
}

#[test]
fn telemetry_arrives_every_tick_with_sane_values() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let env = IpcEnv::new("telemetry");
    let node = env.node("test-telemetry");
    let tel = services::subscriber(&services::telemetry(&node).unwrap()).unwrap();
    let mut d = awmd(&env, &bundled_config(), None);

    let deadline = Instant::now() + TIMEOUT;
    let mut got: Vec<Telemetry> = Vec::new();
    let ran = |t: &Telemetry| t.stage_ns[3] > 0;
    while got.iter().filter(|t| ran(t)).count() < 30 {
        assert!(
            Instant::now() < deadline,
            "{} telemetry messages ({} with a model run) within {TIMEOUT:?}; awmd log:\n{}",
            got.len(),
            got.iter().filter(|t| ran(t)).count(),
            env.log("awmd")
        );
        assert!(d.try_wait().is_none(), "awmd exited:\n{}", env.log("awmd"));
        while let Some(t) = services::receive(&tel).unwrap() {
            got.push(t);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    d.signal(libc::SIGTERM);
    let st = d.wait_timeout(TIMEOUT, || {});
    assert!(st.success(), "awmd exit {st:?}:\n{}", env.log("awmd"));

    for t in &got {
        assert!(t.check().is_ok());
        assert_eq!(t.period_ns, 50_000_000);
        assert!(
            t.lateness_ns >= 0 && t.max_lateness_ns >= t.lateness_ns,
            "{t:?}"
        );
        assert!(t.stage_ns[0] > 0, "sense did not run: {t:?}");
        assert!(t.stage_ns[7] > 0, "other: {t:?}");
        assert_eq!(
            t.stage_ns[1], 0,
            "the front end runs on its own thread: {t:?}"
        );
        if ran(t) {
            for (i, name) in [(2, "vision"), (4, "plan")] {
                assert!(
                    t.stage_ns[i] > 0,
                    "{name} is zero in a tick that ran: {t:?}"
                );
            }
        }
    }
    for w in got.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        assert!(b.tick > a.tick, "tick {} then {}", a.tick, b.tick);
        assert!(b.header.sequence > a.header.sequence);
        assert!(b.header.timestamp_ns > a.header.timestamp_ns);
        assert!(b.max_lateness_ns >= a.max_lateness_ns);
        assert!(b.overruns >= a.overruns);
        assert!(
            b.stage_overruns
                .iter()
                .zip(&a.stage_overruns)
                .all(|(x, y)| x >= y)
        );
    }
    let streamed = got
        .iter()
        .filter(|t| t.stage_ns[5] > 0 && t.stage_ns[6] > 0)
        .count();
    assert!(
        streamed * 2 >= got.len(),
        "smooth/publish non-zero in only {streamed} of {} messages",
        got.len()
    );
    let last = got.last().unwrap();
    eprintln!(
        "{} telemetry messages; last: tick {} stages {:?} overruns {} max lateness {} µs",
        got.len(),
        last.tick,
        last.stage_ns,
        last.overruns,
        last.max_lateness_ns / 1000
    );
}

/// Notifications received so far (non-blocking).
fn datagrams(sock: &UnixDatagram, into: &mut Vec<String>) {
    let mut buf = [0u8; 4096];
    while let Ok(n) = sock.recv(&mut buf) {
        into.push(String::from_utf8_lossy(&buf[..n]).into_owned());
    }
}

fn calib_with(from: &str, to: &str) -> String {
    let text = std::fs::read_to_string(bundled_calib()).unwrap();
    assert!(text.contains(from), "{from}");
    text.replace(from, to)
}

const VMAX: &str = "max_velocity = [0.05, 0.05, 0.05, 0.1, 0.1, 0.1]";

#[test]
fn sighup_reloads_limits_and_refuses_bad_configs_keeping_the_old() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let env = IpcEnv::new("reload");
    let dir = env.dir();
    let calib = dir.join("cell.toml");
    std::fs::write(&calib, calib_with(VMAX, VMAX)).unwrap();
    // This copy resolves its relative paths against its own folder: the calibration beside it
    // by name, the bundled WAV and models made absolute.
    let base = std::fs::read_to_string(bundled_config()).unwrap().replace(
        "calib = \"calib/arm/kinova_gen3.toml\"",
        "calib = \"cell.toml\"",
    );
    let base = awm_tests::absolute_config_paths(&base);
    assert!(base.contains("calib = \"cell.toml\""));
    let config = dir.join("awmd.toml");
    std::fs::write(&config, &base).unwrap();
    let sock_path = dir.join("notify.sock");
    let sock = UnixDatagram::bind(&sock_path).unwrap();
    sock.set_nonblocking(true).unwrap();
    let node = env.node("test-reload");
    let twist = services::subscriber(&services::twist_cmd(&node).unwrap()).unwrap();
    let hb = services::subscriber(&services::heartbeat(&node).unwrap()).unwrap();
    let t_start = MonotonicClock::now();
    let mut d = awmd(&env, &config, Some(&sock_path));

    let mut notes: Vec<String> = Vec::new();
    let deadline = Instant::now() + TIMEOUT;
    while !notes.iter().any(|n| n == "READY=1") {
        assert!(
            Instant::now() < deadline,
            "no READY=1: {notes:?}\n{}",
            env.log("awmd")
        );
        assert!(d.try_wait().is_none(), "awmd exited:\n{}", env.log("awmd"));
        datagrams(&sock, &mut notes);
        while services::receive(&twist).unwrap().is_some() {}
        std::thread::sleep(Duration::from_millis(10));
    }
    let log = env.log("awmd");
    assert!(
        log.contains("[arm] of") && log.contains("cell.toml"),
        "the arm section in use is not logged:\n{log}"
    );

    // Sends SIGHUP and returns the notifications up to the READY=1 that ends the reload.
    let mut reload = |d: &mut Proc, expect_in_log: &str| -> (Vec<String>, String) {
        notes.clear();
        datagrams(&sock, &mut notes);
        notes.clear();
        let before = env.log("awmd").len();
        d.signal(libc::SIGHUP);
        let deadline = Instant::now() + TIMEOUT;
        loop {
            datagrams(&sock, &mut notes);
            let i = notes.iter().position(|n| n.starts_with("RELOADING=1"));
            if let Some(i) = i
                && notes[i..].iter().any(|n| n == "READY=1")
            {
                break;
            }
            assert!(
                Instant::now() < deadline,
                "reload not acknowledged: {notes:?}"
            );
            assert!(
                d.try_wait().is_none(),
                "awmd exited on SIGHUP:\n{}",
                env.log("awmd")
            );
            while services::receive(&twist).unwrap().is_some() {}
            std::thread::sleep(Duration::from_millis(10));
        }
        let log = env.wait_log("awmd", d, before, expect_in_log, TIMEOUT);
        (notes.clone(), log)
    };

    // 1. A good reload: tiny velocity limits from the calibration file, hold_last.
    std::fs::write(
        &calib,
        calib_with(
            VMAX,
            "max_velocity = [0.002, 0.002, 0.002, 0.003, 0.003, 0.003]",
        ),
    )
    .unwrap();
    std::fs::write(
        &config,
        base.replace("on_overrun = \"decay\"", "on_overrun = \"hold_last\"")
            .replace("level = \"info\"", "level = \"info,awm::rt=info\""),
    )
    .unwrap();
    let (n, log) = reload(&mut d, "reloaded config=");
    let r = n.iter().position(|x| x.starts_with("RELOADING=1")).unwrap();
    let usec: u64 = n[r]
        .strip_prefix("RELOADING=1\nMONOTONIC_USEC=")
        .unwrap_or_else(|| panic!("{:?}", n[r]))
        .parse()
        .unwrap();
    let now_usec = MonotonicClock::now().nanos() / 1000;
    assert!(
        usec >= t_start.nanos() / 1000 && usec <= now_usec,
        "MONOTONIC_USEC={usec}"
    );
    let ready = n.iter().rposition(|x| x == "READY=1").unwrap();
    assert!(ready > r, "READY=1 before RELOADING=1: {n:?}");
    assert!(n.iter().any(|x| x == "STATUS=running (reloaded)"), "{n:?}");
    assert!(log.contains("0.002") && log.contains("HoldLast"), "{log}");
    assert!(log.contains("log level reloaded"), "{log}");

    // The streamer uses the new limits: every command after the reload is within them.
    let check_limits = |what: &str| {
        let deadline = Instant::now() + TIMEOUT;
        let mut cmds: Vec<TwistCommand> = Vec::new();
        let mut skipped = 0;
        while cmds.len() < 40 {
            assert!(Instant::now() < deadline, "{what}: {} commands", cmds.len());
            while let Some(c) = services::receive(&twist).unwrap() {
                // What was queued before the reload took effect (buffer of 4) is skipped.
                if skipped < 8 {
                    skipped += 1;
                } else {
                    cmds.push(c);
                }
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        for c in &cmds {
            let lim = [0.002, 0.002, 0.002, 0.003, 0.003, 0.003];
            for (v, l) in c.linear.iter().chain(&c.angular).zip(lim) {
                assert!(v.abs() <= l * (1.0 + 1e-6), "{what}: {c:?} beyond {l}");
            }
        }
    };
    check_limits("after the reload");

    // 2. A bad value in the config: refused, naming file and field; the old one is kept.
    std::fs::write(
        &config,
        base.replace(
            "overrun_decay_tau_ms = 100.0",
            "overrun_decay_tau_ms = -5.0",
        ),
    )
    .unwrap();
    let (n, log) = reload(&mut d, "reload refused");
    assert!(
        n.iter()
            .any(|x| x.starts_with("STATUS=running; reload refused")),
        "{n:?}"
    );
    assert!(
        log.contains(&config.display().to_string())
            && log.contains("command.overrun_decay_tau_ms")
            && log.contains("kept"),
        "{log}"
    );

    // 3. A bad value in the calibration file: refused, naming that file and its field.
    std::fs::write(&config, &base).unwrap();
    std::fs::write(
        &calib,
        calib_with(
            "max_jerk = [10.0, 10.0, 10.0, 30.0, 30.0, 30.0]",
            "max_jerk = [0.0, 10.0, 10.0, 30.0, 30.0, 30.0]",
        ),
    )
    .unwrap();
    let (_, log) = reload(&mut d, "reload refused");
    assert!(
        log.contains(&calib.display().to_string()) && log.contains("arm.limits.max_jerk[0]"),
        "{log}"
    );

    // 4. A change only a restart may make: refused, naming the field.
    std::fs::write(&calib, calib_with(VMAX, VMAX)).unwrap();
    std::fs::write(&config, base.replace("period_ms = 50", "period_ms = 40")).unwrap();
    let (_, log) = reload(&mut d, "reload refused");
    assert!(
        log.contains("`control` changed, but it is not reloadable"),
        "{log}"
    );
    // A malformed file (unknown key) too.
    std::fs::write(&config, base.replace("[log]\n", "[log]\nlevle = 3\n")).unwrap();
    let (_, log) = reload(&mut d, "reload refused");
    assert!(log.contains("levle") && log.contains("awmd.toml"), "{log}");

    // Still running with the limits of reload 1, heartbeat Running.
    check_limits("after the refused reloads");
    let mut running = false;
    while let Some(h) = services::receive(&hb).unwrap() {
        running |= h.state() == Some(DaemonState::Running);
    }
    let deadline = Instant::now() + TIMEOUT;
    while !running {
        assert!(Instant::now() < deadline, "no Running heartbeat");
        if let Some(h) = services::receive(&hb).unwrap() {
            running |= h.state() == Some(DaemonState::Running);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    d.signal(libc::SIGTERM);
    let st = d.wait_timeout(TIMEOUT, || {});
    assert!(st.success(), "awmd exit {st:?}:\n{}", env.log("awmd"));
    assert!(env.log("awmd").contains("reloads=1"), "{}", env.log("awmd"));
}
