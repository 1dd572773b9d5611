//! A PNG/JPEG file, or a sequence of them, played back as a camera.
//!
//! The spec is one of:
//! - a file: the one image, repeated at the frame rate (or delivered once if not looped);
//! - a folder: every `*.png`, `*.jpg`, `*.jpeg` in it (case-insensitive), not recursing;
//! - a glob in the last path component only (`frames/cam_*.png`; `*` any run of characters,
//!   `?` one character), over the files of that folder.
//!
//! Sequences play in byte-wise order of file name (zero-pad frame numbers). Every image must
//! have the size of the first. Images are decoded when delivered (one at a time, not held in
//! memory), except that a single-image source decodes once.

use std::path::{Path, PathBuf};

use awm_core::Timestamp;

use super::{Capture, FrameRequest, Pacer, Source, SourceInfo};
use crate::convert::{decode_jpeg_with_origin, decode_png_with_origin};
use crate::{CameraError, PixelFormat};

/// Pacing and looping of an image sequence.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageSequenceConfig {
    /// Frame rate; 0 for unpaced.
    pub fps: f64,
    /// Start again after the last image; otherwise [`CameraError::EndOfStream`] after it.
    pub looped: bool,
}

impl Default for ImageSequenceConfig {
    /// 30 fps, looped.
    fn default() -> Self {
        Self {
            fps: 30.0,
            looped: true,
        }
    }
}

const PNG_MAGIC: &[u8] = b"\x89PNG\r\n\x1a\n";

/// Decodes a PNG or JPEG file (by content, not extension) to packed RGB8 in `rgb`, returning
/// `(width, height, format)`; `format` is [`PixelFormat::Mjpeg`] for JPEG and
/// [`PixelFormat::Rgb8`] for PNG.
pub fn load_image_rgb(
    path: &Path,
    rgb: &mut Vec<u8>,
) -> Result<(u32, u32, PixelFormat), CameraError> {
    let bytes = std::fs::read(path).map_err(|source| CameraError::Io {
        path: path.to_owned(),
        source,
    })?;
    let origin = format!(", file {}", path.display());
    if bytes.starts_with(PNG_MAGIC) {
        let (w, h) = decode_png_with_origin(&bytes, rgb, &origin)?;
        Ok((w, h, PixelFormat::Rgb8))
    } else if bytes.starts_with(&[0xff, 0xd8]) {
        let (w, h) = decode_jpeg_with_origin(&bytes, rgb, &origin)?;
        Ok((w, h, PixelFormat::Mjpeg))
    } else {
        Err(CameraError::UnknownImageFormat {
            path: path.to_owned(),
            magic: bytes.iter().take(8).copied().collect(),
        })
    }
}

fn is_image_name(name: &str) -> bool {
    let lower = name.to_ascii_lowercase();
    lower.ends_with(".png") || lower.ends_with(".jpg") || lower.ends_with(".jpeg")
}

/// `*` / `?` matching of a file name (bytes; no character classes).
fn glob_match(pattern: &[u8], name: &[u8]) -> bool {
    let (mut p, mut n) = (0, 0);
    let mut star: Option<(usize, usize)> = None;
    while n < name.len() {
        if p < pattern.len() && (pattern[p] == b'?' || pattern[p] == name[n]) {
            p += 1;
            n += 1;
        } else if p < pattern.len() && pattern[p] == b'*' {
            star = Some((p, n));
            p += 1;
        } else if let Some((sp, sn)) = star {
            p = sp + 1;
            n = sn + 1;
            star = Some((sp, sn + 1));
        } else {
            return false;
        }
    }
    pattern[p..].iter().all(|&c| c == b'*')
}

fn read_dir_sorted(dir: &Path, keep: impl Fn(&str) -> bool) -> Result<Vec<PathBuf>, CameraError> {
    let io = |source| CameraError::Io {
        path: dir.to_owned(),
        source,
    };
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let entry = entry.map_err(io)?;
        let Some(name) = entry.file_name().to_str().map(str::to_owned) else {
            continue;
        };
        let path = entry.path();
        if keep(&name) && path.is_file() {
            out.push(path);
        }
    }
    out.sort_by(|a, b| a.file_name().cmp(&b.file_name()));
    Ok(out)
}

/// The image files a spec names, in playback order.
pub fn resolve_image_spec(spec: &Path) -> Result<Vec<PathBuf>, CameraError> {
    let files = if spec.is_dir() {
        read_dir_sorted(spec, is_image_name)?
    } else if let Some(pattern) = spec
        .file_name()
        .and_then(|n| n.to_str())
        .filter(|n| n.contains(['*', '?']))
    {
        let dir = match spec.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        if dir.to_str().is_some_and(|d| d.contains(['*', '?'])) {
            return Err(CameraError::Config(format!(
                "image glob {}: wildcards are supported in the file name only",
                spec.display()
            )));
        }
        let pattern = pattern.as_bytes().to_vec();
        read_dir_sorted(dir, |name| glob_match(&pattern, name.as_bytes()))?
    } else if spec.is_file() {
        vec![spec.to_owned()]
    } else {
        return Err(CameraError::Io {
            path: spec.to_owned(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file or folder"),
        });
    };
    if files.is_empty() {
        return Err(CameraError::NoImages {
            spec: spec.to_owned(),
        });
    }
    Ok(files)
}

/// Plays PNG/JPEG images as a camera.
pub type ImageSequenceSource = Source<ImageFiles>;

/// The [`Capture`] of an [`ImageSequenceSource`]: the next file decoded when its frame is due.
#[derive(Debug)]
pub struct ImageFiles {
    spec: PathBuf,
    files: Vec<PathBuf>,
    cfg: ImageSequenceConfig,
    pacer: Pacer,
    /// Index of the next file to deliver.
    next: usize,
    /// The decoded image of a single-file source.
    single: Option<Vec<u8>>,
    scratch: Vec<u8>,
}

impl ImageSequenceSource {
    /// Resolves `spec` and decodes its first image to learn the frame size.
    pub fn open(spec: impl AsRef<Path>, cfg: ImageSequenceConfig) -> Result<Self, CameraError> {
        let spec = spec.as_ref().to_owned();
        let pacer = Pacer::new(cfg.fps)?;
        let files = resolve_image_spec(&spec)?;
        let mut first = Vec::new();
        let (width, height, native_format) = load_image_rgb(&files[0], &mut first)?;
        let info = SourceInfo {
            name: format!("images {} ({} files)", spec.display(), files.len()),
            width,
            height,
            fps: pacer.fps(),
            native_format,
        };
        let capture = ImageFiles {
            single: (files.len() == 1).then_some(first),
            spec,
            files,
            cfg,
            pacer,
            next: 0,
            scratch: Vec::new(),
        };
        Ok(Source::with_capture(info, capture))
    }

    /// The files in playback order.
    pub fn files(&self) -> &[PathBuf] {
        &self.capture.files
    }
}

impl Capture for ImageFiles {
    fn capture(&mut self, req: FrameRequest<'_>) -> Result<Option<Timestamp>, CameraError> {
        if self.next >= self.files.len() {
            if !self.cfg.looped {
                return Err(CameraError::EndOfStream {
                    spec: self.spec.clone(),
                    frames: req.seq,
                });
            }
            self.next = 0;
        }
        let Some(ts) = self.pacer.wait(req.clock, req.timeout) else {
            return Ok(None);
        };
        let (w, h) = (req.info.width, req.info.height);
        let rgb = req.rgb;
        if let Some(img) = &self.single {
            rgb.resize(img.len(), 0);
            rgb.copy_from_slice(img);
        } else {
            let path = &self.files[self.next];
            let (iw, ih, _) = load_image_rgb(path, &mut self.scratch)?;
            if (iw, ih) != (w, h) {
                return Err(CameraError::ImageSizeMismatch {
                    path: path.clone(),
                    width: iw,
                    height: ih,
                    first: self.files[0].clone(),
                    seq_width: w,
                    seq_height: h,
                });
            }
            std::mem::swap(rgb, &mut self.scratch);
        }
        self.next += 1;
        Ok(Some(ts))
    }
}

#[cfg(test)]
mod tests {
    use super::glob_match;

    #[test]
    fn globbing() {
        assert!(glob_match(b"*.png", b"a.png"));
        assert!(glob_match(b"*.png", b".png"));
        assert!(!glob_match(b"*.png", b"a.jpg"));
        assert!(glob_match(b"f_??.png", b"f_01.png"));
        assert!(!glob_match(b"f_??.png", b"f_1.png"));
        assert!(glob_match(b"a*b*c", b"aXXbYYbc"));
        assert!(glob_match(b"*", b""));
        assert!(!glob_match(b"a", b""));
    }
}
