//! `awmd`'s threads: audio (the WAV source's own thread + a front-end worker), camera, the 50 ms
//! control loop, the 40 Hz command streamer and the supervisor (the caller of [`run`]).
//!
//! The loop hands action chunks to the streamer thread through [`ChunkSlot`], a seqlock of
//! atomics (no lock, no allocation); the streamer thread owns the `Streamer` and every iceoryx2
//! port. The loop and the streamer never call `tracing`: they write [`rtlog`] records.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use awm_audio::frontend::{Frontend, FrontendWorker};
use awm_audio::ring::sample_ring;
use awm_audio::source::{AudioSource, EventSink, SourceHandle, WavSource};
use awm_audio::window::{WindowError, WindowReader, spectrogram_window};
use awm_audio::{FbankConfig, Normaliser};
use awm_camera::{
    CameraSource, FrameReader, FrameWriter, Norm, PreprocessConfig, Preprocessor, SyntheticConfig,
    SyntheticSource, frame_handoff,
};
use awm_core::{MonotonicClock, Timestamp};
use awm_ipc::{
    ArmState, AwmNode, DaemonState, Frame, Heartbeat, IpcSettings, Svc, TwistCommand, services,
};
use awm_onnx::{GraphId, Pipeline, TickError, TickInput};
use awm_streamer::{ArmFeedback, Streamer, StreamerConfig};

use crate::config::{DaemonConfig, TwistFrame};
use crate::notify::{Notifier, WatchdogGate, watchdog_interval};
use crate::period::{LatencyHistogram, Periodic};
use crate::rt::apply_rt;
use crate::rtlog::{self, Logger, Record, RecordKind};

/// Action chunk capacity of the handoff (H × A values).
pub const MAX_CHUNK: usize = 64 * 6;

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

/// The latest action chunk and its observation time: one writer (the loop), one reader (the
/// streamer thread). Seqlock over atomics: odd `seq` = write in progress.
#[derive(Debug)]
pub struct ChunkSlot {
    seq: AtomicU64,
    obs_ns: AtomicU64,
    len: AtomicU64,
    data: Box<[AtomicU32]>,
}

impl ChunkSlot {
    /// An empty slot for chunks of up to `cap` values.
    pub fn new(cap: usize) -> Self {
        Self {
            seq: AtomicU64::new(0),
            obs_ns: AtomicU64::new(0),
            len: AtomicU64::new(0),
            data: (0..cap).map(|_| AtomicU32::new(0)).collect(),
        }
    }

    /// Publishes `chunk` (single writer only). Wait-free, no allocation.
    pub fn write(&self, chunk: &[f32], obs: Timestamp) {
        let s = self.seq.load(Ordering::Relaxed);
        self.seq.store(s + 1, Ordering::Relaxed);
        std::sync::atomic::fence(Ordering::Release);
        let n = chunk.len().min(self.data.len());
        for (cell, v) in self.data.iter().zip(&chunk[..n]) {
            cell.store(v.to_bits(), Ordering::Relaxed);
        }
        self.len.store(n as u64, Ordering::Relaxed);
        self.obs_ns.store(obs.nanos(), Ordering::Relaxed);
        self.seq.store(s + 2, Ordering::Release);
    }

    /// Copies the chunk into `out` if one newer than `last_seq` is there; returns
    /// `(seq, len, obs)`. `None`: nothing new, or the writer was mid-write on every retry.
    pub fn read_new(&self, last_seq: u64, out: &mut [f32]) -> Option<(u64, usize, Timestamp)> {
        for _ in 0..4 {
            let s1 = self.seq.load(Ordering::Acquire);
            if s1 == last_seq || s1 == 0 {
                return None;
            }
            if s1 & 1 == 1 {
                std::hint::spin_loop();
                continue;
            }
            let n = (self.len.load(Ordering::Relaxed) as usize).min(out.len());
            for (o, cell) in out[..n].iter_mut().zip(self.data.iter()) {
                *o = f32::from_bits(cell.load(Ordering::Relaxed));
            }
            let obs = Timestamp(self.obs_ns.load(Ordering::Relaxed));
            std::sync::atomic::fence(Ordering::Acquire);
            if self.seq.load(Ordering::Relaxed) == s1 {
                return Some((s1, n, obs));
            }
        }
        None
    }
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
    /// Ticks whose `Pipeline::tick` failed (nothing submitted).
    pub tick_errors: AtomicU64,
    /// Missed periods of the loop.
    pub missed: AtomicU64,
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
    /// ArmState messages received.
    pub arm_states: AtomicU64,
    /// The last published twist (f32 bits).
    pub twist: [AtomicU32; 6],
    /// The chunk handoff.
    pub chunk: ChunkSlot,
}

impl Shared {
    fn new() -> Self {
        Self {
            stop: AtomicBool::new(false),
            ticks: AtomicU64::new(0),
            ok_ticks: AtomicU64::new(0),
            skip_filling: AtomicU64::new(0),
            skip_stale: AtomicU64::new(0),
            tick_errors: AtomicU64::new(0),
            missed: AtomicU64::new(0),
            tick_p50_ns: AtomicU64::new(0),
            tick_p99_ns: AtomicU64::new(0),
            tick_max_ns: AtomicU64::new(0),
            warmed: AtomicBool::new(false),
            window_full: AtomicBool::new(false),
            running: AtomicBool::new(false),
            commands: AtomicU64::new(0),
            chunks_rejected: AtomicU64::new(0),
            arm_states: AtomicU64::new(0),
            twist: std::array::from_fn(|_| AtomicU32::new(0)),
            chunk: ChunkSlot::new(MAX_CHUNK),
        }
    }

    fn twist(&self) -> [f32; 6] {
        std::array::from_fn(|i| f32::from_bits(self.twist[i].load(Ordering::Relaxed)))
    }
}

// ---------------------------------------------------------------------------------------------
// Signals

static TERMINATE: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_signal: libc::c_int) {
    // Only an atomic store: async-signal-safe.
    TERMINATE.store(true, Ordering::SeqCst);
}

fn install_signal_handlers() -> Result<&'static AtomicBool, RunError> {
    for signal in [libc::SIGTERM, libc::SIGINT] {
        let handler = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
        // SAFETY: `on_signal` only performs an atomic store (async-signal-safe); SIGTERM and
        // SIGINT are valid, catchable signals.
        let previous = unsafe { libc::signal(signal, handler) };
        if previous == libc::SIG_ERR {
            return Err(RunError::Startup {
                what: "signal handler",
                why: std::io::Error::last_os_error().to_string(),
            });
        }
    }
    Ok(&TERMINATE)
}

// rtlog record codes (field `a` of `RecordKind::Event/Error/Warning`).
const EV_TICK_ERROR: u64 = 1;
const EV_CHUNK_REJECTED: u64 = 2;
const EV_IPC_SEND: u64 = 3;
const EV_IPC_RECEIVE: u64 = 4;
const EV_MISSED: u64 = 5;

fn graph_code(g: GraphId) -> u64 {
    g as u64
}

// ---------------------------------------------------------------------------------------------
// The daemon

/// Runs the daemon until SIGTERM/SIGINT; `Ok(())` is a clean stop.
pub fn run(cfg: DaemonConfig) -> Result<(), RunError> {
    let term = install_signal_handlers()?;
    let shared = Arc::new(Shared::new());
    let notifier = Notifier::from_env().map_err(|e| startup("NOTIFY_SOCKET")(e.to_string()))?;
    if !notifier.is_enabled() {
        tracing::info!("NOTIFY_SOCKET not set: systemd notifications off");
    }
    tracing::info!(config = %cfg.source.display(), "awmd starting");

    // --- audio
    let fbank = FbankConfig::default();
    let norm = match &cfg.audio.calib {
        Some(p) => awm_calib::load_normaliser(p, &fbank)
            .map_err(|e| startup("audio.calib")(e.to_string()))?,
        None => {
            tracing::info!(
                "no calibration file configured: normalising with the built-in \
                 Normaliser::min_max(-15.942385, 10.0, clip = true)"
            );
            Normaliser::min_max(-15.942385, 10.0, true)
                .map_err(|e| startup("normaliser")(e.to_string()))?
        }
    };
    let wav = WavSource::open(
        cfg.audio.wav.clone(),
        cfg.audio.channel,
        cfg.audio.pacing,
        cfg.audio.looped,
    )
    .map_err(|e| startup("audio.wav")(e.to_string()))?;
    let rate = wav.info().sample_rate;
    let name = wav.info().name.clone();
    let (ring_tx, ring_rx) = sample_ring(rate as usize, rate);
    let (win_tx, win_rx) = spectrogram_window(cfg.audio.window_frames, fbank.n_mels, 64);
    let frontend = Frontend::new(rate, fbank, Some(norm), &name)
        .map_err(|e| startup("audio")(e.to_string()))?;
    let mut worker = FrontendWorker::new(ring_rx, frontend, win_tx, (rate / 100) as usize);
    let (etx, erx) = mpsc::sync_channel(64);
    let audio_handle: SourceHandle = Box::new(wav)
        .start(ring_tx, EventSink::new(etx))
        .map_err(|e| startup("audio source")(e.to_string()))?;
    tracing::info!(source = %name, rate, "audio source started");
    let poll = Duration::from_millis(cfg.audio.poll_ms);
    let sh = shared.clone();
    let frontend_thread = spawn("awm-frontend", move || {
        while !sh.stop.load(Ordering::Relaxed) {
            worker.poll();
            for ev in erx.try_iter() {
                tracing::info!(?ev, "audio source event");
            }
            std::thread::sleep(poll);
        }
        let s = worker.stats();
        tracing::info!(
            frames = s.frames,
            gaps = s.gaps,
            dropped = s.dropped_samples,
            "front end stopped"
        );
    })?;

    // --- camera
    let cam_cfg = SyntheticConfig {
        width: cfg.camera.width,
        height: cfg.camera.height,
        fps: cfg.camera.fps,
    };
    let mut camera = SyntheticSource::new(cam_cfg).map_err(|e| startup("camera")(e.to_string()))?;
    let pre_cfg = PreprocessConfig {
        norm: Norm::ImageNet,
        ..PreprocessConfig::default()
    };
    let mut pre =
        Preprocessor::new(pre_cfg).map_err(|e| startup("camera preprocess")(e.to_string()))?;
    let image_len = pre.output_len();
    let (cam_tx, cam_rx) = frame_handoff(image_len * 4);
    let sh = shared.clone();
    let camera_thread = spawn("awm-camera", move || {
        camera_loop(&sh, &mut camera, &mut pre, cam_tx, image_len);
    })?;

    // --- control loop (loads the pipeline on its own thread, then runs)
    let (ltx, lrx) = mpsc::sync_channel::<Result<(usize, usize), String>>(1);
    let (loop_log_tx, loop_log_rx) = rtlog::channel::<Record>(1024);
    let loop_logger = Logger::spawn(loop_log_rx, Duration::from_millis(100)).map_err(|source| {
        RunError::Spawn {
            name: "awm-rtlog",
            source,
        }
    })?;
    let sh = shared.clone();
    let lcfg = cfg.clone();
    let loop_thread = spawn("awm-loop", move || {
        control_loop(&sh, &lcfg, win_rx, cam_rx, image_len, loop_log_tx, ltx);
    })?;

    // --- streamer + IPC
    let (stx, srx) = mpsc::sync_channel::<Result<(), String>>(1);
    let (str_log_tx, str_log_rx) = rtlog::channel::<Record>(1024);
    let str_logger = Logger::spawn(str_log_rx, Duration::from_millis(100)).map_err(|source| {
        RunError::Spawn {
            name: "awm-rtlog",
            source,
        }
    })?;
    let sh = shared.clone();
    let scfg = cfg.clone();
    let streamer_thread = spawn("awm-streamer", move || {
        streamer_loop(&sh, &scfg, str_log_tx, stx);
    })?;

    let threads = Threads {
        shared: shared.clone(),
        list: vec![loop_thread, streamer_thread, camera_thread, frontend_thread],
        audio: Some(audio_handle),
        loggers: vec![loop_logger, str_logger],
    };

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
        if let Some(iv) = wd
            && Instant::now() >= next_ping
        {
            next_ping = Instant::now() + iv / 2;
            let _ = gate.ping_if_advanced(shared.ticks.load(Ordering::Relaxed), &notifier);
        }
        if Instant::now() >= next_status {
            next_status += Duration::from_secs(1);
            status_line(&shared);
        }
    }
    tracing::info!("stopping");
    let _ = notifier.stopping();
    status_line(&shared);
    threads.shutdown();
    tracing::info!("stopped");
    Ok(())
}

fn status_line(s: &Shared) {
    let t = s.twist();
    tracing::info!(
        "status: ticks={} ok={} tick_p50={:.2}ms tick_p99={:.2}ms tick_max={:.2}ms missed={} \
         skipped_filling={} skipped_stale={} tick_errors={} commands={} arm_states={} \
         chunks_rejected={} cmd=[{:.4} {:.4} {:.4} | {:.4} {:.4} {:.4}]",
        s.ticks.load(Ordering::Relaxed),
        s.ok_ticks.load(Ordering::Relaxed),
        s.tick_p50_ns.load(Ordering::Relaxed) as f64 / 1e6,
        s.tick_p99_ns.load(Ordering::Relaxed) as f64 / 1e6,
        s.tick_max_ns.load(Ordering::Relaxed) as f64 / 1e6,
        s.missed.load(Ordering::Relaxed),
        s.skip_filling.load(Ordering::Relaxed),
        s.skip_stale.load(Ordering::Relaxed),
        s.tick_errors.load(Ordering::Relaxed),
        s.commands.load(Ordering::Relaxed),
        s.arm_states.load(Ordering::Relaxed),
        s.chunks_rejected.load(Ordering::Relaxed),
        t[0],
        t[1],
        t[2],
        t[3],
        t[4],
        t[5],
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
            a.stop();
        }
        for l in self.loggers.drain(..) {
            let st = l.stop();
            if st.dropped > 0 {
                tracing::warn!(dropped = st.dropped, "rtlog records dropped");
            }
        }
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
// Camera thread: synthetic source → preprocess → handoff (f32 tensor as native-endian bytes)

fn camera_loop(
    sh: &Shared,
    camera: &mut SyntheticSource,
    pre: &mut Preprocessor,
    mut tx: FrameWriter,
    image_len: usize,
) {
    let mut rgb = Vec::new();
    let mut tensor = vec![0.0f32; image_len];
    let clock = MonotonicClock;
    while !sh.stop.load(Ordering::Relaxed) {
        match camera.next_frame(&clock, Duration::from_millis(100), &mut rgb) {
            Ok(Some(meta)) => {
                if let Err(e) = pre.process(&rgb, meta.width, meta.height, &mut tensor) {
                    tracing::error!(error = %e, "camera preprocess failed");
                    continue;
                }
                let slot = tx.slot_mut();
                for (dst, v) in slot.chunks_exact_mut(4).zip(&tensor) {
                    dst.copy_from_slice(&v.to_ne_bytes());
                }
                if let Err(e) = tx.commit(meta, image_len * 4) {
                    tracing::error!(error = %e, "camera handoff failed");
                }
            }
            Ok(None) => {}
            Err(e) => {
                tracing::error!(error = %e, "camera source failed");
                std::thread::sleep(Duration::from_millis(100));
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Control loop

fn control_loop(
    sh: &Shared,
    cfg: &DaemonConfig,
    window: WindowReader,
    mut camera: FrameReader,
    image_len: usize,
    mut log: rtlog::Producer<Record>,
    started: mpsc::SyncSender<Result<(usize, usize), String>>,
) {
    // RT settings apply to this thread (policy, affinity), before the pipeline's allocations.
    let report = apply_rt(&cfg.rt);
    let rt_text = report.to_string();
    let mut pipeline = match load_pipeline(cfg, &window) {
        Ok(p) => p,
        Err(e) => {
            let _ = started.send(Err(e));
            return;
        }
    };
    let d = pipeline.dims();
    // The only `tracing` of this thread: before the loop starts.
    tracing::info!(rt = %rt_text.replace('\n', "; "), "RT settings of the control loop");
    tracing::info!(
        world_steps = pipeline.world_steps(),
        policy_steps = pipeline.policy_steps(),
        model_dir = %cfg.pipeline.model_dir.display(),
        "pipeline loaded"
    );
    let mut out = pipeline.new_output();
    let mut spec = vec![0.0f32; window.frames() * window.bins()];
    let mut image = vec![0.0f32; image_len];
    let mut frame_cond = vec![0.0f32; d.l_out * 6];
    let mut prev_chunk = vec![0.0f32; d.h * d.a];
    let mut prev_obs: Option<Timestamp> = None;
    let step_ns = (StreamerConfig::kinova_default().chunk.step_ms * 1e6) as u64;
    // A future token covers T_out frames of 10 ms / L_out tokens.
    let token_ns = (d.t_out as u64 * 10_000_000) / d.l_out.max(1) as u64;
    let max_age = Duration::from_millis(cfg.control.camera_max_age_ms);
    let mut hist = LatencyHistogram::new();
    let spin = Duration::from_micros(u64::from(cfg.rt.spin_before_deadline_us));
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
    sh.warmed.store(true, Ordering::Release);
    let _ = started.send(Ok((d.h, d.a)));

    while !sh.stop.load(Ordering::Relaxed) {
        let wake = periodic.wait();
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
        let meta = match window.snapshot(&mut spec) {
            Ok(m) => m,
            Err(
                WindowError::Filling { .. }
                | WindowError::Contended(_)
                | WindowError::BufferSize { .. },
            ) => {
                sh.skip_filling.fetch_add(1, Ordering::Relaxed);
                continue;
            }
        };
        sh.window_full.store(true, Ordering::Release);
        let now = MonotonicClock::now();
        match camera.latest_fresh(now, max_age) {
            Ok(f) => {
                for (v, b) in image.iter_mut().zip(f.data.chunks_exact(4)) {
                    *v = f32::from_ne_bytes([b[0], b[1], b[2], b[3]]);
                }
            }
            Err(_) => {
                sh.skip_stale.fetch_add(1, Ordering::Relaxed);
                continue;
            }
        }
        fill_frame_cond(
            &mut frame_cond,
            prev_obs.map(|p| (p, &prev_chunk[..])),
            meta.newest_ts,
            step_ns,
            token_ns,
        );
        let input = TickInput {
            spec: &spec,
            image: &image,
            frame_cond: &frame_cond,
        };
        match pipeline.tick(&input, &mut out) {
            Ok(()) => {
                sh.chunk.write(&out.actions, meta.newest_ts);
                let n = prev_chunk.len();
                prev_chunk.copy_from_slice(&out.actions[..n]);
                prev_obs = Some(meta.newest_ts);
                sh.ok_ticks.fetch_add(1, Ordering::Relaxed);
                let took = MonotonicClock::now().since(wake.woke);
                hist.record(took);
                let n = hist.count();
                if n <= 20 || n.is_multiple_of(20) {
                    sh.tick_p50_ns
                        .store(hist.quantile(0.5).unwrap_or(0), Ordering::Relaxed);
                    sh.tick_p99_ns
                        .store(hist.quantile(0.99).unwrap_or(0), Ordering::Relaxed);
                    sh.tick_max_ns.store(hist.max(), Ordering::Relaxed);
                }
            }
            Err(e) => {
                sh.tick_errors.fetch_add(1, Ordering::Relaxed);
                let g = match e {
                    TickError::NonFinite(n) => graph_code(n.graph),
                    TickError::Engine(g) | TickError::BadBuffer(g) => graph_code(g),
                };
                log.push(Record::new(now, RecordKind::Error, EV_TICK_ERROR, g, 0.0));
            }
        }
    }
}

/// `frame_cond[k]` = the previous chunk's velocity at `t_now + (k + 0.5)·token`, linearly
/// interpolated between its steps; zeros before the first chunk and past its horizon.
fn fill_frame_cond(
    out: &mut [f32],
    prev: Option<(Timestamp, &[f32])>,
    t_now: Timestamp,
    step_ns: u64,
    token_ns: u64,
) {
    out.fill(0.0);
    let Some((obs, chunk)) = prev else { return };
    let steps = chunk.len() / 6;
    if steps == 0 || step_ns == 0 {
        return;
    }
    let base = t_now.since(obs) as f64;
    for (k, row) in out.chunks_exact_mut(6).enumerate() {
        let t = base + (k as f64 + 0.5) * token_ns as f64;
        let p = t / step_ns as f64;
        if p >= steps as f64 {
            break;
        }
        let i0 = p.floor() as usize;
        let i1 = (i0 + 1).min(steps - 1);
        let a = (p - i0 as f64) as f32;
        for (j, v) in row.iter_mut().enumerate() {
            *v = (1.0 - a) * chunk[i0 * 6 + j] + a * chunk[i1 * 6 + j];
        }
    }
}

fn load_pipeline(cfg: &DaemonConfig, window: &WindowReader) -> Result<Pipeline, String> {
    let pipeline = Pipeline::load(&cfg.pipeline).map_err(|e| e.to_string())?;
    let d = pipeline.dims();
    if d.t_in != window.frames() || d.m != window.bins() {
        return Err(format!(
            "model wants a [{}, {}] spectrogram, the window is [{}, {}] (audio.window_frames)",
            d.t_in,
            d.m,
            window.frames(),
            window.bins()
        ));
    }
    let steps = StreamerConfig::kinova_default().chunk.steps;
    if d.h * d.a > MAX_CHUNK || d.a != 6 || d.h != steps {
        return Err(format!(
            "action chunk [{}, {}] does not fit the streamer's {steps} × 6",
            d.h, d.a
        ));
    }
    Ok(pipeline)
}

type Pub<T> = iceoryx2::port::publisher::Publisher<Svc, T, ()>;
type Sub<T> = iceoryx2::port::subscriber::Subscriber<Svc, T, ()>;
type Ports = (
    AwmNode,
    usize,
    Pub<TwistCommand>,
    Pub<Heartbeat>,
    Sub<ArmState>,
    IpcSettings,
);

fn open_ipc(cfg: &DaemonConfig) -> Result<Ports, String> {
    let settings = IpcSettings::from_env();
    let node = AwmNode::open(&settings, &cfg.ipc.node_name)
        .map_err(|e| format!("iceoryx2 node {}: {e}", cfg.ipc.node_name))?;
    let dead = node.cleanup_report().dead.len();
    let twist_pub = services::twist_cmd(&node)
        .and_then(|s| services::publisher(&s))
        .map_err(|e| e.to_string())?;
    let hb_pub = services::heartbeat(&node)
        .and_then(|s| services::publisher(&s))
        .map_err(|e| e.to_string())?;
    let arm_sub = services::arm_state(&node)
        .and_then(|s| services::subscriber(&s))
        .map_err(|e| e.to_string())?;
    Ok((node, dead, twist_pub, hb_pub, arm_sub, settings))
}

// ---------------------------------------------------------------------------------------------
// Streamer thread: owns the Streamer and every iceoryx2 port

fn streamer_loop(
    sh: &Shared,
    cfg: &DaemonConfig,
    mut log: rtlog::Producer<Record>,
    started: mpsc::SyncSender<Result<(), String>>,
) {
    let frame = match cfg.command.frame {
        TwistFrame::Tool => Frame::Tool,
        TwistFrame::Base => Frame::Base,
    };
    let mut scfg = StreamerConfig::kinova_default();
    scfg.frames.policy = awm_streamer::config::Frame::Tool;
    scfg.frames.arm = match cfg.command.frame {
        TwistFrame::Tool => awm_streamer::config::Frame::Tool,
        TwistFrame::Base => awm_streamer::config::Frame::Base,
    };
    let rate_hz = scfg.rate_hz;
    let steps = scfg.chunk.steps;
    let streamer = match Streamer::new(scfg) {
        Ok(s) => s,
        Err(e) => {
            let _ = started.send(Err(format!("streamer: {e}")));
            return;
        }
    };
    let mut streamer = streamer;
    let (_node, cleanup, twist_pub, hb_pub, arm_sub, settings) = match open_ipc(cfg) {
        Ok(x) => x,
        Err(e) => {
            let _ = started.send(Err(e));
            return;
        }
    };
    tracing::info!(
        root = %settings.root_path.display(),
        node = %cfg.ipc.node_name,
        ?frame,
        rate_hz,
        dead_nodes_removed = cleanup,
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
    let mut chunk = vec![0.0f32; MAX_CHUNK];
    let mut last_seq = 0u64;
    let mut feedback = ArmFeedback::IDENTITY;
    let mut seq = 0u64;
    let mut hb_seq = 0u64;
    let send_twist =
        |seq: &mut u64, log: &mut rtlog::Producer<Record>, lin: [f64; 3], ang: [f64; 3]| {
            let now = MonotonicClock::now();
            if services::send(&twist_pub, TwistCommand::new(now, *seq, frame, lin, ang)).is_err() {
                log.push(Record::new(
                    now,
                    RecordKind::Warning,
                    EV_IPC_SEND,
                    *seq,
                    0.0,
                ));
            }
            *seq += 1;
            sh.commands.fetch_add(1, Ordering::Relaxed);
        };
    let send_hb = |hb_seq: &mut u64, log: &mut rtlog::Producer<Record>, state: DaemonState| {
        let now = MonotonicClock::now();
        let tick = sh.ticks.load(Ordering::Relaxed);
        if services::send(&hb_pub, Heartbeat::new(now, *hb_seq, state, tick)).is_err() {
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
    while !sh.stop.load(Ordering::Relaxed) {
        let wake = periodic.wait();
        // newest ArmState
        loop {
            match services::receive(&arm_sub) {
                Ok(Some(s)) => {
                    sh.arm_states.fetch_add(1, Ordering::Relaxed);
                    feedback = ArmFeedback {
                        tool_position_m: s.position,
                        tool_orientation_xyzw: s.orientation,
                    };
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
        if let Some((s, n, obs)) = sh.chunk.read_new(last_seq, &mut chunk) {
            last_seq = s;
            if n == steps * 6 && streamer.submit_flat(&chunk[..n], obs).is_err() {
                sh.chunks_rejected.fetch_add(1, Ordering::Relaxed);
                log.push(Record::new(
                    wake.woke,
                    RecordKind::Warning,
                    EV_CHUNK_REJECTED,
                    s,
                    0.0,
                ));
            }
        }
        let now = MonotonicClock::now();
        let tw = streamer.cycle(now, &feedback);
        for (i, v) in tw.linear.iter().chain(&tw.angular).enumerate() {
            sh.twist[i].store(v.to_bits(), Ordering::Relaxed);
        }
        let lin = tw.linear.map(f64::from);
        let ang = tw.angular.map(f64::from);
        send_twist(&mut seq, &mut log, lin, ang);
        let state = if sh.running.load(Ordering::Acquire) {
            DaemonState::Running
        } else {
            DaemonState::Starting
        };
        send_hb(&mut hb_seq, &mut log, state);
    }
    // Stop: zero twists a few times, heartbeat Stopping.
    streamer.clear();
    for _ in 0..cfg.command.stop_repeats.max(1) {
        send_twist(&mut seq, &mut log, [0.0; 3], [0.0; 3]);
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

    #[test]
    fn chunk_slot_hands_over_new_chunks_once() {
        let slot = ChunkSlot::new(12);
        let mut out = [0.0f32; 12];
        assert!(slot.read_new(0, &mut out).is_none());
        let c: Vec<f32> = (0..12).map(|i| i as f32).collect();
        slot.write(&c, Timestamp(7));
        let (s, n, obs) = slot.read_new(0, &mut out).unwrap();
        assert_eq!((n, obs), (12, Timestamp(7)));
        assert_eq!(&out[..], &c[..]);
        assert!(slot.read_new(s, &mut out).is_none());
    }

    #[test]
    fn frame_cond_interpolates_and_zeros_past_the_horizon() {
        let mut chunk = vec![0.0f32; 16 * 6];
        for (i, row) in chunk.chunks_exact_mut(6).enumerate() {
            row[0] = i as f32;
        }
        let mut out = vec![1.0f32; 32 * 6];
        fill_frame_cond(&mut out, None, Timestamp(0), 50_000_000, 80_000_000);
        assert!(out.iter().all(|v| *v == 0.0));
        fill_frame_cond(
            &mut out,
            Some((Timestamp(0), &chunk)),
            Timestamp(0),
            50_000_000,
            80_000_000,
        );
        assert!((out[0] - 0.8).abs() < 1e-6); // 40 ms / 50 ms
        assert!((out[6] - 2.4).abs() < 1e-5); // 120 ms
        assert_eq!(out[10 * 6], 0.0); // 840 ms > 800 ms horizon
    }
}
