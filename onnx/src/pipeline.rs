//! The per-tick pipeline: encoder → world-model integration → decoder → image encoder →
//! policy_obs → policy integration → action chunk.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::contract::{Contract, GraphMeta};
use crate::engine::{EngineConfig, GraphSession, Runtime};
use crate::error::{GraphId, OnnxError, TickError};
use crate::flow::{FlowScratch, Integrator, integrate};
use crate::manifest::{Integrity, Manifest};
use crate::noise::{Noise, NoiseMode};

/// Pipeline configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineConfig {
    /// Engine and threads.
    pub engine: EngineConfig,
    /// Folder holding `<graph>.onnx` for the six graphs.
    pub model_dir: PathBuf,
    /// Per-graph file overrides (graph name → path; relative paths are under `model_dir`).
    pub files: BTreeMap<String, PathBuf>,
    /// World-model integration steps; default `awm.default_steps` of `world_model_field`.
    pub world_steps: Option<u32>,
    /// Policy integration steps; default `awm.default_steps` of `policy_field`.
    pub policy_steps: Option<u32>,
    /// World-model integration scheme.
    pub world_integrator: Integrator,
    /// Policy integration scheme.
    pub policy_integrator: Integrator,
    /// Seed of the noise generator.
    pub seed: u64,
    /// The world model's initial noise per tick.
    pub world_noise: NoiseMode,
    /// The policy's initial noise per tick.
    pub policy_noise: NoiseMode,
    /// Action chunks drawn per tick (1..=[`MAX_POLICY_SAMPLES`], default 1), each from its own
    /// fresh noise through the same observation; the tick's chunk is their element-wise median
    /// (per step and axis). More than one needs `policy_noise = "fresh"`.
    pub policy_samples: u32,
    /// Steps of the previous tick's chunk that the new chunk keeps (0..[`MAX_POLICY_PREFIX`],
    /// default 0: off). With `d > 0` the policy integration inpaints the first `d` steps of the
    /// new chunk with the previous chunk's next `d` steps ([`Pipeline::set_policy_prefix`]):
    /// at every field evaluation those entries of `x_t` lie on the straight path from their
    /// noise to the kept actions, and the result holds them exactly, so the network fills in
    /// the rest of the chunk consistent with what the arm is already doing (a real-time-chunking
    /// style prefix). Off, every chunk is drawn afresh.
    pub policy_prefix_steps: u32,
    /// Whether a tick runs the audio decoder on the predicted latents (default true). The
    /// decoded spectrogram ([`TickOutput::predicted_spec`]) is for people and recordings: no
    /// graph after it reads it (`policy_obs` takes the latents), so turning it off changes no
    /// action and saves one graph run per tick. Off, the tick leaves `predicted_spec` as it was
    /// and sets [`TickOutput::decoded`] to false. [`Pipeline::set_decode_prediction`] switches it
    /// at run time.
    pub decode_prediction: bool,
    /// Whether every graph must be the one `<model_dir>/manifest.json` lists (SHA-256 and size;
    /// default [`Integrity::Manifest`]: a missing or invalid manifest refuses the bundle).
    /// [`Integrity::Unchecked`] is for development; the daemon logs a warning when it is used.
    pub integrity: Integrity,
}

/// The most [`PipelineConfig::policy_prefix_steps`] (the chunk's horizon must leave steps to
/// decide).
pub const MAX_POLICY_PREFIX: u32 = 8;

/// The most [`PipelineConfig::policy_samples`].
pub const MAX_POLICY_SAMPLES: u32 = 15;

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            engine: EngineConfig::default(),
            model_dir: PathBuf::from("onnx/models/realtime"),
            files: BTreeMap::new(),
            world_steps: None,
            policy_steps: None,
            world_integrator: Integrator::Euler,
            policy_integrator: Integrator::Euler,
            seed: 0,
            world_noise: NoiseMode::Fresh,
            policy_noise: NoiseMode::Fresh,
            policy_samples: 1,
            policy_prefix_steps: 0,
            decode_prediction: true,
            integrity: Integrity::Manifest,
        }
    }
}

impl PipelineConfig {
    /// The file of `graph`.
    pub fn file(&self, graph: GraphId) -> PathBuf {
        match self.files.get(graph.name()) {
            Some(p) if p.is_absolute() => p.clone(),
            Some(p) => self.model_dir.join(p),
            None => self.model_dir.join(format!("{}.onnx", graph.name())),
        }
    }
}

/// Resolved sizes of the loaded graphs (`awm.dims`, agreed by all six).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    /// Observed spectrogram frames.
    pub t_in: usize,
    /// Predicted spectrogram frames.
    pub t_out: usize,
    /// Mel bins.
    pub m: usize,
    /// Observed latent tokens.
    pub l_in: usize,
    /// Predicted latent tokens.
    pub l_out: usize,
    /// Latent channels.
    pub c: usize,
    /// Frame-condition channels.
    pub c_f: usize,
    /// Image feature width.
    pub d_img: usize,
    /// Observation-conditioning width.
    pub d_obs: usize,
    /// Action horizon.
    pub h: usize,
    /// Action dimension.
    pub a: usize,
}

/// Inputs of one tick (caller-owned, C order).
#[derive(Debug, Clone, Copy)]
pub struct TickInput<'a> {
    /// Normalised log-Mel window [1, 1, T_in, M].
    pub spec: &'a [f32],
    /// Preprocessed image [1, 3, 224, 224].
    pub image: &'a [f32],
    /// Frame-wise condition of the future tokens [1, L_out, C_f].
    pub frame_cond: &'a [f32],
}

/// Outputs of one tick (caller-owned, sized by [`Pipeline::new_output`]).
#[derive(Debug, Clone, PartialEq)]
pub struct TickOutput {
    /// Action chunk [1, H, A].
    pub actions: Vec<f32>,
    /// Current latents [1, L_in, C].
    pub current_latents: Vec<f32>,
    /// Predicted future latents [1, L_out, C].
    pub future_latents: Vec<f32>,
    /// Predicted normalised spectrogram [1, 1, T_out, M]: written only by a tick that ran the
    /// decoder ([`PipelineConfig::decode_prediction`]); see `decoded`.
    pub predicted_spec: Vec<f32>,
    /// Whether the last successful tick decoded the prediction into `predicted_spec` (false: it
    /// holds what an earlier tick wrote, or zeros).
    pub decoded: bool,
    /// Image features [1, D_img].
    pub image_features: Vec<f32>,
    /// Policy observation conditioning [1, D_obs].
    pub obs_cond: Vec<f32>,
}

/// The six sessions with the integration state, all buffers allocated at load.
#[derive(Debug)]
pub struct Pipeline {
    sessions: Vec<GraphSession>,
    dims: Dims,
    world_steps: u32,
    policy_steps: u32,
    world_integrator: Integrator,
    policy_integrator: Integrator,
    noise: Noise,
    world_noise: NoiseMode,
    policy_noise: NoiseMode,
    /// The draws of [`NoiseMode::Fixed`] (world model, policy), made at load and reseed.
    fixed_fut: Vec<f32>,
    fixed_act: Vec<f32>,
    cur: Vec<f32>,
    fut: Vec<f32>,
    spec_out: Vec<f32>,
    act: Vec<f32>,
    ctx: Vec<f32>,
    world_scratch: FlowScratch,
    policy_scratch: FlowScratch,
    /// The chunks drawn (`policy_samples × H × A`) and one element's values across them (the
    /// median's scratch; its length is [`PipelineConfig::policy_samples`]).
    samples: Vec<f32>,
    column: Vec<f32>,
    /// [`PipelineConfig::policy_prefix_steps`], the kept actions of the next tick (`H × A`,
    /// the first `prefix_len × A` in use), and their initial noise during an integration.
    prefix_steps: usize,
    prefix: Vec<f32>,
    prefix_len: usize,
    prefix_x0: Vec<f32>,
    /// `policy_obs`'s `tool_position` input index, when the graph declares it; the position
    /// given for the next tick, and whether one was given.
    obs_tool: Option<usize>,
    tool: [f32; 3],
    tool_set: bool,
    /// [`PipelineConfig::decode_prediction`], as switched at run time.
    decode: bool,
}

// Input/output indices fixed by the contract order.
const ENC_SPEC: usize = 0;
const WM_X: usize = 0;
const WM_T: usize = 1;
const WM_CTX: usize = 2;
const WM_FC: usize = 3;
const IMG_IN: usize = 0;
const OBS_CUR: usize = 0;
const OBS_FUT: usize = 1;
const OBS_IMG: usize = 2;
/// The optional `policy_obs` input (onnx/CONTRACT.md): the tool position, m, base frame.
const OBS_TOOL_NAME: &str = "tool_position";
const POL_OBS: usize = 0;
const POL_X: usize = 1;
const POL_T: usize = 2;

fn dim(meta: &GraphMeta, k: &str) -> Result<usize, OnnxError> {
    meta.dims
        .get(k)
        .map(|&v| v as usize)
        .ok_or_else(|| OnnxError::ContractMismatch {
            graph: meta.graph.clone(),
            path: String::new(),
            mismatches: vec![format!(
                "metadata awm.dims[{k}]: expected present, found missing"
            )],
        })
}

impl Pipeline {
    /// Installs the engine, loads, checks and warms up the six graphs.
    pub fn load(cfg: &PipelineConfig) -> Result<Pipeline, OnnxError> {
        if !(1..=MAX_POLICY_SAMPLES).contains(&cfg.policy_samples) {
            return Err(OnnxError::Config(format!(
                "pipeline.policy_samples = {}: must be 1..={MAX_POLICY_SAMPLES}",
                cfg.policy_samples
            )));
        }
        if cfg.policy_samples > 1 && cfg.policy_noise != NoiseMode::Fresh {
            return Err(OnnxError::Config(format!(
                "pipeline.policy_samples = {} needs policy_noise = \"fresh\" (with {:?} noise \
                 every sample is the same chunk)",
                cfg.policy_samples, cfg.policy_noise
            )));
        }
        if cfg.policy_prefix_steps > MAX_POLICY_PREFIX {
            return Err(OnnxError::Config(format!(
                "pipeline.policy_prefix_steps = {}: must be 0..={MAX_POLICY_PREFIX}",
                cfg.policy_prefix_steps
            )));
        }
        let rt = Runtime::init(&cfg.engine)?;
        let contract = Contract::embedded()?;
        let manifest = match cfg.integrity {
            Integrity::Manifest => Some(Manifest::load(&cfg.model_dir)?),
            Integrity::Unchecked => None,
        };
        let mut sessions = Vec::new();
        for g in GraphId::ALL {
            sessions.push(GraphSession::load(
                rt,
                &cfg.engine,
                &contract,
                g,
                &cfg.file(g),
                manifest.as_ref(),
            )?);
        }
        // All graphs must agree on every dimension they share.
        let mut seen: BTreeMap<&str, (i64, &str)> = BTreeMap::new();
        let mut bad = Vec::new();
        for s in &sessions {
            for (k, &v) in &s.meta().dims {
                match seen.get(k.as_str()) {
                    Some(&(w, g)) if w != v => bad.push(format!(
                        "awm.dims[{k}]: expected {w} (as in {g}), found {v} in {}",
                        s.id()
                    )),
                    Some(_) => {}
                    None => {
                        seen.insert(k, (v, s.id().name()));
                    }
                }
            }
        }
        if !bad.is_empty() {
            return Err(OnnxError::ContractMismatch {
                graph: "(all graphs)".into(),
                path: cfg.model_dir.display().to_string(),
                mismatches: bad,
            });
        }
        let m = |g: GraphId| sessions[g as usize].meta();
        let wm = m(GraphId::WorldModelField);
        let pf = m(GraphId::PolicyField);
        let dims = Dims {
            t_in: dim(m(GraphId::AudioEncoder), "T_in")?,
            m: dim(m(GraphId::AudioEncoder), "M")?,
            t_out: dim(m(GraphId::AudioDecoder), "T_out")?,
            l_in: dim(wm, "L_in")?,
            l_out: dim(wm, "L_out")?,
            c: dim(wm, "C")?,
            c_f: dim(wm, "C_f")?,
            d_img: dim(m(GraphId::ImageEncoder), "D_img")?,
            d_obs: dim(pf, "D_obs")?,
            h: dim(pf, "H")?,
            a: dim(pf, "A")?,
        };
        let world_steps = cfg.world_steps.or(wm.default_steps).unwrap_or(1).max(1);
        let policy_steps = cfg.policy_steps.or(pf.default_steps).unwrap_or(1).max(1);
        let ctx = vec![0.0; dims.l_in * dims.c];
        let mut p = Pipeline {
            dims,
            world_steps,
            policy_steps,
            world_integrator: cfg.world_integrator,
            policy_integrator: cfg.policy_integrator,
            noise: Noise::new(cfg.seed),
            world_noise: cfg.world_noise,
            policy_noise: cfg.policy_noise,
            fixed_fut: vec![0.0; dims.l_out * dims.c],
            fixed_act: vec![0.0; dims.h * dims.a],
            cur: vec![0.0; dims.l_in * dims.c],
            fut: vec![0.0; dims.l_out * dims.c],
            spec_out: vec![0.0; dims.t_out * dims.m],
            act: vec![0.0; dims.h * dims.a],
            ctx,
            world_scratch: FlowScratch::new(dims.l_out * dims.c),
            policy_scratch: FlowScratch::new(dims.h * dims.a),
            samples: vec![0.0; cfg.policy_samples as usize * dims.h * dims.a],
            column: vec![0.0; cfg.policy_samples as usize],
            prefix_steps: (cfg.policy_prefix_steps as usize).min(dims.h),
            prefix: vec![0.0; dims.h * dims.a],
            prefix_len: 0,
            prefix_x0: vec![0.0; dims.h * dims.a],
            obs_tool: sessions[GraphId::PolicyObs as usize].input_index(OBS_TOOL_NAME),
            tool: [0.0; 3],
            tool_set: false,
            decode: cfg.decode_prediction,
            sessions,
        };
        p.reseed(cfg.seed);
        Ok(p)
    }

    /// Sizes.
    pub fn dims(&self) -> Dims {
        self.dims
    }

    /// World-model steps in use.
    pub fn world_steps(&self) -> u32 {
        self.world_steps
    }

    /// Policy steps in use.
    pub fn policy_steps(&self) -> u32 {
        self.policy_steps
    }

    /// Whether ticks run the audio decoder ([`PipelineConfig::decode_prediction`]).
    pub fn decodes_prediction(&self) -> bool {
        self.decode
    }

    /// Switches the audio decoder on or off for the ticks that follow (a recording may want
    /// only some ticks decoded). Allocates nothing.
    pub fn set_decode_prediction(&mut self, on: bool) {
        self.decode = on;
    }

    /// Metadata of a graph.
    pub fn meta(&self, g: GraphId) -> &GraphMeta {
        self.sessions[g as usize].meta()
    }

    /// A graph's session (for per-graph timing).
    pub fn session_mut(&mut self, g: GraphId) -> &mut GraphSession {
        &mut self.sessions[g as usize]
    }

    /// The previous chunk (`H × A`) for the next tick's prefix
    /// ([`PipelineConfig::policy_prefix_steps`]): the new chunk's step `k` is this chunk's step
    /// `shift + k` for `k < d`, `shift` = the chunk's age in steps at the new observation (1
    /// for the previous tick of a regular loop). Steps past its horizon are not kept. Applies
    /// to the next tick only; without prefix steps configured it does nothing. Allocates nothing.
    pub fn set_policy_prefix(&mut self, chunk: &[f32], shift: usize) -> Result<(), TickError> {
        let d = self.dims;
        if chunk.len() != d.h * d.a {
            return Err(TickError::BadBuffer(GraphId::PolicyField));
        }
        let len = self.prefix_steps.min(d.h.saturating_sub(shift));
        if len > 0 {
            self.prefix[..len * d.a].copy_from_slice(&chunk[shift * d.a..(shift + len) * d.a]);
        }
        self.prefix_len = len;
        Ok(())
    }

    /// Whether `policy_obs` declares the contract's optional `tool_position` input: then every
    /// tick needs [`Pipeline::set_tool_position`] first.
    pub fn wants_tool_position(&self) -> bool {
        self.obs_tool.is_some()
    }

    /// The tool position (arm base frame, m; the newest arm state) for the next tick only, like
    /// a prefix. A tick of a graph that declares the input fails with
    /// [`TickError::MissingInput`] without one; a graph without the input ignores it.
    pub fn set_tool_position(&mut self, position: [f32; 3]) {
        self.tool = position;
        self.tool_set = true;
    }

    /// Restarts the noise sequence (and redraws the [`NoiseMode::Fixed`] noise from it: world
    /// model first, then policy, so with both fixed a run's noise is that of its first tick
    /// with both fresh).
    pub fn reseed(&mut self, seed: u64) {
        self.noise = Noise::new(seed);
        if self.world_noise == NoiseMode::Fixed || self.policy_noise == NoiseMode::Fixed {
            let mut n = self.noise.clone();
            n.fill_normal(&mut self.fixed_fut);
            n.fill_normal(&mut self.fixed_act);
        }
    }

    /// The initial noise of both integrations for a tick, per their [`NoiseMode`]s. The
    /// generator advances only for the fresh ones.
    fn draw_noise(&mut self) {
        self.draw_world_noise();
        match self.policy_noise {
            NoiseMode::Fresh => self.noise.fill_normal(&mut self.act),
            NoiseMode::Fixed => self.act.copy_from_slice(&self.fixed_act),
            NoiseMode::Zero => self.act.fill(0.0),
        }
    }

    fn draw_world_noise(&mut self) {
        match self.world_noise {
            NoiseMode::Fresh => self.noise.fill_normal(&mut self.fut),
            NoiseMode::Fixed => self.fut.copy_from_slice(&self.fixed_fut),
            NoiseMode::Zero => self.fut.fill(0.0),
        }
    }

    /// Output buffers of the right sizes for [`Pipeline::tick`] (allocate once, reuse).
    pub fn new_output(&self) -> TickOutput {
        let d = self.dims;
        TickOutput {
            actions: vec![0.0; d.h * d.a],
            current_latents: vec![0.0; d.l_in * d.c],
            future_latents: vec![0.0; d.l_out * d.c],
            predicted_spec: vec![0.0; d.t_out * d.m],
            decoded: false,
            image_features: vec![0.0; d.d_img],
            obs_cond: vec![0.0; d.d_obs],
        }
    }

    /// Runs the audio encoder on `spec` into the pipeline's current latents.
    fn encode(&mut self, spec: &[f32]) -> Result<(), TickError> {
        let s = &mut self.sessions[GraphId::AudioEncoder as usize];
        s.set_input(ENC_SPEC, spec)?;
        s.run()?;
        let o = s.output(0);
        if o.len() != self.cur.len() {
            return Err(TickError::BadBuffer(GraphId::AudioEncoder));
        }
        self.cur.copy_from_slice(o);
        Ok(())
    }

    /// Integrates the world model from noise with `self.ctx` as context into `self.fut`.
    fn predict(&mut self, frame_cond: &[f32]) -> Result<(), TickError> {
        let s = &mut self.sessions[GraphId::WorldModelField as usize];
        s.set_input(WM_CTX, &self.ctx)?;
        s.set_input(WM_FC, frame_cond)?;
        let (scheme, steps) = (self.world_integrator, self.world_steps);
        integrate(
            scheme,
            steps,
            &mut self.fut,
            &mut self.world_scratch,
            |t, x, v, k| field_step(s, (WM_X, WM_T), GraphId::WorldModelField, t, x, v, k),
        )
    }

    fn decode(&mut self) -> Result<(), TickError> {
        let s = &mut self.sessions[GraphId::AudioDecoder as usize];
        s.set_input(0, &self.fut)?;
        s.run()?;
        let o = s.output(0);
        if o.len() != self.spec_out.len() {
            return Err(TickError::BadBuffer(GraphId::AudioDecoder));
        }
        self.spec_out.copy_from_slice(o);
        Ok(())
    }

    /// One control tick with the initial noise of both integrations drawn from the pipeline's
    /// seeded generator (world model first, then policy). On success writes every field of `out`;
    /// on error writes nothing. Allocates nothing in this crate.
    pub fn tick(&mut self, inp: &TickInput<'_>, out: &mut TickOutput) -> Result<(), TickError> {
        self.draw_noise();
        self.tick_inner(inp.spec, Some(inp.image), inp.frame_cond, out)
    }

    /// The image encoder's input tensor [1, 3, 224, 224]: a caller that writes the image here
    /// and runs [`Pipeline::tick_image_in_place`] saves one copy of it per tick.
    pub fn image_input_mut(&mut self) -> &mut [f32] {
        self.sessions[GraphId::ImageEncoder as usize].input_mut(IMG_IN)
    }

    /// [`Pipeline::tick`] with the image already written into [`Pipeline::image_input_mut`]
    /// (`spec` and `frame_cond` as in [`TickInput`]).
    pub fn tick_image_in_place(
        &mut self,
        spec: &[f32],
        frame_cond: &[f32],
        out: &mut TickOutput,
    ) -> Result<(), TickError> {
        self.draw_noise();
        self.tick_inner(spec, None, frame_cond, out)
    }

    /// [`Pipeline::tick`] with given initial noise: `noise_wm` [1, L_out, C], `noise_policy`
    /// [1, H, A] (the PyTorch whole-tick fixture supplies its own).
    pub fn tick_with_noise(
        &mut self,
        inp: &TickInput<'_>,
        noise_wm: &[f32],
        noise_policy: &[f32],
        out: &mut TickOutput,
    ) -> Result<(), TickError> {
        if noise_wm.len() != self.fut.len() {
            return Err(TickError::BadBuffer(GraphId::WorldModelField));
        }
        if noise_policy.len() != self.act.len() {
            return Err(TickError::BadBuffer(GraphId::PolicyField));
        }
        self.fut.copy_from_slice(noise_wm);
        self.act.copy_from_slice(noise_policy);
        self.tick_inner(inp.spec, Some(inp.image), inp.frame_cond, out)
    }

    fn tick_inner(
        &mut self,
        spec: &[f32],
        image: Option<&[f32]>,
        frame_cond: &[f32],
        out: &mut TickOutput,
    ) -> Result<(), TickError> {
        let d = self.dims;
        // A prefix is for this tick only: taken now, cleared whatever the outcome.
        let kept = std::mem::take(&mut self.prefix_len) * d.a;
        let tool_given = std::mem::take(&mut self.tool_set);
        if self.obs_tool.is_some() && !tool_given {
            return Err(TickError::MissingInput(GraphId::PolicyObs));
        }
        if out.actions.len() != d.h * d.a
            || out.current_latents.len() != self.cur.len()
            || out.future_latents.len() != self.fut.len()
            || out.predicted_spec.len() != self.spec_out.len()
            || out.image_features.len() != d.d_img
            || out.obs_cond.len() != d.d_obs
        {
            return Err(TickError::BadBuffer(GraphId::PolicyField));
        }
        self.encode(spec)?;
        self.ctx.copy_from_slice(&self.cur);
        self.predict(frame_cond)?;
        if self.decode {
            self.decode()?;
        }

        let [_, _, _, img, obs, pol] = &mut self.sessions[..] else {
            return Err(TickError::BadBuffer(GraphId::ImageEncoder));
        };
        if let Some(image) = image {
            img.set_input(IMG_IN, image)?;
        }
        img.run()?;
        obs.set_input(OBS_CUR, &self.cur)?;
        obs.set_input(OBS_FUT, &self.fut)?;
        obs.set_input(OBS_IMG, img.output(0))?;
        if let Some(i) = self.obs_tool {
            obs.set_input(i, &self.tool)?;
        }
        obs.run()?;
        pol.set_input(POL_OBS, obs.output(0))?;
        let (n, samples) = (self.act.len(), self.column.len());
        for sample in 0..samples {
            if sample > 0 {
                // `load` allows several samples only with fresh noise.
                self.noise.fill_normal(&mut self.act);
            }
            self.prefix_x0[..kept].copy_from_slice(&self.act[..kept]);
            let keep = Inpaint {
                actions: &self.prefix[..kept],
                noise: &self.prefix_x0[..kept],
            };
            integrate(
                self.policy_integrator,
                self.policy_steps,
                &mut self.act,
                &mut self.policy_scratch,
                |t, x, v, k| {
                    field_step(pol, (POL_X, POL_T), GraphId::PolicyField, t, x, v, k)?;
                    keep.velocity(v);
                    Ok(())
                },
            )?;
            self.act[..kept].copy_from_slice(keep.actions);
            if let Some(index) = self.act.iter().position(|v| !v.is_finite()) {
                return Err(TickError::NonFinite(crate::error::NonFinite {
                    graph: GraphId::PolicyField,
                    index,
                    step: self.policy_steps,
                }));
            }
            if samples > 1 {
                self.samples[sample * n..(sample + 1) * n].copy_from_slice(&self.act);
            }
        }
        if samples > 1 {
            median_of_samples(&self.samples, &mut self.column, &mut self.act);
        }
        out.actions.copy_from_slice(&self.act);
        out.current_latents.copy_from_slice(&self.cur);
        out.future_latents.copy_from_slice(&self.fut);
        if self.decode {
            out.predicted_spec.copy_from_slice(&self.spec_out);
        }
        out.decoded = self.decode;
        out.image_features.copy_from_slice(img.output(0));
        out.obs_cond.copy_from_slice(obs.output(0));
        Ok(())
    }

    /// Autoregressive rollout of `windows` predicted windows: the first context is the encoding of
    /// `spec`; each next context is the last L_in latents of the previous prediction.
    /// `frame_conds` holds `windows` × [1, L_out, C_f]; window `w` is written to
    /// `latents[w·L_out·C ..]` and `specs[w·T_out·M ..]` once it has succeeded.
    pub fn rollout(
        &mut self,
        spec: &[f32],
        frame_conds: &[f32],
        windows: usize,
        latents: &mut [f32],
        specs: &mut [f32],
    ) -> Result<(), TickError> {
        let d = self.dims;
        let (nl, ns, nf) = (d.l_out * d.c, d.t_out * d.m, d.l_out * d.c_f);
        if d.l_out < d.l_in
            || frame_conds.len() != windows * nf
            || latents.len() != windows * nl
            || specs.len() != windows * ns
        {
            return Err(TickError::BadBuffer(GraphId::WorldModelField));
        }
        self.encode(spec)?;
        self.ctx.copy_from_slice(&self.cur);
        for w in 0..windows {
            self.draw_world_noise();
            self.predict(&frame_conds[w * nf..(w + 1) * nf])?;
            self.decode()?;
            latents[w * nl..(w + 1) * nl].copy_from_slice(&self.fut);
            specs[w * ns..(w + 1) * ns].copy_from_slice(&self.spec_out);
            let tail = (d.l_out - d.l_in) * d.c;
            self.ctx.copy_from_slice(&self.fut[tail..]);
        }
        Ok(())
    }
}

/// The kept prefix of a policy integration: its entries of the state move on the straight
/// flow-matching path from their initial noise to the kept actions, `x_t = (1 − t)·noise +
/// t·actions` (constant velocity, exact for every integrator), so each field evaluation sees
/// them where a training sample of a chunk that starts with those actions would have them.
struct Inpaint<'a> {
    actions: &'a [f32],
    noise: &'a [f32],
}

impl Inpaint<'_> {
    fn velocity(&self, v: &mut [f32]) {
        for ((v, a), z) in v.iter_mut().zip(self.actions).zip(self.noise) {
            *v = a - z;
        }
    }
}

/// One evaluation of a vector field graph: `x` and `t` into the inputs `xt` of `s`, run as
/// integration step `k`, the velocity into `v`.
fn field_step(
    s: &mut GraphSession,
    xt: (usize, usize),
    graph: GraphId,
    t: f32,
    x: &[f32],
    v: &mut [f32],
    k: u32,
) -> Result<(), TickError> {
    s.set_input(xt.0, x)?;
    s.input_mut(xt.1).fill(t);
    s.run_step(k)?;
    let o = s.output(0);
    if o.len() != v.len() {
        return Err(TickError::BadBuffer(graph));
    }
    v.copy_from_slice(o);
    Ok(())
}

/// `out[i]` = the median of `samples[s·n + i]` over the `column.len()` samples (`n =
/// out.len()`); for an even count, the mean of the two middle values. Finite inputs only (the
/// tick checks each sample first), so the order is total.
fn median_of_samples(samples: &[f32], column: &mut [f32], out: &mut [f32]) {
    let n = out.len();
    let k = column.len();
    for (i, o) in out.iter_mut().enumerate() {
        for (s, c) in column.iter_mut().enumerate() {
            *c = samples[s * n + i];
        }
        column.sort_unstable_by(f32::total_cmp);
        *o = if k % 2 == 1 {
            column[k / 2]
        } else {
            0.5 * (column[k / 2 - 1] + column[k / 2])
        };
    }
}
