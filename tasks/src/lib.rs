//! The task profiles — the water scene and the piano duet — on awmd's tick/streamer/virtual
//! time, and the `awm` tool.
//!
//! * [`water`]: the water-filling scene as a virtual-time [`awm_daemon::virtual_time::World`]
//!   (`awm eval water`).
//! * [`piano`]: the piano duet's task profile — the same waker and graph runtime with a MIDI
//!   front end, the MIDI world model and RoboPianist as a lock-step process over iceoryx2
//!   (`awm eval piano`).
//! * [`replay`]: a recorded episode (`awm-record`) as a virtual-time world (`awm replay`).
//!
//! The `awm` binary (`src/bin/awm/`) is the user-facing tool: run, fbank, calib, capture,
//! devices, eval water/piano, record, relabel. They live here, not in `awm-daemon`, so that the
//! production daemon `awmd` links neither the water scene nor the MIDI stack.

pub mod piano;
pub mod replay;
pub mod water;
