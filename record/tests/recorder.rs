//! `awm record` end to end, real processes: `awm record --config` starts `awmd` in teleop mode
//! (the bundled config with a small synthetic camera, the bundled WAV as the microphone and a
//! `[teleop]` table pointed at a stand-in spacenavd: a Unix socket this test writes protocol-0
//! events into), `awm-arm` drives `awm-kortex-sim` (or the mock arm), and the test presses the
//! buttons: start, stop, success, failure, the dead-man and the puck. The dataset is then read
//! back and checked against what awmd published (the test subscribes to `awm/teleop` and
//! `awm/twist_cmd` itself), the WAV, the synthetic pattern, `check` and LeRobot's reader.
//! Every wait is a generous timeout, never a pass criterion; no timing is asserted.

use awm_teleop::spacenav::SpnavEvent;
use std::collections::HashSet;
use std::fs::File;
use std::io::{BufRead as _, Write as _};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use awm_ipc::{Svc, TeleopState, TwistCommand, services};
use awm_record::{DatasetReader, Label, check, decode_png};
use awm_tests::{IpcEnv, Proc, bin, root, skip_or_fail};
use iceoryx2::port::subscriber::Subscriber;
use serde_json::json;

static SERIAL: Mutex<()> = Mutex::new(());
const TIMEOUT: Duration = Duration::from_secs(60);
const WAV: &str = "audio/tests/golden/chirp_200_4000_2s.f32.wav";
const CAMERA_DEFAULT: &str = "source = \"synthetic\"\nwidth = 640\nheight = 480\nfps = 30.0";
const CAMERA_SMALL: &str = "source = \"synthetic\"\nwidth = 160\nheight = 120\nfps = 30.0";
/// Buttons of the stand-in SpaceMouse (`labelled_table`).
const DEADMAN: i32 = 0;
const START: i32 = 1;
const STOP: i32 = 2;
const SUCCESS: i32 = 3;
const FAILURE: i32 = 4;

/// The workspace's binaries, current (`awm_tests::bin` builds the workspace once if needed, as
/// `cargo test --workspace` has already done).
fn bins(names: &[&str]) -> Vec<PathBuf> {
    names.iter().map(|n| bin(n)).collect()
}

/// The bundled awmd config (policy mode: `awm record` switches it to teleop), a 160×120 camera,
/// a `[teleop]` table on `socket` with each label on its own button.
fn awmd_config(env: &IpcEnv, socket: &Path) -> PathBuf {
    let text = std::fs::read_to_string(root().join("daemon/config/awmd.toml")).unwrap();
    assert!(
        text.contains(CAMERA_DEFAULT),
        "the bundled camera table changed"
    );
    let text = text.replace(CAMERA_DEFAULT, CAMERA_SMALL);
    let teleop = format!(
        "[teleop]\ndevice = \"spacenav\"\nreopen_backoff_ms = 100\nreopen_backoff_max_ms = 200\n\
         [teleop.spacenav]\nsocket = \"{}\"\n\
         [teleop.mapping]\nmax_linear = 0.1\nmax_angular = 0.5\ndeadman = {DEADMAN}\n\
         start = {START}\nstop = {STOP}\nsuccess = {SUCCESS}\nfailure = {FAILURE}\nquit = 5\n\
         stale_after_ms = 0\n[teleop.mapping.vy]\nsource = 1\nscale = 0.1\ndead_band = 0.1\n",
        socket.display()
    );
    env.write_config("awmd.toml", &format!("{text}\n{teleop}"))
}

/// spacenavd's protocol-0 event (awm-teleop's own encoder): kind 0 motion (100 ms period),
/// 1 press, 2 release of button `a`.
fn encode(kind: i32, a: i32, motion: [i32; 6]) -> [u8; 32] {
    match kind {
        0 => SpnavEvent::Motion(motion, 100),
        1 => SpnavEvent::Press(a),
        _ => SpnavEvent::Release(a),
    }
    .encode()
}

/// The test's side: the stand-in spacenavd's connection, the processes, and what awmd published.
struct Rig {
    env: IpcEnv,
    conn: Option<UnixStream>,
    teleop: Subscriber<Svc, TeleopState, ()>,
    twist: Subscriber<Svc, TwistCommand, ()>,
    _node: awm_ipc::AwmNode,
    /// Every twist awmd's teleop thread published (f32 bits, as the dataset stores them).
    teleop_twists: HashSet<[u32; 6]>,
    executed: HashSet<[u32; 6]>,
    /// The puck held along -y, re-sent every 100 ms while set.
    motion: bool,
    next_motion: Instant,
    rec: Option<Proc>,
    stdout: PathBuf,
}

fn bits(lin: [f64; 3], ang: [f64; 3]) -> [u32; 6] {
    let mut b = [0; 6];
    for i in 0..3 {
        b[i] = (lin[i] as f32).to_bits();
        b[3 + i] = (ang[i] as f32).to_bits();
    }
    b
}

impl Rig {
    fn new(env: IpcEnv) -> Self {
        let node = env.node("record-test");
        let teleop = services::subscriber(&services::teleop(&node).unwrap()).unwrap();
        let twist = services::subscriber(&services::twist_cmd(&node).unwrap()).unwrap();
        let stdout = env.dir().join("rec.stdout");
        let mut executed = HashSet::new();
        executed.insert([0f32.to_bits(); 6]);
        Self {
            env,
            conn: None,
            teleop,
            twist,
            _node: node,
            teleop_twists: HashSet::new(),
            executed,
            motion: false,
            next_motion: Instant::now(),
            rec: None,
            stdout,
        }
    }

    /// Starts `awm record` (stdout into a file, stderr with awmd's log into rec.log).
    fn record(&mut self, awm: &Path, config: &Path, out: &Path) {
        self.record_with(awm, &["--config".as_ref(), config.as_os_str()], out);
    }

    /// `awm record ARGS --out OUT --task … --label-grace-s 1`.
    fn record_with(&mut self, awm: &Path, args: &[&std::ffi::OsStr], out: &Path) {
        let mut cmd = self.env.command(awm);
        cmd.arg("record").args(args).arg("--out").arg(out).args([
            "--task",
            "fill the bottle",
            "--label-grace-s",
            "1",
        ]);
        let stdout = Stdio::from(File::create(&self.stdout).unwrap());
        self.rec = Some(self.env.spawn_command(cmd, "rec", stdout));
    }

    fn out(&self) -> String {
        std::fs::read_to_string(&self.stdout).unwrap_or_default()
    }

    fn pump(&mut self) {
        if self.motion && Instant::now() >= self.next_motion {
            self.send(0, 0, [0, -350, 0, 0, 0, 0]);
            self.next_motion = Instant::now() + Duration::from_millis(100);
        }
        while let Some(t) = services::receive(&self.teleop).unwrap() {
            self.teleop_twists.insert(bits(t.linear, t.angular));
        }
        while let Some(c) = services::receive(&self.twist).unwrap() {
            self.executed.insert(bits(c.linear, c.angular));
        }
    }

    fn pump_for(&mut self, d: Duration) {
        let end = Instant::now() + d;
        while Instant::now() < end {
            self.pump();
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    fn send(&mut self, kind: i32, a: i32, motion: [i32; 6]) {
        if let Some(c) = self.conn.as_mut() {
            c.write_all(&encode(kind, a, motion)).unwrap();
        }
    }

    fn press(&mut self, button: i32) {
        self.send(1, button, [0; 6]);
        self.send(2, button, [0; 6]);
        self.pump_for(Duration::from_millis(50));
    }

    fn hold(&mut self, on: bool) {
        self.send(if on { 1 } else { 2 }, DEADMAN, [0; 6]);
        self.motion = on;
        if !on {
            self.send(0, 0, [0; 6]);
        }
    }

    /// Pumps until the recorder's stdout has `what`, asserting it stays alive.
    fn wait_out(&mut self, what: &str) {
        let deadline = Instant::now() + TIMEOUT;
        loop {
            self.pump();
            if self.out().contains(what) {
                return;
            }
            let rec = self.rec.as_mut().unwrap();
            assert!(
                rec.try_wait().is_none(),
                "awm record exited waiting for {what:?}:\n{}\n{}",
                self.out(),
                self.env.log("rec")
            );
            assert!(
                Instant::now() < deadline,
                "no {what:?} within {TIMEOUT:?}:\n{}\n{}",
                self.out(),
                self.env.log("rec")
            );
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Waits until the recorder runs, awmd's heartbeat is Running (the arm driver executes
    /// commands only then) and its teleop thread publishes.
    fn wait_ready(&mut self) {
        self.wait_out("awm record: recording into");
        let deadline = Instant::now() + TIMEOUT;
        while self.teleop_twists.is_empty() || !self.env.log("rec").contains("heartbeat Running") {
            assert!(
                Instant::now() < deadline,
                "awmd not ready:\n{}",
                self.env.log("rec")
            );
            self.pump_for(Duration::from_millis(10));
        }
    }

    /// Accepts awmd's connection to the stand-in spacenavd, then waits until its teleop thread
    /// publishes.
    fn accept(&mut self, l: &UnixListener) {
        l.set_nonblocking(true).unwrap();
        let deadline = Instant::now() + TIMEOUT;
        let conn = loop {
            match l.accept() {
                Ok((s, _)) => break s,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
                Err(e) => panic!("accept: {e}"),
            }
            let rec = self.rec.as_mut().unwrap();
            assert!(
                rec.try_wait().is_none(),
                "awm record exited before awmd connected:\n{}\n{}",
                self.out(),
                self.env.log("rec")
            );
            assert!(
                Instant::now() < deadline,
                "awmd did not connect:\n{}",
                self.env.log("rec")
            );
            std::thread::sleep(Duration::from_millis(5));
        };
        conn.set_nonblocking(false).unwrap();
        self.conn = Some(conn);
    }

    /// One episode: start, `moving` with the dead-man and the puck, then `end` (a button).
    fn episode(&mut self, moving: Duration, label_before_stop: Option<i32>) {
        self.press(START);
        self.hold(true);
        self.pump_for(moving);
        self.hold(false);
        if let Some(b) = label_before_stop {
            self.press(b);
        }
        self.pump_for(Duration::from_millis(100));
        self.press(STOP);
    }
}

/// A running `awm-kortex-sim` (free ports, read from its first stdout line) and `awm-arm`
/// driving it.
fn kortex_arm(env: &IpcEnv, sim_exe: &Path, arm_exe: &Path) -> (Proc, Proc) {
    let mut sim = env.spawn(
        sim_exe,
        &["--tcp-port", "0", "--udp-port", "0"],
        "sim",
        Stdio::piped(),
    );
    let out = sim.child_mut().stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut r = std::io::BufReader::new(out);
        let mut line = String::new();
        let _ = r.read_line(&mut line);
        let _ = tx.send(line);
        // Keep reading so that the simulator never blocks on a full pipe.
        let mut sink = String::new();
        while r.read_line(&mut sink).is_ok_and(|n| n > 0) {
            sink.clear();
        }
    });
    let line = rx.recv_timeout(TIMEOUT).unwrap_or_default();
    let port = |key: &str| -> u16 {
        line.split_whitespace()
            .find_map(|w| w.strip_prefix(key))
            .and_then(|a| a.parse::<std::net::SocketAddr>().ok())
            .map(|a| a.port())
            .unwrap_or_else(|| panic!("awm-kortex-sim did not start: {line:?}"))
    };
    let cfg = env.write(
        "arm.toml",
        &format!(
            "[driver]\nloop_rate_hz = 200\nstreamer_period_ms = 25\nheartbeat_timeout_ms = 60\n\
             [kortex]\naddress = \"127.0.0.1\"\ntcp_port = {}\nudp_port = {}\n\
             rpc_timeout_ms = 1000\nconnect_timeout_ms = 1000\nreconnect_backoff_min_ms = 50\n\
             reconnect_backoff_max_ms = 400\n",
            port("tcp="),
            port("udp=")
        ),
    );
    let arm = env.spawn(
        arm_exe,
        &[
            "--config".as_ref(),
            cfg.as_os_str(),
            "--backend".as_ref(),
            "kortex".as_ref(),
        ],
        "arm",
        Stdio::null(),
    );
    (sim, arm)
}

fn num(line: &str, key: &str) -> u64 {
    line.split_whitespace()
        .find_map(|kv| kv.strip_prefix(&format!("{key}=")))
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no {key} in {line}"))
}

/// Every recorded WAV sample equals the bundled WAV's (looped) at the place the episode's gaps
/// put it: the first 64 are searched in the file, the rest follow, skipping each gap's missing
/// samples.
fn audio_matches_the_wav(rd: &DatasetReader, e: u64) {
    let src: Vec<f32> = hound::WavReader::open(root().join(WAV))
        .unwrap()
        .into_samples::<f32>()
        .map(Result::unwrap)
        .collect();
    let n = src.len();
    let meta = &rd.episodes()[e as usize];
    let a = meta.audio.as_ref().expect("no audio in the episode");
    let got = rd.read_audio(e).unwrap().samples;
    assert!(got.len() > 1000, "episode {e}: {} samples", got.len());
    assert_eq!(got.len() as u64, a.frames);
    let off = (0..n)
        .find(|&o| (0..64).all(|k| src[(o + k) % n].to_bits() == got[k].to_bits()))
        .unwrap_or_else(|| panic!("episode {e}: the first samples are not in the WAV"));
    let mut skipped = 0u64;
    let mut gaps = a.gaps.iter().peekable();
    for (k, x) in got.iter().enumerate() {
        while gaps.peek().is_some_and(|g| g.at == k as u64) {
            skipped += gaps.next().unwrap().missing;
        }
        let want = src[(off + k + skipped as usize) % n];
        assert_eq!(
            x.to_bits(),
            want.to_bits(),
            "episode {e}: WAV sample {k} (after {skipped} missing)"
        );
    }
}

/// Every frame's image is the synthetic pattern of the index it carries, frames in order.
fn images_are_the_pattern(rd: &DatasetReader, e: u64) {
    let mut prev = None;
    let mut want = Vec::new();
    for f in rd.read_frames(e, true).unwrap() {
        let (w, h, px) = decode_png(f.image_png.as_ref().unwrap()).unwrap();
        assert_eq!((w, h), (160, 120));
        let index = awm_camera::source::synthetic::decode_index(&px).unwrap();
        want.resize(px.len(), 0);
        awm_camera::source::synthetic::render(u64::from(index), w, h, &mut want).unwrap();
        assert!(
            want == px,
            "episode {e} frame {}: not the pattern",
            f.frame_index
        );
        if let Some(p) = prev {
            assert!(index >= p, "episode {e}: camera frames out of order");
        }
        prev = Some(index);
    }
}

/// LeRobot's `LeRobotDataset` opens `dir` and finds the first and last frame of each episode as
/// the Rust reader reads them (record/python/check_lerobot.py).
fn lerobot_opens(dir: &Path) {
    let python = std::env::var_os("AWM_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| root().join(".venv/bin/python"));
    let ok = python.exists()
        && Command::new(&python)
            .args(["-c", "import lerobot.datasets.lerobot_dataset"])
            .output()
            .is_ok_and(|o| o.status.success());
    if !ok {
        skip_or_fail(format!(
            "{} cannot import lerobot (run scripts/setup-python): LeRobot's reading of a \
             dataset awm record wrote was NOT tested",
            python.display()
        ));
        return;
    }
    let rd = DatasetReader::open(dir).unwrap();
    let mut frames = Vec::new();
    let mut lengths = Vec::new();
    for ep in rd.episodes() {
        lengths.push(ep.length);
        let recs = rd.read_frames(ep.episode_index, true).unwrap();
        for f in [recs.first().unwrap(), recs.last().unwrap()] {
            let (_, _, img) = decode_png(f.image_png.as_ref().unwrap()).unwrap();
            frames.push(json!({
                "index": f.index, "episode_index": f.episode_index,
                "frame_index": f.frame_index, "timestamp": f.timestamp, "task": ep.tasks[0],
                "state": f.state, "action": f.action,
                "image_rgb_sum": img.iter().map(|&b| u64::from(b)).sum::<u64>(),
                "image_first_pixel": [img[0], img[1], img[2]],
                "awm.monotonic_ns": f.monotonic_ns, "awm.arm_mode": f.arm_mode,
            }));
        }
    }
    let info = rd.info();
    let expected = json!({
        "fps": info.fps, "width": 160, "height": 120,
        "total_frames": lengths.iter().sum::<u64>(), "total_episodes": lengths.len(),
        "lengths": lengths, "tasks": rd.tasks(), "frames": frames,
    });
    let tmp = tempfile::tempdir().unwrap();
    let exp = tmp.path().join("expected.json");
    std::fs::write(&exp, serde_json::to_vec(&expected).unwrap()).unwrap();
    let out = Command::new(&python)
        .arg(root().join("record/python/check_lerobot.py"))
        .arg(dir)
        .arg(&exp)
        .env("HF_HOME", tmp.path().join("hf"))
        .env("HF_HUB_OFFLINE", "1")
        .env("HF_DATASETS_OFFLINE", "1")
        .output()
        .unwrap();
    let (o, e) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "check_lerobot.py failed:\n{o}\n{e}");
    assert!(o.contains("lerobot check:"), "{o}\n{e}");
}

#[test]
fn awm_record_writes_labelled_episodes_from_awmd_in_teleop_mode() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let b = bins(&["awm", "awmd", "awm-arm", "awm-kortex-sim"]);
    let env = IpcEnv::new("record");
    let sock = env.dir().join("spnav.sock");
    let listener = UnixListener::bind(&sock).unwrap();
    let cfg = awmd_config(&env, &sock);
    let out = env.dir().join("dataset");
    let (_sim, _arm) = kortex_arm(&env, &b[3], &b[2]);
    let mut rig = Rig::new(env);
    rig.record(&b[0], &cfg, &out);
    rig.accept(&listener);
    rig.wait_ready();

    // 0: success pressed during the episode.
    rig.episode(Duration::from_millis(800), Some(SUCCESS));
    rig.wait_out("awm record: episode 0:");
    // 1: failure pressed right after the stop (within the grace).
    rig.episode(Duration::from_millis(400), None);
    rig.press(FAILURE);
    rig.wait_out("awm record: episode 1:");
    // 2: no label.
    rig.episode(Duration::from_millis(400), None);
    rig.wait_out("awm record: episode 2:");
    // 3: the recorder stopped (SIGSTOP) for 2 s mid-episode: it loses samples, awmd nothing.
    let status_before = rig.env.log("rec").len();
    rig.press(START);
    rig.hold(true);
    rig.pump_for(Duration::from_millis(300));
    let pid = rig.rec.as_ref().unwrap().pid();
    // SAFETY: kill(2) on our own child.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGSTOP) }, 0);
    rig.pump_for(Duration::from_secs(2));
    // SAFETY: as above.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGCONT) }, 0);
    rig.pump_for(Duration::from_millis(1500));
    rig.hold(false);
    rig.press(SUCCESS);
    rig.press(STOP);
    rig.wait_out("awm record: episode 3:");
    let during = rig.env.log("rec")[status_before..].to_string();
    // 4: the teleop device vanishes mid-episode.
    rig.press(START);
    rig.hold(true);
    rig.pump_for(Duration::from_millis(400));
    rig.motion = false;
    drop(rig.conn.take());
    drop(listener);
    std::fs::remove_file(&sock).unwrap();
    rig.wait_out("awm record: episode 4:");
    // 5: awmd reconnects to a new spacenavd; SIGTERM mid-episode commits it.
    let listener = UnixListener::bind(&sock).unwrap();
    rig.accept(&listener);
    rig.pump_for(Duration::from_millis(300));
    rig.press(START);
    rig.pump_for(Duration::from_millis(500));
    let mut rec = rig.rec.take().unwrap();
    rec.signal(libc::SIGTERM);
    let st = rec.wait_timeout(TIMEOUT, || {});
    let stdout = rig.out();
    let log = rig.env.log("rec");
    assert!(st.success(), "awm record exit {st:?}:\n{stdout}\n{log}");
    eprintln!("{stdout}");
    assert!(
        stdout.contains("awm record: recorded 6 episodes"),
        "{stdout}"
    );

    // The episodes and their labels.
    let rd = DatasetReader::open(&out).unwrap();
    let labels: Vec<Label> = rd.episodes().iter().map(|e| e.label).collect();
    use Label::*;
    assert_eq!(
        labels,
        [
            Success, Failure, Unlabelled, Success, DeviceLost, Unlabelled
        ],
        "{stdout}"
    );
    assert!(rd.episodes().iter().all(|e| e.tasks == ["fill the bottle"]));
    let report = check(&out);
    assert!(report.ok(), "check: {:?}\n{stdout}", report.errors);
    for w in &report.warnings {
        eprintln!("check warning: {w}");
    }
    // The tool's own check agrees and lists the losses.
    let cli = Command::new(&b[0])
        .args(["dataset", "check"])
        .arg(&out)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&cli.stdout);
    assert!(cli.status.success(), "awm dataset check:\n{text}");
    eprintln!("{text}");

    // The stopped recorder: frames and audio lost and listed in episode 3.
    let e3 = &rd.episodes()[3];
    let a3 = e3.audio.as_ref().unwrap();
    assert!(e3.drops.frames > 0, "{:?}", e3.drops);
    assert!(!a3.gaps.is_empty() && a3.dropped_samples > 0, "{a3:?}");
    assert!(e3.drops.teleop > 0, "{:?}", e3.drops);
    // ...and awmd lost nothing meanwhile: no failed send to the stopped subscriber (safe
    // overflow). Its late-cycle and stall counters are printed, not asserted: they are timing,
    // which a loaded CI machine moves whatever the recorder does (benchmarks measure timing).
    let lines: Vec<&str> = during
        .lines()
        .filter(|l| l.contains("status: ticks="))
        .collect();
    assert!(
        lines.len() >= 2,
        "no status lines around the stop:\n{during}"
    );
    let (first, last) = (lines[0], lines[lines.len() - 1]);
    for key in ["teleop_publish_errors", "publish_errors"] {
        assert_eq!(num(last, key), num(first, key), "{key}: {first}\n{last}");
    }
    for key in ["late_cycles", "stalls"] {
        eprintln!(
            "awmd {key} while the recorder was stopped: {} -> {}",
            num(first, key),
            num(last, key)
        );
    }

    // Each frame: the action is a twist awmd's teleop thread published, the executed twist one
    // it sent to the arm; images are the pattern; audio is the WAV's.
    let mut moved = false;
    for ep in rd.episodes() {
        let e = ep.episode_index;
        let frames = rd.read_frames(e, false).unwrap();
        assert!(!frames.is_empty());
        for f in &frames {
            let a: [u32; 6] = std::array::from_fn(|i| f.action[i].to_bits());
            assert!(
                rig.teleop_twists.contains(&a),
                "episode {e}: action {:?}",
                f.action
            );
            let x: [u32; 6] = std::array::from_fn(|i| f.executed[i].to_bits());
            assert!(
                rig.executed.contains(&x),
                "episode {e}: executed {:?}",
                f.executed
            );
        }
        if e == 0 {
            assert!(
                frames.iter().any(|f| (f.action[1] + 0.1).abs() < 1e-6),
                "the puck's -0.1 m/s is in no action"
            );
            let d: f32 = (0..3)
                .map(|i| (frames.last().unwrap().state[i] - frames[0].state[i]).abs())
                .sum();
            moved = d > 1e-3;
            if !moved {
                for f in &frames {
                    eprintln!(
                        "state {:?} action {:?} executed {:?} mode {}",
                        f.state, f.action, f.executed, f.arm_mode
                    );
                }
            }
        }
        images_are_the_pattern(&rd, e);
        audio_matches_the_wav(&rd, e);
    }
    assert!(
        moved,
        "the arm's pose did not change in episode 0:\n{}",
        rig.env.log("arm")
    );
    lerobot_opens(&out);
}

#[test]
fn a_killed_recorder_leaves_the_earlier_episodes_intact_and_the_dataset_opens() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let b = bins(&["awm", "awmd", "awm-arm"]);
    let env = IpcEnv::new("record-kill");
    let sock = env.dir().join("spnav.sock");
    let listener = UnixListener::bind(&sock).unwrap();
    let cfg = awmd_config(&env, &sock);
    let out = env.dir().join("dataset");
    let _arm = env.spawn(&b[2], &["--backend", "mock"], "arm", Stdio::null());
    let mut rig = Rig::new(env);
    rig.record(&b[0], &cfg, &out);
    rig.accept(&listener);
    rig.wait_ready();
    rig.episode(Duration::from_millis(400), Some(SUCCESS));
    rig.wait_out("awm record: episode 0:");
    rig.press(START);
    rig.hold(true);
    rig.pump_for(Duration::from_millis(600));
    rig.rec.as_mut().unwrap().sigkill();

    // The committed episode is intact; the killed one is left in staging, listed, not counted.
    let rd = DatasetReader::open(&out).unwrap();
    assert_eq!(rd.episodes().len(), 1);
    assert_eq!(rd.episodes()[0].label, Label::Success);
    let report = check(&out);
    assert!(report.ok(), "check: {:?}", report.errors);
    assert_eq!(report.staging.len(), 1, "{report:?}");
    images_are_the_pattern(&rd, 0);
    audio_matches_the_wav(&rd, 0);
    lerobot_opens(&out);
    // The next writer moves it aside, marked.
    let ds = awm_record::Dataset::open(&out).unwrap();
    assert!(
        matches!(ds.recovered(), [awm_record::Recovered::Interrupted { .. }]),
        "{:?}",
        ds.recovered()
    );
}

#[test]
fn awm_record_attach_records_from_a_running_awmd_and_leaves_it_running() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let b = bins(&["awm", "awmd", "awm-arm"]);
    let env = IpcEnv::new("record-attach");
    let sock = env.dir().join("spnav.sock");
    let listener = UnixListener::bind(&sock).unwrap();
    // awmd as its unit would run it: already in teleop mode.
    let cfg = awmd_config(&env, &sock);
    let text = std::fs::read_to_string(&cfg).unwrap();
    let text = text.replacen("period_ms = 50\n", "period_ms = 50\nmode = \"teleop\"\n", 1);
    std::fs::write(&cfg, text).unwrap();
    let _arm = env.spawn(&b[2], &["--backend", "mock"], "arm", Stdio::null());
    let mut awmd = env.spawn(
        &b[1],
        &["--config".as_ref(), cfg.as_os_str()],
        "rec",
        Stdio::null(),
    );
    let out = env.dir().join("dataset");
    let mut rig = Rig::new(env);
    rig.record_with(&b[0], &["--attach".as_ref()], &out);
    rig.accept(&listener);
    rig.wait_ready();
    rig.episode(Duration::from_millis(400), Some(FAILURE));
    rig.wait_out("awm record: episode 0:");
    rig.press(5);
    let st = rig.rec.take().unwrap().wait_timeout(TIMEOUT, || {});
    assert!(
        st.success(),
        "{st:?}:\n{}\n{}",
        rig.out(),
        rig.env.log("rec")
    );
    assert!(rig.out().contains("ended by quit"), "{}", rig.out());
    let rd = DatasetReader::open(&out).unwrap();
    assert_eq!(rd.episodes().len(), 1);
    assert_eq!(rd.episodes()[0].label, Label::Failure);
    assert!(check(&out).ok());
    // The recorder never owned awmd: it is still running.
    assert!(
        awmd.try_wait().is_none(),
        "awmd stopped:\n{}",
        rig.env.log("rec")
    );
    let (st, _) = awmd.sigterm_and_wait();
    assert!(st.success(), "awmd exit {st:?}");
}
