//! The body of one control tick — snapshot the spectrogram window and the paired camera frame →
//! `Pipeline::tick` → action chunk — and the sensor chains that feed it, shared by the real-time
//! loop ([`crate::run`]) and the virtual-time driver ([`crate::virtual_time`]): both build their audio
//! chain with [`audio_chain`], their camera handoff with [`camera_chain`] / [`publish_frame`],
//! and run every tick through [`TickCore::tick`].
//!
//! [`TickCore::tick`] allocates nothing, takes no lock and makes no system call but the clocks.

use std::time::Duration;

use awm_audio::frontend::{Frontend, FrontendWorker};
use awm_audio::ring::{RingProducer, sample_ring};
use awm_audio::window::{WindowError, WindowReader, spectrogram_window};
use awm_audio::{FbankConfig, Normaliser};
use awm_camera::{
    CameraError, FrameMeta, FrameReader, FrameWriter, IMAGENET_MEAN, IMAGENET_STD, Norm,
    PreprocessConfig, Preprocessor, frame_handoff,
};
use awm_core::{Clock, Timestamp};
use awm_ipc::{TELEMETRY_STAGES, stage};
use awm_onnx::{FrameCondMode, GraphId, Pipeline, TickError, TickOutput};

use crate::config::DaemonConfig;
use crate::stream::MAX_CHUNK;
use awm_rt::period::Wake;

/// Why a sensor chain or the tick core could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum SetupError {
    /// The normalisation calibration file was refused.
    #[error("audio.calib: {0}")]
    Calib(#[from] awm_calib::CalibError),
    /// The audio front end refused the input.
    #[error("audio front end: {0}")]
    Audio(#[from] awm_audio::AudioError),
    /// The camera preprocessing refused its configuration.
    #[error("camera preprocessing: {0}")]
    Camera(#[from] CameraError),
    /// The model bundle's sensor declarations cannot be met (the file and field named).
    #[error("model bundle: {0}")]
    Bundle(String),
    /// The models could not be loaded.
    #[error("pipeline: {0}")]
    Pipeline(#[from] awm_onnx::OnnxError),
    /// The models do not fit the window or the streamer.
    #[error("pipeline: {0}")]
    Shape(String),
}

/// What the model bundle declares of its sensors, read from its graphs' contract metadata
/// (`awm.fbank` of `audio_encoder`, `awm.image_norm` and the `image` input's shape of
/// `image_encoder`; onnx/CONTRACT.md) without building a session: the audio and camera chains
/// are built to it, so nothing of the models' input format is hard-coded here.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorSpec {
    /// The front end's filterbank (`awm.fbank`).
    pub fbank: FbankConfig,
    /// The camera preprocessing: output size from the `image` input, normalisation from
    /// `awm.image_norm`.
    pub image: PreprocessConfig,
}

impl SensorSpec {
    /// Reads the bundle of `cfg.pipeline`; an error names the graph file and the field.
    pub fn from_bundle(cfg: &DaemonConfig) -> Result<Self, SetupError> {
        let contract = awm_onnx::Contract::embedded()?;
        let bad = |file: &std::path::Path, field: &str, why: String| {
            SetupError::Bundle(format!("{} ({field}): {why}", file.display()))
        };
        let audio_file = cfg.pipeline.file(GraphId::AudioEncoder);
        let (audio, _) = contract.check_file(GraphId::AudioEncoder.name(), &audio_file)?;
        let fbank_json = audio.fbank.clone().ok_or_else(|| {
            bad(
                &audio_file,
                "awm.fbank",
                "missing: the front end's parameters".into(),
            )
        })?;
        let fbank: FbankConfig = serde_json::from_value(fbank_json)
            .map_err(|e| bad(&audio_file, "awm.fbank", e.to_string()))?;
        if fbank.sample_rate != awm_audio::FBANK_SAMPLE_RATE {
            return Err(bad(
                &audio_file,
                "awm.fbank.sample_rate",
                format!(
                    "{} Hz: the front end computes features at {} Hz (it resamples every \
                     microphone to that rate)",
                    fbank.sample_rate,
                    awm_audio::FBANK_SAMPLE_RATE
                ),
            ));
        }
        let image_file = cfg.pipeline.file(GraphId::ImageEncoder);
        let (image, _) = contract.check_file(GraphId::ImageEncoder.name(), &image_file)?;
        let shape = image
            .inputs
            .first()
            .map(|(_, s)| s.clone())
            .unwrap_or_default();
        let [_, 3, h, w] = shape[..] else {
            return Err(bad(
                &image_file,
                "input image",
                format!("shape {shape:?}: expected [1, 3, H, W]"),
            ));
        };
        let norm = match image.image_norm {
            None => {
                return Err(bad(
                    &image_file,
                    "awm.image_norm",
                    "missing: the image normalisation the encoder was trained with".into(),
                ));
            }
            // The preprocessor's own ImageNet path, bit for bit what it always computed.
            Some(n) if n.mean == IMAGENET_MEAN && n.std == IMAGENET_STD => Norm::ImageNet,
            Some(n) => Norm::MeanStd {
                mean: n.mean,
                std: n.std,
            },
        };
        let to_u32 = |v: usize, what: &str| {
            u32::try_from(v).map_err(|_| bad(&image_file, what, format!("{v} is too large")))
        };
        Ok(Self {
            fbank,
            image: PreprocessConfig {
                out_w: to_u32(w, "input image width")?,
                out_h: to_u32(h, "input image height")?,
                norm,
                ..PreprocessConfig::default()
            },
        })
    }
}

/// The audio chain between a source and the loop: sample ring → front end (resample, fbank,
/// normalise) → spectrogram window.
#[derive(Debug)]
pub struct AudioChain {
    /// Where the source pushes samples.
    pub ring: RingProducer,
    /// Moves samples through the front end into the window ([`FrontendWorker::poll`]).
    pub worker: FrontendWorker,
    /// The loop's end of the window.
    pub window: WindowReader,
}

/// The normaliser `cfg` asks for: `audio.calib`'s statistics, or the built-in min/max.
pub fn normaliser(cfg: &DaemonConfig, fbank: &FbankConfig) -> Result<Normaliser, SetupError> {
    Ok(match &cfg.audio.calib {
        Some(p) => awm_calib::load_normaliser(p, fbank)?,
        None => Normaliser::min_max(-15.942385, 10.0, true)?,
    })
}

/// Builds the audio chain for a source of `rate` Hz named `name` (for errors), computing the
/// features `spec` declares.
pub fn audio_chain(
    cfg: &DaemonConfig,
    spec: &SensorSpec,
    rate: u32,
    name: &str,
) -> Result<AudioChain, SetupError> {
    let fbank = spec.fbank.clone();
    let norm = normaliser(cfg, &fbank)?;
    let (ring_tx, ring_rx) = sample_ring(rate as usize, rate);
    let (win_tx, win_rx) = spectrogram_window(cfg.audio.window_frames, fbank.n_mels, 64);
    let frontend = Frontend::new(rate, fbank, Some(norm), name)?;
    let mut worker = FrontendWorker::new(ring_rx, frontend, win_tx, (rate / 100).max(1) as usize);
    worker.set_level_watch(cfg.level_watch());
    Ok(AudioChain {
        ring: ring_tx,
        worker,
        window: win_rx,
    })
}

/// The camera side between a source and the loop: preprocessing and the latest-frame handoff
/// of the model input (f32 tensor as native-endian bytes).
#[derive(Debug)]
pub struct CameraChain {
    /// RGB8 → model input.
    pub pre: Preprocessor,
    /// The source side of the handoff.
    pub tx: FrameWriter,
    /// The loop's side.
    pub rx: FrameReader,
    /// f32 values of one model input.
    pub image_len: usize,
    /// Scratch tensor for [`publish_frame`].
    pub tensor: Vec<f32>,
}

/// Builds the camera chain: the image size and normalisation `spec` declares.
pub fn camera_chain(spec: &SensorSpec) -> Result<CameraChain, SetupError> {
    let pre = Preprocessor::new(spec.image)?;
    let image_len = pre.output_len();
    let (tx, rx) = frame_handoff(image_len * 4);
    Ok(CameraChain {
        pre,
        tx,
        rx,
        image_len,
        tensor: vec![0.0; image_len],
    })
}

/// Preprocesses one RGB8 frame and publishes it into the handoff (allocation-free once the
/// preprocessor has seen the frame size).
pub fn publish_frame(
    pre: &mut Preprocessor,
    tensor: &mut [f32],
    tx: &mut FrameWriter,
    rgb: &[u8],
    meta: FrameMeta,
) -> Result<(), CameraError> {
    pre.process(rgb, meta.width, meta.height, tensor)?;
    let slot = tx.slot_mut();
    for (dst, v) in slot.chunks_exact_mut(4).zip(tensor.iter()) {
        dst.copy_from_slice(&v.to_ne_bytes());
    }
    tx.commit(meta, tensor.len() * 4)
}

/// What a tick did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TickOutcome {
    /// The pipeline ran; a chunk was handed over.
    Chunk,
    /// Skipped: the spectrogram window is still filling (or the snapshot failed).
    Filling,
    /// Skipped: the window's newest frame is older than `control.audio_max_age_ms` (the
    /// microphone stopped delivering: unplugged, stream error, silent publisher).
    StaleAudio,
    /// Skipped: the window holds frames marked bad (computed from non-finite microphone samples,
    /// or from input the source disowned: `SnapshotMeta::bad_frames`).
    BadAudio,
    /// Skipped: no camera frame fresh enough.
    StaleCamera,
    /// Skipped: the policy reads the tool position (`tool_position`, onnx/CONTRACT.md) and no
    /// arm state is fresh enough (`control.arm_state_max_age_ms`).
    StaleArm,
    /// `Pipeline::tick` failed (nothing handed over): which graph and why.
    Failed(TickError),
}

impl TickOutcome {
    /// `awm_ipc::Telemetry::outcome`: 0 for a chunk, else 1 + the slot of
    /// `awm_ipc::TELEMETRY_SKIP_NAMES`.
    pub fn telemetry_code(self) -> u32 {
        match self {
            TickOutcome::Chunk => 0,
            TickOutcome::Filling => 1,
            TickOutcome::StaleAudio => 2,
            TickOutcome::BadAudio => 3,
            TickOutcome::StaleCamera => 4,
            TickOutcome::StaleArm => 5,
            TickOutcome::Failed(_) => 6,
        }
    }

    /// Whether the pipeline ran (successfully or not).
    pub fn ran_pipeline(self) -> bool {
        matches!(self, TickOutcome::Chunk | TickOutcome::Failed(_))
    }
}

/// What one tick reports (to the telemetry, the status line and the virtual-time report).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TickReport {
    /// Deadline index ([`Wake::index`]).
    pub index: u64,
    /// The deadline (loop clock).
    pub deadline: Timestamp,
    /// When the loop woke (loop clock).
    pub woke: Timestamp,
    /// `woke − deadline`.
    pub lateness_ns: u64,
    /// Deadlines skipped just before this tick.
    pub missed: u64,
    /// What the tick did.
    pub outcome: TickOutcome,
    /// Observation time of the chunk ([`TickOutcome::Chunk`]; else zero).
    pub obs: Timestamp,
    /// Stage durations measured by the stopwatch, ns; 0 = not run in this tick.
    pub stage_ns: [u64; TELEMETRY_STAGES],
    /// When the tick's work ended (loop clock): the chunk is available from then on. The
    /// virtual-time driver adds the simulated work.
    pub end: Timestamp,
}

impl TickReport {
    /// Whether the tick's work ran past the next deadline.
    pub fn overran(&self, period_ns: u64) -> bool {
        self.end > self.deadline.add_nanos(period_ns)
    }
}

/// What the inference of one tick needs and produces: the pipeline with its staged inputs (the
/// window snapshot, the frame condition, the image, the tool position and policy prefix written
/// into the pipeline's own buffers) and its outputs. It is owned by one thread at a time and
/// moves as a `Box` — allocated once in [`TickCore::new`] — between the thread that stages a
/// tick ([`TickCore::begin`]) and the one that runs it ([`Inference::run`]): in `awmd` the loop
/// thread and the inference worker (`crate::run`), in virtual time one thread
/// ([`TickCore::tick`]).
#[derive(Debug)]
pub struct Inference {
    pipeline: Pipeline,
    spec: Vec<f32>,
    frame_cond: Vec<f32>,
    out: TickOutput,
    /// The tick's report: filled by `begin`, completed by `run` and `TickCore::complete`.
    report: TickReport,
    /// The observation time of the staged window (its newest frame).
    obs: Timestamp,
    /// Stopwatch readings: `begin`'s end; `run`'s start, the end of the graphs' runs, and
    /// `run`'s end (the chunk handed over).
    t_planned: Timestamp,
    t_start: Timestamp,
    t_inferred: Timestamp,
    t_delivered: Timestamp,
    /// Stopwatch ns of the planning `begin` did (frame condition, prefix).
    plan_ns: u64,
    result: Result<(), TickError>,
}

impl Inference {
    /// Runs the staged tick's graphs; on success hands the chunk to `deliver(chunk, observation
    /// time, the tick's deadline)`. `clock` stamps the report's end (the chunk is available
    /// from then on), `stopwatch` times the inference. Allocates nothing itself; the engine's
    /// runs do (onnx/README.md, "Allocations"), which is why `awmd` runs this on a thread of
    /// its own.
    pub fn run(
        &mut self,
        clock: &dyn Clock,
        stopwatch: &dyn Clock,
        deliver: impl FnOnce(&[f32], Timestamp, Timestamp),
    ) {
        let t0 = stopwatch.now();
        self.result =
            self.pipeline
                .tick_image_in_place(&self.spec, &self.frame_cond, &mut self.out);
        let t1 = stopwatch.now();
        self.report.stage_ns[stage::INFER] = t1.since(t0).max(1);
        if self.result.is_ok() {
            deliver(&self.out.actions, self.obs, self.report.deadline);
        }
        self.t_start = t0;
        self.t_inferred = t1;
        self.t_delivered = stopwatch.now();
        self.report.end = clock.now();
    }

    /// The deadline of the staged tick.
    pub fn deadline(&self) -> Timestamp {
        self.report.deadline
    }

    /// The outputs of the last run.
    pub fn output(&self) -> &TickOutput {
        &self.out
    }
}

/// What [`TickCore::begin`] made of a tick.
#[derive(Debug)]
pub enum Begun {
    /// Nothing to infer (the window fills, a sensor is stale or bad): the finished report.
    Skipped(TickReport),
    /// The tick is staged: run it ([`Inference::run`]) and give it back to
    /// [`TickCore::complete`].
    Staged(Box<Inference>),
}

/// The tick body's state: the previous chunk (the frame condition of the next tick), the
/// freshness limits, and the [`Inference`] when it is not out on a run. All buffers are
/// allocated in [`TickCore::new`].
#[derive(Debug)]
pub struct TickCore {
    inference: Option<Box<Inference>>,
    seed: u64,
    prev_chunk: Vec<f32>,
    prev_obs: Option<Timestamp>,
    step_ns: u64,
    token_ns: u64,
    frame_cond_mode: FrameCondMode,
    wants_tool_position: bool,
    max_age: Duration,
    audio_max_age_ns: u64,
    /// The newest tool position ([`TickCore::observe_arm`]) and its measurement time.
    arm: Option<(Timestamp, [f32; 3])>,
    arm_max_age: Duration,
}

impl TickCore {
    /// Loads and warms up the models for `cfg` and checks that they fit a window of
    /// `window_frames × bins`, camera inputs of `image_len` and the streamer's chunks.
    pub fn load(
        cfg: &DaemonConfig,
        window_frames: usize,
        bins: usize,
        image_len: usize,
    ) -> Result<Self, SetupError> {
        if cfg.pipeline.integrity == awm_onnx::Integrity::Unchecked {
            tracing::warn!(
                model_dir = %cfg.pipeline.model_dir.display(),
                "pipeline.integrity = \"unchecked\": the graphs are NOT checked against the \
                 bundle's manifest (development only; never on a robot)"
            );
        }
        let pipeline = Pipeline::load(&cfg.pipeline)?;
        Self::new(pipeline, cfg, window_frames, bins, image_len)
    }

    /// As [`TickCore::load`] with an already loaded pipeline (reseeded to `pipeline.seed`).
    pub fn new(
        mut pipeline: Pipeline,
        cfg: &DaemonConfig,
        window_frames: usize,
        bins: usize,
        image_len: usize,
    ) -> Result<Self, SetupError> {
        let d = pipeline.dims();
        if d.t_in != window_frames || d.m != bins {
            return Err(SetupError::Shape(format!(
                "model wants a [{}, {}] spectrogram, the window is [{window_frames}, {bins}] \
                 (audio.window_frames)",
                d.t_in, d.m
            )));
        }
        let s = cfg.streamer_config();
        let steps = s.chunk.steps;
        if d.h * d.a > MAX_CHUNK || d.a != 6 || d.h != steps {
            return Err(SetupError::Shape(format!(
                "action chunk [{}, {}] does not fit the streamer's {steps} × 6",
                d.h, d.a
            )));
        }
        let want = pipeline.image_input_mut().len();
        if want != image_len {
            return Err(SetupError::Shape(format!(
                "model wants an image of {want} values, the camera chain gives {image_len}"
            )));
        }
        let seed = cfg.pipeline.seed;
        pipeline.reseed(seed);
        let out = pipeline.new_output();
        let frame_cond_mode = pipeline.meta(GraphId::WorldModelField).frame_cond;
        let wants_tool_position = pipeline.wants_tool_position();
        let empty = TickReport {
            index: 0,
            deadline: Timestamp(0),
            woke: Timestamp(0),
            lateness_ns: 0,
            missed: 0,
            outcome: TickOutcome::Filling,
            obs: Timestamp(0),
            stage_ns: [0; TELEMETRY_STAGES],
            end: Timestamp(0),
        };
        Ok(Self {
            inference: Some(Box::new(Inference {
                pipeline,
                spec: vec![0.0; window_frames * bins],
                frame_cond: vec![0.0; d.l_out * 6],
                out,
                report: empty,
                obs: Timestamp(0),
                t_planned: Timestamp(0),
                t_start: Timestamp(0),
                t_inferred: Timestamp(0),
                t_delivered: Timestamp(0),
                plan_ns: 0,
                result: Ok(()),
            })),
            seed,
            prev_chunk: vec![0.0; d.h * d.a],
            prev_obs: None,
            step_ns: (s.chunk.step_ms * 1e6).round() as u64,
            // A future token covers T_out frames of 10 ms / L_out tokens.
            token_ns: (d.t_out as u64 * 10_000_000) / d.l_out.max(1) as u64,
            frame_cond_mode,
            wants_tool_position,
            max_age: Duration::from_millis(cfg.control.camera_max_age_ms),
            audio_max_age_ns: cfg.control.audio_max_age_ms * 1_000_000,
            arm: None,
            arm_max_age: Duration::from_millis(cfg.control.arm_state_max_age_ms),
        })
    }

    fn held(&self) -> &Inference {
        self.inference
            .as_deref()
            .expect("TickCore: the inference is out on a run (begin without complete)")
    }

    /// Whether the [`Inference`] is here (not out on a run between [`TickCore::begin`] and
    /// [`TickCore::complete`]).
    pub fn is_idle(&self) -> bool {
        self.inference.is_some()
    }

    /// The pipeline. Panics while the inference is out on a run.
    pub fn pipeline(&self) -> &Pipeline {
        &self.held().pipeline
    }

    /// The seed the noise generator was last (re)started with.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Starts afresh: no previous chunk, the noise generator restarted with `seed` (a new
    /// episode of a virtual run, bit-identical to a fresh load with that seed). Panics while
    /// the inference is out on a run.
    pub fn reset(&mut self, seed: u64) {
        self.inference
            .as_deref_mut()
            .expect("TickCore::reset while the inference is out on a run")
            .pipeline
            .reseed(seed);
        self.seed = seed;
        self.prev_obs = None;
        self.prev_chunk.fill(0.0);
        self.arm = None;
    }

    /// The newest measured tool position (m, arm base frame) and when it was measured: what a
    /// policy that reads `tool_position` gets at the next tick, if it is no older than
    /// `control.arm_state_max_age_ms` then.
    pub fn observe_arm(&mut self, t: Timestamp, position: [f64; 3]) {
        self.arm = Some((t, position.map(|v| v as f32)));
    }

    /// The chunk of the last successful tick (`H × 6` values). Panics while the inference is
    /// out on a run.
    pub fn chunk(&self) -> &[f32] {
        &self.held().out.actions
    }

    /// The rest of the last successful tick's outputs (predicted spectrogram, latents, …).
    /// Panics while the inference is out on a run.
    pub fn output(&self) -> &TickOutput {
        &self.held().out
    }

    /// One tick at `wake` on the calling thread: [`TickCore::begin`], [`Inference::run`] and
    /// [`TickCore::complete`] in a row, handing the chunk to `deliver(chunk, observation
    /// time)`. `clock` is the loop's clock (real or virtual); `stopwatch` times the stages.
    /// Allocation-free but for the engine's runs.
    pub fn tick(
        &mut self,
        wake: &Wake,
        window: &WindowReader,
        camera: &mut FrameReader,
        clock: &dyn Clock,
        stopwatch: &dyn Clock,
        deliver: impl FnOnce(&[f32], Timestamp),
    ) -> TickReport {
        match self.begin(wake, window, camera, clock, stopwatch) {
            Begun::Skipped(r) => r,
            Begun::Staged(mut inf) => {
                inf.run(clock, stopwatch, |chunk, obs, _| deliver(chunk, obs));
                self.complete(inf)
            }
        }
    }

    /// Stages the tick at `wake`: snapshots `window` (skipped while it fills, when it holds
    /// frames marked bad, or when its newest frame is older than `audio_max_age_ms` at
    /// `clock.now()`), takes the latest frame of `camera` no older than `camera_max_age_ms`
    /// then (straight into the image encoder's input), the tool position when the policy reads
    /// it, and computes the frame condition and policy prefix from the previous chunk. A staged
    /// tick takes the [`Inference`] out of the core until [`TickCore::complete`]. Allocates
    /// nothing, takes no lock, makes no system call but the clocks. Panics while the inference
    /// is out on a run (the caller checks [`TickCore::is_idle`]).
    pub fn begin(
        &mut self,
        wake: &Wake,
        window: &WindowReader,
        camera: &mut FrameReader,
        clock: &dyn Clock,
        stopwatch: &dyn Clock,
    ) -> Begun {
        let t_start = stopwatch.now();
        let mut r = TickReport {
            index: wake.index,
            deadline: wake.deadline,
            woke: wake.woke,
            lateness_ns: wake.lateness_ns,
            missed: wake.missed,
            outcome: TickOutcome::Filling,
            obs: Timestamp(0),
            stage_ns: [0; TELEMETRY_STAGES],
            end: wake.woke,
        };
        let finish = |mut r: TickReport| {
            let total = stopwatch.now().since(t_start).max(1);
            let staged: u64 = r.stage_ns.iter().sum();
            r.stage_ns[stage::OTHER] = total.saturating_sub(staged).max(1);
            r.end = clock.now();
            Begun::Skipped(r)
        };
        let inf = self
            .inference
            .as_deref_mut()
            .expect("TickCore::begin while the inference is out on a run");
        let meta = match window.snapshot(&mut inf.spec) {
            Ok(m) => m,
            Err(
                WindowError::Filling { .. }
                | WindowError::Contended(_)
                | WindowError::BufferSize { .. },
            ) => {
                r.stage_ns[stage::SENSE] = stopwatch.now().since(t_start).max(1);
                return finish(r);
            }
        };
        let t_sensed = stopwatch.now();
        r.stage_ns[stage::SENSE] = t_sensed.since(t_start).max(1);
        let now = clock.now();
        if meta.bad_frames > 0 {
            r.outcome = TickOutcome::BadAudio;
            return finish(r);
        }
        if now.since(meta.newest_ts) > self.audio_max_age_ns {
            r.outcome = TickOutcome::StaleAudio;
            return finish(r);
        }
        let fresh = match camera.latest_fresh(now, self.max_age) {
            Ok(f) => {
                // Straight into the image encoder's input: one pass over the 602 KB tensor.
                awm_camera::decode_f32(f.data, inf.pipeline.image_input_mut())
            }
            Err(_) => false,
        };
        let t_seen = stopwatch.now();
        r.stage_ns[stage::VISION] = t_seen.since(t_sensed).max(1);
        if !fresh {
            r.outcome = TickOutcome::StaleCamera;
            return finish(r);
        }
        if self.wants_tool_position {
            match self.arm {
                Some((t, p))
                    if now.since(t) <= self.arm_max_age.as_nanos() as u64
                        && p.iter().all(|v| v.is_finite()) =>
                {
                    inf.pipeline.set_tool_position(p);
                }
                _ => {
                    r.outcome = TickOutcome::StaleArm;
                    return finish(r);
                }
            }
        }
        fill_frame_cond(
            &mut inf.frame_cond,
            self.prev_obs.map(|p| (p, &self.prev_chunk[..])),
            meta.newest_ts,
            self.step_ns,
            self.token_ns,
            self.frame_cond_mode,
        );
        if let Some(prev) = self.prev_obs {
            // The previous chunk's steps from the new observation on ([pipeline]
            // policy_prefix_steps; nothing without it). The age in whole steps, rounded.
            let shift = (meta.newest_ts.since(prev) + self.step_ns / 2) / self.step_ns.max(1);
            let shift = usize::try_from(shift).unwrap_or(usize::MAX);
            // The length is the pipeline's own H × A: this cannot fail.
            let _ = inf.pipeline.set_policy_prefix(&self.prev_chunk, shift);
        }
        let t_planned = stopwatch.now();
        inf.report = r;
        inf.obs = meta.newest_ts;
        inf.t_planned = t_planned;
        inf.plan_ns = t_planned.since(t_seen);
        inf.result = Ok(());
        Begun::Staged(self.inference.take().expect("held above"))
    }

    /// Takes a staged [`Inference`] back without running it (the tick counts nowhere).
    pub fn restore(&mut self, inf: Box<Inference>) {
        self.inference = Some(inf);
    }

    /// Takes a run [`Inference`] back and finishes its tick's report: the outcome, the
    /// previous chunk for the next tick's frame condition and prefix, the stage times (the
    /// wait between `begin` and the run — the handoff to a worker — counts as
    /// [`stage::OTHER`]; the time the inference waited to be taken back counts nowhere).
    /// Allocates nothing.
    pub fn complete(&mut self, mut inf: Box<Inference>) -> TickReport {
        let mut r = inf.report;
        match inf.result {
            Ok(()) => {
                let n = self.prev_chunk.len();
                self.prev_chunk.copy_from_slice(&inf.out.actions[..n]);
                self.prev_obs = Some(inf.obs);
                r.outcome = TickOutcome::Chunk;
                r.obs = inf.obs;
            }
            Err(e) => {
                r.outcome = TickOutcome::Failed(e);
            }
        }
        let t_done = inf.t_delivered;
        r.stage_ns[stage::PLAN] = (inf.plan_ns + t_done.since(inf.t_inferred)).max(1);
        // The tick's whole time: from the stage-1 start (begin) to now, less what is staged.
        let begun_ns = r.stage_ns[stage::SENSE] + r.stage_ns[stage::VISION] + inf.plan_ns;
        let total = begun_ns + inf.t_start.since(inf.t_planned) + t_done.since(inf.t_start);
        let staged: u64 = r.stage_ns.iter().sum();
        r.stage_ns[stage::OTHER] = total.saturating_sub(staged).max(1);
        inf.report = r;
        self.inference = Some(inf);
        r
    }
}

/// The world model's frame condition from the previous chunk (onnx/CONTRACT.md): with
/// [`FrameCondMode::Plan`], `frame_cond[k]` = the chunk's velocity at `t_now + (k + 0.5)·token`,
/// linearly interpolated between its steps, zeros past its horizon; with
/// [`FrameCondMode::Hold`], every token = the chunk's velocity at `t_now` (zeros when that is
/// past its horizon). Zeros before the first chunk.
pub fn fill_frame_cond(
    out: &mut [f32],
    prev: Option<(Timestamp, &[f32])>,
    t_now: Timestamp,
    step_ns: u64,
    token_ns: u64,
    mode: FrameCondMode,
) {
    out.fill(0.0);
    let Some((obs, chunk)) = prev else { return };
    let steps = chunk.len() / 6;
    if steps == 0 || step_ns == 0 {
        return;
    }
    let base = t_now.since(obs) as f64;
    for (k, row) in out.chunks_exact_mut(6).enumerate() {
        let t = match mode {
            FrameCondMode::Plan => base + (k as f64 + 0.5) * token_ns as f64,
            FrameCondMode::Hold => base,
        };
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The embedded config on a copy of the bundled realtime models in which `graph`'s bytes
    /// have `from` replaced by `to` (same length: the protobuf stays valid, only a metadata
    /// value changes).
    fn edited_bundle(graph: &str, from: &str, to: &str) -> (tempfile::TempDir, DaemonConfig) {
        assert_eq!(from.len(), to.len());
        let src = crate::config::workspace_root().join("onnx/models/realtime");
        let dir = tempfile::tempdir().unwrap();
        for e in std::fs::read_dir(&src).unwrap() {
            let p = e.unwrap().path();
            if p.is_file() {
                std::fs::copy(&p, dir.path().join(p.file_name().unwrap())).unwrap();
            }
        }
        let f = dir.path().join(format!("{graph}.onnx"));
        let bytes = std::fs::read(&f).unwrap();
        let at = bytes
            .windows(from.len())
            .position(|w| w == from.as_bytes())
            .unwrap_or_else(|| panic!("{from:?} not in {}", f.display()));
        let mut edited = bytes.clone();
        edited[at..at + to.len()].copy_from_slice(to.as_bytes());
        std::fs::write(&f, edited).unwrap();
        let mut cfg = DaemonConfig::embedded_default().unwrap();
        cfg.pipeline.model_dir = dir.path().to_path_buf();
        (dir, cfg)
    }

    #[test]
    fn telemetry_codes_name_the_skip_slots() {
        let names = awm_ipc::TELEMETRY_SKIP_NAMES;
        for (o, name) in [
            (TickOutcome::Filling, "filling"),
            (TickOutcome::StaleAudio, "stale_audio"),
            (TickOutcome::BadAudio, "bad_audio"),
            (TickOutcome::StaleCamera, "stale_camera"),
            (TickOutcome::StaleArm, "stale_arm"),
        ] {
            assert_eq!(names[o.telemetry_code() as usize - 1], name);
        }
        assert_eq!(TickOutcome::Chunk.telemetry_code(), 0);
    }

    #[test]
    fn the_bundled_models_declare_what_the_chains_always_computed() {
        let cfg = DaemonConfig::embedded_default().unwrap();
        let s = SensorSpec::from_bundle(&cfg).unwrap();
        assert_eq!(s.fbank, FbankConfig::default());
        assert_eq!(s.image, PreprocessConfig::default());
        assert_eq!(s.image.norm, Norm::ImageNet);
        assert_eq!((s.image.out_w, s.image.out_h), (224, 224));
    }

    #[test]
    fn the_image_normalisation_comes_from_the_bundle() {
        let (_d, cfg) = edited_bundle("image_encoder", "\"mean\": [0.485", "\"mean\": [0.500");
        let s = SensorSpec::from_bundle(&cfg).unwrap();
        assert_eq!(
            s.image.norm,
            Norm::MeanStd {
                mean: [0.5, 0.456, 0.406],
                std: IMAGENET_STD
            }
        );
        assert_eq!(camera_chain(&s).unwrap().pre.config().norm, s.image.norm);
    }

    #[test]
    fn a_bundle_whose_features_the_front_end_cannot_compute_is_refused_naming_the_field() {
        let (_d, cfg) = edited_bundle(
            "audio_encoder",
            "\"sample_rate\": 44100",
            "\"sample_rate\": 48000",
        );
        let e = SensorSpec::from_bundle(&cfg).unwrap_err().to_string();
        assert!(
            e.contains("audio_encoder.onnx")
                && e.contains("awm.fbank.sample_rate")
                && e.contains("48000"),
            "{e}"
        );
    }

    #[test]
    fn frame_cond_interpolates_and_zeros_past_the_horizon() {
        let mut chunk = vec![0.0f32; 16 * 6];
        for (i, row) in chunk.chunks_exact_mut(6).enumerate() {
            row[0] = i as f32;
        }
        let mut out = vec![1.0f32; 32 * 6];
        let plan = FrameCondMode::Plan;
        fill_frame_cond(&mut out, None, Timestamp(0), 50_000_000, 80_000_000, plan);
        assert!(out.iter().all(|v| *v == 0.0));
        fill_frame_cond(
            &mut out,
            Some((Timestamp(0), &chunk)),
            Timestamp(0),
            50_000_000,
            80_000_000,
            plan,
        );
        assert!((out[0] - 0.8).abs() < 1e-6); // 40 ms / 50 ms
        assert!((out[6] - 2.4).abs() < 1e-5); // 120 ms
        assert_eq!(out[10 * 6], 0.0); // 840 ms > 800 ms horizon
    }

    #[test]
    fn frame_cond_hold_repeats_the_velocity_now_on_every_token() {
        let mut chunk = vec![0.0f32; 16 * 6];
        for (i, row) in chunk.chunks_exact_mut(6).enumerate() {
            row[0] = i as f32;
            row[5] = -(i as f32);
        }
        let hold = FrameCondMode::Hold;
        let mut out = vec![1.0f32; 32 * 6];
        // 75 ms after the chunk's observation: between steps 1 and 2.
        fill_frame_cond(
            &mut out,
            Some((Timestamp(0), &chunk)),
            Timestamp(75_000_000),
            50_000_000,
            80_000_000,
            hold,
        );
        for row in out.chunks_exact(6) {
            assert!(
                (row[0] - 1.5).abs() < 1e-6 && (row[5] + 1.5).abs() < 1e-6,
                "{row:?}"
            );
        }
        // A chunk whose horizon is past: zeros, as in plan mode.
        fill_frame_cond(
            &mut out,
            Some((Timestamp(0), &chunk)),
            Timestamp(900_000_000),
            50_000_000,
            80_000_000,
            hold,
        );
        assert!(out.iter().all(|v| *v == 0.0));
        fill_frame_cond(&mut out, None, Timestamp(0), 50_000_000, 80_000_000, hold);
        assert!(out.iter().all(|v| *v == 0.0));
    }
}
