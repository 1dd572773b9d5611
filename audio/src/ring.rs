//! The lock-free single-producer, single-consumer sample ring between a capture callback and the
//! front-end thread.
//!
//! The producer (a cpal data callback, a WAV player, a synthetic generator) never blocks, never
//! allocates and makes no syscall: when the ring is full the samples that do not fit are dropped
//! and counted, and the count is visible to the consumer ([`RingConsumer::overruns`]) so a gap is
//! always reported, never silent. Each push also records a timestamp anchor (absolute sample
//! index, monotonic time of that sample), from which the consumer derives the time of any sample.

use crate::sync::{Arc, AtomicU64, Ordering, SampleCell, fence, spin};

use awm_core::Timestamp;

struct Shared {
    buf: Box<[SampleCell]>,
    mask: u64,
    rate: u32,
    /// Samples written so far (only the producer stores).
    head: AtomicU64,
    /// Samples read so far (only the consumer stores).
    tail: AtomicU64,
    /// Samples dropped because the ring was full.
    dropped: AtomicU64,
    /// Pushes that dropped samples.
    overrun_events: AtomicU64,
    /// Seqlock over the anchor: odd while the producer rewrites it.
    anchor_seq: AtomicU64,
    anchor_index: AtomicU64,
    anchor_ns: AtomicU64,
    /// Samples with an index below this were disowned by the producer (suspect input).
    disowned_before: AtomicU64,
}

// SAFETY: a slot is written only by the single producer while it lies in [tail+cap, head) space
// not yet published, and read only by the single consumer after `head` (Release) published it and
// before `tail` (Release) hands it back; the index protocol makes the accesses disjoint.
unsafe impl Sync for Shared {}
// SAFETY: see `Sync`; the cells hold plain `f32`.
unsafe impl Send for Shared {}

/// Creates a ring holding at least `capacity` samples of a stream at `sample_rate` Hz.
pub fn sample_ring(capacity: usize, sample_rate: u32) -> (RingProducer, RingConsumer) {
    let cap = capacity.max(2).next_power_of_two();
    let shared = Arc::new(Shared {
        buf: (0..cap).map(|_| SampleCell::new(0.0)).collect(),
        mask: cap as u64 - 1,
        rate: sample_rate.max(1),
        head: AtomicU64::new(0),
        tail: AtomicU64::new(0),
        dropped: AtomicU64::new(0),
        overrun_events: AtomicU64::new(0),
        anchor_seq: AtomicU64::new(0),
        anchor_index: AtomicU64::new(0),
        anchor_ns: AtomicU64::new(0),
        disowned_before: AtomicU64::new(0),
    });
    (
        RingProducer {
            shared: shared.clone(),
        },
        RingConsumer { shared },
    )
}

/// The writing end. Exactly one exists per ring.
pub struct RingProducer {
    shared: Arc<Shared>,
}

impl std::fmt::Debug for RingProducer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RingProducer")
            .field("capacity", &self.capacity())
            .finish_non_exhaustive()
    }
}

impl RingProducer {
    /// Total capacity in samples.
    pub fn capacity(&self) -> usize {
        self.shared.buf.len()
    }

    /// The sample rate this ring carries.
    pub fn sample_rate(&self) -> u32 {
        self.shared.rate
    }

    /// Free space right now.
    pub fn free(&self) -> usize {
        let s = &self.shared;
        let head = s.head.load(Ordering::Relaxed);
        let tail = s.tail.load(Ordering::Acquire);
        self.capacity() - (head - tail) as usize
    }

    /// Writes `samples`, the first of which was captured at `first`. Returns how many were
    /// written; the rest were dropped and counted as an overrun.
    pub fn push(&mut self, samples: &[f32], first: Timestamp) -> usize {
        self.push_iter(samples.iter().copied(), first)
    }

    /// Writes the samples of an iterator (for format conversion straight from a device buffer).
    pub fn push_iter<I>(&mut self, samples: I, first: Timestamp) -> usize
    where
        I: ExactSizeIterator<Item = f32>,
    {
        let head = self.shared.head.load(Ordering::Relaxed);
        self.set_anchor(head, first);
        let s = &*self.shared;
        let n = samples.len();
        let tail = s.tail.load(Ordering::Acquire);
        let free = s.buf.len() - (head - tail) as usize;
        let written = n.min(free);
        for (i, x) in samples.take(written).enumerate() {
            let slot = &s.buf[((head + i as u64) & s.mask) as usize];
            // SAFETY: slots in [head, tail + cap) belong to the producer until `head` moves.
            unsafe { slot.write(x) };
        }
        s.head.store(head + written as u64, Ordering::Release);
        if written < n {
            s.dropped.fetch_add((n - written) as u64, Ordering::Relaxed);
            s.overrun_events.fetch_add(1, Ordering::Relaxed);
        }
        written
    }

    /// Reports `samples` lost before the next push (a source that knows its input has a hole,
    /// e.g. a sequence gap on IPC): counted like an overrun, so the consumer sees a gap and
    /// restarts its chain exactly as after the ring dropped samples. Wait-free, no allocation.
    pub fn report_lost(&mut self, samples: u64) {
        let s = &*self.shared;
        s.dropped.fetch_add(samples, Ordering::Relaxed);
        s.overrun_events.fetch_add(1, Ordering::Relaxed);
    }

    /// Disowns every sample pushed so far: the source found out that its recent input is not
    /// the microphone's (e.g. a device that suddenly delivers faster than its clock). The
    /// consumer ([`crate::frontend::FrontendWorker`]) marks every frame computed from them bad.
    /// Wait-free, no allocation.
    pub fn disown_pushed(&mut self) {
        let s = &*self.shared;
        let head = s.head.load(Ordering::Relaxed);
        s.disowned_before.fetch_max(head, Ordering::Release);
    }

    fn set_anchor(&self, index: u64, ts: Timestamp) {
        let s = &*self.shared;
        let seq = s.anchor_seq.load(Ordering::Relaxed);
        s.anchor_seq.store(seq + 1, Ordering::Relaxed);
        fence(Ordering::Release);
        s.anchor_index.store(index, Ordering::Relaxed);
        s.anchor_ns.store(ts.0, Ordering::Relaxed);
        s.anchor_seq.store(seq + 2, Ordering::Release);
    }
}

/// The reading end. Exactly one exists per ring.
pub struct RingConsumer {
    shared: Arc<Shared>,
}

impl std::fmt::Debug for RingConsumer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RingConsumer")
            .field("available", &self.available())
            .field("dropped", &self.overruns())
            .finish_non_exhaustive()
    }
}

/// Overrun counters of a ring.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Overruns {
    /// Samples dropped in total.
    pub samples: u64,
    /// Pushes that dropped at least one sample.
    pub events: u64,
}

impl RingConsumer {
    /// Samples waiting to be read.
    pub fn available(&self) -> usize {
        let s = &self.shared;
        (s.head.load(Ordering::Acquire) - s.tail.load(Ordering::Relaxed)) as usize
    }

    /// The sample rate this ring carries.
    pub fn sample_rate(&self) -> u32 {
        self.shared.rate
    }

    /// Absolute index of the next sample [`RingConsumer::pop`] returns.
    pub fn read_index(&self) -> u64 {
        self.shared.tail.load(Ordering::Relaxed)
    }

    /// What the producer had to drop so far.
    pub fn overruns(&self) -> Overruns {
        Overruns {
            samples: self.shared.dropped.load(Ordering::Relaxed),
            events: self.shared.overrun_events.load(Ordering::Relaxed),
        }
    }

    /// Samples with an absolute index below this were disowned by the producer
    /// ([`RingProducer::disown_pushed`]); 0 when none were.
    pub fn disowned_before(&self) -> u64 {
        self.shared.disowned_before.load(Ordering::Acquire)
    }

    /// Reads up to `out.len()` samples; returns how many, and the absolute index of the first.
    pub fn pop(&mut self, out: &mut [f32]) -> (usize, u64) {
        let s = &*self.shared;
        let tail = s.tail.load(Ordering::Relaxed);
        let head = s.head.load(Ordering::Acquire);
        let n = ((head - tail) as usize).min(out.len());
        for (i, o) in out[..n].iter_mut().enumerate() {
            let slot = &s.buf[((tail + i as u64) & s.mask) as usize];
            // SAFETY: slots in [tail, head) were published by the producer's Release store of head.
            *o = unsafe { slot.read() };
        }
        s.tail.store(tail + n as u64, Ordering::Release);
        (n, tail)
    }

    /// The monotonic time of the sample with absolute index `index`, from the newest anchor.
    pub fn timestamp_of(&self, index: u64) -> Timestamp {
        let s = &*self.shared;
        let (a_idx, a_ns) = loop {
            let s1 = s.anchor_seq.load(Ordering::Acquire);
            let idx = s.anchor_index.load(Ordering::Relaxed);
            let ns = s.anchor_ns.load(Ordering::Relaxed);
            fence(Ordering::Acquire);
            let s2 = s.anchor_seq.load(Ordering::Relaxed);
            if s1 == s2 && s1.is_multiple_of(2) {
                break (idx, ns);
            }
            spin();
        };
        let rate = s.rate as i128;
        let offset_ns = (index as i128 - a_idx as i128) * 1_000_000_000 / rate;
        Timestamp((a_ns as i128 + offset_ns).max(0) as u64)
    }
}
