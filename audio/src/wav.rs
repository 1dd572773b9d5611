//! WAV files of any rate and sample format (PCM 8/16/24/32-bit, IEEE float 32-bit), read into mono
//! `f32` of one channel.

use std::path::Path;

use crate::AudioError;
use crate::convert::{I24, IntoF32, channel_samples};

/// A decoded WAV channel.
#[derive(Debug, Clone, PartialEq)]
pub struct WavAudio {
    /// The samples of the chosen channel, in [-1, 1].
    pub samples: Vec<f32>,
    /// The file's sample rate.
    pub sample_rate: u32,
    /// Channels in the file.
    pub channels: u16,
    /// The file's sample format, e.g. `i24` or `f32`.
    pub format: String,
}

/// Reads channel `channel` of a WAV file. Errors name the file and what is wrong with it.
pub fn read_wav(path: &Path, channel: u16) -> Result<WavAudio, AudioError> {
    let err = |why: String| AudioError::Wav {
        path: path.display().to_string(),
        why,
    };
    let reader = hound::WavReader::open(path).map_err(|e| match e {
        hound::Error::IoError(io) => err(io.to_string()),
        other => err(format!("not a readable WAV file: {other}")),
    })?;
    let spec = reader.spec();
    if spec.channels == 0 {
        return Err(err("header declares 0 channels".into()));
    }
    if channel >= spec.channels {
        return Err(err(format!(
            "channel {channel} asked for, the file has {} (0-based)",
            spec.channels
        )));
    }
    let declared = reader.duration() as usize;
    let channels = spec.channels as usize;
    let (format, interleaved): (String, Result<Vec<f32>, String>) =
        match (spec.sample_format, spec.bits_per_sample) {
            (hound::SampleFormat::Float, 32) => ("f32".into(), collect::<f32>(reader, |x| x)),
            (hound::SampleFormat::Int, 8) => (
                "u8".into(),
                // hound returns 8-bit PCM already re-centred as i8.
                collect::<i8>(reader, |x| x as f32 / 128.0),
            ),
            (hound::SampleFormat::Int, 16) => ("i16".into(), collect::<i16>(reader, i16::into_f32)),
            (hound::SampleFormat::Int, 24) => {
                ("i24".into(), collect::<i32>(reader, |x| I24(x).into_f32()))
            }
            (hound::SampleFormat::Int, 32) => ("i32".into(), collect::<i32>(reader, i32::into_f32)),
            (f, b) => {
                return Err(err(format!(
                    "unsupported sample format {f:?} with {b} bits"
                )));
            }
        };
    let interleaved = interleaved.map_err(err)?;
    let frames = interleaved.len() / channels;
    if frames < declared {
        return Err(err(format!(
            "truncated: header declares {declared} frames, data holds {frames}"
        )));
    }
    if frames == 0 {
        return Err(err("contains no samples".into()));
    }
    let samples = channel_samples(&interleaved, channels, channel as usize).collect();
    Ok(WavAudio {
        samples,
        sample_rate: spec.sample_rate,
        channels: spec.channels,
        format,
    })
}

fn collect<S>(
    reader: hound::WavReader<std::io::BufReader<std::fs::File>>,
    f: impl Fn(S) -> f32,
) -> Result<Vec<f32>, String>
where
    S: hound::Sample,
{
    let mut out = Vec::with_capacity(reader.len() as usize);
    for (i, s) in reader.into_samples::<S>().enumerate() {
        match s {
            Ok(v) => out.push(f(v)),
            // hound reports a short data chunk as an I/O error: keep what was read and let the
            // caller report the truncation with frame counts.
            Err(hound::Error::IoError(_)) => break,
            Err(e) => return Err(format!("bad sample at index {i}: {e}")),
        }
    }
    Ok(out)
}

/// Writes mono `f32` samples as a 32-bit float WAV (for tests and tools).
pub fn write_wav_f32(path: &Path, samples: &[f32], sample_rate: u32) -> Result<(), AudioError> {
    write_wav(path, sample_rate, 1, hound::SampleFormat::Float, 32, |w| {
        samples.iter().try_for_each(|&s| w.write_sample(s))
    })
}

/// Writes interleaved integer samples with `bits` bits (8, 16, 24 or 32) per sample.
pub fn write_wav_int(
    path: &Path,
    interleaved: &[i32],
    sample_rate: u32,
    channels: u16,
    bits: u16,
) -> Result<(), AudioError> {
    write_wav(
        path,
        sample_rate,
        channels,
        hound::SampleFormat::Int,
        bits,
        |w| {
            interleaved.iter().try_for_each(|&s| match bits {
                8 => w.write_sample(s as i8),
                16 => w.write_sample(s as i16),
                _ => w.write_sample(s),
            })
        },
    )
}

fn write_wav(
    path: &Path,
    sample_rate: u32,
    channels: u16,
    sample_format: hound::SampleFormat,
    bits: u16,
    body: impl FnOnce(&mut hound::WavWriter<std::io::BufWriter<std::fs::File>>) -> hound::Result<()>,
) -> Result<(), AudioError> {
    let spec = hound::WavSpec {
        channels,
        sample_rate,
        bits_per_sample: bits,
        sample_format,
    };
    let err = |e: hound::Error| AudioError::Wav {
        path: path.display().to_string(),
        why: e.to_string(),
    };
    let mut w = hound::WavWriter::create(path, spec).map_err(err)?;
    body(&mut w).map_err(err)?;
    w.finalize().map_err(err)
}
