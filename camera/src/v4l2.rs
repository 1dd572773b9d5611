//! V4L2 capture by direct ioctls (no bindgen): `VIDIOC_QUERYCAP`, `ENUM_FMT`, `S_FMT`, `S_PARM`,
//! `REQBUFS`, `QUERYBUF`, `QBUF`, `DQBUF`, `STREAMON`/`STREAMOFF`, with `mmap`ed buffers; YUYV
//! and MJPEG, converted to RGB8.
//!
//! The structures are hand-written `#[repr(C)]` copies of `<linux/videodev2.h>` for 64-bit Linux
//! (x86_64, aarch64; their sizes are checked at compile time against the kernel's ioctl numbers).
//! This has been compiled and unit-tested without a camera only: the ioctl encodings and struct
//! layouts are checked, the capture loop has not yet run against hardware.

use std::path::{Path, PathBuf};

use crate::PixelFormat;
use crate::frame::fourcc_to_string;

/// What to open and how.
#[derive(Debug, Clone, PartialEq)]
pub struct V4l2Config {
    /// Device node, e.g. `/dev/video0`.
    pub path: PathBuf,
    /// Requested width (the driver may pick the nearest it supports; see `info()`).
    pub width: u32,
    /// Requested height.
    pub height: u32,
    /// YUYV or MJPEG.
    pub format: PixelFormat,
    /// Requested frame rate (`VIDIOC_S_PARM`), if any.
    pub fps: Option<u32>,
    /// Number of mmap buffers to request (2..=32; the driver may grant more).
    pub buffers: u32,
}

impl Default for V4l2Config {
    /// `/dev/video0`, 640×480 YUYV at 30 fps, 4 buffers.
    fn default() -> Self {
        Self {
            path: PathBuf::from("/dev/video0"),
            width: 640,
            height: 480,
            format: PixelFormat::Yuyv,
            fps: Some(30),
            buffers: 4,
        }
    }
}

/// One format a device enumerates.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FormatDesc {
    /// FourCC code as V4L2 stores it.
    pub code: u32,
    /// FourCC as text, e.g. `YUYV`.
    pub fourcc: String,
    /// The driver's description, e.g. `YUYV 4:2:2`.
    pub description: String,
    /// The format as this crate knows it, if it does.
    pub format: Option<PixelFormat>,
}

/// What `awm devices` shows for one `/dev/video*` node.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct VideoDeviceInfo {
    /// The node.
    pub path: PathBuf,
    /// Driver name (`uvcvideo`), when the node could be opened and queried.
    pub driver: Option<String>,
    /// Card name (`Intel(R) RealSense(TM) Depth Camera 410`), when queried.
    pub card: Option<String>,
    /// Bus (`usb-0000:00:14.0-1`), when queried.
    pub bus_info: Option<String>,
    /// Whether it is a streaming video-capture node (UVC cameras also expose metadata nodes).
    pub capture: bool,
    /// The capture formats it enumerates (empty if not a capture node or not queried).
    pub formats: Vec<FormatDesc>,
    /// Why it could not be opened or queried, if so.
    pub error: Option<String>,
}

impl VideoDeviceInfo {
    /// `path` before anything is known of it.
    fn unqueried(path: &Path) -> Self {
        Self {
            path: path.to_owned(),
            driver: None,
            card: None,
            bus_info: None,
            capture: false,
            formats: Vec::new(),
            error: None,
        }
    }
}

/// The `/dev/video<N>` nodes that exist, in numeric order.
pub fn video_device_paths() -> Vec<PathBuf> {
    video_device_paths_in(Path::new("/dev"))
}

fn video_device_paths_in(dir: &Path) -> Vec<PathBuf> {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut found: Vec<(u32, PathBuf)> = rd
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name();
            let n = name.to_str()?.strip_prefix("video")?.parse::<u32>().ok()?;
            Some((n, e.path()))
        })
        .collect();
    found.sort();
    found.into_iter().map(|(_, p)| p).collect()
}

/// The present nodes as text for error messages: `/dev/video0, /dev/video1` or `none`.
pub(crate) fn available_devices_text() -> String {
    let paths = video_device_paths();
    if paths.is_empty() {
        "none".to_owned()
    } else {
        paths
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// Every `/dev/video*` node with what `VIDIOC_QUERYCAP` and `VIDIOC_ENUM_FMT` say about it.
/// Nodes that cannot be opened are listed with `error` set; no nodes gives an empty list.
pub fn list_video_devices() -> Vec<VideoDeviceInfo> {
    video_device_paths()
        .into_iter()
        .map(|p| imp::describe(&p))
        .collect()
}

pub use imp::V4l2Device;

/// A streaming V4L2 capture device delivering RGB8 frames (Linux only; elsewhere `open` fails).
pub type V4l2Source = crate::source::Source<V4l2Device>;

#[cfg(target_os = "linux")]
mod sys;

#[cfg(target_os = "linux")]
mod imp {
    use std::io;
    use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
    use std::path::{Path, PathBuf};

    use awm_core::Timestamp;

    use super::sys::*;
    use super::{
        FormatDesc, V4l2Config, V4l2Source, VideoDeviceInfo, available_devices_text,
        fourcc_to_string,
    };
    use crate::convert::{decode_jpeg_with_origin, yuyv_to_rgb_strided};
    use crate::source::{Capture, FrameRequest, Source, SourceInfo};
    use crate::{CameraError, PixelFormat};

    fn open_device(path: &Path) -> Result<OwnedFd, CameraError> {
        use std::os::unix::ffi::OsStrExt;
        if !path.exists() {
            return Err(CameraError::DeviceNotFound {
                path: path.to_owned(),
                available: available_devices_text(),
            });
        }
        let c = std::ffi::CString::new(path.as_os_str().as_bytes()).map_err(|_| {
            CameraError::DeviceOpen {
                path: path.to_owned(),
                source: io::Error::new(io::ErrorKind::InvalidInput, "path contains a NUL byte"),
            }
        })?;
        // SAFETY: `c` is a valid NUL-terminated string; `open` has no other preconditions.
        let fd = unsafe {
            libc::open(
                c.as_ptr(),
                libc::O_RDWR | libc::O_NONBLOCK | libc::O_CLOEXEC,
            )
        };
        if fd < 0 {
            return Err(CameraError::DeviceOpen {
                path: path.to_owned(),
                source: io::Error::last_os_error(),
            });
        }
        // SAFETY: `fd` was just returned by `open` and is owned by nobody else.
        Ok(unsafe { OwnedFd::from_raw_fd(fd) })
    }

    /// `ioctl(fd, req, arg)`, retried on `EINTR`.
    ///
    /// # Safety
    /// `T` must be the exact argument type the kernel expects for `req`.
    unsafe fn xioctl<T>(fd: &OwnedFd, req: libc::c_ulong, arg: &mut T) -> io::Result<()> {
        loop {
            // SAFETY: the caller guarantees `T` matches `req`; `arg` is a valid exclusive pointer
            // for the duration of the call.
            let rc = unsafe { libc::ioctl(fd.as_raw_fd(), req as _, arg as *mut T) };
            if rc != -1 {
                return Ok(());
            }
            let e = io::Error::last_os_error();
            if e.kind() != io::ErrorKind::Interrupted {
                return Err(e);
            }
        }
    }

    fn ioctl_err<'a>(
        path: &'a Path,
        op: &'static str,
    ) -> impl FnOnce(io::Error) -> CameraError + 'a {
        move |source| CameraError::Ioctl {
            path: path.to_owned(),
            op,
            source,
        }
    }

    fn query_cap(fd: &OwnedFd, path: &Path) -> Result<v4l2_capability, CameraError> {
        let mut cap = v4l2_capability::default();
        // SAFETY: VIDIOC_QUERYCAP takes a `v4l2_capability`.
        unsafe { xioctl(fd, VIDIOC_QUERYCAP, &mut cap) }
            .map_err(ioctl_err(path, "VIDIOC_QUERYCAP"))?;
        Ok(cap)
    }

    fn enum_formats(fd: &OwnedFd) -> Vec<FormatDesc> {
        let mut out = Vec::new();
        for index in 0..64 {
            let mut d = v4l2_fmtdesc {
                index,
                type_: V4L2_BUF_TYPE_VIDEO_CAPTURE,
                ..Default::default()
            };
            // SAFETY: VIDIOC_ENUM_FMT takes a `v4l2_fmtdesc`.
            if unsafe { xioctl(fd, VIDIOC_ENUM_FMT, &mut d) }.is_err() {
                break; // EINVAL ends the list
            }
            out.push(FormatDesc {
                code: d.pixelformat,
                fourcc: fourcc_to_string(d.pixelformat),
                description: c_str(&d.description),
                format: PixelFormat::from_fourcc(d.pixelformat),
            });
        }
        out
    }

    pub(super) fn describe(path: &Path) -> VideoDeviceInfo {
        let mut info = VideoDeviceInfo::unqueried(path);
        let fd = match open_device(path) {
            Ok(fd) => fd,
            Err(e) => {
                info.error = Some(e.to_string());
                return info;
            }
        };
        match query_cap(&fd, path) {
            Ok(cap) => {
                info.driver = Some(c_str(&cap.driver));
                info.card = Some(c_str(&cap.card));
                info.bus_info = Some(c_str(&cap.bus_info));
                info.capture = is_streaming_capture(&cap);
                if info.capture {
                    info.formats = enum_formats(&fd);
                }
            }
            Err(e) => info.error = Some(e.to_string()),
        }
        info
    }

    fn is_streaming_capture(cap: &v4l2_capability) -> bool {
        let caps = device_caps(cap);
        caps & V4L2_CAP_VIDEO_CAPTURE != 0 && caps & V4L2_CAP_STREAMING != 0
    }

    fn device_caps(cap: &v4l2_capability) -> u32 {
        if cap.capabilities & V4L2_CAP_DEVICE_CAPS != 0 {
            cap.device_caps
        } else {
            cap.capabilities
        }
    }

    /// One `mmap`ed driver buffer.
    #[derive(Debug)]
    struct Mapping {
        ptr: *mut libc::c_void,
        len: usize,
    }

    impl Drop for Mapping {
        fn drop(&mut self) {
            // SAFETY: `ptr`/`len` are exactly what a successful `mmap` returned, unmapped once.
            unsafe { libc::munmap(self.ptr, self.len) };
        }
    }

    /// The [`Capture`] of a [`V4l2Source`]: an open, streaming device with its mapped buffers.
    #[derive(Debug)]
    pub struct V4l2Device {
        path: PathBuf,
        format: PixelFormat,
        bytes_per_line: usize,
        maps: Vec<Mapping>,
        last_kernel_seq: Option<u32>,
        dropped: u64,
        streaming: bool,
        // Declared last so it is closed after the mappings are unmapped and streaming stopped.
        fd: OwnedFd,
    }

    // SAFETY: the raw pointers in `maps` point into driver memory owned by this struct alone (it
    // is not shared and not `Clone`); moving the whole struct to another thread is fine.
    unsafe impl Send for V4l2Device {}

    impl V4l2Source {
        /// Opens `cfg.path`, negotiates format, size and rate, maps the buffers and starts
        /// streaming. Errors name the device; a missing node lists the ones that exist.
        pub fn open(cfg: &V4l2Config) -> Result<Self, CameraError> {
            let path = cfg.path.as_path();
            if !matches!(cfg.format, PixelFormat::Yuyv | PixelFormat::Mjpeg) {
                return Err(CameraError::Config(format!(
                    "V4L2 capture on {} supports YUYV and MJPG, not {}",
                    path.display(),
                    cfg.format
                )));
            }
            if !(2..=32).contains(&cfg.buffers) {
                return Err(CameraError::Config(format!(
                    "V4L2 buffer count {} for {} must be 2..=32",
                    cfg.buffers,
                    path.display()
                )));
            }
            let fd = open_device(path)?;
            let cap = query_cap(&fd, path)?;
            if !is_streaming_capture(&cap) {
                return Err(CameraError::NotCapture {
                    path: path.to_owned(),
                    card: c_str(&cap.card),
                    caps: device_caps(&cap),
                });
            }
            let offered = enum_formats(&fd);
            // The exact code the device uses (some UVC cameras say `JPEG` rather than `MJPG`).
            let Some(code) = offered
                .iter()
                .find(|f| f.format == Some(cfg.format))
                .map(|f| f.code)
            else {
                return Err(CameraError::FormatUnsupported {
                    path: path.to_owned(),
                    requested: cfg.format.to_string(),
                    offered: if offered.is_empty() {
                        "none".to_owned()
                    } else {
                        offered
                            .iter()
                            .map(|f| f.fourcc.clone())
                            .collect::<Vec<_>>()
                            .join(", ")
                    },
                });
            };

            let mut fmt = v4l2_format::capture(cfg.width, cfg.height, code);
            // SAFETY: VIDIOC_S_FMT takes a `v4l2_format`.
            unsafe { xioctl(&fd, VIDIOC_S_FMT, &mut fmt) }
                .map_err(ioctl_err(path, "VIDIOC_S_FMT"))?;
            // SAFETY: for a capture buffer type the kernel fills the `pix` member.
            let pix = unsafe { fmt.fmt.pix };
            if pix.pixelformat != code {
                return Err(CameraError::FormatUnsupported {
                    path: path.to_owned(),
                    requested: cfg.format.to_string(),
                    offered: format!("driver substituted {}", fourcc_to_string(pix.pixelformat)),
                });
            }
            let (width, height) = (pix.width, pix.height);
            let min_bpl = match cfg.format {
                PixelFormat::Yuyv => width as usize * 2,
                _ => 0,
            };
            let bytes_per_line = (pix.bytesperline as usize).max(min_bpl);

            let mut fps = None;
            if let Some(want) = cfg.fps.filter(|&f| f > 0) {
                let mut parm = v4l2_streamparm::capture(1, want);
                // SAFETY: VIDIOC_S_PARM takes a `v4l2_streamparm`.
                if unsafe { xioctl(&fd, VIDIOC_S_PARM, &mut parm) }.is_ok() {
                    // SAFETY: for a capture buffer type the kernel fills the `capture` member.
                    let tpf = unsafe { parm.parm.capture.timeperframe };
                    if tpf.numerator > 0 {
                        fps = Some(f64::from(tpf.denominator) / f64::from(tpf.numerator));
                    }
                }
            }

            let mut req = v4l2_requestbuffers {
                count: cfg.buffers,
                type_: V4L2_BUF_TYPE_VIDEO_CAPTURE,
                memory: V4L2_MEMORY_MMAP,
                ..Default::default()
            };
            // SAFETY: VIDIOC_REQBUFS takes a `v4l2_requestbuffers`.
            unsafe { xioctl(&fd, VIDIOC_REQBUFS, &mut req) }
                .map_err(ioctl_err(path, "VIDIOC_REQBUFS"))?;
            if req.count < 2 {
                return Err(CameraError::BadDeviceFrame {
                    path: path.to_owned(),
                    reason: format!("driver granted {} mmap buffers, need at least 2", req.count),
                });
            }
            let mut maps = Vec::with_capacity(req.count as usize);
            for index in 0..req.count {
                let mut buf = v4l2_buffer::mmap_capture(index);
                // SAFETY: VIDIOC_QUERYBUF takes a `v4l2_buffer`.
                unsafe { xioctl(&fd, VIDIOC_QUERYBUF, &mut buf) }
                    .map_err(ioctl_err(path, "VIDIOC_QUERYBUF"))?;
                let len = buf.length as usize;
                // SAFETY: for MMAP buffers the kernel sets the `offset` member.
                let offset = unsafe { buf.m.offset };
                // SAFETY: mapping `len` bytes of the device at the offset QUERYBUF gave, shared,
                // as the V4L2 mmap streaming API prescribes; the result is checked below.
                let ptr = unsafe {
                    libc::mmap(
                        std::ptr::null_mut(),
                        len,
                        libc::PROT_READ | libc::PROT_WRITE,
                        libc::MAP_SHARED,
                        fd.as_raw_fd(),
                        offset as libc::off_t,
                    )
                };
                if ptr == libc::MAP_FAILED {
                    return Err(CameraError::Ioctl {
                        path: path.to_owned(),
                        op: "mmap",
                        source: io::Error::last_os_error(),
                    });
                }
                maps.push(Mapping { ptr, len });
            }
            let mut dev = V4l2Device {
                path: path.to_owned(),
                format: cfg.format,
                bytes_per_line,
                maps,
                last_kernel_seq: None,
                dropped: 0,
                streaming: false,
                fd,
            };
            for index in 0..dev.maps.len() as u32 {
                dev.queue(index)?;
            }
            let mut ty: libc::c_int = V4L2_BUF_TYPE_VIDEO_CAPTURE as libc::c_int;
            // SAFETY: VIDIOC_STREAMON takes an `int` buffer type.
            unsafe { xioctl(&dev.fd, VIDIOC_STREAMON, &mut ty) }
                .map_err(ioctl_err(path, "VIDIOC_STREAMON"))?;
            dev.streaming = true;
            let info = SourceInfo {
                name: format!("{} ({})", path.display(), c_str(&cap.card)),
                width,
                height,
                fps,
                native_format: cfg.format,
            };
            Ok(Source::with_capture(info, dev))
        }

        /// Frames the driver dropped (gaps in its sequence numbers) or flagged as errors.
        pub fn dropped_frames(&self) -> u64 {
            self.capture.dropped
        }
    }

    impl V4l2Device {
        fn queue(&self, index: u32) -> Result<(), CameraError> {
            let mut buf = v4l2_buffer::mmap_capture(index);
            // SAFETY: VIDIOC_QBUF takes a `v4l2_buffer`.
            unsafe { xioctl(&self.fd, VIDIOC_QBUF, &mut buf) }
                .map_err(ioctl_err(&self.path, "VIDIOC_QBUF"))
        }

        fn convert(
            &self,
            info: &SourceInfo,
            data: &[u8],
            rgb: &mut Vec<u8>,
        ) -> Result<(), CameraError> {
            let (w, h) = (info.width, info.height);
            match self.format {
                PixelFormat::Yuyv => {
                    rgb.resize(info.rgb_len(), 0);
                    yuyv_to_rgb_strided(data, w, h, self.bytes_per_line, rgb)
                }
                _ => {
                    let origin = format!(", device {}", self.path.display());
                    let (dw, dh) = decode_jpeg_with_origin(data, rgb, &origin)?;
                    if (dw, dh) != (w, h) {
                        return Err(CameraError::BadDeviceFrame {
                            path: self.path.clone(),
                            reason: format!("MJPEG frame is {dw}x{dh}, negotiated {w}x{h}"),
                        });
                    }
                    Ok(())
                }
            }
        }
    }

    impl Capture for V4l2Device {
        fn capture(&mut self, req: FrameRequest<'_>) -> Result<Option<Timestamp>, CameraError> {
            let mut pfd = libc::pollfd {
                fd: self.fd.as_raw_fd(),
                events: libc::POLLIN,
                revents: 0,
            };
            let ms = req.timeout.as_millis().min(i32::MAX as u128) as libc::c_int;
            // SAFETY: one valid pollfd.
            let rc = unsafe { libc::poll(&mut pfd, 1, ms) };
            if rc < 0 {
                let e = io::Error::last_os_error();
                if e.kind() == io::ErrorKind::Interrupted {
                    return Ok(None);
                }
                return Err(ioctl_err(&self.path, "poll")(e));
            }
            if rc == 0 {
                return Ok(None);
            }
            if pfd.revents & (libc::POLLERR | libc::POLLHUP | libc::POLLNVAL) != 0
                && pfd.revents & libc::POLLIN == 0
            {
                return Err(ioctl_err(&self.path, "poll")(io::Error::new(
                    io::ErrorKind::BrokenPipe,
                    "device reported an error or was unplugged",
                )));
            }
            let mut buf = v4l2_buffer::mmap_capture(0);
            // SAFETY: VIDIOC_DQBUF takes a `v4l2_buffer`.
            if let Err(e) = unsafe { xioctl(&self.fd, VIDIOC_DQBUF, &mut buf) } {
                if e.kind() == io::ErrorKind::WouldBlock {
                    return Ok(None);
                }
                return Err(ioctl_err(&self.path, "VIDIOC_DQBUF")(e));
            }
            let ts = req.clock.now();
            let index = buf.index;
            if let Some(prev) = self.last_kernel_seq {
                self.dropped += u64::from(buf.sequence.wrapping_sub(prev).saturating_sub(1));
            }
            self.last_kernel_seq = Some(buf.sequence);
            let Some(map) = self.maps.get(index as usize) else {
                return Err(CameraError::BadDeviceFrame {
                    path: self.path.clone(),
                    reason: format!(
                        "driver returned buffer index {index}, only {} mapped",
                        self.maps.len()
                    ),
                });
            };
            let used = (buf.bytesused as usize).min(map.len);
            let result = if buf.flags & V4L2_BUF_FLAG_ERROR != 0 {
                self.dropped += 1;
                Ok(None)
            } else {
                // SAFETY: the buffer is dequeued, so the driver does not write it until we queue it
                // again below; `used <= map.len` bytes of the mapping are readable.
                let data = unsafe { std::slice::from_raw_parts(map.ptr as *const u8, used) };
                self.convert(req.info, data, req.rgb).map(|()| Some(ts))
            };
            // Always give the buffer back, even when this frame was bad.
            self.queue(index)?;
            result
        }
    }

    impl Drop for V4l2Device {
        fn drop(&mut self) {
            if self.streaming {
                let mut ty: libc::c_int = V4L2_BUF_TYPE_VIDEO_CAPTURE as libc::c_int;
                // SAFETY: VIDIOC_STREAMOFF takes an `int` buffer type. Failure is ignored: the fd
                // is closed right after, which stops streaming anyway.
                let _ = unsafe { xioctl(&self.fd, VIDIOC_STREAMOFF, &mut ty) };
            }
            self.maps.clear();
        }
    }

    fn c_str(bytes: &[u8]) -> String {
        let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
        String::from_utf8_lossy(&bytes[..end]).into_owned()
    }
}

#[cfg(not(target_os = "linux"))]
mod imp {
    use std::path::Path;

    use awm_core::Timestamp;

    use super::{V4l2Config, V4l2Source, VideoDeviceInfo};
    use crate::CameraError;
    use crate::source::{Capture, FrameRequest};

    pub(super) fn describe(path: &Path) -> VideoDeviceInfo {
        VideoDeviceInfo {
            error: Some("V4L2 is Linux-only".to_owned()),
            ..VideoDeviceInfo::unqueried(path)
        }
    }

    /// V4L2 capture (unavailable on this platform: no value of it is ever made).
    #[derive(Debug)]
    pub struct V4l2Device(());

    impl V4l2Source {
        /// Always fails: V4L2 is Linux-only.
        pub fn open(_cfg: &V4l2Config) -> Result<Self, CameraError> {
            Err(CameraError::Unsupported("V4L2 is Linux-only"))
        }
    }

    impl Capture for V4l2Device {
        fn capture(&mut self, _: FrameRequest<'_>) -> Result<Option<Timestamp>, CameraError> {
            Err(CameraError::Unsupported("V4L2 is Linux-only"))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_paths_sorted_numerically() {
        let dir = tempfile::tempdir().unwrap();
        for n in ["video10", "video2", "video0", "videoX", "media0"] {
            std::fs::write(dir.path().join(n), b"").unwrap();
        }
        let names: Vec<String> = video_device_paths_in(dir.path())
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["video0", "video2", "video10"]);
        assert!(video_device_paths_in(Path::new("/nonexistent-dir")).is_empty());
    }
}
