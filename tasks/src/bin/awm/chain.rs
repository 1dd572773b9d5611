//! `awm run`: the whole chain on one machine. Starts the arm driver (`awm-arm`, mock backend
//! unless told otherwise) and the daemon (`awmd`) as child processes on a private iceoryx2
//! namespace, listens to their topics and prints one status line per second. Ctrl-C (or
//! `--duration`) stops the daemon first (it commands zero), waits until the arm reports zero
//! velocity, then stops the driver.
//!
//! The children run in their own process group, so a terminal's Ctrl-C reaches only this process
//! and the shutdown keeps its order; if this process dies, the kernel sends them SIGTERM
//! (`PR_SET_PDEATHSIG`).

use std::os::unix::process::CommandExt as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};

use awm_daemon::config::{
    AudioSourceKind, CameraSourceKind, DaemonConfig, DaemonToml, EMBEDDED_DEFAULT, EMBEDDED_SOURCE,
    V4l2Format, base_of, workspace_root,
};
use awm_ipc::{
    ArmMode, ArmState, AwmNode, Heartbeat, IpcSettings, Telemetry, TwistCommand, services,
};

/// Options of `awm run`.
///
/// Without `--config`, `--mic`, `--camera`, `--models`, `--arm-config` or a backend other than
/// the mock, `awm run` is the water demo: the trained water bundle fills `--bottles` bottles of
/// the water scene in real time (the scene process as the robot's microphone, camera and arm;
/// `awm eval water --real-time`). With any of them it runs the chain on those: a robot's
/// microphone (`--mic`), camera (`--camera`) and arm (`--backend kortex --arm-config FILE`).
#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// awmd configuration (default: the embedded one, with `--mic`, `--camera` and `--models`
    /// applied).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The microphone: an ALSA capture device (`awm devices` lists them; `[audio] source =
    /// "device"`), e.g. `hw:1,0` or `plughw:CARD=Mic,DEV=0`.
    #[arg(long, value_name = "NAME")]
    pub mic: Option<String>,
    /// The microphone's sample rate (44100, 48000, 96000 or 192000).
    #[arg(long, default_value_t = 48_000, requires = "mic")]
    pub mic_rate: u32,
    /// The microphone's sample format: i16, i24, i32 or f32.
    #[arg(long, default_value = "i16", requires = "mic")]
    pub mic_format: String,
    /// Channels to open the microphone with (the first is used).
    #[arg(long, default_value_t = 1, requires = "mic")]
    pub mic_channels: u16,
    /// The microphone's period in frames (default: the driver's).
    #[arg(long, requires = "mic")]
    pub mic_buffer_frames: Option<u32>,
    /// The camera: a V4L2 node (`/dev/videoN`: `[camera] source = "v4l2"`, YUYV at 640x480
    /// 30 fps) or a folder of PNG/JPEG images (`source = "images"`).
    #[arg(long, value_name = "PATH")]
    pub camera: Option<PathBuf>,
    /// Model bundle (default: the configuration's; the embedded configuration names the
    /// random-weight `onnx/models/realtime` bundle, for benchmarks, whose commands mean
    /// nothing). Its calib.toml, if any, is the audio calibration.
    #[arg(long, value_name = "DIR")]
    pub models: Option<PathBuf>,
    /// The water demo: how many bottles to fill.
    #[arg(long, default_value_t = 1)]
    pub bottles: u64,
    /// The water demo: the first bottle's scene seed (the default lies outside the training
    /// seeds).
    #[arg(long, default_value_t = 10_000)]
    pub seed: u64,
    /// awm-arm configuration (default: its built-in mock-arm settings).
    #[arg(long)]
    pub arm_config: Option<PathBuf>,
    /// Arm backend passed to awm-arm (`mock`, or `kortex` with an arm or awm-kortex-sim).
    #[arg(long, default_value = "mock")]
    pub backend: String,
    /// Stop by itself after this many seconds (default: run until Ctrl-C).
    #[arg(long)]
    pub duration: Option<f64>,
    /// iceoryx2 namespace of this run (default: a private one per run, so runs never collide).
    #[arg(long)]
    pub namespace: Option<String>,
    /// Folder of awmd and awm-arm (default: the folder of this executable).
    #[arg(long)]
    pub bin_dir: Option<PathBuf>,
}

impl RunArgs {
    /// No sensor, model, config or arm given: the water demo.
    fn is_demo(&self) -> bool {
        self.config.is_none()
            && self.mic.is_none()
            && self.camera.is_none()
            && self.models.is_none()
            && self.arm_config.is_none()
            && self.backend == "mock"
    }

    /// The daemon's configuration file: `--config` as given when nothing overrides it, else a
    /// copy with `--mic`, `--camera` and `--models` applied, written next to the run's iceoryx2
    /// root and validated as awmd will. The copy is the base file (`--config` or the embedded
    /// default) read into [`DaemonToml`], its relative paths made absolute against the base's
    /// own base ([`base_of`], or the workspace root for the embedded default), the fields set,
    /// written back: every path in it absolute, the command line's against this command's
    /// working directory.
    fn daemon_config(&self, near: &Path) -> Result<Option<PathBuf>> {
        if self.mic.is_none() && self.camera.is_none() && self.models.is_none() {
            let cfg = match &self.config {
                Some(p) => DaemonConfig::load(p)?,
                None => DaemonConfig::embedded_default()?,
            };
            println!("{}", models_line(&cfg.pipeline.model_dir));
            return Ok(self.config.clone());
        }
        let (text, name, base) = match &self.config {
            Some(p) => (
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
                p.display().to_string(),
                base_of(p),
            ),
            None => (
                EMBEDDED_DEFAULT.to_owned(),
                EMBEDDED_SOURCE.to_owned(),
                workspace_root(),
            ),
        };
        let mut raw: DaemonToml =
            toml::from_str(&text).with_context(|| format!("parsing {name}"))?;
        // Relative paths of the base file, made absolute: the copy lives elsewhere.
        raw.make_paths_absolute(&base);
        if let Some(mic) = &self.mic {
            let a = &mut raw.audio;
            a.source = AudioSourceKind::Device;
            a.wav = None;
            a.device = Some(mic.clone());
            a.sample_rate = Some(self.mic_rate);
            a.format = Some(
                toml::Value::String(self.mic_format.clone())
                    .try_into()
                    .with_context(|| format!("--mic-format {}", self.mic_format))?,
            );
            a.channels = Some(self.mic_channels);
            a.channel = 0;
            if let Some(n) = self.mic_buffer_frames {
                a.buffer_frames = Some(n);
            }
        }
        if let Some(cam) = &self.camera {
            let c = &mut raw.camera;
            if cam.starts_with("/dev") {
                c.source = CameraSourceKind::V4l2;
                c.path = Some(cam.clone());
                c.format = Some(V4l2Format::Yuyv);
                c.width = 640;
                c.height = 480;
                c.fps = 30.0;
            } else {
                c.source = CameraSourceKind::Images;
                c.path = Some(absolute(cam, "--camera")?);
            }
        }
        if let Some(m) = &self.models {
            let m = absolute(m, "--models")?;
            let calib = m.join("calib.toml");
            if calib.is_file() {
                raw.audio.calib = Some(calib);
            }
            raw.pipeline.model_dir = m;
        }
        let text = raw
            .to_toml_string()
            .context("writing the daemon configuration")?;
        let dir = near.parent().unwrap_or(near);
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join(format!("awm-run-{}.toml", std::process::id()));
        std::fs::write(&path, &text).with_context(|| format!("writing {}", path.display()))?;
        let cfg = DaemonConfig::load(&path).with_context(|| {
            format!("the daemon configuration of this run ({})", path.display())
        })?;
        println!("awm run: awmd configuration {}", path.display());
        println!("{}", models_line(&cfg.pipeline.model_dir));
        Ok(Some(path))
    }
}

/// A path given on the command line, absolute (a relative one is the user's, against the
/// working directory of this command): it goes into a config file elsewhere.
fn absolute(p: &Path, what: &str) -> Result<PathBuf> {
    std::path::absolute(p).with_context(|| format!("{what} {}", p.display()))
}

/// Which models drive the arm, and whether they were trained (the manifest's `trained`).
fn models_line(dir: &Path) -> String {
    let trained = std::fs::read_to_string(dir.join("manifest.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v.get("trained").and_then(serde_json::Value::as_bool));
    let what = match trained {
        Some(false) => "RANDOM WEIGHTS (a benchmark bundle): the commands mean nothing",
        Some(true) => "trained",
        None => "no `trained` field in its manifest",
    };
    format!("awm run: models {}: {what}", dir.display())
}

/// A child process, SIGKILLed and reaped if still running when dropped.
pub(crate) struct Proc {
    name: &'static str,
    child: Option<Child>,
}

impl Proc {
    pub(crate) fn spawn(name: &'static str, mut cmd: Command) -> Result<Self> {
        // SAFETY: the closure runs between fork and exec and calls only prctl(2), which is
        // async-signal-safe; it allocates nothing.
        unsafe {
            cmd.pre_exec(|| {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let child = cmd
            .process_group(0)
            .stdin(Stdio::null())
            .spawn()
            .with_context(|| format!("starting {name} ({:?})", cmd.get_program()))?;
        Ok(Self {
            name,
            child: Some(child),
        })
    }

    fn pid(&self) -> Option<i32> {
        self.child.as_ref().map(|c| c.id() as i32)
    }

    pub(crate) fn signal(&self, signal: libc::c_int) {
        if let Some(pid) = self.pid() {
            // SAFETY: kill(2) on our own, not yet reaped child.
            unsafe { libc::kill(pid, signal) };
        }
    }

    /// The exit status if the child has exited (reaps it).
    pub(crate) fn exited(&mut self) -> Result<Option<ExitStatus>> {
        let Some(c) = self.child.as_mut() else {
            return Ok(None);
        };
        let s = c
            .try_wait()
            .with_context(|| format!("waiting for {}", self.name))?;
        if s.is_some() {
            self.child = None;
        }
        Ok(s)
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

/// What the topics said so far.
#[derive(Default)]
struct View {
    tick_ns: Vec<u64>,
    last_telemetry: Option<Telemetry>,
    heartbeat: Option<Heartbeat>,
    command: Option<TwistCommand>,
    commands: u64,
    arm: Option<ArmState>,
    bad_messages: u64,
}

impl View {
    fn percentile_ms(&self, q: f64) -> Option<f64> {
        if self.tick_ns.is_empty() {
            return None;
        }
        let mut v = self.tick_ns.clone();
        v.sort_unstable();
        let i = ((v.len() - 1) as f64 * q).round() as usize;
        Some(v[i] as f64 / 1e6)
    }

    fn status_line(&self, elapsed: Duration) -> String {
        let ms = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.1}ms"));
        let state = self
            .heartbeat
            .and_then(|h| h.state())
            .map_or("-".to_string(), |s| format!("{s:?}"));
        let (ticks, missed) = self.last_telemetry.map_or((0, 0), |t| (t.tick, t.overruns));
        let cmd = fmt_command(self.command.as_ref());
        let arm = self.arm.map_or("-".to_string(), |a| {
            let mode = a.mode().map_or("?".to_string(), |m| format!("{m:?}"));
            format!(
                "{mode} p=[{:.3} {:.3} {:.3}]",
                a.position[0], a.position[1], a.position[2]
            )
        });
        format!(
            "awm run: t={:>4.0}s {state} ticks={ticks} tick p50={} p99={} missed={missed} \
             commands={} cmd {cmd} arm {arm}",
            elapsed.as_secs_f64(),
            ms(self.percentile_ms(0.5)),
            ms(self.percentile_ms(0.99)),
            self.commands,
        )
    }
}

/// A twist command for a status line: `v=[..] w=[..]`, or `-` before the first.
pub(crate) fn fmt_command(c: Option<&TwistCommand>) -> String {
    c.map_or("-".to_string(), |c| {
        format!(
            "v=[{:+.3} {:+.3} {:+.3}] w=[{:+.3} {:+.3} {:+.3}]",
            c.linear[0], c.linear[1], c.linear[2], c.angular[0], c.angular[1], c.angular[2]
        )
    })
}

/// The folder of the workspace binaries awm starts: `explicit` (`--bin-dir`), else awm's own.
pub(crate) fn bin_dir(explicit: Option<&PathBuf>) -> Result<PathBuf> {
    Ok(match explicit {
        Some(d) => d.clone(),
        None => std::env::current_exe()
            .context("locating the awm executable")?
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default(),
    })
}

pub(crate) fn sibling(bin_dir: &Path, name: &str) -> Result<PathBuf> {
    let p = bin_dir.join(name);
    if !p.is_file() {
        bail!(
            "{} not found: build the workspace's binaries first (`cargo build --release --bins`, \
             or run through ./scripts/awm, which does)",
            p.display()
        );
    }
    Ok(p)
}

fn is_zero(c: &TwistCommand) -> bool {
    c.linear.iter().chain(&c.angular).all(|v| *v == 0.0)
}

pub(crate) fn arm_still(a: &ArmState) -> bool {
    a.twist_linear
        .iter()
        .chain(&a.twist_angular)
        .all(|v| *v == 0.0)
}

/// Polls `newest` (the newest arm state, if any) for up to 3 s until the arm reports zero
/// velocity outside velocity mode: whether it did.
pub(crate) fn wait_arm_stopped(mut newest: impl FnMut() -> Option<ArmState>) -> bool {
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(3) {
        if newest().is_some_and(|a| arm_still(&a) && a.mode() != Some(ArmMode::Velocity)) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    false
}

/// Runs the chain until Ctrl-C or `--duration`; an error if a child failed or the arm was not
/// seen at zero at the end.
pub fn run(args: RunArgs) -> Result<()> {
    if args.is_demo() {
        if args.duration.is_some() {
            bail!(
                "--duration: only with the chain (--config, --mic, --camera or --models); the water demo runs --bottles"
            );
        }
        return crate::eval_rt::demo(args.bottles, args.seed);
    }
    let interrupted = &awm_rt::signals::install(awm_rt::signals::Reload::No)?.terminate;
    let bin_dir = bin_dir(args.bin_dir.as_ref())?;
    let awmd_exe = sibling(&bin_dir, "awmd")?;
    let arm_exe = sibling(&bin_dir, "awm-arm")?;

    let base = IpcSettings::from_env();
    let namespace = args
        .namespace
        .clone()
        .unwrap_or_else(|| format!("awm_run_{}", std::process::id()));
    let mut settings = IpcSettings::new(base.root_path.clone(), namespace.clone());
    if let Err(e) = settings.ensure_root_dir() {
        // The systemd default (/run/awm/iceoryx2) needs root or the unit's RuntimeDirectory; an
        // ordinary user's `awm run` falls back to a folder of its own unless AWM_IPC_ROOT says
        // where.
        if std::env::var_os(awm_ipc::config::ROOT_PATH_ENV).is_some() {
            return Err(e).with_context(|| {
                format!(
                    "iceoryx2 root {} (AWM_IPC_ROOT)",
                    settings.root_path.display()
                )
            });
        }
        // SAFETY: getuid(2) cannot fail.
        let uid = unsafe { libc::getuid() };
        let fallback = std::env::temp_dir()
            .join(format!("awm-{uid}"))
            .join("iceoryx2");
        println!(
            "awm run: cannot use {} ({e}); using {} instead",
            settings.root_path.display(),
            fallback.display()
        );
        settings = IpcSettings::new(fallback, namespace.clone());
        settings
            .ensure_root_dir()
            .with_context(|| format!("iceoryx2 root {}", settings.root_path.display()))?;
    }
    let node = AwmNode::open(&settings, "awm-run").context("opening the iceoryx2 node")?;
    let telemetry = services::subscriber(&services::telemetry(&node)?)?;
    let heartbeat = services::subscriber(&services::heartbeat(&node)?)?;
    let twist = services::subscriber(&services::twist_cmd(&node)?)?;
    let arm_state = services::subscriber(&services::arm_state(&node)?)?;
    println!(
        "awm run: iceoryx2 root {} namespace {namespace}; starting awm-arm ({}) and awmd",
        settings.root_path.display(),
        args.backend
    );

    // The children's own per-second status logs would interleave with ours: warnings and errors
    // only, unless the user asks for more with RUST_LOG.
    let log_filter = std::env::var("RUST_LOG").unwrap_or_else(|_| "warn".to_string());
    let env = |cmd: &mut Command| {
        cmd.env("RUST_LOG", &log_filter)
            .env("AWM_IPC_ROOT", &settings.root_path)
            .env("AWM_IPC_NAMESPACE", &namespace)
            .env_remove("NOTIFY_SOCKET");
    };
    let mut arm_cmd = Command::new(&arm_exe);
    arm_cmd.arg("--backend").arg(&args.backend);
    if let Some(c) = &args.arm_config {
        arm_cmd.arg("--config").arg(c);
    }
    env(&mut arm_cmd);
    let mut arm = Proc::spawn("awm-arm", arm_cmd)?;
    let mut awmd_cmd = Command::new(&awmd_exe);
    if let Some(c) = args.daemon_config(&settings.root_path)? {
        awmd_cmd.arg("--config").arg(c);
    }
    env(&mut awmd_cmd);
    let mut awmd = Proc::spawn("awmd", awmd_cmd)?;

    let start = Instant::now();
    let mut view = View::default();
    let mut next_status = start + Duration::from_secs(1);
    let deadline = args.duration.map(|s| start + Duration::from_secs_f64(s));
    let poll = |view: &mut View| {
        while let Ok(r) = services::receive(&telemetry) {
            match r {
                Some(t) => {
                    // Tick times of the ticks that ran the models; the ones that skipped (window
                    // still filling, stale camera) carry no stage times.
                    if t.stage_ns[awm_ipc::stage::INFER] > 0 {
                        view.tick_ns.push(t.stage_ns.iter().sum());
                    }
                    view.last_telemetry = Some(t);
                }
                None => break,
            }
        }
        loop {
            match services::receive(&heartbeat) {
                Ok(Some(h)) => view.heartbeat = Some(h),
                Ok(None) => break,
                Err(_) => view.bad_messages += 1,
            }
        }
        loop {
            match services::receive(&twist) {
                Ok(Some(c)) => {
                    view.command = Some(c);
                    view.commands += 1;
                }
                Ok(None) => break,
                Err(_) => view.bad_messages += 1,
            }
        }
        loop {
            match services::receive(&arm_state) {
                Ok(Some(a)) => view.arm = Some(a),
                Ok(None) => break,
                Err(_) => view.bad_messages += 1,
            }
        }
    };

    // Run.
    let mut failure: Option<String> = None;
    loop {
        poll(&mut view);
        if let Some(s) = awmd.exited()? {
            failure = Some(format!("awmd exited on its own ({s})"));
            break;
        }
        if let Some(s) = arm.exited()? {
            failure = Some(format!("awm-arm exited on its own ({s})"));
            break;
        }
        if interrupted.load(Ordering::SeqCst) || deadline.is_some_and(|d| Instant::now() >= d) {
            break;
        }
        let now = Instant::now();
        if now >= next_status {
            println!("{}", view.status_line(now - start));
            next_status += Duration::from_secs(1);
        }
        std::thread::sleep(Duration::from_millis(5));
    }

    // Stop: the daemon first (it publishes zero twists and Stopping), then wait for the arm to
    // report zero velocity, then the driver.
    println!("awm run: stopping awmd");
    awmd.signal(libc::SIGTERM);
    let t0 = Instant::now();
    let awmd_status = loop {
        poll(&mut view);
        if let Some(s) = awmd.exited()? {
            break Some(s);
        }
        if t0.elapsed() > Duration::from_secs(10) {
            awmd.signal(libc::SIGKILL);
            failure.get_or_insert_with(|| "awmd did not stop within 10 s of SIGTERM".into());
            break None;
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    if let Some(s) = awmd_status
        && !s.success()
    {
        failure.get_or_insert_with(|| format!("awmd exited with {s}"));
    }
    // Only states measured after the daemon's exit count.
    view.arm = None;
    let still = wait_arm_stopped(|| {
        poll(&mut view);
        view.arm
    });
    arm.signal(libc::SIGTERM);
    let t2 = Instant::now();
    loop {
        if let Some(s) = arm.exited()? {
            if !s.success() {
                failure.get_or_insert_with(|| format!("awm-arm exited with {s}"));
            }
            break;
        }
        if t2.elapsed() > Duration::from_secs(5) {
            failure.get_or_insert_with(|| "awm-arm did not stop within 5 s of SIGTERM".into());
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let last_zero = view.command.as_ref().is_some_and(is_zero);
    println!("{}", view.status_line(start.elapsed()));
    println!(
        "awm run: stopped; last command zero: {}; arm still: {}; ticks with telemetry: {}; \
         malformed messages: {}",
        if last_zero { "yes" } else { "no" },
        if still { "yes" } else { "no" },
        view.tick_ns.len(),
        view.bad_messages
    );
    if let Some(f) = failure {
        bail!("{f}");
    }
    if view.command.is_some() && !last_zero {
        bail!("the last command awmd published was not zero");
    }
    if !still {
        bail!("the arm did not report zero velocity within 3 s of the daemon's stop");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser as _;

    #[derive(clap::Parser)]
    struct Cli {
        #[command(flatten)]
        run: RunArgs,
    }

    fn run_args(args: &[&str]) -> RunArgs {
        Cli::try_parse_from(std::iter::once("awm-run").chain(args.iter().copied()))
            .unwrap()
            .run
    }

    #[test]
    fn the_run_config_is_the_base_file_typed_with_every_path_absolute() {
        let root = workspace_root();
        let dir = tempfile::tempdir().unwrap();
        // A config file naming its WAV and arm calibration beside it, relatively.
        let wav = "audio/tests/golden/chirp_200_4000_2s.f32.wav";
        std::fs::copy(root.join(wav), dir.path().join("mic.wav")).unwrap();
        std::fs::copy(
            root.join("calib/arm/kinova_gen3.toml"),
            dir.path().join("arm.toml"),
        )
        .unwrap();
        std::fs::create_dir(dir.path().join("frames")).unwrap();
        let text = EMBEDDED_DEFAULT
            .replace(&format!("wav = \"{wav}\""), "wav = \"mic.wav\"")
            .replace("calib/arm/kinova_gen3.toml", "arm.toml");
        assert!(text.contains("\"mic.wav\"") && text.contains("\"arm.toml\""));
        let base = dir.path().join("base.toml");
        std::fs::write(&base, text).unwrap();
        let models = root.join("onnx/models/realtime");
        let near = dir.path().join("run/iceoryx2");
        let frames = dir.path().join("frames");
        let args = run_args(&[
            "--config",
            base.to_str().unwrap(),
            "--models",
            models.to_str().unwrap(),
            "--camera",
            frames.to_str().unwrap(),
        ]);
        let path = args.daemon_config(&near).unwrap().unwrap();
        assert_eq!(path.parent(), Some(dir.path().join("run").as_path()));
        let raw: DaemonToml = toml::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(raw.audio.wav, Some(dir.path().join("mic.wav")));
        assert_eq!(raw.command.calib, Some(dir.path().join("arm.toml")));
        assert_eq!(raw.pipeline.model_dir, models);
        assert_eq!(raw.camera.source, CameraSourceKind::Images);
        assert_eq!(raw.camera.path, Some(frames));
        // Everything else is the base file's (whose model_dir would not resolve beside it:
        // --models replaced it).
        let base_raw: DaemonToml =
            toml::from_str(&std::fs::read_to_string(&base).unwrap()).unwrap();
        assert_eq!(raw.control, base_raw.control);
        assert_eq!(raw.command.rate_hz, base_raw.command.rate_hz);
        assert_eq!(raw.telemetry, base_raw.telemetry);
    }
}
