//! The microphone signal at 44.1 kHz, synthesised sample by sample from the physics' event log.
//!
//! Per sample `n` (all state is per sample, so any chunking of a request gives the same samples):
//!
//! 1. events with `sample <= n` are applied: `FlowStart` / `FlowStop` switch the flow (and the
//!    level track, the same exact one as the physics'), `Press` / `Release` start a click;
//! 2. the flow envelope `e` moves towards 1 (water running) or 0 with the attack / decay time
//!    constants (one pole);
//! 3. `flow = e · g_flow · BP(noise)`: white noise through a band-pass (RBJ biquad, centre
//!    `flow_noise_center_hz`, `flow_noise_q`), scaled to `flow_noise_rms`;
//! 4. the air column above the water is a quarter-wave resonator:
//!    `f0 = c / (4 · (H · (1 − level) + end_correction · r))`; its phase advances by `f0 / 44100`
//!    per sample (continuous across calls) and
//!    `res = e · A · (1 + wobble) · (sin φ + h3 · sin 3φ + h5 · sin 5φ)` (odd harmonics, each faded
//!    out between 0.40 and 0.45 × 44.1 kHz);
//! 5. a click on every press (2.6 kHz) and release (1.9 kHz): a damped sinusoid (τ = 3 ms) plus a
//!    noise burst (τ = 0.8 ms), 25 ms long;
//! 6. background white noise of `background_rms`;
//! 7. the sum times the episode's gain, clamped to [-1, 1].

use crate::config::{AudioConfig, EpisodeParams, SAMPLE_RATE};
use crate::physics::{Event, EventKind, LevelTrack};
use crate::rng::SplitMix64;
use crate::variants::{self, Profile};

const FS: f64 = SAMPLE_RATE as f64;
const CLICK_LEN: u32 = SAMPLE_RATE / 40;
const CLICK_TONE_TAU_S: f64 = 0.003;
const CLICK_NOISE_TAU_S: f64 = 0.0008;
const PRESS_CLICK_HZ: f64 = 2600.0;
const RELEASE_CLICK_HZ: f64 = 1900.0;
const WOBBLE_HZ: f64 = 4.0;
/// RMS of a value uniform in [-1, 1).
const UNIFORM_RMS: f64 = 0.577_350_269_189_625_8;

/// The fundamental of the air column above the water, Hz: for the cylinder
/// `c / (4 · (H · (1 − level) + e · r))`; for a bottle with a neck the quarter wave of the neck
/// while the surface is in it, the neck over its cavity below (see
/// `variants::necked_resonance`).
pub fn resonance_hz(audio: &AudioConfig, params: &EpisodeParams, level: f64) -> f64 {
    if !params.shape.is_cylinder() {
        return variants::shaped_resonance_hz(audio, params, level);
    }
    let air = params.bottle_height_m * (1.0 - level.clamp(0.0, 1.0))
        + audio.end_correction * params.bottle_radius_m;
    audio.speed_of_sound_m_s / (4.0 * air.max(1e-4))
}

/// The resonance of a shaped bottle, per sample: its profile, its neck and the last solution.
#[derive(Debug, Clone)]
struct ShapedPitch {
    profile: Profile,
    neck: Option<(f64, f64)>,
    volume: f64,
    guess: f64,
}

/// A biquad in transposed direct form II (f64).
#[derive(Debug, Clone)]
struct Biquad {
    b: [f64; 3],
    a: [f64; 2],
    z: [f64; 2],
}

impl Biquad {
    /// RBJ band-pass, 0 dB peak gain.
    fn band_pass(f0: f64, q: f64) -> Self {
        let w0 = 2.0 * std::f64::consts::PI * f0 / FS;
        let alpha = w0.sin() / (2.0 * q);
        let a0 = 1.0 + alpha;
        Biquad {
            b: [alpha / a0, 0.0, -alpha / a0],
            a: [-2.0 * w0.cos() / a0, (1.0 - alpha) / a0],
            z: [0.0; 2],
        }
    }

    fn process(&mut self, x: f64) -> f64 {
        let y = self.b[0] * x + self.z[0];
        self.z[0] = self.b[1] * x - self.a[0] * y + self.z[1];
        self.z[1] = self.b[2] * x - self.a[1] * y;
        y
    }

    /// Output power for unit-power white input (sum of the squared impulse response).
    fn noise_power_gain(&self) -> f64 {
        let mut f = Biquad {
            z: [0.0; 2],
            ..self.clone()
        };
        let mut sum = 0.0;
        for i in 0..(SAMPLE_RATE as usize) {
            let y = f.process(if i == 0 { 1.0 } else { 0.0 });
            sum += y * y;
        }
        sum
    }
}

#[derive(Debug, Clone, Copy)]
struct Click {
    age: u32,
    hz: f64,
}

/// The synthesiser's state; owned by [`crate::Scene`].
#[derive(Debug, Clone)]
pub(crate) struct AudioSynth {
    n: u64,
    cursor: usize,
    level: LevelTrack,
    flowing: bool,
    rng: SplitMix64,
    band: Biquad,
    flow_gain: f64,
    env: f64,
    attack: f64,
    decay: f64,
    wobble: f64,
    wobble_coef: f64,
    wobble_scale: f64,
    wobble_depth: f64,
    phase: f64,
    click: Option<Click>,
    click_amp: f64,
    res_amp: f64,
    harmonics: [f64; 2],
    bg: f64,
    gain: f64,
    height: f64,
    air_extra: f64,
    c: f64,
    end_correction: f64,
    radius: f64,
    /// `None`: the cylinder (the original formula).
    shaped: Option<ShapedPitch>,
    /// The flow noise follows the flow rate (a varying law only).
    varying_flow: bool,
}

impl AudioSynth {
    pub(crate) fn new(
        cfg: &AudioConfig,
        params: &EpisodeParams,
        level: LevelTrack,
        noise_seed: u64,
    ) -> Self {
        let band = Biquad::band_pass(cfg.flow_noise_center_hz, cfg.flow_noise_q);
        let flow_gain = cfg.flow_noise_rms / (band.noise_power_gain().sqrt() * UNIFORM_RMS);
        let wobble_coef = 1.0 - (-2.0 * std::f64::consts::PI * WOBBLE_HZ / FS).exp();
        // Stationary RMS of a one-pole low-pass driven by uniform noise: σ · sqrt(a / (2 − a)).
        let wobble_rms = UNIFORM_RMS * (wobble_coef / (2.0 - wobble_coef)).sqrt();
        AudioSynth {
            n: 0,
            cursor: 0,
            level,
            flowing: false,
            rng: SplitMix64::new(noise_seed),
            band,
            flow_gain,
            env: 0.0,
            attack: 1.0 - (-1.0 / (cfg.flow_attack_s * FS)).exp(),
            decay: 1.0 - (-1.0 / (cfg.flow_decay_s * FS)).exp(),
            wobble: 0.0,
            wobble_coef,
            wobble_scale: 1.0 / wobble_rms,
            wobble_depth: cfg.resonance_wobble,
            phase: 0.0,
            click: None,
            click_amp: cfg.click_amplitude,
            res_amp: cfg.resonance_amplitude,
            harmonics: cfg.harmonics,
            bg: cfg.background_rms / UNIFORM_RMS,
            gain: 10f64.powf(params.audio_gain_db / 20.0),
            height: params.bottle_height_m,
            air_extra: cfg.end_correction * params.bottle_radius_m,
            c: cfg.speed_of_sound_m_s,
            end_correction: cfg.end_correction,
            radius: params.bottle_radius_m,
            shaped: (!params.shape.is_cylinder()).then(|| {
                let profile = params
                    .shape
                    .profile(params.bottle_height_m, params.bottle_radius_m);
                ShapedPitch {
                    profile,
                    neck: profile.neck(),
                    volume: profile.volume_m3(),
                    guess: 0.0,
                }
            }),
            varying_flow: !params.flow.is_constant(),
        }
    }

    /// The next sample index to be generated.
    pub(crate) fn position(&self) -> u64 {
        self.n
    }

    /// Fills `out` with the next `out.len()` samples. The caller guarantees that every event
    /// with `sample < position() + out.len()` is in `events`.
    pub(crate) fn generate(&mut self, events: &[Event], out: &mut [f32]) {
        let fade = |hz: f64| ((0.45 * FS - hz) / (0.05 * FS)).clamp(0.0, 1.0);
        let tau = std::f64::consts::TAU;
        for o in out.iter_mut() {
            let n = self.n;
            while let Some(e) = events.get(self.cursor) {
                if e.sample > n {
                    break;
                }
                match e.kind {
                    EventKind::FlowStart => {
                        self.level.start(e.sample);
                        self.flowing = true;
                    }
                    EventKind::FlowStop => {
                        self.level.stop(e.sample);
                        self.flowing = false;
                    }
                    EventKind::Press => {
                        self.click = Some(Click {
                            age: 0,
                            hz: PRESS_CLICK_HZ,
                        })
                    }
                    EventKind::Release => {
                        self.click = Some(Click {
                            age: 0,
                            hz: RELEASE_CLICK_HZ,
                        })
                    }
                    EventKind::Overflow => {}
                }
                self.cursor += 1;
            }
            let (n_flow, n_bg) = self.rng.pair_pm1();
            let (n_wobble, n_click) = self.rng.pair_pm1();

            let target = if self.flowing { 1.0 } else { 0.0 };
            let coef = if target > self.env {
                self.attack
            } else {
                self.decay
            };
            self.env += (target - self.env) * coef;

            let mut flow = self.env * self.flow_gain * self.band.process(f64::from(n_flow));
            if self.varying_flow {
                flow *= self.level.relative_flow(n);
            }

            let level = self.level.level(n);
            let f0 = match &mut self.shaped {
                None => self.c / (4.0 * (self.height * (1.0 - level) + self.air_extra).max(1e-4)),
                Some(sp) => {
                    let h = sp
                        .profile
                        .height_of_volume(level.clamp(0.0, 1.0) * sp.volume);
                    match sp.neck {
                        Some(neck) => {
                            let (f, x) = variants::necked_resonance(
                                &sp.profile,
                                neck,
                                self.c,
                                self.end_correction,
                                h,
                                sp.guess,
                            );
                            sp.guess = x;
                            f
                        }
                        None => {
                            let air = (sp.profile.height() - h) + self.end_correction * self.radius;
                            self.c / (4.0 * air.max(1e-4))
                        }
                    }
                }
            };
            self.phase += f0 / FS;
            self.phase -= self.phase.floor();
            self.wobble += (f64::from(n_wobble) - self.wobble) * self.wobble_coef;
            let am =
                1.0 + self.wobble_depth * (0.5 * self.wobble * self.wobble_scale).clamp(-1.0, 1.0);
            let p = tau * self.phase;
            let tone = p.sin()
                + self.harmonics[0] * fade(3.0 * f0) * (3.0 * p).sin()
                + self.harmonics[1] * fade(5.0 * f0) * (5.0 * p).sin();
            let res = self.env * self.res_amp * am * fade(f0) * tone;

            let mut click = 0.0;
            if let Some(c) = &mut self.click {
                let t = f64::from(c.age) / FS;
                click = self.click_amp
                    * ((-t / CLICK_TONE_TAU_S).exp() * (tau * c.hz * t).sin()
                        + 0.6 * (-t / CLICK_NOISE_TAU_S).exp() * f64::from(n_click));
                c.age += 1;
                if c.age >= CLICK_LEN {
                    self.click = None;
                }
            }

            let bg = self.bg * f64::from(n_bg);
            *o = (self.gain * (flow + res + click + bg)).clamp(-1.0, 1.0) as f32;
            self.n += 1;
        }
    }
}
