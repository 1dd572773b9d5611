//! awm's model runtime: the ONNX graph contract check, two engines behind `ort` chosen at run time
//! (tract, built in and the default; ONNX Runtime, loaded from `libonnxruntime.so`), flow-matching
//! integration with seeded noise, and the per-tick [`Pipeline`].
//!
//! See `onnx/README.md` for engine selection, threads, the tick API, the NaN policy and the
//! allocation findings.

pub mod contract;
pub mod engine;
pub mod error;
pub mod flow;
pub mod manifest;
pub mod noise;
pub mod pipeline;
pub mod proto;

pub use contract::{Contract, FrameCondMode, GraphMeta, ImageNorm};
pub use engine::{EngineConfig, EngineKind, GraphSession, Provider, Runtime};
pub use error::{GraphId, NonFinite, OnnxError, TickError};
pub use flow::{FlowScratch, Integrator, integrate};
pub use manifest::{Integrity, Manifest};
pub use noise::{Noise, NoiseMode};
pub use pipeline::{
    Dims, MAX_POLICY_PREFIX, MAX_POLICY_SAMPLES, Pipeline, PipelineConfig, TickInput, TickOutput,
};
