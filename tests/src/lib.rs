//! Helpers of the multi-process tests (`tests/tests/`, and crates' own multi-process tests such
//! as `arm/tests/`): finding (and building) the workspace's binaries and scripts, temporary
//! folders, child processes that die with the test, a private iceoryx2 root per test, a
//! watcher of the arm driver's `ArmState`, and [`skip_or_fail`]: the one way a test of the
//! workspace skips for a missing dependency (a loud SKIP locally, a failure under `CI=true`).

use std::io::Read as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use awm_core::{MonotonicClock, Timestamp};
use awm_ipc::{ArmState, AwmNode, IpcSettings, Svc, TwistCommand, services};
use iceoryx2::port::subscriber::Subscriber;

/// The workspace root.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_default()
}

/// `text` (an awmd configuration: the bundled `daemon/config/awmd.toml`, edited) with every
/// relative path value of a `wav`, `calib`, `model_dir` or `path` key that names a file or folder
/// under the workspace root made absolute into it. awmd resolves a config file's relative paths
/// against that file's folder only, so a test that writes the bundled text elsewhere needs this.
pub fn absolute_config_paths(text: &str) -> String {
    let root = root();
    let mut out = String::with_capacity(text.len() + 256);
    for line in text.split_inclusive('\n') {
        out.push_str(&absolute_path_line(&root, line).unwrap_or_else(|| line.to_owned()));
    }
    out
}

/// `line` with its path value made absolute, if it is `KEY = "relative/path"` with a path key
/// and the path exists under `root`.
fn absolute_path_line(root: &Path, line: &str) -> Option<String> {
    let (key, rest) = line.split_once('=')?;
    if !["wav", "calib", "model_dir", "path"].contains(&key.trim()) {
        return None;
    }
    let value = rest.trim_start().strip_prefix('"')?;
    let (value, tail) = value.split_once('"')?;
    let rel = Path::new(value);
    if value.is_empty() || rel.is_absolute() || !root.join(rel).exists() {
        return None;
    }
    let abs = root.join(rel).display().to_string();
    Some(format!("{key}= \"{abs}\"{tail}"))
}

/// `target/<profile>/`: where cargo puts the binaries of the profile this test was built with
/// (the test binary itself lives in `target/<profile>/deps/`).
fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap_or_default();
    exe.parent()
        .and_then(Path::parent)
        .map(Path::to_path_buf)
        .unwrap_or_default()
}

/// A binary of the workspace, current: the first call of a test process runs
/// `cargo build --workspace --all-targets` in this test's profile and target folder, which
/// resolves features exactly as `cargo test --workspace` does — so under that command (CI's) it
/// builds nothing and every dependency is compiled once, in one feature set; alone
/// (`cargo test -p <package>`) it builds what is missing. The binaries live one level above the
/// test binary (`target/<profile>/deps/`). Cargo's build lock is not held while tests run.
pub fn bin(name: &str) -> PathBuf {
    build_workspace_once();
    let path = profile_dir().join(name);
    assert!(
        path.exists(),
        "{} is not a binary of the workspace (after cargo build --workspace --all-targets)",
        path.display()
    );
    path
}

fn build_workspace_once() {
    static BUILT: Mutex<bool> = Mutex::new(false);
    let mut built = BUILT.lock().unwrap_or_else(|e| e.into_inner());
    if *built {
        return;
    }
    let dir = profile_dir();
    let profile = dir
        .file_name()
        .and_then(|p| p.to_str())
        .unwrap_or("debug")
        .to_string();
    let target_dir = dir.parent().map(Path::to_path_buf).unwrap_or_default();
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let mut cmd = Command::new(cargo);
    cmd.arg("build")
        .arg("--manifest-path")
        .arg(root().join("Cargo.toml"))
        .args(["--workspace", "--all-targets"])
        .arg("--target-dir")
        .arg(&target_dir);
    match profile.as_str() {
        "debug" => cmd.args(["--profile", "dev"]),
        "release" => cmd.arg("--release"),
        p => cmd.args(["--profile", p]),
    };
    let t0 = std::time::Instant::now();
    let out = cmd
        .stdin(Stdio::null())
        .output()
        .unwrap_or_else(|e| panic!("running cargo build --workspace --all-targets: {e}"));
    assert!(
        out.status.success(),
        "cargo build --workspace --all-targets ({profile}) failed ({}):\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!(
        "cargo build --workspace --all-targets ({profile}): {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    *built = true;
}

/// A binary of the workspace in this test's profile folder, if it is built (for tests that skip
/// themselves when it is not).
pub fn bin_if_built(name: &str) -> Option<PathBuf> {
    let path = profile_dir().join(name);
    path.exists().then_some(path)
}

/// Whether this run is CI's: `CI` is set to anything but empty, `0`, `false` or `no` (GitHub and
/// GitLab set `CI=true`, and so does `.ci/run`).
pub fn in_ci() -> bool {
    ci_is_on(std::env::var("CI").ok().as_deref())
}

/// [`in_ci`] for a value of `CI` (`None`: unset).
fn ci_is_on(value: Option<&str>) -> bool {
    value.is_some_and(|v| {
        !matches!(
            v.trim().to_ascii_lowercase().as_str(),
            "" | "0" | "false" | "no"
        )
    })
}

/// A test that cannot check what it says because something it needs is missing: `reason` names
/// what is missing and what was therefore not tested. Outside CI it writes a loud
/// `*** SKIP: <reason> ***` straight to the process's stderr (past the test harness's capture,
/// so it shows in `cargo test`'s output although the test passes) and returns; the caller then
/// returns (or goes on with the part it can check). Under CI ([`in_ci`]) it panics with the same
/// reason: a CI run never passes a test that did not run (tests/README.md, "Skips").
#[track_caller]
pub fn skip_or_fail(reason: impl std::fmt::Display) {
    use std::io::Write as _;
    if in_ci() {
        panic!(
            "{reason}\n(CI is set: a test whose dependency is missing fails instead of being \
             skipped; tests/README.md, \"Skips\")"
        );
    }
    let _ = writeln!(std::io::stderr(), "\n*** SKIP: {reason} ***\n");
}

/// A fresh, empty temporary folder for one test.
/// A test microphone signal: a linear chirp `f0 → f1` Hz (amplitude 0.4) plus seeded noise
/// (amplitude 0.05), `seconds` long at `rate`, as 16-bit mono written to `path`. Returns the
/// samples as written. Below half scale, so a fake microphone's float round trip gives back
/// exactly these integers.
pub fn chirp_wav(path: &Path, rate: u32, seconds: f64, f0: f64, f1: f64, seed: u64) -> Vec<i32> {
    use awm_audio::source::Signal;
    let n = (f64::from(rate) * seconds).round() as usize;
    let chirp = Signal::Chirp {
        f0,
        f1,
        seconds,
        amplitude: 0.4,
    }
    .render(rate, n);
    let noise = Signal::Noise {
        seed,
        amplitude: 0.05,
    }
    .render(rate, n);
    let pcm: Vec<i32> = chirp
        .iter()
        .zip(&noise)
        .map(|(a, b)| ((a + b) * 32767.0) as i32)
        .collect();
    awm_audio::wav::write_wav_int(path, &pcm, rate, 1, 16)
        .unwrap_or_else(|e| panic!("writing {}: {e}", path.display()));
    pcm
}

pub fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("awm-e2e-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap_or_default();
    d
}

/// A child process, SIGKILLed and reaped on drop.
#[derive(Debug)]
pub struct Proc {
    child: Option<Child>,
    name: String,
}

impl Proc {
    /// Wraps a spawned child; `name` is used in messages.
    pub fn new(child: Child, name: &str) -> Self {
        Self {
            child: Some(child),
            name: name.to_string(),
        }
    }

    /// Its pid.
    pub fn pid(&self) -> i32 {
        self.child.as_ref().map_or(0, |c| c.id() as i32)
    }

    /// The child (to take its stdout, for example).
    pub fn child_mut(&mut self) -> &mut Child {
        self.child.as_mut().expect("process already reaped")
    }

    /// SIGKILL + reap; returns the monotonic time just before the signal was sent.
    pub fn sigkill(&mut self) -> Timestamp {
        let mut c = self.child.take().expect("process already reaped");
        let t = MonotonicClock::now();
        c.kill().unwrap();
        c.wait().unwrap();
        t
    }

    /// Sends `signal` (e.g. `libc::SIGTERM`).
    pub fn signal(&self, signal: i32) {
        // SAFETY: kill(2) on our own child's pid with a valid signal.
        let rc = unsafe { libc::kill(self.pid(), signal) };
        assert_eq!(rc, 0, "kill({}, {signal})", self.pid());
    }

    /// Exit status if it has exited (and reaps it), else `None`.
    pub fn try_wait(&mut self) -> Option<ExitStatus> {
        let s = self.child.as_mut()?.try_wait().unwrap()?;
        Some(s)
    }

    /// Waits (≤ `timeout`) for the exit; returns status and the piped stdout (empty if not
    /// piped). Panics on timeout (after killing it).
    pub fn wait_exit(&mut self, timeout: Duration) -> (ExitStatus, String) {
        let (status, mut c) = self.reap(timeout, Duration::from_millis(5), || {});
        let mut out = String::new();
        if let Some(mut s) = c.stdout.take() {
            s.read_to_string(&mut out).ok();
        }
        (status, out)
    }

    /// Waits (≤ `timeout`) for the exit, calling `each` before every poll (to drain subscribers
    /// meanwhile, for example); returns the status. Panics on timeout (after killing it).
    pub fn wait_timeout(&mut self, timeout: Duration, each: impl FnMut()) -> ExitStatus {
        self.reap(timeout, Duration::from_millis(2), each).0
    }

    /// Polls every `poll` (calling `each` first) until the child exits, ≤ `timeout`; returns its
    /// status and the reaped child. Panics on timeout (after killing it).
    fn reap(
        &mut self,
        timeout: Duration,
        poll: Duration,
        mut each: impl FnMut(),
    ) -> (ExitStatus, Child) {
        let mut c = self.child.take().expect("process already reaped");
        let deadline = Instant::now() + timeout;
        loop {
            each();
            if let Some(s) = c.try_wait().unwrap() {
                return (s, c);
            }
            if Instant::now() > deadline {
                c.kill().ok();
                c.wait().ok();
                panic!("{} did not exit within {timeout:?}", self.name);
            }
            std::thread::sleep(poll);
        }
    }

    /// SIGTERM, then [`wait_exit`](Self::wait_exit) (≤ 10 s).
    pub fn sigterm_and_wait(&mut self) -> (ExitStatus, String) {
        self.signal(libc::SIGTERM);
        self.wait_exit(Duration::from_secs(10))
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            c.kill().ok();
            c.wait().ok();
        }
    }
}

/// One test's private world: a temp dir with its own iceoryx2 root and namespace (passed to
/// children as `AWM_IPC_ROOT` / `AWM_IPC_NAMESPACE`), config files and one log file per child.
#[derive(Debug)]
pub struct IpcEnv {
    dir: tempfile::TempDir,
    root: PathBuf,
    namespace: String,
}

impl IpcEnv {
    /// A fresh environment; `test` goes into the namespace.
    pub fn new(test: &str) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("iceoryx2");
        Self {
            dir,
            root,
            namespace: format!("t{}_{test}", std::process::id()),
        }
    }

    /// The temp dir.
    pub fn dir(&self) -> &Path {
        self.dir.path()
    }

    /// The iceoryx2 settings of this environment.
    pub fn settings(&self) -> IpcSettings {
        IpcSettings::new(&self.root, &self.namespace)
    }

    /// A node in this environment.
    pub fn node(&self, name: &str) -> AwmNode {
        AwmNode::open(&self.settings(), name).unwrap()
    }

    /// A command for `exe` with this environment's iceoryx2 variables and a null stdin.
    pub fn command(&self, exe: impl AsRef<std::ffi::OsStr>) -> Command {
        let mut c = Command::new(exe);
        c.env("AWM_IPC_ROOT", &self.root)
            .env("AWM_IPC_NAMESPACE", &self.namespace)
            .env_remove("NOTIFY_SOCKET")
            .env_remove("RUST_LOG")
            .stdin(Stdio::null());
        c
    }

    /// Writes `text` to `name` in the temp dir and returns the path.
    pub fn write(&self, name: &str, text: &str) -> PathBuf {
        let p = self.dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    /// Writes the awmd configuration `text` (the bundled one, edited) to `name` in the temp dir
    /// with its workspace-relative paths made absolute ([`absolute_config_paths`]), and returns
    /// the path: a config file's relative paths resolve against its own folder only.
    pub fn write_config(&self, name: &str, text: &str) -> PathBuf {
        self.write(name, &absolute_config_paths(text))
    }

    /// The path of `name`.log in the temp dir.
    pub fn log_path(&self, name: &str) -> PathBuf {
        self.dir.path().join(format!("{name}.log"))
    }

    /// The content of `name`.log so far.
    pub fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.log_path(name)).unwrap_or_default()
    }

    /// Spawns `exe args` with stderr into `name`.log (appended) and the given stdout.
    pub fn spawn<S: AsRef<std::ffi::OsStr>>(
        &self,
        exe: impl AsRef<std::ffi::OsStr>,
        args: &[S],
        name: &str,
        stdout: Stdio,
    ) -> Proc {
        let mut cmd = self.command(exe);
        cmd.args(args);
        self.spawn_command(cmd, name, stdout)
    }

    /// Spawns `cmd` (from [`command`](Self::command), with further arguments or variables: a
    /// `NOTIFY_SOCKET`, say) with stderr into `name`.log (appended) and the given stdout.
    /// Starts `scripts/alsa-fifo-mic` in this folder: an ALSA capture device `mic` (44.1 kHz,
    /// mono, S16_LE, 441-frame periods) fed with `wav` in real time, for an awmd with
    /// `[audio] source = "device"`, `device = "mic"`. Waits (up to 90 s) for the `.asoundrc` the
    /// script writes; its log is `log("mic")`.
    pub fn start_fifo_mic(&self, wav: &Path) -> Proc {
        let mut cmd = Command::new(root().join("scripts/alsa-fifo-mic"));
        cmd.arg(self.dir())
            .args(["--name", "mic", "--rate", "44100", "--channels", "1"])
            .args(["--format", "S16_LE", "--period", "441"])
            .arg("--wav")
            .arg(wav);
        let p = self.spawn_command(cmd, "mic", Stdio::null());
        let asoundrc = self.dir().join(".asoundrc");
        let t0 = Instant::now();
        while !asoundrc.exists() {
            assert!(
                t0.elapsed() < Duration::from_secs(90),
                "the fake microphone did not write {}:\n{}",
                asoundrc.display(),
                self.log("mic")
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        p
    }

    pub fn spawn_command(&self, mut cmd: Command, name: &str, stdout: Stdio) -> Proc {
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.log_path(name))
            .unwrap();
        let child = cmd
            .stdout(stdout)
            .stderr(log)
            .spawn()
            .unwrap_or_else(|e| panic!("spawning {name}: {e}"));
        Proc::new(child, name)
    }

    /// Waits (≤ `timeout`) until `name`.log after byte `from` contains `what`, asserting that
    /// `p` stays alive meanwhile; returns that part of the log.
    pub fn wait_log(
        &self,
        name: &str,
        p: &mut Proc,
        from: usize,
        what: &str,
        timeout: Duration,
    ) -> String {
        let deadline = Instant::now() + timeout;
        loop {
            let log = self.log(name);
            let new = log.get(from..).unwrap_or("");
            if new.contains(what) {
                return new.to_string();
            }
            assert!(
                Instant::now() < deadline,
                "no {what:?} in {name}.log within {timeout:?}:\n{log}"
            );
            assert!(p.try_wait().is_none(), "{} exited:\n{log}", p.name);
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

/// Subscribes to the arm driver's `ArmState` and to the daemon's twist commands.
pub struct ArmWatcher {
    _node: AwmNode,
    sub: Subscriber<Svc, ArmState, ()>,
    twist: Subscriber<Svc, TwistCommand, ()>,
}

impl std::fmt::Debug for ArmWatcher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ArmWatcher").finish_non_exhaustive()
    }
}

impl ArmWatcher {
    /// A watcher node in `env`.
    pub fn new(env: &IpcEnv) -> Self {
        let node = env.node("test-watcher");
        let sub = services::subscriber(&services::arm_state(&node).unwrap()).unwrap();
        let twist = services::subscriber(&services::twist_cmd(&node).unwrap()).unwrap();
        Self {
            _node: node,
            sub,
            twist,
        }
    }

    /// The first ArmState satisfying `pred` within `timeout`, with its arrival time.
    pub fn wait_for(
        &self,
        timeout: Duration,
        mut pred: impl FnMut(&ArmState) -> bool,
    ) -> Option<(Timestamp, ArmState)> {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            while let Some(s) = services::receive(&self.sub).unwrap() {
                if pred(&s) {
                    return Some((MonotonicClock::now(), s));
                }
            }
            std::thread::sleep(Duration::from_micros(200));
        }
        None
    }

    /// Every ArmState received during `d` (at least one must arrive).
    pub fn collect(&self, d: Duration) -> Vec<ArmState> {
        let mut v = Vec::new();
        self.wait_for(d, |s| {
            v.push(*s);
            false
        });
        assert!(!v.is_empty(), "no ArmState within {d:?}");
        v
    }

    /// Drops the ArmStates received so far.
    pub fn drain(&self) {
        while services::receive(&self.sub).unwrap().is_some() {}
    }

    /// The daemon's twist commands received since the last call.
    pub fn commands(&self) -> Vec<TwistCommand> {
        let mut v = Vec::new();
        while let Some(c) = services::receive(&self.twist).unwrap() {
            v.push(c);
        }
        v
    }

    /// Busy-waits (≤ 5 s) for the daemon's next twist command (the previous ones are dropped).
    pub fn next_command(&self) -> TwistCommand {
        while services::receive(&self.twist).unwrap().is_some() {}
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            if let Some(c) = services::receive(&self.twist).unwrap() {
                return c;
            }
            assert!(
                Instant::now() < deadline,
                "no twist command from the daemon"
            );
            std::hint::spin_loop();
        }
    }
}

/// The arm is in velocity mode and moving (a non-zero measured twist).
pub fn arm_moving(s: &ArmState) -> bool {
    s.mode() == Some(awm_ipc::ArmMode::Velocity)
        && s.twist_linear
            .iter()
            .chain(&s.twist_angular)
            .any(|v| *v != 0.0)
}

/// The value of `key=` in `awm-arm`'s `awm-arm stats:` line (`true` → 1, `false` → 0).
pub fn stat(out: &str, key: &str) -> u64 {
    let line = out
        .lines()
        .find(|l| l.starts_with("awm-arm stats:"))
        .unwrap_or_else(|| panic!("no stats line in {out:?}"));
    let v = line
        .split_whitespace()
        .find_map(|kv| kv.strip_prefix(&format!("{key}=")))
        .unwrap_or_else(|| panic!("no {key} in {line}"));
    v.parse().unwrap_or_else(|_| u64::from(v == "true"))
}

/// Polls `cond` every 5 ms until it returns `Some` or `within` passes.
pub fn eventually<T>(within: Duration, mut cond: impl FnMut() -> Option<T>) -> Option<T> {
    let end = Instant::now() + within;
    loop {
        if let Some(v) = cond() {
            return Some(v);
        }
        if Instant::now() >= end {
            return None;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[cfg(test)]
mod tests {
    use super::{absolute_config_paths, ci_is_on, root};

    #[test]
    fn the_bundled_config_paths_are_made_absolute_into_the_workspace_and_nothing_else() {
        let text = "wav = \"audio/tests/golden/chirp_200_4000_2s.f32.wav\"\n\
                    model_dir = \"onnx/models/realtime\"   # the bundle\n\
                    calib = \"no/such/file.toml\"\n\
                    path = \"/dev/video0\"\n\
                    level = \"info\"\n";
        let r = root().display().to_string();
        assert_eq!(
            absolute_config_paths(text),
            format!(
                "wav = \"{r}/audio/tests/golden/chirp_200_4000_2s.f32.wav\"\n\
                 model_dir = \"{r}/onnx/models/realtime\"   # the bundle\n\
                 calib = \"no/such/file.toml\"\n\
                 path = \"/dev/video0\"\n\
                 level = \"info\"\n"
            )
        );
    }

    #[test]
    fn ci_is_on_for_true_and_any_other_word_and_off_for_unset_empty_0_false_no() {
        for on in ["true", "TRUE", "1", "yes", "gitlab"] {
            assert!(ci_is_on(Some(on)), "CI={on}");
        }
        for off in ["", " ", "0", "false", "False", "no"] {
            assert!(!ci_is_on(Some(off)), "CI={off:?}");
        }
        assert!(!ci_is_on(None));
    }
}
