//! The README's main job, `awm run`, as a user runs it. By default it is the water demo: the
//! trained water bundle fills a bottle of the water scene in real time (awmd, awm-arm and
//! awm-water-scene as processes), with the scene's level, button and outcome and the daemon's
//! tick each second. With `--models`, `--mic`, `--camera` or `--config` it is the chain on those:
//! it starts `awm-arm` (mock arm) and `awmd` as processes, prints a status line each second and,
//! when stopped (by `--duration` or by Ctrl-C = SIGINT to `awm` alone), stops the daemon first,
//! sees the arm at zero and exits 0. Every wait is a generous timeout, never a pass criterion.

use std::io::Read as _;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use awm_tests::{bin, root, tmpdir};

/// `awm run` on the random-weight benchmark bundle (the chain, not the demo), then `args`.
fn awm_run(name: &str, args: &[&str]) -> Command {
    let mut cmd = awm_run_bare(name, &[]);
    cmd.arg("--models")
        .arg(root().join("onnx/models/realtime"))
        .args(args);
    cmd
}

fn awm_run_bare(name: &str, args: &[&str]) -> Command {
    let dir = tmpdir(name);
    let mut cmd = Command::new(bin("awm"));
    cmd.arg("run")
        .args(args)
        .env("AWM_IPC_ROOT", dir.join("iceoryx2"))
        .env_remove("NOTIFY_SOCKET")
        .env_remove("RUST_LOG")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    cmd
}

fn status_lines(stdout: &str) -> Vec<&str> {
    stdout
        .lines()
        .filter(|l| l.starts_with("awm run: t="))
        .collect()
}

/// The value after `key=` in a status line.
fn field<'a>(line: &'a str, key: &str) -> Option<&'a str> {
    line.split_whitespace()
        .find_map(|w| w.strip_prefix(key)?.strip_prefix('='))
}

fn check_clean_stop(out: &Output) {
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "awm run failed: {}\nstdout:\n{stdout}\nstderr:\n{stderr}",
        out.status
    );
    let lines = status_lines(&stdout);
    assert!(
        lines.len() >= 3,
        "expected a status line per second, got:\n{stdout}"
    );
    // Once the daemon runs, the status shows tick times from its telemetry and commands flowing.
    let running: Vec<&&str> = lines.iter().filter(|l| l.contains(" Running ")).collect();
    assert!(
        !running.is_empty(),
        "the daemon never reported Running:\n{stdout}\nstderr:\n{stderr}"
    );
    let last = running.last().unwrap();
    let p50 = field(last, "p50").unwrap();
    assert!(p50.ends_with("ms"), "no tick p50 in {last:?}");
    let p50: f64 = p50.trim_end_matches("ms").parse().unwrap();
    assert!(p50 > 0.0, "tick p50 {p50} in {last:?}");
    let commands: u64 = field(last, "commands").unwrap().parse().unwrap();
    assert!(commands > 0, "no commands in {last:?}");
    assert!(field(last, "missed").is_some(), "no missed count: {last:?}");
    assert!(
        stdout.contains("last command zero: yes; arm still: yes"),
        "the arm was not left at zero:\n{stdout}"
    );
}

#[test]
fn awm_run_for_a_duration_runs_the_chain_and_leaves_the_arm_at_zero() {
    let out = awm_run("duration", &["--duration", "8"]).output().unwrap();
    check_clean_stop(&out);
    // The benchmark bundle is named as such.
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("onnx/models/realtime: RANDOM WEIGHTS"),
        "the random-weight bundle is not named as such:\n{stdout}"
    );
}

#[test]
fn ctrl_c_stops_the_daemon_then_the_driver_with_the_arm_at_zero() {
    let mut child = awm_run("sigint", &[]).spawn().unwrap();
    let stdout = child.stdout.take().unwrap();
    // Forward stdout line by line; interrupt once the daemon runs and commands flow.
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    let reader = std::thread::spawn(move || {
        for line in std::io::BufRead::lines(std::io::BufReader::new(stdout)) {
            let Ok(line) = line else { break };
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut seen = String::new();
    loop {
        let line = rx
            .recv_timeout(deadline.saturating_duration_since(Instant::now()))
            .unwrap_or_else(|_| panic!("no running status line within 120 s:\n{seen}"));
        seen.push_str(&line);
        seen.push('\n');
        if line.contains(" Running ")
            && field(&line, "commands").is_some_and(|c| c.parse::<u64>().unwrap_or(0) > 0)
            && field(&line, "p50").is_some_and(|p| p.ends_with("ms"))
        {
            break;
        }
    }
    // SAFETY: kill(2) on our own child with a valid signal.
    assert_eq!(unsafe { libc::kill(child.id() as i32, libc::SIGINT) }, 0);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(
            Instant::now() < deadline,
            "awm run did not exit after SIGINT"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut stderr = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut stderr)
        .unwrap();
    reader.join().unwrap();
    seen.extend(rx.try_iter().map(|l| l + "\n"));
    let out = Output {
        status,
        stdout: seen.into_bytes(),
        stderr: stderr.into_bytes(),
    };
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(stdout.contains("stopping awmd"), "{stdout}");
    check_clean_stop(&out);
}

#[test]
fn by_default_the_trained_water_bundle_fills_a_bottle_in_real_time() {
    let out = awm_run_bare("demo", &["--bottles", "1"]).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "awm run failed: {}\nstdout:\n{stdout}\nstderr:\n{stderr}",
        out.status
    );
    assert!(
        stdout.contains("onnx/models/water (the trained water bundle)"),
        "{stdout}"
    );
    // Each second: the scene's level, button and outcome so far, and the daemon's tick.
    let scene: Vec<&str> = stdout
        .lines()
        .filter(|l| l.starts_with("scene: t="))
        .collect();
    assert!(scene.len() >= 3, "no scene status each second:\n{stdout}");
    for key in ["level=", "button=", "outcome="] {
        assert!(
            scene.iter().all(|l| l.contains(key)),
            "{key} missing:\n{stdout}"
        );
    }
    assert!(
        scene.iter().any(|l| l.contains("button=pressed")),
        "the policy never pressed the button:\n{stdout}"
    );
    let ticks: Vec<&str> = stdout
        .lines()
        .filter(|l| l.starts_with("awm run: bottle 1 t="))
        .collect();
    assert!(
        ticks
            .iter()
            .any(|l| field(l, "p50").is_some_and(|p| p.ends_with("ms"))),
        "no tick times:\n{stdout}"
    );
    // The bottle's outcome, and the count.
    let outcome = stdout
        .lines()
        .find(|l| l.starts_with("awm run: bottle 1 (seed"))
        .unwrap_or_else(|| panic!("no outcome line:\n{stdout}"));
    assert!(
        ["success", "overflow", "time-limit"]
            .iter()
            .any(|s| outcome.contains(s)),
        "{outcome}"
    );
    assert!(stdout.contains("bottles filled"), "{stdout}");
}

/// `scripts/alsa-fifo-mic DIR` feeding a 440 Hz tone as ALSA PCM "mic" (44.1 kHz, S16, period
/// 441), until killed.
fn fifo_mic(dir: &std::path::Path) -> std::process::Child {
    let child = Command::new(root().join("scripts/alsa-fifo-mic"))
        .arg(dir)
        .args(["--name", "mic", "--rate", "44100", "--channels", "1"])
        .args(["--format", "S16_LE", "--period", "441", "--tone", "440"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !dir.join(".asoundrc").exists() {
        assert!(t0.elapsed() < Duration::from_secs(30), "no .asoundrc");
        std::thread::sleep(Duration::from_millis(20));
    }
    child
}

#[test]
fn mic_runs_the_chain_on_an_alsa_capture_device() {
    let dir = tmpdir("mic-home");
    let mut mic = fifo_mic(&dir);
    let out = awm_run(
        "mic",
        &[
            "--mic",
            "mic",
            "--mic-rate",
            "44100",
            "--mic-buffer-frames",
            "441",
            "--duration",
            "8",
        ],
    )
    .env("HOME", &dir)
    .output()
    .unwrap();
    mic.kill().ok();
    mic.wait().ok();
    // Model ticks (tick times in the status line) need a full window: the device's audio.
    check_clean_stop(&out);
}

#[test]
fn a_camera_that_cannot_be_opened_is_a_clear_error() {
    let out = awm_run("nocam", &["--camera", "/dev/video97", "--duration", "20"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let all = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(all.contains("awmd exited"), "{all}");
}

#[test]
fn a_missing_binary_folder_is_a_clear_error() {
    let out = awm_run(
        "nobin",
        &["--bin-dir", "/nonexistent/awm", "--duration", "1"],
    )
    .output()
    .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("/nonexistent/awm/awmd not found"),
        "stderr: {stderr}"
    );
}
