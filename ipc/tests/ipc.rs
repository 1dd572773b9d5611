//! Inter-process tests of awm-ipc: two processes on one root path, SIGKILL + start-up cleanup,
//! the Python subscriber, and the ctypes layout.
//!
//! Child processes are this test binary re-executed with `AWM_IPC_TEST_ROLE` set (the
//! `child_role` test does the child's work and is a no-op otherwise). Each test gets its own
//! iceoryx2 root under a temp dir and its own service namespace (`t<pid>_<test>`), so tests run in
//! parallel without meeting. No test asserts timing; waits have generous timeouts.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdout, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use awm_core::Timestamp;
use awm_ipc::config::{NAMESPACE_ENV, ROOT_PATH_ENV};
use awm_ipc::services::{self, Message};
use awm_ipc::*;
use iceoryx2::node::{NodeState, NodeView};
use iceoryx2::prelude::{CallbackProgression, Node, ServiceName};
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError;

const ROLE_ENV: &str = "AWM_IPC_TEST_ROLE";
const NO_AUTO_ENV: &str = "AWM_IPC_TEST_NO_AUTO_CLEANUP";
const CHILD_PREFIX: &str = "AWM_CHILD ";
const WAIT: Duration = Duration::from_secs(60);

struct TestEnv {
    _dir: tempfile::TempDir,
    settings: IpcSettings,
}

fn test_env(tag: &str) -> TestEnv {
    let dir = tempfile::Builder::new()
        .prefix("awm-ipc-")
        .tempdir()
        .unwrap();
    let root = dir.path().join("iceoryx2");
    let settings = IpcSettings::new(root, format!("t{}_{tag}", std::process::id()));
    TestEnv {
        _dir: dir,
        settings,
    }
}

fn twist(i: u64) -> TwistCommand {
    // Awkward values: sub-normals, signed zero, thirds, large magnitudes, all distinct per i.
    let x = i as f64;
    TwistCommand::new(
        Timestamp(1_700_000_000_123_456_789 + i * 1_000_003),
        u64::MAX - 1000 + i,
        if i.is_multiple_of(2) {
            Frame::Tool
        } else {
            Frame::Base
        },
        [x / 3.0, -0.0, 5e-324 * (x + 1.0)],
        [1e300 / (x + 1.0), -std::f64::consts::PI * x, 0.1 + 0.2 * x],
    )
}

// ------------------------------------------------------------------------------------------
// child side

/// The work of a child process; does nothing unless `AWM_IPC_TEST_ROLE` is set.
#[test]
fn child_role() {
    let Ok(role) = std::env::var(ROLE_ENV) else {
        return;
    };
    let mut settings = IpcSettings::from_env();
    if std::env::var_os(NO_AUTO_ENV).is_some() {
        settings.iceoryx_auto_cleanup = false;
    }
    let say = |what: &str| {
        let mut out = std::io::stdout().lock();
        writeln!(out, "{CHILD_PREFIX}{what}").unwrap();
        out.flush().unwrap();
    };
    match role.as_str() {
        // Publishes three commands, then waits for stdin to close.
        "publish_until_eof" => {
            let node = AwmNode::open(&settings, "child-pub").unwrap();
            let svc = services::twist_cmd(&node).unwrap();
            let publisher = services::publisher(&svc).unwrap();
            for i in 0..3 {
                services::send(&publisher, twist(i)).unwrap();
            }
            say("SENT");
            let mut sink = Vec::new();
            std::io::stdin().read_to_end(&mut sink).unwrap();
        }
        // Creates the service, publishes once, and hangs until killed.
        "publish_then_hang" => {
            let node = AwmNode::open_without_cleanup(&settings, "child-doomed").unwrap();
            let svc = services::twist_cmd(&node).unwrap();
            let publisher = services::publisher(&svc).unwrap();
            let sub = services::subscriber(&svc).unwrap();
            services::send(&publisher, twist(0)).unwrap();
            say(&format!("READY {}", std::process::id()));
            let deadline = Instant::now() + Duration::from_secs(300);
            while Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(50));
            }
            drop((sub, publisher, svc, node));
        }
        other => panic!("unknown {ROLE_ENV} {other:?}"),
    }
}

fn spawn_child(role: &str, settings: &IpcSettings, no_auto_cleanup: bool) -> Child {
    let mut cmd = Command::new(std::env::current_exe().unwrap());
    cmd.args(["--exact", "child_role", "--nocapture", "--test-threads=1"])
        .env(ROLE_ENV, role)
        .env(ROOT_PATH_ENV, &settings.root_path)
        .env(NAMESPACE_ENV, &settings.namespace)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped());
    if no_auto_cleanup {
        cmd.env(NO_AUTO_ENV, "1");
    } else {
        cmd.env_remove(NO_AUTO_ENV);
    }
    cmd.spawn().unwrap()
}

/// Lines of a child's stdout, through a thread so reads can time out.
fn lines(out: ChildStdout) -> mpsc::Receiver<String> {
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(out).lines() {
            let Ok(line) = line else { break };
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    rx
}

fn expect_child_line(rx: &mpsc::Receiver<String>, what: &str) -> String {
    let deadline = Instant::now() + WAIT;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        let line = rx
            .recv_timeout(left)
            .unwrap_or_else(|e| panic!("child did not say {what:?} ({e})"));
        // libtest prints "test child_role ... " without a newline first.
        if let Some(at) = line.find(CHILD_PREFIX)
            && line[at + CHILD_PREFIX.len()..].starts_with(what)
        {
            return line[at + CHILD_PREFIX.len()..].to_string();
        }
    }
}

fn receive_within<T: Message>(
    sub: &iceoryx2::port::subscriber::Subscriber<Svc, T, ()>,
) -> Option<T> {
    let deadline = Instant::now() + WAIT;
    while Instant::now() < deadline {
        if let Some(m) = services::receive(sub).unwrap() {
            return Some(m);
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    None
}

fn node_states(config: &iceoryx2::config::Config) -> Vec<(bool, Option<i32>)> {
    let mut v = Vec::new();
    Node::<Svc>::list(config, |s| {
        match &s {
            NodeState::Alive(n) => {
                v.push((true, n.details().as_ref().map(|d| d.process_id().value())))
            }
            NodeState::Dead(n) => {
                v.push((false, n.details().as_ref().map(|d| d.process_id().value())))
            }
            _ => {}
        }
        CallbackProgression::Continue
    })
    .unwrap();
    v
}

// ------------------------------------------------------------------------------------------

#[test]
fn two_processes_with_the_awm_config_find_each_other() {
    let env = test_env("two_proc");
    let node = AwmNode::open(&env.settings, "parent").unwrap();
    let svc = services::twist_cmd(&node).unwrap();
    let sub = services::subscriber(&svc).unwrap();

    let mut child = spawn_child("publish_until_eof", &env.settings, false);
    let rx = lines(child.stdout.take().unwrap());
    expect_child_line(&rx, "SENT");
    for i in 0..3 {
        let got = receive_within(&sub).expect("no command from the child process");
        assert_eq!(got, twist(i));
    }
    // Both nodes are registered under the test's root, nothing under the iceoryx2 default.
    let config = env.settings.iceoryx_config().unwrap();
    let alive: Vec<_> = node_states(&config).into_iter().filter(|s| s.0).collect();
    assert!(alive.len() >= 2, "{alive:?}");
    assert!(alive.iter().any(|s| s.1 == Some(child.id() as i32)));
    assert!(env.settings.root_path.join("nodes").is_dir());

    // A process with another root path does not see the service.
    let other = test_env("two_proc_other");
    let mut other_settings = other.settings.clone();
    other_settings.namespace = env.settings.namespace.clone();
    let other_node = AwmNode::open(&other_settings, "stranger").unwrap();
    let name = ServiceName::new(&env.settings.service_name(services::TWIST_CMD.suffix)).unwrap();
    let r = other_node
        .node()
        .service_builder(&name)
        .publish_subscribe::<TwistCommand>()
        .open();
    assert!(r.is_err(), "service visible across root paths");

    drop(child.stdin.take());
    assert!(child.wait().unwrap().success());
}

/// Spawns a child that creates the twist service and publishes, then SIGKILLs it.
fn spawn_and_kill(settings: &IpcSettings, no_auto_cleanup: bool) -> i32 {
    let mut child = spawn_child("publish_then_hang", settings, no_auto_cleanup);
    let rx = lines(child.stdout.take().unwrap());
    let ready = expect_child_line(&rx, "READY");
    let pid = child.id() as i32;
    assert_eq!(ready, format!("READY {pid}"));
    // SAFETY: kill(2) on our own child's pid.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
    let status = child.wait().unwrap();
    use std::os::unix::process::ExitStatusExt;
    assert_eq!(status.signal(), Some(libc::SIGKILL));
    pid
}

#[test]
fn sigkill_leaves_a_dead_node_that_startup_cleanup_removes() {
    let env = test_env("sigkill");
    let mut settings = env.settings.clone();
    // Observe the stale state: iceoryx2's own implicit cleanup is off in child and parent.
    settings.iceoryx_auto_cleanup = false;
    let config = settings.iceoryx_config().unwrap();
    let pid = spawn_and_kill(&settings, true);

    // 1. The killed process's node is still listed, as dead.
    let states = node_states(&config);
    assert!(states.contains(&(false, Some(pid))), "{states:?}");

    // 2. Without cleanup the dead publisher still holds a slot: of max_publishers = 2, only one
    //    new publisher can be created.
    {
        let node = AwmNode::open_without_cleanup(&settings, "parent-nocleanup").unwrap();
        let svc = services::twist_cmd(&node).unwrap();
        let p1 = services::publisher(&svc);
        let p2 = services::publisher(&svc);
        assert!(p1.is_ok(), "{p1:?}");
        let err = p2.expect_err("second publisher succeeded although a dead one holds a slot");
        eprintln!("without cleanup: {err}");
        assert!(
            err.to_string().contains("ExceedsMaxSupportedPublishers"),
            "{err}"
        );
    }
    // ... and a restarted build with another payload type cannot take over the name.
    {
        let node = AwmNode::open_without_cleanup(&settings, "parent-newtype").unwrap();
        let name = ServiceName::new(&settings.service_name(services::TWIST_CMD.suffix)).unwrap();
        let r = node
            .node()
            .service_builder(&name)
            .publish_subscribe::<Heartbeat>()
            .open_or_create();
        match r {
            Err(PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(e)) => {
                eprintln!("without cleanup, other type: {e:?}");
                assert_eq!(
                    format!("{e:?}"),
                    "IncompatibleTypes",
                    "unexpected open error"
                );
            }
            other => panic!("expected IncompatibleTypes, got {other:?}"),
        }
    }
    assert!(node_states(&config).contains(&(false, Some(pid))));

    // 3. The start-up call removes the dead node ...
    let node = AwmNode::open(&settings, "parent").unwrap();
    let report = node.cleanup_report();
    eprintln!("cleanup report: {report:?}");
    assert!(
        report.dead.iter().any(|d| d.pid == Some(pid)
            && d.name.as_deref() == Some("child-doomed")
            && d.result.is_ok()),
        "{report:?}"
    );
    let states = node_states(&config);
    assert!(states.iter().all(|s| s.0), "dead nodes left: {states:?}");

    // ... and the service works again with its full publisher count.
    let svc = services::twist_cmd(&node).unwrap();
    let p1 = services::publisher(&svc).unwrap();
    let p2 = services::publisher(&svc).unwrap();
    let sub = services::subscriber(&svc).unwrap();
    services::send(&p1, twist(7)).unwrap();
    services::send(&p2, twist(8)).unwrap();
    let mut got = vec![
        receive_within(&sub).unwrap().header.sequence,
        receive_within(&sub).unwrap().header.sequence,
    ];
    got.sort();
    assert_eq!(
        got,
        vec![twist(7).header.sequence, twist(8).header.sequence]
    );
    // No stale sample of the dead publisher is delivered (history 0).
    std::thread::sleep(Duration::from_millis(20));
    assert!(services::receive(&sub).unwrap().is_none());
}

#[test]
fn sigkill_with_production_settings_is_cleaned_at_startup() {
    let env = test_env("sigkill_prod");
    let pid = spawn_and_kill(&env.settings, false);
    let node = AwmNode::open(&env.settings, "restarted").unwrap();
    assert!(
        node.cleanup_report()
            .dead
            .iter()
            .any(|d| d.pid == Some(pid) && d.result.is_ok()),
        "{:?}",
        node.cleanup_report()
    );
    let svc = services::twist_cmd(&node).unwrap();
    let _p1 = services::publisher(&svc).unwrap();
    let p2 = services::publisher(&svc).unwrap();
    let sub = services::subscriber(&svc).unwrap();
    services::send(&p2, twist(1)).unwrap();
    assert_eq!(receive_within(&sub).unwrap(), twist(1));
}

#[test]
fn every_message_round_trips_and_is_checked() {
    let env = test_env("roundtrip");
    let node = AwmNode::open(&env.settings, "roundtrip").unwrap();

    let arm = ArmState {
        header: MsgHeader::new(MessageKind::ArmState, Timestamp(11), 3),
        position: [0.4, -0.1, 0.3],
        orientation: [
            0.0,
            0.0,
            std::f64::consts::FRAC_1_SQRT_2,
            std::f64::consts::FRAC_1_SQRT_2,
        ],
        twist_linear: [0.01, 0.0, 0.0],
        twist_angular: [0.0, 0.0, 0.2],
        mode: ArmMode::Velocity as u32,
        fault_flags: FaultFlags::COMMAND_TIMEOUT,
    };
    fn rt<T: Message + PartialEq>(node: &AwmNode, msg: T) {
        let svc = services::open::<T>(node).unwrap();
        let p = services::publisher(&svc).unwrap();
        let s = services::subscriber(&svc).unwrap();
        services::send(&p, msg).unwrap();
        assert_eq!(services::receive(&s).unwrap(), Some(msg));
    }
    rt(&node, arm);
    let samples: Vec<f32> = (0..1000).map(|i| (i as f32 * 0.01).sin()).collect();
    rt(
        &node,
        AudioChunk::new(Timestamp(12), 4, 44_100, 1, &samples).unwrap(),
    );
    rt(
        &node,
        Heartbeat::new(Timestamp(13), 5, DaemonState::Running, 99),
    );
    let mut tel = Telemetry::new(Timestamp(14), 6, 1234, 10_000_000);
    tel.lateness_ns = -5;
    tel.stage_ns = [1, 2, 3, 4, 5, 6, 7, 8];
    tel.overruns = 2;
    rt(&node, tel);

    // An invalid command is delivered but rejected by `receive`.
    let svc = services::twist_cmd(&node).unwrap();
    let p = services::publisher(&svc).unwrap();
    let s = services::subscriber(&svc).unwrap();
    let mut bad = twist(0);
    bad.linear[0] = f64::NAN;
    services::send(&p, bad).unwrap();
    assert!(matches!(
        services::receive(&s),
        Err(IpcError::NonFinite {
            field: "linear",
            ..
        })
    ));

    // Camera: a full 640×480 RGB frame and a small grey one through the slice service.
    let cam = services::camera(&node).unwrap();
    let cp = services::camera_publisher(&cam).unwrap();
    let cs = services::camera_subscriber(&cam).unwrap();
    for (w, h, f) in [(640, 480, PixelFormat::Rgb8), (64, 48, PixelFormat::Gray8)] {
        let hdr = CameraFrameHeader::new(Timestamp(15), 7, w, h, f);
        let pixels: Vec<u8> = (0..hdr.byte_len).map(|i| (i * 7 % 251) as u8).collect();
        services::send_camera_frame(&cp, hdr, &pixels).unwrap();
        let sample = cs.receive().unwrap().expect("no camera frame");
        assert_eq!(*sample.user_header(), hdr);
        sample.user_header().check(sample.payload().len()).unwrap();
        assert_eq!(sample.payload(), &pixels[..]);
    }
    let too_big = CameraFrameHeader::new(Timestamp(15), 8, 1280, 720, PixelFormat::Rgb8);
    assert!(
        services::send_camera_frame(&cp, too_big, &vec![0; too_big.byte_len as usize]).is_err()
    );
}

// ------------------------------------------------------------------------------------------
// Python

fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// `.venv/bin/python` with iceoryx2 importable, or a panic that says how to get it.
fn python() -> PathBuf {
    let root = workspace_root();
    let py = root.join(".venv/bin/python");
    assert!(
        py.exists(),
        "{} is missing: run scripts/setup-python (it installs onnx/python/requirements.txt, \
         which pins iceoryx2==0.10.0)",
        py.display()
    );
    let out = Command::new(&py)
        .args(["-c", "import iceoryx2"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{} cannot import iceoryx2 ({}): run scripts/setup-python",
        py.display(),
        String::from_utf8_lossy(&out.stderr).trim()
    );
    py
}

fn script() -> PathBuf {
    workspace_root().join("ipc/python/awm_ipc.py")
}

/// The IEEE-754 bit patterns Python printed (`--float-bits`), exact where decimal JSON parsing
/// may round.
fn u64s(v: &serde_json::Value) -> Vec<u64> {
    v.as_array()
        .unwrap_or_else(|| panic!("not an array: {v}"))
        .iter()
        .map(|x| x.as_u64().unwrap())
        .collect()
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn python_subscriber_receives_every_field_exactly() {
    let py = python();
    let env = test_env("python");
    let node = AwmNode::open(&env.settings, "rust-pub").unwrap();
    let svc = services::twist_cmd(&node).unwrap();
    let publisher = services::publisher(&svc).unwrap();

    let mut child = Command::new(py)
        .arg(script())
        .args([
            "listen",
            "twist",
            "--count",
            "20",
            "--timeout",
            "120",
            "--float-bits",
        ])
        .arg("--root")
        .arg(&env.settings.root_path)
        .args(["--namespace", &env.settings.namespace])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let rx = lines(child.stdout.take().unwrap());
    let first = rx
        .recv_timeout(WAIT)
        .expect("python subscriber never got ready");
    let ready: serde_json::Value = serde_json::from_str(&first).unwrap();
    assert_eq!(ready["ready"], true, "{first}");

    // Lock-step: one command, one printed line, so the subscriber buffer can never overflow.
    for i in 0..20 {
        let sent = twist(i);
        services::send(&publisher, sent).unwrap();
        let line = rx
            .recv_timeout(WAIT)
            .unwrap_or_else(|e| panic!("python printed nothing for command {i} ({e})"));
        let got: serde_json::Value = serde_json::from_str(&line).unwrap();
        let h = &got["header"];
        assert_eq!(got["check"], "ok", "{line}");
        assert_eq!(h["schema_version"].as_u64(), Some(SCHEMA_VERSION.into()));
        assert_eq!(h["kind"].as_u64(), Some(MessageKind::TwistCommand as u64));
        assert_eq!(h["sequence"].as_u64(), Some(sent.header.sequence), "{line}");
        assert_eq!(
            h["timestamp_ns"].as_u64(),
            Some(sent.header.timestamp_ns),
            "{line}"
        );
        assert_eq!(got["frame"].as_u64(), Some(sent.frame.into()));
        assert_eq!(got["reserved"].as_u64(), Some(0));
        assert_eq!(u64s(&got["linear_bits"]), bits(&sent.linear), "{line}");
        assert_eq!(u64s(&got["angular_bits"]), bits(&sent.angular), "{line}");
        assert_eq!(got["linear"].as_array().unwrap().len(), 3);
    }
    let status = child.wait().unwrap();
    assert!(status.success(), "python subscriber exited with {status}");
}

#[test]
fn python_ctypes_layout_matches_rust() {
    use std::mem::{align_of, offset_of, size_of};
    let py = python();
    let out = Command::new(py)
        .arg(script())
        .arg("layout")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["schema_version"].as_u64(), Some(SCHEMA_VERSION.into()));

    macro_rules! check_layout {
        ($t:ty; $($f:ident),+) => {{
            let name = stringify!($t);
            let s = &v["structs"][name];
            assert_eq!(s["size"].as_u64(), Some(size_of::<$t>() as u64), "{name} size");
            assert_eq!(s["align"].as_u64(), Some(align_of::<$t>() as u64), "{name} align");
            // SAFETY: type_name() only returns the `#[type_name]` string.
            let tn = unsafe { <$t as iceoryx2::prelude::ZeroCopySend>::type_name() };
            assert_eq!(s["type_name"].as_str(), Some(tn), "{name} type_name");
            let offs = s["offsets"].as_object().unwrap();
            let rust = [$((stringify!($f), offset_of!($t, $f))),+];
            assert_eq!(offs.len(), rust.len(), "{name}: field count {offs:?}");
            for (f, o) in rust {
                assert_eq!(offs[f].as_u64(), Some(o as u64), "{name}.{f} offset");
            }
        }};
    }
    check_layout!(MsgHeader; schema_version, kind, timestamp_ns, sequence);
    check_layout!(TwistCommand; header, linear, angular, frame, reserved);
    check_layout!(ArmState; header, position, orientation, twist_linear, twist_angular, mode,
        fault_flags);
    check_layout!(AudioChunk; header, sample_rate_hz, channel, count, reserved, samples);
    check_layout!(CameraFrameHeader; header, width, height, stride, format, byte_len, reserved);
    check_layout!(Heartbeat; header, pid, state, tick);
    check_layout!(Telemetry; header, tick, period_ns, lateness_ns, max_lateness_ns, stage_ns,
        overruns, stage_overruns, outcome, stalls, skips);
    check_layout!(PianoStep; header, command, policy, episode_seed, step, action_len,
        lookahead_rows, action, future);
    check_layout!(PianoObs; header, step, status, obs_len, reward, f1, precision, recall,
        song_steps, observation, error);
    check_layout!(TeleopState; header, linear, angular, device, flags, events, lag_ms,
        event_counts);

    // The Python names of ArmMode cover exactly the Rust values (a new mode needs its name).
    let py_modes = v["enums"]["ArmMode"].as_object().unwrap();
    assert_eq!(
        py_modes.len(),
        ArmMode::ALL.len(),
        "ArmMode names {py_modes:?}"
    );
    for m in ArmMode::ALL {
        let name = py_modes[&(*m as u32).to_string()].as_str();
        let want = format!("{m:?}").to_lowercase();
        assert_eq!(name, Some(want.as_str()), "python name of ArmMode::{m:?}");
    }

    // Service limits agree too (an opener may not ask for more than the creator granted).
    let py_services = v["services"].as_object().unwrap();
    assert_eq!(py_services.len(), services::ALL.len());
    for spec in services::ALL {
        let (_, p) = py_services
            .iter()
            .find(|(_, p)| p["suffix"] == spec.suffix)
            .unwrap_or_else(|| panic!("python lacks service {}", spec.suffix));
        let n = |k: &str| p[k].as_u64().unwrap() as usize;
        assert_eq!(
            (
                n("max_publishers"),
                n("max_subscribers"),
                n("subscriber_buffer"),
                n("subscriber_max_borrowed"),
                n("history"),
                n("max_nodes")
            ),
            (
                spec.max_publishers,
                spec.max_subscribers,
                spec.subscriber_buffer,
                spec.subscriber_max_borrowed,
                spec.history,
                spec.max_nodes
            ),
            "limits of {}",
            spec.suffix
        );
    }
}

#[test]
fn python_subscriber_receives_a_camera_frame() {
    let py = python();
    let env = test_env("python_cam");
    let node = AwmNode::open(&env.settings, "rust-cam").unwrap();
    let cam = services::camera(&node).unwrap();
    let publisher = services::camera_publisher(&cam).unwrap();
    let mut child = Command::new(py)
        .arg(script())
        .args(["listen", "camera", "--count", "1", "--timeout", "120"])
        .arg("--root")
        .arg(&env.settings.root_path)
        .args(["--namespace", &env.settings.namespace])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let rx = lines(child.stdout.take().unwrap());
    let first = rx
        .recv_timeout(WAIT)
        .expect("python subscriber never got ready");
    assert!(first.contains("\"ready\": true"), "{first}");
    let hdr = CameraFrameHeader::new(Timestamp(42), 9, 32, 24, PixelFormat::Rgb8);
    let pixels: Vec<u8> = (0..hdr.byte_len).map(|i| (i % 256) as u8).collect();
    services::send_camera_frame(&publisher, hdr, &pixels).unwrap();
    let line = rx.recv_timeout(WAIT).expect("python printed no frame");
    let got: serde_json::Value = serde_json::from_str(&line).unwrap();
    assert_eq!(got["check"], "ok", "{line}");
    assert_eq!(got["header"]["sequence"].as_u64(), Some(9));
    assert_eq!(got["header"]["timestamp_ns"].as_u64(), Some(42));
    assert_eq!(got["width"].as_u64(), Some(32));
    assert_eq!(got["height"].as_u64(), Some(24));
    assert_eq!(got["stride"].as_u64(), Some(96));
    assert_eq!(got["format"].as_u64(), Some(PixelFormat::Rgb8 as u64));
    assert_eq!(got["byte_len"].as_u64(), Some(hdr.byte_len.into()));
    assert_eq!(got["payload_len"].as_u64(), Some(hdr.byte_len.into()));
    let head: Vec<u64> = pixels[..8].iter().map(|&b| b.into()).collect();
    assert_eq!(u64s(&got["payload_head"]), head);
    assert!(child.wait().unwrap().success());
}
