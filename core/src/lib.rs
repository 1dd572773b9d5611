//! Shared pieces of every awm stage.
//!
//! * [`clock`]: the one monotonic time base. Every audio sample, camera frame and (later) command
//!   carries a [`clock::Timestamp`] in nanoseconds of `CLOCK_MONOTONIC`, so the control loop can pair
//!   an image with the audio window it belongs to.
//! * [`alloc_count`]: a counting global allocator for tests that prove a hot path allocates nothing.
//! * [`c_alloc`]: a counting C allocator (`malloc` interposer) that sees C and C++ allocations too.
//! * [`counters`]: [`counters!`], a struct of shared atomic counters and its plain snapshot,
//!   declared once (lock- and allocation-free on the writers' side).
//! * [`geom`] and [`euler`]: the rotation math, once: vectors and unit quaternions `[x, y, z, w]`
//!   (rotate, compose, rotation vectors, integration), and Kortex's fixed-axis X-Y-Z Euler
//!   angles ↔ quaternion / matrix. nalgebra stays inside the streamer's and the Kortex
//!   simulator's matrix code.
//! * [`frame`]: [`Frame`], the tool or base frame of a twist, one definition from config to wire.
//! * [`twist`]: [`Twist`], a 6-DoF velocity (`f64`, or `f32` as published), and [`FramedTwist`],
//!   a twist with its frame; one definition for every stage (wire messages stay with their
//!   protocols).

pub mod alloc_count;
pub mod c_alloc;
pub mod clock;
pub mod counters;
pub mod euler;
pub mod frame;
pub mod geom;
pub mod twist;

pub use clock::{Clock, MonotonicClock, Timestamp};
pub use frame::Frame;
pub use twist::{FramedTwist, Twist};

/// An error and its chain of causes as one line, `outer: cause: cause`, leaving out a cause whose
/// text the line already holds (library errors here print their cause in their own message and
/// also return it as `source()`, so a plain chain would say it twice).
pub fn error_text(e: &(dyn std::error::Error + 'static)) -> String {
    let mut line = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        let text = c.to_string();
        if !line.contains(&text) {
            line.push_str(": ");
            line.push_str(&text);
        }
        cause = c.source();
    }
    line
}

/// A binary's exit: success, or `name: error: …` ([`error_text`]) on stderr and exit status 1.
pub fn exit_with<E: std::ops::Deref<Target = dyn std::error::Error + Send + Sync + 'static>>(
    name: &str,
    result: Result<(), E>,
) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{name}: error: {}", error_text(&*e));
            std::process::ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod error_text_tests {
    #[derive(Debug)]
    struct E(&'static str, Option<Box<E>>);
    impl std::fmt::Display for E {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str(self.0)
        }
    }
    impl std::error::Error for E {
        fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
            self.1.as_deref().map(|e| e as _)
        }
    }

    #[test]
    fn a_cause_already_in_the_message_is_not_repeated() {
        let inner = E("no such file", None);
        let mid = E("model.onnx: no such file", Some(Box::new(inner)));
        let outer = E("loading the world model", Some(Box::new(mid)));
        assert_eq!(
            super::error_text(&outer),
            "loading the world model: model.onnx: no such file"
        );
        let plain = E("a", Some(Box::new(E("b", None))));
        assert_eq!(super::error_text(&plain), "a: b");
    }
}
