//! Crop + resize + normalise against an independent f64 reference and analytical cases.

use awm_camera::{
    CameraError, IMAGENET_MEAN, IMAGENET_STD, Layout, Norm, PreprocessConfig, Preprocessor, Roi,
};

/// PyTorch `F.interpolate(mode="bilinear", align_corners=False, antialias=False)` written out
/// directly (per output pixel, in f64, from `upsample_bilinear2d`'s source-index rule), on the
/// ROI of a packed RGB8 image. Returns `[c][oy][ox]` on the [0, 255] scale.
fn reference(
    rgb: &[u8],
    w: usize,
    roi: (usize, usize, usize, usize),
    ow: usize,
    oh: usize,
) -> Vec<f64> {
    let (rx, ry, rw, rh) = roi;
    let px = |x: usize, y: usize, c: usize| f64::from(rgb[((ry + y) * w + rx + x) * 3 + c]);
    let src = |o: usize, in_len: usize, out_len: usize| {
        let s = (in_len as f64 / out_len as f64) * (o as f64 + 0.5) - 0.5;
        let s = if s < 0.0 { 0.0 } else { s };
        let i0 = (s as usize).min(in_len - 1);
        let i1 = if i0 < in_len - 1 { i0 + 1 } else { i0 };
        (i0, i1, s - i0 as f64)
    };
    let mut out = vec![0.0; 3 * ow * oh];
    for c in 0..3 {
        for oy in 0..oh {
            let (y0, y1, ly) = src(oy, rh, oh);
            for ox in 0..ow {
                let (x0, x1, lx) = src(ox, rw, ow);
                let v = (1.0 - ly) * ((1.0 - lx) * px(x0, y0, c) + lx * px(x1, y0, c))
                    + ly * ((1.0 - lx) * px(x0, y1, c) + lx * px(x1, y1, c));
                out[(c * oh + oy) * ow + ox] = v;
            }
        }
    }
    out
}

fn pseudo_random_image(w: usize, h: usize, seed: u32) -> Vec<u8> {
    let mut s = seed.max(1);
    (0..w * h * 3)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s >> 24) as u8
        })
        .collect()
}

fn cfg(roi: Option<Roi>, ow: u32, oh: u32, layout: Layout, norm: Norm) -> PreprocessConfig {
    PreprocessConfig {
        roi,
        out_w: ow,
        out_h: oh,
        layout,
        norm,
    }
}

#[test]
fn matches_naive_f64_reference_down_and_up() {
    let cases: &[(usize, usize, Option<Roi>, u32, u32)] = &[
        (640, 480, None, 224, 224),
        (1280, 720, None, 224, 224),
        (
            640,
            480,
            Some(Roi {
                x: 100,
                y: 40,
                w: 400,
                h: 400,
            }),
            224,
            224,
        ),
        (50, 30, None, 224, 224), // upscale
        (
            97,
            61,
            Some(Roi {
                x: 3,
                y: 5,
                w: 13,
                h: 50,
            }),
            31,
            7,
        ),
        (7, 5, None, 7, 5), // identity
        (1, 1, None, 4, 3),
    ];
    for (i, &(w, h, roi, ow, oh)) in cases.iter().enumerate() {
        let img = pseudo_random_image(w, h, i as u32 + 1);
        let r = roi.unwrap_or(Roi {
            x: 0,
            y: 0,
            w: w as u32,
            h: h as u32,
        });
        let want = reference(
            &img,
            w,
            (r.x as usize, r.y as usize, r.w as usize, r.h as usize),
            ow as usize,
            oh as usize,
        );
        let mut p = Preprocessor::new(cfg(roi, ow, oh, Layout::Nchw, Norm::Raw)).unwrap();
        let mut out = vec![0.0f32; p.output_len()];
        p.process(&img, w as u32, h as u32, &mut out).unwrap();
        let max = out
            .iter()
            .zip(&want)
            .map(|(a, b)| (f64::from(*a) - b).abs())
            .fold(0.0, f64::max);
        assert!(
            max < 2e-3,
            "case {i}: max abs error {max} on the [0,255] scale"
        );

        // Same frame twice (row cache reset) and NHWC give the same numbers, transposed.
        let mut again = vec![0.0f32; out.len()];
        p.process(&img, w as u32, h as u32, &mut again).unwrap();
        assert_eq!(out, again);
        let mut q = Preprocessor::new(cfg(roi, ow, oh, Layout::Nhwc, Norm::Raw)).unwrap();
        let mut nhwc = vec![0.0f32; out.len()];
        q.process(&img, w as u32, h as u32, &mut nhwc).unwrap();
        let plane = (ow * oh) as usize;
        for j in 0..plane {
            for c in 0..3 {
                assert_eq!(nhwc[j * 3 + c], out[c * plane + j]);
            }
        }
    }
}

#[test]
fn constant_image_stays_constant() {
    let (w, h) = (333usize, 211usize);
    let img: Vec<u8> = (0..w * h).flat_map(|_| [10u8, 128, 250]).collect();
    let mut p = Preprocessor::new(cfg(None, 224, 224, Layout::Nchw, Norm::Unit)).unwrap();
    let mut out = vec![0.0f32; p.output_len()];
    p.process(&img, w as u32, h as u32, &mut out).unwrap();
    let plane = 224 * 224;
    for (c, v) in [10.0f32, 128.0, 250.0].iter().enumerate() {
        for x in &out[c * plane..(c + 1) * plane] {
            assert!((x - v / 255.0).abs() < 1e-6, "channel {c}: {x}");
        }
    }
}

#[test]
fn linear_gradient_is_reproduced_exactly_at_interior_points() {
    // f(x, y) = x + 2y + 3 (max 99 + 118 + 3 = 220), different per channel by an offset.
    let (w, h) = (100usize, 60usize);
    let mut img = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            let f = (x + 2 * y + 3) as u8;
            img.extend_from_slice(&[f, f + 1, f + 2]);
        }
    }
    for (ow, oh) in [(224u32, 224u32), (37, 23), (50, 30)] {
        let mut p = Preprocessor::new(cfg(None, ow, oh, Layout::Nhwc, Norm::Raw)).unwrap();
        let mut out = vec![0.0f32; p.output_len()];
        p.process(&img, w as u32, h as u32, &mut out).unwrap();
        let mut checked = 0;
        for oy in 0..oh as usize {
            let sy = (oy as f64 + 0.5) * h as f64 / f64::from(oh) - 0.5;
            for ox in 0..ow as usize {
                let sx = (ox as f64 + 0.5) * w as f64 / f64::from(ow) - 0.5;
                if !(0.0..=(w - 1) as f64).contains(&sx) || !(0.0..=(h - 1) as f64).contains(&sy) {
                    continue; // clamped at the border: not linear there
                }
                let want = sx + 2.0 * sy + 3.0;
                for c in 0..3 {
                    let got = f64::from(out[(oy * ow as usize + ox) * 3 + c]);
                    assert!(
                        (got - want - c as f64).abs() < 1e-3,
                        "{ow}x{oh} at ({ox},{oy}) c{c}: {got} vs {want}"
                    );
                }
                checked += 1;
            }
        }
        assert!(checked > (ow * oh) as usize / 2);
    }
}

#[test]
fn two_x_downscale_of_a_checkerboard_is_flat_grey() {
    // 1-px checkerboard 448x448 → 224x224: every output sample sits at the centre of a 2x2 block.
    let n = 448usize;
    let img: Vec<u8> = (0..n * n)
        .flat_map(|i| {
            let v = if (i % n + i / n).is_multiple_of(2) {
                255
            } else {
                0
            };
            [v, v, v]
        })
        .collect();
    let mut p = Preprocessor::new(cfg(None, 224, 224, Layout::Nhwc, Norm::Raw)).unwrap();
    let mut out = vec![0.0f32; p.output_len()];
    p.process(&img, n as u32, n as u32, &mut out).unwrap();
    assert!(out.iter().all(|&v| (v - 127.5).abs() < 1e-4));
    let mut q = Preprocessor::new(cfg(None, 224, 224, Layout::Nhwc, Norm::Raw)).unwrap();
    let mut u8out = vec![0u8; q.output_len()];
    q.process_u8(&img, n as u32, n as u32, &mut u8out).unwrap();
    assert!(u8out.iter().all(|&v| v == 128), "127.5 rounds half up");
}

#[test]
fn imagenet_normalisation_and_nchw_planes() {
    // A 2x2 image resized to itself: values pass through unchanged before normalisation.
    let img = [0u8, 255, 128, 10, 20, 30, 255, 0, 64, 1, 2, 3];
    let mut p = Preprocessor::new(cfg(None, 2, 2, Layout::Nchw, Norm::ImageNet)).unwrap();
    let mut out = [0.0f32; 12];
    p.process(&img, 2, 2, &mut out).unwrap();
    for px in 0..4 {
        for c in 0..3 {
            let want = (f32::from(img[px * 3 + c]) / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
            assert!((out[c * 4 + px] - want).abs() < 1e-5, "px {px} c {c}");
        }
    }
    let custom = Norm::MeanStd {
        mean: [0.5; 3],
        std: [0.5; 3],
    };
    let mut q = Preprocessor::new(cfg(None, 2, 2, Layout::Nhwc, custom)).unwrap();
    q.process(&img, 2, 2, &mut out).unwrap();
    assert!((out[0] + 1.0).abs() < 1e-6 && (out[1] - 1.0).abs() < 1e-6);
}

#[test]
fn roi_crop_selects_the_region() {
    // ROI equal to output size: exactly the cropped pixels.
    let (w, h) = (20usize, 10usize);
    let img = pseudo_random_image(w, h, 99);
    let roi = Roi {
        x: 5,
        y: 3,
        w: 8,
        h: 4,
    };
    let mut p = Preprocessor::new(cfg(Some(roi), 8, 4, Layout::Nhwc, Norm::Raw)).unwrap();
    let mut out = vec![0u8; p.output_len()];
    p.process_u8(&img, w as u32, h as u32, &mut out).unwrap();
    for y in 0..4 {
        for x in 0..8 {
            let s = ((3 + y) * w + 5 + x) * 3;
            assert_eq!(&out[(y * 8 + x) * 3..(y * 8 + x) * 3 + 3], &img[s..s + 3]);
        }
    }
}

#[test]
fn roi_validation_errors() {
    let ok = Roi {
        x: 10,
        y: 10,
        w: 100,
        h: 100,
    };
    assert!(ok.validate(110, 110).is_ok());
    for (roi, needle) in [
        (
            Roi {
                x: 11,
                y: 10,
                w: 100,
                h: 100,
            },
            "x + w exceeds",
        ),
        (
            Roi {
                x: 10,
                y: 11,
                w: 100,
                h: 100,
            },
            "y + h exceeds",
        ),
        (
            Roi {
                x: 0,
                y: 0,
                w: 0,
                h: 5,
            },
            "non-zero",
        ),
        (
            Roi {
                x: u32::MAX,
                y: 0,
                w: 2,
                h: 5,
            },
            "x + w exceeds",
        ),
    ] {
        let e = roi.validate(110, 110).unwrap_err();
        assert!(matches!(e, CameraError::Roi { .. }));
        let msg = e.to_string();
        assert!(msg.contains(needle) && msg.contains("110x110"), "{msg}");
    }
    // Through the preprocessor: at construction with a known size, or at the first frame.
    let c = cfg(
        Some(Roi {
            x: 600,
            y: 0,
            w: 100,
            h: 100,
        }),
        224,
        224,
        Layout::Nchw,
        Norm::Unit,
    );
    assert!(matches!(
        Preprocessor::with_input_size(c, 640, 480),
        Err(CameraError::Roi { .. })
    ));
    let mut p = Preprocessor::new(c).unwrap();
    let img = vec![0u8; 640 * 480 * 3];
    let mut out = vec![0.0; p.output_len()];
    assert!(matches!(
        p.process(&img, 640, 480, &mut out),
        Err(CameraError::Roi { .. })
    ));
    // The same ROI fits a bigger frame; the preprocessor re-prepares for it.
    let big = vec![0u8; 1280 * 720 * 3];
    p.process(&big, 1280, 720, &mut out).unwrap();
    assert!(matches!(
        Preprocessor::new(cfg(
            Some(Roi {
                x: 0,
                y: 0,
                w: 0,
                h: 1
            }),
            224,
            224,
            Layout::Nchw,
            Norm::Unit
        )),
        Err(CameraError::Config(_))
    ));
}
