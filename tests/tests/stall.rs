//! A stalled daemon must not resume its old motion (issue 22). `awmd` (bundled default chain) →
//! iceoryx2 → `awm-arm` (mock arm): the arm moves, awmd is stopped with SIGSTOP for 2 s (the
//! driver's dead-man stops the arm), then continued with SIGCONT. The first command after the
//! resume must be zero — the streamer restarts from rest and waits for a chunk from a tick that
//! ran after the stall — the heartbeat says `Degraded` until it has one, the log reports the
//! stall, and then the arm moves again.
//!
//! Every wait is a generous timeout, never a pass criterion.

use std::process::Stdio;
use std::time::{Duration, Instant};

use awm_core::MonotonicClock;
use awm_ipc::{DaemonState, TwistCommand, services};
use awm_tests::{ArmWatcher, IpcEnv, Proc, arm_moving as moving, bin, root};

const START: Duration = Duration::from_secs(120);

fn speed(c: &TwistCommand) -> f64 {
    c.linear
        .iter()
        .chain(&c.angular)
        .map(|v| v.abs())
        .fold(0.0, f64::max)
}

#[test]
fn a_daemon_stopped_for_two_seconds_restarts_from_rest_and_never_resumes_its_old_plan() {
    let env = IpcEnv::new("stall");
    let watch = ArmWatcher::new(&env);
    let node = env.node("hb-watcher");
    let hb = services::subscriber(&services::heartbeat(&node).unwrap()).unwrap();
    let tel = services::subscriber(&services::telemetry(&node).unwrap()).unwrap();
    let mut driver: Proc = env.spawn(
        bin("awm-arm"),
        &["--backend", "mock"],
        "awm-arm",
        Stdio::piped(),
    );
    let cfg = root().join("daemon/config/awmd.toml");
    let mut daemon = env.spawn(
        bin("awmd"),
        &["--config".as_ref(), cfg.as_os_str()],
        "awmd",
        Stdio::null(),
    );
    assert!(
        watch.wait_for(START, moving).is_some(),
        "the arm never moved under awmd\nawmd log:\n{}\nawm-arm log:\n{}",
        env.log("awmd"),
        env.log("awm-arm")
    );
    // Let the motion settle, and note how fast the daemon commands it.
    std::thread::sleep(Duration::from_millis(500));
    let before: Vec<TwistCommand> = watch.commands();
    let pre_speed = before.iter().map(speed).fold(0.0, f64::max);
    assert!(pre_speed > 0.0, "no motion commanded before the stall");

    daemon.signal(libc::SIGSTOP);
    let stopped = MonotonicClock::now();
    std::thread::sleep(Duration::from_secs(2));
    // The driver's dead-man has stopped the arm meanwhile.
    watch.drain();
    let idle = watch.collect(Duration::from_millis(200));
    assert!(
        idle.iter().all(|s| !moving(s)),
        "the arm moves while the daemon is stopped"
    );
    let _ = watch.commands();
    while services::receive(&hb).unwrap().is_some() {}

    daemon.signal(libc::SIGCONT);
    let resumed = MonotonicClock::now();
    // Every command and heartbeat from after the resume, for 3 s.
    let mut after: Vec<TwistCommand> = Vec::new();
    let mut states: Vec<DaemonState> = Vec::new();
    let mut tel_stalls = 0u32;
    let end = Instant::now() + Duration::from_secs(3);
    while Instant::now() < end {
        for c in watch.commands() {
            if c.header.timestamp().nanos() > stopped.nanos() {
                after.push(c);
            }
        }
        while let Some(t) = services::receive(&tel).unwrap() {
            tel_stalls = tel_stalls.max(t.stalls);
        }
        while let Some(h) = services::receive(&hb).unwrap() {
            if h.header.timestamp().nanos() > stopped.nanos()
                && let Some(s) = h.state()
            {
                states.push(s);
            }
        }
        std::thread::sleep(Duration::from_micros(500));
    }
    let log = env.log("awmd");
    assert!(
        !after.is_empty(),
        "no command after the resume (resumed at {:.3} s)\n{log}",
        resumed.as_secs_f64()
    );
    assert_eq!(
        speed(&after[0]),
        0.0,
        "the first command after the stall carries the old motion: {:?} (before the stall: up to \
         {pre_speed})\n{log}",
        after[0]
    );
    // Zero until a fresh plan, then motion from rest: the first moving command is a small step
    // up a jerk-limited ramp, not the old speed.
    let first_moving = after.iter().position(|c| speed(c) > 0.0);
    let Some(i) = first_moving else {
        panic!("the arm was never commanded again after the stall\n{log}");
    };
    assert!(
        after[..i].iter().all(|c| speed(c) == 0.0),
        "a non-zero command before the fresh plan"
    );
    assert!(
        speed(&after[i]) < 0.5 * pre_speed,
        "the first command after the stall's zero jumps to {} (the old motion was {pre_speed})",
        speed(&after[i])
    );
    assert!(
        states.contains(&DaemonState::Degraded),
        "the heartbeat never reported the stall (states after the resume: {:?})",
        &states[..states.len().min(20)]
    );
    assert_eq!(
        states.last(),
        Some(&DaemonState::Running),
        "the heartbeat did not return to Running"
    );
    assert_eq!(tel_stalls, 1, "the telemetry does not count the stall");
    assert!(
        watch.wait_for(Duration::from_secs(10), moving).is_some(),
        "the arm did not move again after the stall\n{log}"
    );

    let (st, _) = daemon.sigterm_and_wait();
    assert!(st.success(), "awmd exit {st}\n{}", env.log("awmd"));
    let log = env.log("awmd");
    assert!(log.contains("stall: no streamer cycle for"), "{log}");
    assert!(
        log.contains("stalls=1"),
        "the status line does not count the stall:\n{log}"
    );
    let (st, out) = driver.sigterm_and_wait();
    assert!(st.success(), "awm-arm exit {st}\n{}", env.log("awm-arm"));
    assert_eq!(awm_tests::stat(&out, "replayed"), 0, "{out}");
}
