//! `awm-water-operator`: a scripted human at a SpaceMouse, recording demonstrations of the water
//! scene with `awm record` (water/README.md, "Teaching it by demonstration"; run by
//! `scripts/bench-teach`).
//!
//! Per episode `i` (seed `S + i`), on a private iceoryx2 namespace:
//!
//! * `awm-arm --backend mock` started at the scene's tool pose (`Scene::tool_pose` of the seed:
//!   `awm-water-scene` refuses any other start) with the dispenser's face as its rigid stop, as
//!   `awm eval water --real-time` does;
//! * `awm record --config AWMD.toml --out DIR` (it starts awmd in teleop mode; the config has
//!   `[audio] source = "ipc"`, `[camera] source = "ipc"` and a `[teleop]` SpaceMouse on this
//!   operator's socket);
//! * a stand-in spacenavd: this process listens on the socket awmd's teleop thread connects to
//!   and speaks spacenavd's protocol 0 (32-byte events of eight native-endian i32: motion
//!   `0, x, y, z, rx, ry, rz, period`, button press `1, n`, release `2, n`);
//! * `awm-water-scene --seed S+i --status-every-ms 20` as microphone, camera and the arm's world.
//!   The operator reads the scene's status lines (time, level, button, water): the privileged
//!   level is what the human sees through the bottle. Nothing of it reaches awmd or the dataset,
//!   which hold only what awmd's sensors and the arm published.
//!
//! The human: presses start, holds the dead-man and pushes the puck along +z (the tool's z axis
//! is the button's axis, base +x) until the button is pressed, holds it while the bottle fills,
//! and pulls back when the level, extrapolated `--lead-s` ahead at its recent rate, reaches
//! `--target-level` (the water keeps running for the valve's release delay after the button
//! comes up, so a human who lets go "at full" overflows). A fill that stops short of 90 % is
//! topped up with another press. With `--early-release-fraction F` the operator lets go early on
//! purpose in that fraction of the episodes (the first release aimed at a level drawn from
//! `--early-release-level`, default 0.70-0.85) and then tops up: a teacher demonstrating the
//! recovery from letting go too soon. When the scene has decided (its process exits) the operator
//! releases the dead-man, presses stop, then success or failure as the scene's outcome says, then
//! quit; `awm record` commits the episode and exits, and the arm driver is stopped.
//!
//! Prints one JSON line per episode on stdout and a summary object at the end (`--summary`).

use awm_teleop::spacenav::SpnavEvent;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use awm_water::rng::SplitMix64;
use awm_water::{Scene, SceneConfig};
use serde_json::{Value, json};

#[derive(Debug, clap::Parser)]
#[command(about = "A scripted SpaceMouse operator recording water-scene demonstrations")]
struct Args {
    /// Episodes to record.
    #[arg(long, default_value_t = 4)]
    episodes: u64,
    /// Seed of the first episode (episode i uses seed + i).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The dataset folder `awm record` writes (created, or appended to).
    #[arg(long)]
    out: PathBuf,
    /// awmd's configuration for `awm record` (IPC sensors, `[teleop]` on `--socket`).
    #[arg(long)]
    config: PathBuf,
    /// The stand-in spacenavd's socket (the path in the config's `[teleop.spacenav] socket`).
    #[arg(long)]
    socket: PathBuf,
    /// Folder with `awm`, `awm-arm` and `awm-water-scene`.
    #[arg(long)]
    bin_dir: PathBuf,
    /// Folder for the logs and per-episode files.
    #[arg(long)]
    work: PathBuf,
    /// The level the operator aims the water's stop at (the success window is 0.90-1.00).
    #[arg(long, default_value_t = 0.95)]
    target_level: f64,
    /// How far ahead the operator extrapolates the level when deciding to pull back, s (the
    /// release delay, the retract and the command path's latency).
    #[arg(long, default_value_t = 0.85)]
    lead_s: f64,
    /// Fraction of the episodes in which the operator lets go early on purpose (at a level drawn
    /// from `--early-release-level`) and then tops the bottle up by its rule: demonstrations of
    /// the recovery a policy needs after letting go too soon (a second press), which the
    /// operator's own releases almost never show. Chosen per seed, so the same seeds give the
    /// same episodes. 0 = never.
    #[arg(long, default_value_t = 0.0)]
    early_release_fraction: f64,
    /// The range the early release's target level is drawn from, `MIN,MAX` (below the 0.90 band).
    #[arg(long, default_value = "0.70,0.85", value_parser = parse_range)]
    early_release_level: (f64, f64),
    /// The task string of the episodes.
    #[arg(long, default_value = "fill the bottle")]
    task: String,
    /// Write the summary JSON here too.
    #[arg(long)]
    summary: Option<PathBuf>,
}

fn parse_range(text: &str) -> std::result::Result<(f64, f64), String> {
    let (a, b) = text
        .split_once(',')
        .ok_or_else(|| format!("{text:?}: MIN,MAX"))?;
    let lo: f64 = a.trim().parse().map_err(|e| format!("{a:?}: {e}"))?;
    let hi: f64 = b.trim().parse().map_err(|e| format!("{b:?}: {e}"))?;
    if !(0.0 < lo && lo <= hi && hi < 0.9) {
        return Err(format!(
            "{text:?}: need 0 < MIN <= MAX < 0.90 (below the success band)"
        ));
    }
    Ok((lo, hi))
}

/// XOR'd into the episode's seed for the early release's draws (whether, and at what level).
const EARLY_RELEASE_STREAM: u64 = 0x0e41_7e1e_a5e0_0000;

/// Buttons of the operator's SpaceMouse (the config's `[teleop.mapping]`).
const DEADMAN: i32 = 0;
const START: i32 = 1;
const STOP: i32 = 2;
const SUCCESS: i32 = 3;
const FAILURE: i32 = 4;
const QUIT: i32 = 5;
/// Full deflection of the puck in spacenavd's counts (the mapping's `full_scale`).
const FULL: i32 = 350;
/// The operator re-sends the puck's state this often (spacenavd's repeat-interval).
const REPEAT: Duration = Duration::from_millis(50);
const START_TIMEOUT: Duration = Duration::from_secs(60);

/// spacenavd's protocol-0 event (awm-teleop's own encoder): kind 0 the puck's z deflection
/// (repeat period in ms), 1 press, 2 release of button `a`.
fn encode(kind: i32, a: i32, z: i32) -> [u8; 32] {
    match kind {
        0 => SpnavEvent::Motion([0, 0, z, 0, 0, 0], REPEAT.as_millis() as i32),
        1 => SpnavEvent::Press(a),
        _ => SpnavEvent::Release(a),
    }
    .encode()
}

/// The stand-in SpaceMouse: the connection awmd opened, and the puck's z deflection.
struct Puck {
    conn: UnixStream,
    z: i32,
    held: bool,
    next: Instant,
}

impl Puck {
    fn send(&mut self, kind: i32, a: i32, z: i32) -> Result<()> {
        self.conn
            .write_all(&encode(kind, a, z))
            .context("writing to awmd's spacenav connection")
    }
    fn press(&mut self, button: i32) -> Result<()> {
        self.send(1, button, 0)?;
        std::thread::sleep(Duration::from_millis(30));
        self.send(2, button, 0)?;
        std::thread::sleep(Duration::from_millis(60));
        Ok(())
    }
    /// `press` for the button that ends the session (quit): awmd acts on the press and may have
    /// closed the connection before the release is written, so a broken pipe or a reset on the
    /// release is the expected end, not an error (whether awm record then exits is checked by
    /// the caller).
    fn press_last(&mut self, button: i32) -> Result<()> {
        self.send(1, button, 0)?;
        std::thread::sleep(Duration::from_millis(30));
        match self.conn.write_all(&encode(2, button, 0)) {
            Err(e)
                if !matches!(
                    e.kind(),
                    std::io::ErrorKind::BrokenPipe | std::io::ErrorKind::ConnectionReset
                ) =>
            {
                Err(e).context("writing to awmd's spacenav connection")
            }
            _ => Ok(()),
        }
    }
    fn hold(&mut self, on: bool) -> Result<()> {
        if on != self.held {
            self.send(if on { 1 } else { 2 }, DEADMAN, 0)?;
            self.held = on;
        }
        if !on {
            self.set(0)?;
        }
        Ok(())
    }
    fn set(&mut self, z: i32) -> Result<()> {
        self.z = z;
        self.next = Instant::now() + REPEAT;
        self.send(0, 0, z)
    }
    /// Re-sends the puck's state when due.
    fn pump(&mut self) -> Result<()> {
        if Instant::now() >= self.next {
            let z = self.z;
            self.set(z)?;
        }
        Ok(())
    }
}

/// One status line of `awm-water-scene --status-every-ms`.
#[derive(Debug, Clone, Copy)]
struct SceneStatus {
    /// Seconds: the line's scene time (0.1 s resolution), replaced by its arrival time.
    t: f64,
    level: f64,
    pressed: bool,
    flowing: bool,
    running: bool,
}

fn parse_status(line: &str) -> Option<SceneStatus> {
    let rest = line.strip_prefix("scene: ")?;
    let mut s = SceneStatus {
        t: f64::NAN,
        level: f64::NAN,
        pressed: false,
        flowing: false,
        running: false,
    };
    for kv in rest.split_whitespace() {
        let (k, v) = kv.split_once('=')?;
        match k {
            "t" => s.t = v.trim_end_matches('s').parse().ok()?,
            "level" => s.level = v.parse().ok()?,
            "button" => s.pressed = v == "pressed",
            "water" => s.flowing = v == "flowing",
            "outcome" => s.running = v == "running",
            _ => {}
        }
    }
    Some(s)
}

/// A child process that is stopped (SIGTERM, then SIGKILL) when dropped.
struct Proc {
    name: &'static str,
    child: Child,
}

impl Proc {
    fn spawn(name: &'static str, mut cmd: Command) -> Result<Self> {
        let child = cmd.spawn().with_context(|| format!("starting {name}"))?;
        Ok(Self { name, child })
    }
    fn exited(&mut self) -> Result<Option<std::process::ExitStatus>> {
        self.child
            .try_wait()
            .with_context(|| format!("waiting for {}", self.name))
    }
    fn terminate(&mut self) -> Result<Option<std::process::ExitStatus>> {
        if let Some(s) = self.exited()? {
            return Ok(Some(s));
        }
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let t = Instant::now();
        while t.elapsed() < Duration::from_secs(10) {
            if let Some(s) = self.exited()? {
                return Ok(Some(s));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
        Ok(None)
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.terminate();
    }
}

fn arm_toml(position: [f64; 3], orientation: [f64; 4], scene: &SceneConfig) -> Result<String> {
    let d = &scene.dispenser;
    let a = d.button_axis;
    let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    let axis = (0..3).find(|&i| ((a[i] / n).abs() - 1.0).abs() < 1e-9);
    let mut stop_max = ["inf".to_string(), "inf".into(), "inf".into()];
    let mut stop_min = ["-inf".to_string(), "-inf".into(), "-inf".into()];
    match axis {
        Some(i) => {
            let at = d.button_position_m[i] + d.button_travel_m * a[i] / n;
            if a[i] > 0.0 {
                stop_max[i] = format!("{at:?}");
            } else {
                stop_min[i] = format!("{at:?}");
            }
        }
        None => bail!("the button's axis {a:?} is not a base axis: no rigid stop for the mock arm"),
    }
    Ok(format!(
        "[mock]\ninitial_position = [{:?}, {:?}, {:?}]\ninitial_orientation = [{:?}, {:?}, {:?}, {:?}]\n\
         stop_min_m = [{}]\nstop_max_m = [{}]\n",
        position[0],
        position[1],
        position[2],
        orientation[0],
        orientation[1],
        orientation[2],
        orientation[3],
        stop_min.join(", "),
        stop_max.join(", "),
    ))
}

fn file_has(path: &Path, what: &str) -> bool {
    std::fs::read_to_string(path).is_ok_and(|t| t.contains(what))
}

fn tail(path: &Path, n: usize) -> String {
    let t = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = t.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

struct Setup {
    args: Args,
    scene_cfg: SceneConfig,
    namespace_base: String,
}

impl Setup {
    fn command(&self, exe: &str, namespace: &str) -> Command {
        let mut c = Command::new(self.args.bin_dir.join(exe));
        c.env("AWM_IPC_NAMESPACE", namespace)
            .env_remove("NOTIFY_SOCKET")
            .stdin(Stdio::null());
        c
    }

    fn episode(&self, index: u64, listener: &UnixListener) -> Result<Value> {
        let t_episode = Instant::now();
        let seed = self.args.seed + index;
        let dir = self.args.work.join(format!("episode_{index}"));
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let log = |name: &str| dir.join(format!("{name}.log"));
        let file = |p: PathBuf| -> Result<std::fs::File> {
            std::fs::File::create(&p).with_context(|| format!("creating {}", p.display()))
        };
        let namespace = format!("{}_{index}", self.namespace_base);

        let scene = Scene::new(&self.scene_cfg, seed).with_context(|| format!("scene {seed}"))?;
        let start = scene.tool_pose();
        let arm_cfg = dir.join("arm.toml");
        std::fs::write(
            &arm_cfg,
            arm_toml(start.position, start.orientation, &self.scene_cfg)?,
        )
        .with_context(|| format!("writing {}", arm_cfg.display()))?;

        let mut arm_cmd = self.command("awm-arm", &namespace);
        arm_cmd
            .args(["--backend", "mock", "--config"])
            .arg(&arm_cfg)
            .stdout(file(dir.join("awm-arm.out"))?)
            .stderr(file(log("awm-arm"))?);
        let mut arm = Proc::spawn("awm-arm", arm_cmd)?;

        let rec_out = dir.join("awm-record.out");
        let rec_log = log("awm-record");
        let mut rec_cmd = self.command("awm", &namespace);
        rec_cmd
            .args(["record", "--config"])
            .arg(&self.args.config)
            .arg("--out")
            .arg(&self.args.out)
            .args(["--task", &self.args.task, "--label-grace-s", "1"])
            .stdout(file(rec_out.clone())?)
            .stderr(file(rec_log.clone())?);
        let mut rec = Proc::spawn("awm record", rec_cmd)?;
        let fail = |msg: String| {
            anyhow::anyhow!(
                "episode {index} (seed {seed}): {msg}\n--- awm record stdout:\n{}\n--- awm record \
                 stderr (awmd's log):\n{}\n--- awm-arm:\n{}",
                tail(&rec_out, 10),
                tail(&rec_log, 20),
                tail(&log("awm-arm"), 10)
            )
        };

        // awmd's teleop thread connects to the stand-in spacenavd at start-up.
        let t0 = Instant::now();
        let conn = loop {
            match listener.accept() {
                Ok((s, _)) => break s,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
                Err(e) => return Err(e).context("accepting awmd's spacenav connection"),
            }
            if let Some(s) = rec.exited()? {
                return Err(fail(format!(
                    "awm record exited before awmd connected ({s})"
                )));
            }
            if t0.elapsed() > START_TIMEOUT {
                return Err(fail("awmd did not connect to the spacenav socket".into()));
            }
            std::thread::sleep(Duration::from_millis(5));
        };
        conn.set_nonblocking(false)?;
        let mut puck = Puck {
            conn,
            z: 0,
            held: false,
            next: Instant::now(),
        };
        let t_awmd = t0.elapsed().as_secs_f64();

        // The scene: microphone, camera and the world of the arm.
        let scene_json = dir.join("scene.json");
        let mut scene_cmd = self.command("awm-water-scene", &namespace);
        scene_cmd
            .arg("--seed")
            .arg(seed.to_string())
            .arg("--out")
            .arg(&scene_json)
            .args(["--camera-size", "112", "--status-every-ms", "20"])
            .stdout(Stdio::piped())
            .stderr(file(log("awm-water-scene"))?);
        let mut scene_proc = Proc::spawn("awm-water-scene", scene_cmd)?;
        let stdout = scene_proc
            .child
            .stdout
            .take()
            .context("the scene's stdout")?;
        let (tx, rx) = mpsc::channel::<String>();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });

        // awmd runs once its first audio window is full (from the scene's microphone).
        let t1 = Instant::now();
        while !file_has(&rec_log, "heartbeat Running") {
            puck.pump()?;
            if let Some(s) = rec.exited()? {
                return Err(fail(format!("awm record exited during start-up ({s})")));
            }
            if let Some(s) = scene_proc.exited()? {
                return Err(fail(format!(
                    "awm-water-scene exited during start-up ({s}): {}",
                    tail(&log("awm-water-scene"), 5)
                )));
            }
            if t1.elapsed() > START_TIMEOUT {
                return Err(fail("awmd's heartbeat never became Running".into()));
            }
            while rx.try_recv().is_ok() {}
            std::thread::sleep(Duration::from_millis(10));
        }
        while !file_has(&rec_out, "recording into") {
            if t1.elapsed() > START_TIMEOUT {
                return Err(fail("awm record never said it records".into()));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let t_ready = t0.elapsed().as_secs_f64();

        // The human.
        puck.press(START)?;
        puck.hold(true)?;
        puck.set(FULL)?;
        #[derive(Debug, PartialEq)]
        enum Phase {
            Approach,
            Hold,
            Retract(Instant),
            Wait,
        }
        let mut phase = Phase::Approach;
        let mut history: Vec<(f64, f64)> = Vec::new();
        // The first release's target: early on purpose in a drawn fraction of the episodes.
        // Its own SplitMix64 stream of the seed, independent of the scene's draws.
        let mut draws = SplitMix64::new(seed ^ EARLY_RELEASE_STREAM);
        let picked = draws.uniform() < self.args.early_release_fraction;
        let (lo, hi) = self.args.early_release_level;
        let early_target = picked.then_some(draws.range(lo, hi));
        let mut releases = 0u32;
        let mut presses_seen = 0u32;
        let mut last: Option<SceneStatus> = None;
        let t_scene = Instant::now();
        let scene_exit = loop {
            puck.pump()?;
            while let Ok(line) = rx.try_recv() {
                if let Some(mut s) = parse_status(&line) {
                    // The line prints the scene time to 0.1 s only: the rate uses the time the
                    // line arrived (every 20 ms, through a pipe).
                    s.t = t_scene.elapsed().as_secs_f64();
                    last = Some(s);
                    history.push((s.t, s.level));
                }
            }
            if let Some(s) = scene_proc.exited()? {
                break s;
            }
            if let Some(s) = rec.exited()? {
                return Err(fail(format!("awm record exited during the episode ({s})")));
            }
            if let Some(s) = last {
                match phase {
                    Phase::Approach if s.pressed => {
                        presses_seen += 1;
                        phase = Phase::Hold;
                    }
                    Phase::Hold => {
                        // The rate over the last ~0.3 s of status lines (flow only once it runs).
                        let rate = history
                            .iter()
                            .rev()
                            .find(|(t, _)| s.t - t >= 0.3)
                            .map_or(0.0, |(t, l)| (s.level - l) / (s.t - t).max(1e-3));
                        let target = match early_target {
                            Some(level) if releases == 0 => level,
                            _ => self.args.target_level,
                        };
                        if s.flowing && s.level + rate * self.args.lead_s >= target {
                            puck.set(-FULL)?;
                            releases += 1;
                            phase = Phase::Retract(Instant::now());
                        }
                    }
                    Phase::Retract(t) if t.elapsed() > Duration::from_millis(700) => {
                        puck.set(0)?;
                        phase = Phase::Wait;
                    }
                    Phase::Wait if !s.flowing && !s.pressed && s.running && s.level < 0.9 => {
                        // Stopped short: top it up.
                        puck.set(FULL)?;
                        phase = Phase::Approach;
                    }
                    _ => {}
                }
            }
            std::thread::sleep(Duration::from_millis(2));
        };
        puck.hold(false)?;
        let outcome: Value = serde_json::from_str(
            &std::fs::read_to_string(&scene_json)
                .map_err(|e| fail(format!("reading {}: {e}", scene_json.display())))?,
        )
        .with_context(|| format!("parsing {}", scene_json.display()))?;
        let success = outcome["success"].as_bool().unwrap_or(false);
        puck.press(STOP)?;
        puck.press(if success { SUCCESS } else { FAILURE })?;
        std::thread::sleep(Duration::from_millis(200));
        puck.press_last(QUIT)?;
        let t2 = Instant::now();
        let rec_status = loop {
            if let Some(s) = rec.exited()? {
                break s;
            }
            if t2.elapsed() > Duration::from_secs(30) {
                return Err(fail("awm record did not exit after quit".into()));
            }
            std::thread::sleep(Duration::from_millis(10));
        };
        arm.terminate()?;
        if !rec_status.success() {
            return Err(fail(format!("awm record exited with {rec_status}")));
        }
        let rec_text = std::fs::read_to_string(&rec_out).unwrap_or_default();
        let episode_line = rec_text
            .lines()
            .find(|l| l.starts_with("awm record: episode ") || l.starts_with("episode "))
            .unwrap_or("")
            .to_string();
        let label = episode_line
            .split_whitespace()
            .find_map(|kv| kv.strip_prefix("label="))
            .unwrap_or("none")
            .to_string();
        Ok(json!({
            "episode": index,
            "seed": seed,
            "scene_status": outcome["status"],
            "scene_success": success,
            "scene_exit": scene_exit.to_string(),
            "level_at_release": outcome["level_at_release"],
            "final_level": outcome["final_level"],
            "fill_rate_per_s": outcome["fill_rate_per_s"],
            "operator_releases": releases,
            "operator_presses": presses_seen,
            "early_release_target": early_target,
            "label": label,
            "recorder": episode_line,
            "awmd_connect_s": t_awmd,
            "ready_s": t_ready,
            "wall_s": t_episode.elapsed().as_secs_f64(),
        }))
    }
}

fn main() -> Result<()> {
    let args: Args = clap::Parser::parse();
    if args.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if !(0.0..=1.0).contains(&args.early_release_fraction) {
        bail!("--early-release-fraction must be in [0, 1]");
    }
    if !(0.0..=1.0).contains(&args.target_level) || !args.lead_s.is_finite() || args.lead_s < 0.0 {
        bail!("--target-level must be in [0, 1] and --lead-s finite and >= 0");
    }
    std::fs::create_dir_all(&args.work)
        .with_context(|| format!("creating {}", args.work.display()))?;
    if args.socket.exists() {
        std::fs::remove_file(&args.socket)
            .with_context(|| format!("removing the old socket {}", args.socket.display()))?;
    }
    let listener = UnixListener::bind(&args.socket)
        .with_context(|| format!("listening on {}", args.socket.display()))?;
    listener.set_nonblocking(true)?;
    let setup = Setup {
        namespace_base: format!("awm_teach_{}", std::process::id()),
        scene_cfg: SceneConfig::default(),
        args,
    };
    let t0 = Instant::now();
    let mut episodes = Vec::new();
    for i in 0..setup.args.episodes {
        let e = setup.episode(i, &listener)?;
        println!("{e}");
        episodes.push(e);
    }
    let _ = std::fs::remove_file(&setup.args.socket);
    let successes = episodes
        .iter()
        .filter(|e| e["scene_success"] == json!(true))
        .count();
    let summary = json!({
        "episodes": episodes.len(),
        "scene_successes": successes,
        "labels": episodes.iter().map(|e| e["label"].clone()).collect::<Vec<_>>(),
        "wall_s": t0.elapsed().as_secs_f64(),
        "per_episode": episodes,
    });
    if let Some(p) = &setup.args.summary {
        std::fs::write(p, format!("{summary}\n"))
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}
