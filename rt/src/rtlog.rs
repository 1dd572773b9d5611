//! Logging from real-time code without `tracing`, locks or allocation.
//!
//! An RT thread writes fixed-size [`Record`]s (`Copy`, 40 bytes) into a wait-free single-producer /
//! single-consumer ring ([`channel`], `rtrb`'s). When the ring is full the record is **dropped and counted**;
//! the writer never blocks or allocates. A logger thread ([`Logger::spawn`]) drains the ring every
//! few milliseconds and emits each record through `tracing` (or through any sink, for tests and
//! for other outputs), and reports newly dropped records as a warning.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use awm_core::Timestamp;

/// What a [`Record`] says; the meaning of `a`, `b` and `c` depends on it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u16)]
pub enum RecordKind {
    /// A free-form event: `a` = event code, `b`, `c` = payload.
    Event = 0,
    /// A loop wake: `a` = deadline index, `b` = lateness ns.
    Wake = 1,
    /// Deadlines skipped after an overrun: `a` = index served, `b` = missed count.
    MissedPeriods = 2,
    /// A tick's work ran long: `a` = index, `b` = work ns, `c` = budget fraction used.
    Overrun = 3,
    /// A named measurement: `a` = id, `c` = value.
    Value = 4,
    /// A warning: `a` = code, `b`, `c` = payload.
    Warning = 5,
    /// An error: `a` = code, `b`, `c` = payload.
    Error = 6,
}

impl RecordKind {
    /// The kind's name as it appears in the log.
    pub fn name(self) -> &'static str {
        match self {
            RecordKind::Event => "event",
            RecordKind::Wake => "wake",
            RecordKind::MissedPeriods => "missed_periods",
            RecordKind::Overrun => "overrun",
            RecordKind::Value => "value",
            RecordKind::Warning => "warning",
            RecordKind::Error => "error",
        }
    }
}

/// One fixed-size log record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Record {
    /// When it happened.
    pub ts: Timestamp,
    /// What it is.
    pub kind: RecordKind,
    /// First integer payload.
    pub a: u64,
    /// Second integer payload.
    pub b: u64,
    /// Float payload.
    pub c: f64,
}

impl Record {
    /// A record.
    pub const fn new(ts: Timestamp, kind: RecordKind, a: u64, b: u64, c: f64) -> Self {
        Self { ts, kind, a, b, c }
    }
}

/// The counters both ends read.
#[derive(Debug, Default)]
struct Stats {
    dropped: AtomicU64,
    written: AtomicU64,
}

/// Creates a ring of at least `capacity` records (rounded up to a power of two, minimum 2). This
/// allocates; writing never does. The ring is `rtrb`'s wait-free SPSC ring buffer; this module adds
/// the drop-and-count policy and the logger thread.
pub fn channel<T: Copy + Send>(capacity: usize) -> (Producer<T>, Consumer<T>) {
    let cap = capacity.max(2).next_power_of_two();
    let (tx, rx) = rtrb::RingBuffer::new(cap);
    let stats = Arc::new(Stats::default());
    (
        Producer {
            ring: tx,
            stats: stats.clone(),
        },
        Consumer { ring: rx, stats },
    )
}

/// The writing end (one per ring; the RT thread owns it).
pub struct Producer<T> {
    ring: rtrb::Producer<T>,
    stats: Arc<Stats>,
}

/// The reading end (the logger thread owns it).
pub struct Consumer<T> {
    ring: rtrb::Consumer<T>,
    stats: Arc<Stats>,
}

impl<T> std::fmt::Debug for Producer<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Producer")
            .field("capacity", &self.ring.buffer().capacity())
            .finish_non_exhaustive()
    }
}

impl<T> std::fmt::Debug for Consumer<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Consumer")
            .field("capacity", &self.ring.buffer().capacity())
            .finish_non_exhaustive()
    }
}

impl<T: Copy + Send> Producer<T> {
    /// Appends `v`; when the ring is full drops it, counts it and returns `false`. Wait-free, no
    /// allocation, no system call.
    #[inline]
    pub fn push(&mut self, v: T) -> bool {
        if self.ring.push(v).is_err() {
            self.stats.dropped.fetch_add(1, Ordering::Relaxed);
            return false;
        }
        self.stats.written.fetch_add(1, Ordering::Relaxed);
        true
    }

    /// Records dropped because the ring was full, so far.
    pub fn dropped(&self) -> u64 {
        self.stats.dropped.load(Ordering::Relaxed)
    }

    /// The ring's capacity.
    pub fn capacity(&self) -> usize {
        self.ring.buffer().capacity()
    }
}

impl<T: Copy + Send> Consumer<T> {
    /// Takes the oldest record, if any.
    #[inline]
    pub fn pop(&mut self) -> Option<T> {
        self.ring.pop().ok()
    }

    /// Pops every available record into `f`; returns how many.
    pub fn drain(&mut self, mut f: impl FnMut(T)) -> usize {
        let mut n = 0;
        while let Some(v) = self.pop() {
            f(v);
            n += 1;
        }
        n
    }

    /// Records dropped because the ring was full, so far.
    pub fn dropped(&self) -> u64 {
        self.stats.dropped.load(Ordering::Relaxed)
    }

    /// Records accepted by the ring, so far.
    pub fn written(&self) -> u64 {
        self.stats.written.load(Ordering::Relaxed)
    }

    /// Whether the producer is gone (its records may still be waiting).
    pub fn producer_gone(&self) -> bool {
        self.ring.is_abandoned()
    }
}

/// The RT-side writer of [`Record`]s.
pub type RtLogWriter = Producer<Record>;

/// Emits `r` through `tracing` (target `awm::rt`), at WARN for warnings and missed periods, ERROR
/// for errors and DEBUG otherwise. Used by the logger thread; never call it from RT code.
pub fn emit_tracing(r: &Record) {
    let ts_s = r.ts.as_secs_f64();
    let kind = r.kind.name();
    match r.kind {
        RecordKind::Error => {
            tracing::error!(target: "awm::rt", ts_s, kind, a = r.a, b = r.b, c = r.c, "rt record")
        }
        RecordKind::Warning | RecordKind::MissedPeriods | RecordKind::Overrun => {
            tracing::warn!(target: "awm::rt", ts_s, kind, a = r.a, b = r.b, c = r.c, "rt record")
        }
        _ => {
            tracing::debug!(target: "awm::rt", ts_s, kind, a = r.a, b = r.b, c = r.c, "rt record")
        }
    }
}

/// What the logger thread reports when it stops.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoggerStats {
    /// Records emitted.
    pub emitted: u64,
    /// Records the ring dropped (full).
    pub dropped: u64,
}

/// The logger thread that drains a ring.
#[derive(Debug)]
pub struct Logger {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<LoggerStats>>,
}

impl Logger {
    /// Spawns a thread (`awm-rtlog`) that every `interval` drains `consumer` and emits each record
    /// through `tracing` with the dispatcher that is the default on the calling thread now.
    pub fn spawn(consumer: Consumer<Record>, interval: Duration) -> std::io::Result<Self> {
        Self::spawn_with_sink(consumer, interval, |r: &Record| emit_tracing(r))
    }

    /// As [`Logger::spawn`], but hands each record to `sink` instead of [`emit_tracing`]. Newly
    /// dropped records are still reported through `tracing` (WARN).
    pub fn spawn_with_sink<T, F>(
        mut consumer: Consumer<T>,
        interval: Duration,
        mut sink: F,
    ) -> std::io::Result<Self>
    where
        T: Copy + Send + 'static,
        F: FnMut(&T) + Send + 'static,
    {
        let stop = Arc::new(AtomicBool::new(false));
        let stop2 = stop.clone();
        let dispatch = tracing::dispatcher::get_default(|d| d.clone());
        let handle = std::thread::Builder::new()
            .name("awm-rtlog".into())
            .spawn(move || {
                tracing::dispatcher::with_default(&dispatch, || {
                    let mut emitted = 0u64;
                    let mut dropped_seen = 0u64;
                    loop {
                        let stopping = stop2.load(Ordering::Acquire) || consumer.producer_gone();
                        emitted += consumer.drain(|r| sink(&r)) as u64;
                        let dropped = consumer.dropped();
                        if dropped > dropped_seen {
                            tracing::warn!(
                                target: "awm::rt",
                                new = dropped - dropped_seen,
                                total = dropped,
                                "rt log ring full: records dropped"
                            );
                            dropped_seen = dropped;
                        }
                        if stopping {
                            // One last drain after seeing the stop flag: nothing written before
                            // `stop()` is lost.
                            emitted += consumer.drain(|r| sink(&r)) as u64;
                            return LoggerStats {
                                emitted,
                                dropped: consumer.dropped(),
                            };
                        }
                        std::thread::park_timeout(interval);
                    }
                })
            })?;
        Ok(Self {
            stop,
            handle: Some(handle),
        })
    }

    /// Drains what is left, stops the thread and returns its statistics.
    pub fn stop(mut self) -> LoggerStats {
        self.stop_inner().unwrap_or(LoggerStats {
            emitted: 0,
            dropped: 0,
        })
    }

    fn stop_inner(&mut self) -> Option<LoggerStats> {
        self.stop.store(true, Ordering::Release);
        let h = self.handle.take()?;
        h.thread().unpark();
        h.join().ok()
    }
}

impl Drop for Logger {
    fn drop(&mut self) {
        let _ = self.stop_inner();
    }
}
