//! `awmd`, the awm control-loop daemon, on the real-time foundations of `awm-rt` (scheduling,
//! the period waker, the RT log ring, systemd notify, signal flags):
//!
//! * [`tick`] / [`stream`]: the body of a control tick (window + frame → pipeline → chunk) and
//!   of a streamer cycle (chunk → overrun policy → streamer → command, telemetry), shared by
//! * [`run`]: `awmd`'s real-time threads, SIGHUP reload, and its sensor sources over IPC
//!   ([`ipc_sensors`]), and teleop mode's device thread and its handoff to the streamer
//!   ([`teleop`]), and
//! * [`virtual_time`]: virtual time — the same loop on a virtual clock against a [`virtual_time::World`],
//!   deterministic, as fast as the models run.
//!
//! The task profiles (the water scene, the piano duet) and the `awm` tool are in `awm-tasks`
//! (tasks/). See `daemon/README.md` for the design and the unit files in `daemon/systemd/`.

// awmd, the control-loop daemon: its configuration, the tick and streamer bodies shared by the
// real-time threads and the virtual-time driver, the threads, and virtual time.
pub mod config;
pub mod ipc_sensors;
pub mod run;
pub mod stream;
pub mod teleop;
pub mod tick;
pub mod virtual_time;
