//! [`Scene`]: the physics, the microphone and the camera of one episode, behind one steppable,
//! deterministic API (no threads, no clock: time moves only by [`Scene::step`]).

use crate::audio::{self, AudioSynth};
use crate::config::{EpisodeParams, SceneConfig};
use crate::error::WaterError;
use crate::physics::{Event, Outcome, Physics, ToolCommand, ToolPose};
use crate::render::Renderer;
use crate::rng::derive_seed;

/// One episode of the water-filling scene.
///
/// ```
/// use awm_core::Twist;
/// use awm_water::{Scene, SceneConfig, ToolCommand};
/// let mut scene = Scene::new(&SceneConfig::default(), 7).unwrap();
/// scene.step(0.025, ToolCommand::Twist(Twist::ZERO)).unwrap(); // 25 ms
/// let mut mic = vec![0.0f32; scene.audio_ready() as usize];      // 1102 or 1103 samples
/// scene.audio(&mut mic).unwrap();
/// let mut rgb = vec![0u8; 64 * 64 * 3];
/// scene.render(&mut rgb, 64, 64).unwrap();
/// ```
#[derive(Debug, Clone)]
pub struct Scene {
    cfg: SceneConfig,
    seed: u64,
    physics: Physics,
    synth: AudioSynth,
    renderer: Renderer,
}

impl Scene {
    /// The episode of `seed`: parameters drawn by [`SceneConfig::draw`], audio noise from the
    /// independent stream `derive_seed(seed, 2)`.
    pub fn new(cfg: &SceneConfig, seed: u64) -> Result<Self, WaterError> {
        let params = cfg.draw(seed)?;
        Self::with_params(cfg, params, seed)
    }

    /// An episode with given parameters (they must lie within the config's ranges); `seed`
    /// seeds the audio noise only.
    pub fn with_params(
        cfg: &SceneConfig,
        params: EpisodeParams,
        seed: u64,
    ) -> Result<Self, WaterError> {
        let physics = Physics::new(cfg, params)?;
        let synth = AudioSynth::new(
            &cfg.audio,
            &params,
            physics.initial_level_track(),
            derive_seed(seed, 2),
        );
        Ok(Scene {
            cfg: cfg.clone(),
            seed,
            physics,
            synth,
            renderer: Renderer::default(),
        })
    }

    /// Advances the physics by `dt` seconds (0 < dt ≤ 60) under `cmd`; the clock is the audio
    /// sample clock, `round(Σ dt · 44100)` samples since the start.
    pub fn step(&mut self, dt: f64, cmd: ToolCommand) -> Result<(), WaterError> {
        self.physics.step(dt, cmd)
    }

    /// Advances the physics by exactly `samples` samples (1 ≤ samples ≤ 60 s) under `cmd`.
    pub fn step_samples(&mut self, samples: u64, cmd: ToolCommand) -> Result<(), WaterError> {
        self.physics.step_samples(samples, cmd)
    }

    /// Samples simulated but not yet read with [`Scene::audio`].
    pub fn audio_ready(&self) -> u64 {
        self.physics.sample() - self.synth.position()
    }

    /// Index of the next sample [`Scene::audio`] will produce.
    pub fn audio_position(&self) -> u64 {
        self.synth.position()
    }

    /// Writes the next `out.len()` microphone samples (mono, 44.1 kHz, full scale ±1).
    /// Continuous across calls and independent of how a span is split into calls; allocates
    /// nothing. Only simulated time can be heard: `out.len()` must not exceed
    /// [`Scene::audio_ready`], else [`WaterError::AudioAhead`] (nothing is written).
    pub fn audio(&mut self, out: &mut [f32]) -> Result<(), WaterError> {
        let ready = self.audio_ready();
        if out.len() as u64 > ready {
            return Err(WaterError::AudioAhead {
                requested: out.len(),
                ready,
            });
        }
        self.synth.generate(self.physics.events(), out);
        Ok(())
    }

    /// Draws the camera image of now into `rgb` (RGB8, row-major, `width × height × 3` bytes;
    /// 8 ≤ side ≤ 4096). The level cannot be seen in it. Allocates only when the size changes.
    pub fn render(
        &mut self,
        rgb: &mut [u8],
        width: usize,
        height: usize,
    ) -> Result<(), WaterError> {
        self.renderer
            .render(&self.cfg, &self.physics, rgb, width, height)
    }

    /// The physics (read-only; the expert reads its privileged state here).
    pub fn physics(&self) -> &Physics {
        &self.physics
    }

    /// The configuration.
    pub fn config(&self) -> &SceneConfig {
        &self.cfg
    }

    /// The seed this scene was made with.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The episode parameters.
    pub fn params(&self) -> &EpisodeParams {
        self.physics.params()
    }

    /// Physics time, s.
    pub fn time_s(&self) -> f64 {
        self.physics.time_s()
    }

    /// Physics time, samples.
    pub fn sample(&self) -> u64 {
        self.physics.sample()
    }

    /// The tool pose now (what the arm state would report).
    pub fn tool_pose(&self) -> ToolPose {
        self.physics.tool_pose()
    }

    /// The button is engaged now.
    pub fn button_pressed(&self) -> bool {
        self.physics.button_pressed()
    }

    /// Water flows now.
    pub fn flowing(&self) -> bool {
        self.physics.flowing()
    }

    /// Fill level now, fraction of the volume (privileged: not observable by the policy).
    pub fn level(&self) -> f64 {
        self.physics.level()
    }

    /// The outcome so far (frozen once decided).
    pub fn outcome(&self) -> Outcome {
        self.physics.outcome()
    }

    /// The outcome is decided (success or failure); the scene keeps simulating afterwards.
    pub fn done(&self) -> bool {
        self.physics.outcome().decided()
    }

    /// Every press, release, flow start/stop and overflow so far.
    pub fn events(&self) -> &[Event] {
        self.physics.events()
    }

    /// The air column's fundamental now, Hz (privileged).
    pub fn resonance_hz(&self) -> f64 {
        audio::resonance_hz(&self.cfg.audio, self.params(), self.level())
    }
}
