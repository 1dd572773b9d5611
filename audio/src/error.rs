//! The audio front end's errors. Each names what failed and where.

/// Errors of the audio front end.
#[derive(Debug, thiserror::Error)]
pub enum AudioError {
    /// A configuration value is out of range.
    #[error("invalid {what} configuration: {why}")]
    Config {
        /// Which configuration.
        what: &'static str,
        /// What is wrong.
        why: String,
    },
    /// A WAV file could not be read.
    #[error("WAV file {path}: {why}")]
    Wav {
        /// The file.
        path: String,
        /// What is wrong.
        why: String,
    },
    /// A `.npy` file could not be read or written.
    #[error(".npy file {path}: {why}")]
    Npy {
        /// The file.
        path: String,
        /// What is wrong.
        why: String,
    },
    /// The sample rate has no resampling path to 44.1 kHz.
    #[error("unsupported sample rate {rate} Hz for {what}: supported are {supported}")]
    UnsupportedRate {
        /// What had the rate (a file, a device).
        what: String,
        /// The rate.
        rate: u32,
        /// The supported rates, for the message.
        supported: String,
    },
    /// The resampler library refused a configuration.
    #[error("resampler {from} Hz -> {to} Hz: {why}")]
    Resampler {
        /// Input rate.
        from: u32,
        /// Output rate.
        to: u32,
        /// The library's message.
        why: String,
    },
    /// A capture device could not be found, opened or configured.
    #[error("audio device {name:?}: {why}")]
    Device {
        /// The device name asked for.
        name: String,
        /// What is wrong (for a missing device: the devices that exist).
        why: String,
    },
    /// The calibration does not fit the front end.
    #[error("calibration {what}: {why}")]
    Calibration {
        /// Which calibration.
        what: String,
        /// What is wrong.
        why: String,
    },
}
