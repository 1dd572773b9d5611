//! `awm eval water --real-time`: the trials of `awm eval water` through the real processes, in
//! wall-clock time. Per trial, on a private iceoryx2 namespace:
//!
//! * `awm-arm --backend mock` started at the scene's tool pose (`[mock] initial_position` /
//!   `initial_orientation` of a generated arm config: the virtual eval's arm starts at rest at
//!   `Scene::tool_pose()` too);
//! * `awmd` with `[audio] source = "ipc"` (44.1 kHz) and `[camera] source = "ipc"` (RGB8 at the
//!   bundle's `camera.frame_size`), the models of `--models` (its `calib.toml` as
//!   `audio.calib`) and `pipeline.seed` = the trial's seed;
//! * once awmd's loop ticks (its first telemetry: models loaded and warmed up),
//!   `awm-water-scene --seed S`: the scene in real time, its tool following the arm's measured
//!   pose, publishing the microphone and the camera; it exits by itself when the outcome is
//!   decided or at the time limit, with its outcome in a JSON file.
//!
//! Then the daemon is stopped first (it publishes zero twists), the arm must report zero
//! velocity, then the driver is stopped — the order of `awm run` (`chain.rs`).
//!
//! Fresh processes per trial rather than one daemon for all: each trial needs the arm at its
//! own start pose (the mock arm has no reset) and the models' noise seeded by the trial's seed
//! (`pipeline.seed` is not reloadable), and a fresh daemon also starts with an empty
//! spectrogram window, no stored chunks and a streamer at rest, as a virtual trial does. The
//! cost is a model load per trial (about a second in release).

use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use awm_core::geom;
use awm_daemon::config::{
    AudioSourceKind, CameraSourceKind, DaemonConfig, DaemonToml, EMBEDDED_DEFAULT, EMBEDDED_SOURCE,
};
use awm_ipc::{ArmState, AwmNode, IpcSettings, Telemetry, TwistCommand, services};
use awm_water::{SAMPLE_RATE, Scene, SceneConfig};
use serde_json::{Value, json};

use crate::chain::{Proc, fmt_command, sibling, wait_arm_stopped};
use crate::eval::{WaterArgs, frame_size, model_dir, scene_config, trial_seeds};
use crate::eval_report::{self, Lines, LoopCounts, Results, Summary, Trial};

/// How long awmd may take to load its models and start ticking.
const DAEMON_START: Duration = Duration::from_secs(120);
/// How long the scene may run past its time limit (its start, the arm check, the JSON).
const SCENE_MARGIN: Duration = Duration::from_secs(30);

/// The iceoryx2 root of this run: `AWM_IPC_ROOT` / the default, or (an ordinary user without
/// `/run/awm`) a folder of this user's, as `awm run` does.
pub(crate) fn ipc_root() -> Result<PathBuf> {
    let base = IpcSettings::from_env();
    let s = IpcSettings::new(base.root_path.clone(), "awm_eval_rt");
    match s.ensure_root_dir() {
        Ok(()) => Ok(base.root_path),
        Err(e) if std::env::var_os(awm_ipc::config::ROOT_PATH_ENV).is_some() => Err(e)
            .with_context(|| format!("iceoryx2 root {} (AWM_IPC_ROOT)", s.root_path.display())),
        Err(_) => {
            // SAFETY: getuid(2) cannot fail.
            let uid = unsafe { libc::getuid() };
            let fallback = std::env::temp_dir()
                .join(format!("awm-{uid}"))
                .join("iceoryx2");
            IpcSettings::new(fallback.clone(), "awm_eval_rt")
                .ensure_root_dir()
                .with_context(|| format!("iceoryx2 root {}", fallback.display()))?;
            Ok(fallback)
        }
    }
}

/// The daemon configuration of the trials: the base configuration (embedded or `--config`)
/// with IPC sensors, the models, their calibration, those paths absolute (the file is written
/// elsewhere); `pipeline.seed` is set per trial.
struct TrialDaemonConfig {
    raw: DaemonToml,
}

impl TrialDaemonConfig {
    fn new(args: &WaterArgs, models: &Path, side: u32) -> Result<(Self, DaemonConfig)> {
        let (text, cfg) = match &args.config {
            Some(p) => (
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
                DaemonConfig::load(p)?,
            ),
            None => (
                EMBEDDED_DEFAULT.to_owned(),
                DaemonConfig::embedded_default()?,
            ),
        };
        let name = args
            .config
            .as_ref()
            .map_or(EMBEDDED_SOURCE.to_owned(), |p| p.display().to_string());
        let mut raw: DaemonToml =
            toml::from_str(&text).with_context(|| format!("parsing {name}"))?;
        raw.audio.source = AudioSourceKind::Ipc;
        raw.audio.wav = None;
        raw.audio.sample_rate = Some(SAMPLE_RATE);
        raw.audio.channel = 0;
        let calib = models.join("calib.toml");
        if calib.is_file() {
            raw.audio.calib = Some(calib);
        } else if let Some(c) = &cfg.audio.calib {
            raw.audio.calib = Some(c.clone());
        }
        raw.camera.source = CameraSourceKind::Ipc;
        raw.camera.width = side;
        raw.camera.height = side;
        raw.pipeline.model_dir = models.to_path_buf();
        if let Some(c) = &cfg.command.calib {
            raw.command.calib = Some(c.clone());
        }
        Ok((Self { raw }, cfg))
    }

    /// The file of the trial of `seed`, validated as awmd will.
    fn write(&self, path: &Path, seed: u64) -> Result<DaemonConfig> {
        if i64::try_from(seed).is_err() {
            bail!("--seed: the daemon's pipeline.seed is a TOML integer (at most i64::MAX)");
        }
        let mut raw = self.raw.clone();
        raw.pipeline.seed = seed;
        let text = raw
            .to_toml_string()
            .context("writing the daemon configuration")?;
        std::fs::write(path, &text).with_context(|| format!("writing {}", path.display()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        DaemonConfig::parse(&text, path, base)
            .with_context(|| format!("the generated daemon configuration {}", path.display()))
    }
}

/// The mock arm's configuration: its defaults, starting at `pose`, with the dispenser's face as
/// a rigid stop (`[mock] stop_min_m` / `stop_max_m`) when the button's axis lies along a base
/// axis (the default scene: +x, the face at x = 0.612). Like the scene's tool, the mock arm then
/// rests against the face while the policy pushes the button, instead of integrating the push
/// into a pose behind it that a retract would first have to undo.
fn arm_toml(position: [f64; 3], orientation: [f64; 4], scene: &SceneConfig) -> Result<String> {
    let mut cfg = awm_arm::Config::default();
    cfg.mock.initial_position = position;
    cfg.mock.initial_orientation = orientation;
    if let Some((axis, face)) = face_stop(scene) {
        if face.push > 0.0 {
            cfg.mock.stop_max_m[axis] = face.at;
        } else {
            cfg.mock.stop_min_m[axis] = face.at;
        }
    }
    toml::to_string(&cfg).context("writing the arm configuration")
}

/// Where the dispenser's face stops the tool along one base axis.
struct Face {
    /// The push's direction along the axis, ±1.
    push: f64,
    /// The face's coordinate on the axis: the button at its full travel, m.
    at: f64,
}

/// The base axis the button is pushed along and its face, when the button's axis is a base axis.
fn face_stop(scene: &SceneConfig) -> Option<(usize, Face)> {
    let d = &scene.dispenser;
    let a = geom::normalize(d.button_axis);
    (0..3).find(|&i| (a[i].abs() - 1.0).abs() < 1e-9).map(|i| {
        let face = Face {
            push: a[i].signum(),
            at: d.button_position_m[i] + d.button_travel_m * a[i],
        };
        (i, face)
    })
}

/// The last `n` lines of a log file.
fn tail(path: &Path, n: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

/// The value of `key=` in the `awm-arm stats:` line.
fn arm_stat(out: &str, key: &str) -> Option<u64> {
    let line = out.lines().find(|l| l.starts_with("awm-arm stats:"))?;
    let v = line
        .split_whitespace()
        .find_map(|kv| kv.strip_prefix(key)?.strip_prefix('='))?;
    match v {
        "true" => Some(1),
        "false" => Some(0),
        _ => v.parse().ok(),
    }
}

/// What the trial's topics said.
#[derive(Default)]
struct Seen {
    /// Telemetry messages since the scene started.
    ticks: u64,
    model_ticks: u64,
    missed: u64,
    last_tick: Option<u64>,
    last_telemetry: Option<Telemetry>,
    tick_ns: Vec<u64>,
    /// Twist commands since the scene started.
    commands: Vec<TwistCommand>,
    last_command: Option<TwistCommand>,
    arm: Option<ArmState>,
    bad_messages: u64,
}

type Sub<T> = iceoryx2::port::subscriber::Subscriber<awm_ipc::Svc, T, ()>;

struct Topics {
    _node: AwmNode,
    telemetry: Sub<Telemetry>,
    twist: Sub<TwistCommand>,
    arm: Sub<ArmState>,
}

impl Topics {
    fn open(settings: &IpcSettings) -> Result<Self> {
        let node = AwmNode::open(settings, "awm-eval-rt").context("opening the iceoryx2 node")?;
        Ok(Self {
            telemetry: services::subscriber(&services::telemetry(&node)?)?,
            twist: services::subscriber(&services::twist_cmd(&node)?)?,
            arm: services::subscriber(&services::arm_state(&node)?)?,
            _node: node,
        })
    }

    /// Drains every topic; `counting`: the scene runs, so ticks and commands count.
    fn poll(&self, seen: &mut Seen, counting: bool) {
        loop {
            match services::receive(&self.telemetry) {
                Ok(Some(t)) => {
                    if counting {
                        seen.ticks += 1;
                        if let Some(last) = seen.last_tick
                            && t.tick > last + 1
                        {
                            seen.missed += t.tick - last - 1;
                        }
                        seen.last_tick = Some(t.tick);
                        if t.stage_ns[awm_ipc::stage::INFER] > 0 {
                            seen.model_ticks += 1;
                            seen.tick_ns.push(t.stage_ns.iter().sum());
                        }
                    }
                    seen.last_telemetry = Some(t);
                }
                Ok(None) => break,
                Err(_) => seen.bad_messages += 1,
            }
        }
        loop {
            match services::receive(&self.twist) {
                Ok(Some(c)) => {
                    if counting {
                        seen.commands.push(c);
                    }
                    seen.last_command = Some(c);
                }
                Ok(None) => break,
                Err(_) => seen.bad_messages += 1,
            }
        }
        loop {
            match services::receive(&self.arm) {
                Ok(Some(a)) => seen.arm = Some(a),
                Ok(None) => break,
                Err(_) => seen.bad_messages += 1,
            }
        }
    }
}

/// `awm run`'s tick status line during a bottle.
fn live_line(index: usize, elapsed: Duration, seen: &Seen) -> String {
    let ms = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.1}ms"));
    let cmd = fmt_command(seen.last_command.as_ref());
    format!(
        "awm run: bottle {} t={:.0}s ticks={} model_ticks={} tick p50={} p99={} missed={} cmd {cmd}",
        index + 1,
        elapsed.as_secs_f64(),
        seen.ticks,
        seen.model_ticks,
        ms(percentile_ms(&seen.tick_ns, 0.5)),
        ms(percentile_ms(&seen.tick_ns, 0.99)),
        seen.missed,
    )
}

fn percentile_ms(v: &[u64], q: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut v = v.to_vec();
    v.sort_unstable();
    let i = ((v.len() - 1) as f64 * q).round() as usize;
    Some(v[i] as f64 / 1e6)
}

/// The binaries and settings every trial shares.
struct Setup {
    awmd: PathBuf,
    arm: PathBuf,
    scene: PathBuf,
    root: PathBuf,
    daemon: TrialDaemonConfig,
    scene_cfg: SceneConfig,
    side: u32,
    dir: PathBuf,
    log_filter: String,
    /// `awm run`'s water demo: the scene's state and a tick status line every second on stdout.
    live: bool,
}

/// Runs `awm eval water --real-time`.
pub fn run(args: &WaterArgs) -> Result<()> {
    run_with(args, false)
}

/// `awm run`'s default: `bottles` bottles of the water scene in real time with the trained
/// water bundle (the scene process as the robot's microphone, camera and arm), each second the
/// scene's level, button and outcome so far and the daemon's tick, then each bottle's outcome.
pub fn demo(bottles: u64, seed: u64) -> Result<()> {
    #[derive(clap::Parser)]
    struct Demo {
        #[command(flatten)]
        water: WaterArgs,
    }
    let trials = bottles.to_string();
    let seed = seed.to_string();
    let Demo { water } = <Demo as clap::Parser>::try_parse_from([
        "awm-run",
        "--real-time",
        "--trials",
        &trials,
        "--seed",
        &seed,
    ])?;
    let models = model_dir(&water)?;
    println!(
        "awm run: the water scene in real time ({} bottle(s), seeds {seed}..): awm-water-scene is \
         the robot's microphone, camera and arm (mock); models {} (the trained water bundle)",
        water.trials,
        models.display()
    );
    run_with(&water, true)
}

fn run_with(args: &WaterArgs, live: bool) -> Result<()> {
    let wall0 = Instant::now();
    let models = model_dir(args)?;
    let side = frame_size(&models)?;
    let (daemon, cfg) = TrialDaemonConfig::new(args, &models, side)?;
    let scene_cfg = scene_config(args)?;
    if args.jobs.is_some_and(|j| j > 1) {
        eprintln!("awm eval: --real-time runs one trial at a time (--jobs is ignored)");
    }
    let seeds = trial_seeds(args)?;
    let bin_dir = std::env::current_exe()
        .context("locating the awm executable")?
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_default();
    let dir = std::env::temp_dir().join(format!("awm-eval-rt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let setup = Setup {
        awmd: sibling(&bin_dir, "awmd")?,
        arm: sibling(&bin_dir, "awm-arm")?,
        scene: sibling(&bin_dir, "awm-water-scene")?,
        root: ipc_root()?,
        daemon,
        scene_cfg,
        side,
        dir: dir.clone(),
        log_filter: std::env::var("RUST_LOG").unwrap_or_else(|_| "warn".into()),
        live,
    };
    let calib = {
        let c = models.join("calib.toml");
        if c.is_file() {
            Some(c)
        } else {
            cfg.audio.calib
        }
    };
    let mut out = std::io::stdout().lock();
    let mut results = Results::new(match (live, args.json) {
        (true, _) => Lines::Bottles,
        (false, true) => Lines::Quiet,
        (false, false) => Lines::Trials,
    });
    let mut result = Ok(());
    for (i, &seed) in seeds.iter().enumerate() {
        match setup
            .trial(i, seed)
            .with_context(|| format!("trial {i} (seed {seed}, real time)"))
        {
            Ok(t) => results.add(&mut out, i, seed, t)?,
            Err(e) => {
                result = Err(e);
                break;
            }
        }
    }
    if result.is_ok() {
        let _ = std::fs::remove_dir_all(&dir);
    } else {
        eprintln!(
            "awm eval: the trial's files (logs, configs) are in {}",
            dir.display()
        );
    }
    result?;
    let wall = wall0.elapsed().as_secs_f64();
    let summary = Summary {
        args,
        models: &models,
        calib: calib.as_deref(),
        time_limit_s: setup.scene_cfg.time_limit_s,
        jobs: 1,
        camera_size: side,
        extra: json!({ "real_time": true }),
        wall_note: "real time".into(),
    };
    results.finish(&mut out, wall, summary)
}

impl Setup {
    fn command(&self, exe: &Path, namespace: &str, log: &Path) -> Result<Command> {
        let log =
            std::fs::File::create(log).with_context(|| format!("creating {}", log.display()))?;
        let mut c = Command::new(exe);
        c.env("RUST_LOG", &self.log_filter)
            .env("AWM_IPC_ROOT", &self.root)
            .env("AWM_IPC_NAMESPACE", namespace)
            .env_remove("NOTIFY_SOCKET")
            .stdout(Stdio::null())
            .stderr(log);
        Ok(c)
    }

    fn trial(&self, index: usize, seed: u64) -> Result<Trial> {
        let t_start = Instant::now();
        let tdir = self.dir.join(format!("trial_{index}"));
        std::fs::create_dir_all(&tdir)?;
        let namespace = format!("awm_eval_rt_{}_{index}", std::process::id());
        let settings = IpcSettings::new(self.root.clone(), namespace.clone());
        let topics = Topics::open(&settings)?;

        // The scene's start pose, for the mock arm.
        let scene =
            Scene::new(&self.scene_cfg, seed).with_context(|| format!("scene of seed {seed}"))?;
        let start = scene.tool_pose();
        let arm_cfg = tdir.join("arm.toml");
        std::fs::write(
            &arm_cfg,
            arm_toml(start.position, start.orientation, &self.scene_cfg)?,
        )?;
        let awmd_cfg = tdir.join("awmd.toml");
        self.daemon.write(&awmd_cfg, seed)?;
        let logs = |name: &str| tdir.join(format!("{name}.log"));
        let with_logs = |e: anyhow::Error| {
            let mut msg = awm_core::error_text(e.as_ref());
            for name in ["awmd", "awm-arm", "awm-water-scene"] {
                let t = tail(&logs(name), 15);
                if !t.is_empty() {
                    msg.push_str(&format!("\n--- {name}.log (last lines):\n{t}"));
                }
            }
            anyhow::anyhow!(msg)
        };

        let mut arm_cmd = self.command(&self.arm, &namespace, &logs("awm-arm"))?;
        let arm_out = tdir.join("awm-arm.out");
        arm_cmd
            .args(["--backend", "mock", "--config"])
            .arg(&arm_cfg)
            .stdout(std::fs::File::create(&arm_out)?);
        let mut arm = Proc::spawn("awm-arm", arm_cmd)?;
        let mut awmd_cmd = self.command(&self.awmd, &namespace, &logs("awmd"))?;
        awmd_cmd.arg("--config").arg(&awmd_cfg);
        let mut awmd = Proc::spawn("awmd", awmd_cmd)?;
        let mut seen = Seen::default();
        let mut scene_proc: Option<Proc> = None;
        let run = (|| -> Result<ExitStatus> {
            // The daemon ticks (models loaded, sensors subscribed): start the scene.
            let t0 = Instant::now();
            while seen.last_telemetry.is_none() {
                topics.poll(&mut seen, false);
                if let Some(s) = awmd.exited()? {
                    bail!("awmd exited during start-up ({s})");
                }
                if let Some(s) = arm.exited()? {
                    bail!("awm-arm exited during start-up ({s})");
                }
                if t0.elapsed() > DAEMON_START {
                    bail!("awmd published no telemetry within {DAEMON_START:?}");
                }
                std::thread::sleep(Duration::from_millis(5));
            }
            let mut scene_cmd = self.command(&self.scene, &namespace, &logs("awm-water-scene"))?;
            scene_cmd
                .arg("--seed")
                .arg(seed.to_string())
                .arg("--out")
                .arg(tdir.join("scene.json"))
                .arg("--time-limit")
                .arg(self.scene_cfg.time_limit_s.to_string())
                .arg("--camera-size")
                .arg(self.side.to_string());
            if self.live {
                scene_cmd
                    .args(["--status-every-ms", "1000"])
                    .stdout(Stdio::inherit());
            }
            let sp = scene_proc.insert(Proc::spawn("awm-water-scene", scene_cmd)?);
            let limit = Duration::from_secs_f64(self.scene_cfg.time_limit_s) + SCENE_MARGIN;
            let t1 = Instant::now();
            let mut next_status = t1 + Duration::from_secs(1);
            loop {
                topics.poll(&mut seen, true);
                if self.live && Instant::now() >= next_status {
                    next_status += Duration::from_secs(1);
                    println!("{}", live_line(index, t1.elapsed(), &seen));
                }
                if let Some(s) = sp.exited()? {
                    return Ok(s);
                }
                if let Some(s) = awmd.exited()? {
                    bail!("awmd exited during the trial ({s})");
                }
                if let Some(s) = arm.exited()? {
                    bail!("awm-arm exited during the trial ({s})");
                }
                if t1.elapsed() > limit {
                    bail!("awm-water-scene did not finish within {limit:?}");
                }
                std::thread::sleep(Duration::from_millis(2));
            }
        })();

        // Stop: the daemon first (zero twists, heartbeat Stopping), the arm at zero, then the
        // driver (and the scene, if it still runs after a failure).
        awmd.signal(libc::SIGTERM);
        let t2 = Instant::now();
        let awmd_status = loop {
            topics.poll(&mut seen, false);
            if let Some(s) = awmd.exited()? {
                break Some(s);
            }
            if t2.elapsed() > Duration::from_secs(10) {
                awmd.signal(libc::SIGKILL);
                break None;
            }
            std::thread::sleep(Duration::from_millis(2));
        };
        seen.arm = None;
        let still = wait_arm_stopped(|| {
            topics.poll(&mut seen, false);
            seen.arm
        });
        arm.signal(libc::SIGTERM);
        let t4 = Instant::now();
        let arm_status = loop {
            if let Some(s) = arm.exited()? {
                break Some(s);
            }
            if t4.elapsed() > Duration::from_secs(5) {
                break None;
            }
            std::thread::sleep(Duration::from_millis(2));
        };
        if let Some(sp) = scene_proc.as_mut()
            && sp.exited()?.is_none()
        {
            sp.signal(libc::SIGTERM);
        }
        let scene_status = run.map_err(with_logs)?;
        if !scene_status.success() {
            return Err(with_logs(anyhow::anyhow!(
                "awm-water-scene failed ({scene_status})"
            )));
        }
        match awmd_status {
            Some(s) if s.success() => {}
            Some(s) => return Err(with_logs(anyhow::anyhow!("awmd exited with {s}"))),
            None => bail!("awmd did not stop within 10 s of SIGTERM"),
        }
        match arm_status {
            Some(s) if s.success() => {}
            Some(s) => return Err(with_logs(anyhow::anyhow!("awm-arm exited with {s}"))),
            None => bail!("awm-arm did not stop within 5 s of SIGTERM"),
        }
        if !still {
            bail!("the arm did not report zero velocity within 3 s of the daemon's stop");
        }
        let arm_text = std::fs::read_to_string(&arm_out).unwrap_or_default();
        let scene_path = tdir.join("scene.json");
        let sj: Value = serde_json::from_str(
            &std::fs::read_to_string(&scene_path)
                .with_context(|| format!("reading {}", scene_path.display()))?,
        )
        .with_context(|| format!("parsing {}", scene_path.display()))?;
        let f = |k: &str| sj.get(k).cloned().unwrap_or(Value::Null);
        let last_zero = seen
            .last_command
            .as_ref()
            .is_some_and(|c| c.linear.iter().chain(&c.angular).all(|v| *v == 0.0));
        let counts = LoopCounts {
            ticks: seen.ticks,
            model_ticks: seen.model_ticks,
            missed: seen.missed,
            commands: &seen.commands,
        };
        let mut trial = eval_report::trial(&sj, &counts);
        let rt = json!({
            "real_time": true,
            "wall_s": t_start.elapsed().as_secs_f64(),
            "overruns": seen.last_telemetry.map_or(0, |t| t.overruns),
            "tick_p50_ms": percentile_ms(&seen.tick_ns, 0.5),
            "tick_p99_ms": percentile_ms(&seen.tick_ns, 0.99),
            "arm_commands": arm_stat(&arm_text, "commands"),
            "arm_accepted": arm_stat(&arm_text, "accepted"),
            "arm_still_at_stop": still,
            "last_command_zero": last_zero,
            "scene_audio_chunks": f("audio_chunks"),
            "scene_frames": f("frames"),
            "scene_arm_states": f("arm_states"),
            "scene_late_wakes": f("late_wakes"),
            "malformed_messages": seen.bad_messages,
            "processes_exited": true,
        });
        if let (Value::Object(dst), Value::Object(src)) = (&mut trial.json, rt) {
            dst.extend(src);
        }
        Ok(trial)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mock(text: &str) -> awm_arm::MockConfig {
        awm_arm::Config::parse(text, Path::new("arm.toml"))
            .unwrap()
            .mock
    }

    #[test]
    fn the_mock_arm_gets_the_dispenser_face_as_a_rigid_stop() {
        let mut scene = SceneConfig::default();
        let q = [0.0, 0.5f64.sqrt(), 0.0, 0.5f64.sqrt()];
        let m = mock(&arm_toml([0.45, -0.08, 0.42], q, &scene).unwrap());
        assert_eq!(
            (m.initial_position, m.initial_orientation),
            ([0.45, -0.08, 0.42], q)
        );
        let stop = m.stop_max_m;
        assert!((stop[0] - 0.612).abs() < 1e-12, "{stop:?}");
        assert_eq!(&stop[1..], &[f64::INFINITY, f64::INFINITY]);
        assert_eq!(m.stop_min_m, [f64::NEG_INFINITY; 3]);
        // Pushed along -y: a lower stop on y.
        scene.dispenser.button_axis = [0.0, -2.0, 0.0];
        let m = mock(&arm_toml([0.45, -0.08, 0.42], q, &scene).unwrap());
        let stop = m.stop_min_m;
        let y = scene.dispenser.button_position_m[1] - scene.dispenser.button_travel_m;
        assert!((stop[1] - y).abs() < 1e-12, "{stop:?}");
        assert_eq!(stop[0], f64::NEG_INFINITY);
        assert_eq!(m.stop_max_m, [f64::INFINITY; 3]);
        // An oblique axis: no stop along a base axis fits, none is set.
        scene.dispenser.button_axis = [1.0, 1.0, 0.0];
        let m = mock(&arm_toml([0.45, -0.08, 0.42], q, &scene).unwrap());
        assert_eq!(m.stop_min_m, [f64::NEG_INFINITY; 3]);
        assert_eq!(m.stop_max_m, [f64::INFINITY; 3]);
    }
}
