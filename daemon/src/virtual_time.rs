//! Virtual-time mode: the control loop and the command streamer on a [`VirtualClock`], as fast
//! as the models run, deterministic (the same configuration, world and seed give the same
//! commands bit for bit).
//!
//! The run is the real-time daemon's code with the threads replaced by one ordered schedule:
//!
//! * the loop wakes through [`Periodic`] on the virtual clock (deadlines `start + k·period`);
//!   before each tick the world's audio up to the deadline goes through the real front end
//!   ([`audio_chain`]: sample ring → resample → fbank → normalise → window) in 10 ms blocks, and
//!   the world's newest camera frame through the real preprocessing and handoff
//!   ([`publish_frame`]); the tick itself is [`TickCore::tick`];
//! * the streamer wakes through its own [`Periodic`] (`1 / command.rate_hz`, 25 ms at 40 Hz) on
//!   the same clock, in lock step: every cycle strictly before the next tick runs before it, a
//!   cycle at the same instant after it. Each cycle is [`StreamSide::cycle`] — the streamer
//!   thread's function — with the world's arm state as feedback; every command goes to
//!   [`World::command`] at its virtual time;
//! * a tick's chunk reaches the streamer at `deadline + World::tick_work(..)`: the loop's clock
//!   advances by the simulated work inside the tick. Work beyond one period is an overrun — the
//!   waker skips and counts the missed deadlines, and the streamer applies
//!   `command.on_overrun`, exactly as in real time.
//!
//! Issue 6's simulated scenes implement [`World`]; [`DefaultWorld`] is the daemon's own
//! configuration: the WAV microphone, the synthetic camera and a [`KinematicArm`].

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use awm_audio::wav::read_wav;
use awm_camera::FrameMeta;
use awm_camera::source::synthetic::render;
use awm_core::{MonotonicClock, Timestamp, geom};
use awm_ipc::{ArmMode, ArmState, Frame, MessageKind, MsgHeader, Telemetry, TwistCommand};
use awm_onnx::TickOutput;

use crate::config::{AudioInput, DaemonConfig};
use crate::stream::{ChunkEvent, ChunkSlot, MAX_CHUNK, Outputs, StreamSide};
use crate::tick::{
    AudioChain, CameraChain, SensorSpec, SetupError, TickCore, TickOutcome, TickReport,
    audio_chain, camera_chain, publish_frame,
};
use awm_rt::period::{PeriodError, Periodic, VirtualClock, WaitClock};
use awm_rt::rtlog;

/// An error raised by a [`World`] (its message says what failed).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("world: {0}")]
pub struct WorldError(pub String);

/// Why a virtual run could not run or stopped.
#[derive(Debug, thiserror::Error)]
pub enum VirtualTimeError {
    /// Setting up the sensor chains or the models failed.
    #[error("virtual time: {0}")]
    Setup(#[from] SetupError),
    /// The streamer refused its configuration.
    #[error("virtual time: {0}")]
    Streamer(#[from] awm_streamer::StreamerError),
    /// A period is invalid.
    #[error("virtual time: {0}")]
    Period(#[from] PeriodError),
    /// The world failed.
    #[error("virtual time: {0}")]
    World(#[from] WorldError),
    /// A camera frame of the world could not be preprocessed.
    #[error("virtual time: camera frame at {t_ns} ns: {source}")]
    Camera {
        /// Virtual time of the frame.
        t_ns: u64,
        /// The error.
        source: awm_camera::CameraError,
    },
    /// An option is out of range.
    #[error("virtual time: {0}")]
    Options(String),
}

/// The simulated sensors and arm of a virtual run, called from one thread; nothing needs to be
/// real time. Per tick with deadline `d` the calls come in this order: [`World::audio`] for the
/// blocks ending at or before `d`, [`World::camera`] for the newest frame captured at or before
/// `d` (so possibly up to one camera period before the last audio sample), [`World::tick_work`],
/// then for every streamer cycle `c` in `[d, next deadline)`: [`World::arm_state`]`(c)`,
/// [`World::command`] (stamped `c`) and [`World::telemetry`]. Apart from the camera frame, times
/// never go backwards, so a stepped scene can advance lazily: to the end of the audio asked for,
/// and to `c` for the arm state, with the last command in force.
pub trait World {
    /// Sample rate of [`World::audio`], Hz: one the front end resamples from
    /// (`awm_audio::resample::SUPPORTED_RATES`: 44.1, 48, 96, 192 kHz).
    fn audio_rate(&self) -> u32;

    /// Fills `out` with the microphone samples `first .. first + out.len()`; sample `i` is the
    /// one captured at `start + i / audio_rate()`. Called in 10 ms blocks, in order, once each,
    /// as soon as a block's last sample lies at or before the next tick's deadline.
    fn audio(&mut self, first: u64, out: &mut [f32]) -> Result<(), WorldError>;

    /// Size of the camera frames `(width, height)`, fixed for a run.
    fn camera_size(&self) -> (u32, u32);

    /// The camera's frame period: frame `k` is captured at `start + k·period`.
    fn camera_period(&self) -> Duration;

    /// Renders frame `index`, captured at virtual time `t`, into `rgb` (packed RGB8,
    /// `width·height·3` bytes). Called before a tick for the newest frame captured at or before
    /// its deadline (frames no tick would see are not asked for).
    fn camera(&mut self, index: u64, t: Timestamp, rgb: &mut [u8]) -> Result<(), WorldError>;

    /// The measured arm state at virtual time `t`, the streamer's feedback for its cycle at `t`
    /// (`None`: no new measurement, the last one stays). Called once per streamer cycle, before
    /// the cycle's [`World::command`].
    fn arm_state(&mut self, t: Timestamp) -> Option<ArmState>;

    /// A published twist command; `cmd.header.timestamp_ns` is its virtual streamer time,
    /// `cmd.header.sequence` the cycle number. Every cycle publishes one.
    fn command(&mut self, cmd: &TwistCommand);

    /// Simulated work of the tick with deadline index `index` (deadline `start + index·period`),
    /// `ran_pipeline` = whether the models ran: the loop's clock advances by it inside the tick
    /// and the chunk reaches the streamer that much after the deadline. More than one period is
    /// an overrun. Default: none.
    fn tick_work(&mut self, index: u64, deadline: Timestamp, ran_pipeline: bool) -> Duration {
        let _ = (index, deadline, ran_pipeline);
        Duration::ZERO
    }

    /// The telemetry of each tick, as `awm/telemetry` would carry it (its stage durations are
    /// wall-clock, the only non-deterministic numbers of a run). Default: ignored.
    fn telemetry(&mut self, t: &Telemetry) {
        let _ = t;
    }

    /// What the models produced at a tick that ran them, right after [`World::tick_work`]
    /// (for recording: the predicted future spectrogram, the chunk, the latents). Default:
    /// ignored.
    fn tick_output(&mut self, tick: &TickView<'_>) {
        let _ = tick;
    }

    /// The world has nothing left to simulate (e.g. a scene's episode is decided): checked
    /// before each tick; once `true` the run ends early, with the streamer cycles before that
    /// tick's deadline, as if `VirtualOptions::ticks` had been reached. Default: never.
    fn finished(&self) -> bool {
        false
    }

    /// May replace the chunk the models produced at the tick with deadline index `index`
    /// (`chunk`: the policy's, `[16 × 6]` in the policy frame) before it reaches the streamer,
    /// e.g. with a privileged expert's chunk to run it through the daemon's own actuation path.
    /// Called right after [`World::tick_output`]. Default: the models' chunk.
    fn replace_chunk(&mut self, index: u64, chunk: &mut [f32]) {
        let _ = (index, chunk);
    }
}

/// A [`World`] made of another one, the wrapped world, that changes only some of its calls:
/// every method defaults to the wrapped world's, so an implementation states only what it
/// changes (records, corrupts, withholds) and every [`WorldWrapper`] is a [`World`] through the
/// blanket impl below. The methods mean what [`World`]'s of the same name mean; an override
/// reaches the wrapped world through [`WorldWrapper::wrapped_mut`].
///
/// Where both traits are in scope, a call such as `w.audio(..)` on a wrapper is ambiguous: write
/// `World::audio(&mut w, ..)`.
pub trait WorldWrapper {
    /// The wrapped world.
    type Inner: World + ?Sized;

    /// The wrapped world.
    fn wrapped(&self) -> &Self::Inner;

    /// The wrapped world, mutably.
    fn wrapped_mut(&mut self) -> &mut Self::Inner;

    /// [`World::audio_rate`]; default: the wrapped world's.
    fn audio_rate(&self) -> u32 {
        self.wrapped().audio_rate()
    }
    /// [`World::audio`]; default: the wrapped world's.
    fn audio(&mut self, first: u64, out: &mut [f32]) -> Result<(), WorldError> {
        self.wrapped_mut().audio(first, out)
    }
    /// [`World::camera_size`]; default: the wrapped world's.
    fn camera_size(&self) -> (u32, u32) {
        self.wrapped().camera_size()
    }
    /// [`World::camera_period`]; default: the wrapped world's.
    fn camera_period(&self) -> Duration {
        self.wrapped().camera_period()
    }
    /// [`World::camera`]; default: the wrapped world's.
    fn camera(&mut self, index: u64, t: Timestamp, rgb: &mut [u8]) -> Result<(), WorldError> {
        self.wrapped_mut().camera(index, t, rgb)
    }
    /// [`World::arm_state`]; default: the wrapped world's.
    fn arm_state(&mut self, t: Timestamp) -> Option<ArmState> {
        self.wrapped_mut().arm_state(t)
    }
    /// [`World::command`]; default: the wrapped world's.
    fn command(&mut self, cmd: &TwistCommand) {
        self.wrapped_mut().command(cmd)
    }
    /// [`World::tick_work`]; default: the wrapped world's.
    fn tick_work(&mut self, index: u64, deadline: Timestamp, ran_pipeline: bool) -> Duration {
        self.wrapped_mut().tick_work(index, deadline, ran_pipeline)
    }
    /// [`World::telemetry`]; default: the wrapped world's.
    fn telemetry(&mut self, t: &Telemetry) {
        self.wrapped_mut().telemetry(t)
    }
    /// [`World::tick_output`]; default: the wrapped world's.
    fn tick_output(&mut self, tick: &TickView<'_>) {
        self.wrapped_mut().tick_output(tick)
    }
    /// [`World::finished`]; default: the wrapped world's.
    fn finished(&self) -> bool {
        self.wrapped().finished()
    }
    /// [`World::replace_chunk`]; default: the wrapped world's.
    fn replace_chunk(&mut self, index: u64, chunk: &mut [f32]) {
        self.wrapped_mut().replace_chunk(index, chunk)
    }
}

/// Every [`WorldWrapper`] is a [`World`]: each call goes to the wrapper's method of the same name.
impl<T: WorldWrapper> World for T {
    fn audio_rate(&self) -> u32 {
        WorldWrapper::audio_rate(self)
    }
    fn audio(&mut self, first: u64, out: &mut [f32]) -> Result<(), WorldError> {
        WorldWrapper::audio(self, first, out)
    }
    fn camera_size(&self) -> (u32, u32) {
        WorldWrapper::camera_size(self)
    }
    fn camera_period(&self) -> Duration {
        WorldWrapper::camera_period(self)
    }
    fn camera(&mut self, index: u64, t: Timestamp, rgb: &mut [u8]) -> Result<(), WorldError> {
        WorldWrapper::camera(self, index, t, rgb)
    }
    fn arm_state(&mut self, t: Timestamp) -> Option<ArmState> {
        WorldWrapper::arm_state(self, t)
    }
    fn command(&mut self, cmd: &TwistCommand) {
        WorldWrapper::command(self, cmd)
    }
    fn tick_work(&mut self, index: u64, deadline: Timestamp, ran_pipeline: bool) -> Duration {
        WorldWrapper::tick_work(self, index, deadline, ran_pipeline)
    }
    fn telemetry(&mut self, t: &Telemetry) {
        WorldWrapper::telemetry(self, t)
    }
    fn tick_output(&mut self, tick: &TickView<'_>) {
        WorldWrapper::tick_output(self, tick)
    }
    fn finished(&self) -> bool {
        WorldWrapper::finished(self)
    }
    fn replace_chunk(&mut self, index: u64, chunk: &mut [f32]) {
        WorldWrapper::replace_chunk(self, index, chunk)
    }
}

/// A borrowed world is the world itself: every call forwarded. (A `World for &mut W` impl of its
/// own would overlap the blanket impl above, as a downstream crate may make `&mut` of its own type
/// a [`WorldWrapper`].)
impl<W: World + ?Sized> WorldWrapper for &mut W {
    type Inner = W;
    fn wrapped(&self) -> &W {
        self
    }
    fn wrapped_mut(&mut self) -> &mut W {
        self
    }
}

/// One tick that ran the models, as [`World::tick_output`] sees it.
#[derive(Debug, Clone, Copy)]
pub struct TickView<'a> {
    /// Deadline index.
    pub index: u64,
    /// The deadline.
    pub deadline: Timestamp,
    /// Filterbank frames the front end had produced when the window was read: the window
    /// holds frames `frames_written - T_in .. frames_written`, and the predicted spectrogram is
    /// of frames `frames_written .. frames_written + T_out`.
    pub frames_written: u64,
    /// The models' outputs (the chunk is `output.actions`).
    pub output: &'a TickOutput,
}

// ---------------------------------------------------------------------------------------------
// The default world

/// A rigid tool that follows the commanded twist exactly: position and orientation integrate
/// the last command from its time on (no latency, no limits beyond the streamer's).
#[derive(Debug, Clone, PartialEq)]
pub struct KinematicArm {
    position: [f64; 3],
    orientation: [f64; 4],
    /// The command in force (in the base frame) and its start time.
    twist_base: [f64; 6],
    since: Option<Timestamp>,
    seq: u64,
}

impl KinematicArm {
    /// At rest at `position` (base frame, m) with `orientation` (`[x, y, z, w]`).
    pub fn new(position: [f64; 3], orientation: [f64; 4]) -> Self {
        Self {
            position,
            orientation,
            twist_base: [0.0; 6],
            since: None,
            seq: 0,
        }
    }

    /// Tool position (base frame, m) as last integrated.
    pub fn position(&self) -> [f64; 3] {
        self.position
    }

    /// Tool orientation `[x, y, z, w]` as last integrated.
    pub fn orientation(&self) -> [f64; 4] {
        self.orientation
    }

    /// Integrates the twist in force up to `t`.
    pub fn advance_to(&mut self, t: Timestamp) {
        let Some(t0) = self.since else {
            self.since = Some(t);
            return;
        };
        let dt = t.since(t0) as f64 * 1e-9;
        if dt <= 0.0 {
            return;
        }
        let tw = self.twist_base;
        for (p, v) in self.position.iter_mut().zip(&tw[..3]) {
            *p += v * dt;
        }
        let w = [tw[3], tw[4], tw[5]];
        if w.iter().any(|x| *x != 0.0) {
            self.orientation = geom::integrate_orientation(self.orientation, w, dt);
        }
        self.since = Some(t);
    }

    /// Applies `cmd` from its timestamp on (integrating the previous one up to it).
    pub fn apply(&mut self, cmd: &TwistCommand) {
        let t = Timestamp(cmd.header.timestamp_ns);
        self.advance_to(t);
        let (v, w) = match cmd.frame() {
            Some(Frame::Tool) => (
                geom::rotate(self.orientation, cmd.linear),
                geom::rotate(self.orientation, cmd.angular),
            ),
            _ => (cmd.linear, cmd.angular),
        };
        self.twist_base = [v[0], v[1], v[2], w[0], w[1], w[2]];
    }

    /// The state at `t` (integrated up to it), as the arm driver would publish it.
    pub fn state_at(&mut self, t: Timestamp) -> ArmState {
        self.advance_to(t);
        let tw = self.twist_base;
        let s = ArmState {
            header: MsgHeader::new(MessageKind::ArmState, t, self.seq),
            position: self.position,
            orientation: self.orientation,
            twist_linear: [tw[0], tw[1], tw[2]],
            twist_angular: [tw[3], tw[4], tw[5]],
            mode: ArmMode::Velocity as u32,
            fault_flags: 0,
        };
        self.seq += 1;
        s
    }
}

/// The daemon's own sensors in virtual time: the configured WAV file as the microphone (looped
/// if `audio.looped`, else silence after its end), the synthetic camera at `camera.fps`, and a
/// [`KinematicArm`] starting at `virtual.arm_initial_*`. Every tick's simulated work is
/// `virtual.tick_work_ms` when the models ran (0 otherwise), unless [`inject_work`] says
/// otherwise for that tick.
///
/// [`inject_work`]: DefaultWorld::inject_work
#[derive(Debug, Clone)]
pub struct DefaultWorld {
    samples: Arc<[f32]>,
    rate: u32,
    looped: bool,
    width: u32,
    height: u32,
    camera_period: Duration,
    arm: KinematicArm,
    tick_work: Duration,
    injected: BTreeMap<u64, Duration>,
}

impl DefaultWorld {
    /// From the configuration (reads the WAV file).
    pub fn from_config(cfg: &DaemonConfig) -> Result<Self, VirtualTimeError> {
        let path = match &cfg.audio_input {
            AudioInput::Wav(p) => p,
            AudioInput::Ipc { .. } | AudioInput::Device(_) => {
                return Err(SetupError::Audio(awm_audio::AudioError::Config {
                    what: "audio.source",
                    why: "the default virtual-time world plays audio.wav; \"ipc\" and \"device\" \
                          have no file"
                        .into(),
                })
                .into());
            }
        };
        let wav = read_wav(path, cfg.audio.channel).map_err(SetupError::Audio)?;
        let v = &cfg.virtual_time;
        Ok(Self {
            samples: wav.samples.into(),
            rate: wav.sample_rate,
            looped: cfg.audio.looped,
            width: cfg.camera.width,
            height: cfg.camera.height,
            camera_period: Duration::from_secs_f64(1.0 / cfg.camera.fps),
            arm: KinematicArm::new(v.arm_initial_position, v.arm_initial_orientation),
            tick_work: Duration::from_secs_f64(v.tick_work_ms * 1e-3),
            injected: BTreeMap::new(),
        })
    }

    /// Makes the tick with deadline index `index` take `work` of virtual time (an overrun when
    /// longer than the period), whatever it does.
    pub fn inject_work(&mut self, index: u64, work: Duration) -> &mut Self {
        self.injected.insert(index, work);
        self
    }

    /// The arm.
    pub fn arm(&self) -> &KinematicArm {
        &self.arm
    }
}

impl World for DefaultWorld {
    fn audio_rate(&self) -> u32 {
        self.rate
    }

    fn audio(&mut self, first: u64, out: &mut [f32]) -> Result<(), WorldError> {
        let n = self.samples.len() as u64;
        for (i, o) in out.iter_mut().enumerate() {
            let idx = first + i as u64;
            *o = if self.looped {
                self.samples[(idx % n) as usize]
            } else {
                self.samples.get(idx as usize).copied().unwrap_or(0.0)
            };
        }
        Ok(())
    }

    fn camera_size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    fn camera_period(&self) -> Duration {
        self.camera_period
    }

    fn camera(&mut self, index: u64, _t: Timestamp, rgb: &mut [u8]) -> Result<(), WorldError> {
        render(index, self.width, self.height, rgb)
            .map_err(|e| WorldError(format!("synthetic camera: {e}")))
    }

    fn arm_state(&mut self, t: Timestamp) -> Option<ArmState> {
        Some(self.arm.state_at(t))
    }

    fn command(&mut self, cmd: &TwistCommand) {
        self.arm.apply(cmd);
    }

    fn tick_work(&mut self, index: u64, _deadline: Timestamp, ran_pipeline: bool) -> Duration {
        match self.injected.get(&index) {
            Some(w) => *w,
            None if ran_pipeline => self.tick_work,
            None => Duration::ZERO,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The run

/// The most simulated work one tick may take (longer values are cut to it): a day.
pub const MAX_TICK_WORK_NS: u64 = 86_400 * 1_000_000_000;

/// Options of one virtual run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VirtualOptions {
    /// Loop ticks to serve (wakes; the ticks while the window fills count).
    pub ticks: u64,
    /// Seed of the models' noise; `None` = `pipeline.seed` of the configuration.
    pub seed: Option<u64>,
    /// Virtual time of the start (the first audio sample, camera frame 0); the first tick is
    /// one period later, the first streamer cycle one streamer period later.
    pub start: Timestamp,
}

impl VirtualOptions {
    /// `ticks` ticks from virtual time 0 with the configured seed.
    pub fn ticks(ticks: u64) -> Self {
        Self {
            ticks,
            seed: None,
            start: Timestamp(0),
        }
    }
}

/// One tick of a virtual run (all virtual times; deterministic).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TickRecord {
    /// Deadline index: `deadline = start + index·period`.
    pub index: u64,
    /// The deadline.
    pub deadline: Timestamp,
    /// Deadlines skipped before it (the previous tick overran).
    pub missed: u64,
    /// What it did.
    pub outcome: TickOutcome,
    /// Observation time of its chunk (zero without one).
    pub obs: Timestamp,
    /// When its chunk reached the streamer (deadline + simulated work).
    pub end: Timestamp,
}

/// One streamer cycle of a virtual run beyond its command (deterministic).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleRecord {
    /// The loop owed the streamer a chunk (overrun or skipped tick).
    pub late: bool,
    /// Target scale of the overrun policy.
    pub scale: f64,
    /// Deadline of the chunk taken in this cycle, if one arrived.
    pub chunk_deadline: Option<Timestamp>,
}

/// What a virtual run did.
#[derive(Debug, Clone, PartialEq)]
pub struct VirtualReport {
    /// Seed of the models' noise.
    pub seed: u64,
    /// Every tick, in order.
    pub ticks: Vec<TickRecord>,
    /// Every published command, in order (what [`World::command`] got).
    pub commands: Vec<TwistCommand>,
    /// Per command: the overrun state and the chunk handoff.
    pub cycles: Vec<CycleRecord>,
    /// Every tick's telemetry (stage durations are wall-clock).
    pub telemetry: Vec<Telemetry>,
    /// Deadlines skipped in total.
    pub missed: u64,
    /// Chunks the streamer rejected.
    pub chunks_rejected: u64,
    /// Virtual time at the end (the last streamer cycle).
    pub end: Timestamp,
    /// Wall-clock time the run took (informational).
    pub wall: Duration,
}

impl VirtualReport {
    /// Ticks with the given outcome.
    pub fn count(&self, outcome: TickOutcome) -> usize {
        self.ticks.iter().filter(|t| t.outcome == outcome).count()
    }
}

struct VirtualOut<'a, W: World + ?Sized> {
    world: &'a mut W,
    commands: &'a mut Vec<TwistCommand>,
    telemetry: &'a mut Vec<Telemetry>,
}

impl<W: World + ?Sized> Outputs for VirtualOut<'_, W> {
    fn twist(&mut self, cmd: &TwistCommand) {
        self.world.command(cmd);
        self.commands.push(*cmd);
    }
    fn telemetry(&mut self, t: &Telemetry) {
        self.world.telemetry(t);
        self.telemetry.push(*t);
    }
}

/// Runs virtual episodes on one loaded set of models: [`VirtualRunner::new`] loads and warms up
/// the pipeline once, each [`VirtualRunner::run`] starts from a fresh front end, camera
/// handoff, streamer and clock, with the noise generator restarted — so every run is
/// bit-identical to a run on a freshly loaded pipeline with the same seed.
#[derive(Debug)]
pub struct VirtualRunner {
    cfg: DaemonConfig,
    sensors: SensorSpec,
    core: TickCore,
}

impl VirtualRunner {
    /// Loads the models of `cfg`.
    pub fn new(cfg: &DaemonConfig) -> Result<Self, VirtualTimeError> {
        if cfg.control.mode != crate::config::ControlMode::Policy {
            return Err(VirtualTimeError::Options(format!(
                "{}: control.mode = \"{}\": virtual time runs the policy; teleoperation needs \
                 awmd's real-time loop and a device",
                cfg.source.display(),
                cfg.control.mode
            )));
        }
        if cfg.control.trigger != crate::config::Trigger::Period {
            tracing::warn!(
                "control.trigger = {:?} applies to awmd's real-time loop only: virtual time \
                 ticks on the {} ms period grid",
                cfg.control.trigger,
                cfg.control.period_ms
            );
        }
        let sensors = SensorSpec::from_bundle(cfg)?;
        let image_len = camera_chain(&sensors)?.image_len;
        let core = TickCore::load(
            cfg,
            cfg.audio.window_frames,
            sensors.fbank.n_mels,
            image_len,
        )?;
        Ok(Self {
            cfg: cfg.clone(),
            sensors,
            core,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &DaemonConfig {
        &self.cfg
    }

    /// One run of `opts.ticks` ticks against `world`.
    pub fn run<W: World + ?Sized>(
        &mut self,
        world: &mut W,
        opts: &VirtualOptions,
    ) -> Result<VirtualReport, VirtualTimeError> {
        let wall0 = Instant::now();
        let cfg = &self.cfg;
        let seed = opts.seed.unwrap_or(cfg.pipeline.seed);
        self.core.reset(seed);
        let rate = World::audio_rate(&*world);
        let AudioChain {
            ring: mut ring_tx,
            mut worker,
            window,
        } = audio_chain(cfg, &self.sensors, rate, "virtual-time world audio")?;
        let CameraChain {
            mut pre,
            tx: mut cam_tx,
            rx: mut cam_rx,
            mut tensor,
            ..
        } = camera_chain(&self.sensors)?;
        let (cam_w, cam_h) = World::camera_size(&*world);
        let cam_period_ns =
            u64::try_from(World::camera_period(&*world).as_nanos()).unwrap_or(u64::MAX);
        if cam_period_ns == 0 {
            return Err(VirtualTimeError::Options(
                "World::camera_period() is zero".into(),
            ));
        }
        if cam_w == 0 || cam_h == 0 || cam_w > 8192 || cam_h > 8192 {
            return Err(VirtualTimeError::Options(format!(
                "World::camera_size() {cam_w}×{cam_h}: must be 1..=8192 each"
            )));
        }
        let mut rgb = vec![0u8; cam_w as usize * cam_h as usize * 3];
        let mut side = StreamSide::new(cfg)?;
        let slot = ChunkSlot::new(MAX_CHUNK);
        // The chunk handed to the streamer (the models', or the world's replacement).
        let mut chunk = Vec::with_capacity(MAX_CHUNK);
        let (mut rep_tx, mut rep_rx) = rtlog::channel::<TickReport>(64);

        let start = opts.start;
        let clock = VirtualClock::new(start);
        let period = Duration::from_millis(cfg.control.period_ms);
        let period_ns = cfg.control.period_ms * 1_000_000;
        let stream_period = Duration::from_nanos((1e9 / cfg.command.rate_hz).round() as u64);
        let mut loop_waker = Periodic::starting_at(&clock, start, period, Duration::ZERO)?;
        let mut stream_waker = Periodic::starting_at(&clock, start, stream_period, Duration::ZERO)?;

        let block = (rate / 100).max(1) as u64;
        let mut audio_buf = vec![0.0f32; block as usize];
        let mut blocks_pushed: u64 = 0;
        let mut next_frame: u64 = 0;

        let n = usize::try_from(opts.ticks).unwrap_or(usize::MAX);
        let mut report = VirtualReport {
            seed,
            ticks: Vec::with_capacity(n.min(1 << 20)),
            commands: Vec::new(),
            cycles: Vec::new(),
            telemetry: Vec::new(),
            missed: 0,
            chunks_rejected: 0,
            end: start,
            wall: Duration::ZERO,
        };
        // The loop is busy until `free_at`; its chunk (if any) is handed over then.
        let mut free_at = start;
        let mut pending: Option<(Timestamp, Timestamp, Timestamp)> = None; // (ready, obs, deadline)
        let stopwatch = MonotonicClock;
        let mut done: u64 = 0;
        loop {
            // The loop's next deadline: the first not before `free_at` (what the waker skips to).
            let mut next_tick = loop_waker.next_deadline();
            if free_at > next_tick {
                let skip = (free_at.0 - next_tick.0).div_ceil(period_ns);
                next_tick = next_tick.add_nanos(skip * period_ns);
            }
            // Streamer cycles strictly before it.
            while stream_waker.next_deadline() < next_tick {
                let c = stream_waker.next_deadline();
                if let Some((ready, obs, deadline)) = pending
                    && ready <= c
                {
                    slot.write(&chunk, obs, deadline);
                    pending = None;
                }
                let wake = stream_waker.wait();
                if let Some(s) = world.arm_state(wake.deadline) {
                    side.core.on_arm_state(&s);
                    self.core.observe_arm(s.header.timestamp(), s.position);
                }
                let out = side.cycle(
                    wake.deadline,
                    &slot,
                    &mut rep_rx,
                    &stopwatch,
                    &mut VirtualOut {
                        world: &mut *world,
                        commands: &mut report.commands,
                        telemetry: &mut report.telemetry,
                    },
                );
                report.cycles.push(CycleRecord {
                    late: out.late,
                    scale: out.scale,
                    chunk_deadline: match out.chunk {
                        ChunkEvent::Accepted(m)
                        | ChunkEvent::Rejected(m, _)
                        | ChunkEvent::Stale(m) => Some(m.deadline),
                        ChunkEvent::None => None,
                    },
                });
                report.end = wake.deadline;
            }
            if done >= opts.ticks || World::finished(&*world) {
                break;
            }
            // Its ready time is `free_at` ≤ `next_tick`: handed over before the loop wakes again.
            if let Some((_, obs, deadline)) = pending.take() {
                slot.write(&chunk, obs, deadline);
            }
            WaitClock::wait_until(&clock, free_at);
            // Sensors up to the deadline: audio blocks whose last sample is due, then the
            // newest camera frame.
            let t_audio = MonotonicClock::now();
            loop {
                let end_sample = (blocks_pushed + 1) * block;
                let due = start.add_nanos(
                    u64::try_from(u128::from(end_sample) * 1_000_000_000 / u128::from(rate))
                        .unwrap_or(u64::MAX),
                );
                if due > next_tick {
                    break;
                }
                let first = blocks_pushed * block;
                world.audio(first, &mut audio_buf)?;
                let stamp = start.add_nanos(
                    u64::try_from(u128::from(first) * 1_000_000_000 / u128::from(rate))
                        .unwrap_or(u64::MAX),
                );
                ring_tx.push(&audio_buf, stamp);
                worker.poll();
                blocks_pushed += 1;
            }
            let audio_ns = MonotonicClock::now().since(t_audio).max(1);
            let frame = (next_tick.0 - start.0) / cam_period_ns;
            if frame >= next_frame {
                let t = start.add_nanos(frame * cam_period_ns);
                world.camera(frame, t, &mut rgb)?;
                let meta = FrameMeta {
                    ts: t,
                    seq: frame,
                    width: cam_w,
                    height: cam_h,
                };
                publish_frame(&mut pre, &mut tensor, &mut cam_tx, &rgb, meta)
                    .map_err(|source| VirtualTimeError::Camera { t_ns: t.0, source })?;
                next_frame = frame + 1;
            }
            // The tick.
            let wake = loop_waker.wait();
            if wake.deadline != next_tick {
                return Err(VirtualTimeError::Options(format!(
                    "internal: the waker served {} ns, the schedule expected {} ns",
                    wake.deadline.0, next_tick.0
                )));
            }
            let mut chunk_obs = None;
            let mut r =
                self.core
                    .tick(&wake, &window, &mut cam_rx, &clock, &stopwatch, |_, obs| {
                        chunk_obs = Some(obs)
                    });
            r.stage_ns[awm_ipc::stage::AUDIO] = audio_ns;
            let work = world.tick_work(wake.index, wake.deadline, r.outcome.ran_pipeline());
            if r.outcome.ran_pipeline() {
                world.tick_output(&TickView {
                    index: wake.index,
                    deadline: wake.deadline,
                    frames_written: window.frames_written(),
                    output: self.core.output(),
                });
            }
            // At most a day of simulated work per tick (keeps every sum far from overflow).
            let work_ns = u64::try_from(work.as_nanos())
                .unwrap_or(u64::MAX)
                .min(MAX_TICK_WORK_NS);
            r.end = wake.woke.add_nanos(work_ns);
            free_at = r.end;
            if let Some(obs) = chunk_obs {
                chunk.clear();
                chunk.extend_from_slice(self.core.chunk());
                world.replace_chunk(wake.index, &mut chunk);
                pending = Some((r.end, obs, wake.deadline));
            }
            report.missed += wake.missed;
            report.ticks.push(TickRecord {
                index: r.index,
                deadline: r.deadline,
                missed: r.missed,
                outcome: r.outcome,
                obs: r.obs,
                end: r.end,
            });
            rep_tx.push(r);
            done += 1;
        }
        report.chunks_rejected = side.core.stats().chunks_rejected;
        report.wall = wall0.elapsed();
        Ok(report)
    }
}

/// Loads the models of `cfg` and runs `opts` against `world` (one-shot [`VirtualRunner`]).
pub fn run_virtual<W: World + ?Sized>(
    cfg: &DaemonConfig,
    world: &mut W,
    opts: &VirtualOptions,
) -> Result<VirtualReport, VirtualTimeError> {
    VirtualRunner::new(cfg)?.run(world, opts)
}

// ---------------------------------------------------------------------------------------------
// Recording

/// Format of a command recording (`awmd --virtual-time --record FILE`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RecordFormat {
    /// One JSON object per line:
    /// `{"seq":0,"t_ns":25000000,"frame":"tool","linear":[vx,vy,vz],"angular":[wx,wy,wz]}`.
    /// Numbers are the shortest decimal that parses back to the same `f64` with a correctly
    /// rounding parser (Rust's `str::parse`, Python's `float`/`json`; serde_json needs its
    /// `float_roundtrip` feature), so the file is bit-exact.
    JsonLines,
    /// The `TwistCommand` wire layout (80 bytes per command, little-endian): `schema_version`
    /// u32, `kind` u32, `timestamp_ns` u64, `sequence` u64, `linear` 3×f64, `angular` 3×f64,
    /// `frame` u32, `reserved` u32 — the same bytes as the iceoryx2 payload on x86-64/aarch64.
    Binary,
}

impl std::str::FromStr for RecordFormat {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "jsonl" | "json" => Ok(Self::JsonLines),
            "bin" | "binary" => Ok(Self::Binary),
            _ => Err(format!("{s:?}: expected jsonl or bin")),
        }
    }
}

fn json_f64(v: f64) -> String {
    if v.is_finite() {
        format!("{v:?}")
    } else {
        "null".into()
    }
}

/// Writes `cmds` to `out` in `format`.
pub fn write_commands(
    out: &mut dyn Write,
    format: RecordFormat,
    cmds: &[TwistCommand],
) -> std::io::Result<()> {
    for c in cmds {
        match format {
            RecordFormat::JsonLines => {
                let frame = match c.frame() {
                    Some(Frame::Tool) => "tool",
                    Some(Frame::Base) => "base",
                    None => "unknown",
                };
                let l = c.linear.map(json_f64);
                let a = c.angular.map(json_f64);
                writeln!(
                    out,
                    "{{\"seq\":{},\"t_ns\":{},\"frame\":\"{frame}\",\"linear\":[{},{},{}],\"angular\":[{},{},{}]}}",
                    c.header.sequence, c.header.timestamp_ns, l[0], l[1], l[2], a[0], a[1], a[2]
                )?;
            }
            RecordFormat::Binary => {
                let mut b = [0u8; 80];
                b[0..4].copy_from_slice(&c.header.schema_version.to_le_bytes());
                b[4..8].copy_from_slice(&c.header.kind.to_le_bytes());
                b[8..16].copy_from_slice(&c.header.timestamp_ns.to_le_bytes());
                b[16..24].copy_from_slice(&c.header.sequence.to_le_bytes());
                for (i, v) in c.linear.iter().chain(&c.angular).enumerate() {
                    b[24 + 8 * i..32 + 8 * i].copy_from_slice(&v.to_le_bytes());
                }
                b[72..76].copy_from_slice(&c.frame.to_le_bytes());
                b[76..80].copy_from_slice(&c.reserved.to_le_bytes());
                out.write_all(&b)?;
            }
        }
    }
    out.flush()
}

/// Writes `cmds` to the file `path` (created or truncated).
pub fn record_to_file(
    path: &Path,
    format: RecordFormat,
    cmds: &[TwistCommand],
) -> std::io::Result<()> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    write_commands(&mut f, format, cmds)
}
