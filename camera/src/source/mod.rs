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
/// and publishing each frame into a [`crate::FrameWriter`]. Every source of this crate is a
/// [`Source`] around a [`Capture`].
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

/// One call for a frame, as a [`Source`] hands it to its [`Capture`].
pub struct FrameRequest<'a> {
    /// The clock the frame is stamped on.
    pub clock: &'a dyn Clock,
    /// How long to wait for the frame at most.
    pub timeout: Duration,
    /// Where the frame goes, as packed RGB8 of `info.rgb_len()` bytes (resize only if it differs).
    pub rgb: &'a mut Vec<u8>,
    /// What the source delivers (the frame size).
    pub info: &'a SourceInfo,
    /// The sequence number the frame will carry: the frames delivered so far.
    pub seq: u64,
}

impl std::fmt::Debug for FrameRequest<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrameRequest")
            .field("timeout", &self.timeout)
            .field("rgb_len", &self.rgb.len())
            .field("info", self.info)
            .field("seq", &self.seq)
            .finish_non_exhaustive()
    }
}

/// How a [`Source`] takes a frame: the part that differs between a V4L2 device, image files and
/// the synthetic pattern. A new kind of camera is a new `Capture`.
pub trait Capture: Send {
    /// Waits up to `req.timeout` for a frame and writes it into `req.rgb`; returns the time it
    /// was taken (`req.clock.now()` then), or `None` if there is no frame within the timeout.
    /// An error delivers no frame.
    fn capture(&mut self, req: FrameRequest<'_>) -> Result<Option<Timestamp>, CameraError>;
}

/// A camera source: what every source shares (its [`SourceInfo`], the count of frames delivered,
/// the stamping of each frame with its time, sequence number and size) around the [`Capture`]
/// that takes the frames. Frame `n` delivered carries `seq == n` (from 0); calls that deliver no
/// frame (timeout, error) do not count.
#[derive(Debug)]
pub struct Source<C> {
    info: SourceInfo,
    seq: u64,
    pub(crate) capture: C,
}

impl<C: Capture> Source<C> {
    /// A source delivering `info`'s frames as `capture` takes them.
    pub fn with_capture(info: SourceInfo, capture: C) -> Self {
        Self {
            info,
            seq: 0,
            capture,
        }
    }
}

impl<C: Capture> CameraSource for Source<C> {
    fn info(&self) -> &SourceInfo {
        &self.info
    }

    fn next_frame(
        &mut self,
        clock: &dyn Clock,
        timeout: Duration,
        rgb: &mut Vec<u8>,
    ) -> Result<Option<FrameMeta>, CameraError> {
        let req = FrameRequest {
            clock,
            timeout,
            rgb,
            info: &self.info,
            seq: self.seq,
        };
        let Some(ts) = self.capture.capture(req)? else {
            return Ok(None);
        };
        let meta = FrameMeta {
            ts,
            seq: self.seq,
            width: self.info.width,
            height: self.info.height,
        };
        self.seq += 1;
        Ok(Some(meta))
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

    /// Plays back scripted outcomes, recording the sequence number each call was asked for.
    struct Scripted {
        outcomes: Vec<Result<Option<Timestamp>, CameraError>>,
        asked: Vec<u64>,
    }

    impl Capture for Scripted {
        fn capture(&mut self, req: FrameRequest<'_>) -> Result<Option<Timestamp>, CameraError> {
            self.asked.push(req.seq);
            req.rgb.clear();
            req.rgb.resize(req.info.rgb_len(), req.seq as u8);
            self.outcomes.remove(0)
        }
    }

    #[test]
    fn source_stamps_only_the_frames_it_delivers() {
        let info = SourceInfo {
            name: "scripted".to_owned(),
            width: 3,
            height: 2,
            fps: None,
            native_format: PixelFormat::Rgb8,
        };
        let outcomes = vec![
            Ok(None),
            Ok(Some(Timestamp(50))),
            Err(CameraError::Unsupported("scripted failure")),
            Ok(None),
            Ok(Some(Timestamp(70))),
        ];
        let mut src = Source::with_capture(
            info.clone(),
            Scripted {
                outcomes,
                asked: Vec::new(),
            },
        );
        assert_eq!(src.info(), &info);
        let clock = ManualClock::new(Timestamp(0));
        let mut rgb = Vec::new();
        let mut next =
            |src: &mut Source<Scripted>| src.next_frame(&clock, Duration::ZERO, &mut rgb);
        assert_eq!(next(&mut src).unwrap(), None);
        let m = next(&mut src).unwrap().expect("second call delivers");
        assert_eq!((m.ts, m.seq, m.width, m.height), (Timestamp(50), 0, 3, 2));
        assert!(matches!(next(&mut src), Err(CameraError::Unsupported(_))));
        assert_eq!(next(&mut src).unwrap(), None);
        let m = next(&mut src).unwrap().expect("fifth call delivers");
        assert_eq!((m.ts, m.seq, m.width, m.height), (Timestamp(70), 1, 3, 2));
        assert_eq!(rgb, vec![1u8; 18]);
        // Only delivered frames advance the number the capture is asked for.
        assert_eq!(src.capture.asked, [0, 0, 1, 1, 1]);
    }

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
