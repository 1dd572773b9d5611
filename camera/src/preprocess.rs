//! Crop and resize to the policy's input (224×224 by default) with the layout and normalisation
//! the policy graph declares, into a caller-owned buffer, without allocating per frame.
//!
//! # Exact definition
//!
//! Let the source be the ROI (`x, y, w, h` in frame pixels; the whole frame when there is none),
//! of size `in_w × in_h`, and the output `out_w × out_h`. As PyTorch's
//! `F.interpolate(mode="bilinear", align_corners=False, antialias=False)`:
//!
//! ```text
//! scale_x = in_w / out_w
//! sx      = max(0, (ox + 0.5) * scale_x - 0.5)          (half-pixel centres, clamped at 0)
//! x0      = min(floor(sx), in_w - 1),  x1 = min(x0 + 1, in_w - 1),  ax = sx - x0
//! (the same for y)
//! v       = (1-ay) * ((1-ax) p[y0][x0] + ax p[y0][x1]) + ay * ((1-ax) p[y1][x0] + ax p[y1][x1])
//! ```
//!
//! computed in `f32` (separably: rows first, then columns — equal to the formula up to `f32`
//! rounding). No anti-aliasing: downscaling by more than 2× samples, as PyTorch does with
//! `antialias=False`.
//!
//! Normalisation per channel `c` (RGB order) of the value `v` in `[0, 255]`:
//! [`Norm::Unit`] `v/255`; [`Norm::ImageNet`] `(v/255 - mean[c]) / std[c]` with
//! [`IMAGENET_MEAN`] / [`IMAGENET_STD`]; [`Norm::MeanStd`] the same with given constants;
//! [`Norm::Raw`] `v` itself. `u8` output ([`Preprocessor::process_u8`]) is `v` rounded half up
//! and requires [`Norm::Raw`].

use crate::CameraError;
use crate::frame::image_len;

/// ImageNet channel means (RGB), on the `[0, 1]` scale.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB), on the `[0, 1]` scale.
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// A region of interest in source-frame pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Roi {
    /// Left edge.
    pub x: u32,
    /// Top edge.
    pub y: u32,
    /// Width (> 0).
    pub w: u32,
    /// Height (> 0).
    pub h: u32,
}

impl Roi {
    /// Checks that the ROI is non-empty and lies inside a `width × height` frame.
    pub fn validate(&self, width: u32, height: u32) -> Result<(), CameraError> {
        let err = |reason| CameraError::Roi {
            x: self.x,
            y: self.y,
            w: self.w,
            h: self.h,
            width,
            height,
            reason,
        };
        if self.w == 0 || self.h == 0 {
            return Err(err("ROI width and height must be non-zero"));
        }
        match self.x.checked_add(self.w) {
            Some(r) if r <= width => {}
            _ => return Err(err("x + w exceeds the frame width")),
        }
        match self.y.checked_add(self.h) {
            Some(b) if b <= height => {}
            _ => return Err(err("y + h exceeds the frame height")),
        }
        Ok(())
    }
}

/// Output tensor layout (batch of one).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Layout {
    /// `[1, 3, H, W]`: planar R, G, B.
    Nchw,
    /// `[1, H, W, 3]`: interleaved RGB.
    Nhwc,
}

/// Per-channel normalisation of the interpolated value `v ∈ [0, 255]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Norm {
    /// `v / 255`, in `[0, 1]`.
    Unit,
    /// `(v/255 - IMAGENET_MEAN[c]) / IMAGENET_STD[c]`.
    ImageNet,
    /// `(v/255 - mean[c]) / std[c]`.
    MeanStd {
        /// Channel means on the `[0, 1]` scale.
        mean: [f32; 3],
        /// Channel standard deviations on the `[0, 1]` scale (non-zero).
        std: [f32; 3],
    },
    /// `v` unchanged, in `[0, 255]` (the only choice for `u8` output).
    Raw,
}

impl Norm {
    /// `(scale, bias)` per channel such that the output is `v * scale + bias`.
    fn affine(&self) -> Result<([f32; 3], [f32; 3]), CameraError> {
        let from_mean_std = |mean: [f32; 3], std: [f32; 3]| {
            let mut scale = [0.0; 3];
            let mut bias = [0.0; 3];
            for c in 0..3 {
                if !(std[c].is_finite() && std[c] != 0.0 && mean[c].is_finite()) {
                    return Err(CameraError::Config(format!(
                        "normalisation channel {c}: mean {} / std {} must be finite with std != 0",
                        mean[c], std[c]
                    )));
                }
                scale[c] = 1.0 / (255.0 * std[c]);
                bias[c] = -mean[c] / std[c];
            }
            Ok((scale, bias))
        };
        match *self {
            Norm::Unit => Ok(([1.0 / 255.0; 3], [0.0; 3])),
            Norm::ImageNet => from_mean_std(IMAGENET_MEAN, IMAGENET_STD),
            Norm::MeanStd { mean, std } => from_mean_std(mean, std),
            Norm::Raw => Ok(([1.0; 3], [0.0; 3])),
        }
    }
}

/// What the policy's image input wants.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PreprocessConfig {
    /// Crop before resizing; `None` for the whole frame.
    pub roi: Option<Roi>,
    /// Output width.
    pub out_w: u32,
    /// Output height.
    pub out_h: u32,
    /// Output layout.
    pub layout: Layout,
    /// Normalisation.
    pub norm: Norm,
}

impl Default for PreprocessConfig {
    /// 224×224, NCHW, ImageNet normalisation, whole frame.
    fn default() -> Self {
        Self {
            roi: None,
            out_w: 224,
            out_h: 224,
            layout: Layout::Nchw,
            norm: Norm::ImageNet,
        }
    }
}

impl PreprocessConfig {
    /// Elements of the output tensor (`3 * out_w * out_h`).
    pub fn output_len(&self) -> usize {
        3 * self.out_w as usize * self.out_h as usize
    }
}

/// One axis of the resize: for each output index, the two source indices and the weight of the
/// second.
#[derive(Debug)]
struct Axis {
    i0: Vec<usize>,
    i1: Vec<usize>,
    w1: Vec<f32>,
}

impl Axis {
    fn with_len(n: usize) -> Self {
        Self {
            i0: vec![0; n],
            i1: vec![0; n],
            w1: vec![0.0; n],
        }
    }

    /// Fills the tables for `in_len → out_len` (the table length), offsetting source indices by
    /// `offset`; no allocation. Index math in f64 so that tables match the f64 definition.
    fn fill(&mut self, in_len: u32, offset: u32) {
        let out_len = self.i0.len();
        let scale = f64::from(in_len) / out_len as f64;
        let last = in_len as usize - 1;
        for o in 0..out_len {
            let s = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (s.floor() as usize).min(last);
            let i1 = (i0 + 1).min(last);
            self.i0[o] = i0 + offset as usize;
            self.i1[o] = i1 + offset as usize;
            self.w1[o] = (s - i0 as f64) as f32;
        }
    }
}

/// Crop + bilinear resize + normalise, built once from a [`PreprocessConfig`]; see the module
/// docs for the exact definition. [`process`](Self::process) allocates nothing: the index and
/// weight tables and two row buffers are allocated at construction and re-filled in place if the
/// input frame size changes.
#[derive(Debug)]
pub struct Preprocessor {
    cfg: PreprocessConfig,
    scale: [f32; 3],
    bias: [f32; 3],
    /// Frame size the tables are built for.
    input: Option<(u32, u32)>,
    x: Axis,
    y: Axis,
    /// Horizontally interpolated source rows (`out_w * 3` floats each) and which source row each
    /// holds.
    row_a: Vec<f32>,
    row_b: Vec<f32>,
    row_a_src: usize,
    row_b_src: usize,
}

const NO_ROW: usize = usize::MAX;

impl Preprocessor {
    /// Validates `cfg` (non-zero output size, finite normalisation) and allocates the tables.
    pub fn new(cfg: PreprocessConfig) -> Result<Self, CameraError> {
        if cfg.out_w == 0 || cfg.out_h == 0 || cfg.out_w > 1 << 14 || cfg.out_h > 1 << 14 {
            return Err(CameraError::Config(format!(
                "output size {}x{} must be between 1x1 and 16384x16384",
                cfg.out_w, cfg.out_h
            )));
        }
        if let Some(roi) = cfg.roi
            && (roi.w == 0 || roi.h == 0)
        {
            return Err(CameraError::Config(format!(
                "ROI x={} y={} w={} h={} is empty",
                roi.x, roi.y, roi.w, roi.h
            )));
        }
        let (scale, bias) = cfg.norm.affine()?;
        let ow = cfg.out_w as usize;
        Ok(Self {
            scale,
            bias,
            input: None,
            x: Axis::with_len(ow),
            y: Axis::with_len(cfg.out_h as usize),
            row_a: vec![0.0; ow * 3],
            row_b: vec![0.0; ow * 3],
            row_a_src: NO_ROW,
            row_b_src: NO_ROW,
            cfg,
        })
    }

    /// As [`new`](Self::new), also validating the ROI against and building the tables for a
    /// `width × height` input.
    pub fn with_input_size(
        cfg: PreprocessConfig,
        width: u32,
        height: u32,
    ) -> Result<Self, CameraError> {
        let mut p = Self::new(cfg)?;
        p.prepare(width, height)?;
        Ok(p)
    }

    /// The configuration.
    pub fn config(&self) -> &PreprocessConfig {
        &self.cfg
    }

    /// Elements `process` writes: `3 * out_w * out_h`.
    pub fn output_len(&self) -> usize {
        self.cfg.output_len()
    }

    /// Builds the tables for a `width × height` input if they are not built for it already.
    /// Validates the ROI against the frame. Allocates nothing.
    pub fn prepare(&mut self, width: u32, height: u32) -> Result<(), CameraError> {
        if self.input == Some((width, height)) {
            return Ok(());
        }
        image_len("RGB8 frame", width, height, 3)?;
        let roi = match self.cfg.roi {
            Some(r) => {
                r.validate(width, height)?;
                r
            }
            None => Roi {
                x: 0,
                y: 0,
                w: width,
                h: height,
            },
        };
        self.x.fill(roi.w, roi.x);
        // x tables hold byte offsets within a row.
        for i in self.x.i0.iter_mut().chain(self.x.i1.iter_mut()) {
            *i *= 3;
        }
        self.y.fill(roi.h, roi.y);
        self.row_a_src = NO_ROW;
        self.row_b_src = NO_ROW;
        self.input = Some((width, height));
        Ok(())
    }

    fn check_input(&mut self, rgb: &[u8], width: u32, height: u32) -> Result<(), CameraError> {
        let expected = image_len("RGB8 frame", width, height, 3)?;
        if rgb.len() != expected {
            return Err(CameraError::BufferSize {
                what: "RGB8 input",
                width,
                height,
                expected,
                actual: rgb.len(),
            });
        }
        self.prepare(width, height)
    }

    fn check_output(&self, what: &'static str, actual: usize) -> Result<(), CameraError> {
        let expected = self.output_len();
        if actual != expected {
            return Err(CameraError::BufferSize {
                what,
                width: self.cfg.out_w,
                height: self.cfg.out_h,
                expected,
                actual,
            });
        }
        Ok(())
    }

    /// Horizontally interpolates source row `sy` into `dst`.
    fn fill_row(x: &Axis, rgb: &[u8], row_stride: usize, sy: usize, dst: &mut [f32]) {
        let row = &rgb[sy * row_stride..(sy + 1) * row_stride];
        for (((d, &i0), &i1), &w) in dst.chunks_exact_mut(3).zip(&x.i0).zip(&x.i1).zip(&x.w1) {
            let p0 = &row[i0..i0 + 3];
            let p1 = &row[i1..i1 + 3];
            for c in 0..3 {
                let a = f32::from(p0[c]);
                let b = f32::from(p1[c]);
                d[c] = a + w * (b - a);
            }
        }
    }

    /// Makes `row_a` hold source row `y0` and `row_b` hold `y1`, reusing what is cached.
    fn load_rows(&mut self, rgb: &[u8], row_stride: usize, y0: usize, y1: usize) {
        if self.row_a_src != y0 {
            if self.row_b_src == y0 {
                std::mem::swap(&mut self.row_a, &mut self.row_b);
                std::mem::swap(&mut self.row_a_src, &mut self.row_b_src);
            } else {
                Self::fill_row(&self.x, rgb, row_stride, y0, &mut self.row_a);
                self.row_a_src = y0;
            }
        }
        if y1 != y0 && self.row_b_src != y1 {
            Self::fill_row(&self.x, rgb, row_stride, y1, &mut self.row_b);
            self.row_b_src = y1;
        }
    }

    /// Runs the resize, calling `emit(oy, ox, [v_r, v_g, v_b])` with the interpolated values.
    #[inline(always)]
    fn run(&mut self, rgb: &[u8], width: u32, mut emit: impl FnMut(usize, usize, [f32; 3])) {
        let row_stride = width as usize * 3;
        // The cache is only valid within one frame.
        self.row_a_src = NO_ROW;
        self.row_b_src = NO_ROW;
        for oy in 0..self.cfg.out_h as usize {
            let (y0, y1, wy) = (self.y.i0[oy], self.y.i1[oy], self.y.w1[oy]);
            self.load_rows(rgb, row_stride, y0, y1);
            let a = &self.row_a;
            let b = if y1 == y0 { &self.row_a } else { &self.row_b };
            for (ox, (pa, pb)) in a.chunks_exact(3).zip(b.chunks_exact(3)).enumerate() {
                emit(
                    oy,
                    ox,
                    [
                        pa[0] + wy * (pb[0] - pa[0]),
                        pa[1] + wy * (pb[1] - pa[1]),
                        pa[2] + wy * (pb[2] - pa[2]),
                    ],
                );
            }
        }
    }

    /// Crops, resizes and normalises a packed RGB8 `width × height` frame into `out`
    /// (`3 * out_w * out_h` floats, in the configured layout). Allocates nothing.
    ///
    /// Errors: `rgb.len() != width*height*3`, wrong `out` length, ROI outside the frame.
    pub fn process(
        &mut self,
        rgb: &[u8],
        width: u32,
        height: u32,
        out: &mut [f32],
    ) -> Result<(), CameraError> {
        self.check_output("f32 output", out.len())?;
        self.check_input(rgb, width, height)?;
        let (scale, bias) = (self.scale, self.bias);
        let ow = self.cfg.out_w as usize;
        match self.cfg.layout {
            Layout::Nchw => {
                let plane = ow * self.cfg.out_h as usize;
                let (r, rest) = out.split_at_mut(plane);
                let (g, b) = rest.split_at_mut(plane);
                self.run(rgb, width, |oy, ox, v| {
                    let i = oy * ow + ox;
                    r[i] = v[0] * scale[0] + bias[0];
                    g[i] = v[1] * scale[1] + bias[1];
                    b[i] = v[2] * scale[2] + bias[2];
                });
            }
            Layout::Nhwc => {
                self.run(rgb, width, |oy, ox, v| {
                    let i = (oy * ow + ox) * 3;
                    for c in 0..3 {
                        out[i + c] = v[c] * scale[c] + bias[c];
                    }
                });
            }
        }
        Ok(())
    }

    /// As [`process`](Self::process) with `u8` output (`v` rounded half up); the configuration
    /// must use [`Norm::Raw`]. Allocates nothing on success.
    pub fn process_u8(
        &mut self,
        rgb: &[u8],
        width: u32,
        height: u32,
        out: &mut [u8],
    ) -> Result<(), CameraError> {
        if self.cfg.norm != Norm::Raw {
            return Err(CameraError::Config(format!(
                "u8 output needs Norm::Raw, the configuration has {:?}",
                self.cfg.norm
            )));
        }
        self.check_output("u8 output", out.len())?;
        self.check_input(rgb, width, height)?;
        let ow = self.cfg.out_w as usize;
        let plane = ow * self.cfg.out_h as usize;
        let layout = self.cfg.layout;
        // Interpolated values lie in [0, 255], so `+ 0.5` then truncation rounds half up.
        let q = |v: f32| (v + 0.5).clamp(0.0, 255.0) as u8;
        self.run(rgb, width, |oy, ox, v| match layout {
            Layout::Nhwc => {
                let i = (oy * ow + ox) * 3;
                out[i] = q(v[0]);
                out[i + 1] = q(v[1]);
                out[i + 2] = q(v[2]);
            }
            Layout::Nchw => {
                let i = oy * ow + ox;
                out[i] = q(v[0]);
                out[plane + i] = q(v[1]);
                out[2 * plane + i] = q(v[2]);
            }
        });
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_when_sizes_match() {
        let (w, h) = (5u32, 3u32);
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 256) as u8).collect();
        let cfg = PreprocessConfig {
            roi: None,
            out_w: w,
            out_h: h,
            layout: Layout::Nhwc,
            norm: Norm::Raw,
        };
        let mut p = Preprocessor::new(cfg).unwrap();
        let mut out = vec![0u8; rgb.len()];
        p.process_u8(&rgb, w, h, &mut out).unwrap();
        assert_eq!(out, rgb);
    }

    #[test]
    fn config_errors() {
        let mut cfg = PreprocessConfig {
            out_w: 0,
            ..PreprocessConfig::default()
        };
        assert!(Preprocessor::new(cfg).is_err());
        cfg.out_w = 224;
        cfg.norm = Norm::MeanStd {
            mean: [0.0; 3],
            std: [1.0, 0.0, 1.0],
        };
        let e = Preprocessor::new(cfg).unwrap_err().to_string();
        assert!(e.contains("channel 1"), "{e}");
        let mut p = Preprocessor::new(PreprocessConfig::default()).unwrap();
        let rgb = vec![0u8; 8 * 8 * 3];
        let e = p
            .process_u8(&rgb, 8, 8, &mut [0u8; 3 * 224 * 224])
            .unwrap_err();
        assert!(matches!(e, CameraError::Config(_)));
        let e = p.process(&rgb, 8, 8, &mut [0.0; 10]).unwrap_err();
        assert!(e.to_string().contains("150528"), "{e}");
        let e = p
            .process(&rgb[1..], 8, 8, &mut vec![0.0; 3 * 224 * 224])
            .unwrap_err();
        assert!(e.to_string().contains("192"), "{e}");
    }
}
