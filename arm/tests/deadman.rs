//! Multi-process dead-man tests: `awm-arm` (mock backend) and `awm-arm-fake-daemon` run as child
//! processes; this process watches `awm/arm_state`. Each test has its own iceoryx2 root (temp
//! dir) and namespace; the tests of this file run one at a time (a lock) so the timing of the
//! kill test is not disturbed by the others.
//!
//! The one time bound asserted, kill → zero ≤ 100 ms, is not a performance benchmark: it is the
//! functional deadline of the safety design (2 streamer periods = 50 ms command age limit + one
//! 5 ms driver tick + 5 ms mock latency + deceleration ≈ 12 ms + delivery), with ~25 ms margin.

use std::path::Path;
use std::process::Stdio;
use std::sync::Mutex;
use std::time::Duration;

use awm_ipc::{ArmMode, ArmState, FaultFlags};
use awm_tests::{ArmWatcher as Watcher, IpcEnv, Proc, stat};

static SERIAL: Mutex<()> = Mutex::new(());

const ARM: &str = env!("CARGO_BIN_EXE_awm-arm");
const DAEMON: &str = env!("CARGO_BIN_EXE_awm-arm-fake-daemon");
/// Generous waits for start-up (cold caches, a loaded 2-core machine); never a pass criterion.
const START_TIMEOUT: Duration = Duration::from_secs(30);
/// The safety deadline from SIGKILL of the daemon to a zero-twist ArmState.
const KILL_TO_ZERO_DEADLINE_MS: f64 = 100.0;

const CONFIG: &str = r#"
[driver]
backend = "mock"
loop_rate_hz = 200
streamer_period_ms = 25
heartbeat_timeout_ms = 60

[mock]
rate_hz = 1000
latency_ms = 5
max_linear_velocity = [0.5, 0.5, 0.5]
max_angular_velocity = [1.0, 1.0, 1.0]
max_linear_acceleration = [2.0, 2.0, 2.0]
max_angular_acceleration = [4.0, 4.0, 4.0]
"#;

/// The shared [`IpcEnv`] with this file's binaries.
struct Env(IpcEnv);

impl Env {
    fn new(test: &str) -> Self {
        Self(IpcEnv::new(test))
    }

    fn config(&self, text: &str) -> std::path::PathBuf {
        self.0.write("arm.toml", text)
    }

    fn arm(&self, config: &Path) -> Proc {
        self.0.spawn(
            ARM,
            &["--config".as_ref(), config.as_os_str()],
            "arm",
            Stdio::piped(),
        )
    }

    fn daemon(&self, args: &[&str]) -> Proc {
        self.0.spawn(DAEMON, args, "daemon", Stdio::null())
    }

    fn arm_log(&self) -> String {
        self.0.log("arm")
    }

    fn command(&self, exe: &str) -> std::process::Command {
        self.0.command(exe)
    }
}

fn still(s: &ArmState) -> bool {
    s.twist_linear
        .iter()
        .chain(&s.twist_angular)
        .all(|v| *v == 0.0)
}

fn moving(s: &ArmState) -> bool {
    s.mode() == Some(ArmMode::Velocity) && (s.twist_linear[0] - 0.02).abs() < 1e-9
}

/// Moves the arm with daemon `d`, SIGKILLs it `phase_ms` after one of its commands was
/// published (0 = the worst case: the last command is as fresh as possible, so the command age
/// limit fires as late as possible), returns kill → zero in ms.
fn kill_and_measure(env: &Env, w: &Watcher, mut d: Proc, phase_ms: u64, label: &str) -> f64 {
    let (_, s) = w
        .wait_for(START_TIMEOUT, moving)
        .unwrap_or_else(|| panic!("{label}: the arm never moved\n{}", env.arm_log()));
    // Steady motion for 300 ms: the arm keeps moving, the pose advances.
    let states = w.collect(Duration::from_millis(300));
    let last = states.last().unwrap();
    assert!(states.iter().all(moving), "{label}: motion not steady");
    assert!(
        last.position[0] > s.position[0] + 0.002,
        "{label}: pose did not advance"
    );
    let _ = w.next_command();
    std::thread::sleep(Duration::from_millis(phase_ms));
    w.drain();
    let t_kill = d.sigkill();
    let (t_zero, z) = w
        .wait_for(Duration::from_secs(5), still)
        .unwrap_or_else(|| panic!("{label}: arm never stopped\n{}", env.arm_log()));
    let ms = t_zero.since(t_kill) as f64 * 1e-6;
    let ms_measured = z.header.timestamp().since(t_kill) as f64 * 1e-6;
    eprintln!(
        "{label}: SIGKILL {phase_ms} ms after a command → first zero-twist ArmState received \
         {ms:.1} ms (its measured-at stamp {ms_measured:.1} ms), mode {:?}, fault_flags {:#x}",
        z.mode(),
        z.fault_flags
    );
    assert_eq!(z.mode(), Some(ArmMode::Holding));
    assert_ne!(z.fault_flags & FaultFlags::COMMAND_TIMEOUT, 0);
    // The bound applies to when the arm was at zero (the driver's own monotonic stamp of that
    // state), not to when this test process got around to reading it.
    ms_measured
}

#[test]
fn sigkill_of_the_daemon_stops_the_arm_within_100_ms_and_only_fresh_commands_resume() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let env = Env::new("kill");
    let w = Watcher::new(&env.0);
    let mut arm = env.arm(&env.config(CONFIG));

    // 1. Daemon A moves the arm; SIGKILL mid-motion.
    let a = env.daemon(&[]);
    let ms_a = kill_and_measure(&env, &w, a, 0, "daemon A");

    // 2. Nothing is replayed: the arm stays still, the pose stays put.
    let states = w.collect(Duration::from_millis(500));
    assert!(states.iter().all(still), "moved after the kill");
    let p0 = states.first().unwrap().position;
    assert!(
        states.iter().all(|s| s.position == p0),
        "pose changed while holding"
    );

    // 3. A daemon that comes back with stale commands (80 ms old on arrival) does not move it.
    let mut b = env.daemon(&["--stale-ms", "80"]);
    let states = w.collect(Duration::from_millis(700));
    assert!(states.iter().all(still), "stale commands moved the arm");
    assert!(states.iter().all(|s| s.position == p0));
    b.sigkill();

    // 4. A new daemon with fresh commands (sequence restarting at 0, new pid) resumes motion.
    let c = env.daemon(&[]);
    let ms_c = kill_and_measure(&env, &w, c, 12, "daemon C");

    // 5. SIGTERM: zero + stop, clean exit, counters.
    let (status, out) = arm.sigterm_and_wait();
    eprintln!("{out}");
    assert!(
        status.success(),
        "awm-arm exit {status:?}\n{}",
        env.arm_log()
    );
    assert!(stat(&out, "stale") > 0, "{out}");
    assert!(stat(&out, "trips") >= 2, "{out}");
    assert_eq!(stat(&out, "invalid"), 0, "{out}");
    assert_eq!(stat(&out, "still_at_exit"), 1, "{out}");

    // Functional safety deadline (see the module docs), not a benchmark.
    for (label, ms) in [("A", ms_a), ("C", ms_c)] {
        assert!(
            ms <= KILL_TO_ZERO_DEADLINE_MS,
            "daemon {label}: SIGKILL → zero took {ms:.1} ms > {KILL_TO_ZERO_DEADLINE_MS} ms"
        );
    }
}

#[test]
fn stale_commands_never_move_the_arm() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let env = Env::new("stale");
    let w = Watcher::new(&env.0);
    let mut arm = env.arm(&env.config(CONFIG));
    // 51 ms > 2 × 25 ms on arrival.
    let _d = env.daemon(&["--stale-ms", "51"]);
    w.wait_for(START_TIMEOUT, |_| true).expect("no ArmState");
    let states = w.collect(Duration::from_millis(800));
    assert!(
        states
            .iter()
            .all(|s| still(s) && s.mode() == Some(ArmMode::Idle))
    );
    let (status, out) = arm.sigterm_and_wait();
    assert!(status.success());
    assert!(stat(&out, "stale") >= 10, "{out}");
    assert_eq!(stat(&out, "accepted"), 0, "{out}");
}

#[test]
fn nan_twist_is_rejected_counted_and_the_arm_stays_at_zero() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let env = Env::new("nan");
    let w = Watcher::new(&env.0);
    let mut arm = env.arm(&env.config(CONFIG));
    let _d = env.daemon(&["--nan"]);
    let (_, s) = w
        .wait_for(START_TIMEOUT, |s| {
            s.fault_flags & FaultFlags::INVALID_COMMAND != 0
        })
        .unwrap_or_else(|| panic!("INVALID_COMMAND never reported\n{}", env.arm_log()));
    assert!(still(&s));
    let states = w.collect(Duration::from_millis(500));
    assert!(states.iter().all(still), "NaN moved the arm");
    let (status, out) = arm.sigterm_and_wait();
    assert!(status.success());
    assert!(stat(&out, "invalid") >= 5, "{out}");
    assert_eq!(stat(&out, "accepted"), 0, "{out}");
    assert!(env.arm_log().contains("NaN"), "{}", env.arm_log());
}

#[test]
fn malformed_config_refuses_to_start_naming_field_and_file() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let env = Env::new("badcfg");
    for (text, field) in [
        ("[driver]\nloop_rate_hz = \"fast\"\n", "driver.loop_rate_hz"),
        ("[mock]\nlatency = 5\n", "latency"),
        (
            "[driver]\nheartbeat_timeout_ms = 0\n",
            "driver.heartbeat_timeout_ms",
        ),
        (
            "[mock]\nmax_linear_velocity = [0.5, -1.0, 0.5]\n",
            "mock.max_linear_velocity",
        ),
    ] {
        let cfg = env.config(text);
        let out = env.command(ARM).arg("--config").arg(&cfg).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{text:?} was accepted");
        assert!(err.contains(field), "{text:?}: {err}");
        assert!(err.contains(&cfg.display().to_string()), "{text:?}: {err}");
        eprintln!("{text:?} → {}", err.lines().next().unwrap_or(""));
    }
}
