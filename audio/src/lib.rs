//! The audio front end of awm, left to right along the data path:
//!
//! 1. [`source`]: where samples come from (a cpal/ALSA device, a WAV file, a synthetic signal), all
//!    behind [`source::AudioSource`]; they deliver mono `f32` into
//! 2. [`ring`]: the lock-free single-producer ring (no allocation, lock or syscall in the producer;
//!    overruns counted), read by
//! 3. [`frontend`]: [`resample`] to 44.1 kHz → [`fbank`] (Kaldi log-Mel, 128 bins, 10 ms hop) →
//!    [`normalise`] to [-1, 1], which writes
//! 4. [`window`]: the last N frames, which the control loop snapshots without blocking the writer.
//!
//! [`wav`] reads WAV files of any rate and sample format; [`npy`] reads and writes `.npy` arrays.

pub mod convert;
pub mod device;
pub mod error;
pub mod fbank;
pub mod frontend;
pub mod normalise;
pub mod npy;
pub mod resample;
pub mod ring;
pub mod source;
mod sync;
pub mod wav;
pub mod window;

pub use error::AudioError;
pub use fbank::{FBANK_SAMPLE_RATE, Fbank, FbankConfig, N_MELS};
pub use frontend::{Frontend, FrontendWorker};
pub use normalise::Normaliser;
