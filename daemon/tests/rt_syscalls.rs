//! The system calls of `awmd`'s real-time threads, traced in the running daemon: after warm-up
//! the control-loop thread (`awm-loop`) and the streamer thread (`awm-streamer`) make none but
//! the clock's (`clock_nanosleep`; `clock_gettime` runs in the vDSO and is no system call), so
//! no lock that sleeps (futex), no I/O, no `getpid`, no memory mapping. iceoryx2's send and
//! receive are included: the streamer owns every port. `strace -p TID` attaches to one thread
//! for a few seconds (installed by `scripts/setup`). The inference worker is traced too and its
//! calls printed, not asserted (it polls with `clock_nanosleep`; the engines may do anything).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use awm_daemon::config::EMBEDDED_DEFAULT;
use awm_ipc::{DaemonState, services};
use awm_tests::{IpcEnv, skip_or_fail};

const AWMD: &str = env!("CARGO_BIN_EXE_awmd");

/// What each thread may call: the clock (and the kernel's restart of an interrupted sleep when
/// strace attaches).
const ALLOWED: &[&str] = &[
    "clock_nanosleep",
    "clock_gettime",
    "nanosleep",
    "restart_syscall",
];

fn strace() -> Option<PathBuf> {
    ["/usr/bin/strace", "/bin/strace"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.is_file())
}

/// The thread of `pid` named `name` (its `comm`).
fn thread(pid: u32, name: &str) -> Option<u32> {
    let tasks = std::fs::read_dir(format!("/proc/{pid}/task")).ok()?;
    tasks.flatten().find_map(|t| {
        let comm = std::fs::read_to_string(t.path().join("comm")).ok()?;
        (comm.trim() == name)
            .then(|| t.file_name().to_str()?.parse().ok())
            .flatten()
    })
}

/// The system calls in an strace output file, by name, with their counts.
fn calls(trace: &Path) -> BTreeMap<String, usize> {
    let text = std::fs::read_to_string(trace).unwrap_or_default();
    let mut out = BTreeMap::new();
    for line in text.lines() {
        // "clock_nanosleep(CLOCK_MONOTONIC, ...) = 0", "<... clock_nanosleep resumed>...",
        // "--- SIGCHLD ...", "+++ exited ...".
        let name = if let Some(rest) = line.strip_prefix("<... ") {
            rest.split_whitespace().next().unwrap_or("")
        } else {
            line.split('(').next().unwrap_or("")
        };
        if !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
            *out.entry(name.to_string()).or_insert(0) += 1;
        }
    }
    out
}

#[test]
fn the_loop_and_streamer_threads_call_only_the_clock() {
    check("rtsys", None);
}

/// `control.trigger = "audio"`: the loop then polls the window on the clock between deadlines
/// (no wake-up from the front end, so still no futex), and starts ticks ahead of the grid.
#[test]
fn with_the_audio_trigger_the_loop_still_calls_only_the_clock_and_ticks_early() {
    let text =
        EMBEDDED_DEFAULT.replace("period_ms = 50\n", "period_ms = 50\ntrigger = \"audio\"\n");
    assert_ne!(
        text, EMBEDDED_DEFAULT,
        "the default config has no `period_ms = 50` line"
    );
    let deadlines = check("rtsys-audio", Some(&text));
    // Ticks ahead of the 50 ms grid: some consecutive ticks less than a period apart (the
    // WAV source delivers a frame every 10 ms; a tick takes far less than 50 ms here).
    let early = deadlines
        .windows(2)
        .filter(|w| w[1].saturating_sub(w[0]) < 50_000_000)
        .count();
    assert!(
        early > 0,
        "no tick started before its 50 ms deadline with trigger = \"audio\": {deadlines:?}"
    );
}

/// Traces the three threads of an awmd on the default config (or `config`); returns the
/// deadlines of the model ticks seen while traced.
fn check(name: &str, config: Option<&str>) -> Vec<u64> {
    let Some(strace) = strace() else {
        skip_or_fail("strace is not installed (scripts/setup installs it)");
        return Vec::new();
    };
    let env = IpcEnv::new(name);
    let node = env.node("rt-syscalls-test");
    let hb = services::subscriber(&services::heartbeat(&node).unwrap()).unwrap();
    let telemetry = services::subscriber(&services::telemetry(&node).unwrap()).unwrap();
    let args: Vec<std::ffi::OsString> = match config {
        Some(text) => vec![
            "--config".into(),
            env.write_config("awmd.toml", text).into(),
        ],
        None => Vec::new(),
    };
    let mut d = env.spawn(AWMD, &args, "awmd", Stdio::null());

    // Warm-up: Running, and 20 model ticks.
    let deadline = Instant::now() + Duration::from_secs(90);
    let (mut running, mut chunks) = (false, 0);
    while !(running && chunks >= 20) {
        assert!(
            Instant::now() < deadline,
            "running={running}, {chunks} model ticks within 90 s; awmd log:\n{}",
            env.log("awmd")
        );
        assert!(d.try_wait().is_none(), "awmd exited:\n{}", env.log("awmd"));
        while let Some(h) = services::receive(&hb).unwrap() {
            running |= h.state() == Some(DaemonState::Running);
        }
        while let Some(t) = services::receive(&telemetry).unwrap() {
            chunks += usize::from(t.outcome == 0);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let pid = d.pid() as u32;
    let names = ["awm-loop", "awm-streamer", "awm-infer"];
    let tids: Vec<u32> = names
        .iter()
        .map(|n| thread(pid, n).unwrap_or_else(|| panic!("awmd has no thread {n}")))
        .collect();
    // All three traced at once for 3 s, this test draining the daemon's output meanwhile.
    let traces: Vec<PathBuf> = names
        .iter()
        .map(|n| env.dir().join(format!("{n}.strace")))
        .collect();
    let mut tracers: Vec<_> = tids
        .iter()
        .zip(&traces)
        .map(|(tid, out)| {
            Command::new(&strace)
                .args(["-qq", "-p", &tid.to_string(), "-o"])
                .arg(out)
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .expect("starting strace")
        })
        .collect();
    let t0 = Instant::now();
    let mut chunks_traced = 0;
    let mut deadlines = Vec::new();
    while t0.elapsed() < Duration::from_secs(3) {
        while services::receive(&hb).unwrap().is_some() {}
        while let Some(t) = services::receive(&telemetry).unwrap() {
            chunks_traced += usize::from(t.outcome == 0);
            if t.outcome == 0 {
                deadlines.push(t.header.timestamp_ns);
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    for t in &mut tracers {
        // SAFETY: SIGINT to our own child strace: it detaches and writes its output.
        unsafe { libc::kill(t.id() as i32, libc::SIGINT) };
    }
    for t in tracers {
        let out = t.wait_with_output().unwrap();
        assert!(
            !String::from_utf8_lossy(&out.stderr).contains("Operation not permitted"),
            "strace may not attach (ptrace refused): {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    assert!(d.try_wait().is_none(), "awmd exited:\n{}", env.log("awmd"));
    assert!(
        chunks_traced >= 20,
        "{chunks_traced} model ticks while traced"
    );

    let seen: Vec<BTreeMap<String, usize>> = traces.iter().map(|t| calls(t)).collect();
    for (n, s) in names.iter().zip(&seen) {
        eprintln!("{n}: {s:?}");
    }
    for (i, n) in names.iter().enumerate().take(2) {
        let s = &seen[i];
        let sleeps = s.get("clock_nanosleep").copied().unwrap_or(0);
        assert!(
            sleeps >= 40,
            "{n}: {sleeps} clock_nanosleep calls in 3 s: strace did not see the thread \
             ({:?})",
            s
        );
        let other: Vec<_> = s
            .iter()
            .filter(|(k, _)| !ALLOWED.contains(&k.as_str()))
            .collect();
        assert!(
            other.is_empty(),
            "{n} made system calls other than the clock's in 3 s after warm-up: {other:?} \
             (strace output: {})",
            traces[i].display()
        );
    }
    deadlines
}
