//! Teleop mode end to end, real parts: `awmd` with `[control] mode = "teleop"` and
//! `[teleop] device = "spacenav"` pointed at a stand-in spacenavd (a Unix socket in the test's
//! temp dir that this test writes protocol-0 events into: eight native-endian `int32`), the
//! mock arm (`awm-arm --backend mock`), and this process watching the twist commands, the arm
//! state and the telemetry over iceoryx2. Every wait is a generous timeout, never a pass
//! criterion; the stop is counted in streamer cycles (the commands' own timestamps).

use std::io::Write;
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use awm_daemon::config::EMBEDDED_DEFAULT;
use awm_ipc::{ArmState, DaemonState, Frame, Heartbeat, Svc, Telemetry, TwistCommand, services};
use awm_teleop::spacenav::SpnavEvent;
use awm_tests::{IpcEnv, Proc};
use iceoryx2::port::subscriber::Subscriber;

static SERIAL: Mutex<()> = Mutex::new(());

const AWMD: &str = env!("CARGO_BIN_EXE_awmd");
const TIMEOUT: Duration = Duration::from_secs(60);
/// The shipped calibration's limits on vy (m/s, m/s³): the clamp and the jerk of the stop.
const VMAX: f64 = 0.05;
const JMAX: f64 = 10.0;
/// Streamer period, s.
const PERIOD_S: f64 = 0.025;

/// The bundled default in teleop mode with `teleop` as its `[teleop]` table.
fn teleop_config(teleop: &str) -> String {
    let t = EMBEDDED_DEFAULT.replace("period_ms = 50\n", "period_ms = 50\nmode = \"teleop\"\n");
    assert_ne!(
        t, EMBEDDED_DEFAULT,
        "no `period_ms = 50` line in the default"
    );
    format!("{t}\n{teleop}\n")
}

fn spacenav_table(socket: &Path) -> String {
    format!(
        "[teleop]\ndevice = \"spacenav\"\nreopen_backoff_ms = 100\nreopen_backoff_max_ms = 400\n\
         [teleop.spacenav]\nsocket = \"{}\"\n",
        socket.display()
    )
}

fn awmd(env: &IpcEnv, config: &Path) -> Proc {
    env.spawn(
        AWMD,
        &["--config".as_ref(), config.as_os_str()],
        "awmd",
        Stdio::null(),
    )
}

fn speed(c: &TwistCommand) -> f64 {
    c.linear
        .iter()
        .chain(&c.angular)
        .map(|v| v.abs())
        .fold(0.0, f64::max)
}

/// At rest: below 1 µm/s. A stop from the clamp ends at exactly zero; one from the middle of
/// ruckig's acceleration phase can leave a residual of float rounding (printed when seen).
fn at_rest(c: &TwistCommand) -> bool {
    let v = speed(c);
    if v > 0.0 && v < 1e-6 {
        eprintln!("residual after a stop: {:?} {:?}", c.linear, c.angular);
    }
    v < 1e-6
}

/// What the test watches, and the stand-in spacenavd's connection.
struct Rig {
    twist: Subscriber<Svc, TwistCommand, ()>,
    arm: Subscriber<Svc, ArmState, ()>,
    hb: Subscriber<Svc, Heartbeat, ()>,
    telemetry: Subscriber<Svc, Telemetry, ()>,
    teleop: Subscriber<Svc, awm_ipc::TeleopState, ()>,
    cmds: Vec<TwistCommand>,
    teleops: Vec<awm_ipc::TeleopState>,
    states: Vec<ArmState>,
    running: bool,
    telemetry_chunks: u64,
    telemetry_seen: u64,
    /// The puck's deflection, re-sent every 100 ms while set (spacenavd's `repeat-interval`).
    motion: Option<[i32; 6]>,
    next_motion: Instant,
    conn: Option<UnixStream>,
}

impl Rig {
    fn new(env: &IpcEnv) -> (Self, awm_ipc::AwmNode) {
        let node = env.node("teleop-test");
        let rig = Self {
            twist: services::subscriber(&services::twist_cmd(&node).unwrap()).unwrap(),
            arm: services::subscriber(&services::arm_state(&node).unwrap()).unwrap(),
            hb: services::subscriber(&services::heartbeat(&node).unwrap()).unwrap(),
            telemetry: services::subscriber(&services::telemetry(&node).unwrap()).unwrap(),
            teleop: services::subscriber(&services::teleop(&node).unwrap()).unwrap(),
            cmds: Vec::new(),
            teleops: Vec::new(),
            states: Vec::new(),
            running: false,
            telemetry_chunks: 0,
            telemetry_seen: 0,
            motion: None,
            next_motion: Instant::now(),
            conn: None,
        };
        (rig, node)
    }

    fn send(&mut self, e: SpnavEvent) {
        self.conn
            .as_mut()
            .expect("no spacenavd connection")
            .write_all(&e.encode())
            .unwrap();
    }

    /// Receives everything, re-sending the motion when due.
    fn pump(&mut self) {
        if let Some(m) = self.motion
            && Instant::now() >= self.next_motion
        {
            self.send(SpnavEvent::Motion(m, 100));
            self.next_motion = Instant::now() + Duration::from_millis(100);
        }
        while let Some(c) = services::receive(&self.twist).unwrap() {
            self.cmds.push(c);
        }
        while let Some(s) = services::receive(&self.arm).unwrap() {
            self.states.push(s);
        }
        while let Some(t) = services::receive(&self.teleop).unwrap() {
            self.teleops.push(t);
        }
        while let Some(h) = services::receive(&self.hb).unwrap() {
            self.running |= h.state() == Some(DaemonState::Running);
        }
        while let Some(t) = services::receive(&self.telemetry).unwrap() {
            self.telemetry_seen += 1;
            if t.outcome == 0 {
                self.telemetry_chunks += 1;
            }
        }
    }

    /// Pumps until `f` holds, asserting the processes stay alive; panics after [`TIMEOUT`].
    fn until(
        &mut self,
        what: &str,
        env: &IpcEnv,
        procs: &mut [&mut Proc],
        mut f: impl FnMut(&Self) -> bool,
    ) {
        let deadline = Instant::now() + TIMEOUT;
        loop {
            self.pump();
            if f(self) {
                return;
            }
            for (i, p) in procs.iter_mut().enumerate() {
                assert!(
                    p.try_wait().is_none(),
                    "{} exited while waiting for {what}:\nawmd:\n{}\narm:\n{}",
                    ["awmd", "awm-arm"].get(i).unwrap_or(&"?"),
                    env.log("awmd"),
                    env.log("arm")
                );
            }
            assert!(
                Instant::now() < deadline,
                "{what}: not within {TIMEOUT:?}\nawmd:\n{}",
                env.log("awmd")
            );
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// Waits for the first press of label `slot` on awm/teleop; the index of the state that
    /// counts it.
    fn first_press(&mut self, slot: usize, env: &IpcEnv, procs: &mut [&mut Proc]) -> usize {
        self.until("the press on awm/teleop", env, procs, |r| {
            r.teleops.last().is_some_and(|t| t.event_counts[slot] == 1)
        });
        self.teleops
            .iter()
            .position(|t| t.event_counts[slot] == 1)
            .unwrap()
    }

    /// Pumps for `d`.
    fn pump_for(&mut self, d: Duration) {
        let end = Instant::now() + d;
        while Instant::now() < end {
            self.pump();
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}

/// Accepts awmd's connection on the stand-in's socket, asserting awmd stays alive.
fn accept(l: &UnixListener, env: &IpcEnv, d: &mut Proc) -> UnixStream {
    l.set_nonblocking(true).unwrap();
    let deadline = Instant::now() + TIMEOUT;
    loop {
        match l.accept() {
            Ok((s, _)) => {
                s.set_nonblocking(false).unwrap();
                return s;
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
            Err(e) => panic!("accept: {e}"),
        }
        assert!(
            d.try_wait().is_none(),
            "awmd exited before connecting:\n{}",
            env.log("awmd")
        );
        assert!(
            Instant::now() < deadline,
            "awmd did not connect to the stand-in spacenavd:\n{}",
            env.log("awmd")
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn awm_arm() -> Option<PathBuf> {
    let arm = awm_tests::bin_if_built("awm-arm");
    if arm.is_none() {
        awm_tests::skip_or_fail(
            "awm-arm is not built next to the test binary (cargo build -p awm-arm): teleop \
             through the mock arm was NOT tested",
        );
    }
    arm
}

/// The number of streamer cycles from the peak (the last command before the speed first
/// falls) to the first command at rest, for the commands `after` the release.
fn cycles_to_rest(after: &[TwistCommand]) -> Option<usize> {
    let start = after.windows(2).position(|w| speed(&w[1]) < speed(&w[0]))?;
    let zero = after[start..].iter().position(at_rest)?;
    Some(zero)
}

#[test]
fn the_puck_moves_the_mock_arm_through_the_streamer_and_the_deadman_stops_it() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let Some(arm) = awm_arm() else { return };
    let env = IpcEnv::new("teleop");
    let sock = env.dir().join("spnav.sock");
    let listener = UnixListener::bind(&sock).unwrap();
    let cfg = env.write_config("awmd.toml", &teleop_config(&spacenav_table(&sock)));
    let (mut rig, _node) = Rig::new(&env);
    let mut a = env.spawn(&arm, &["--backend", "mock"], "arm", Stdio::null());
    let mut d = awmd(&env, &cfg);
    rig.conn = Some(accept(&listener, &env, &mut d));
    rig.until("heartbeat Running", &env, &mut [&mut d, &mut a], |r| {
        r.running && !r.states.is_empty()
    });

    // Nothing held: zero commands, the arm still.
    rig.pump_for(Duration::from_millis(300));
    assert!(rig.cmds.len() >= 5, "{} commands", rig.cmds.len());
    assert!(rig.cmds.iter().all(|c| speed(c) == 0.0), "moved unasked");
    assert!(rig.cmds.iter().all(|c| c.frame() == Some(Frame::Tool)));
    let start = *rig.states.last().unwrap();

    // The puck pushed fully along its -y with the dead-man (button 0) held: -0.1 m/s from the
    // default mapping, clamped to the calibration's 0.05 m/s on vy; nothing on other axes.
    rig.send(SpnavEvent::Press(0));
    rig.motion = Some([0, -350, 0, 0, 0, 0]);
    rig.cmds.clear();
    rig.until("vy at the clamp", &env, &mut [&mut d, &mut a], |r| {
        r.cmds.iter().any(|c| (c.linear[1] + VMAX).abs() < 1e-6)
    });
    rig.pump_for(Duration::from_millis(500));
    for c in &rig.cmds {
        assert!(c.linear[1] <= 1e-9 && c.linear[1] >= -VMAX - 1e-6, "{c:?}");
        let others = [
            c.linear[0],
            c.linear[2],
            c.angular[0],
            c.angular[1],
            c.angular[2],
        ];
        assert!(others.iter().all(|v| *v == 0.0), "other axes moved: {c:?}");
    }
    // The steps up to the clamp are jerk-limited: no jump to the clamp in one cycle.
    let first = rig.cmds.iter().find(|c| speed(c) > 0.0).unwrap();
    assert!(
        speed(first) < VMAX,
        "a step to {} in one cycle",
        speed(first)
    );
    let moved = *rig.states.last().unwrap();
    let dy = moved.position[1] - start.position[1];
    assert!(dy < -0.01, "the arm did not move along -y: {dy}");
    let dx = (moved.position[0] - start.position[0]).abs();
    let dz = (moved.position[2] - start.position[2]).abs();
    assert!(
        dx < 1e-6 && dz < 1e-6,
        "moved off the axis: dx {dx} dz {dz}"
    );

    // The dead-man released: the commands decay to exactly zero, jerk-limited, within the
    // ruckig stop from the clamp (2·√(v/j) = 141 ms, ⌈/25 ms⌉ + 1 = 7 cycles).
    rig.motion = None;
    rig.send(SpnavEvent::Release(0));
    let n = rig.cmds.len();
    rig.until("zero after the release", &env, &mut [&mut d, &mut a], |r| {
        r.cmds[n..].iter().any(at_rest)
    });
    rig.pump_for(Duration::from_millis(300));
    let after = &rig.cmds[n..];
    let budget = (2.0 * (VMAX / JMAX).sqrt() / PERIOD_S).ceil() as usize + 1;
    let k = cycles_to_rest(after).expect("no stop seen");
    eprintln!("at rest {k} streamer cycles after the peak (budget {budget})");
    assert!(k <= budget, "{k} cycles to rest, more than {budget}");
    let mut prev = f64::INFINITY;
    for c in &after[after
        .windows(2)
        .position(|w| speed(&w[1]) < speed(&w[0]))
        .unwrap()..]
    {
        assert!(
            speed(c) <= prev + 1e-9,
            "speed rose during the stop: {after:?}"
        );
        prev = speed(c);
    }
    assert!(after.last().is_some_and(at_rest));

    // The stand-in spacenavd goes away (socket closed, nobody listening): zero, awmd keeps
    // running and tries to reopen; a new spacenavd on the same path is picked up.
    rig.send(SpnavEvent::Press(0));
    rig.motion = Some([0, -350, 0, 0, 0, 0]);
    let n = rig.cmds.len();
    rig.until("moving again", &env, &mut [&mut d, &mut a], |r| {
        r.cmds[n..].iter().any(|c| speed(c) > 0.02)
    });
    rig.motion = None;
    drop(rig.conn.take());
    drop(listener);
    std::fs::remove_file(&sock).unwrap();
    let n = rig.cmds.len();
    rig.until(
        "zero after the device vanished",
        &env,
        &mut [&mut d, &mut a],
        |r| r.cmds[n..].iter().any(at_rest),
    );
    rig.pump_for(Duration::from_millis(1000));
    let after = &rig.cmds[n..];
    assert!(
        cycles_to_rest(after).is_some_and(|k| k <= budget),
        "{after:?}"
    );
    assert!(after.last().is_some_and(at_rest));
    assert!(d.try_wait().is_none(), "awmd died:\n{}", env.log("awmd"));
    let log = env.log("awmd");
    assert!(log.contains("teleop device failed"), "{log}");
    assert!(log.contains("teleop device reopen failed"), "{log}");
    assert!(rig.running, "no Running heartbeat");
    let listener = UnixListener::bind(&sock).unwrap();
    let conn = accept(&listener, &env, &mut d);
    rig.conn = Some(conn);
    env.wait_log("awmd", &mut d, 0, "teleop device reopened", TIMEOUT);
    rig.send(SpnavEvent::Press(0));
    rig.motion = Some([0, -350, 0, 0, 0, 0]);
    let n = rig.cmds.len();
    rig.until(
        "moving after the reopen",
        &env,
        &mut [&mut d, &mut a],
        |r| r.cmds[n..].iter().any(|c| speed(c) > 0.02),
    );
    rig.motion = None;
    rig.send(SpnavEvent::Release(0));

    // A status line in teleop mode; no inference ran and no chunk was ever handed over.
    let status = |log: &str| {
        log.lines()
            .rfind(|l| l.contains("status:") && l.contains("teleop_opens=2"))
            .map(str::to_owned)
    };
    let deadline = Instant::now() + TIMEOUT;
    let line = loop {
        rig.pump();
        if let Some(l) = status(&env.log("awmd")) {
            break l;
        }
        assert!(
            Instant::now() < deadline,
            "no status line:\n{}",
            env.log("awmd")
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    eprintln!("{line}");
    for want in [
        "mode=teleop",
        " ok=0 ",
        "chunks_rejected=0",
        "teleop_errors=1",
    ] {
        assert!(line.contains(want), "{want} not in {line}");
    }
    assert!(!line.contains("teleop_engaged_cycles=0 "), "{line}");
    assert_eq!(
        rig.telemetry_chunks, 0,
        "a telemetry message reported a chunk"
    );

    d.signal(libc::SIGTERM);
    let st = d.wait_timeout(TIMEOUT, || rig.pump());
    a.signal(libc::SIGTERM);
    let _ = a.wait_timeout(TIMEOUT, || {});
    assert!(st.success(), "awmd exit {st:?}:\n{}", env.log("awmd"));
    // The stop's zero commands.
    assert!(rig.cmds.last().is_some_and(|c| speed(c) == 0.0));
}

#[test]
fn teleop_start_up_errors_name_the_file_and_the_field_or_the_device() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let env = IpcEnv::new("teleop-bad");
    // Teleop mode without a [teleop] table.
    let cfg = env.write_config("no-table.toml", &teleop_config(""));
    let mut d = awmd(&env, &cfg);
    let (st, _) = d.wait_exit(TIMEOUT);
    let log = env.log("awmd");
    assert!(!st.success(), "{log}");
    assert!(
        log.contains("no-table.toml") && log.contains("`teleop`"),
        "the error names neither the file nor the field:\n{log}"
    );
    // A spacenavd socket nobody listens on: the start-up fails naming it.
    let gone = env.dir().join("nobody.sock");
    let cfg = env.write_config("no-daemon.toml", &teleop_config(&spacenav_table(&gone)));
    let mut d = awmd(&env, &cfg);
    let (st, _) = d.wait_exit(TIMEOUT);
    let log = env.log("awmd");
    assert!(!st.success(), "{log}");
    assert!(
        log.contains("teleop device") && log.contains("nobody.sock"),
        "the error does not name the device:\n{log}"
    );
}

/// `[teleop.mapping]` with every label on its own spacenavd button (1 start, 2 stop, 3 success,
/// 4 failure, 5 quit), staleness off, vy from the puck's y at the default 0.1 m/s.
fn labelled_table(socket: &Path) -> String {
    format!(
        "{}[teleop.mapping]\nmax_linear = 0.1\nmax_angular = 0.5\ndeadman = 0\nstart = 1\n\
         stop = 2\nsuccess = 3\nfailure = 4\nquit = 5\nstale_after_ms = 0\n\
         [teleop.mapping.vy]\nsource = 1\nscale = 0.1\ndead_band = 0.1\n",
        spacenav_table(socket)
    )
}

#[test]
fn awm_teleop_carries_the_device_twist_and_every_label_event_once() {
    use awm_ipc::{TELEOP_EVENTS, TeleopDevice, TeleopState, teleop_event};
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let env = IpcEnv::new("teleop-pub");
    let sock = env.dir().join("spnav.sock");
    let listener = UnixListener::bind(&sock).unwrap();
    let cfg = env.write_config("awmd.toml", &teleop_config(&labelled_table(&sock)));
    let node = env.node("teleop-sub");
    let sub = services::subscriber(&services::teleop(&node).unwrap()).unwrap();
    let mut d = awmd(&env, &cfg);
    let mut conn = accept(&listener, &env, &mut d);
    let mut seen: Vec<TeleopState> = Vec::new();
    let until = |what: &str,
                 d: &mut Proc,
                 seen: &mut Vec<TeleopState>,
                 f: &dyn Fn(&[TeleopState]) -> bool| {
        let deadline = Instant::now() + TIMEOUT;
        loop {
            while let Some(m) = services::receive(&sub).expect("an invalid TeleopState") {
                seen.push(m);
            }
            if f(seen) {
                return;
            }
            assert!(
                d.try_wait().is_none(),
                "awmd exited ({what}):\n{}",
                env.log("awmd")
            );
            assert!(
                Instant::now() < deadline,
                "{what} within {TIMEOUT:?}:\n{}",
                env.log("awmd")
            );
            std::thread::sleep(Duration::from_millis(1));
        }
    };
    until("the first polls", &mut d, &mut seen, &|s| s.len() >= 5);
    assert!(
        seen.iter()
            .all(|m| m.device() == Some(TeleopDevice::Spacenav))
    );
    assert!(
        seen.iter()
            .all(|m| !m.deadman() && m.linear == [0.0; 3] && m.events == 0)
    );

    // Dead-man held, the puck fully along -y: the device's -0.1 m/s, before the streamer's
    // 0.05 m/s clamp (the executed command is awm/twist_cmd's business, not this service's).
    let send = |c: &mut UnixStream, e: SpnavEvent| c.write_all(&e.encode()).unwrap();
    send(&mut conn, SpnavEvent::Press(0));
    send(&mut conn, SpnavEvent::Motion([0, -350, 0, 0, 0, 0], 100));
    until("the twist", &mut d, &mut seen, &|s| {
        s.last().is_some_and(|m| m.deadman() && m.linear[1] < -0.09)
    });
    let m = *seen.last().unwrap();
    assert!((m.linear[1] + 0.1).abs() < 1e-9, "{m:?}");
    assert_eq!([m.linear[0], m.linear[2]], [0.0, 0.0]);
    assert_eq!(m.angular, [0.0; 3]);
    assert!(!m.stale() && !m.failed());
    send(&mut conn, SpnavEvent::Release(0));
    until("the dead-man released", &mut d, &mut seen, &|s| {
        s.last()
            .is_some_and(|m| !m.deadman() && m.linear == [0.0; 3])
    });

    // Each label button pressed and released once (success twice), with polls in between.
    let n0 = seen.len();
    for (button, times) in [(1, 1), (2, 1), (3, 2), (4, 1), (5, 1)] {
        for _ in 0..times {
            send(&mut conn, SpnavEvent::Press(button));
            send(&mut conn, SpnavEvent::Release(button));
            let before = seen.last().unwrap().header.sequence;
            until("a few polls", &mut d, &mut seen, &|s| {
                s.last().is_some_and(|m| m.header.sequence >= before + 3)
            });
        }
    }
    let want: [u64; TELEOP_EVENTS] = {
        let mut w = [1; TELEOP_EVENTS];
        w[teleop_event::SUCCESS] = 2;
        w
    };
    until("every count", &mut d, &mut seen, &|s| {
        s.last().is_some_and(|m| m.event_counts == want)
    });
    let after = &seen[n0..];
    // No sample was missed (contiguous sequence), and each press shows exactly once: one
    // sample with its bit, the count rising by one there and nowhere else.
    for w in seen.windows(2) {
        assert_eq!(
            w[1].header.sequence,
            w[0].header.sequence + 1,
            "a missed poll"
        );
        for slot in 0..TELEOP_EVENTS {
            let rise = w[1].event_counts[slot] - w[0].event_counts[slot];
            assert_eq!(
                rise,
                u64::from(w[1].has_event(slot)),
                "slot {slot}: {:?}",
                w[1]
            );
        }
    }
    for (slot, n) in want.iter().enumerate() {
        let bits = after.iter().filter(|m| m.has_event(slot)).count() as u64;
        assert_eq!(bits, *n, "slot {slot}");
    }
    assert_eq!(seen[0].event_counts, [0; TELEOP_EVENTS]);
    d.signal(libc::SIGTERM);
    let st = d.wait_timeout(TIMEOUT, || {});
    assert!(st.success(), "awmd exit {st:?}:\n{}", env.log("awmd"));
    // Every status line (one a second, if any came) counts no failed send.
    for l in env
        .log("awmd")
        .lines()
        .filter(|l| l.contains("teleop_publish_errors="))
    {
        assert!(
            l.contains("teleop_publish_errors=0 ") || l.ends_with("teleop_publish_errors=0"),
            "{l}"
        );
    }
}

#[test]
fn a_lagged_episode_executes_the_device_twist_late_and_never_replays_across_the_deadman() {
    const LAG_MS: u64 = 400;
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let Some(arm) = awm_arm() else { return };
    let env = IpcEnv::new("teleop-lag");
    let sock = env.dir().join("spnav.sock");
    let listener = UnixListener::bind(&sock).unwrap();
    let table = format!(
        "{}[teleop.lag]\nepisode_fraction = 1.0\nmin_ms = {LAG_MS}\nmax_ms = {LAG_MS}\n",
        labelled_table(&sock)
    );
    let cfg = env.write_config("awmd.toml", &teleop_config(&table));
    let (mut rig, _node) = Rig::new(&env);
    let mut a = env.spawn(&arm, &["--backend", "mock"], "arm", Stdio::null());
    let mut d = awmd(&env, &cfg);
    rig.conn = Some(accept(&listener, &env, &mut d));
    rig.until("heartbeat Running", &env, &mut [&mut d, &mut a], |r| {
        r.running && !r.states.is_empty() && !r.teleops.is_empty()
    });
    assert!(
        rig.teleops.iter().all(|t| t.lag_ms == 0),
        "lagged before a start"
    );

    // Start (button 1): this episode is lagged (fraction 1), every poll from the start press on
    // says so.
    rig.send(SpnavEvent::Press(1));
    rig.send(SpnavEvent::Release(1));
    let started = rig.first_press(0, &env, &mut [&mut d, &mut a]);
    assert!(rig.teleops[..started].iter().all(|t| t.lag_ms == 0));

    // Dead-man and the puck along -y: awm/teleop carries the device's -0.1 m/s at once; the
    // streamer is given it LAG_MS later, so no command moves before the device's first non-zero
    // poll plus the lag (its cell holds the twist of that long ago).
    rig.send(SpnavEvent::Press(0));
    rig.motion = Some([0, -350, 0, 0, 0, 0]);
    rig.cmds.clear();
    rig.until("vy at the clamp", &env, &mut [&mut d, &mut a], |r| {
        r.cmds.iter().any(|c| (c.linear[1] + VMAX).abs() < 1e-6)
    });
    let t_dev = rig
        .teleops
        .iter()
        .find(|t| t.deadman() && t.linear[1] < -0.09)
        .expect("the device's twist on awm/teleop")
        .header
        .timestamp_ns;
    let t_exec = rig
        .cmds
        .iter()
        .find(|c| speed(c) > 0.0)
        .unwrap()
        .header
        .timestamp_ns;
    eprintln!(
        "device twist at {t_dev} ns, first executed motion {:.1} ms later (lag {LAG_MS} ms)",
        (t_exec - t_dev) as f64 / 1e6
    );
    assert!(
        t_exec >= t_dev + LAG_MS * 1_000_000,
        "moved {:.1} ms after the device, before the {LAG_MS} ms lag",
        (t_exec - t_dev) as f64 / 1e6
    );
    assert!(
        rig.teleops[started..]
            .iter()
            .all(|t| t.lag_ms == LAG_MS as u32),
        "a poll of the lagged episode without its lag"
    );

    // The dead-man released for less than the lag, the puck centred, the dead-man held again:
    // the arm comes to rest and stays there. Nothing from before the release is replayed (a
    // plain delay line would resume -y for the rest of the lag after the second press).
    rig.motion = None;
    rig.send(SpnavEvent::Release(0));
    rig.send(SpnavEvent::Motion([0; 6], 100));
    let n = rig.cmds.len();
    rig.until("zero after the release", &env, &mut [&mut d, &mut a], |r| {
        r.cmds[n..].iter().any(at_rest)
    });
    rig.send(SpnavEvent::Press(0));
    let rest = rig.cmds.len();
    rig.pump_for(Duration::from_millis(2 * LAG_MS));
    assert!(
        rig.cmds.len() > rest + 10,
        "{} commands",
        rig.cmds.len() - rest
    );
    assert!(
        rig.cmds[rest..].iter().all(at_rest),
        "moved after the dead-man was pressed again: {:?}",
        rig.cmds[rest..].iter().find(|c| !at_rest(c))
    );

    // Stop (button 2): the lag ends with the episode.
    rig.send(SpnavEvent::Release(0));
    rig.send(SpnavEvent::Press(2));
    rig.send(SpnavEvent::Release(2));
    let stopped = rig.first_press(1, &env, &mut [&mut d, &mut a]);
    rig.pump_for(Duration::from_millis(100));
    assert!(rig.teleops[stopped..].iter().all(|t| t.lag_ms == 0));
    assert!(d.try_wait().is_none(), "awmd died:\n{}", env.log("awmd"));
    assert!(
        env.log("awmd").contains("teleop lag injection"),
        "{}",
        env.log("awmd")
    );
    d.signal(libc::SIGTERM);
    let st = d.wait_timeout(TIMEOUT, || rig.pump());
    a.signal(libc::SIGTERM);
    let _ = a.wait_timeout(TIMEOUT, || {});
    assert!(st.success(), "awmd exit {st:?}:\n{}", env.log("awmd"));
}
