//! `awmd`'s threads: audio (the WAV source's own thread + a front-end worker), camera, the 50 ms
//! control loop, the 40 Hz command streamer and the supervisor (the caller of [`run`]).
//!
//! The loop runs every tick through [`TickCore::tick`] and hands action chunks to the streamer
//! thread through [`ChunkSlot`] (a seqlock of atomics) and its tick reports through an SPSC ring;
//! the streamer thread owns every iceoryx2 port and runs each cycle through
//! [`StreamSide::cycle`] — the same functions the virtual-time driver ([`crate::virtual_time`]) runs.
//! The loop and the streamer never call `tracing`: they write [`rtlog`] records.
//!
//! In teleop mode (`[control] mode = "teleop"`) the `awm-teleop` thread ([`crate::teleop`])
//! polls the device and the streamer takes its twist as the target
//! ([`StreamSide::cycle_target`]); the loop keeps sensing but runs no inference (its worker is
//! not started) and hands over no chunk.
//!
//! Signals: SIGTERM / SIGINT stop (zero twists, heartbeat `Stopping`); SIGHUP reloads what is
//! safe to reload ([`DaemonConfig::check_reload`]) with `RELOADING=1` … `READY=1`.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use awm_audio::device::{DeviceSource, DeviceStats};
use awm_audio::frontend::WorkerStats;
use awm_audio::source::{AudioSource, EventSink, SourceHandle, WavSource};
use awm_audio::window::WindowReader;
use awm_camera::FrameReader;
use awm_core::{MonotonicClock, Timestamp};
use awm_ipc::{
    ArmState, AwmNode, DaemonState, Heartbeat, IpcSettings, Svc, Telemetry, TwistCommand, services,
};
use awm_onnx::{GraphId, TickError};

pub use crate::stream::{ChunkSlot, MAX_CHUNK};

use crate::config::{
    ArmSource, AudioInput, CameraInput, ConfigError, ControlMode, DaemonConfig, Trigger,
};
use crate::ipc_sensors::{
    self, AudioFrontStats, CameraSpec, CameraStats, IpcAudioSource, IpcCameraStats, SensorReporter,
    TeeSpec,
};
use crate::stream::{ArmPositionCell, ChunkEvent, Mailbox, Outputs, StreamSettings, StreamSide};
use crate::teleop::{TeleopLink, TeleopSample};
use crate::tick::{
    Begun, CameraChain, Inference, SensorSpec, TickCore, TickOutcome, TickReport, audio_chain,
    camera_chain,
};
use awm_rt::notify::{Notifier, WatchdogGate, watchdog_interval};
use awm_rt::period::{LatencyHistogram, Periodic, WaitClock};
use awm_rt::rtlog::{self, Logger, Record, RecordKind};
use awm_rt::sched::apply_rt;

/// Why the daemon could not start.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A stage failed to come up; `what` names it.
    #[error("{what}: {why}")]
    Startup {
        /// The stage.
        what: &'static str,
        /// The error text.
        why: String,
    },
    /// Threads could not be spawned.
    #[error("spawning thread {name}: {source}")]
    Spawn {
        /// Thread name.
        name: &'static str,
        /// The error.
        source: std::io::Error,
    },
}

fn startup(what: &'static str) -> impl FnOnce(String) -> RunError {
    move |why| RunError::Startup { what, why }
}

/// Why a reload (SIGHUP) was refused; the running configuration stays in force.
#[derive(Debug, thiserror::Error)]
pub enum ReloadError {
    /// The new file is malformed, invalid, or changes a field that is not reloadable (the
    /// message names the file and the field).
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The streamer refused the new settings.
    #[error("config {}: the streamer refuses it: {source}", path.display())]
    Streamer {
        /// The file.
        path: std::path::PathBuf,
        /// The error.
        source: awm_streamer::StreamerError,
    },
    /// The streamer thread did not take the new settings in time.
    #[error("the streamer thread did not take the new settings within {0:?}")]
    Handover(Duration),
}

/// Counters and gauges shared by the threads (all atomics).
#[derive(Debug)]
pub struct Shared {
    /// Stop request (signal or fatal error).
    pub stop: AtomicBool,
    /// Control-loop periods served (the watchdog's tick counter).
    pub ticks: AtomicU64,
    /// Ticks that ran the pipeline successfully.
    pub ok_ticks: AtomicU64,
    /// Ticks skipped: window still filling.
    pub skip_filling: AtomicU64,
    /// Ticks skipped: no fresh camera frame.
    pub skip_stale: AtomicU64,
    /// Ticks skipped: the policy reads the tool position and no arm state was fresh.
    pub skip_stale_arm: AtomicU64,
    /// Ticks skipped: the window's newest frame was older than `control.audio_max_age_ms`.
    pub skip_stale_audio: AtomicU64,
    /// Ticks skipped: the window held frames marked bad (non-finite or disowned samples).
    pub skip_bad_audio: AtomicU64,
    /// The newest measured tool position (streamer thread → control loop).
    pub arm_position: ArmPositionCell,
    /// Ticks whose `Pipeline::tick` failed (nothing submitted).
    pub tick_errors: AtomicU64,
    /// Missed periods of the loop.
    pub missed: AtomicU64,
    /// Ticks whose work ran past the next deadline.
    pub overruns: AtomicU64,
    /// Tick work time p50 / p99 / max (ns) over the ticks that ran the pipeline.
    pub tick_p50_ns: AtomicU64,
    /// See `tick_p50_ns`.
    pub tick_p99_ns: AtomicU64,
    /// See `tick_p50_ns`.
    pub tick_max_ns: AtomicU64,
    /// The pipeline is loaded and warmed up.
    pub warmed: AtomicBool,
    /// The first full window was read.
    pub window_full: AtomicBool,
    /// The supervisor declared the daemon running (heartbeat `Running`).
    pub running: AtomicBool,
    /// Commands published so far.
    pub commands: AtomicU64,
    /// Chunks the streamer rejected.
    pub chunks_rejected: AtomicU64,
    /// Stalls the streamer detected (a gap between its cycles over `command.stall_reset_ms`).
    pub stalls: AtomicU64,
    /// The longest such gap, ns.
    pub stall_max_ns: AtomicU64,
    /// Chunks refused as plans computed before a stall.
    pub stale_chunks: AtomicU64,
    /// ArmState messages received.
    pub arm_states: AtomicU64,
    /// Streamer cycles during which the loop owed a chunk (overrun or skipped tick).
    pub late_cycles: AtomicU64,
    /// Telemetry messages published.
    pub telemetry: AtomicU64,
    /// Reloads the streamer thread swapped in.
    pub reloads: AtomicU64,
    /// The last published twist (f32 bits).
    pub twist: [AtomicU32; 6],
    /// The chunk handoff.
    pub chunk: ChunkSlot,
    /// New streamer settings from a reload (supervisor → streamer thread).
    pub incoming: Mailbox<StreamSettings>,
    /// The settings a reload replaced (streamer thread → supervisor, which drops them).
    pub retired: Mailbox<StreamSettings>,
    /// `control.mode`.
    pub mode: ControlMode,
    /// Teleop mode: the device thread's newest state and its counters.
    pub teleop: Arc<TeleopLink>,
    /// Teleop mode: streamer cycles that took the device's twist as the target.
    pub teleop_engaged_cycles: AtomicU64,
    /// Teleop mode: streamer cycles with a zero target (dead-man released, stale, failed or an
    /// old state).
    pub teleop_zero_cycles: AtomicU64,
    /// Teleop mode: loop ticks whose sensing succeeded (no inference runs on them).
    pub sensed_ticks: AtomicU64,
}

impl Shared {
    fn new(mode: ControlMode) -> Self {
        Self {
            stop: AtomicBool::new(false),
            ticks: AtomicU64::new(0),
            ok_ticks: AtomicU64::new(0),
            skip_filling: AtomicU64::new(0),
            skip_stale: AtomicU64::new(0),
            skip_stale_arm: AtomicU64::new(0),
            skip_stale_audio: AtomicU64::new(0),
            skip_bad_audio: AtomicU64::new(0),
            arm_position: ArmPositionCell::default(),
            tick_errors: AtomicU64::new(0),
            missed: AtomicU64::new(0),
            overruns: AtomicU64::new(0),
            tick_p50_ns: AtomicU64::new(0),
            tick_p99_ns: AtomicU64::new(0),
            tick_max_ns: AtomicU64::new(0),
            warmed: AtomicBool::new(false),
            window_full: AtomicBool::new(false),
            running: AtomicBool::new(false),
            commands: AtomicU64::new(0),
            chunks_rejected: AtomicU64::new(0),
            stalls: AtomicU64::new(0),
            stall_max_ns: AtomicU64::new(0),
            stale_chunks: AtomicU64::new(0),
            arm_states: AtomicU64::new(0),
            late_cycles: AtomicU64::new(0),
            telemetry: AtomicU64::new(0),
            reloads: AtomicU64::new(0),
            twist: std::array::from_fn(|_| AtomicU32::new(0)),
            chunk: ChunkSlot::new(MAX_CHUNK),
            incoming: Mailbox::new(),
            retired: Mailbox::new(),
            mode,
            teleop: Arc::new(TeleopLink::default()),
            teleop_engaged_cycles: AtomicU64::new(0),
            teleop_zero_cycles: AtomicU64::new(0),
            sensed_ticks: AtomicU64::new(0),
        }
    }

    fn twist(&self) -> [f32; 6] {
        std::array::from_fn(|i| f32::from_bits(self.twist[i].load(Ordering::Relaxed)))
    }
}

// ---------------------------------------------------------------------------------------------
// Signals

fn install_signal_handlers() -> Result<(&'static AtomicBool, &'static AtomicBool), RunError> {
    let flags = awm_rt::signals::install(awm_rt::signals::Reload::OnSighup)
        .map_err(|e| startup("signal handler")(e.to_string()))?;
    Ok((&flags.terminate, &flags.reload))
}

/// Packs a [`TickError`] into a record's `b` (graph index | kind << 8 | step << 16) and `c`
/// (index of the first non-finite value); [`describe_record`] unpacks it on the logger thread.
fn encode_tick_error(e: &TickError) -> (u64, f64) {
    let code = |g: GraphId| GraphId::ALL.iter().position(|x| *x == g).unwrap_or(0xff) as u64;
    match e {
        TickError::NonFinite(n) => (
            code(n.graph) | (1 << 8) | (u64::from(n.step) << 16),
            n.index as f64,
        ),
        TickError::Engine(g) => (code(*g) | (2 << 8), 0.0),
        TickError::BadBuffer(g) => (code(*g) | (3 << 8), 0.0),
        TickError::MissingInput(g) => (code(*g) | (4 << 8), 0.0),
    }
}

/// The logger threads' sink: the daemon's own event codes in words, everything else as is.
fn describe_record(r: &Record) {
    let graph = |b: u64| {
        GraphId::ALL
            .get((b & 0xff) as usize)
            .map_or("?", |g| g.name())
    };
    if r.kind == RecordKind::Warning && r.a == EV_STALL {
        tracing::warn!(
            target: "awm::rt",
            ts_s = r.ts.as_secs_f64(),
            gap_ms = r.c,
            "stall: no streamer cycle for {:.1} ms (process stopped, VM paused or thread \
             starved); the plan and motion state were dropped, the arm restarts from rest on a \
             chunk from a tick after the stall",
            r.c
        );
        return;
    }
    if r.kind == RecordKind::Warning && r.a == EV_STALE_CHUNK {
        tracing::warn!(
            target: "awm::rt",
            ts_s = r.ts.as_secs_f64(),
            "chunk {} refused: its tick's deadline lies before the last stall's end",
            r.b
        );
        return;
    }
    if r.kind != RecordKind::Error || r.a != EV_TICK_ERROR {
        rtlog::emit_tracing(r);
        return;
    }
    // A broken model fails every tick: say it at most once a second, with the count since.
    static LAST_NS: AtomicU64 = AtomicU64::new(0);
    static SUPPRESSED: AtomicU64 = AtomicU64::new(0);
    let last = LAST_NS.load(Ordering::Relaxed);
    if last != 0 && r.ts.nanos().saturating_sub(last) < 1_000_000_000 {
        SUPPRESSED.fetch_add(1, Ordering::Relaxed);
        return;
    }
    LAST_NS.store(r.ts.nanos().max(1), Ordering::Relaxed);
    let also = SUPPRESSED.swap(0, Ordering::Relaxed);
    let ts_s = r.ts.as_secs_f64();
    let g = graph(r.b);
    if also > 0 {
        tracing::error!(target: "awm::rt", "{also} more tick errors in the last second (not shown)");
    }
    match (r.b >> 8) & 0xff {
        1 => tracing::error!(
            target: "awm::rt",
            ts_s,
            "tick rejected: non-finite (NaN/Inf) output of graph {g} at step {}, index {}; \
             nothing reaches the streamer",
            r.b >> 16,
            r.c as u64
        ),
        2 => {
            tracing::error!(target: "awm::rt", ts_s, "tick failed: the engine's run of graph {g} failed")
        }
        4 => tracing::error!(
            target: "awm::rt",
            ts_s,
            "tick failed: graph {g} declares tool_position and no tool position was given"
        ),
        _ => {
            tracing::error!(target: "awm::rt", ts_s, "tick failed: wrong buffer length for graph {g}")
        }
    }
}

// rtlog record codes (field `a` of `RecordKind::Event/Error/Warning`).
const EV_TICK_ERROR: u64 = 1;
const EV_CHUNK_REJECTED: u64 = 2;
const EV_IPC_SEND: u64 = 3;
const EV_IPC_RECEIVE: u64 = 4;
const EV_MISSED: u64 = 5;
const EV_RELOADED: u64 = 6;
const EV_STALL: u64 = 7;
const EV_STALE_CHUNK: u64 = 8;

/// Hooks of the binary into the daemon.
#[derive(Default)]
pub struct RunHooks {
    /// Applies a `tracing` filter (`log.level`) on reload; `Ok(false)` = deliberately not
    /// applied (e.g. `RUST_LOG` overrides it). `None`: log levels are not reloadable.
    #[allow(clippy::type_complexity)]
    pub log_filter: Option<Box<dyn Fn(&str) -> Result<bool, String> + Send + Sync>>,
}

impl std::fmt::Debug for RunHooks {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunHooks")
            .field("log_filter", &self.log_filter.is_some())
            .finish()
    }
}

/// Logs which arm section the streamer uses and its values.
pub fn log_arm(cfg: &DaemonConfig) {
    let a = &cfg.arm;
    let from = match &cfg.arm_source {
        ArmSource::File(_) => "calibration file",
        ArmSource::BuiltIn | ArmSource::FileWithoutArm(_) => "built-in defaults",
    };
    tracing::info!(
        source = %cfg.arm_source,
        max_velocity = ?a.limits.max_velocity,
        max_acceleration = ?a.limits.max_acceleration,
        max_jerk = ?a.limits.max_jerk,
        workspace = ?a.workspace.map(|w| (w.min_m, w.max_m, w.mode)),
        policy_frame = ?a.frames.policy,
        command_frame = ?cfg.command.frame,
        calib_rotation_xyzw = ?a.frames.calib_rotation_xyzw,
        lever_arm_m = ?a.frames.lever_arm_m,
        on_overrun = ?cfg.command.on_overrun,
        overrun_decay_tau_ms = cfg.command.overrun_decay_tau_ms,
        "streamer limits, workspace and frames from the {from}"
    );
}

// ---------------------------------------------------------------------------------------------
// The daemon

/// Runs the daemon until SIGTERM/SIGINT; `Ok(())` is a clean stop.
pub fn run(cfg: DaemonConfig) -> Result<(), RunError> {
    run_with(cfg, RunHooks::default())
}

/// [`run`] with the binary's hooks (log-level reload).
pub fn run_with(cfg: DaemonConfig, hooks: RunHooks) -> Result<(), RunError> {
    let (term, reload) = install_signal_handlers()?;
    let shared = Arc::new(Shared::new(cfg.control.mode));
    let notifier = Notifier::from_env().map_err(|e| startup("NOTIFY_SOCKET")(e.to_string()))?;
    if !notifier.is_enabled() {
        tracing::info!("NOTIFY_SOCKET not set: systemd notifications off");
    }
    tracing::info!(config = %cfg.source.display(), mode = %cfg.control.mode, "awmd starting");
    // Teleop mode: the device is opened first, so that one that cannot be opened fails the
    // start-up naming it (later failures are reopened by the teleop thread).
    let teleop_dev = match (&cfg.control.mode, &cfg.teleop) {
        (ControlMode::Teleop, Some(t)) => Some((
            t.clone(),
            crate::teleop::open(t).map_err(|e| startup("teleop device")(e.to_string()))?,
        )),
        (ControlMode::Teleop, None) => {
            return Err(startup("teleop")(
                "control.mode = \"teleop\" without a [teleop] table".into(),
            ));
        }
        (ControlMode::Policy, _) => None,
    };
    if cfg.audio.calib.is_none() {
        tracing::info!(
            "no audio.calib configured: normalising with the built-in \
             Normaliser::min_max(-15.942385, 10.0, clip = true)"
        );
    }
    log_arm(&cfg);
    // What the bundle's graphs declare of their inputs: the chains are built to it.
    let sensors =
        SensorSpec::from_bundle(&cfg).map_err(|e| startup("model bundle")(e.to_string()))?;
    tracing::info!(
        fbank = ?sensors.fbank,
        image_w = sensors.image.out_w,
        image_h = sensors.image.out_h,
        image_norm = ?sensors.image.norm,
        "sensor format from the model bundle's metadata"
    );

    // --- audio: the WAV file or awm/audio, into the same ring → front end → window
    let mut ipc_audio_stats = None;
    let mut device_stats: Option<Arc<DeviceStats>> = None;
    let source: Box<dyn AudioSource> = match &cfg.audio_input {
        AudioInput::Wav(path) => Box::new(
            WavSource::open(
                path.clone(),
                cfg.audio.channel,
                cfg.audio.pacing,
                cfg.audio.looped,
            )
            .map_err(|e| startup("audio.wav")(e.to_string()))?,
        ),
        AudioInput::Ipc {
            sample_rate,
            channel,
        } => {
            let src = IpcAudioSource::new(
                IpcSettings::from_env(),
                &format!("{}-audio", cfg.ipc.node_name),
                *sample_rate,
                *channel,
            );
            ipc_audio_stats = Some(src.stats());
            Box::new(src)
        }
        AudioInput::Device(dev) => {
            let src = DeviceSource::open(dev.clone())
                .map_err(|e| startup("audio.device")(e.to_string()))?;
            device_stats = Some(src.stats());
            Box::new(src)
        }
    };
    let rate = source.info().sample_rate;
    let name = source.info().name.clone();
    let source_channel = u32::from(source.info().channel);
    // `[ipc] publish_sensors`: what awmd itself captures goes out on awm/audio and awm/camera
    // (an IPC source is never republished: its publisher already is there).
    let publish_stats = cfg
        .ipc
        .publish_sensors
        .then(|| Arc::new(ipc_sensors::PublishStats::default()));
    let tee = |suffix: &str| {
        publish_stats.as_ref().map(|stats| TeeSpec {
            settings: IpcSettings::from_env(),
            node_name: format!("{}-{suffix}", cfg.ipc.node_name),
            stats: stats.clone(),
        })
    };
    let audio_tee = match cfg.audio_input {
        AudioInput::Ipc { .. } => None,
        AudioInput::Wav(_) | AudioInput::Device(_) => tee("audio"),
    };
    let chain =
        audio_chain(&cfg, &sensors, rate, &name).map_err(|e| startup("audio")(e.to_string()))?;
    let mut worker = chain.worker;
    let window = chain.window;
    let (etx, erx) = mpsc::sync_channel(64);
    let audio_handle: SourceHandle = source
        .start(chain.ring, EventSink::new(etx))
        .map_err(|e| startup("audio source")(e.to_string()))?;
    tracing::info!(source = %name, rate, "audio source started");
    let poll = Duration::from_millis(cfg.audio.poll_ms);
    let sh = shared.clone();
    let front = Arc::new(AudioFrontStats::default());
    let front2 = front.clone();
    let (tee_tx, tee_rx) = mpsc::sync_channel::<Result<(), String>>(1);
    let frontend_thread = spawn("awm-frontend", move || {
        // The audio tee's port lives on this thread (iceoryx2 ports are single-threaded).
        let mut tee = match audio_tee.map(|t| {
            let service = t.settings.service_name(awm_ipc::services::AUDIO.suffix);
            ipc_sensors::AudioTee::open(&t, rate, source_channel)
                .map_err(|e| format!("publishing on {service}: {e}"))
        }) {
            Some(Err(e)) => {
                let _ = tee_tx.send(Err(e));
                return;
            }
            Some(Ok(t)) => Some(t),
            None => None,
        };
        let _ = tee_tx.send(Ok(()));
        // FNV-1a over the bits of every frame since the chain's last (re)start: the status
        // line's `features=N/digest`, to compare a live run with `awm fbank` bit for bit.
        let mut digest = ipc_sensors::FeatureDigest::default();
        while !sh.stop.load(Ordering::Relaxed) {
            worker.poll_with(
                |block| {
                    if let Some(t) = &mut tee {
                        t.publish(block);
                    }
                },
                |index, _, frame| digest.add(index, frame),
            );
            front2.publish(&worker.stats(), &digest);
            for ev in erx.try_iter() {
                tracing::info!(?ev, "audio source event");
            }
            std::thread::sleep(poll);
        }
        let s: WorkerStats = worker.stats();
        tracing::info!(
            frames = s.frames,
            gaps = s.gaps,
            dropped = s.dropped_samples,
            nonfinite_samples = s.nonfinite_samples,
            bad_frames = s.bad_frames,
            "front end stopped"
        );
    })?;

    match tee_rx.recv_timeout(Duration::from_secs(10)) {
        Ok(Ok(())) => {}
        Ok(Err(e)) => {
            shared.stop.store(true, Ordering::SeqCst);
            let _ = frontend_thread.join();
            stop_audio(audio_handle);
            return Err(startup("audio publisher")(e));
        }
        Err(_) => {
            shared.stop.store(true, Ordering::SeqCst);
            let _ = frontend_thread.join();
            stop_audio(audio_handle);
            return Err(startup("audio publisher")(
                "the front-end thread did not open awm/audio within 10 s".into(),
            ));
        }
    }

    // --- camera: synthetic or awm/camera, through the same preprocessing and handoff
    let CameraChain {
        pre,
        tx: cam_tx,
        rx: cam_rx,
        image_len,
        tensor,
    } = camera_chain(&sensors).map_err(|e| startup("camera preprocess")(e.to_string()))?;
    let mut ipc_camera_stats = None;
    let camera_tee = match cfg.camera_input {
        CameraInput::Ipc { .. } => None,
        _ => tee("camera"),
    };
    let spec = match &cfg.camera_input {
        CameraInput::Ipc { width, height } => {
            let stats = Arc::new(IpcCameraStats::default());
            ipc_camera_stats = Some(stats.clone());
            CameraSpec::Ipc {
                settings: IpcSettings::from_env(),
                node_name: format!("{}-camera", cfg.ipc.node_name),
                width: *width,
                height: *height,
                stats,
            }
        }
        other => CameraSpec::Source(other.clone()),
    };
    let camera_stats = Arc::new(CameraStats::default());
    let sh = shared.clone();
    let started = ipc_sensors::spawn_camera(
        spec,
        camera_tee,
        camera_stats.clone(),
        pre,
        tensor,
        cam_tx,
        move || sh.stop.load(Ordering::Relaxed),
    );
    let camera_thread = match started {
        Ok(t) => t,
        Err(e) => {
            shared.stop.store(true, Ordering::SeqCst);
            let _ = frontend_thread.join();
            stop_audio(audio_handle);
            return Err(startup("camera")(e));
        }
    };
    let mut sensors = SensorReporter::new(ipc_audio_stats, ipc_camera_stats)
        .with_front_end(front)
        .with_device(device_stats)
        .with_camera(camera_stats)
        .with_publish(publish_stats);

    // --- control loop (loads the pipeline on its own thread, then runs)
    let (ltx, lrx) = mpsc::sync_channel::<Result<(usize, usize), String>>(1);
    let (loop_log_tx, loop_log_rx) = rtlog::channel::<Record>(1024);
    let loop_logger =
        Logger::spawn_with_sink(loop_log_rx, Duration::from_millis(100), describe_record).map_err(
            |source| RunError::Spawn {
                name: "awm-rtlog",
                source,
            },
        )?;
    let (rep_tx, rep_rx) = rtlog::channel::<TickReport>(64);
    let sh = shared.clone();
    let lcfg = cfg.clone();
    let loop_thread = spawn("awm-loop", move || {
        control_loop(
            &sh,
            &lcfg,
            window,
            cam_rx,
            image_len,
            loop_log_tx,
            rep_tx,
            ltx,
        );
    })?;

    // --- streamer + IPC
    let (stx, srx) = mpsc::sync_channel::<Result<(), String>>(1);
    let (str_log_tx, str_log_rx) = rtlog::channel::<Record>(1024);
    let str_logger =
        Logger::spawn_with_sink(str_log_rx, Duration::from_millis(100), describe_record).map_err(
            |source| RunError::Spawn {
                name: "awm-rtlog",
                source,
            },
        )?;
    let sh = shared.clone();
    let scfg = cfg.clone();
    let streamer_thread = spawn("awm-streamer", move || {
        streamer_loop(&sh, &scfg, str_log_tx, rep_rx, stx);
    })?;

    let mut threads = Threads {
        shared: shared.clone(),
        list: vec![loop_thread, streamer_thread, camera_thread, frontend_thread],
        audio: Some(audio_handle),
        loggers: vec![loop_logger, str_logger],
    };
    if let Some((tcfg, dev)) = teleop_dev {
        let sh = shared.clone();
        let link = shared.teleop.clone();
        let publish = crate::teleop::TeleopPublish {
            settings: IpcSettings::from_env(),
            node_name: format!("{}-teleop", cfg.ipc.node_name),
        };
        match crate::teleop::spawn(tcfg, dev, link, publish, move || {
            sh.stop.load(Ordering::Relaxed)
        }) {
            Ok(t) => threads.list.push(t),
            Err(e) => {
                threads.shutdown();
                return Err(startup("teleop")(e));
            }
        }
    }

    // --- start-up: both the loop (pipeline) and the streamer (IPC) must report
    let mut pipeline_ok = None;
    let mut streamer_ok = None;
    while pipeline_ok.is_none() || streamer_ok.is_none() {
        if term.load(Ordering::SeqCst) {
            tracing::info!("signal during start-up: stopping");
            let _ = notifier.stopping();
            threads.shutdown();
            return Ok(());
        }
        if pipeline_ok.is_none() {
            match lrx.try_recv() {
                Ok(Ok(dims)) => pipeline_ok = Some(dims),
                Ok(Err(e)) => {
                    threads.shutdown();
                    return Err(startup("pipeline")(e));
                }
                Err(mpsc::TryRecvError::Empty) => {}
                Err(mpsc::TryRecvError::Disconnected) => {
                    threads.shutdown();
                    return Err(startup("pipeline")("control loop thread exited".into()));
                }
            }
        }
        if streamer_ok.is_none() {
            match srx.try_recv() {
                Ok(Ok(())) => streamer_ok = Some(()),
                Ok(Err(e)) => {
                    threads.shutdown();
                    return Err(startup("streamer/ipc")(e));
                }
                Err(mpsc::TryRecvError::Empty) => {}
                Err(mpsc::TryRecvError::Disconnected) => {
                    threads.shutdown();
                    return Err(startup("streamer/ipc")("streamer thread exited".into()));
                }
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    tracing::info!("pipeline warmed up, IPC open; waiting for the first full window");

    // --- supervisor
    let wd = watchdog_interval().map_err(|e| startup("WATCHDOG_USEC")(e.to_string()))?;
    let mut gate = WatchdogGate::new(shared.ticks.load(Ordering::Relaxed));
    let mut next_ping = Instant::now();
    let mut next_status = Instant::now() + Duration::from_secs(1);
    let mut ready = false;
    let mut current = cfg;
    while !term.load(Ordering::SeqCst) && !shared.stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(20));
        if !ready
            && shared.warmed.load(Ordering::Acquire)
            && shared.window_full.load(Ordering::Acquire)
        {
            ready = true;
            shared.running.store(true, Ordering::Release);
            let _ = notifier.ready();
            let _ = notifier.status("running");
            tracing::info!("ready: first window full, heartbeat Running");
        }
        if reload.swap(false, Ordering::SeqCst) {
            let _ = notifier.reloading(MonotonicClock::now());
            tracing::info!(config = %current.source.display(), "SIGHUP: reloading");
            match reload_config(&current, &shared, &hooks) {
                Ok(new) => {
                    current = new;
                    let _ = notifier.status("running (reloaded)");
                    tracing::info!(config = %current.source.display(), "reloaded");
                }
                Err(e) => {
                    tracing::error!("reload refused, the running configuration is kept: {e}");
                    let _ = notifier.status(&format!("running; reload refused: {e}"));
                }
            }
            // READY=1 ends the reload either way (the old configuration is in force on error).
            let _ = notifier.ready();
        }
        if let Some(iv) = wd
            && Instant::now() >= next_ping
        {
            next_ping = Instant::now() + iv / 2;
            let _ = gate.ping_if_advanced(shared.ticks.load(Ordering::Relaxed), &notifier);
        }
        if Instant::now() >= next_status {
            next_status += Duration::from_secs(1);
            status_line(&shared, &sensors.status_fields());
            sensors.check();
        }
    }
    tracing::info!("stopping");
    let _ = notifier.stopping();
    status_line(&shared, &sensors.status_fields());
    sensors.check();
    sensors.totals();
    threads.shutdown();
    tracing::info!("stopped");
    Ok(())
}

/// How long the supervisor waits for the streamer thread to take reloaded settings.
const HANDOVER_TIMEOUT: Duration = Duration::from_secs(3);

/// Reloads `current`'s file: parse and validate, refuse non-reloadable changes, build the new
/// streamer settings here (they allocate), hand them to the streamer thread, drop the old ones
/// here, apply the log level. On any error nothing has changed.
fn reload_config(
    current: &DaemonConfig,
    shared: &Shared,
    hooks: &RunHooks,
) -> Result<DaemonConfig, ReloadError> {
    let new = current.reload()?;
    current.check_reload(&new)?;
    let settings = StreamSettings::from_config(&new).map_err(|source| ReloadError::Streamer {
        path: new.source.clone(),
        source,
    })?;
    drop(shared.retired.take());
    if let Err(back) = shared.incoming.put(Box::new(settings)) {
        // Cannot happen (the supervisor is the only writer and waits below); refuse anyway.
        drop(back);
        return Err(ReloadError::Handover(Duration::ZERO));
    }
    let t0 = Instant::now();
    loop {
        if let Some(old) = shared.retired.take() {
            drop(old);
            break;
        }
        if t0.elapsed() > HANDOVER_TIMEOUT || shared.stop.load(Ordering::Relaxed) {
            // Take the settings back if the streamer has not; if it took them meanwhile, they
            // are in force and only the old ones' return is late.
            if shared.incoming.take().is_some() {
                return Err(ReloadError::Handover(HANDOVER_TIMEOUT));
            }
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    log_arm(&new);
    if new.log != current.log {
        match &hooks.log_filter {
            Some(f) => match f(&new.log.level) {
                Ok(true) => tracing::info!(level = %new.log.level, "log level reloaded"),
                Ok(false) => {}
                Err(e) => tracing::warn!(level = %new.log.level, "log level not applied: {e}"),
            },
            None => tracing::warn!("log.level changed, but this process cannot reload it"),
        }
    }
    Ok(new)
}

fn status_line(s: &Shared, sensors: &str) {
    let t = s.twist();
    let mode = match s.mode {
        ControlMode::Policy => String::new(),
        ControlMode::Teleop => format!(
            " mode=teleop sensed={} teleop_engaged_cycles={} teleop_zero_cycles={} {}",
            s.sensed_ticks.load(Ordering::Relaxed),
            s.teleop_engaged_cycles.load(Ordering::Relaxed),
            s.teleop_zero_cycles.load(Ordering::Relaxed),
            s.teleop.stats.status_fields()
        ),
    };
    tracing::info!(
        "status: ticks={} ok={} tick_p50={:.2}ms tick_p99={:.2}ms tick_max={:.2}ms missed={} \
         overruns={} skipped_filling={} skipped_stale={} skipped_stale_arm={} skipped_stale_audio={} \
         skipped_bad_audio={} tick_errors={} commands={} \
         late_cycles={} arm_states={} chunks_rejected={} stalls={} stall_max={:.1}ms \
         stale_chunks={} telemetry={} reloads={} cmd=[{:.4} {:.4} {:.4} | {:.4} {:.4} {:.4}]{}{}",
        s.ticks.load(Ordering::Relaxed),
        s.ok_ticks.load(Ordering::Relaxed),
        s.tick_p50_ns.load(Ordering::Relaxed) as f64 / 1e6,
        s.tick_p99_ns.load(Ordering::Relaxed) as f64 / 1e6,
        s.tick_max_ns.load(Ordering::Relaxed) as f64 / 1e6,
        s.missed.load(Ordering::Relaxed),
        s.overruns.load(Ordering::Relaxed),
        s.skip_filling.load(Ordering::Relaxed),
        s.skip_stale.load(Ordering::Relaxed),
        s.skip_stale_arm.load(Ordering::Relaxed),
        s.skip_stale_audio.load(Ordering::Relaxed),
        s.skip_bad_audio.load(Ordering::Relaxed),
        s.tick_errors.load(Ordering::Relaxed),
        s.commands.load(Ordering::Relaxed),
        s.late_cycles.load(Ordering::Relaxed),
        s.arm_states.load(Ordering::Relaxed),
        s.chunks_rejected.load(Ordering::Relaxed),
        s.stalls.load(Ordering::Relaxed),
        s.stall_max_ns.load(Ordering::Relaxed) as f64 / 1e6,
        s.stale_chunks.load(Ordering::Relaxed),
        s.telemetry.load(Ordering::Relaxed),
        s.reloads.load(Ordering::Relaxed),
        t[0],
        t[1],
        t[2],
        t[3],
        t[4],
        t[5],
        mode,
        sensors,
    );
}

struct Threads {
    shared: Arc<Shared>,
    list: Vec<JoinHandle<()>>,
    audio: Option<SourceHandle>,
    loggers: Vec<Logger>,
}

impl Threads {
    fn shutdown(mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        for t in self.list.drain(..) {
            let name = t.thread().name().unwrap_or("?").to_owned();
            if t.join().is_err() {
                tracing::error!(thread = %name, "thread panicked");
            }
        }
        if let Some(a) = self.audio.take() {
            stop_audio(a);
        }
        for l in self.loggers.drain(..) {
            let st = l.stop();
            if st.dropped > 0 {
                tracing::warn!(dropped = st.dropped, "rtlog records dropped");
            }
        }
    }
}

/// Stops the audio source; a capture thread blocked in opening its device (a FIFO-fed PCM
/// without a writer blocks there) is left behind rather than hang the stop.
fn stop_audio(a: SourceHandle) {
    if !a.stop_within(Duration::from_secs(2)) {
        tracing::warn!(
            "the audio source's thread did not stop within 2 s (blocked opening the device?); \
             leaving it"
        );
    }
}

fn spawn(
    name: &'static str,
    f: impl FnOnce() + Send + 'static,
) -> Result<JoinHandle<()>, RunError> {
    std::thread::Builder::new()
        .name(name.into())
        .spawn(f)
        .map_err(|source| RunError::Spawn { name, source })
}

// ---------------------------------------------------------------------------------------------
// Control loop

/// [`awm_core::c_alloc::watch_this_thread`] slot of the control-loop thread: a test binary with
/// the counting C allocator reads every allocation of the thread there.
pub const WATCH_LOOP: usize = 0;
/// The slot of the streamer thread.
pub const WATCH_STREAMER: usize = 1;
/// The slot of the inference worker.
pub const WATCH_INFERENCE: usize = 2;

/// How often the inference worker looks for a staged tick when none is due (before the first,
/// or after a long gap).
const INFER_POLL_IDLE: Duration = Duration::from_millis(1);

/// How long before a deadline the inference worker wakes to wait for that tick, beyond the loop's
/// own spin margin: its timer fires while the loop still sleeps (a wake-up on the loop's CPU at
/// the deadline made the loop 11–13 µs late at p99, bench/README.md), and from then on it
/// busy-polls the ring, so the staged tick is taken the moment the loop lets go of the CPU.
const INFER_LEAD: Duration = Duration::from_micros(100);

/// How long after a deadline the worker busy-polls for its tick (the loop stages within
/// ~0.1–0.3 ms: bench/README.md, "non-inference"); after that it looks every
/// [`INFER_POLL_IDLE`] until half a period has passed.
const INFER_SPIN_AFTER: Duration = Duration::from_millis(2);
/// With `control.trigger = "audio"`: how often the idle worker looks for a staged tick, and how
/// often the loop looks for a new spectrogram frame (both sleep on the clock in between: a
/// tick may start at any time, so there is no deadline to sleep to).
const EVENT_POLL: Duration = Duration::from_micros(250);
const EVENT_POLL_NS: u64 = EVENT_POLL.as_nanos() as u64;

/// The worker's RT settings: the loop's CPU affinity, and SCHED_FIFO one priority below the
/// loop's when the loop runs under SCHED_FIFO above 1 (else the default policy), so that the
/// loop and the streamer preempt inference. `mlockall` and the DMA-latency request are
/// process-wide and stay with the loop.
fn worker_rt(rt: &awm_rt::sched::RtConfig) -> awm_rt::sched::RtConfig {
    awm_rt::sched::RtConfig {
        sched_fifo_priority: rt.sched_fifo_priority.filter(|p| *p > 1).map(|p| p - 1),
        mlockall: false,
        cpu_affinity: rt.cpu_affinity.clone(),
        cpu_dma_latency_us: None,
        spin_before_deadline_us: 0,
    }
}

/// The inference worker: takes each staged tick from the loop thread, runs the graphs, hands
/// the chunk straight to the streamer ([`ChunkSlot`]) and gives the [`Inference`] back. The
/// only thread of `awmd` whose work allocates after warm-up (the engines' runs). It is not woken
/// (that would cost the loop a system call): it sleeps until `lead_ns` before the next deadline
/// of the loop's grid, then polls the ring until the tick arrives or half a period has passed
/// (busy for [`INFER_SPIN_AFTER`], then every [`INFER_POLL_IDLE`]; a skipped tick costs
/// at most that much spinning).
/// With `control.trigger = "audio"` (`on_event`) a tick can arrive at any time: the idle worker
/// looks every [`EVENT_POLL`] instead.
fn inference_worker(
    sh: &Shared,
    period_ns: u64,
    lead_ns: u64,
    on_event: bool,
    mut staged: rtrb::Consumer<Box<Inference>>,
    mut done: rtrb::Producer<Box<Inference>>,
) {
    awm_core::c_alloc::watch_this_thread(WATCH_INFERENCE);
    let clock = MonotonicClock;
    // A deadline of the loop's grid (the last tick run), once known.
    let mut grid: Option<Timestamp> = None;
    while !sh.stop.load(Ordering::Relaxed) {
        match staged.pop() {
            Ok(mut inf) => {
                inf.run(&clock, &clock, |chunk, obs, deadline| {
                    sh.chunk.write(chunk, obs, deadline)
                });
                grid = Some(inf.deadline());
                let mut back = inf;
                // The loop stages only while it holds the inference, so `done` is empty.
                while let Err(rtrb::PushError::Full(x)) = done.push(back) {
                    back = x;
                    std::thread::sleep(INFER_POLL_IDLE);
                }
            }
            Err(_) if on_event => {
                WaitClock::wait_until(&clock, MonotonicClock::now().add_nanos(EVENT_POLL_NS));
            }
            Err(_) => {
                let now = MonotonicClock::now();
                let Some(g) = grid else {
                    std::thread::sleep(INFER_POLL_IDLE);
                    continue;
                };
                // The latest deadline of the grid at or before now, and the next one.
                let k = now.since(g) / period_ns.max(1);
                let last = g.add_nanos(k * period_ns);
                let next = last.add_nanos(period_ns);
                let since = now.since(last);
                if last > g && since < INFER_SPIN_AFTER.as_nanos() as u64 {
                    // Just after a deadline whose tick has not come yet: keep looking.
                    std::hint::spin_loop();
                } else if last > g && since < period_ns / 2 {
                    // The loop is late staging it (or skips this tick): look now and then.
                    std::thread::sleep(INFER_POLL_IDLE);
                } else {
                    let wake = Timestamp(next.nanos().saturating_sub(lead_ns));
                    if wake > now {
                        std::thread::sleep(Duration::from_nanos(wake.since(now)));
                    }
                    // Then spin until the tick of `next` arrives (the branch above).
                    while MonotonicClock::now() < next && staged.is_empty() {
                        std::hint::spin_loop();
                    }
                }
            }
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn control_loop(
    sh: &Shared,
    cfg: &DaemonConfig,
    window: WindowReader,
    mut camera: FrameReader,
    image_len: usize,
    mut log: rtlog::Producer<Record>,
    mut reports: rtlog::Producer<TickReport>,
    started: mpsc::SyncSender<Result<(usize, usize), String>>,
) {
    // RT settings apply to this thread (policy, affinity), before the pipeline's allocations.
    let report = apply_rt(&cfg.rt);
    let rt_text = report.to_string();
    let mut core = match TickCore::load(cfg, window.frames(), window.bins(), image_len) {
        Ok(c) => c,
        Err(e) => {
            let _ = started.send(Err(e.to_string()));
            return;
        }
    };
    let d = core.pipeline().dims();
    // The only `tracing` of this thread: before the loop starts.
    tracing::info!(rt = %rt_text.replace('\n', "; "), "RT settings of the control loop");
    tracing::info!(
        world_steps = core.pipeline().world_steps(),
        policy_steps = core.pipeline().policy_steps(),
        model_dir = %cfg.pipeline.model_dir.display(),
        "pipeline loaded"
    );
    let mut hist = LatencyHistogram::new();
    let spin = Duration::from_micros(u64::from(cfg.rt.spin_before_deadline_us));
    let period_ns = cfg.control.period_ms * 1_000_000;
    let mut periodic = match Periodic::new(
        MonotonicClock,
        Duration::from_millis(cfg.control.period_ms),
        spin,
    ) {
        Ok(p) => p,
        Err(e) => {
            let _ = started.send(Err(e.to_string()));
            return;
        }
    };
    // The staged tick goes to the worker and comes back through two one-slot rings.
    let (mut to_worker, staged) = rtrb::RingBuffer::<Box<Inference>>::new(1);
    let (done, mut from_worker) = rtrb::RingBuffer::<Box<Inference>>::new(1);
    let wrt = worker_rt(&cfg.rt);
    let lead_ns = (u64::from(cfg.rt.spin_before_deadline_us) * 1000)
        .saturating_add(INFER_LEAD.as_nanos() as u64);
    let on_event = cfg.control.trigger == Trigger::Audio;
    // Teleop mode: no inference worker; a staged tick is taken straight back (sensing only).
    let teleop = cfg.control.mode == ControlMode::Teleop;
    std::thread::scope(|scope| {
        if !teleop {
            let worker = std::thread::Builder::new()
                .name("awm-infer".into())
                .spawn_scoped(scope, move || {
                    let rep = apply_rt(&wrt);
                    tracing::info!(rt = %rep.to_string().replace('\n', "; "), "RT settings of the inference worker");
                    inference_worker(sh, period_ns, lead_ns, on_event, staged, done);
                });
            if let Err(e) = worker {
                let _ = started.send(Err(format!("spawning thread awm-infer: {e}")));
                return;
            }
        } else {
            drop((staged, done));
            tracing::info!(
                "teleop mode: the loop senses, no inference runs, no chunk is handed over"
            );
        }
        sh.warmed.store(true, Ordering::Release);
        let _ = started.send(Ok((d.h, d.a)));
        let clock = MonotonicClock;
        awm_core::c_alloc::watch_this_thread(WATCH_LOOP);
        let mut account = |r: &TickReport, log: &mut rtlog::Producer<Record>| {
            match r.outcome {
                TickOutcome::Filling => {
                    sh.skip_filling.fetch_add(1, Ordering::Relaxed);
                }
                TickOutcome::StaleCamera => {
                    sh.window_full.store(true, Ordering::Release);
                    sh.skip_stale.fetch_add(1, Ordering::Relaxed);
                }
                TickOutcome::StaleAudio => {
                    sh.window_full.store(true, Ordering::Release);
                    sh.skip_stale_audio.fetch_add(1, Ordering::Relaxed);
                }
                TickOutcome::BadAudio => {
                    sh.window_full.store(true, Ordering::Release);
                    sh.skip_bad_audio.fetch_add(1, Ordering::Relaxed);
                }
                TickOutcome::StaleArm => {
                    sh.window_full.store(true, Ordering::Release);
                    sh.skip_stale_arm.fetch_add(1, Ordering::Relaxed);
                }
                TickOutcome::Chunk => {
                    sh.window_full.store(true, Ordering::Release);
                    sh.ok_ticks.fetch_add(1, Ordering::Relaxed);
                    hist.record(r.end.since(r.woke));
                    let n = hist.count();
                    if n <= 20 || n.is_multiple_of(20) {
                        sh.tick_p50_ns
                            .store(hist.quantile(0.5).unwrap_or(0), Ordering::Relaxed);
                        sh.tick_p99_ns
                            .store(hist.quantile(0.99).unwrap_or(0), Ordering::Relaxed);
                        sh.tick_max_ns.store(hist.max(), Ordering::Relaxed);
                    }
                }
                TickOutcome::Failed(e) => {
                    sh.window_full.store(true, Ordering::Release);
                    sh.tick_errors.fetch_add(1, Ordering::Relaxed);
                    let (b, c) = encode_tick_error(&e);
                    log.push(Record::new(r.end, RecordKind::Error, EV_TICK_ERROR, b, c));
                }
            }
            if r.overran(period_ns) {
                sh.overruns.fetch_add(1, Ordering::Relaxed);
                let work = r.end.since(r.deadline);
                log.push(Record::new(
                    r.end,
                    RecordKind::Overrun,
                    r.index,
                    work,
                    work as f64 / period_ns as f64,
                ));
            }
        };

        // Frames written when the last tick woke (`trigger = "audio"` waits for more).
        let mut heard = 0u64;
        while !sh.stop.load(Ordering::Relaxed) {
            let wake = if on_event {
                // Until the next deadline, or a new frame with the worker done (its tick is
                // taken back below), whichever comes first; only clock reads and clock sleeps,
                // no wake-up from the front end.
                loop {
                    let now = MonotonicClock::now();
                    let deadline = periodic.next_deadline();
                    if now >= deadline || sh.stop.load(Ordering::Relaxed) {
                        break periodic.wait();
                    }
                    let worker_done = core.is_idle() || !from_worker.is_empty();
                    if worker_done && window.frames_written() > heard {
                        break periodic.tick_now();
                    }
                    WaitClock::wait_until(&clock, deadline.min(now.add_nanos(EVENT_POLL_NS)));
                }
            } else {
                periodic.wait()
            };
            heard = window.frames_written();
            sh.ticks.fetch_add(1, Ordering::Relaxed);
            if wake.missed > 0 {
                sh.missed.fetch_add(wake.missed, Ordering::Relaxed);
                log.push(Record::new(
                    wake.woke,
                    RecordKind::MissedPeriods,
                    EV_MISSED,
                    wake.missed,
                    0.0,
                ));
            }
            // The tick the worker finished since: its report (the streamer thread publishes it
            // as awm/telemetry; a full ring drops it).
            if let Ok(inf) = from_worker.pop() {
                let r = core.complete(inf);
                account(&r, &mut log);
                reports.push(r);
            }
            if let Some((t, p)) = sh.arm_position.read() {
                core.observe_arm(t, p);
            }
            if !core.is_idle() {
                // The worker still runs an earlier tick: this deadline is missed, as it was
                // when inference ran on this thread and overran.
                sh.missed.fetch_add(1, Ordering::Relaxed);
                log.push(Record::new(
                    wake.woke,
                    RecordKind::MissedPeriods,
                    EV_MISSED,
                    1,
                    0.0,
                ));
                continue;
            }
            match core.begin(&wake, &window, &mut camera, &clock, &clock) {
                Begun::Skipped(r) => {
                    account(&r, &mut log);
                    reports.push(r);
                }
                Begun::Staged(inf) if teleop => {
                    // The sensors delivered; nothing runs on them in teleop mode.
                    sh.window_full.store(true, Ordering::Release);
                    sh.sensed_ticks.fetch_add(1, Ordering::Relaxed);
                    core.restore(inf);
                }
                Begun::Staged(inf) => {
                    if let Err(rtrb::PushError::Full(inf)) = to_worker.push(inf) {
                        // Unreachable: the ring is empty whenever the core holds the
                        // inference. Keep it rather than lose it.
                        core.restore(inf);
                    }
                }
            }
        }
    });
}

type Pub<T> = iceoryx2::port::publisher::Publisher<Svc, T, ()>;
type Sub<T> = iceoryx2::port::subscriber::Subscriber<Svc, T, ()>;

struct Ports {
    _node: AwmNode,
    dead: usize,
    twist: Pub<TwistCommand>,
    heartbeat: Pub<Heartbeat>,
    telemetry: Pub<Telemetry>,
    arm: Sub<ArmState>,
    settings: IpcSettings,
}

fn open_ipc(cfg: &DaemonConfig) -> Result<Ports, String> {
    let settings = IpcSettings::from_env();
    let node = AwmNode::open(&settings, &cfg.ipc.node_name)
        .map_err(|e| format!("iceoryx2 node {}: {e}", cfg.ipc.node_name))?;
    let dead = node.cleanup_report().dead.len();
    let twist = services::twist_cmd(&node)
        .and_then(|s| services::publisher(&s))
        .map_err(|e| e.to_string())?;
    let heartbeat = services::heartbeat(&node)
        .and_then(|s| services::publisher(&s))
        .map_err(|e| e.to_string())?;
    let telemetry = services::telemetry(&node)
        .and_then(|s| services::publisher(&s))
        .map_err(|e| e.to_string())?;
    let arm = services::arm_state(&node)
        .and_then(|s| services::subscriber(&s))
        .map_err(|e| e.to_string())?;
    Ok(Ports {
        _node: node,
        dead,
        twist,
        heartbeat,
        telemetry,
        arm,
        settings,
    })
}

/// The streamer thread's outputs: the iceoryx2 publishers.
struct IpcOut<'a> {
    sh: &'a Shared,
    ports: &'a Ports,
    log: &'a mut rtlog::Producer<Record>,
}

impl Outputs for IpcOut<'_> {
    fn twist(&mut self, cmd: &TwistCommand) {
        if services::send(&self.ports.twist, *cmd).is_err() {
            self.log.push(Record::new(
                cmd.header.timestamp(),
                RecordKind::Warning,
                EV_IPC_SEND,
                cmd.header.sequence,
                0.0,
            ));
        }
        self.sh.commands.fetch_add(1, Ordering::Relaxed);
    }

    fn telemetry(&mut self, t: &Telemetry) {
        if services::send(&self.ports.telemetry, *t).is_err() {
            self.log.push(Record::new(
                t.header.timestamp(),
                RecordKind::Warning,
                EV_IPC_SEND,
                t.header.sequence,
                2.0,
            ));
        }
        self.sh.telemetry.fetch_add(1, Ordering::Relaxed);
    }
}

// ---------------------------------------------------------------------------------------------
// Streamer thread: owns the StreamSide and every iceoryx2 port

fn streamer_loop(
    sh: &Shared,
    cfg: &DaemonConfig,
    mut log: rtlog::Producer<Record>,
    mut reports: rtlog::Consumer<TickReport>,
    started: mpsc::SyncSender<Result<(), String>>,
) {
    let mut side = match StreamSide::new(cfg) {
        Ok(s) => s,
        Err(e) => {
            let _ = started.send(Err(format!("streamer: {e}")));
            return;
        }
    };
    let ports = match open_ipc(cfg) {
        Ok(x) => x,
        Err(e) => {
            let _ = started.send(Err(e));
            return;
        }
    };
    let rate_hz = cfg.command.rate_hz;
    tracing::info!(
        root = %ports.settings.root_path.display(),
        node = %cfg.ipc.node_name,
        frame = ?side.core.frame(),
        rate_hz,
        dead_nodes_removed = ports.dead,
        "streamer and IPC ready"
    );
    let period = Duration::from_secs_f64(1.0 / rate_hz);
    let mut periodic = match Periodic::new(MonotonicClock, period, Duration::ZERO) {
        Ok(p) => p,
        Err(e) => {
            let _ = started.send(Err(e.to_string()));
            return;
        }
    };
    let _ = started.send(Ok(()));
    let mut hb_seq = 0u64;
    // Read once: getpid(2) is a system call.
    let pid = std::process::id();
    let send_hb = |hb_seq: &mut u64, log: &mut rtlog::Producer<Record>, state: DaemonState| {
        let now = MonotonicClock::now();
        let tick = sh.ticks.load(Ordering::Relaxed);
        let hb = Heartbeat::of_pid(pid, now, *hb_seq, state, tick);
        if services::send(&ports.heartbeat, hb).is_err() {
            log.push(Record::new(
                now,
                RecordKind::Warning,
                EV_IPC_SEND,
                *hb_seq,
                1.0,
            ));
        }
        *hb_seq += 1;
    };
    let stopwatch = MonotonicClock;
    let teleop = cfg.control.mode == ControlMode::Teleop;
    let teleop_max_age_ns = cfg.teleop.as_ref().map_or(0, |t| t.max_age_ms * 1_000_000);
    // The newest teleop state read (kept when a read meets a write on every retry).
    let mut teleop_state: Option<TeleopSample> = None;
    awm_core::c_alloc::watch_this_thread(WATCH_STREAMER);
    while !sh.stop.load(Ordering::Relaxed) {
        let wake = periodic.wait();
        // A reload: swap the new settings in (no allocation here), return the old ones.
        if !sh.retired.is_occupied()
            && let Some(mut new) = sh.incoming.take()
        {
            side.core.swap_settings(&mut new);
            if let Err(old) = sh.retired.put(new) {
                // Unreachable (checked empty above, the supervisor only takes); keep the
                // box alive rather than freeing on this thread.
                std::mem::forget(old);
            }
            sh.reloads.fetch_add(1, Ordering::Relaxed);
            log.push(Record::new(
                wake.woke,
                RecordKind::Event,
                EV_RELOADED,
                0,
                0.0,
            ));
        }
        // Newest ArmState.
        loop {
            match services::receive(&ports.arm) {
                Ok(Some(s)) => {
                    sh.arm_states.fetch_add(1, Ordering::Relaxed);
                    side.core.on_arm_state(&s);
                    sh.arm_position.write(s.header.timestamp(), s.position);
                }
                Ok(None) => break,
                Err(_) => {
                    log.push(Record::new(
                        wake.woke,
                        RecordKind::Warning,
                        EV_IPC_RECEIVE,
                        0,
                        0.0,
                    ));
                    break;
                }
            }
        }
        let now = MonotonicClock::now();
        let mut ipc_out = IpcOut {
            sh,
            ports: &ports,
            log: &mut log,
        };
        let out = if teleop {
            // The device's twist when the dead-man is held and the state is fresh; else zero
            // (ruckig brings the arm to rest). The chunk slot is never read.
            if let Some(s) = sh.teleop.cell.read() {
                teleop_state = Some(s);
            }
            let target = teleop_state.and_then(|s| s.target(now, teleop_max_age_ns));
            let counter = if target.is_some() {
                &sh.teleop_engaged_cycles
            } else {
                &sh.teleop_zero_cycles
            };
            counter.fetch_add(1, Ordering::Relaxed);
            side.cycle_target(
                now,
                target.unwrap_or([0.0; 6]),
                &mut reports,
                &stopwatch,
                &mut ipc_out,
            )
        } else {
            side.cycle(now, &sh.chunk, &mut reports, &stopwatch, &mut ipc_out)
        };
        if let ChunkEvent::Rejected(m, _) = out.chunk {
            sh.chunks_rejected.fetch_add(1, Ordering::Relaxed);
            log.push(Record::new(
                now,
                RecordKind::Warning,
                EV_CHUNK_REJECTED,
                m.seq,
                0.0,
            ));
        }
        if let ChunkEvent::Stale(m) = out.chunk {
            sh.stale_chunks.fetch_add(1, Ordering::Relaxed);
            log.push(Record::new(
                now,
                RecordKind::Warning,
                EV_STALE_CHUNK,
                m.seq,
                0.0,
            ));
        }
        if let Some(st) = out.stall {
            sh.stalls.fetch_add(1, Ordering::Relaxed);
            sh.stall_max_ns.fetch_max(st.gap_ns(), Ordering::Relaxed);
            log.push(Record::new(
                now,
                RecordKind::Warning,
                EV_STALL,
                0,
                st.gap_ns() as f64 / 1e6,
            ));
        }
        if out.late {
            sh.late_cycles.fetch_add(1, Ordering::Relaxed);
        }
        for (i, v) in out
            .twist
            .linear
            .iter()
            .chain(&out.twist.angular)
            .enumerate()
        {
            sh.twist[i].store(v.to_bits(), Ordering::Relaxed);
        }
        let state = if out.recovering {
            // After a stall, until a chunk from a tick after it is accepted.
            DaemonState::Degraded
        } else if sh.running.load(Ordering::Acquire) {
            DaemonState::Running
        } else {
            DaemonState::Starting
        };
        send_hb(&mut hb_seq, &mut log, state);
    }
    // Stop: zero twists a few times, heartbeat Stopping.
    for _ in 0..cfg.command.stop_repeats.max(1) {
        let cmd = side.core.zero_command(MonotonicClock::now());
        IpcOut {
            sh,
            ports: &ports,
            log: &mut log,
        }
        .twist(&cmd);
        send_hb(&mut hb_seq, &mut log, DaemonState::Stopping);
        for a in &sh.twist {
            a.store(0, Ordering::Relaxed);
        }
        std::thread::sleep(period);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use awm_core::Timestamp;

    #[test]
    fn chunk_slot_hands_over_new_chunks_once() {
        let slot = ChunkSlot::new(12);
        let mut out = [0.0f32; 12];
        assert!(slot.read_new(0, &mut out).is_none());
        let c: Vec<f32> = (0..12).map(|i| i as f32).collect();
        slot.write(&c, Timestamp(7), Timestamp(9));
        let m = slot.read_new(0, &mut out).unwrap();
        assert_eq!((m.len, m.obs, m.deadline), (12, Timestamp(7), Timestamp(9)));
        assert_eq!(&out[..], &c[..]);
        assert!(slot.read_new(m.seq, &mut out).is_none());
    }
}
