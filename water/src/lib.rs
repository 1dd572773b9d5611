//! `awm-water`: the water-filling scene of the paper's first experiment, as a plain,
//! deterministic, steppable simulation (no threads, no clock; time moves only by
//! [`Scene::step`]).
//!
//! * [`config`]: [`SceneConfig`] (geometry, audio levels, camera, the ranges episodes are drawn
//!   from) and [`EpisodeParams`] (one episode's bottle, flow rate, start level, delays).
//! * [`physics`]: the tool point, the button, the valve, the bottle, on the 44.1 kHz sample
//!   clock; the [`Outcome`].
//! * [`audio`]: the microphone signal, synthesised sample-exactly from the physics' events.
//! * [`render`]: the camera image (the bottle is opaque: the level cannot be seen).
//! * [`scene`]: [`Scene`], the three behind one API.
//! * [`variants`]: bottle shapes, flow laws and the success rule of the scene variants;
//!   [`presets`]: the named scenes (`default`, `shapes`, `flow`, `hard`).
//! * [`expert`]: the scripted expert (privileged) and the reactive baseline.
//! * [`dataset`]: recording demonstrations and the on-disk format (`awm-water-demos`).
//!
//! See `water/README.md` for the physics, the ranges, the audio model and the dataset format.

pub mod audio;
pub mod config;
pub mod dataset;
pub mod error;
pub mod expert;
pub use awm_core::geom as math;
pub mod physics;
pub mod presets;
pub mod render;
pub mod rng;
pub mod scene;
pub mod variants;

pub use audio::resonance_hz;
pub use config::{EpisodeParams, Range, SAMPLE_RATE, SceneConfig};
pub use error::WaterError;
pub use expert::{
    ActionFrame, CHUNK_STEP_S, CHUNK_STEPS, Expert, ExpertConfig, Phase, ReleaseRule, Resume,
};
pub use physics::{Event, EventKind, Failure, Outcome, Physics, Status, ToolCommand, ToolPose};
pub use presets::{ScenePreset, scene_preset, scene_presets};
pub use scene::Scene;
pub use variants::{
    BottleShape, BottleVariants, FlowKind, FlowLaw, FlowVariants, Profile, ShapeKind, SuccessRule,
};
