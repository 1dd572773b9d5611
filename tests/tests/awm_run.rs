//! The README's main job, `awm run`, as a user runs it: it starts `awm-arm` (mock arm) and `awmd`
//! as processes, prints a status line each second and, when stopped (by `--duration` or by
//! Ctrl-C = SIGINT to `awm` alone), stops the daemon first, sees the arm at zero and exits 0.
//! Every wait is a generous timeout, never a pass criterion.

use std::io::Read as _;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use awm_tests::{bin, tmpdir};

fn awm_run(name: &str, args: &[&str]) -> Command {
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
