//! Library errors and the per-tick non-finite error value.

use std::fmt;

/// The six graphs of the contract.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum GraphId {
    /// `audio_encoder`
    AudioEncoder,
    /// `world_model_field`
    WorldModelField,
    /// `audio_decoder`
    AudioDecoder,
    /// `image_encoder`
    ImageEncoder,
    /// `policy_obs`
    PolicyObs,
    /// `policy_field`
    PolicyField,
    /// `midi_world_model` (piano profile)
    MidiWorldModel,
    /// `piano_actor` (piano profile)
    PianoActor,
}

impl GraphId {
    /// The water (audio) pipeline's graphs, in tick order.
    pub const ALL: [GraphId; 6] = [
        GraphId::AudioEncoder,
        GraphId::WorldModelField,
        GraphId::AudioDecoder,
        GraphId::ImageEncoder,
        GraphId::PolicyObs,
        GraphId::PolicyField,
    ];

    /// The piano profile's graphs (issue 7).
    pub const PIANO: [GraphId; 2] = [GraphId::MidiWorldModel, GraphId::PianoActor];

    /// The graph's name in the contract (and its file stem).
    pub const fn name(self) -> &'static str {
        match self {
            GraphId::AudioEncoder => "audio_encoder",
            GraphId::WorldModelField => "world_model_field",
            GraphId::AudioDecoder => "audio_decoder",
            GraphId::ImageEncoder => "image_encoder",
            GraphId::PolicyObs => "policy_obs",
            GraphId::PolicyField => "policy_field",
            GraphId::MidiWorldModel => "midi_world_model",
            GraphId::PianoActor => "piano_actor",
        }
    }

    /// The inverse of [`GraphId::name`].
    pub fn from_name(name: &str) -> Option<GraphId> {
        GraphId::ALL
            .into_iter()
            .chain(GraphId::PIANO)
            .find(|g| g.name() == name)
    }
}

impl fmt::Display for GraphId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Errors of loading, checking and running graphs. Messages name the file or graph and what was
/// expected against what was found.
#[derive(Debug, thiserror::Error)]
pub enum OnnxError {
    /// The embedded or given contract JSON does not parse.
    #[error("contract {what}: {why}")]
    Contract {
        /// Which contract.
        what: String,
        /// What is wrong.
        why: String,
    },
    /// The engine configuration is invalid.
    #[error("engine configuration: {0}")]
    Config(String),
    /// The ONNX Runtime shared library could not be used.
    #[error("ONNX Runtime library {path}: {why}")]
    Library {
        /// Path tried.
        path: String,
        /// What went wrong (not found, not a library, version too old, ...).
        why: String,
    },
    /// ort's API table is process-global: a second engine kind cannot be selected.
    #[error(
        "engine {wanted} requested but this process already runs {active} (ort's API table is process-global; run the other engine in another process)"
    )]
    EngineConflict {
        /// Engine asked for.
        wanted: &'static str,
        /// Engine already installed.
        active: &'static str,
    },
    /// A graph file could not be read.
    #[error("graph {graph}: cannot read {path}: {why}")]
    Io {
        /// Graph name.
        graph: String,
        /// File path.
        path: String,
        /// OS error.
        why: String,
    },
    /// A graph file is not a readable ONNX model.
    #[error("graph {graph}: {path} is not a valid ONNX model: {why}")]
    Corrupt {
        /// Graph name.
        graph: String,
        /// File path.
        path: String,
        /// Parser message.
        why: String,
    },
    /// A graph does not match the contract; every mismatch is listed.
    #[error("graph {graph} ({path}) does not match the contract:\n  {}", .mismatches.join("\n  "))]
    ContractMismatch {
        /// Graph name.
        graph: String,
        /// File path.
        path: String,
        /// One line per mismatch, "X: expected A, found B".
        mismatches: Vec<String>,
    },
    /// The engine could not build a session for the graph.
    #[error("graph {graph} ({path}): {engine} cannot load it: {why}")]
    Load {
        /// Graph name.
        graph: String,
        /// File path.
        path: String,
        /// Engine name.
        engine: &'static str,
        /// Engine message, with the unsupported operator named where one was found.
        why: String,
    },
    /// A run failed inside the engine.
    #[error("graph {graph}: run failed: {why}")]
    Run {
        /// Graph name.
        graph: String,
        /// Engine message.
        why: String,
    },
    /// A caller buffer or tensor has the wrong size.
    #[error("graph {graph}: {what}: expected {expected} values, found {found}")]
    Size {
        /// Graph name.
        graph: String,
        /// Which tensor or buffer.
        what: String,
        /// Expected element count.
        expected: usize,
        /// Found element count.
        found: usize,
    },
    /// A graph produced NaN or Inf.
    #[error("{0}")]
    NonFinite(NonFinite),
    /// Any other ort error.
    #[error("ort: {0}")]
    Ort(String),
    /// A bundle's `manifest.json` is missing, unreadable or invalid.
    #[error("bundle manifest {path}: {why}")]
    Manifest {
        /// The manifest's path.
        path: String,
        /// What is wrong (the field named).
        why: String,
    },
    /// A graph is not the one its bundle's manifest describes.
    #[error("graph {graph} ({path}) fails the integrity check against {manifest}: {why}")]
    Integrity {
        /// Graph name.
        graph: String,
        /// File path.
        path: String,
        /// The manifest's path.
        manifest: String,
        /// Expected against found.
        why: String,
    },
}

/// A graph output held NaN or Inf: the offending graph, returned by the per-tick calls instead of
/// letting the value reach the caller's buffers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NonFinite {
    /// The graph whose output was not finite.
    pub graph: GraphId,
    /// Index of the first non-finite element.
    pub index: usize,
    /// Integration step (0 for graphs run once per tick).
    pub step: u32,
}

impl fmt::Display for NonFinite {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "graph {}: non-finite output at element {} (step {})",
            self.graph, self.index, self.step
        )
    }
}

impl std::error::Error for NonFinite {}

/// Errors of the per-run hot path: small and `Copy`, formatted without allocating.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TickError {
    /// A graph output held NaN or Inf; nothing was written to the caller's outputs.
    NonFinite(NonFinite),
    /// The engine returned an error status for this graph (the message is logged once).
    Engine(GraphId),
    /// A caller buffer had the wrong length for this graph's tensor.
    BadBuffer(GraphId),
    /// The graph declares an optional input (`policy_obs`'s `tool_position`) that was not given
    /// for this tick ([`crate::Pipeline::set_tool_position`]); no graph ran.
    MissingInput(GraphId),
}

impl fmt::Display for TickError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TickError::NonFinite(n) => n.fmt(f),
            TickError::Engine(g) => write!(f, "graph {g}: engine run failed"),
            TickError::BadBuffer(g) => write!(f, "graph {g}: caller buffer has the wrong length"),
            TickError::MissingInput(g) => write!(
                f,
                "graph {g}: declares tool_position, and no tool position was given for this tick"
            ),
        }
    }
}

impl std::error::Error for TickError {}

impl From<TickError> for OnnxError {
    fn from(e: TickError) -> Self {
        match e {
            TickError::NonFinite(n) => OnnxError::NonFinite(n),
            other => OnnxError::Run {
                graph: match other {
                    TickError::Engine(g) | TickError::BadBuffer(g) | TickError::MissingInput(g) => {
                        g.name().to_string()
                    }
                    TickError::NonFinite(n) => n.graph.name().to_string(),
                },
                why: other.to_string(),
            },
        }
    }
}
