//! Frame metadata, pixel formats and staleness.

use std::time::Duration;

use awm_core::Timestamp;

use crate::CameraError;

/// What a source captures natively. Every source hands its consumer packed RGB8; this says what
/// it was converted from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PixelFormat {
    /// Packed 8-bit RGB, 3 bytes a pixel, rows without padding.
    Rgb8,
    /// YUYV / YUY2: packed 4:2:2, `Y0 U Y1 V` for each pair of pixels.
    Yuyv,
    /// Motion JPEG: each frame a (possibly DHT-less) baseline JPEG.
    Mjpeg,
}

impl PixelFormat {
    /// The V4L2 FourCC (`RGB3`, `YUYV`, `MJPG`).
    pub const fn fourcc(self) -> [u8; 4] {
        match self {
            PixelFormat::Rgb8 => *b"RGB3",
            PixelFormat::Yuyv => *b"YUYV",
            PixelFormat::Mjpeg => *b"MJPG",
        }
    }

    /// The FourCC as a `u32`, as V4L2 stores it (little-endian character order).
    pub const fn fourcc_u32(self) -> u32 {
        u32::from_le_bytes(self.fourcc())
    }

    /// The format whose FourCC this is (`JPEG` is taken as MJPEG too).
    pub fn from_fourcc(code: u32) -> Option<Self> {
        match &code.to_le_bytes() {
            b"RGB3" => Some(PixelFormat::Rgb8),
            b"YUYV" | b"YUY2" => Some(PixelFormat::Yuyv),
            b"MJPG" | b"JPEG" => Some(PixelFormat::Mjpeg),
            _ => None,
        }
    }
}

impl std::fmt::Display for PixelFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&fourcc_to_string(self.fourcc_u32()))
    }
}

/// A FourCC code as printable text (non-printable bytes as `?`).
pub fn fourcc_to_string(code: u32) -> String {
    code.to_le_bytes()
        .iter()
        .map(|&b| {
            if b.is_ascii_graphic() || b == b' ' {
                b as char
            } else {
                '?'
            }
        })
        .collect()
}

/// What a frame is: when it was taken, its number, and its size. The pixels travel beside it as
/// packed RGB8 (`width * height * 3` bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct FrameMeta {
    /// When the frame was captured, on the source's [`awm_core::Clock`].
    pub ts: Timestamp,
    /// Frame number from the source, starting at 0, increasing by one per delivered frame.
    pub seq: u64,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
}

impl FrameMeta {
    /// `now - ts` in nanoseconds (0 if the frame is from the future).
    pub fn age_ns(&self, now: Timestamp) -> u64 {
        now.since(self.ts)
    }

    /// Whether the frame is older than `max_age` at `now`: the camera has stopped delivering.
    pub fn is_stale(&self, now: Timestamp, max_age: Duration) -> bool {
        u128::from(self.age_ns(now)) > max_age.as_nanos()
    }

    /// `Ok` if the frame is fresh at `now`, else [`CameraError::StaleFrame`] with its age.
    pub fn check_fresh(&self, now: Timestamp, max_age: Duration) -> Result<(), CameraError> {
        if self.is_stale(now, max_age) {
            Err(CameraError::StaleFrame {
                seq: self.seq,
                age_ms: self.age_ns(now) as f64 * 1e-6,
                max_age_ms: max_age.as_secs_f64() * 1e3,
            })
        } else {
            Ok(())
        }
    }

    /// Bytes of the frame's packed RGB8 pixels.
    pub fn rgb_len(&self) -> usize {
        self.width as usize * self.height as usize * 3
    }
}

/// `width * height * bpp` with overflow and zero checks.
pub(crate) fn image_len(
    what: &'static str,
    width: u32,
    height: u32,
    bpp: usize,
) -> Result<usize, CameraError> {
    if width == 0 || height == 0 {
        return Err(CameraError::Dimensions {
            what,
            width,
            height,
            reason: "width and height must be non-zero",
        });
    }
    (width as usize)
        .checked_mul(height as usize)
        .and_then(|n| n.checked_mul(bpp))
        .ok_or(CameraError::Dimensions {
            what,
            width,
            height,
            reason: "size overflows usize",
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fourcc_round_trip() {
        assert_eq!(PixelFormat::Yuyv.fourcc_u32(), 0x5659_5559);
        assert_eq!(PixelFormat::Mjpeg.fourcc_u32(), 0x4750_4a4d);
        for f in [PixelFormat::Rgb8, PixelFormat::Yuyv, PixelFormat::Mjpeg] {
            assert_eq!(PixelFormat::from_fourcc(f.fourcc_u32()), Some(f));
        }
        assert_eq!(PixelFormat::Mjpeg.to_string(), "MJPG");
        assert_eq!(fourcc_to_string(0x0000_4241), "AB??");
    }

    #[test]
    fn staleness() {
        let m = FrameMeta {
            ts: Timestamp(1_000_000_000),
            seq: 7,
            width: 4,
            height: 2,
        };
        let max = Duration::from_millis(100);
        assert!(!m.is_stale(Timestamp(1_100_000_000), max));
        assert!(m.is_stale(Timestamp(1_100_000_001), max));
        assert!(
            !m.is_stale(Timestamp(0), max),
            "future frames are not stale"
        );
        let e = m.check_fresh(Timestamp(1_250_000_000), max).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("frame 7") && msg.contains("250.0 ms") && msg.contains("100.0 ms"),
            "{msg}"
        );
    }
}
