//! Frame sources behind one interface: V4L2 devices, image files / sequences, and a synthetic
//! pattern for tests.

use std::path::PathBuf;
use std::time::Duration;

use awm_core::{Clock, Timestamp};

use crate::{CameraError, FrameMeta, PixelFormat};

pub mod images;
pub mod synthetic;

/// What a source delivers.
#[derive(Debug, Clone, PartialEq)]
pub struct SourceInfo {
    /// Human-readable identity: device path and card, image spec, or `synthetic`.
    pub name: String,
    /// Frame width in pixels.
    pub width: u32,
    /// Frame height in pixels.
    pub height: u32,
    /// Nominal frame rate; `None` when the source is unpaced (delivers as fast as asked).
    pub fps: Option<f64>,
    /// The format the source captures natively (frames are handed over as RGB8 regardless).
    pub native_format: PixelFormat,
}

impl SourceInfo {
    /// Bytes of one RGB8 frame.
    pub fn rgb_len(&self) -> usize {
        self.width as usize * self.height as usize * 3
    }
}

/// A camera: something that delivers RGB8 frames stamped on a [`Clock`].
///
/// The intended use is one thread per source calling [`next_frame`](Self::next_frame) in a loop
/// and publishing each frame into a [`crate::FrameWriter`].
pub trait CameraSource: Send {
    /// What this source delivers.
    fn info(&self) -> &SourceInfo;

    /// Waits up to `timeout` for the next frame. On `Ok(Some(meta))`, `rgb` holds the frame as
    /// packed RGB8 (`meta.width * meta.height * 3` bytes; the vector is resized only when its
    /// length differs), and `meta.ts` is `clock.now()` when the frame was taken. `Ok(None)` means
    /// no frame within `timeout`.
    fn next_frame(
        &mut self,
        clock: &dyn Clock,
        timeout: Duration,
        rgb: &mut Vec<u8>,
    ) -> Result<Option<FrameMeta>, CameraError>;
}

impl<S: CameraSource + ?Sized> CameraSource for Box<S> {
    fn info(&self) -> &SourceInfo {
        (**self).info()
    }
    fn next_frame(
        &mut self,
        clock: &dyn Clock,
        timeout: Duration,
        rgb: &mut Vec<u8>,
    ) -> Result<Option<FrameMeta>, CameraError> {
        (**self).next_frame(clock, timeout, rgb)
    }
}

/// Which source to open, as the daemon's configuration names it.
#[derive(Debug, Clone, PartialEq)]
pub enum SourceSpec {
    /// A V4L2 capture device.
    V4l2(crate::v4l2::V4l2Config),
    /// A PNG/JPEG file, folder, or glob of them.
    Images {
        /// File, folder, or `folder/pattern*.png`.
        path: PathBuf,
        /// Pacing and looping.
        config: images::ImageSequenceConfig,
    },
    /// The deterministic test pattern.
    Synthetic(synthetic::SyntheticConfig),
}

/// Opens the source `spec` names.
pub fn open_source(spec: &SourceSpec) -> Result<Box<dyn CameraSource>, CameraError> {
    Ok(match spec {
        SourceSpec::V4l2(cfg) => Box::new(crate::v4l2::V4l2Source::open(cfg)?),
        SourceSpec::Images { path, config } => {
            Box::new(images::ImageSequenceSource::open(path, *config)?)
        }
        SourceSpec::Synthetic(cfg) => Box::new(synthetic::SyntheticSource::new(*cfg)?),
    })
}

/// Paces a file-backed or generated source at a nominal frame rate on a [`Clock`].
///
/// Frame `n` is due one period after frame `n-1` was due; a consumer that falls more than one
/// period behind is re-synchronised to now rather than served a burst of back-dated frames.
#[derive(Debug, Clone)]
pub(crate) struct Pacer {
    period_ns: Option<u64>,
    next_due: Option<Timestamp>,
}

impl Pacer {
    /// `fps <= 0` (or not finite) means unpaced.
    pub(crate) fn new(fps: f64) -> Result<Self, CameraError> {
        if fps.is_nan() || fps < 0.0 || fps.is_infinite() {
            return Err(CameraError::Config(format!(
                "frame rate {fps} must be finite and >= 0 (0 = unpaced)"
            )));
        }
        let period_ns = if fps > 0.0 {
            Some(((1e9 / fps).round() as u64).max(1))
        } else {
            None
        };
        Ok(Self {
            period_ns,
            next_due: None,
        })
    }

    pub(crate) fn fps(&self) -> Option<f64> {
        self.period_ns.map(|p| 1e9 / p as f64)
    }

    /// Returns the frame time if a frame is due within `timeout` (sleeping in real time until it
    /// is), else `None`.
    pub(crate) fn wait(&mut self, clock: &dyn Clock, timeout: Duration) -> Option<Timestamp> {
        let now = clock.now();
        let Some(period) = self.period_ns else {
            return Some(now);
        };
        let due = *self.next_due.get_or_insert(now);
        if now < due {
            let wait = Duration::from_nanos(due.since(now)).min(timeout);
            if !wait.is_zero() {
                std::thread::sleep(wait);
            }
        }
        let now = clock.now();
        if now < due {
            return None;
        }
        let base = if now.since(due) >= period { now } else { due };
        self.next_due = Some(base.add_nanos(period));
        Some(now)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use awm_core::clock::ManualClock;

    #[test]
    fn pacer_on_manual_clock() {
        let clock = ManualClock::new(Timestamp(1_000));
        let mut p = Pacer::new(10.0).unwrap();
        assert_eq!(p.fps(), Some(10.0));
        let z = Duration::ZERO;
        assert_eq!(p.wait(&clock, z), Some(Timestamp(1_000)));
        assert_eq!(p.wait(&clock, z), None);
        clock.advance(99_999_999);
        assert_eq!(p.wait(&clock, z), None);
        clock.advance(1);
        assert!(p.wait(&clock, z).is_some());
        // Far behind: one frame now, then the next a full period later.
        clock.advance(1_000_000_000);
        assert!(p.wait(&clock, z).is_some());
        assert_eq!(p.wait(&clock, z), None);
        assert!(Pacer::new(-1.0).is_err());
        assert!(Pacer::new(f64::NAN).is_err());
        assert_eq!(Pacer::new(0.0).unwrap().fps(), None);
    }
}
