//! Pixel conversions to packed RGB8: YUYV (BT.601 limited range), MJPEG/JPEG (with the standard
//! Huffman tables inserted when a UVC camera leaves them out) and PNG.
//!
//! All functions are pure: they read a buffer and write a caller-owned one, and return an error
//! (never panic) for buffers that do not match their declared size or cannot be decoded.

use std::borrow::Cow;

use crate::CameraError;
use crate::frame::image_len;

// ---------------------------------------------------------------------------------------------
// YUYV
// ---------------------------------------------------------------------------------------------

/// BT.601 limited ("studio") range, Y in [16, 235], Cb/Cr in [16, 240], as 16.16 fixed point:
///
/// ```text
/// R = 1.164383 (Y-16)                      + 1.596027 (Cr-128)
/// G = 1.164383 (Y-16) - 0.391762 (Cb-128) - 0.812968 (Cr-128)
/// B = 1.164383 (Y-16) + 2.017232 (Cb-128)
/// ```
///
/// (`1.164383 = 255/219`; the chroma factors are `255/224 * 2(1-Kr)` etc. with Kr = 0.299,
/// Kb = 0.114.) Results are rounded to nearest and clamped to [0, 255].
pub mod bt601 {
    /// `255/219` in 16.16.
    pub const Y: i32 = 76_309;
    /// Cr → R.
    pub const CR_R: i32 = 104_597;
    /// Cb → G (subtracted).
    pub const CB_G: i32 = 25_675;
    /// Cr → G (subtracted).
    pub const CR_G: i32 = 53_279;
    /// Cb → B.
    pub const CB_B: i32 = 132_201;
}

#[inline(always)]
fn clamp_u8(v: i32) -> u8 {
    v.clamp(0, 255) as u8
}

/// One BT.601 limited-range YCbCr sample to RGB8.
#[inline(always)]
pub fn ycbcr_to_rgb(y: u8, cb: u8, cr: u8) -> [u8; 3] {
    let c = (i32::from(y) - 16) * bt601::Y + 32_768;
    let d = i32::from(cb) - 128;
    let e = i32::from(cr) - 128;
    [
        clamp_u8((c + bt601::CR_R * e) >> 16),
        clamp_u8((c - bt601::CB_G * d - bt601::CR_G * e) >> 16),
        clamp_u8((c + bt601::CB_B * d) >> 16),
    ]
}

/// Converts a packed YUYV (YUY2) frame, `width * height * 2` bytes with no row padding, to packed
/// RGB8 in `rgb` (`width * height * 3` bytes). BT.601 limited range, see [`bt601`]; each pair of
/// pixels shares its `U`/`V` sample (no chroma interpolation).
///
/// Errors: odd or zero width, zero height, `yuyv.len() != width*height*2`,
/// `rgb.len() != width*height*3`.
pub fn yuyv_to_rgb(
    yuyv: &[u8],
    width: u32,
    height: u32,
    rgb: &mut [u8],
) -> Result<(), CameraError> {
    let expected = image_len("YUYV frame", width, height, 2)?;
    if yuyv.len() != expected {
        return Err(CameraError::BufferSize {
            what: "YUYV input",
            width,
            height,
            expected,
            actual: yuyv.len(),
        });
    }
    yuyv_to_rgb_strided(yuyv, width, height, width as usize * 2, rgb)
}

/// As [`yuyv_to_rgb`] for rows `stride` bytes apart (V4L2's `bytesperline`, `>= width*2`); the
/// input must hold at least `stride*(height-1) + width*2` bytes.
pub fn yuyv_to_rgb_strided(
    yuyv: &[u8],
    width: u32,
    height: u32,
    stride: usize,
    rgb: &mut [u8],
) -> Result<(), CameraError> {
    let out_len = image_len("YUYV frame", width, height, 3)?;
    if !width.is_multiple_of(2) {
        return Err(CameraError::Dimensions {
            what: "YUYV frame",
            width,
            height,
            reason: "YUYV width must be even (two pixels share one U/V pair)",
        });
    }
    let row_bytes = width as usize * 2;
    if stride < row_bytes {
        return Err(CameraError::Dimensions {
            what: "YUYV frame",
            width,
            height,
            reason: "row stride is smaller than width*2",
        });
    }
    let needed = stride
        .checked_mul(height as usize - 1)
        .and_then(|n| n.checked_add(row_bytes))
        .ok_or(CameraError::Dimensions {
            what: "YUYV frame",
            width,
            height,
            reason: "size overflows usize",
        })?;
    if yuyv.len() < needed {
        return Err(CameraError::BufferSize {
            what: "YUYV input",
            width,
            height,
            expected: needed,
            actual: yuyv.len(),
        });
    }
    if rgb.len() != out_len {
        return Err(CameraError::BufferSize {
            what: "RGB8 output",
            width,
            height,
            expected: out_len,
            actual: rgb.len(),
        });
    }
    let out_row = width as usize * 3;
    for (row, dst) in rgb.chunks_exact_mut(out_row).enumerate() {
        let src = &yuyv[row * stride..row * stride + row_bytes];
        for (s, d) in src.chunks_exact(4).zip(dst.chunks_exact_mut(6)) {
            let p0 = ycbcr_to_rgb(s[0], s[1], s[3]);
            let p1 = ycbcr_to_rgb(s[2], s[1], s[3]);
            d[..3].copy_from_slice(&p0);
            d[3..].copy_from_slice(&p1);
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// MJPEG / JPEG
// ---------------------------------------------------------------------------------------------

/// The standard Huffman tables of ITU-T T.81 Annex K.3 (tables K.3-K.6) as one DHT segment,
/// marker included: what UVC MJPEG streams assume when they omit DHT (the OpenDML MJPEG rule).
pub const DEFAULT_DHT_SEGMENT: [u8; 420] = build_default_dht();

const DC_LUMA_BITS: [u8; 16] = [0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0];
const DC_CHROMA_BITS: [u8; 16] = [0, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0];
const DC_VALS: [u8; 12] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11];
const AC_LUMA_BITS: [u8; 16] = [0, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 0x7d];
const AC_LUMA_VALS: [u8; 162] = [
    0x01, 0x02, 0x03, 0x00, 0x04, 0x11, 0x05, 0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51, 0x61, 0x07,
    0x22, 0x71, 0x14, 0x32, 0x81, 0x91, 0xa1, 0x08, 0x23, 0x42, 0xb1, 0xc1, 0x15, 0x52, 0xd1, 0xf0,
    0x24, 0x33, 0x62, 0x72, 0x82, 0x09, 0x0a, 0x16, 0x17, 0x18, 0x19, 0x1a, 0x25, 0x26, 0x27, 0x28,
    0x29, 0x2a, 0x34, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3a, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49,
    0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5a, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69,
    0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89,
    0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9a, 0xa2, 0xa3, 0xa4, 0xa5, 0xa6, 0xa7,
    0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba, 0xc2, 0xc3, 0xc4, 0xc5,
    0xc6, 0xc7, 0xc8, 0xc9, 0xca, 0xd2, 0xd3, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda, 0xe1, 0xe2,
    0xe3, 0xe4, 0xe5, 0xe6, 0xe7, 0xe8, 0xe9, 0xea, 0xf1, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8,
    0xf9, 0xfa,
];
const AC_CHROMA_BITS: [u8; 16] = [0, 2, 1, 2, 4, 4, 3, 4, 7, 5, 4, 4, 0, 1, 2, 0x77];
const AC_CHROMA_VALS: [u8; 162] = [
    0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21, 0x31, 0x06, 0x12, 0x41, 0x51, 0x07, 0x61, 0x71,
    0x13, 0x22, 0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xa1, 0xb1, 0xc1, 0x09, 0x23, 0x33, 0x52, 0xf0,
    0x15, 0x62, 0x72, 0xd1, 0x0a, 0x16, 0x24, 0x34, 0xe1, 0x25, 0xf1, 0x17, 0x18, 0x19, 0x1a, 0x26,
    0x27, 0x28, 0x29, 0x2a, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3a, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48,
    0x49, 0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5a, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68,
    0x69, 0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a, 0x82, 0x83, 0x84, 0x85, 0x86, 0x87,
    0x88, 0x89, 0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9a, 0xa2, 0xa3, 0xa4, 0xa5,
    0xa6, 0xa7, 0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba, 0xc2, 0xc3,
    0xc4, 0xc5, 0xc6, 0xc7, 0xc8, 0xc9, 0xca, 0xd2, 0xd3, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda,
    0xe2, 0xe3, 0xe4, 0xe5, 0xe6, 0xe7, 0xe8, 0xe9, 0xea, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8,
    0xf9, 0xfa,
];

const fn build_default_dht() -> [u8; 420] {
    let mut out = [0u8; 420];
    out[0] = 0xff;
    out[1] = 0xc4;
    // Segment length: itself (2) + 4 tables of (class/id byte + 16 counts) + 12 + 12 + 162 + 162.
    out[2] = 0x01;
    out[3] = 0xa2;
    let mut pos = 4;
    let mut t = 0;
    while t < 4 {
        let (id, bits, vals): (u8, &[u8; 16], &[u8]) = match t {
            0 => (0x00, &DC_LUMA_BITS, &DC_VALS),
            1 => (0x10, &AC_LUMA_BITS, &AC_LUMA_VALS),
            2 => (0x01, &DC_CHROMA_BITS, &DC_VALS),
            _ => (0x11, &AC_CHROMA_BITS, &AC_CHROMA_VALS),
        };
        out[pos] = id;
        pos += 1;
        let mut i = 0;
        while i < 16 {
            out[pos] = bits[i];
            pos += 1;
            i += 1;
        }
        let mut i = 0;
        while i < vals.len() {
            out[pos] = vals[i];
            pos += 1;
            i += 1;
        }
        t += 1;
    }
    assert!(pos == 420);
    out
}

/// Where the markers of a JPEG's header are: whether a DHT segment precedes the first SOS, and
/// the SOS offset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JpegHeaderScan {
    /// Some DHT segment appears before the first SOS.
    pub has_dht: bool,
    /// Byte offset of the first SOS marker (`FF DA`).
    pub sos_offset: usize,
}

fn jpeg_err(data: &[u8], origin: &str, reason: impl Into<String>) -> CameraError {
    CameraError::Jpeg {
        len: data.len(),
        origin: origin.to_owned(),
        reason: reason.into(),
    }
}

/// Walks a JPEG's marker segments from SOI to the first SOS.
pub fn scan_jpeg_header(data: &[u8]) -> Result<JpegHeaderScan, CameraError> {
    if data.len() < 4 || data[0] != 0xff || data[1] != 0xd8 {
        return Err(jpeg_err(
            data,
            "",
            "missing SOI marker (FF D8) at the start",
        ));
    }
    let mut pos = 2;
    let mut has_dht = false;
    loop {
        // Markers may be preceded by any number of 0xFF fill bytes.
        if pos >= data.len() || data[pos] != 0xff {
            return Err(jpeg_err(
                data,
                "",
                format!(
                    "expected a marker at offset {pos} before the first SOS (truncated or corrupt header)"
                ),
            ));
        }
        while pos < data.len() && data[pos] == 0xff {
            pos += 1;
        }
        if pos >= data.len() {
            return Err(jpeg_err(data, "", "header ends inside a marker"));
        }
        let marker = data[pos];
        let marker_at = pos - 1;
        pos += 1;
        match marker {
            0xda => {
                return Ok(JpegHeaderScan {
                    has_dht,
                    sos_offset: marker_at,
                });
            }
            0xd9 => return Err(jpeg_err(data, "", "EOI before any SOS: no image data")),
            0x01 | 0xd0..=0xd7 => continue, // stand-alone markers
            0x00 => {
                return Err(jpeg_err(
                    data,
                    "",
                    format!("invalid marker FF 00 at offset {marker_at}"),
                ));
            }
            _ => {
                if marker == 0xc4 {
                    has_dht = true;
                }
                if pos + 2 > data.len() {
                    return Err(jpeg_err(
                        data,
                        "",
                        format!("segment FF {marker:02X} at offset {marker_at} is truncated"),
                    ));
                }
                let len = usize::from(u16::from_be_bytes([data[pos], data[pos + 1]]));
                if len < 2 || pos + len > data.len() {
                    return Err(jpeg_err(
                        data,
                        "",
                        format!(
                            "segment FF {marker:02X} at offset {marker_at} has length {len}, beyond the {} bytes present",
                            data.len()
                        ),
                    ));
                }
                pos += len;
            }
        }
    }
}

/// The JPEG with [`DEFAULT_DHT_SEGMENT`] inserted before its first SOS if its header has no DHT
/// (as UVC MJPEG frames often do); borrowed unchanged otherwise.
pub fn with_default_dht(data: &[u8]) -> Result<Cow<'_, [u8]>, CameraError> {
    let scan = scan_jpeg_header(data)?;
    if scan.has_dht {
        return Ok(Cow::Borrowed(data));
    }
    let mut out = Vec::with_capacity(data.len() + DEFAULT_DHT_SEGMENT.len());
    out.extend_from_slice(&data[..scan.sos_offset]);
    out.extend_from_slice(&DEFAULT_DHT_SEGMENT);
    out.extend_from_slice(&data[scan.sos_offset..]);
    Ok(Cow::Owned(out))
}

/// Decodes an MJPEG frame or JPEG file to packed RGB8 in `rgb` (resized to `w*h*3`), returning
/// `(width, height)`. A header without DHT gets the standard tables ([`with_default_dht`]).
/// Grayscale JPEGs come out as RGB with equal channels.
///
/// The decoder runs in strict mode, so a truncated scan or a corrupt entropy-coded segment is an
/// error rather than a half-grey picture.
pub fn mjpeg_to_rgb(jpeg: &[u8], rgb: &mut Vec<u8>) -> Result<(u32, u32), CameraError> {
    decode_jpeg_with_origin(jpeg, rgb, "")
}

pub(crate) fn decode_jpeg_with_origin(
    jpeg: &[u8],
    rgb: &mut Vec<u8>,
    origin: &str,
) -> Result<(u32, u32), CameraError> {
    use zune_jpeg::JpegDecoder;
    use zune_jpeg::zune_core::bytestream::ZCursor;
    use zune_jpeg::zune_core::colorspace::ColorSpace;
    use zune_jpeg::zune_core::options::DecoderOptions;

    let err = |reason: String| CameraError::Jpeg {
        len: jpeg.len(),
        origin: origin.to_owned(),
        reason,
    };
    let data = with_default_dht(jpeg).map_err(|e| match e {
        CameraError::Jpeg { reason, .. } => err(reason),
        other => other,
    })?;
    let options = DecoderOptions::default()
        .set_strict_mode(true)
        .jpeg_set_out_colorspace(ColorSpace::RGB)
        .set_max_width(1 << 14)
        .set_max_height(1 << 14);
    // The decoder is fuzzed, but a camera feeds it arbitrary bytes at frame rate: a panic inside
    // it must not take the capture thread down, so it is contained and reported as corrupt input.
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        let mut dec = JpegDecoder::new_with_options(ZCursor::new(&data[..]), options);
        dec.decode_headers().map_err(|e| e.to_string())?;
        let info = dec
            .info()
            .ok_or_else(|| "no header information".to_owned())?;
        let (w, h) = (u32::from(info.width), u32::from(info.height));
        let size = dec
            .output_buffer_size()
            .ok_or_else(|| "output size overflows".to_owned())?;
        if size != w as usize * h as usize * 3 {
            return Err(format!("decoder output is {size} bytes, not RGB8 {w}x{h}"));
        }
        rgb.resize(size, 0);
        dec.decode_into(rgb).map_err(|e| e.to_string())?;
        Ok((w, h))
    }));
    match result {
        Ok(Ok(wh)) => Ok(wh),
        Ok(Err(reason)) => Err(err(reason)),
        Err(_) => Err(err("the JPEG decoder panicked on this input".to_owned())),
    }
}

// ---------------------------------------------------------------------------------------------
// PNG
// ---------------------------------------------------------------------------------------------

/// Decodes a PNG (any bit depth and colour type; palette expanded, 16-bit reduced to 8, alpha
/// dropped, grey replicated) to packed RGB8 in `rgb`, returning `(width, height)`.
pub fn png_to_rgb(data: &[u8], rgb: &mut Vec<u8>) -> Result<(u32, u32), CameraError> {
    decode_png_with_origin(data, rgb, "")
}

pub(crate) fn decode_png_with_origin(
    data: &[u8],
    rgb: &mut Vec<u8>,
    origin: &str,
) -> Result<(u32, u32), CameraError> {
    let err = |reason: String| CameraError::Png {
        len: data.len(),
        origin: origin.to_owned(),
        reason,
    };
    let mut decoder = png::Decoder::new(std::io::Cursor::new(data));
    decoder.set_transformations(png::Transformations::normalize_to_color8());
    let mut reader = decoder.read_info().map_err(|e| err(e.to_string()))?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| err("image too large".to_owned()))?;
    let mut raw = vec![0u8; size];
    let info = reader
        .next_frame(&mut raw)
        .map_err(|e| err(e.to_string()))?;
    let (w, h) = (info.width, info.height);
    let n = image_len("PNG image", w, h, 3)?;
    let channels = match info.color_type {
        png::ColorType::Grayscale => 1,
        png::ColorType::GrayscaleAlpha => 2,
        png::ColorType::Rgb => 3,
        png::ColorType::Rgba => 4,
        png::ColorType::Indexed => {
            return Err(err("palette was not expanded".to_owned()));
        }
    };
    if info.bit_depth != png::BitDepth::Eight {
        return Err(err(format!(
            "unexpected bit depth {:?} after normalisation",
            info.bit_depth
        )));
    }
    let line = info.line_size;
    if line < w as usize * channels || raw.len() < line * h as usize {
        return Err(err("decoded buffer shorter than its dimensions".to_owned()));
    }
    rgb.clear();
    rgb.reserve(n);
    for row in raw.chunks(line).take(h as usize) {
        for px in row[..w as usize * channels].chunks_exact(channels) {
            match channels {
                1 | 2 => rgb.extend_from_slice(&[px[0], px[0], px[0]]),
                _ => rgb.extend_from_slice(&px[..3]),
            }
        }
    }
    Ok((w, h))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_dht_is_well_formed() {
        let seg = &DEFAULT_DHT_SEGMENT;
        assert_eq!(&seg[..2], &[0xff, 0xc4]);
        assert_eq!(
            usize::from(u16::from_be_bytes([seg[2], seg[3]])) + 2,
            seg.len()
        );
        // Each table's value count equals the sum of its code-length counts.
        let mut pos = 4;
        for id in [0x00, 0x10, 0x01, 0x11] {
            assert_eq!(seg[pos], id);
            let n: usize = seg[pos + 1..pos + 17].iter().map(|&b| usize::from(b)).sum();
            pos += 17 + n;
        }
        assert_eq!(pos, seg.len());
    }

    #[test]
    fn header_scan_rejects_garbage() {
        assert!(scan_jpeg_header(&[]).is_err());
        assert!(scan_jpeg_header(&[0xff, 0xd8]).is_err());
        assert!(scan_jpeg_header(&[0xff, 0xd8, 0xff, 0xe0, 0x00, 0x40, 0, 0]).is_err());
        assert!(scan_jpeg_header(&[0xff, 0xd8, 0xff, 0xe0, 0x00, 0x01, 0xff, 0xda]).is_err());
        let ok = [0xff, 0xd8, 0xff, 0xe0, 0x00, 0x02, 0xff, 0xff, 0xda, 0x00];
        assert_eq!(
            scan_jpeg_header(&ok).unwrap(),
            JpegHeaderScan {
                has_dht: false,
                sos_offset: 7
            }
        );
    }
}
