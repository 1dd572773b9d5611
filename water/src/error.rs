//! The crate's one error type.

/// Everything that can go wrong in `awm-water`; each variant names what failed and where.
#[derive(Debug, thiserror::Error)]
pub enum WaterError {
    /// A configuration or episode parameter is out of its documented range.
    #[error("invalid parameter `{field}`: {why}")]
    InvalidParam {
        /// The dotted field name, e.g. `ranges.flow_rate_l_per_s`.
        field: String,
        /// What is wrong with it.
        why: String,
    },
    /// A command or call argument is unusable (non-finite, negative time step, ...).
    #[error("invalid input to {call}: {why}")]
    InvalidInput {
        /// The call, e.g. `Scene::step`.
        call: &'static str,
        /// What is wrong with it.
        why: String,
    },
    /// More audio was requested than the physics has simulated so far.
    #[error(
        "audio: {requested} samples requested but only {ready} are simulated; step the scene first"
    )]
    AudioAhead {
        /// Samples asked for.
        requested: usize,
        /// Samples available (`Scene::audio_ready`).
        ready: u64,
    },
    /// A render target does not match the requested size.
    #[error("render: {why}")]
    Render {
        /// What is wrong.
        why: String,
    },
    /// Writing the dataset failed.
    #[error("dataset {path}: {why}")]
    Dataset {
        /// The file or folder.
        path: String,
        /// What failed.
        why: String,
    },
}

pub(crate) fn param(field: impl Into<String>, why: impl Into<String>) -> WaterError {
    WaterError::InvalidParam {
        field: field.into(),
        why: why.into(),
    }
}
