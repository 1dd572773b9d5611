//! The crate's single error type.

use std::path::PathBuf;

/// Everything that can go wrong in the camera front end. Each message names what failed and where
/// (device path, file path, format, sizes), so a log line is enough to act on.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// The requested `/dev/video*` node does not exist.
    #[error("video device {path} does not exist (video devices present: {available})")]
    DeviceNotFound {
        /// The path that was asked for.
        path: PathBuf,
        /// The `/dev/video*` nodes that do exist, comma-separated, or `none`.
        available: String,
    },
    /// The device exists but could not be opened.
    #[error("cannot open video device {path}: {source}")]
    DeviceOpen {
        /// The device path.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A V4L2 ioctl, `mmap` or `poll` failed.
    #[error("{op} failed on video device {path}: {source}")]
    Ioctl {
        /// The device path.
        path: PathBuf,
        /// The request that failed, e.g. `VIDIOC_S_FMT`.
        op: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
    /// The device is not a streaming video-capture node (e.g. a UVC metadata node).
    #[error(
        "video device {path} ({card}) is not a streaming video-capture node (device caps {caps:#010x})"
    )]
    NotCapture {
        /// The device path.
        path: PathBuf,
        /// The card name from `VIDIOC_QUERYCAP`.
        card: String,
        /// The device capabilities.
        caps: u32,
    },
    /// The device does not offer the requested pixel format.
    #[error("video device {path} does not offer pixel format {requested} (it offers: {offered})")]
    FormatUnsupported {
        /// The device path.
        path: PathBuf,
        /// The requested format's FourCC.
        requested: String,
        /// The formats the device enumerates, comma-separated.
        offered: String,
    },
    /// The device delivered a buffer that does not match the negotiated format.
    #[error("video device {path}: {reason}")]
    BadDeviceFrame {
        /// The device path.
        path: PathBuf,
        /// What was wrong.
        reason: String,
    },
    /// V4L2 capture is not available on this platform.
    #[error("V4L2 capture is not supported on this platform ({0})")]
    Unsupported(&'static str),
    /// A raw frame or image buffer does not have the size its dimensions require.
    #[error("{what} buffer for {width}x{height} must be {expected} bytes, got {actual}")]
    BufferSize {
        /// Which buffer, e.g. `YUYV input`, `RGB8 input`, `NCHW f32 output`.
        what: &'static str,
        /// Image width.
        width: u32,
        /// Image height.
        height: u32,
        /// Required length (elements).
        expected: usize,
        /// Actual length (elements).
        actual: usize,
    },
    /// Dimensions that cannot be processed (zero, odd width for YUYV, overflow).
    #[error("{what}: invalid dimensions {width}x{height}: {reason}")]
    Dimensions {
        /// What was being sized.
        what: &'static str,
        /// Width.
        width: u32,
        /// Height.
        height: u32,
        /// Why they are invalid.
        reason: &'static str,
    },
    /// A JPEG / MJPEG buffer that cannot be decoded.
    #[error("corrupt or unsupported JPEG ({len} bytes{origin}): {reason}")]
    Jpeg {
        /// Length of the input buffer.
        len: usize,
        /// Where it came from (`, file x.jpg`, `, device /dev/video0`), possibly empty.
        origin: String,
        /// The decoder's message.
        reason: String,
    },
    /// A PNG that cannot be decoded.
    #[error("corrupt or unsupported PNG ({len} bytes{origin}): {reason}")]
    Png {
        /// Length of the input buffer.
        len: usize,
        /// Where it came from, possibly empty.
        origin: String,
        /// The decoder's message.
        reason: String,
    },
    /// A file that is neither PNG nor JPEG.
    #[error("image file {path} is neither PNG nor JPEG (first bytes {magic:02x?})")]
    UnknownImageFormat {
        /// The file.
        path: PathBuf,
        /// Its first bytes.
        magic: Vec<u8>,
    },
    /// Reading a file or folder failed.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// An image-sequence spec that matches no PNG/JPEG file.
    #[error("no PNG/JPEG images found for {spec}")]
    NoImages {
        /// The file, folder or glob as given.
        spec: PathBuf,
    },
    /// An image in a sequence whose size differs from the sequence's first image.
    #[error(
        "image {path} is {width}x{height} but the sequence (first image {first}) is {seq_width}x{seq_height}"
    )]
    ImageSizeMismatch {
        /// The odd image.
        path: PathBuf,
        /// Its width.
        width: u32,
        /// Its height.
        height: u32,
        /// The first image of the sequence.
        first: PathBuf,
        /// The sequence width.
        seq_width: u32,
        /// The sequence height.
        seq_height: u32,
    },
    /// A non-looping image sequence has delivered all its frames.
    #[error("image sequence {spec} ended after {frames} frames (looping is off)")]
    EndOfStream {
        /// The sequence spec.
        spec: PathBuf,
        /// Frames delivered.
        frames: u64,
    },
    /// A region of interest that does not fit the frame.
    #[error("ROI x={x} y={y} w={w} h={h} is invalid for a {width}x{height} frame: {reason}")]
    Roi {
        /// ROI left edge.
        x: u32,
        /// ROI top edge.
        y: u32,
        /// ROI width.
        w: u32,
        /// ROI height.
        h: u32,
        /// Frame width.
        width: u32,
        /// Frame height.
        height: u32,
        /// What is wrong.
        reason: &'static str,
    },
    /// An invalid source or preprocessing configuration.
    #[error("invalid camera configuration: {0}")]
    Config(String),
    /// The latest frame is older than the allowed age: the camera has stopped delivering.
    #[error("stale camera frame: frame {seq} is {age_ms:.1} ms old, limit {max_age_ms:.1} ms")]
    StaleFrame {
        /// Sequence number of the latest frame.
        seq: u64,
        /// Its age.
        age_ms: f64,
        /// The configured limit.
        max_age_ms: f64,
    },
    /// No frame has been published yet.
    #[error("no camera frame has been received yet")]
    NoFrame,
    /// A frame larger than the handoff's pre-allocated slots.
    #[error("frame of {len} bytes exceeds the frame handoff's slot capacity of {capacity} bytes")]
    FrameTooLarge {
        /// Bytes offered.
        len: usize,
        /// Slot capacity.
        capacity: usize,
    },
}
