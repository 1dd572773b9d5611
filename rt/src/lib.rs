//! awm's real-time foundations, shared by the control-loop daemon (`awmd`) and the arm driver
//! (`awm-arm`):
//!
//! * [`sched`]: SCHED_FIFO, `mlockall`, CPU affinity and `/dev/cpu_dma_latency`, each applied when
//!   asked and when permitted, each outcome reported ([`sched::apply_rt`] never panics or fails
//!   silently).
//! * [`period`]: the fixed-period waker on absolute deadlines, with missed-period counting and a
//!   pre-allocated lateness histogram, generic over a clock so it runs on a
//!   [`period::VirtualClock`].
//! * [`rtlog`]: fixed-size `Copy` records through a wait-free SPSC ring, drained by a logger
//!   thread that emits them through `tracing` (real-time code never calls `tracing` itself).
//! * [`notify`]: systemd's notify protocol over a Unix datagram socket (no libsystemd), the
//!   watchdog interval and the [`notify::WatchdogGate`] that pings only while the loop advances.
//! * [`signals`]: SIGTERM / SIGINT / SIGHUP as flags, one handler for every binary.
//! * [`cells`]: the lock-free cells between threads: a sequence-locked value ([`cells::SeqCell`])
//!   and a single-slot mailbox ([`cells::Mailbox`]), model-checked with `loom`.
//!
//! See `rt/README.md`.

pub mod cells;
pub mod notify;
pub mod period;
pub mod rtlog;
pub mod sched;
pub mod signals;
