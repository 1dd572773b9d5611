//! Real-time and systemd foundations of `awmd`, the awm control-loop daemon.
//!
//! * [`rt`]: SCHED_FIFO, `mlockall`, CPU affinity and `/dev/cpu_dma_latency`, each applied when asked
//!   and when permitted, each outcome reported ([`rt::apply_rt`] never panics or fails silently).
//! * [`period`]: the fixed-period waker on absolute deadlines, with missed-period counting and a
//!   pre-allocated lateness histogram, generic over a clock so it runs on a [`period::VirtualClock`].
//! * [`rtlog`]: fixed-size `Copy` log records through a lock-free SPSC ring, drained by a logger
//!   thread that emits them through `tracing` (real-time code never calls `tracing` itself).
//! * [`notify`]: systemd's notify protocol over a Unix datagram socket (no libsystemd), the
//!   watchdog interval and the [`notify::WatchdogGate`] that pings only while the loop advances.
//!
//! * [`tick`] / [`stream`]: the body of a control tick (window + frame → pipeline → chunk) and
//!   of a streamer cycle (chunk → overrun policy → streamer → command, telemetry), shared by
//! * [`run`]: `awmd`'s real-time threads, SIGHUP reload, and its sensor sources over IPC
//!   ([`ipc_sensors`]), and
//! * [`sim`]: virtual time — the same loop on a virtual clock against a [`sim::World`],
//!   deterministic, as fast as the models run.
//!
//! * [`piano`]: the piano duet's task profile — the same waker and graph runtime with a MIDI
//!   front end, the MIDI world model and RoboPianist as a lock-step process over iceoryx2.
//!
//! See `daemon/README.md` for the design and the unit files in `daemon/systemd/`.

pub mod notify;
pub mod period;
pub mod rt;
pub mod rtlog;

// awmd, the control-loop daemon: its configuration, the tick and streamer bodies shared by the
// real-time threads and the virtual-time driver, the threads, and virtual time.
pub mod config;
pub mod ipc_sensors;
pub mod piano;
pub mod run;
pub mod sim;
pub mod stream;
pub mod tick;
pub mod water;
