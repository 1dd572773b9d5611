//! A deterministic generated source for tests and dry runs.
//!
//! Frame `n` of a `w × h` source is, for pixel `(x, y)`:
//!
//! ```text
//! R = (x + 4n) mod 256      (bars moving right by 4 px a frame)
//! G = (y + 2n) mod 256      (bars moving down by 2 px a frame)
//! B = 255 if ((x + n) / 16 + y / 16) is even else 0   (a 16-px checkerboard moving right)
//! ```
//!
//! except that the first four pixels of row 0 carry the frame index: pixel `k` (k = 0..3) has
//! all three channels equal to byte `k` of `n as u32` (little-endian), so a consumer can read back
//! which frame it has with [`decode_index`].

use awm_core::Timestamp;

use super::{Capture, FrameRequest, Pacer, Source, SourceInfo};
use crate::frame::image_len;
use crate::{CameraError, PixelFormat};

/// Size and rate of the synthetic source.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SyntheticConfig {
    /// Width (>= 4, to hold the index).
    pub width: u32,
    /// Height.
    pub height: u32,
    /// Frame rate; 0 for unpaced.
    pub fps: f64,
}

impl Default for SyntheticConfig {
    /// 640×480 at 30 fps.
    fn default() -> Self {
        Self {
            width: 640,
            height: 480,
            fps: 30.0,
        }
    }
}

/// Renders synthetic frame `index` into `rgb` (`width * height * 3` bytes).
pub fn render(index: u64, width: u32, height: u32, rgb: &mut [u8]) -> Result<(), CameraError> {
    let len = image_len("synthetic frame", width, height, 3)?;
    if width < 4 {
        return Err(CameraError::Dimensions {
            what: "synthetic frame",
            width,
            height,
            reason: "width must be at least 4 to encode the frame index",
        });
    }
    if rgb.len() != len {
        return Err(CameraError::BufferSize {
            what: "synthetic RGB8 output",
            width,
            height,
            expected: len,
            actual: rgb.len(),
        });
    }
    let n = index as usize;
    for (y, row) in rgb.chunks_exact_mut(width as usize * 3).enumerate() {
        for (x, px) in row.chunks_exact_mut(3).enumerate() {
            px[0] = ((x + 4 * n) % 256) as u8;
            px[1] = ((y + 2 * n) % 256) as u8;
            px[2] = if ((x + n) / 16 + y / 16).is_multiple_of(2) {
                255
            } else {
                0
            };
        }
    }
    for (k, b) in (index as u32).to_le_bytes().iter().enumerate() {
        rgb[k * 3..k * 3 + 3].fill(*b);
    }
    Ok(())
}

/// Reads back the frame index [`render`] encoded (its low 32 bits), if `rgb` is long enough.
pub fn decode_index(rgb: &[u8]) -> Option<u32> {
    let b = rgb.get(..12)?;
    Some(u32::from_le_bytes([b[0], b[3], b[6], b[9]]))
}

/// The synthetic source: [`render`]ed frames, one per period.
pub type SyntheticSource = Source<Pattern>;

/// The [`Capture`] of a [`SyntheticSource`]: frame `seq` [`render`]ed when it is due.
#[derive(Debug)]
pub struct Pattern {
    pacer: Pacer,
}

impl SyntheticSource {
    /// A source of `cfg.width × cfg.height` frames at `cfg.fps`.
    pub fn new(cfg: SyntheticConfig) -> Result<Self, CameraError> {
        image_len("synthetic frame", cfg.width, cfg.height, 3)?;
        if cfg.width < 4 {
            return Err(CameraError::Dimensions {
                what: "synthetic frame",
                width: cfg.width,
                height: cfg.height,
                reason: "width must be at least 4 to encode the frame index",
            });
        }
        let pacer = Pacer::new(cfg.fps)?;
        let info = SourceInfo {
            name: format!("synthetic {}x{}", cfg.width, cfg.height),
            width: cfg.width,
            height: cfg.height,
            fps: pacer.fps(),
            native_format: PixelFormat::Rgb8,
        };
        Ok(Source::with_capture(info, Pattern { pacer }))
    }
}

impl Capture for Pattern {
    fn capture(&mut self, req: FrameRequest<'_>) -> Result<Option<Timestamp>, CameraError> {
        let Some(ts) = self.pacer.wait(req.clock, req.timeout) else {
            return Ok(None);
        };
        let info = req.info;
        req.rgb.resize(info.rgb_len(), 0);
        render(req.seq, info.width, info.height, req.rgb)?;
        Ok(Some(ts))
    }
}
