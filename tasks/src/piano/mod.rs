//! The piano duet's task profile (issue 7): the daemon's fixed-period loop driving RoboPianist.
//!
//! The profile swaps the water task's parts for the piano's, and keeps the engine:
//!
//! | stage | water profile | piano profile |
//! |---|---|---|
//! | front end | audio → fbank window | MIDI file → piano roll on the 50 ms grid ([`awm_midi`], bit-exact with RoboPianist) |
//! | world model | audio latents, flow matching | `midi_world_model` graph: past roll → next notes ([`WorldModelFuture`]) |
//! | policy | flow-matching twist chunk | `piano_actor` graph (an imported SAC actor), or the scripted pianist beside the simulator |
//! | output | twist streamer → arm over iceoryx2 | joint targets at 20 Hz → the simulator over iceoryx2 ([`SimProcess`]) |
//!
//! The loop wakes through [`Periodic`] on absolute 50 ms deadlines, on a [`VirtualClock`] (as fast
//! as the simulator steps, deterministic) or on the monotonic clock (real time); the graphs run
//! through [`awm_onnx::GraphSession`] with the contract checked at load; the simulator is its own
//! process (`midi/python/sim_server.py`) that exchanges one [`PianoStep`] and one [`PianoObs`] per
//! step with the daemon over iceoryx2, in lock step.
//!
//! Where the policy runs: an imported actor graph runs here, in the daemon, on the observation the
//! simulator returns. The scripted pianist (the stand-in for the SAC agent nobody can train here)
//! needs MuJoCo's kinematics of the hands, so it runs in the simulator process; the daemon sends it
//! the lookahead rows each step — the song's own future, the world model's generated one, or none —
//! so what the comparison varies (the source of the goal states) stays in the daemon.
//!
//! A simulator that dies, stalls, answers out of order or reports an error ends the episode with
//! a [`PianoError`] naming the step; nothing waits forever (`step_timeout`), and the child process is
//! always stopped and reaped.

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::str::FromStr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use awm_core::Timestamp;
use awm_ipc::{
    AwmNode, IpcError, IpcSettings, PIANO_LOOKAHEAD_MAX, PIANO_ROW, PianoCommand, PianoObs,
    PianoPolicy, PianoStatus, PianoStep, TELEMETRY_STAGES, Telemetry, services,
};
use awm_midi::{
    EventReceiver, EventSender, LiveRoll, LoadOptions, MidiError, NUM_KEYS, OutOfRange, PianoRoll,
    RollConfig, Song, event_channel,
};
use awm_onnx::{Contract, EngineConfig, GraphId, GraphSession, OnnxError, Runtime, TickError};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use serde::Deserialize;

use awm_rt::period::{LatencyHistogram, Periodic, Summary, VirtualClock, WaitClock};

/// RoboPianist's control step.
pub const CONTROL_DT_S: f64 = 0.05;
const CONTROL_DT_NS: u64 = 50_000_000;

/// Where the lookahead rows (steps t+1 … t+H) come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Lookahead {
    /// The song's own future (the daemon's MIDI front end).
    GroundTruth,
    /// The MIDI world model's generated future.
    WorldModel,
    /// No lookahead: the policy reads only the current step.
    None,
}

impl Lookahead {
    /// The CLI name.
    pub const fn name(self) -> &'static str {
        match self {
            Lookahead::GroundTruth => "groundtruth",
            Lookahead::WorldModel => "worldmodel",
            Lookahead::None => "none",
        }
    }
}

impl FromStr for Lookahead {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "groundtruth" => Ok(Lookahead::GroundTruth),
            "worldmodel" => Ok(Lookahead::WorldModel),
            "none" => Ok(Lookahead::None),
            _ => Err(format!(
                "unknown lookahead {s:?}: expected groundtruth, worldmodel or none"
            )),
        }
    }
}

/// Who chooses the joint targets.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PolicySpec {
    /// The scripted pianist in the simulator process, fed the daemon's lookahead rows.
    Scripted,
    /// An imported actor graph (`piano_actor` of the contract) run by the daemon.
    Actor(PathBuf),
}

/// Why a piano episode could not run or stopped. Every message names the step or the file.
#[derive(Debug, thiserror::Error)]
pub enum PianoError {
    /// An option is out of range.
    #[error("piano: {0}")]
    Options(String),
    /// The simulator process could not be started or did not become ready.
    #[error("piano: simulator {what}: {why}")]
    Start {
        /// What failed (`spawn`, `ready line`, ...).
        what: &'static str,
        /// Why (with the simulator's last stderr lines where there are any).
        why: String,
    },
    /// No answer within the step timeout; the episode was stopped.
    #[error(
        "piano: the simulator did not answer step {step} within {timeout_s:.1} s (stalled); \
         episode stopped and the simulator killed"
    )]
    Stalled {
        /// The unanswered step.
        step: u64,
        /// The timeout.
        timeout_s: f64,
    },
    /// The simulator process exited mid-episode.
    #[error("piano: the simulator process exited ({status}) while step {step} was pending{tail}")]
    Died {
        /// The pending step.
        step: u64,
        /// Its exit status.
        status: String,
        /// Its last stderr lines.
        tail: String,
    },
    /// The simulator answered with an error.
    #[error("piano: the simulator failed at step {step}: {text}")]
    Remote {
        /// The step.
        step: u64,
        /// Its error text.
        text: String,
    },
    /// The answer is malformed, out of order or inconsistent.
    #[error("piano: simulator answer to step {step}: {why}")]
    BadAnswer {
        /// The step.
        step: u64,
        /// What is wrong.
        why: String,
    },
    /// The MIDI front end refused the song.
    #[error("piano: {0}")]
    Midi(#[from] MidiError),
    /// A graph could not be loaded or does not fit the simulator.
    #[error("piano: {0}")]
    Onnx(#[from] OnnxError),
    /// A graph failed (or returned NaN/Inf) during the episode; the episode was stopped.
    #[error("piano: step {step}: {source}; episode stopped")]
    Graph {
        /// The step.
        step: u64,
        /// The error.
        source: TickError,
    },
    /// The shared-memory link failed.
    #[error("piano: iceoryx2: {0}")]
    Ipc(#[from] IpcError),
    /// The daemon's front end and the simulator disagree about the song or the spaces.
    #[error("piano: the daemon and the simulator disagree: {0}")]
    Mismatch(String),
}

/// The simulator's ready line (the first line of its stdout).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Ready {
    /// The song name.
    pub song: String,
    /// RoboPianist's environment name.
    #[serde(default)]
    pub env: String,
    /// The MIDI file the environment plays (inside the robopianist wheel).
    pub midi: PathBuf,
    /// Control step, seconds.
    pub control_timestep: f64,
    /// Steps of the episode.
    pub song_steps: u64,
    /// `[key, size]` of the flattened observation, in order.
    pub obs_layout: Vec<(String, usize)>,
    /// Floats of the flattened observation.
    pub obs_len: usize,
    /// Values of an action.
    pub action_dim: usize,
    /// Lookahead rows the scripted policy reads.
    pub horizon: usize,
    /// The simulator's process id.
    #[serde(default)]
    pub pid: u32,
}

#[derive(Debug, Deserialize)]
struct ReadyLine {
    ready: bool,
    #[serde(default)]
    error: Option<String>,
    #[serde(flatten)]
    rest: serde_json::Value,
}

/// How to start the simulator process.
#[derive(Debug, Clone)]
pub struct SimSpec {
    /// The Python interpreter (`.venv/bin/python`).
    pub python: PathBuf,
    /// `midi/python/sim_server.py`.
    pub server: PathBuf,
    /// `twinkle` or `nocturne`.
    pub song: String,
    /// Lookahead rows the scripted policy reads (0: none).
    pub horizon: usize,
    /// Episode seed.
    pub seed: u64,
    /// End the episode after this many steps.
    pub max_steps: Option<u64>,
    /// A test hook passed to the server (`stall@N`, `die@N`, `raise@N`).
    pub fault: Option<String>,
    /// Build the scripted pianist only at the first Scripted reset (`--lazy-policy`; saves its
    /// ~6 s calibration when an actor graph plays).
    pub lazy_policy: bool,
    /// The iceoryx2 root and namespace of this run (private per run).
    pub ipc: IpcSettings,
    /// Start-up limit (RoboPianist's import and MuJoCo's model compile take seconds).
    pub ready_timeout: Duration,
    /// Limit for one step's answer.
    pub step_timeout: Duration,
}

impl SimSpec {
    /// The defaults for `song` in this checkout: `.venv/bin/python` (or `AWM_PYTHON`), the
    /// server script beside the MIDI crate, 120 s to start, 10 s per step.
    pub fn new(root: &Path, song: &str, ipc: IpcSettings) -> Self {
        let python = std::env::var_os("AWM_PYTHON")
            .map(PathBuf::from)
            .unwrap_or_else(|| root.join(".venv/bin/python"));
        Self {
            python,
            server: root.join("midi/python/sim_server.py"),
            song: song.to_string(),
            horizon: 0,
            seed: 0,
            max_steps: None,
            fault: None,
            lazy_policy: false,
            ipc,
            ready_timeout: Duration::from_secs(120),
            step_timeout: Duration::from_secs(10),
        }
    }
}

type Svc = iceoryx2::service::ipc::Service;

/// The simulator process and the two ports of the lock-step exchange.
pub struct SimProcess {
    child: Option<Child>,
    ready: Ready,
    publisher: Publisher<Svc, PianoStep, ()>,
    subscriber: Subscriber<Svc, PianoObs, ()>,
    telemetry: Publisher<Svc, Telemetry, ()>,
    telemetry_sent: u64,
    _node: AwmNode,
    stderr: Arc<Mutex<VecDeque<String>>>,
    step_timeout: Duration,
    ready_timeout: Duration,
    sequence: u64,
    last: PianoObs,
}

impl std::fmt::Debug for SimProcess {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimProcess")
            .field("pid", &self.child.as_ref().map(Child::id))
            .field("ready", &self.ready)
            .field("sequence", &self.sequence)
            .finish_non_exhaustive()
    }
}

const STDERR_TAIL: usize = 12;

fn tail_text(lines: &Mutex<VecDeque<String>>) -> String {
    let l = lines.lock().map(|l| l.clone()).unwrap_or_default();
    if l.is_empty() {
        String::new()
    } else {
        format!(
            "; its last stderr lines:\n  {}",
            l.into_iter().collect::<Vec<_>>().join("\n  ")
        )
    }
}

impl SimProcess {
    /// Starts the simulator, waits for its ready line and opens the ports.
    pub fn start(spec: &SimSpec) -> Result<SimProcess, PianoError> {
        if spec.horizon > PIANO_LOOKAHEAD_MAX {
            return Err(PianoError::Options(format!(
                "horizon {} exceeds the {PIANO_LOOKAHEAD_MAX} rows a PianoStep carries",
                spec.horizon
            )));
        }
        if spec.step_timeout.is_zero() || spec.ready_timeout.is_zero() {
            return Err(PianoError::Options("timeouts must be > 0".into()));
        }
        if !spec.server.is_file() {
            return Err(PianoError::Start {
                what: "script",
                why: format!("{} does not exist", spec.server.display()),
            });
        }
        spec.ipc.ensure_root_dir()?;
        let mut cmd = Command::new(&spec.python);
        cmd.arg(&spec.server)
            .arg("--song")
            .arg(&spec.song)
            .arg("--horizon")
            .arg(spec.horizon.to_string())
            .arg("--seed")
            .arg(spec.seed.to_string())
            .arg("--idle-timeout")
            .arg(format!(
                "{:.3}",
                spec.step_timeout.as_secs_f64().max(1.0) * 3.0
            ))
            .env("AWM_IPC_ROOT", &spec.ipc.root_path)
            .env("AWM_IPC_NAMESPACE", &spec.ipc.namespace)
            .env("MUJOCO_GL", "disable")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        if let Some(n) = spec.max_steps {
            cmd.arg("--max-steps").arg(n.to_string());
        }
        if let Some(f) = &spec.fault {
            cmd.arg("--fault").arg(f);
        }
        if spec.lazy_policy {
            cmd.arg("--lazy-policy");
        }
        let mut child = cmd.spawn().map_err(|e| PianoError::Start {
            what: "spawn",
            why: format!("{} {}: {e}", spec.python.display(), spec.server.display()),
        })?;
        let stderr = Arc::new(Mutex::new(VecDeque::with_capacity(STDERR_TAIL)));
        if let Some(err) = child.stderr.take() {
            let sink = Arc::clone(&stderr);
            std::thread::spawn(move || {
                for line in BufReader::new(err).lines().map_while(Result::ok) {
                    if let Ok(mut l) = sink.lock() {
                        if l.len() == STDERR_TAIL {
                            l.pop_front();
                        }
                        l.push_back(line);
                    }
                }
            });
        }
        let (tx, rx) = mpsc::channel();
        if let Some(out) = child.stdout.take() {
            std::thread::spawn(move || {
                let mut r = BufReader::new(out);
                let mut line = String::new();
                let res = r.read_line(&mut line).map(|_| line);
                let _ = tx.send(res);
                // Keep draining so the child never blocks on a full pipe.
                let mut sink = [0u8; 4096];
                while matches!(r.read(&mut sink), Ok(n) if n > 0) {}
            });
        }
        let fail = |child: &mut Child, what: &'static str, why: String| {
            let _ = child.kill();
            let _ = child.wait();
            // Give the stderr reader a moment to collect the last lines.
            std::thread::sleep(Duration::from_millis(50));
            PianoError::Start {
                what,
                why: format!("{why}{}", tail_text(&stderr)),
            }
        };
        let line = match rx.recv_timeout(spec.ready_timeout) {
            Ok(Ok(l)) if !l.trim().is_empty() => l,
            Ok(Ok(_)) | Err(mpsc::RecvTimeoutError::Disconnected) => {
                let status = child
                    .try_wait()
                    .ok()
                    .flatten()
                    .map(|s| s.to_string())
                    .unwrap_or_else(|| "still running".into());
                return Err(fail(
                    &mut child,
                    "ready line",
                    format!("it closed stdout without a ready line ({status})"),
                ));
            }
            Ok(Err(e)) => return Err(fail(&mut child, "ready line", e.to_string())),
            Err(mpsc::RecvTimeoutError::Timeout) => {
                return Err(fail(
                    &mut child,
                    "ready line",
                    format!("none within {:.0} s", spec.ready_timeout.as_secs_f64()),
                ));
            }
        };
        let parsed: ReadyLine = match serde_json::from_str(line.trim()) {
            Ok(p) => p,
            Err(e) => {
                return Err(fail(
                    &mut child,
                    "ready line",
                    format!("not JSON ({e}): {:?}", line.trim()),
                ));
            }
        };
        if !parsed.ready {
            let why = parsed.error.unwrap_or_else(|| "no reason given".into());
            return Err(fail(&mut child, "start-up", why));
        }
        let ready: Ready = match serde_json::from_value(parsed.rest) {
            Ok(r) => r,
            Err(e) => {
                return Err(fail(
                    &mut child,
                    "ready line",
                    format!("{e}: {:?}", line.trim()),
                ));
            }
        };
        let sum: usize = ready.obs_layout.iter().map(|(_, n)| n).sum();
        if sum != ready.obs_len || ready.obs_len > awm_ipc::PIANO_OBS_MAX {
            return Err(fail(
                &mut child,
                "ready line",
                format!(
                    "obs_len {} (layout sums to {sum}; at most {})",
                    ready.obs_len,
                    awm_ipc::PIANO_OBS_MAX
                ),
            ));
        }
        if ready.horizon != spec.horizon {
            return Err(fail(
                &mut child,
                "ready line",
                format!("horizon {} (asked for {})", ready.horizon, spec.horizon),
            ));
        }
        if (ready.control_timestep - CONTROL_DT_S).abs() > 1e-9 {
            return Err(fail(
                &mut child,
                "ready line",
                format!(
                    "control_timestep {} s (the profile runs at 0.05 s)",
                    ready.control_timestep
                ),
            ));
        }
        let ports = (|| -> Result<_, IpcError> {
            let node = AwmNode::open(&spec.ipc, "awm-piano")?;
            let step = services::piano_step(&node)?;
            let obs = services::piano_obs(&node)?;
            let publisher = services::publisher(&step)?;
            let subscriber = services::subscriber(&obs)?;
            let telemetry = services::publisher(&services::telemetry(&node)?)?;
            Ok((node, publisher, subscriber, telemetry))
        })();
        let (node, publisher, subscriber, telemetry) = match ports {
            Ok(p) => p,
            Err(e) => return Err(fail(&mut child, "ports", e.to_string())),
        };
        Ok(SimProcess {
            child: Some(child),
            ready,
            publisher,
            subscriber,
            telemetry,
            telemetry_sent: 0,
            _node: node,
            stderr,
            step_timeout: spec.step_timeout,
            ready_timeout: spec.ready_timeout,
            sequence: 0,
            last: PianoObs::new(Timestamp(0), 0, PianoStatus::Running, 0),
        })
    }

    /// What the simulator said at start-up.
    pub fn ready(&self) -> &Ready {
        &self.ready
    }

    /// Publishes one step's timing on `awm/telemetry`, as the water profile's streamer does (a
    /// full subscriber queue or no subscriber is not an error; the count is of sends that went
    /// out).
    pub fn publish_telemetry(&mut self, t: Telemetry) {
        if services::send(&self.telemetry, t).is_ok() {
            self.telemetry_sent += 1;
        }
    }

    /// Sends `req` (its sequence is set here) and waits for the answer with the same sequence.
    /// The answer must be valid, for `expect_step`, and not an error.
    pub fn exchange(
        &mut self,
        req: &mut PianoStep,
        expect_step: u64,
    ) -> Result<&PianoObs, PianoError> {
        let timeout = self.step_timeout;
        self.exchange_within(req, expect_step, timeout)
    }

    /// [`SimProcess::exchange`] with its own time limit (the reset and the first step, where the
    /// scripted pianist calibrates itself by stepping the physics for seconds, get the start-up
    /// limit).
    pub fn exchange_within(
        &mut self,
        req: &mut PianoStep,
        expect_step: u64,
        timeout: Duration,
    ) -> Result<&PianoObs, PianoError> {
        self.sequence += 1;
        req.header.sequence = self.sequence;
        req.check()?;
        services::send(&self.publisher, *req)?;
        let start = Instant::now();
        let mut idle = 0u32;
        loop {
            match services::receive(&self.subscriber) {
                Ok(Some(obs)) => {
                    if obs.header.sequence != self.sequence {
                        // An answer to an older request (cannot happen in lock step): drop it.
                        continue;
                    }
                    self.last = obs;
                    break;
                }
                Ok(None) => {}
                Err(e) => {
                    return Err(PianoError::BadAnswer {
                        step: req.step,
                        why: e.to_string(),
                    });
                }
            }
            if start.elapsed() > timeout {
                self.kill();
                return Err(PianoError::Stalled {
                    step: req.step,
                    timeout_s: timeout.as_secs_f64(),
                });
            }
            idle += 1;
            if idle.is_multiple_of(256)
                && let Some(child) = self.child.as_mut()
                && let Ok(Some(status)) = child.try_wait()
            {
                self.child = None;
                std::thread::sleep(Duration::from_millis(50));
                return Err(PianoError::Died {
                    step: req.step,
                    status: status.to_string(),
                    tail: tail_text(&self.stderr),
                });
            }
            if idle < 64 {
                std::hint::spin_loop();
            } else {
                std::thread::sleep(Duration::from_micros(50));
            }
        }
        let obs = &self.last;
        match obs.status() {
            Some(PianoStatus::Error) => {
                return Err(PianoError::Remote {
                    step: req.step,
                    text: obs.error_text(),
                });
            }
            Some(PianoStatus::Stopped) if req.command != PianoCommand::Stop as u32 => {
                return Err(PianoError::BadAnswer {
                    step: req.step,
                    why: "the simulator stopped unasked".into(),
                });
            }
            _ => {}
        }
        if obs.step != expect_step && req.command != PianoCommand::Stop as u32 {
            return Err(PianoError::BadAnswer {
                step: req.step,
                why: format!("observation of step {}, expected {expect_step}", obs.step),
            });
        }
        if obs.obs_len as usize != self.ready.obs_len && req.command != PianoCommand::Stop as u32 {
            return Err(PianoError::BadAnswer {
                step: req.step,
                why: format!(
                    "obs_len {}, the ready line said {}",
                    obs.obs_len, self.ready.obs_len
                ),
            });
        }
        Ok(&self.last)
    }

    /// Asks the simulator to stop and reaps it (killing it if it does not exit within 2 s).
    pub fn stop(&mut self) {
        if self.child.is_none() {
            return;
        }
        let mut req = PianoStep::new(
            Timestamp(0),
            0,
            PianoCommand::Stop,
            PianoPolicy::Daemon,
            0,
            0,
        );
        self.sequence += 1;
        req.header.sequence = self.sequence;
        let _ = services::send(&self.publisher, req);
        if let Some(mut child) = self.child.take() {
            let t0 = Instant::now();
            while t0.elapsed() < Duration::from_secs(2) {
                if let Ok(Some(_)) = child.try_wait() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(5));
            }
            let _ = child.kill();
            let _ = child.wait();
        }
    }

    fn kill(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

impl Drop for SimProcess {
    fn drop(&mut self) {
        self.stop();
    }
}

// ---------------------------------------------------------------------------------------------
// Lookahead sources.

/// Writes the lookahead rows of control step `t`: rows t+1 … t+H, 89 values each (88 keys, then
/// the pedal), zero past the song's end.
pub trait FutureSource {
    /// Rows it writes (H).
    fn horizon(&self) -> usize;
    /// Fills `rows` (`horizon() * 89` values). Must not allocate.
    fn fill(&mut self, t: u64, rows: &mut [f32]) -> Result<(), PianoError>;
    /// The live partner's counters, where the past comes from one.
    fn live_report(&self) -> Option<LiveReport> {
        None
    }
}

/// The song's own future, from the daemon's piano roll.
#[derive(Debug)]
pub struct GroundTruthFuture {
    roll: Arc<PianoRoll>,
    horizon: usize,
    scratch: Vec<f32>,
}

impl GroundTruthFuture {
    /// `horizon` rows of `roll`.
    pub fn new(roll: Arc<PianoRoll>, horizon: usize) -> Self {
        Self {
            roll,
            horizon,
            scratch: vec![0.0; PianoRoll::goal_len(horizon)],
        }
    }
}

impl FutureSource for GroundTruthFuture {
    fn horizon(&self) -> usize {
        self.horizon
    }
    fn fill(&mut self, t: u64, rows: &mut [f32]) -> Result<(), PianoError> {
        let t = t as usize;
        if t >= self.roll.n_steps() {
            rows.fill(0.0);
            return Ok(());
        }
        self.roll.fill_goal(t, self.horizon, &mut self.scratch)?;
        rows.copy_from_slice(&self.scratch[PIANO_ROW..]);
        Ok(())
    }
}

/// The MIDI world model's future: the `midi_world_model` graph on the past `P` world-model steps
/// of the roll, its prediction expanded back onto the control grid (CONTRACT.md, "The MIDI grid").
#[derive(Debug)]
pub struct WorldModelFuture {
    roll: Arc<PianoRoll>,
    live: Option<LivePartner>,
    session: GraphSession,
    horizon: usize,
    k: usize,
    past: usize,
    future: usize,
}

/// Control steps per world-model step from `awm.midi_step_s`.
pub fn midi_step_k(step_s: &str) -> Result<usize, String> {
    let s: f64 = step_s
        .trim()
        .parse()
        .map_err(|_| format!("awm.midi_step_s {step_s:?} is not a number"))?;
    let k = (s / CONTROL_DT_S).round();
    if !(1.0..=100.0).contains(&k) || (k * CONTROL_DT_S - s).abs() > 1e-6 {
        return Err(format!(
            "awm.midi_step_s {step_s:?} is not a whole multiple (1..=100) of the 0.05 s control step"
        ));
    }
    Ok(k as usize)
}

/// Writes the world model's input at control step `t`: `past` blocks of `k` control steps, the
/// last block being steps t−k+1 … t; a block's key is 1 where the key sounds in any of its steps;
/// steps before 0 or past the roll are silent. `out` is `past × 88`, oldest block first.
pub fn past_blocks<R: KeyRows + ?Sized>(roll: &R, t: u64, past: usize, k: usize, out: &mut [f32]) {
    out.fill(0.0);
    let t = t as i64;
    for b in 0..past {
        let first = t + 1 - ((past - b) * k) as i64;
        let row = &mut out[b * NUM_KEYS..(b + 1) * NUM_KEYS];
        for s in first..first + k as i64 {
            let Some(keys) = usize::try_from(s).ok().and_then(|s| roll.key_row(s)) else {
                continue;
            };
            for (o, &v) in row.iter_mut().zip(keys) {
                if v > 0 {
                    *o = 1.0;
                }
            }
        }
    }
}

/// A piano roll the world model can read: step `s`'s 88 velocities, `None` where the step is not
/// known (before the start, past a file's end, not yet played or older than a live history).
pub trait KeyRows {
    /// Step `s`'s velocities by key.
    fn key_row(&self, s: usize) -> Option<&[u8]>;
}

impl KeyRows for PianoRoll {
    fn key_row(&self, s: usize) -> Option<&[u8]> {
        (s < self.n_steps()).then(|| self.velocities(s))
    }
}

impl KeyRows for LiveRoll {
    fn key_row(&self, s: usize) -> Option<&[u8]> {
        self.velocities(s)
    }
}

/// Expands the world model's output (`future × 88` probabilities, block 0 right after the current
/// step) onto the control grid: row j−1 (step t+j, j = 1 … H) is block (j−1) div k, a key on where
/// its probability is ≥ 0.5; the pedal column is 0 (the model predicts keys only); blocks past the
/// prediction are silent.
pub fn expand_future(prob: &[f32], future: usize, k: usize, rows: &mut [f32]) {
    expand_future_lagged(prob, future, k, 0, rows);
}

/// [`expand_future`] for a prediction made `lag` steps before the current step (its block 0
/// starts at step t − lag + 1): row j−1 (step t+j) is block (j−1+lag) div k.
pub fn expand_future_lagged(prob: &[f32], future: usize, k: usize, lag: usize, rows: &mut [f32]) {
    rows.fill(0.0);
    for (j, row) in rows.chunks_exact_mut(PIANO_ROW).enumerate() {
        let b = (j + lag) / k;
        if b >= future {
            break;
        }
        for (o, &p) in row[..NUM_KEYS]
            .iter_mut()
            .zip(&prob[b * NUM_KEYS..(b + 1) * NUM_KEYS])
        {
            if p >= 0.5 {
                *o = 1.0;
            }
        }
    }
}

impl WorldModelFuture {
    /// Loads `midi_world_model.onnx` (checked against the contract) for `horizon` rows.
    pub fn load(
        roll: Arc<PianoRoll>,
        path: &Path,
        engine: &EngineConfig,
        horizon: usize,
    ) -> Result<Self, PianoError> {
        let rt = Runtime::init(engine)?;
        let contract = Contract::embedded()?;
        let session = GraphSession::load(
            rt,
            engine,
            &contract,
            GraphId::MidiWorldModel,
            path,
            // The piano graphs drive the simulator, never the arm; their manifests (onnx/models/
            // midi) predate the integrity check's format: not checked yet (daemon/README.md).
            None,
        )?;
        let meta = session.meta();
        let dim = |d: &str| meta.dims.get(d).copied().unwrap_or(0) as usize;
        let (past, future) = (dim("P"), dim("F"));
        if dim("K") != NUM_KEYS {
            return Err(PianoError::Mismatch(format!(
                "{}: K = {}, the piano has {NUM_KEYS} keys",
                path.display(),
                dim("K")
            )));
        }
        let k = meta
            .raw
            .get("awm.midi_step_s")
            .ok_or_else(|| PianoError::Options(format!("{}: no awm.midi_step_s", path.display())))
            .and_then(|s| {
                midi_step_k(s).map_err(|e| PianoError::Options(format!("{}: {e}", path.display())))
            })?;
        if horizon > future * k {
            return Err(PianoError::Options(format!(
                "horizon {horizon} steps exceeds what {} predicts ({future} × {k} steps)",
                path.display()
            )));
        }
        Ok(Self {
            roll,
            live: None,
            session,
            horizon,
            k,
            past,
            future,
        })
    }

    /// Reads the past from a live partner instead of the song's roll (see [`LivePartner`]).
    pub fn with_live(mut self, live: LivePartner) -> Self {
        self.live = Some(live);
        self
    }

    /// The live partner's counters, if the past comes from one.
    pub fn live_report(&self) -> Option<LiveReport> {
        self.live.as_ref().map(LivePartner::report)
    }

    /// Control steps per world-model step.
    pub fn k(&self) -> usize {
        self.k
    }

    /// The probabilities of the last run (`F × 88`).
    pub fn last_prediction(&self) -> &[f32] {
        self.session.output(0)
    }

    /// `(P, F)` of the graph.
    pub fn window(&self) -> (usize, usize) {
        (self.past, self.future)
    }
}

impl FutureSource for WorldModelFuture {
    fn horizon(&self) -> usize {
        self.horizon
    }
    fn fill(&mut self, t: u64, rows: &mut [f32]) -> Result<(), PianoError> {
        let lag = match self.live.as_mut() {
            None => {
                past_blocks(&*self.roll, t, self.past, self.k, self.session.input_mut(0));
                0
            }
            Some(live) => {
                // At step t's deadline the partner has played steps 0 … t−1; step t is being
                // played now. The prediction is made from what has been heard.
                live.hear_until(t, &self.roll)?;
                match t.checked_sub(1) {
                    Some(last) => past_blocks(
                        &live.roll,
                        last,
                        self.past,
                        self.k,
                        self.session.input_mut(0),
                    ),
                    None => self.session.input_mut(0).fill(0.0),
                }
                1
            }
        };
        self.session
            .run()
            .map_err(|source| PianoError::Graph { step: t, source })?;
        expand_future_lagged(self.session.output(0), self.future, self.k, lag, rows);
        Ok(())
    }
    fn live_report(&self) -> Option<LiveReport> {
        WorldModelFuture::live_report(self)
    }
}

/// Where a live partner's notes come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum MidiIn {
    /// The song's MIDI file played through the live path (the mock keyboard): in virtual time each
    /// step's messages are sent just before the step is finished, in real time a thread sends
    /// each message at its time on the wall clock.
    Replay,
    /// A live MIDI input port (midir, ALSA sequencer): the first whose name contains this text.
    Port(String),
}

impl FromStr for MidiIn {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.split_once(':') {
            _ if s == "replay" => Ok(MidiIn::Replay),
            Some(("port", name)) if !name.is_empty() => Ok(MidiIn::Port(name.to_string())),
            _ => Err(format!(
                "unknown MIDI input {s:?}: expected replay or port:NAME"
            )),
        }
    }
}

/// What a live partner's input counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LiveReport {
    /// The queue's counters (received, dropped, skipped).
    pub input: awm_midi::live::InputStats,
    /// The roll's counters (steps heard, events, late events).
    pub roll: awm_midi::live::RollStats,
    /// Steps where what was heard differs from the song's roll (a replay should have none; a
    /// partner at a port plays their own way).
    pub differs_from_song: u64,
}

enum Keyboard {
    /// Not started: starts at step 0, so that its time zero is the loop's.
    Idle(MidiIn),
    /// Replay in virtual time: the next message to send.
    Virtual(usize),
    /// Replay in real time: the sending thread (it stops when the flag is set).
    Thread(Arc<AtomicBool>, Option<std::thread::JoinHandle<()>>),
    /// A live port.
    Port(#[allow(dead_code)] awm_midi::live::PortConnection),
}

/// A partner heard through the live MIDI path (`awm_midi::live`): a keyboard (a port, or the
/// song replayed) → lock-free queue → [`LiveRoll`], finished one step per control step.
pub struct LivePartner {
    roll: LiveRoll,
    rx: EventReceiver,
    tx: EventSender,
    keyboard: Keyboard,
    messages: Arc<Vec<(f64, [u8; 3])>>,
    real_time: bool,
    differs: u64,
}

impl std::fmt::Debug for LivePartner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LivePartner")
            .field("steps", &self.roll.steps())
            .field("real_time", &self.real_time)
            .finish_non_exhaustive()
    }
}

impl Drop for LivePartner {
    fn drop(&mut self) {
        if let Keyboard::Thread(stop, handle) = &mut self.keyboard {
            stop.store(true, Ordering::Relaxed);
            if let Some(h) = handle.take() {
                let _ = h.join();
            }
        }
    }
}

/// A port needs the wall clock and must exist.
fn check_port(name: &str, real_time: bool) -> Result<(), PianoError> {
    if !real_time {
        return Err(PianoError::Options(format!(
            "the MIDI port {name:?} plays in real time: run with --real-time"
        )));
    }
    awm_midi::live::check_port(name)?;
    Ok(())
}

impl LivePartner {
    /// A partner from `input`; `song` is the file a replay plays. `real_time`: whether the loop
    /// runs on the wall clock (a port needs it). A missing port is an error here, before the
    /// episode starts.
    pub fn new(input: MidiIn, song: &Path, real_time: bool) -> Result<Self, PianoError> {
        let mut messages = Vec::new();
        match &input {
            MidiIn::Replay => {
                let s = Song::from_file(
                    song,
                    &LoadOptions {
                        out_of_range: OutOfRange::Drop,
                    },
                )?;
                messages = awm_midi::live::song_messages(&s);
            }
            MidiIn::Port(name) => check_port(name, real_time)?,
        }
        let (tx, rx) = event_channel(4096);
        Ok(Self {
            // 1024 steps (51 s) of history: more than any world model's window.
            roll: LiveRoll::new(CONTROL_DT_S, 1024)?,
            rx,
            tx,
            keyboard: Keyboard::Idle(input),
            messages: Arc::new(messages),
            real_time,
            differs: 0,
        })
    }

    /// The live roll (what has been heard).
    pub fn roll(&self) -> &LiveRoll {
        &self.roll
    }

    /// What the input counted.
    pub fn report(&self) -> LiveReport {
        LiveReport {
            input: self.rx.stats(),
            roll: self.roll.stats(),
            differs_from_song: self.differs,
        }
    }

    fn start(&mut self) -> Result<(), PianoError> {
        let Keyboard::Idle(input) = &self.keyboard else {
            return Ok(());
        };
        let origin = Instant::now();
        self.keyboard = match input.clone() {
            MidiIn::Replay if !self.real_time => Keyboard::Virtual(0),
            MidiIn::Replay => {
                let stop = Arc::new(AtomicBool::new(false));
                let (flag, tx, msgs) = (stop.clone(), self.tx.clone(), self.messages.clone());
                let h = std::thread::Builder::new()
                    .name("awm-midi-replay".into())
                    .spawn(move || {
                        for (t, bytes) in msgs.iter() {
                            let at = origin + Duration::from_secs_f64(t.max(0.0));
                            while let Some(left) = at.checked_duration_since(Instant::now()) {
                                if flag.load(Ordering::Relaxed) {
                                    return;
                                }
                                std::thread::sleep(left.min(Duration::from_millis(20)));
                            }
                            tx.send_raw(origin.elapsed().as_secs_f64(), bytes);
                        }
                    })
                    .map_err(|e| {
                        PianoError::Options(format!("cannot start the replay thread: {e}"))
                    })?;
                Keyboard::Thread(stop, Some(h))
            }
            MidiIn::Port(name) => {
                Keyboard::Port(awm_midi::live::open_port(&name, self.tx.clone(), origin)?)
            }
        };
        Ok(())
    }

    /// Finishes the steps before `t` (at step t's deadline they have been played); the first
    /// call starts the keyboard (its time zero). `song` is what a step is compared with
    /// ([`LiveReport::differs_from_song`]).
    pub fn hear_until(&mut self, t: u64, song: &PianoRoll) -> Result<(), PianoError> {
        self.start()?;
        while (self.roll.steps() as u64) < t {
            if let Keyboard::Virtual(next) = &mut self.keyboard {
                let end = self.roll.step_end();
                while let Some((at, bytes)) = self.messages.get(*next).filter(|m| m.0 < end) {
                    self.tx.send_raw(*at, bytes);
                    *next += 1;
                }
            }
            let s = self.roll.finish_step(&mut self.rx);
            if self.roll.velocities(s) != song.key_row(s).or(Some(&[0; NUM_KEYS])) {
                self.differs += 1;
            }
        }
        Ok(())
    }
}

/// No lookahead.
#[derive(Debug, Default)]
pub struct NoFuture;

impl FutureSource for NoFuture {
    fn horizon(&self) -> usize {
        0
    }
    fn fill(&mut self, _t: u64, _rows: &mut [f32]) -> Result<(), PianoError> {
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// The imported actor.

/// A `piano_actor` graph checked against the simulator's observation layout and action size.
#[derive(Debug)]
pub struct Actor {
    session: GraphSession,
    obs_len: usize,
    action_len: usize,
    clipped: u64,
}

impl Actor {
    /// Loads `path` and checks `D_o`, `A_p` and `awm.obs_layout` against the simulator's.
    pub fn load(path: &Path, engine: &EngineConfig, ready: &Ready) -> Result<Self, PianoError> {
        let rt = Runtime::init(engine)?;
        let contract = Contract::embedded()?;
        let session = GraphSession::load(
            rt,
            engine,
            &contract,
            GraphId::PianoActor,
            path,
            // The piano graphs drive the simulator, never the arm; their manifests (onnx/models/
            // midi) predate the integrity check's format: not checked yet (daemon/README.md).
            None,
        )?;
        let meta = session.meta();
        let d_o = meta.dims.get("D_o").copied().unwrap_or(0) as usize;
        let a_p = meta.dims.get("A_p").copied().unwrap_or(0) as usize;
        let mut bad = Vec::new();
        if d_o != ready.obs_len {
            bad.push(format!(
                "D_o: the graph reads {d_o}, the simulator sends {}",
                ready.obs_len
            ));
        }
        if a_p != ready.action_dim {
            bad.push(format!(
                "A_p: the graph writes {a_p}, the simulator takes {}",
                ready.action_dim
            ));
        }
        if a_p > awm_ipc::PIANO_ACTION_MAX {
            bad.push(format!("A_p {a_p} exceeds {}", awm_ipc::PIANO_ACTION_MAX));
        }
        match meta
            .raw
            .get("awm.obs_layout")
            .map(|s| serde_json::from_str::<Vec<(String, usize)>>(s))
        {
            Some(Ok(layout)) if layout == ready.obs_layout => {}
            Some(Ok(layout)) => bad.push(format!(
                "awm.obs_layout: the graph reads {layout:?}, the simulator sends {:?}",
                ready.obs_layout
            )),
            Some(Err(e)) => bad.push(format!("awm.obs_layout is not a list of [key, size]: {e}")),
            None => bad.push("awm.obs_layout missing".into()),
        }
        match meta.raw.get("awm.action_space").map(String::as_str) {
            Some("canonical_[-1,1]") => {}
            other => bad.push(format!(
                "awm.action_space: expected \"canonical_[-1,1]\", found {other:?}"
            )),
        }
        if !bad.is_empty() {
            return Err(PianoError::Mismatch(format!(
                "{}: {}",
                path.display(),
                bad.join("; ")
            )));
        }
        Ok(Self {
            session,
            obs_len: d_o,
            action_len: a_p,
            clipped: 0,
        })
    }

    /// Runs the actor on `obs` and writes the action (clipped to [-1, 1]) into `action`.
    pub fn act(&mut self, t: u64, obs: &[f32], action: &mut [f32]) -> Result<(), PianoError> {
        self.session
            .input_mut(0)
            .copy_from_slice(&obs[..self.obs_len]);
        self.session
            .run()
            .map_err(|source| PianoError::Graph { step: t, source })?;
        for (a, &v) in action[..self.action_len]
            .iter_mut()
            .zip(self.session.output(0))
        {
            let c = v.clamp(-1.0, 1.0);
            if c != v {
                self.clipped += 1;
            }
            *a = c;
        }
        Ok(())
    }

    /// Action values clipped to [-1, 1] so far.
    pub fn clipped(&self) -> u64 {
        self.clipped
    }
}

// ---------------------------------------------------------------------------------------------
// The episode.

/// What an episode measured.
#[derive(Debug, Clone)]
pub struct PianoReport {
    /// RoboPianist's key-press F1 at the episode's last step.
    pub f1: f64,
    /// Key-press precision.
    pub precision: f64,
    /// Key-press recall.
    pub recall: f64,
    /// Control steps run.
    pub steps: u64,
    /// Steps of the song.
    pub song_steps: u64,
    /// Sum of RoboPianist's rewards.
    pub reward: f64,
    /// Steps where the simulator's goal row 0 differed from the daemon's front end (0 when the
    /// front end is bit-exact; checked each step).
    pub goal_mismatches: u64,
    /// Periods the loop missed (real time only).
    pub missed_periods: u64,
    /// Wall time of each whole step (lookahead + policy + the simulator's round trip), ns.
    pub step_ns: Summary,
    /// Wall time of each lookahead fill, ns.
    pub lookahead_ns: Summary,
    /// Wall time of the episode.
    pub wall: Duration,
    /// Action values the actor graph produced outside [-1, 1] (clipped).
    pub clipped: u64,
    /// The live partner's counters (`--midi-in`).
    pub live: Option<LiveReport>,
}

/// The episode's parts, ready to run.
pub struct PianoEpisode {
    sim: SimProcess,
    roll: Arc<PianoRoll>,
    future: Box<dyn FutureSource>,
    actor: Option<Actor>,
    seed: u64,
    goal_offset: Option<usize>,
}

impl std::fmt::Debug for PianoEpisode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PianoEpisode")
            .field("sim", &self.sim)
            .field("seed", &self.seed)
            .finish_non_exhaustive()
    }
}

/// Everything an episode needs.
#[derive(Debug, Clone)]
pub struct EpisodeOptions {
    /// The simulator.
    pub sim: SimSpec,
    /// Where the lookahead comes from.
    pub lookahead: Lookahead,
    /// Rows of lookahead (ignored for [`Lookahead::None`]).
    pub horizon: usize,
    /// The policy.
    pub policy: PolicySpec,
    /// `midi_world_model.onnx` ([`Lookahead::WorldModel`]).
    pub world_model: PathBuf,
    /// The graph engine.
    pub engine: EngineConfig,
    /// Hear the partner through the live MIDI path instead of reading the song's roll
    /// ([`Lookahead::WorldModel`] only).
    pub midi_in: Option<MidiIn>,
}

/// Loads the song through the daemon's front end as RoboPianist loads it (notes outside the 88
/// keys dropped, `music.load`'s transpose) on the 50 ms grid.
pub fn load_roll(midi: &Path) -> Result<PianoRoll, PianoError> {
    let song = Song::from_file(
        midi,
        &LoadOptions {
            out_of_range: OutOfRange::Drop,
        },
    )?;
    Ok(PianoRoll::build(&song, &RollConfig::default())?)
}

impl PianoEpisode {
    /// Starts the simulator, builds the roll from the MIDI file it plays, loads the graphs and
    /// checks that the daemon and the simulator agree on the song's length.
    pub fn prepare(opts: &EpisodeOptions) -> Result<PianoEpisode, PianoError> {
        Self::prepare_for(opts, false)
    }

    /// [`Self::prepare`] for a run on the wall clock (`real_time`) or in virtual time.
    pub fn prepare_for(opts: &EpisodeOptions, real_time: bool) -> Result<PianoEpisode, PianoError> {
        let horizon = match opts.lookahead {
            Lookahead::None => 0,
            _ => opts.horizon,
        };
        if opts.lookahead != Lookahead::None && horizon == 0 {
            return Err(PianoError::Options(format!(
                "lookahead {} needs a horizon >= 1",
                opts.lookahead.name()
            )));
        }
        // A live input's options are checked before the simulator starts.
        if let Some(input) = &opts.midi_in {
            if opts.lookahead != Lookahead::WorldModel {
                return Err(PianoError::Options(format!(
                    "a live MIDI input feeds the world model: it needs --lookahead worldmodel, \
                     not {}",
                    opts.lookahead.name()
                )));
            }
            if let MidiIn::Port(name) = input {
                check_port(name, real_time)?;
            }
        }
        let mut spec = opts.sim.clone();
        spec.horizon = match opts.policy {
            PolicySpec::Scripted => horizon,
            PolicySpec::Actor(_) => 0,
        };
        spec.lazy_policy = matches!(opts.policy, PolicySpec::Actor(_));
        let sim = SimProcess::start(&spec)?;
        let roll = Arc::new(load_roll(&sim.ready().midi)?);
        if roll.n_steps() as u64 != sim.ready().song_steps {
            return Err(PianoError::Mismatch(format!(
                "{}: the daemon's roll has {} steps, the simulator's episode {}",
                sim.ready().midi.display(),
                roll.n_steps(),
                sim.ready().song_steps
            )));
        }
        let future: Box<dyn FutureSource> = match opts.lookahead {
            Lookahead::None => Box::new(NoFuture),
            Lookahead::GroundTruth => Box::new(GroundTruthFuture::new(Arc::clone(&roll), horizon)),
            Lookahead::WorldModel => {
                let wm = WorldModelFuture::load(
                    Arc::clone(&roll),
                    &opts.world_model,
                    &opts.engine,
                    horizon,
                )?;
                match &opts.midi_in {
                    None => Box::new(wm),
                    Some(input) => Box::new(wm.with_live(LivePartner::new(
                        input.clone(),
                        &sim.ready().midi,
                        real_time,
                    )?)),
                }
            }
        };
        let actor = match &opts.policy {
            PolicySpec::Scripted => None,
            PolicySpec::Actor(p) => Some(Actor::load(p, &opts.engine, sim.ready())?),
        };
        let mut off = 0;
        let mut goal_offset = None;
        for (key, n) in &sim.ready().obs_layout {
            if key == "goal" && *n >= PIANO_ROW {
                goal_offset = Some(off);
            }
            off += n;
        }
        Ok(PianoEpisode {
            sim,
            roll,
            future,
            actor,
            seed: spec.seed,
            goal_offset,
        })
    }

    /// The simulator's ready line.
    pub fn ready(&self) -> &Ready {
        self.sim.ready()
    }

    /// The daemon's piano roll of the song.
    pub fn roll(&self) -> &PianoRoll {
        &self.roll
    }

    /// Runs the episode on `clock` (a [`VirtualClock`] for evaluation, the monotonic clock for
    /// real time), one 50 ms period per step, until the simulator reports the last step. The
    /// simulator is stopped whatever happens.
    pub fn run<C: WaitClock>(mut self, clock: C) -> Result<PianoReport, PianoError> {
        let res = self.run_inner(clock);
        self.sim.stop();
        res
    }

    fn run_inner<C: WaitClock>(&mut self, clock: C) -> Result<PianoReport, PianoError> {
        let wall = Instant::now();
        let mut periodic =
            Periodic::new(clock, Duration::from_nanos(CONTROL_DT_NS), Duration::ZERO)
                .map_err(|e| PianoError::Options(e.to_string()))?;
        let policy = if self.actor.is_some() {
            PianoPolicy::Daemon
        } else {
            PianoPolicy::Scripted
        };
        let h = self.future.horizon();
        let mut req = PianoStep::new(Timestamp(0), 0, PianoCommand::Reset, policy, self.seed, 0);
        let first = self.sim.ready_timeout.max(self.sim.step_timeout);
        let mut obs = *self.sim.exchange_within(&mut req, 0, first)?;
        let song_steps = obs.song_steps;
        let mut goal = vec![0f32; PianoRoll::goal_len(0)];
        let mut step_hist = LatencyHistogram::new();
        let mut look_hist = LatencyHistogram::new();
        let mut reward = 0.0;
        let mut mismatches = 0;
        let mut t = 0u64;
        let mut max_lateness = 0i64;
        let mut sense_ns = 0u64;
        if let Some(off) = self.goal_offset
            && self.roll.n_steps() > 0
        {
            self.roll.fill_goal(0, 0, &mut goal)?;
            if obs.observation[off..off + PIANO_ROW] != goal[..] {
                mismatches += 1;
            }
        }
        loop {
            let wake = periodic.wait();
            let t0 = Instant::now();
            req = PianoStep::new(wake.deadline, 0, PianoCommand::Step, policy, self.seed, t);
            req.lookahead_rows = h as u32;
            let tl = Instant::now();
            self.future.fill(t, &mut req.future[..h * PIANO_ROW])?;
            look_hist.record(tl.elapsed().as_nanos() as u64);
            if let Some(actor) = self.actor.as_mut() {
                req.action_len = actor.action_len as u32;
                actor.act(t, &obs.observation[..obs.obs_len as usize], &mut req.action)?;
            }
            let infer_ns = tl.elapsed().as_nanos() as u64;
            let tx = Instant::now();
            // The first step (the scripted pianist's calibration) and the last (RoboPianist's
            // metrics over the whole song) take seconds: they get the start-up limit.
            obs = if t == 0 || t + 1 >= song_steps {
                *self.sim.exchange_within(&mut req, t + 1, first)?
            } else {
                *self.sim.exchange(&mut req, t + 1)?
            };
            let exchange_ns = tx.elapsed().as_nanos() as u64;
            // The front end's check of the new observation: the simulator's goal row 0 against
            // the daemon's roll.
            let ts = Instant::now();
            if let Some(off) = self.goal_offset
                && ((t + 1) as usize) < self.roll.n_steps()
                && obs.status() != Some(PianoStatus::Last)
            {
                self.roll.fill_goal((t + 1) as usize, 0, &mut goal)?;
                if obs.observation[off..off + PIANO_ROW] != goal[..] {
                    mismatches += 1;
                }
            }
            let check_ns = ts.elapsed().as_nanos() as u64;
            let total_ns = t0.elapsed().as_nanos() as u64;
            step_hist.record(total_ns);
            // Telemetry on the water profile's slots: sense = the front end's goal check,
            // infer = the lookahead and the actor, publish = the simulator's round trip.
            let lateness = i64::try_from(wake.lateness_ns).unwrap_or(i64::MAX);
            max_lateness = max_lateness.max(lateness);
            let mut tm = Telemetry::new(wake.deadline, t, t, CONTROL_DT_NS);
            tm.lateness_ns = lateness;
            tm.max_lateness_ns = max_lateness;
            let mut stage = [0u64; TELEMETRY_STAGES];
            stage[awm_ipc::stage::SENSE] = sense_ns.max(1);
            stage[awm_ipc::stage::INFER] = infer_ns.max(1);
            stage[awm_ipc::stage::PUBLISH] = exchange_ns.max(1);
            stage[awm_ipc::stage::OTHER] = total_ns
                .saturating_sub(infer_ns + exchange_ns + check_ns)
                .max(1);
            tm.stage_ns = stage;
            tm.overruns = periodic.missed_total();
            self.sim.publish_telemetry(tm);
            sense_ns = check_ns;
            reward += obs.reward;
            t += 1;
            if obs.status() == Some(PianoStatus::Last) {
                break;
            }
            if t > song_steps.max(1) * 2 + 1000 {
                return Err(PianoError::BadAnswer {
                    step: t,
                    why: format!("no last step after {t} steps of a {song_steps}-step song"),
                });
            }
        }
        Ok(PianoReport {
            f1: obs.f1,
            precision: obs.precision,
            recall: obs.recall,
            steps: t,
            song_steps,
            reward,
            goal_mismatches: mismatches,
            missed_periods: periodic.missed_total(),
            step_ns: step_hist.summary(),
            lookahead_ns: look_hist.summary(),
            wall: wall.elapsed(),
            clipped: self.actor.as_ref().map_or(0, Actor::clipped),
            live: self.future.live_report(),
        })
    }
}

/// Runs one episode in virtual time.
pub fn run_virtual(opts: &EpisodeOptions) -> Result<PianoReport, PianoError> {
    PianoEpisode::prepare(opts)?.run(VirtualClock::new(Timestamp(1_000_000_000)))
}

/// Runs one episode in real time: one step per 50 ms of the monotonic clock (20 Hz), as on the
/// robot PC; a step that overruns its period is counted in `missed_periods`.
pub fn run_real_time(opts: &EpisodeOptions) -> Result<PianoReport, PianoError> {
    PianoEpisode::prepare_for(opts, true)?.run(awm_core::MonotonicClock)
}
