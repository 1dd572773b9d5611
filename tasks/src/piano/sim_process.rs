//! The simulator process (`midi/python/sim_server.py`): how it is started ([`SimSpec`]), its ready
//! line ([`Ready`]), the lock-step exchange of one [`PianoStep`] and one [`PianoObs`] per step
//! over iceoryx2 ([`SimProcess`]) and its supervision: a stall, an exit or a bad answer is an
//! error naming the step, and the child is always stopped and reaped (also on drop).

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use awm_core::Timestamp;
use awm_ipc::{
    AwmNode, IpcError, IpcSettings, PIANO_LOOKAHEAD_MAX, PianoCommand, PianoObs, PianoPolicy,
    PianoStatus, PianoStep, Telemetry, services,
};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use serde::Deserialize;

use awm_midi::Hand;

use super::{CONTROL_DT_S, PianoError};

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
    /// Future rows in the observation's goal (RoboPianist's `n_steps_lookahead`; 1 when the
    /// ready line predates the field).
    #[serde(default = "one")]
    pub obs_lookahead: usize,
    /// The hand whose part the simulator plays (`left`, `right`), or `both` (the whole song;
    /// also when the ready line predates the field).
    #[serde(default = "both")]
    pub part: String,
    /// The whole song's fingers, one per note in NoteSequence order (how the daemon splits the
    /// parts; empty when the ready line predates the field).
    #[serde(default)]
    pub fingering: Vec<u8>,
    /// The simulator's process id.
    #[serde(default)]
    pub pid: u32,
}

fn one() -> usize {
    1
}

fn both() -> String {
    "both".to_string()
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
    /// Future goal rows in the observation (RoboPianist's `n_steps_lookahead`, default 1): an
    /// imported actor's, which the daemon overwrites with its own lookahead each step.
    pub obs_lookahead: usize,
    /// Episode seed.
    pub seed: u64,
    /// End the episode after this many steps.
    pub max_steps: Option<u64>,
    /// A test hook passed to the server (`stall@N`, `die@N`, `raise@N`).
    pub fault: Option<String>,
    /// Build the scripted pianist only at the first Scripted reset (`--lazy-policy`; saves its
    /// ~6 s calibration when an actor graph plays).
    pub lazy_policy: bool,
    /// Play only this hand's part of the song (the duet, `--part`); `None`: the whole song.
    pub part: Option<Hand>,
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
            obs_lookahead: 1,
            seed: 0,
            max_steps: None,
            fault: None,
            lazy_policy: false,
            part: None,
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
    pub(super) step_timeout: Duration,
    pub(super) ready_timeout: Duration,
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
            .arg("--obs-lookahead")
            .arg(spec.obs_lookahead.to_string())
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
        if let Some(hand) = spec.part {
            cmd.arg("--part").arg(hand.name());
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
        if ready.obs_lookahead != spec.obs_lookahead {
            return Err(fail(
                &mut child,
                "ready line",
                format!(
                    "obs_lookahead {} (asked for {})",
                    ready.obs_lookahead, spec.obs_lookahead
                ),
            ));
        }
        let part = spec.part.map_or("both", Hand::name);
        if ready.part != part {
            return Err(fail(
                &mut child,
                "ready line",
                format!("part {:?} (asked for {part:?})", ready.part),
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
