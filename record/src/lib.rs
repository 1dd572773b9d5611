//! awm's recorded datasets: LeRobot v3.0 (`meta/info.json`, task and episode tables,
//! `data/chunk-CCC/file-FFF.parquet` frames with PNG images) plus a lossless WAV per episode,
//! written crash-safe (record/README.md).
//!
//! * [`Dataset`] / [`EpisodeWriter`]: create or open a dataset, record an episode, finish it
//!   with a [`Label`] or abort it.
//! * [`Recorder`]: `awm record`'s process: awmd's services → episodes (record/README.md,
//!   "Recorder").
//! * [`DatasetReader`] / [`check`]: read it back and check it (`awm dataset info|check`).

pub mod error;
pub mod layout;
pub mod reader;
pub mod recorder;
pub mod stats;
pub mod table;
pub mod writer;

pub use error::{RecordError, Result};
pub use layout::{AudioGap, Drops, EpisodeAudio, EpisodeMeta, Info, Label, SampleFormat};
pub use reader::{
    AudioData, CheckReport, DatasetReader, EpisodeReport, FrameRecord, check, decode_png,
};
pub use recorder::{
    EpisodeEnd, EpisodeSummary, Recorder, RecorderConfig, RecorderError, SessionSummary,
};
pub use writer::{
    AudioConfig, AudioSamples, Dataset, DatasetConfig, EpisodeWriter, FrameRow, Recovered, Stream,
};
