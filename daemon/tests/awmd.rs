//! Multi-process tests of `awmd`: the daemon runs as a child with the bundled default config
//! (WAV microphone, synthetic camera, bundled models on tract), each test with its own iceoryx2
//! root (temp dir) and namespace; this process subscribes to its twist commands and heartbeat.
//! No timing assertions: every wait is a generous timeout (≤ 60 s), never a pass criterion.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use awm_ipc::{ArmState, DaemonState, Frame, TwistCommand, services};
use awm_tests::{IpcEnv, Proc};

static SERIAL: Mutex<()> = Mutex::new(());

const AWMD: &str = env!("CARGO_BIN_EXE_awmd");
const TIMEOUT: Duration = Duration::from_secs(60);

fn bundled_config() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("config/awmd.toml")
}

/// `awmd --config CONFIG`, stderr into `awmd.log`.
fn awmd(env: &IpcEnv, config: &Path) -> Proc {
    env.spawn(
        AWMD,
        &["--config".as_ref(), config.as_os_str()],
        "awmd",
        Stdio::null(),
    )
}

fn finite(c: &TwistCommand) -> bool {
    c.linear.iter().chain(&c.angular).all(|v| v.is_finite())
}

fn is_zero(c: &TwistCommand) -> bool {
    c.linear.iter().chain(&c.angular).all(|v| *v == 0.0)
}

#[test]
fn streams_twists_with_a_running_heartbeat_and_stops_with_zero_on_sigterm() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let env = IpcEnv::new("stream");
    let node = env.node("test-watcher");
    let twist = services::subscriber(&services::twist_cmd(&node).unwrap()).unwrap();
    let hb = services::subscriber(&services::heartbeat(&node).unwrap()).unwrap();
    let mut d = awmd(&env, &bundled_config());

    // (a) heartbeat Running, then ≥ 40 twist commands: increasing sequence, finite, tool frame.
    let deadline = Instant::now() + TIMEOUT;
    let mut running = false;
    let mut cmds: Vec<TwistCommand> = Vec::new();
    while cmds.len() < 40 {
        assert!(
            Instant::now() < deadline,
            "running={running}, {} commands after Running within {TIMEOUT:?}; awmd log:\n{}",
            cmds.len(),
            env.log("awmd")
        );
        assert!(
            d.try_wait().is_none(),
            "awmd exited early:\n{}",
            env.log("awmd")
        );
        while let Some(h) = services::receive(&hb).unwrap() {
            running |= h.state() == Some(DaemonState::Running);
        }
        while let Some(c) = services::receive(&twist).unwrap() {
            if running {
                cmds.push(c);
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    for w in cmds.windows(2) {
        assert!(
            w[1].header.sequence > w[0].header.sequence,
            "sequence {} then {}",
            w[0].header.sequence,
            w[1].header.sequence
        );
        assert!(w[1].header.timestamp_ns > w[0].header.timestamp_ns);
    }
    assert!(cmds.iter().all(finite), "non-finite twist");
    assert!(cmds.iter().all(|c| c.frame() == Some(Frame::Tool)));
    let nonzero = cmds.iter().filter(|c| !is_zero(c)).count();
    eprintln!("{} commands after Running, {nonzero} non-zero", cmds.len());

    // Let a status line appear (it is printed every second), for the report.
    let deadline = Instant::now() + TIMEOUT;
    let has_timed_status = |l: &str| {
        l.lines()
            .any(|x| x.contains("status:") && !x.contains("tick_p50=0.00ms"))
    };
    while !has_timed_status(&env.log("awmd")) {
        assert!(
            Instant::now() < deadline,
            "no status line with ok ticks:\n{}",
            env.log("awmd")
        );
        while services::receive(&twist).unwrap().is_some() {}
        std::thread::sleep(Duration::from_millis(50));
    }

    // (b) SIGTERM → exit 0, the last twist received is zero, heartbeat Stopping seen.
    d.signal(libc::SIGTERM);
    let mut last: Option<TwistCommand> = None;
    let mut stopping = false;
    let drain = |last: &mut Option<TwistCommand>, stopping: &mut bool| {
        while let Some(c) = services::receive(&twist).unwrap() {
            *last = Some(c);
        }
        while let Some(h) = services::receive(&hb).unwrap() {
            *stopping |= h.state() == Some(DaemonState::Stopping);
        }
    };
    let status = d.wait_timeout(TIMEOUT, || drain(&mut last, &mut stopping));
    drain(&mut last, &mut stopping);
    let log = env.log("awmd");
    eprintln!("awmd log (tail):\n{}", tail(&log, 12));
    assert!(status.success(), "awmd exit {status:?}:\n{log}");
    let last = last.expect("no twist command after SIGTERM");
    assert!(is_zero(&last), "last twist not zero: {last:?}");
    assert!(stopping, "no Stopping heartbeat");
}

#[test]
fn malformed_config_refuses_to_start_naming_key_and_file() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let env = IpcEnv::new("badcfg");
    let text = std::fs::read_to_string(bundled_config()).unwrap();
    let text = text.replace("[control]\n", "[control]\nbogus_period_key = 3\n");
    let path = env.write_config("awmd-bad.toml", &text);
    let mut d = awmd(&env, &path);
    let status = d.wait_timeout(TIMEOUT, || {});
    let log = env.log("awmd");
    assert!(!status.success(), "awmd accepted an unknown key:\n{log}");
    assert!(
        log.contains("bogus_period_key"),
        "stderr does not name the key:\n{log}"
    );
    assert!(
        log.contains(&path.display().to_string()),
        "stderr does not name the file:\n{log}"
    );
}

#[test]
fn the_mock_arm_moves_under_awmd() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let Some(arm) = awm_tests::bin_if_built("awm-arm") else {
        awm_tests::skip_or_fail(
            "awm-arm is not built next to the test binary (cargo build -p awm-arm): \
             the mock arm under awmd was NOT tested",
        );
        return;
    };
    let env = IpcEnv::new("arm");
    let node = env.node("test-watcher");
    let states = services::subscriber(&services::arm_state(&node).unwrap()).unwrap();
    let mut a = env.spawn(&arm, &["--backend", "mock"], "arm", Stdio::null());
    let mut d = awmd(&env, &bundled_config());
    let deadline = Instant::now() + TIMEOUT;
    let mut first: Option<ArmState> = None;
    let mut moved = false;
    while !moved && Instant::now() < deadline {
        assert!(d.try_wait().is_none(), "awmd exited:\n{}", env.log("awmd"));
        assert!(
            a.try_wait().is_none(),
            "awm-arm exited:\n{}",
            env.log("arm")
        );
        while let Some(s) = services::receive(&states).unwrap() {
            let f = *first.get_or_insert(s);
            let dist: f64 = s
                .position
                .iter()
                .zip(&f.position)
                .map(|(x, y)| (x - y).abs())
                .sum();
            let twisting = s
                .twist_linear
                .iter()
                .chain(&s.twist_angular)
                .any(|v| *v != 0.0);
            moved |= dist > 1e-6 || twisting;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    d.signal(libc::SIGTERM);
    let st = d.wait_timeout(TIMEOUT, || {});
    a.signal(libc::SIGTERM);
    let _ = a.wait_timeout(TIMEOUT, || {});
    assert!(
        moved,
        "the mock arm did not move within {TIMEOUT:?}\nawmd:\n{}\narm:\n{}",
        tail(&env.log("awmd"), 20),
        env.log("arm")
    );
    assert!(st.success(), "awmd exit {st:?}");
}

fn tail(s: &str, n: usize) -> String {
    let lines: Vec<&str> = s.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}
