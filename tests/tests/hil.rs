//! Hardware-in-the-loop tests of the daemon and the arm driver as separate processes: `awmd`
//! (bundled default chain) → iceoryx2 → `awm-arm` (mock arm), each test on its own iceoryx2
//! root and namespace. The faulty models are real ONNX graphs made by
//! `onnx/python/fault_models.py` from the bundled ones: a slow image encoder (extra matrix products
//! that add exactly zero) and a policy field whose every output is NaN.
//!
//! One time bound is asserted, the 100 ms stop deadline of the safety design (as in
//! `arm/tests/deadman.rs`, not a benchmark): SIGKILL of the real awmd, right after one of its
//! commands, → the mock arm's measured twist at zero (at rest, not only commanded to zero),
//! by the `ArmState`'s own stamp. Every other wait is a generous timeout, never a pass
//! criterion. The tests of this file run one at a time (a lock), so the slow-model test's load
//! does not disturb that measurement.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use awm_ipc::{
    ArmMode, ArmState, DaemonState, FaultFlags, Heartbeat, Telemetry, TwistCommand, services,
};
use awm_tests::{ArmWatcher, IpcEnv, Proc, bin, eventually, root, stat};

const START: Duration = Duration::from_secs(120);
/// SIGKILL of the daemon → the arm at rest (arm/README.md, "Why these thresholds").
const KILL_TO_REST_DEADLINE_MS: f64 = 100.0;

static SERIAL: Mutex<()> = Mutex::new(());

fn python() -> PathBuf {
    let p = root().join(".venv/bin/python");
    assert!(
        p.exists(),
        "{} is missing: run scripts/setup-python (the fault models are made with onnx)",
        p.display()
    );
    p
}

/// The bundled awmd config with `model_dir` replaced (absolute paths, so it can live anywhere:
/// a config file's relative paths resolve against its own folder).
fn config_with_models(env: &IpcEnv, models: &Path) -> PathBuf {
    let text = std::fs::read_to_string(root().join("daemon/config/awmd.toml")).unwrap();
    let mut out = String::new();
    for line in text.lines() {
        if line.trim_start().starts_with("model_dir") {
            out.push_str(&format!("model_dir = \"{}\"\n", models.display()));
        } else {
            out.push_str(line);
            out.push('\n');
        }
    }
    env.write_config("awmd.toml", &out)
}

fn fault_models(env: &IpcEnv, args: &[&str]) -> PathBuf {
    let out = env.dir().join("models");
    let st = Command::new(python())
        .arg(root().join("onnx/python/fault_models.py"))
        .arg(root().join("onnx/models/realtime"))
        .arg(&out)
        .args(args)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success(), "fault_models.py {args:?} failed");
    out
}

fn arm(env: &IpcEnv) -> Proc {
    env.spawn(
        bin("awm-arm"),
        &["--backend", "mock"],
        "awm-arm",
        Stdio::piped(),
    )
}

fn awmd(env: &IpcEnv, config: Option<&Path>) -> Proc {
    let cfg = config.map_or_else(|| root().join("daemon/config/awmd.toml"), Path::to_path_buf);
    env.spawn(
        bin("awmd"),
        &["--config".as_ref(), cfg.as_os_str()],
        "awmd",
        Stdio::null(),
    )
}

use awm_tests::arm_moving as moving;

fn still(s: &ArmState) -> bool {
    s.mode() != Some(ArmMode::Velocity)
        && s.twist_linear
            .iter()
            .chain(&s.twist_angular)
            .all(|v| *v == 0.0)
}

fn finite(c: &TwistCommand) -> bool {
    c.linear.iter().chain(&c.angular).all(|v| v.is_finite())
}

fn zero(c: &TwistCommand) -> bool {
    c.linear.iter().chain(&c.angular).all(|v| *v == 0.0)
}

#[test]
fn commands_flow_the_dead_man_stops_a_killed_daemon_and_a_restarted_one_drives_again() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let env = IpcEnv::new("restart");
    let watch = ArmWatcher::new(&env);
    let mut driver = arm(&env);
    let mut daemon = awmd(&env, None);

    // Commands flow: the mock arm moves under the daemon's commands.
    let first = watch.wait_for(START, moving);
    assert!(
        first.is_some(),
        "the arm never moved under awmd\nawmd log:\n{}\nawm-arm log:\n{}",
        env.log("awmd"),
        env.log("awm-arm")
    );

    // SIGKILL the daemon mid-motion, right after one of its commands (the worst phase: the
    // dead-man's command age limit fires as late as it can): the dead-man commands zero, and the
    // arm brakes to rest within the deadline.
    let before = watch.collect(Duration::from_millis(300));
    let speed = before
        .iter()
        .filter(|s| moving(s))
        .map(|s| {
            let n = |v: &[f64; 3]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
            (n(&s.twist_linear), n(&s.twist_angular))
        })
        .fold((0.0, 0.0), |a: (f64, f64), b| (a.0.max(b.0), a.1.max(b.1)));
    let _ = watch.next_command();
    watch.drain();
    let t_kill = daemon.sigkill();
    let mut commanded_zero = None;
    let (_, rest) = watch
        .wait_for(Duration::from_secs(10), |s| {
            if commanded_zero.is_none() && s.mode() != Some(ArmMode::Velocity) {
                commanded_zero = Some(*s);
            }
            still(s)
        })
        .unwrap_or_else(|| {
            panic!(
                "the arm kept moving after the daemon was killed\nawm-arm log:\n{}",
                env.log("awm-arm")
            )
        });
    let zero = commanded_zero.expect("the still state is not Velocity");
    let ms = |s: &ArmState| s.header.timestamp().since(t_kill) as f64 * 1e-6;
    let (ms_zero, ms_rest) = (ms(&zero), ms(&rest));
    eprintln!(
        "SIGKILL of awmd right after a command, at up to {:.3} m/s, {:.3} rad/s: dead-man \
         (mode {:?}, fault_flags {:#x}) {ms_zero:.1} ms, at rest {ms_rest:.1} ms after the kill",
        speed.0,
        speed.1,
        zero.mode(),
        zero.fault_flags
    );
    assert_eq!(zero.mode(), Some(ArmMode::Holding));
    assert_ne!(zero.fault_flags & FaultFlags::COMMAND_TIMEOUT, 0);
    // The deadline applies to when the arm was at rest (the driver's own stamp of that state),
    // not to when this process got around to reading it.
    assert!(
        ms_rest <= KILL_TO_REST_DEADLINE_MS,
        "SIGKILL → at rest took {ms_rest:.1} ms > {KILL_TO_REST_DEADLINE_MS} ms (commanded zero \
         after {ms_zero:.1} ms, moving at up to {:.3} m/s, {:.3} rad/s)",
        speed.0,
        speed.1
    );
    // ... and stays there while no daemon runs (no replay of the last command).
    let quiet = watch.collect(Duration::from_millis(500));
    assert!(quiet.iter().all(still), "the arm moved without a daemon");

    // A restarted daemon (same namespace: its dead predecessor's resources are cleaned up at
    // start) drives the arm again.
    let mut daemon = awmd(&env, None);
    let again = watch.wait_for(START, moving);
    assert!(
        again.is_some(),
        "the arm did not move again under the restarted awmd\nawmd log:\n{}\nawm-arm log:\n{}",
        env.log("awmd"),
        env.log("awm-arm")
    );
    let (st, _) = daemon.sigterm_and_wait();
    assert!(st.success(), "awmd exit {st}\n{}", env.log("awmd"));
    watch.drain();
    assert!(watch.wait_for(Duration::from_secs(10), still).is_some());
    let (st, out) = driver.sigterm_and_wait();
    assert!(st.success(), "awm-arm exit {st}\n{}", env.log("awm-arm"));
    assert_eq!(stat(&out, "replayed"), 0, "{out}");
    assert!(
        stat(&out, "trips") >= 2,
        "two daemon stops, two dead-man trips: {out}"
    );
    assert_eq!(stat(&out, "still_at_exit"), 1, "{out}");
}

#[test]
fn a_slow_model_overruns_are_counted_and_the_arm_stays_safe() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let env = IpcEnv::new("slow");
    // 40 × a 512³ product (~11 GFLOP) on top of the image encoder: far beyond two 50 ms periods
    // on any CPU this runs on.
    let models = fault_models(&env, &["--slow", "image_encoder", "--matmuls", "40"]);
    let cfg = config_with_models(&env, &models);
    let node = env.node("test-telemetry");
    let telemetry = services::subscriber(&services::telemetry(&node).unwrap()).unwrap();
    let watch = ArmWatcher::new(&env);
    let mut driver = arm(&env);
    let mut daemon = awmd(&env, Some(&cfg));

    // Overruns are counted in the telemetry.
    let mut last: Option<Telemetry> = None;
    let overran = eventually(START, || {
        while let Some(t) = services::receive(&telemetry).unwrap() {
            last = Some(t);
        }
        last.filter(|t| t.overruns >= 3)
    });
    assert!(
        overran.is_some(),
        "no overruns counted (last telemetry {last:?})\nawmd log:\n{}",
        env.log("awmd")
    );
    // Commands keep coming at the streamer's rate, finite, and the arm never faults.
    watch.commands();
    let (mut cmds, mut states) = (Vec::new(), Vec::new());
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(2) {
        cmds.extend(watch.commands());
        watch.wait_for(Duration::from_millis(10), |s| {
            states.push(*s);
            false
        });
    }
    assert!(cmds.len() >= 20, "{} commands in 2 s", cmds.len());
    assert!(!states.is_empty(), "no arm state in 2 s");
    assert!(cmds.iter().all(finite));
    // Safe: never a fault of the arm itself. A dead-man hold (COMMAND_TIMEOUT) is allowed: on a
    // loaded 2-core machine the heavy model can delay the streamer past two periods, and then the
    // driver's answer — zero and hold — is the safe one.
    let bad = |s: &ArmState| {
        s.mode() == Some(ArmMode::Fault) || s.fault_flags & !FaultFlags::COMMAND_TIMEOUT != 0
    };
    assert!(
        !states.iter().any(bad),
        "the arm faulted under a slow model: {:?}",
        states.iter().find(|s| bad(s))
    );
    let (st, _) = daemon.sigterm_and_wait();
    assert!(st.success(), "awmd exit {st}\n{}", env.log("awmd"));
    let (st, out) = driver.sigterm_and_wait();
    assert!(st.success());
    assert_eq!(stat(&out, "invalid"), 0, "{out}");
    assert_eq!(stat(&out, "still_at_exit"), 1, "{out}");
}

#[test]
fn nan_from_the_policy_is_rejected_and_the_arm_never_moves() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let env = IpcEnv::new("nan");
    let models = fault_models(&env, &["--nan", "policy_field"]);
    let cfg = config_with_models(&env, &models);
    let node = env.node("test-heartbeat");
    let heartbeat = services::subscriber(&services::heartbeat(&node).unwrap()).unwrap();
    let watch = ArmWatcher::new(&env);
    let mut driver = arm(&env);
    let mut daemon = awmd(&env, Some(&cfg));

    // The daemon comes up and keeps running: NaN is an error of the tick, not of the process.
    let mut hb: Option<Heartbeat> = None;
    let running = eventually(START, || {
        while let Some(h) = services::receive(&heartbeat).unwrap() {
            hb = Some(h);
        }
        hb.filter(|h| h.state() == Some(DaemonState::Running) && h.tick > 40)
    });
    assert!(
        running.is_some(),
        "awmd not running 40 ticks in (last heartbeat {hb:?})\nawmd log:\n{}",
        env.log("awmd")
    );
    // Every command it published is finite and zero: no NaN chunk ever reached the streamer.
    let t = Instant::now();
    let mut cmds = Vec::new();
    while t.elapsed() < Duration::from_secs(2) {
        cmds.extend(watch.commands());
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(cmds.len() >= 20, "{} commands in 2 s", cmds.len());
    assert!(
        cmds.iter().all(|c| finite(c) && zero(c)),
        "a non-zero command"
    );
    let states = watch.collect(Duration::from_millis(300));
    assert!(states.iter().all(|s| !moving(s)), "the arm moved");
    let (st, _) = daemon.sigterm_and_wait();
    assert!(st.success(), "awmd exit {st}\n{}", env.log("awmd"));
    let log = env.log("awmd");
    assert!(
        log.to_lowercase().contains("nan") || log.contains("non-finite"),
        "the daemon's log does not say why ticks failed:\n{log}"
    );
    let (st, out) = driver.sigterm_and_wait();
    assert!(st.success());
    assert_eq!(stat(&out, "invalid"), 0, "{out}");
}
