//! YUYV, MJPEG/JPEG and PNG conversions against hand-computed and constructed references.

use awm_camera::convert::{DEFAULT_DHT_SEGMENT, scan_jpeg_header, with_default_dht};
use awm_camera::{CameraError, mjpeg_to_rgb, png_to_rgb, yuyv_to_rgb, yuyv_to_rgb_strided};
use jpeg_encoder::{ColorType, Encoder, SamplingFactor};

// ---------------------------------------------------------------- YUYV

/// (Y, Cb, Cr) → RGB, worked out by hand from the BT.601 limited-range equations
/// R = 1.164383(Y-16) + 1.596027(Cr-128), G = 1.164383(Y-16) - 0.391762(Cb-128) - 0.812968(Cr-128),
/// B = 1.164383(Y-16) + 2.017232(Cb-128), rounded and clamped.
const HAND: [([u8; 3], [u8; 3]); 7] = [
    ([16, 128, 128], [0, 0, 0]),        // black
    ([235, 128, 128], [255, 255, 255]), // 1.164383 * 219 = 255.0
    ([126, 128, 128], [128, 128, 128]), // 1.164383 * 110 = 128.08
    ([81, 90, 240], [254, 0, 0]),       // R = 75.685 + 178.755 = 254.44
    ([145, 54, 34], [0, 255, 1]),       // G = 150.205 + 28.990 + 76.419 = 255.6 → 255; B = 0.93
    ([41, 240, 110], [0, 0, 255]),      // B = 29.110 + 225.930 = 255.04
    ([100, 200, 50], [0, 133, 243]),    // G = 97.808 - 28.207 + 63.412 = 133.01; B = 243.05
];

#[test]
fn yuyv_hand_computed_pixels() {
    // Each pixel pair shares one (U, V): put each reference colour in both pixels of a pair.
    let mut yuyv = Vec::new();
    for ([y, u, v], _) in HAND {
        yuyv.extend_from_slice(&[y, u, y, v]);
    }
    let (w, h) = (2 * HAND.len() as u32, 1);
    let mut rgb = vec![0u8; (w * h * 3) as usize];
    yuyv_to_rgb(&yuyv, w, h, &mut rgb).unwrap();
    for (i, (_, want)) in HAND.iter().enumerate() {
        assert_eq!(&rgb[i * 6..i * 6 + 3], want, "pixel pair {i}, left");
        assert_eq!(&rgb[i * 6 + 3..i * 6 + 6], want, "pixel pair {i}, right");
    }
}

#[test]
fn yuyv_pair_shares_chroma_but_not_luma() {
    // Y0 = 16 (black), Y1 = 235 (white), neutral chroma; 2x2 image, second row swapped.
    let yuyv = [16, 128, 235, 128, 235, 128, 16, 128];
    let mut rgb = [0u8; 12];
    yuyv_to_rgb(&yuyv, 2, 2, &mut rgb).unwrap();
    assert_eq!(rgb, [0, 0, 0, 255, 255, 255, 255, 255, 255, 0, 0, 0]);
}

/// BT.601 limited-range RGB → YCbCr, rounded (the inverse of the decoder's equations).
fn rgb_to_ycbcr(rgb: [u8; 3]) -> [u8; 3] {
    let [r, g, b] = rgb.map(|v| f64::from(v) / 255.0);
    let y = 0.299 * r + 0.587 * g + 0.114 * b;
    let cb = (b - y) / 1.772;
    let cr = (r - y) / 1.402;
    [16.0 + 219.0 * y, 128.0 + 224.0 * cb, 128.0 + 224.0 * cr]
        .map(|v| v.round().clamp(0.0, 255.0) as u8)
}

#[test]
fn yuyv_round_trip_of_known_colours() {
    let colours: [[u8; 3]; 10] = [
        [0, 0, 0],
        [255, 255, 255],
        [255, 0, 0],
        [0, 255, 0],
        [0, 0, 255],
        [255, 255, 0],
        [0, 255, 255],
        [255, 0, 255],
        [128, 128, 128],
        [200, 120, 40],
    ];
    let mut yuyv = Vec::new();
    for c in colours {
        let [y, u, v] = rgb_to_ycbcr(c);
        yuyv.extend_from_slice(&[y, u, y, v]);
    }
    let w = 2 * colours.len() as u32;
    let mut rgb = vec![0u8; w as usize * 3];
    yuyv_to_rgb(&yuyv, w, 1, &mut rgb).unwrap();
    for (i, c) in colours.iter().enumerate() {
        for k in 0..2 {
            let got = &rgb[(2 * i + k) * 3..(2 * i + k) * 3 + 3];
            for ch in 0..3 {
                let d = (i32::from(got[ch]) - i32::from(c[ch])).abs();
                // 8-bit quantisation of Y/Cb/Cr costs up to ~2 levels after the 1.16-2.02x gains.
                assert!(d <= 2, "colour {c:?} came back as {got:?}");
            }
        }
    }
}

#[test]
fn yuyv_size_errors() {
    let mut rgb = vec![0u8; 4 * 2 * 3];
    let e = yuyv_to_rgb(&[0; 15], 4, 2, &mut rgb).unwrap_err();
    assert!(
        matches!(
            e,
            CameraError::BufferSize {
                expected: 16,
                actual: 15,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("4x2"), "{e}");
    assert!(yuyv_to_rgb(&[0; 17], 4, 2, &mut rgb).is_err());
    assert!(matches!(
        yuyv_to_rgb(&[0; 12], 3, 2, &mut [0; 18]),
        Err(CameraError::Dimensions { .. })
    ));
    assert!(matches!(
        yuyv_to_rgb(&[], 0, 2, &mut []),
        Err(CameraError::Dimensions { .. })
    ));
    assert!(yuyv_to_rgb(&[0; 16], 4, 2, &mut [0; 23]).is_err());
    assert!(yuyv_to_rgb(&[0; 16], u32::MAX - 1, u32::MAX, &mut rgb).is_err());
}

#[test]
fn yuyv_strided_skips_padding() {
    // 2x2 with 4 bytes of padding per row.
    let yuyv = [235, 128, 235, 128, 9, 9, 9, 9, 16, 128, 16, 128];
    let mut rgb = [0u8; 12];
    yuyv_to_rgb_strided(&yuyv, 2, 2, 8, &mut rgb).unwrap();
    assert_eq!(rgb, [255, 255, 255, 255, 255, 255, 0, 0, 0, 0, 0, 0]);
    assert!(yuyv_to_rgb_strided(&yuyv[..11], 2, 2, 8, &mut rgb).is_err());
    assert!(yuyv_to_rgb_strided(&yuyv, 2, 2, 3, &mut rgb).is_err());
}

// ---------------------------------------------------------------- JPEG

/// A smooth test image (gradients; JPEG-friendly so the tolerance can be tight).
fn smooth_image(w: usize, h: usize) -> Vec<u8> {
    let mut v = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            v.push((x * 255 / (w - 1)) as u8);
            v.push((y * 255 / (h - 1)) as u8);
            v.push(((x + y) * 255 / (w + h - 2)) as u8);
        }
    }
    v
}

fn encode_jpeg(rgb: &[u8], w: u16, h: u16, sampling: SamplingFactor) -> Vec<u8> {
    let mut out = Vec::new();
    let mut enc = Encoder::new(&mut out, 95);
    enc.set_sampling_factor(sampling);
    enc.encode(rgb, w, h, ColorType::Rgb).unwrap();
    out
}

/// Removes every DHT segment before the first SOS, as UVC cameras send MJPEG.
fn strip_dht(jpeg: &[u8]) -> Vec<u8> {
    let mut out = jpeg[..2].to_vec();
    let mut pos = 2;
    loop {
        assert_eq!(jpeg[pos], 0xff);
        let marker = jpeg[pos + 1];
        if marker == 0xda {
            out.extend_from_slice(&jpeg[pos..]);
            return out;
        }
        let len = usize::from(u16::from_be_bytes([jpeg[pos + 2], jpeg[pos + 3]]));
        if marker != 0xc4 {
            out.extend_from_slice(&jpeg[pos..pos + 2 + len]);
        }
        pos += 2 + len;
    }
}

fn max_abs_diff(a: &[u8], b: &[u8]) -> (u8, f64) {
    assert_eq!(a.len(), b.len());
    let mut max = 0u8;
    let mut sum = 0u64;
    for (x, y) in a.iter().zip(b) {
        let d = x.abs_diff(*y);
        max = max.max(d);
        sum += u64::from(d);
    }
    (max, sum as f64 / a.len() as f64)
}

#[test]
fn jpeg_decodes_close_to_the_encoded_image() {
    let (w, h) = (64usize, 48usize);
    let img = smooth_image(w, h);
    for (sampling, max_tol, mean_tol) in [
        (SamplingFactor::F_1_1, 8, 1.5),
        (SamplingFactor::F_2_1, 12, 2.0),
        (SamplingFactor::F_2_2, 12, 2.5),
    ] {
        let jpeg = encode_jpeg(&img, w as u16, h as u16, sampling);
        let mut rgb = Vec::new();
        let (dw, dh) = mjpeg_to_rgb(&jpeg, &mut rgb).unwrap();
        assert_eq!((dw, dh), (w as u32, h as u32));
        let (max, mean) = max_abs_diff(&rgb, &img);
        assert!(max <= max_tol && mean <= mean_tol, "max {max}, mean {mean}");
    }
}

#[test]
fn mjpeg_without_dht_gets_the_standard_tables() {
    let (w, h) = (48usize, 32usize);
    let img = smooth_image(w, h);
    // 4:2:2, as UVC MJPEG is.
    let jpeg = encode_jpeg(&img, w as u16, h as u16, SamplingFactor::F_2_1);
    let stripped = strip_dht(&jpeg);
    assert!(scan_jpeg_header(&jpeg).unwrap().has_dht);
    assert!(!scan_jpeg_header(&stripped).unwrap().has_dht);
    assert!(stripped.len() < jpeg.len());

    let fixed = with_default_dht(&stripped).unwrap();
    assert!(scan_jpeg_header(&fixed).unwrap().has_dht);
    assert_eq!(fixed.len(), stripped.len() + DEFAULT_DHT_SEGMENT.len());
    assert!(matches!(
        with_default_dht(&jpeg).unwrap(),
        std::borrow::Cow::Borrowed(_)
    ));

    // The encoder used the standard Annex K tables, so the repaired stream decodes identically.
    let (mut a, mut b) = (Vec::new(), Vec::new());
    mjpeg_to_rgb(&jpeg, &mut a).unwrap();
    mjpeg_to_rgb(&stripped, &mut b).unwrap();
    assert_eq!(a, b);
    assert!(max_abs_diff(&b, &img).0 <= 12);
}

#[test]
fn grayscale_jpeg_comes_out_as_rgb() {
    let (w, h) = (16u16, 16u16);
    let gray: Vec<u8> = (0..256).map(|i| i as u8).collect();
    let mut jpeg = Vec::new();
    Encoder::new(&mut jpeg, 95)
        .encode(&gray, w, h, ColorType::Luma)
        .unwrap();
    let mut rgb = Vec::new();
    assert_eq!(mjpeg_to_rgb(&jpeg, &mut rgb).unwrap(), (16, 16));
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        assert!(px[0] == px[1] && px[1] == px[2], "pixel {i}: {px:?}");
        assert!(
            px[0].abs_diff(gray[i]) <= 6,
            "pixel {i}: {} vs {}",
            px[0],
            gray[i]
        );
    }
}

#[test]
fn corrupt_jpeg_is_an_error_not_a_panic() {
    let img = smooth_image(32, 32);
    let jpeg = encode_jpeg(&img, 32, 32, SamplingFactor::F_2_1);
    let mut rgb = Vec::new();
    for bad in [
        &[][..],
        &[0xff],
        &[0xff, 0xd8],
        &jpeg[1..],
        &b"not a jpeg at all"[..],
    ] {
        let e = mjpeg_to_rgb(bad, &mut rgb).unwrap_err();
        assert!(matches!(e, CameraError::Jpeg { .. }), "{e}");
    }
    // Truncated in the header and in the scan.
    for cut in [20, jpeg.len() / 2, jpeg.len() - 40] {
        let e = mjpeg_to_rgb(&jpeg[..cut], &mut rgb).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains(&format!("{cut} bytes")), "{msg}");
    }
    // Arbitrary byte damage anywhere: an error or a picture, never a panic.
    let mut state = 0x1234_5678u32;
    for _ in 0..300 {
        let mut d = jpeg.clone();
        for _ in 0..4 {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            let i = state as usize % d.len();
            d[i] = (state >> 8) as u8;
        }
        let _ = mjpeg_to_rgb(&d, &mut rgb);
    }
}

// ---------------------------------------------------------------- PNG

fn encode_png(data: &[u8], w: u32, h: u32, color: png::ColorType, depth: png::BitDepth) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(color);
        enc.set_depth(depth);
        let mut wr = enc.write_header().unwrap();
        wr.write_image_data(data).unwrap();
    }
    out
}

#[test]
fn png_colour_types_to_rgb() {
    let rgb_src: Vec<u8> = (0..2 * 2 * 3).map(|i| (i * 20) as u8).collect();
    let mut out = Vec::new();
    let png_rgb = encode_png(&rgb_src, 2, 2, png::ColorType::Rgb, png::BitDepth::Eight);
    assert_eq!(png_to_rgb(&png_rgb, &mut out).unwrap(), (2, 2));
    assert_eq!(out, rgb_src);

    let rgba: Vec<u8> = [1, 2, 3, 255, 4, 5, 6, 0].to_vec();
    let png_rgba = encode_png(&rgba, 2, 1, png::ColorType::Rgba, png::BitDepth::Eight);
    png_to_rgb(&png_rgba, &mut out).unwrap();
    assert_eq!(out, [1, 2, 3, 4, 5, 6]);

    let png_gray = encode_png(
        &[10, 200],
        2,
        1,
        png::ColorType::Grayscale,
        png::BitDepth::Eight,
    );
    png_to_rgb(&png_gray, &mut out).unwrap();
    assert_eq!(out, [10, 10, 10, 200, 200, 200]);

    let g16 = [0x12, 0x34, 0xff, 0xff];
    let png_g16 = encode_png(
        &g16,
        2,
        1,
        png::ColorType::Grayscale,
        png::BitDepth::Sixteen,
    );
    png_to_rgb(&png_g16, &mut out).unwrap();
    assert_eq!(out, [0x12, 0x12, 0x12, 0xff, 0xff, 0xff]);

    let e = png_to_rgb(&png_rgb[..png_rgb.len() - 20], &mut out).unwrap_err();
    assert!(matches!(e, CameraError::Png { .. }), "{e}");
    assert!(png_to_rgb(b"\x89PNG\r\n\x1a\nxxxx", &mut out).is_err());
}
