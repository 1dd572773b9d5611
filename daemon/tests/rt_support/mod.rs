//! The allocation probe shared by `rt_threads.rs` (the period trigger),
//! `rt_threads_audio.rs` (`control.trigger = "audio"`) and `rt_threads_teleop.rs`
//! (`control.mode = "teleop"`): each its own binary, because the allocation counters are
//! process-wide and one daemon runs per process.

// Each binary uses one of the two probes.
#![allow(dead_code)]

use std::time::{Duration, Instant};

use awm_core::MonotonicClock;
use awm_core::c_alloc::{is_watched, watched_allocs};
use awm_daemon::config::{DaemonConfig, EMBEDDED_DEFAULT};
use awm_daemon::run::{WATCH_INFERENCE, WATCH_LOOP, WATCH_STREAMER};
use awm_ipc::{
    ArmMode, ArmState, Heartbeat, MessageKind, MsgHeader, Svc, Telemetry, TwistCommand, services,
};
use awm_tests::IpcEnv;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;

const TIMEOUT: Duration = Duration::from_secs(90);

/// What the test saw of the daemon's iceoryx2 output.
#[derive(Debug, Default, Clone, Copy)]
struct Seen {
    chunk_ticks: usize,
    /// TwistCommand + Heartbeat + Telemetry messages: every send of the streamer thread.
    sends: u64,
}

struct Probe {
    telemetry: Subscriber<Svc, Telemetry, ()>,
    twist: Subscriber<Svc, TwistCommand, ()>,
    heartbeat: Subscriber<Svc, Heartbeat, ()>,
    arm: Publisher<Svc, ArmState, ()>,
    seq: u64,
}

impl Probe {
    /// Publishes the arm at rest at the tool's start pose, then sleeps 10 ms (the probe's
    /// cadence).
    fn arm_at_rest_then_sleep(&mut self) {
        let s = ArmState {
            header: MsgHeader::new(MessageKind::ArmState, MonotonicClock::now(), self.seq),
            position: [0.45, -0.08, 0.42],
            orientation: [0.0, 0.0, 0.0, 1.0],
            twist_linear: [0.0; 3],
            twist_angular: [0.0; 3],
            mode: ArmMode::Idle as u32,
            fault_flags: 0,
        };
        self.seq += 1;
        services::send(&self.arm, s).unwrap();
        std::thread::sleep(Duration::from_millis(10));
    }

    /// Receives everything, publishing an arm state every 10 ms, until `n` more telemetry
    /// messages with a chunk (outcome 0) have arrived.
    fn run(
        &mut self,
        n: usize,
        daemon: &std::thread::JoinHandle<Result<(), awm_daemon::run::RunError>>,
    ) -> Seen {
        let deadline = Instant::now() + TIMEOUT;
        let mut seen = Seen::default();
        while seen.chunk_ticks < n {
            assert!(
                Instant::now() < deadline,
                "{} of {n} chunk ticks within {TIMEOUT:?}",
                seen.chunk_ticks
            );
            assert!(!daemon.is_finished(), "the daemon stopped early");
            while let Some(t) = services::receive(&self.telemetry).unwrap() {
                seen.sends += 1;
                if t.outcome == 0 {
                    seen.chunk_ticks += 1;
                }
            }
            while services::receive(&self.twist).unwrap().is_some() {
                seen.sends += 1;
            }
            while services::receive(&self.heartbeat).unwrap().is_some() {
                seen.sends += 1;
            }
            self.arm_at_rest_then_sleep();
        }
        seen
    }
}

/// Runs the daemon in this process on the bundled default config edited by `edit`, and checks
/// the counts. The binary calling it must install `awm_core::c_alloc_interposer!()` and run
/// only this (the counters are process-wide).
pub fn loop_allocates_nothing_and_streamer_only_in_sends(
    name: &str,
    edit: impl Fn(&str) -> String,
) {
    let env = IpcEnv::new(name);
    let s = env.settings();
    // SAFETY: set before the daemon's threads start; this binary's only test reads them.
    unsafe {
        std::env::set_var("AWM_IPC_ROOT", &s.root_path);
        std::env::set_var("AWM_IPC_NAMESPACE", &s.namespace);
        std::env::remove_var("NOTIFY_SOCKET");
    }
    let node = env.node("rt-threads-test");
    let mut probe = Probe {
        telemetry: services::subscriber(&services::telemetry(&node).unwrap()).unwrap(),
        twist: services::subscriber(&services::twist_cmd(&node).unwrap()).unwrap(),
        heartbeat: services::subscriber(&services::heartbeat(&node).unwrap()).unwrap(),
        arm: services::publisher(&services::arm_state(&node).unwrap()).unwrap(),
        seq: 0,
    };
    let text = edit(EMBEDDED_DEFAULT);
    let cfg = DaemonConfig::parse(&text, &env.dir().join("awmd.toml"), &awm_tests::root())
        .unwrap_or_else(|e| panic!("the edited default config: {e}"));
    let daemon = std::thread::spawn(move || awm_daemon::run::run(cfg));

    // Warm-up: the first model ticks (the engines' first-run allocations, the first chunk
    // through the streamer and ruckig, the first iceoryx2 samples).
    probe.run(20, &daemon);
    for slot in [WATCH_LOOP, WATCH_STREAMER, WATCH_INFERENCE] {
        assert!(is_watched(slot), "thread slot {slot} never registered");
    }
    let before = [WATCH_LOOP, WATCH_STREAMER, WATCH_INFERENCE].map(watched_allocs);
    // 80 model ticks (~4 s with the period trigger): ~160 streamer cycles, ~400 arm states.
    let seen = probe.run(80, &daemon);
    let after = [WATCH_LOOP, WATCH_STREAMER, WATCH_INFERENCE].map(watched_allocs);

    // SAFETY: kill(2) on this process with a catchable signal the daemon handles (an atomic
    // store in its handler).
    unsafe { libc::kill(libc::getpid(), libc::SIGTERM) };
    let stopped = daemon.join().expect("the daemon thread panicked");
    assert!(stopped.is_ok(), "the daemon stopped with {stopped:?}");

    let [lp, st, inf] = [0, 1, 2].map(|i| after[i] - before[i]);
    assert_eq!(
        lp, 0,
        "the loop thread made {lp} heap allocations in 80 model ticks after warm-up"
    );
    // iceoryx2 0.10 allocates one 48-byte block per loaned sample (the `Rc` of the sample's
    // shared state, iceoryx2-0.10.0/src/sample_mut_uninit.rs, `SampleMutUninit::new`), freed
    // when the sample is sent: one per send, none per receive. Everything else on the thread
    // (the cycle, ensembling, ruckig's C++, receiving ArmState) allocates nothing: the count is
    // the sends, to within the sends in flight at the two readings (a cycle's 3 at each end).
    let sends = seen.sends;
    eprintln!(
        "after warm-up: loop {lp}, streamer {st} ({sends} sends), inference worker {inf} allocations"
    );
    assert!(
        st.abs_diff(sends) <= 6,
        "the streamer thread made {st} heap allocations while it sent {sends} iceoryx2 \
         messages: anything but iceoryx2's one allocation per send is new"
    );
    // 80 telemetry messages at least, and the streamer's commands and heartbeats beside them
    // (~4 s of them with the period trigger, ~1 s with the audio trigger's faster ticks).
    assert!(sends >= 100, "only {sends} messages seen in 80 model ticks");
    // tract allocates inside every run (onnx/README.md, "Allocations"): a counter that saw
    // nothing on the worker would not be counting the daemon's threads at all.
    assert!(
        inf > 0,
        "the inference worker made no allocation in 80 model ticks: the counter does not see \
         the daemon's threads"
    );
}

/// Teleop mode's count: the daemon in this process on the bundled default config in teleop mode
/// with a stand-in spacenavd (a Unix socket this test writes protocol-0 events into), the puck
/// pushed with the dead-man held for half of the counted span and released for the other half.
/// The loop thread (sensing only) allocates nothing; the streamer thread (the teleop cell read,
/// `cycle_target`, ruckig's C++, every iceoryx2 send and receive) nothing but iceoryx2's one
/// block per send; no inference worker runs. The teleop thread is not real-time and not counted.
pub fn teleop_streamer_allocates_only_in_sends(name: &str) {
    use awm_teleop::spacenav::SpnavEvent;
    use std::io::Write;
    use std::os::unix::net::UnixListener;

    let env = IpcEnv::new(name);
    let s = env.settings();
    // SAFETY: set before the daemon's threads start; this binary's only test reads them.
    unsafe {
        std::env::set_var("AWM_IPC_ROOT", &s.root_path);
        std::env::set_var("AWM_IPC_NAMESPACE", &s.namespace);
        std::env::remove_var("NOTIFY_SOCKET");
    }
    let sock = env.dir().join("spnav.sock");
    let listener = UnixListener::bind(&sock).unwrap();
    let node = env.node("rt-teleop-test");
    let mut probe = Probe {
        telemetry: services::subscriber(&services::telemetry(&node).unwrap()).unwrap(),
        twist: services::subscriber(&services::twist_cmd(&node).unwrap()).unwrap(),
        heartbeat: services::subscriber(&services::heartbeat(&node).unwrap()).unwrap(),
        arm: services::publisher(&services::arm_state(&node).unwrap()).unwrap(),
        seq: 0,
    };
    let text = EMBEDDED_DEFAULT.replace("period_ms = 50\n", "period_ms = 50\nmode = \"teleop\"\n");
    assert_ne!(text, EMBEDDED_DEFAULT);
    let text = format!(
        "{text}\n[teleop]\ndevice = \"spacenav\"\n[teleop.spacenav]\nsocket = \"{}\"\n",
        sock.display()
    );
    let cfg = DaemonConfig::parse(&text, &env.dir().join("awmd.toml"), &awm_tests::root())
        .unwrap_or_else(|e| panic!("the teleop config: {e}"));
    // The daemon connects at start-up (the connection waits in the backlog until accepted).
    let daemon = std::thread::spawn(move || awm_daemon::run::run(cfg));
    let (mut conn, _) = listener.accept().unwrap();
    let mut send = |e: SpnavEvent| conn.write_all(&e.encode()).unwrap();

    // Receives everything and publishes an arm state every 10 ms for `cycles` twist commands,
    // re-sending the puck's deflection every 100 ms (spacenavd's repeat-interval).
    let run = |probe: &mut Probe, send: &mut dyn FnMut(SpnavEvent), cycles: u64| -> Seen {
        let deadline = Instant::now() + TIMEOUT;
        let mut seen = Seen::default();
        let mut twists = 0u64;
        let mut k = 0u64;
        while twists < cycles {
            assert!(
                Instant::now() < deadline,
                "{twists} of {cycles} commands within {TIMEOUT:?}"
            );
            assert!(!daemon.is_finished(), "the daemon stopped early");
            while services::receive(&probe.telemetry).unwrap().is_some() {
                seen.sends += 1;
            }
            while services::receive(&probe.twist).unwrap().is_some() {
                seen.sends += 1;
                twists += 1;
            }
            while services::receive(&probe.heartbeat).unwrap().is_some() {
                seen.sends += 1;
            }
            if k.is_multiple_of(10) {
                send(SpnavEvent::Motion([0, 0, 350, 0, 0, 0], 100));
            }
            k += 1;
            probe.arm_at_rest_then_sleep();
        }
        seen
    };

    // Warm-up: the first commands, a press and a release, the first moving cycles through
    // ruckig, the first iceoryx2 samples.
    run(&mut probe, &mut send, 40);
    send(SpnavEvent::Press(0));
    run(&mut probe, &mut send, 40);
    send(SpnavEvent::Release(0));
    run(&mut probe, &mut send, 20);
    for slot in [WATCH_LOOP, WATCH_STREAMER] {
        assert!(is_watched(slot), "thread slot {slot} never registered");
    }
    let before = [WATCH_LOOP, WATCH_STREAMER].map(watched_allocs);
    // ~4 s: 80 cycles moving (dead-man held), 80 stopping and at rest.
    send(SpnavEvent::Press(0));
    let held = run(&mut probe, &mut send, 80);
    send(SpnavEvent::Release(0));
    let released = run(&mut probe, &mut send, 80);
    let after = [WATCH_LOOP, WATCH_STREAMER].map(watched_allocs);

    // SAFETY: kill(2) on this process with a catchable signal the daemon handles.
    unsafe { libc::kill(libc::getpid(), libc::SIGTERM) };
    let stopped = daemon.join().expect("the daemon thread panicked");
    assert!(stopped.is_ok(), "the daemon stopped with {stopped:?}");

    let [lp, st] = [0, 1].map(|i| after[i] - before[i]);
    let sends = held.sends + released.sends;
    eprintln!("teleop mode after warm-up: loop {lp}, streamer {st} ({sends} sends) allocations");
    assert_eq!(
        lp, 0,
        "the loop thread made {lp} heap allocations in teleop mode"
    );
    assert!(
        st.abs_diff(sends) <= 6,
        "the streamer thread made {st} heap allocations in teleop mode while it sent {sends} \
         iceoryx2 messages: anything but iceoryx2's one allocation per send is new"
    );
    assert!(
        sends >= 300,
        "only {sends} messages seen in 160 streamer cycles"
    );
    assert!(
        !is_watched(WATCH_INFERENCE),
        "an inference worker ran in teleop mode"
    );
}
