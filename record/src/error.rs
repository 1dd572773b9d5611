//! The one error type of the crate: every variant names the file (and, where it applies, the
//! field) it is about.

use std::path::PathBuf;

/// What went wrong, and where.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// A file-system operation failed.
    #[error("{path}: {op}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// What was being done ("create", "rename to ...", "fsync", ...).
        op: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The parquet library refused to write or read a file (a truncated or foreign file).
    #[error("{path}: parquet: {source}")]
    Parquet {
        /// The parquet file.
        path: PathBuf,
        /// The library's error.
        source: parquet::errors::ParquetError,
    },
    /// A JSON file did not parse or does not have the expected shape.
    #[error("{path}: JSON: {source}")]
    Json {
        /// The JSON file.
        path: PathBuf,
        /// The parser's error (it names the line and column or the missing field).
        source: serde_json::Error,
    },
    /// A WAV file could not be written or read.
    #[error("{path}: WAV: {source}")]
    Wav {
        /// The WAV file.
        path: PathBuf,
        /// hound's error.
        source: hound::Error,
    },
    /// A file is readable but one of its fields is missing, of the wrong type or inconsistent.
    #[error("{path}: field `{field}`: {message}")]
    Field {
        /// The file.
        path: PathBuf,
        /// The field (column, JSON key, WAV header field).
        field: String,
        /// What is wrong with it.
        message: String,
    },
    /// A file the dataset needs is not there.
    #[error("{path}: missing ({what})")]
    Missing {
        /// The expected file.
        path: PathBuf,
        /// What it should hold.
        what: &'static str,
    },
    /// A call to the writer with arguments that cannot be recorded.
    #[error("{what}: {message}")]
    Invalid {
        /// The argument or item (e.g. "frame 12: image").
        what: String,
        /// Why it is refused.
        message: String,
    },
    /// A PNG image could not be encoded or decoded.
    #[error("{path}: PNG ({what}): {message}")]
    Png {
        /// The parquet file holding the image (or the dataset folder for an encoding error).
        path: PathBuf,
        /// Which frame.
        what: String,
        /// The codec's error.
        message: String,
    },
}

/// The crate's result type.
pub type Result<T, E = RecordError> = std::result::Result<T, E>;

impl RecordError {
    pub(crate) fn io(
        path: impl Into<PathBuf>,
        op: impl Into<String>,
        source: std::io::Error,
    ) -> Self {
        Self::Io {
            path: path.into(),
            op: op.into(),
            source,
        }
    }

    pub(crate) fn field(
        path: impl Into<PathBuf>,
        field: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        Self::Field {
            path: path.into(),
            field: field.into(),
            message: message.into(),
        }
    }

    pub(crate) fn parquet(path: impl Into<PathBuf>, source: parquet::errors::ParquetError) -> Self {
        Self::Parquet {
            path: path.into(),
            source,
        }
    }
}
