//! Times `Preprocessor::process` (crop-free bilinear resize to 224×224, NCHW f32, ImageNet
//! normalisation) on 640×480 and 1280×720 RGB8 frames, next to an anchor measured in the same
//! run: a straightforward per-pixel f64 bilinear with the same definition.
//!
//! `cargo run --release -p awm-camera --example resize_cost [iterations]`

use std::hint::black_box;
use std::time::Instant;

use awm_camera::{IMAGENET_MEAN, IMAGENET_STD, PreprocessConfig, Preprocessor};

/// The anchor: PyTorch-style bilinear (`align_corners=False`) per output pixel in f64, NCHW,
/// ImageNet-normalised, coordinates recomputed every pixel.
fn naive(rgb: &[u8], w: usize, h: usize, ow: usize, oh: usize, out: &mut [f32]) {
    let src = |o: usize, n: usize, on: usize| {
        let s = ((o as f64 + 0.5) * n as f64 / on as f64 - 0.5).max(0.0);
        let i0 = (s as usize).min(n - 1);
        (i0, (i0 + 1).min(n - 1), s - i0 as f64)
    };
    for c in 0..3 {
        for oy in 0..oh {
            let (y0, y1, ly) = src(oy, h, oh);
            for ox in 0..ow {
                let (x0, x1, lx) = src(ox, w, ow);
                let p = |x: usize, y: usize| f64::from(rgb[(y * w + x) * 3 + c]);
                let v = (1.0 - ly) * ((1.0 - lx) * p(x0, y0) + lx * p(x1, y0))
                    + ly * ((1.0 - lx) * p(x0, y1) + lx * p(x1, y1));
                out[(c * oh + oy) * ow + ox] =
                    ((v / 255.0 - f64::from(IMAGENET_MEAN[c])) / f64::from(IMAGENET_STD[c])) as f32;
            }
        }
    }
}

fn stats(mut us: Vec<f64>) -> (f64, f64, f64) {
    us.sort_by(f64::total_cmp);
    let q = |p: f64| us[((us.len() - 1) as f64 * p).round() as usize];
    (q(0.5), q(0.99), us[us.len() - 1])
}

fn time(iters: usize, mut f: impl FnMut()) -> (f64, f64, f64) {
    for _ in 0..iters / 10 + 5 {
        f();
    }
    let mut us = Vec::with_capacity(iters);
    for _ in 0..iters {
        let t = Instant::now();
        f();
        us.push(t.elapsed().as_secs_f64() * 1e6);
    }
    stats(us)
}

fn main() {
    let iters: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(2000);
    println!(
        "Preprocessor::process vs naive f64 bilinear anchor, {iters} iterations after warm-up (µs)"
    );
    println!(
        "{:<12} {:>9} {:>9} {:>9} | {:>9} {:>9} {:>9} | {:>7}",
        "input", "p50", "p99", "max", "naive p50", "p99", "max", "ratio"
    );
    for (w, h) in [(640usize, 480usize), (1280, 720)] {
        let rgb: Vec<u8> = (0..w * h * 3)
            .map(|i| ((i * 2_654_435_761usize) >> 13) as u8)
            .collect();
        let mut p = Preprocessor::new(PreprocessConfig::default()).expect("valid config");
        let mut out = vec![0.0f32; p.output_len()];
        let mut ref_out = vec![0.0f32; p.output_len()];
        let fast = time(iters, || {
            p.process(black_box(&rgb), w as u32, h as u32, black_box(&mut out))
                .expect("process");
        });
        let slow = time(iters, || {
            naive(black_box(&rgb), w, h, 224, 224, black_box(&mut ref_out))
        });
        let max_err = out
            .iter()
            .zip(&ref_out)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        println!(
            "{:<12} {:>9.1} {:>9.1} {:>9.1} | {:>9.1} {:>9.1} {:>9.1} | {:>6.2}x   (max |diff| {max_err:.2e})",
            format!("{w}x{h}"),
            fast.0,
            fast.1,
            fast.2,
            slow.0,
            slow.1,
            slow.2,
            slow.0 / fast.0
        );
    }
}
