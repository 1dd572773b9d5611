//! Shared pieces of every awm stage.
//!
//! * [`clock`]: the one monotonic time base. Every audio sample, camera frame and (later) command
//!   carries a [`clock::Timestamp`] in nanoseconds of `CLOCK_MONOTONIC`, so the control loop can pair
//!   an image with the audio window it belongs to.
//! * [`alloc_count`]: a counting global allocator for tests that prove a hot path allocates nothing.
//! * [`c_alloc`]: a counting C allocator (`malloc` interposer) that sees C and C++ allocations too.

pub mod alloc_count;
pub mod c_alloc;
pub mod clock;
pub mod geom;

pub use clock::{Clock, MonotonicClock, Timestamp};
