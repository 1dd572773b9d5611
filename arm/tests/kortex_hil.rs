//! Hardware-in-the-loop tests of the Kortex backend, all as processes: a daemon (the fake one
//! for deterministic motion, or the real `awmd`) → `awm-arm --backend kortex` →
//! `awm-kortex-sim`, each test with its own iceoryx2 root and namespace and its own simulator
//! ports (the simulator picks free ports; a restarted one reuses them).
//!
//! What the arm does is read from the simulator itself: its **motion log** (every set-point
//! change, stamped with the simulator's own `CLOCK_MONOTONIC` at the moment it applied it, the
//! twist exactly as decoded from the wire) and a second Kortex client (UDP feedback: the tool
//! pose), besides the `ArmState` the driver publishes.
//!
//! The one time bound asserted, SIGKILL of the daemon → the simulator's zero twist ≤ 100 ms, is
//! the functional deadline of the safety design (2 streamer periods = 50 ms command age limit +
//! one 5 ms driver tick + one TCP round trip), not a benchmark; that test runs alone (the
//! others take a shared lock, it an exclusive one). Every other wait is a generous timeout.

use std::io::BufRead as _;
use std::net::{IpAddr, Ipv4Addr};
use std::path::PathBuf;
use std::process::Stdio;
use std::sync::RwLock;
use std::time::{Duration, Instant};

use awm_core::euler::quaternion_to_euler_xyz;
use awm_core::{Timestamp, Twist};
use awm_ipc::{ArmMode, ArmState, FaultFlags, TwistCommand};
use awm_kortex::sim::read_motion_log;
use awm_kortex::{
    ClientConfig, CyclicClient, MotionEvent, MotionKind, Pose, ReferenceFrame, twist_to_wire,
};
use awm_tests::{ArmWatcher, IpcEnv, Proc, bin, eventually, root, stat};

static PARALLEL: RwLock<()> = RwLock::new(());

const ARM: &str = env!("CARGO_BIN_EXE_awm-arm");
const DAEMON: &str = env!("CARGO_BIN_EXE_awm-arm-fake-daemon");
const LOOPBACK: IpAddr = IpAddr::V4(Ipv4Addr::LOCALHOST);
/// Generous waits for start-up (cold caches, a loaded 2-core machine); never a pass criterion.
const START_TIMEOUT: Duration = Duration::from_secs(60);
/// The safety deadline from SIGKILL of the daemon to the simulator's zero twist / Stop.
const KILL_TO_STOP_DEADLINE_MS: f64 = 100.0;

fn sim_exe() -> PathBuf {
    bin("awm-kortex-sim")
}

/// A running `awm-kortex-sim` process.
struct Sim {
    proc: Proc,
    tcp: u16,
    udp: u16,
    log: PathBuf,
}

impl Sim {
    /// Starts the simulator on `ports` ((0, 0): free ones) with a motion log `name.motion`.
    fn start(env: &IpcEnv, name: &str, ports: (u16, u16), extra: &[&str]) -> Self {
        let log = env.dir().join(format!("{name}.motion"));
        let mut args: Vec<String> = vec![
            "--tcp-port".into(),
            ports.0.to_string(),
            "--udp-port".into(),
            ports.1.to_string(),
            "--motion-log".into(),
            log.display().to_string(),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        let exe = sim_exe();
        let mut proc = env.spawn(&exe, &args, name, Stdio::piped());
        let out = proc.child_mut().stdout.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut line = String::new();
            let _ = std::io::BufReader::new(out).read_line(&mut line);
            let _ = tx.send(line);
        });
        let line = rx.recv_timeout(START_TIMEOUT).unwrap_or_default();
        let port = |key: &str| -> Option<u16> {
            let a: std::net::SocketAddr = line
                .split_whitespace()
                .find_map(|w| w.strip_prefix(key))?
                .parse()
                .ok()?;
            Some(a.port())
        };
        let (Some(tcp), Some(udp)) = (port("tcp="), port("udp=")) else {
            panic!(
                "{name} did not start ({line:?}):\n{}",
                std::fs::read_to_string(env.log_path(name)).unwrap_or_default()
            );
        };
        Self {
            proc,
            tcp,
            udp,
            log,
        }
    }

    /// Restarts a killed simulator on the same ports (a few tries: the kernel may need a moment
    /// to release them).
    fn restart(env: &IpcEnv, name: &str, ports: (u16, u16)) -> Self {
        let mut tries = 0;
        loop {
            tries += 1;
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                Sim::start(env, name, ports, &[])
            }));
            match r {
                Ok(s) => return s,
                Err(e) if tries >= 10 => std::panic::resume_unwind(e),
                Err(_) => std::thread::sleep(Duration::from_millis(200)),
            }
        }
    }

    fn events(&self) -> Vec<MotionEvent> {
        read_motion_log(&self.log).unwrap_or_default()
    }

    /// A second Kortex client (UDP, its own session) to read the tool pose.
    fn probe(&self) -> CyclicClient {
        let mut c = ClientConfig::for_ports(LOOPBACK, self.tcp, self.udp);
        c.call_timeout = Duration::from_secs(5);
        c.session_inactivity_timeout = Duration::from_secs(600);
        c.connection_inactivity_timeout = Duration::from_secs(600);
        CyclicClient::connect(c).unwrap()
    }
}

fn pose(probe: &mut CyclicClient) -> Pose {
    probe.refresh_feedback().unwrap().tool_pose
}

/// The arm's config for `sim`; `extra` goes into `[kortex]`.
fn arm_config(env: &IpcEnv, sim: &Sim, driver: &str, extra: &str) -> PathBuf {
    env.write(
        "arm.toml",
        &format!(
            r#"
[driver]
loop_rate_hz = 200
streamer_period_ms = 25
heartbeat_timeout_ms = 60
{driver}

[kortex]
address = "127.0.0.1"
tcp_port = {}
udp_port = {}
# Generous: a loaded 2-core machine must not look like a lost link.
rpc_timeout_ms = 1000
connect_timeout_ms = 1000
reconnect_backoff_min_ms = 50
reconnect_backoff_max_ms = 400
{extra}
"#,
            sim.tcp, sim.udp
        ),
    )
}

fn spawn_arm(env: &IpcEnv, config: &std::path::Path, cli_backend: bool) -> Proc {
    let mut args = vec!["--config".to_string(), config.display().to_string()];
    if cli_backend {
        args.extend(["--backend".to_string(), "kortex".to_string()]);
    }
    env.spawn(ARM, &args, "arm", Stdio::piped())
}

fn still(s: &ArmState) -> bool {
    s.twist_linear
        .iter()
        .chain(&s.twist_angular)
        .all(|v| *v == 0.0)
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

/// Moving with the fake daemon's default twist: 0.02 m/s along base x, 0.05 rad/s about base z
/// (as measured by the simulator, through f32 and degrees on the wire).
fn moving_default(s: &ArmState) -> bool {
    s.mode() == Some(ArmMode::Velocity)
        && close(s.twist_linear[0], 0.02, 1e-6)
        && close(s.twist_angular[2], 0.05, 1e-6)
}

/// The twists the simulator accepted (wire values: m/s, deg/s).
fn twists(ev: &[MotionEvent]) -> Vec<(u64, ReferenceFrame, [f32; 3], [f32; 3])> {
    ev.iter()
        .filter_map(|e| match e.kind {
            MotionKind::Twist {
                frame,
                linear,
                angular_deg,
            } => Some((e.t_ns, frame, linear, angular_deg)),
            _ => None,
        })
        .collect()
}

fn arm_log(env: &IpcEnv) -> String {
    env.log("arm")
}

/// The arm's log once `done` holds for it, or as it is after `within`.
fn wait_for_arm_log(env: &IpcEnv, within: Duration, done: impl Fn(&str) -> bool) -> String {
    let end = Instant::now() + within;
    loop {
        let log = arm_log(env);
        if done(&log) || Instant::now() >= end {
            return log;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// N of the last "connected … (attempt N)" line of the arm's log (0: none).
fn last_connect_attempt(log: &str) -> u64 {
    log.lines()
        .filter(|l| l.contains("connected to "))
        .filter_map(|l| l.split("(attempt ").nth(1))
        .filter_map(|r| r.split(')').next()?.parse().ok())
        .next_back()
        .unwrap_or(0)
}

/// The tool pose in ArmState agrees with the simulator's Kortex pose: same position, and the
/// quaternion is the rotation of Kortex's X-Y-Z Euler angles.
fn assert_same_pose(s: &ArmState, p: &Pose) {
    for i in 0..3 {
        assert!(
            close(s.position[i], p.position[i], 1e-9),
            "position {:?} vs the simulator's {:?}",
            s.position,
            p.position
        );
    }
    let e = quaternion_to_euler_xyz(s.orientation);
    for i in 0..3 {
        assert!(
            close(e[i], p.orientation[i], 1e-5),
            "orientation {:?} = Euler {e:?} vs the simulator's {:?}",
            s.orientation,
            p.orientation
        );
    }
}

#[test]
fn commands_reach_the_sim_in_kortex_units_and_move_the_tool_in_the_commanded_direction() {
    let _shared = PARALLEL.read().unwrap_or_else(|e| e.into_inner());
    let env = IpcEnv::new("flow");
    let w = ArmWatcher::new(&env);
    let sim = Sim::start(&env, "sim", (0, 0), &[]);
    let mut arm = spawn_arm(&env, &arm_config(&env, &sim, "", ""), true);
    let (_, s0) = w
        .wait_for(START_TIMEOUT, |s| s.mode() == Some(ArmMode::Idle))
        .unwrap_or_else(|| panic!("the arm never connected\n{}", arm_log(&env)));
    let mut probe = sim.probe();
    let p0 = pose(&mut probe);
    assert_same_pose(&s0, &p0);
    assert_eq!(s0.fault_flags, 0);

    let mut d = env.spawn(DAEMON, &[] as &[&str], "daemon", Stdio::null());
    let (_, m0) = w
        .wait_for(START_TIMEOUT, moving_default)
        .unwrap_or_else(|| panic!("the arm never moved\n{}", arm_log(&env)));
    let states = w.collect(Duration::from_millis(600));
    assert!(states.iter().all(moving_default), "motion not steady");
    let m1 = *states.last().unwrap();

    // Direction: +x, y and z unchanged; the yaw (θz) grows; pitch and roll unchanged.
    let dt = m1.header.timestamp().since(m0.header.timestamp()) as f64 * 1e-9;
    let dx = m1.position[0] - m0.position[0];
    assert!(dx > 0.0, "x did not grow: {dx}");
    assert!(close(m1.position[1], m0.position[1], 1e-6));
    assert!(close(m1.position[2], m0.position[2], 1e-6));
    let (e0, e1) = (
        quaternion_to_euler_xyz(m0.orientation),
        quaternion_to_euler_xyz(m1.orientation),
    );
    let dyaw = e1[2] - e0[2];
    assert!(dyaw > 0.0, "yaw did not grow: {e0:?} → {e1:?}");
    assert!(close(e1[0], e0[0], 1e-4) && close(e1[1], e0[1], 1e-4));
    // Units: the speeds agree with the command within a factor 2 (a deg/rad mix-up is 57×);
    // not a timing check.
    let (v, wz) = (dx / dt, dyaw / dt);
    eprintln!("over {dt:.3} s: {v:.5} m/s along x, {wz:.5} rad/s about z");
    assert!((0.01..0.04).contains(&v), "{v} m/s for 0.02 commanded");
    assert!((0.025..0.1).contains(&wz), "{wz} rad/s for 0.05 commanded");

    // The wire: every twist the simulator received was BASE frame, 0.02 m/s, 2.8648 deg/s.
    let tw = twists(&sim.events());
    let moving: Vec<_> = tw
        .iter()
        .filter(|t| t.2 != [0.0; 3] || t.3 != [0.0; 3])
        .collect();
    assert!(
        moving.len() >= 10,
        "{} twists at the simulator",
        moving.len()
    );
    for t in &moving {
        assert_eq!(t.1, ReferenceFrame::Base);
        assert_eq!(t.2, [0.02, 0.0, 0.0]);
        assert_eq!(t.3[..2], [0.0, 0.0]);
        assert!(
            close(f64::from(t.3[2]), 0.05f64.to_degrees(), 1e-4),
            "angular z {} deg/s on the wire for 0.05 rad/s",
            t.3[2]
        );
    }
    // The simulator's own pose moved the same way.
    let p1 = pose(&mut probe);
    assert!(p1.position[0] > p0.position[0] + 0.005, "{p0:?} → {p1:?}");
    assert!(p1.orientation[2] > p0.orientation[2], "{p0:?} → {p1:?}");

    // The daemon goes: the arm stops, and at rest ArmState and the simulator agree on the pose.
    d.sigkill();
    let (_, rest) = w
        .wait_for(Duration::from_secs(10), |s| {
            still(s) && s.mode() == Some(ArmMode::Holding)
        })
        .unwrap_or_else(|| panic!("the arm did not stop\n{}", arm_log(&env)));
    assert_same_pose(&rest, &pose(&mut probe));

    // SIGTERM: zero twist + Stop, the sessions closed, clean exit.
    let (status, out) = arm.sigterm_and_wait();
    eprintln!("{out}");
    assert!(status.success(), "awm-arm: {status:?}\n{}", arm_log(&env));
    assert!(out.contains("backend=kortex"), "{out}");
    assert_eq!(stat(&out, "still_at_exit"), 1, "{out}");
    assert_eq!(stat(&out, "backend_errors"), 0, "{out}\n{}", arm_log(&env));
    let ev = sim.events();
    let last_twist = ev
        .iter()
        .rposition(|e| matches!(e.kind, MotionKind::Twist { .. }))
        .unwrap();
    assert!(ev[last_twist].stops_motion(), "{:?}", ev[last_twist]);
    let tail = &ev[last_twist..];
    assert!(tail.iter().any(|e| e.kind == MotionKind::Stop), "{tail:?}");
    assert!(
        tail.iter().any(|e| e.kind == MotionKind::SessionClosed),
        "{tail:?}"
    );
    let log = arm_log(&env);
    assert!(log.contains("connected to 127.0.0.1:"), "{log}");
}

#[test]
fn sigkill_of_the_daemon_makes_the_sim_stop_within_100_ms_and_nothing_is_replayed() {
    let _alone = PARALLEL.write().unwrap_or_else(|e| e.into_inner());
    let env = IpcEnv::new("kill");
    let w = ArmWatcher::new(&env);
    let sim = Sim::start(&env, "sim", (0, 0), &[]);
    let mut arm = spawn_arm(&env, &arm_config(&env, &sim, "", ""), true);
    let mut d = env.spawn(DAEMON, &[] as &[&str], "daemon", Stdio::null());
    w.wait_for(START_TIMEOUT, moving_default)
        .unwrap_or_else(|| panic!("the arm never moved\n{}", arm_log(&env)));
    let states = w.collect(Duration::from_millis(300));
    assert!(states.iter().all(moving_default), "motion not steady");
    let mut probe = sim.probe();

    // Worst phase: right after one of the daemon's commands (its age limit fires last).
    let _ = w.next_command();
    let t_kill = d.sigkill();
    let stop = eventually(Duration::from_secs(5), || {
        sim.events()
            .into_iter()
            .find(|e| e.t_ns > t_kill.nanos() && e.stops_motion())
    })
    .unwrap_or_else(|| panic!("the simulator was never stopped\n{}", arm_log(&env)));
    let ms = Timestamp(stop.t_ns).since(t_kill) as f64 * 1e-6;
    eprintln!(
        "SIGKILL right after a command → the simulator applied {:?} {ms:.1} ms later (its own \
         clock)",
        stop.kind
    );

    // The pose stops changing: every feedback from now on has the same pose.
    let first = pose(&mut probe);
    let until = Instant::now() + Duration::from_millis(500);
    while Instant::now() < until {
        assert_eq!(pose(&mut probe), first, "the pose moved after the stop");
        std::thread::sleep(Duration::from_millis(10));
    }
    // The driver holds: ArmState zero, Holding, COMMAND_TIMEOUT; the pose is the simulator's.
    let s = w
        .wait_for(Duration::from_secs(5), |s| {
            still(s) && s.mode() == Some(ArmMode::Holding)
        })
        .map(|x| x.1)
        .unwrap_or_else(|| panic!("no Holding state\n{}", arm_log(&env)));
    assert_ne!(s.fault_flags & FaultFlags::COMMAND_TIMEOUT, 0);
    assert_same_pose(&s, &first);
    // Nothing was replayed: no motion set-point after the stop.
    let after: Vec<_> = sim
        .events()
        .into_iter()
        .filter(|e| e.t_ns >= stop.t_ns && e.starts_motion())
        .collect();
    assert!(after.is_empty(), "motion after the stop: {after:?}");

    let (status, out) = arm.sigterm_and_wait();
    assert!(status.success(), "{status:?}\n{}", arm_log(&env));
    assert!(stat(&out, "trips") >= 1, "{out}");
    // Functional safety deadline (see the module docs), not a benchmark.
    assert!(
        ms <= KILL_TO_STOP_DEADLINE_MS,
        "SIGKILL → the simulator's stop took {ms:.1} ms > {KILL_TO_STOP_DEADLINE_MS} ms"
    );
}

/// The delays of the backend's "next attempt in N ms" / "reconnecting in N ms" log lines.
fn backoff_delays(log: &str) -> Vec<u64> {
    log.lines()
        .filter_map(|l| {
            l.split("reconnecting in ")
                .nth(1)
                .or_else(|| l.split("next attempt in ").nth(1))
        })
        .filter_map(|r| r.split(" ms").next()?.parse().ok())
        .collect()
}

#[test]
fn a_simulator_restart_reports_disconnected_reconnects_with_backoff_and_waits_for_a_fresh_command()
{
    let _shared = PARALLEL.read().unwrap_or_else(|e| e.into_inner());
    let env = IpcEnv::new("restart");
    let w = ArmWatcher::new(&env);
    let mut sim_a = Sim::start(&env, "sim_a", (0, 0), &[]);
    let ports = (sim_a.tcp, sim_a.udp);
    let mut arm = spawn_arm(&env, &arm_config(&env, &sim_a, "", ""), true);
    let mut daemon_a = env.spawn(
        DAEMON,
        &["--angular", "0", "0", "0"],
        "daemon_a",
        Stdio::null(),
    );
    let moving_x =
        |s: &ArmState| s.mode() == Some(ArmMode::Velocity) && close(s.twist_linear[0], 0.02, 1e-6);
    w.wait_for(START_TIMEOUT, moving_x)
        .unwrap_or_else(|| panic!("the arm never moved\n{}", arm_log(&env)));

    // 1. The simulator dies mid-motion: Disconnected, COMMUNICATION, the last pose kept.
    sim_a.proc.sigkill();
    let (_, lost) = w
        .wait_for(Duration::from_secs(20), |s| {
            s.mode() == Some(ArmMode::Disconnected)
        })
        .unwrap_or_else(|| panic!("never Disconnected\n{}", arm_log(&env)));
    assert!(still(&lost));
    assert_ne!(lost.fault_flags & FaultFlags::COMMUNICATION, 0);
    // The daemon that was moving the arm goes away too: after the reconnect nothing may move.
    daemon_a.sigkill();
    // Reconnect attempts, paced by the doubling backoff (50, 100, 200, 400, 400 ... ms).
    eventually(Duration::from_secs(30), || {
        (arm_log(&env).matches("connect attempt").count() >= 4).then_some(())
    })
    .unwrap_or_else(|| panic!("no reconnect attempts\n{}", arm_log(&env)));
    let states = w.collect(Duration::from_millis(200));
    assert!(
        states
            .iter()
            .all(|s| s.mode() == Some(ArmMode::Disconnected)
                && still(s)
                && s.position == lost.position),
        "not a steady Disconnected"
    );
    let delays = backoff_delays(&arm_log(&env));
    assert!(delays.len() >= 5, "{delays:?}\n{}", arm_log(&env));
    assert_eq!(delays[0], 50, "{delays:?}");
    for p in delays.windows(2) {
        assert_eq!(p[1], (p[0] * 2).min(400), "{delays:?}");
    }

    // 2. The simulator comes back on the same ports: the arm reconnects (new sessions, halted
    //    first) and holds — the pre-disconnect set-point (0.02 m/s x) is not replayed.
    let sim_b = Sim::restart(&env, "sim_b", ports);
    let (_, back) = w
        .wait_for(Duration::from_secs(30), |s| {
            s.mode() != Some(ArmMode::Disconnected)
        })
        .unwrap_or_else(|| panic!("never reconnected\n{}", arm_log(&env)));
    assert_eq!(back.mode(), Some(ArmMode::Holding), "{back:?}");
    assert_eq!(back.fault_flags & FaultFlags::COMMUNICATION, 0, "{back:?}");
    // The "connected … (attempt N)" note reaches the log through the logger thread, so it may
    // land after the state that shows the reconnection: wait for it instead of reading once.
    let log = wait_for_arm_log(&env, Duration::from_secs(5), |l| {
        last_connect_attempt(l) >= 2
    });
    let attempt = last_connect_attempt(&log);
    assert!(attempt >= 2, "reconnected at attempt {attempt}\n{log}");
    let mut probe = sim_b.probe();
    let p0 = pose(&mut probe);
    let states = w.collect(Duration::from_millis(1000));
    assert!(
        states
            .iter()
            .all(|s| still(s) && s.mode() == Some(ArmMode::Holding)),
        "moved without a fresh command"
    );
    assert_eq!(
        pose(&mut probe),
        p0,
        "the simulator moved without a fresh command"
    );
    let ev = sim_b.events();
    assert!(
        ev.iter()
            .any(|e| e.kind == MotionKind::SessionCreated { udp: false }),
        "{ev:?}"
    );
    assert!(
        ev.iter().any(|e| e.kind == MotionKind::Stop),
        "not halted: {ev:?}"
    );
    assert!(!ev.iter().any(|e| e.starts_motion()), "replayed: {ev:?}");

    // 3. A fresh command moves it: daemon B's twist (0.02 m/s along y), never daemon A's.
    let _daemon_b = env.spawn(
        DAEMON,
        &["--linear", "0", "0.02", "0", "--angular", "0", "0", "0"],
        "daemon_b",
        Stdio::null(),
    );
    w.wait_for(START_TIMEOUT, |s| {
        s.mode() == Some(ArmMode::Velocity) && close(s.twist_linear[1], 0.02, 1e-6)
    })
    .unwrap_or_else(|| panic!("daemon B never moved the arm\n{}", arm_log(&env)));
    let first = sim_b
        .events()
        .into_iter()
        .find(|e| e.starts_motion())
        .unwrap();
    assert_eq!(
        first.kind,
        MotionKind::Twist {
            frame: ReferenceFrame::Base,
            linear: [0.0, 0.02, 0.0],
            angular_deg: [0.0; 3]
        }
    );
    w.collect(Duration::from_millis(300));
    let p1 = pose(&mut probe);
    assert!(p1.position[1] > p0.position[1] + 0.002, "{p0:?} → {p1:?}");
    assert!(close(p1.position[0], p0.position[0], 1e-6));

    let (status, out) = arm.sigterm_and_wait();
    eprintln!("{out}");
    assert!(status.success(), "{status:?}\n{}", arm_log(&env));
    assert!(stat(&out, "disconnected_ticks") > 0, "{out}");
    eprintln!("awm-arm's log:\n{}", arm_log(&env));
}

/// Keep-alive is tied to the driver loop: idle, the loop's keep-alives hold the session past
/// its inactivity timeout; hung (SIGSTOP) mid-motion, nothing is sent any more, so the arm's
/// connection inactivity timeout stops the motion by itself and the session expires. Resumed
/// (SIGCONT), the driver finds its session gone, reconnects (halting first) and moves again
/// only with the daemon's fresh commands.
#[test]
fn a_hung_driver_loop_sends_nothing_and_the_arm_times_the_motion_out() {
    let _shared = PARALLEL.read().unwrap_or_else(|e| e.into_inner());
    let env = IpcEnv::new("hang");
    let w = ArmWatcher::new(&env);
    let sim = Sim::start(&env, "sim", (0, 0), &[]);
    let cfg = arm_config(
        &env,
        &sim,
        "",
        // The session timeout is 20 keep-alive intervals: a CI machine once starved the driver
        // (or the simulator) for 800 ms, the session timeout this test had, while idle.
        "session_inactivity_timeout_ms = 2000\nconnection_inactivity_timeout_ms = 400\n\
         keep_alive_interval_ms = 100",
    );
    let mut arm = spawn_arm(&env, &cfg, true);
    w.wait_for(START_TIMEOUT, |s| s.mode() == Some(ArmMode::Idle))
        .unwrap_or_else(|| panic!("the arm never connected\n{}", arm_log(&env)));

    // Idle for two session timeouts: the loop's keep-alives hold the TCP session.
    let states = w.collect(Duration::from_millis(4000));
    assert!(
        states.iter().all(|s| s.mode() == Some(ArmMode::Idle)),
        "not steadily Idle\n{}",
        arm_log(&env)
    );
    let ev = sim.events();
    assert!(
        !ev.iter().any(|e| e.kind == MotionKind::SessionExpired),
        "a session expired while the loop ran: {ev:?}"
    );

    let _d = env.spawn(DAEMON, &[] as &[&str], "daemon", Stdio::null());
    w.wait_for(START_TIMEOUT, moving_default)
        .unwrap_or_else(|| panic!("the arm never moved\n{}", arm_log(&env)));
    arm.signal(libc::SIGSTOP);
    let t_hang = awm_core::MonotonicClock::now().nanos();
    let timeout = eventually(Duration::from_secs(20), || {
        sim.events()
            .into_iter()
            .find(|e| e.t_ns > t_hang && e.kind == MotionKind::ConnectionTimeout)
    })
    .unwrap_or_else(|| panic!("the arm kept moving: {:?}", sim.events()));
    eprintln!(
        "hung driver: the simulator's connection timeout stopped the motion {:.0} ms after \
         SIGSTOP",
        (timeout.t_ns - t_hang) as f64 * 1e-6
    );
    eventually(Duration::from_secs(20), || {
        sim.events()
            .into_iter()
            .find(|e| e.t_ns > t_hang && e.kind == MotionKind::SessionExpired)
    })
    .unwrap_or_else(|| panic!("the session never expired: {:?}", sim.events()));
    // The hung loop sent nothing (no keep-alive thread), so no set-point after the hang but the
    // ones possibly in flight at the SIGSTOP.
    let late: Vec<_> = sim
        .events()
        .into_iter()
        .filter(|e| e.t_ns > timeout.t_ns && matches!(e.kind, MotionKind::Twist { .. }))
        .collect();
    assert!(late.is_empty(), "the hung driver sent {late:?}");

    arm.signal(libc::SIGCONT);
    let (_, resumed) = w
        .wait_for(Duration::from_secs(30), moving_default)
        .unwrap_or_else(|| panic!("never moved again\n{}", arm_log(&env)));
    assert_eq!(resumed.fault_flags & FaultFlags::COMMUNICATION, 0);
    // The link was found lost (INVALID_SESSION; or a timeout, if the SIGSTOP fell inside an
    // RPC whose deadline passed meanwhile) and re-established once.
    let log = arm_log(&env);
    assert!(
        log.contains("INVALID_SESSION") || log.contains("no response within"),
        "{log}"
    );
    assert_eq!(log.matches("connected to 127.0.0.1:").count(), 2, "{log}");
    // After the reconnect: the halt first, then the daemon's fresh twists.
    let ev = sim.events();
    let created = ev
        .iter()
        .rposition(|e| e.kind == MotionKind::SessionCreated { udp: false })
        .unwrap();
    let first_motion = ev[created..]
        .iter()
        .position(|e| e.starts_motion())
        .unwrap();
    assert!(
        ev[created..created + first_motion]
            .iter()
            .any(|e| e.kind == MotionKind::Stop),
        "not halted before moving again: {:?}",
        &ev[created..]
    );
    let (status, out) = arm.sigterm_and_wait();
    assert!(status.success(), "{status:?}\n{}", arm_log(&env));
    eprintln!("{out}");
}

#[test]
fn wrong_credentials_are_a_clear_error() {
    let _shared = PARALLEL.read().unwrap_or_else(|e| e.into_inner());
    let env = IpcEnv::new("creds");
    let sim = Sim::start(&env, "sim", (0, 0), &["--password", "s3cret"]);
    for (extra, want) in [
        ("", "INVALID_PASSWORD"),
        (
            "username = \"operator\"\npassword = \"s3cret\"",
            "USER_NOT_FOUND",
        ),
    ] {
        let cfg = arm_config(&env, &sim, "", extra);
        let out = env
            .command(ARM)
            .args(["--backend", "kortex", "--config"])
            .arg(&cfg)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{err}");
        assert!(err.contains("refused user"), "{err}");
        assert!(err.contains(want), "{err}");
        assert!(
            err.contains("check kortex.username and kortex.password"),
            "{err}"
        );
        assert!(
            err.contains(&format!("127.0.0.1:{}", sim.tcp)),
            "the arm's address: {err}"
        );
        eprintln!(
            "{}",
            err.lines().find(|l| l.contains("Error")).unwrap_or("")
        );
    }
}

/// The real daemon: `awmd` with its bundled configuration (WAV microphone, synthetic camera,
/// bundled models) streams tool-frame twists at 40 Hz; they reach the simulator through
/// `awm-arm` (backend chosen in the config file), converted exactly: m/s as they are, rad/s as
/// deg/s, saturated to the arm's limits.
#[test]
fn awmd_drives_the_sim_through_awm_arm() {
    let _shared = PARALLEL.read().unwrap_or_else(|e| e.into_inner());
    let awmd = bin("awmd");
    let env = IpcEnv::new("awmd");
    let w = ArmWatcher::new(&env);
    let sim = Sim::start(&env, "sim", (0, 0), &[]);
    let mut arm = spawn_arm(
        &env,
        &arm_config(&env, &sim, "backend = \"kortex\"", ""),
        false,
    );
    w.wait_for(START_TIMEOUT, |s| s.mode() == Some(ArmMode::Idle))
        .unwrap_or_else(|| panic!("the arm never connected\n{}", arm_log(&env)));
    let config = root().join("daemon/config/awmd.toml");
    let mut cmd = env.command(&awmd);
    let mut daemon = Proc::new(
        cmd.arg("--config")
            .arg(&config)
            .current_dir(root())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(env.log_path("awmd")).unwrap())
            .spawn()
            .unwrap(),
        "awmd",
    );

    // awmd's commands as the test sees them, and the twists the simulator decoded.
    let mut cmds: Vec<TwistCommand> = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(180);
    let matched = loop {
        cmds.extend(w.commands());
        let tw = twists(&sim.events());
        let matched = tw
            .iter()
            .filter(|t| {
                cmds.iter().any(|c| {
                    let s = twist_to_wire(
                        &Twist {
                            linear: c.linear,
                            angular: c.angular,
                        }
                        .saturated(0.5, awm_kortex::units::deg_to_rad(100.0)),
                    );
                    t.1 == ReferenceFrame::Tool
                        && t.2 == [s.linear_x, s.linear_y, s.linear_z]
                        && t.3 == [s.angular_x, s.angular_y, s.angular_z]
                })
            })
            .count();
        if matched >= 40 {
            break matched;
        }
        assert!(
            daemon.try_wait().is_none(),
            "awmd exited:\n{}",
            env.log("awmd")
        );
        assert!(
            Instant::now() < deadline,
            "{matched} of {} simulator twists matched {} awmd commands\nawmd:\n{}\narm:\n{}",
            tw.len(),
            cmds.len(),
            env.log("awmd"),
            arm_log(&env)
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let nonzero = cmds
        .iter()
        .filter(|c| c.linear.iter().chain(&c.angular).any(|v| *v != 0.0))
        .count();
    eprintln!(
        "{matched} simulator twists equal to awmd commands (converted); {} awmd commands seen, \
         {nonzero} non-zero",
        cmds.len()
    );

    // awmd stops (SIGTERM: zero twists, Stopping): the simulator ends at rest.
    daemon.signal(libc::SIGTERM);
    let (status, _) = daemon.wait_exit(Duration::from_secs(60));
    assert!(status.success(), "awmd: {status:?}\n{}", env.log("awmd"));
    eventually(Duration::from_secs(10), || {
        sim.events().last().filter(|e| e.stops_motion()).map(|_| ())
    })
    .unwrap_or_else(|| {
        panic!(
            "the simulator did not end at rest: {:?}",
            sim.events().last()
        )
    });
    let (status, out) = arm.sigterm_and_wait();
    assert!(status.success(), "{status:?}\n{}", arm_log(&env));
    assert!(stat(&out, "accepted") >= 40, "{out}");
}

/// The hand of the kinesthetic-teaching test (seconds since the arm entered admittance; base
/// frame, m/s and rad/s): 3 s at 2 cm/s along +x, 1.5 s turning 0.1 rad/s about z while sinking
/// 1 cm/s, then 1 cm/s along +y for ever (the hand still pushing when awm-arm is told to stop).
const HAND: &str = "# t_s  vx    vy    vz     wx  wy  wz
0.0    0.02  0     0      0   0   0
3.0    0     0     -0.01  0   0   0.1
4.5    0     0.01  0      0   0   0
";

/// The script's rows as `(linear, angular)`.
const HAND_ROWS: [([f64; 3], [f64; 3]); 3] = [
    ([0.02, 0.0, 0.0], [0.0; 3]),
    ([0.0, 0.0, -0.01], [0.0, 0.0, 0.1]),
    ([0.0, 0.01, 0.0], [0.0; 3]),
];

/// Which of the hand's rows the measured twist is. Tolerance 1e-6: the simulator reports the
/// row's twist exactly, through f32 on the wire (relative 6e-8) and deg/s for the angular part;
/// a wrong frame, unit (57×) or row is off by far more.
fn hand_row(s: &ArmState) -> Option<usize> {
    HAND_ROWS.iter().position(|(v, w)| {
        (0..3)
            .all(|i| close(s.twist_linear[i], v[i], 1e-6) && close(s.twist_angular[i], w[i], 1e-6))
    })
}

/// `awm-kortex-sim --hand FILE` + `awm-arm` with `kortex.admittance = "cartesian"`: ArmState
/// (mode Guided) follows the hand's script, the fake daemon's twists are refused and counted and
/// never reach the arm (no SendTwistCommand at all in the simulator's log), and SIGTERM leaves
/// admittance so the arm holds although the hand still pushes.
#[test]
fn kinesthetic_teaching_follows_the_hand_refuses_twists_and_sigterm_leaves_admittance() {
    let _shared = PARALLEL.read().unwrap_or_else(|e| e.into_inner());
    let env = IpcEnv::new("guided");
    let w = ArmWatcher::new(&env);
    let hand = env.write("hand.csv", HAND);
    let hand_arg = hand.display().to_string();
    let sim = Sim::start(&env, "sim", (0, 0), &["--hand", &hand_arg]);
    let cfg = arm_config(&env, &sim, "", "admittance = \"cartesian\"");
    let mut arm = spawn_arm(&env, &cfg, true);
    let (_, first) = w
        .wait_for(START_TIMEOUT, |s| s.mode() == Some(ArmMode::Guided))
        .unwrap_or_else(|| panic!("the arm never became guided\n{}", arm_log(&env)));
    assert_eq!(first.fault_flags, 0);
    // A daemon streams twists all along: every one is refused.
    let _d = env.spawn(DAEMON, &[] as &[&str], "daemon", Stdio::null());

    // Until the last row: every ArmState is Guided, its twist one of the script's rows, in the
    // script's order.
    // A state at rest (zero twist) is the hand not pushing in that feedback cycle (the cycle
    // that entered admittance, or a hold while a starved session is re-established on a loaded
    // machine); every moving state must be one of the script's rows.
    let mut seen = Vec::new();
    let mut at_rest = 0u32;
    let (_, last_row) = w
        .wait_for(Duration::from_secs(30), |s| {
            assert_eq!(s.mode(), Some(ArmMode::Guided), "{s:?}");
            if s.twist_linear
                .iter()
                .chain(&s.twist_angular)
                .all(|v| *v == 0.0)
            {
                at_rest += 1;
                return false;
            }
            let row = hand_row(s).unwrap_or_else(|| {
                panic!(
                    "measured twist {:?} {:?} is none of the hand's rows",
                    s.twist_linear, s.twist_angular
                )
            });
            if seen.last() != Some(&row) {
                seen.push(row);
            }
            row == 2
        })
        .unwrap_or_else(|| panic!("the hand's last row never showed\n{}", arm_log(&env)));
    assert!(
        seen.windows(2).all(|p| p[0] < p[1]),
        "rows out of order: {seen:?}"
    );
    eprintln!("hand rows seen in ArmState: {seen:?} ({at_rest} states at rest)");

    // Where rows 0 and 1 took the tool, independent of timing: x + 0.02 × 3 = +6 cm, z − 0.01
    // × 1.5 = −1.5 cm, yaw + 0.1 × 1.5 = +0.15 rad, from the simulator's start pose. Each row
    // boundary may be off by one 1 ms integration step (2e-5 m, 1e-4 rad at most).
    let p0 = [0.576, 0.0013, 0.434];
    assert!(
        close(last_row.position[0], p0[0] + 0.06, 1e-4),
        "{:?}",
        last_row.position
    );
    assert!(
        close(last_row.position[2], p0[2] - 0.015, 1e-4),
        "{:?}",
        last_row.position
    );
    let e = quaternion_to_euler_xyz(last_row.orientation);
    assert!(close(e[2], 90f64.to_radians() + 0.15, 2e-4), "{e:?}");
    assert!(
        close(e[0], 90f64.to_radians(), 1e-4) && close(e[1], 0.0, 1e-4),
        "{e:?}"
    );
    // ArmState agrees with the simulator's own feedback (y moves: compare x, z, attitude).
    let mut probe = sim.probe();
    let s = w.collect(Duration::from_millis(100));
    let p = pose(&mut probe);
    let last = s.last().unwrap();
    assert!(
        close(last.position[0], p.position[0], 1e-6)
            && close(last.position[2], p.position[2], 1e-6)
    );
    assert!(
        close(last.position[1], p.position[1], 0.01 * 0.2),
        "{last:?} vs {p:?}"
    );

    // SIGTERM: admittance left (SetAdmittance UNSPECIFIED, then Stop); the hand keeps pushing in
    // the script but the arm holds.
    std::thread::sleep(Duration::from_millis(300));
    let (status, out) = arm.sigterm_and_wait();
    eprintln!("{out}");
    assert!(status.success(), "awm-arm: {status:?}\n{}", arm_log(&env));
    assert!(stat(&out, "guided") > 0, "{out}");
    assert_eq!(stat(&out, "accepted"), 0, "{out}");
    assert_eq!(stat(&out, "still_at_exit"), 1, "{out}");
    let held = pose(&mut probe);
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(
        pose(&mut probe),
        held,
        "the arm moved after leaving admittance"
    );

    let ev = sim.events();
    assert!(
        twists(&ev).is_empty(),
        "twists reached the arm: {:?}",
        twists(&ev)
    );
    let entered = ev
        .iter()
        .position(|e| e.kind == MotionKind::Admittance(1))
        .unwrap_or_else(|| panic!("never entered admittance: {ev:?}"));
    let tail = &ev[entered..];
    let left = tail
        .iter()
        .position(|e| e.kind == MotionKind::Admittance(0))
        .unwrap_or_else(|| panic!("admittance never left: {tail:?}"));
    assert!(
        tail[left..].iter().any(|e| e.kind == MotionKind::Stop),
        "{tail:?}"
    );
    assert!(
        tail.iter().any(|e| e.kind == MotionKind::SessionClosed),
        "{tail:?}"
    );
    let log = arm_log(&env);
    assert!(log.contains("admittance entered"), "{log}");
    assert!(log.contains("left admittance"), "{log}");
}
