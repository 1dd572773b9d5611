//! awm camera front end.
//!
//! - [`CameraSource`]: V4L2 devices ([`V4l2Source`]), PNG/JPEG files and sequences
//!   ([`ImageSequenceSource`]), and a deterministic pattern ([`SyntheticSource`]), all delivering
//!   packed RGB8 frames stamped on an [`awm_core::Clock`], opened from a [`SourceSpec`].
//! - [`list_video_devices`] for `awm devices`.
//! - [`convert`]: YUYV (BT.601 limited range) and MJPEG/JPEG/PNG to RGB8.
//! - [`Preprocessor`]: ROI crop + bilinear resize (PyTorch `align_corners=False` semantics) +
//!   normalisation into the policy's input tensor, without allocating per frame.
//! - [`frame_handoff`]: the lock-free latest-frame triple buffer between the camera thread and the
//!   control loop, with staleness checks ([`FrameMeta::is_stale`], [`CameraError::StaleFrame`]).
//!
//! V4L2 capture has been compiled and its ioctl layouts checked, but it has not been run against
//! a camera; see the README.

pub mod convert;
mod error;
mod frame;
pub mod handoff;
pub mod preprocess;
pub mod source;
pub mod v4l2;

pub use convert::{mjpeg_to_rgb, png_to_rgb, yuyv_to_rgb, yuyv_to_rgb_strided};
pub use error::CameraError;
pub use frame::{FrameMeta, PixelFormat, fourcc_to_string};
pub use handoff::{FrameReader, FrameWriter, LatestFrame, decode_f32, frame_handoff};
pub use preprocess::{
    IMAGENET_MEAN, IMAGENET_STD, Layout, Norm, PreprocessConfig, Preprocessor, Roi,
};
pub use source::images::{ImageSequenceConfig, ImageSequenceSource, load_image_rgb};
pub use source::synthetic::{SyntheticConfig, SyntheticSource};
pub use source::{CameraSource, SourceInfo, SourceSpec, open_source};
pub use v4l2::{
    FormatDesc, V4l2Config, V4l2Source, VideoDeviceInfo, list_video_devices, video_device_paths,
};
