//! Lock-free cells between real-time threads: [`SeqCell`] (the newest value of a fixed number of
//! 64-bit words, one writer, any readers: a sequence lock over atomics) and [`Mailbox`] (a
//! single-slot handover of a boxed value). Neither allocates after construction, takes a lock or
//! makes a system call. Both are model-checked with `loom` (`rt/loom/`, run with
//! `RUSTFLAGS="--cfg awm_loom"`; see rt/README.md).

#[cfg(awm_loom)]
use loom::sync::atomic::{AtomicPtr, AtomicU64, Ordering, fence};
#[cfg(not(awm_loom))]
use std::sync::atomic::{AtomicPtr, AtomicU64, Ordering, fence};

#[cfg(awm_loom)]
fn relax() {
    loom::thread::yield_now();
}
#[cfg(not(awm_loom))]
fn relax() {
    std::hint::spin_loop();
}

/// How often [`SeqCell::read`] retries a copy torn by a concurrent write before it gives up.
pub const READ_RETRIES: usize = 4;

/// The newest value of `len` 64-bit words: one writer ([`SeqCell::write`]), any readers
/// ([`SeqCell::read`]). A sequence lock over atomics: the sequence number is odd while a write is
/// in progress, and a reader keeps a copy only if the number was even and unchanged across it.
/// A reader never blocks the writer; a reader that meets writes on every retry returns `None`.
#[derive(Debug)]
pub struct SeqCell {
    seq: AtomicU64,
    words: Box<[AtomicU64]>,
}

impl SeqCell {
    /// A cell of `len` words, never written (reads return `None`).
    pub fn new(len: usize) -> Self {
        Self {
            seq: AtomicU64::new(0),
            words: (0..len).map(|_| AtomicU64::new(0)).collect(),
        }
    }

    /// The number of words.
    pub fn len(&self) -> usize {
        self.words.len()
    }

    /// Whether the cell holds no words at all.
    pub fn is_empty(&self) -> bool {
        self.words.is_empty()
    }

    /// Publishes `words` (the first [`SeqCell::len`] of them; missing ones are 0). Single writer
    /// only: two threads writing at once would corrupt the sequence. Wait-free.
    pub fn write(&self, words: impl IntoIterator<Item = u64>) {
        let s = self.seq.load(Ordering::Relaxed);
        self.seq.store(s.wrapping_add(1), Ordering::Relaxed);
        fence(Ordering::Release);
        let mut it = words.into_iter();
        for cell in self.words.iter() {
            cell.store(it.next().unwrap_or(0), Ordering::Relaxed);
        }
        self.seq.store(s.wrapping_add(2), Ordering::Release);
    }

    /// Copies the value into `out` (its first `min(out.len(), len)` words) if one newer than
    /// `last_seq` is there, and returns its sequence number (even, never 0). `None`: never
    /// written, nothing newer than `last_seq`, or a write in progress on every retry (`out` may
    /// then hold a torn copy and must not be used).
    pub fn read(&self, last_seq: u64, out: &mut [u64]) -> Option<u64> {
        for _ in 0..READ_RETRIES {
            let s1 = self.seq.load(Ordering::Acquire);
            if s1 == last_seq || s1 == 0 {
                return None;
            }
            if s1 & 1 == 1 {
                relax();
                continue;
            }
            for (o, cell) in out.iter_mut().zip(self.words.iter()) {
                *o = cell.load(Ordering::Relaxed);
            }
            fence(Ordering::Acquire);
            if self.seq.load(Ordering::Relaxed) == s1 {
                return Some(s1);
            }
            relax();
        }
        None
    }
}

/// A single-slot mailbox for a boxed value: one side [`put`](Self::put)s (allocated off the
/// real-time thread), the other [`take`](Self::take)s; no lock, no allocation on either side (the
/// box moves, `take` does not free it).
#[derive(Debug)]
pub struct Mailbox<T> {
    ptr: AtomicPtr<T>,
}

impl<T> Default for Mailbox<T> {
    fn default() -> Self {
        Self {
            ptr: AtomicPtr::new(std::ptr::null_mut()),
        }
    }
}

impl<T> Mailbox<T> {
    /// An empty mailbox.
    pub fn new() -> Self {
        Self::default()
    }

    /// Leaves `v` unless the mailbox is occupied (then `v` comes back).
    pub fn put(&self, v: Box<T>) -> Result<(), Box<T>> {
        let p = Box::into_raw(v);
        match self.ptr.compare_exchange(
            std::ptr::null_mut(),
            p,
            Ordering::AcqRel,
            Ordering::Acquire,
        ) {
            Ok(_) => Ok(()),
            // SAFETY: `p` came from `Box::into_raw` above and was not published.
            Err(_) => Err(unsafe { Box::from_raw(p) }),
        }
    }

    /// Takes the value, if any.
    pub fn take(&self) -> Option<Box<T>> {
        let p = self.ptr.swap(std::ptr::null_mut(), Ordering::AcqRel);
        // SAFETY: a non-null pointer here was published by `put` from `Box::into_raw` and the
        // swap gave this caller exclusive ownership.
        (!p.is_null()).then(|| unsafe { Box::from_raw(p) })
    }

    /// Whether a value is waiting.
    pub fn is_occupied(&self) -> bool {
        !self.ptr.load(Ordering::Acquire).is_null()
    }
}

impl<T> Drop for Mailbox<T> {
    fn drop(&mut self) {
        drop(self.take());
    }
}

// SAFETY: the mailbox hands a `Box<T>` from one thread to another; `T: Send` suffices.
unsafe impl<T: Send> Send for Mailbox<T> {}
// SAFETY: all access goes through the atomic pointer; ownership moves with the swap.
unsafe impl<T: Send> Sync for Mailbox<T> {}

#[cfg(all(test, not(awm_loom)))]
mod tests {
    use super::*;

    #[test]
    fn a_seq_cell_hands_over_each_value_once() {
        let c = SeqCell::new(3);
        let mut out = [0u64; 3];
        assert_eq!(c.read(0, &mut out), None, "never written");
        c.write([1, 2, 3]);
        let s = c.read(0, &mut out).unwrap();
        assert_eq!(out, [1, 2, 3]);
        assert_eq!(c.read(s, &mut out), None, "nothing newer");
        c.write([4]);
        let s2 = c.read(s, &mut out).unwrap();
        assert!(s2 > s);
        assert_eq!(out, [4, 0, 0], "missing words are written as 0");
    }

    #[test]
    fn a_seq_cell_never_returns_a_torn_value_under_a_racing_writer() {
        // Every value written is [k, k, k, k]; a torn copy would mix two k.
        let c = std::sync::Arc::new(SeqCell::new(4));
        let w = c.clone();
        let writer = std::thread::spawn(move || {
            for k in 1..=200_000u64 {
                w.write([k; 4]);
            }
        });
        let (mut last, mut seen) = (0, 0u64);
        let mut out = [0u64; 4];
        while !writer.is_finished() {
            if let Some(s) = c.read(last, &mut out) {
                assert!(out.iter().all(|v| *v == out[0]), "torn copy {out:?}");
                assert!(out[0] >= seen, "went back from {seen} to {}", out[0]);
                seen = out[0];
                last = s;
            }
        }
        writer.join().unwrap();
        assert!(c.read(0, &mut out).is_some());
        assert_eq!(out, [200_000; 4]);
    }

    #[test]
    fn a_mailbox_holds_one_value_and_gives_it_back_when_full() {
        let m = Mailbox::new();
        assert!(m.put(Box::new(1)).is_ok());
        assert!(m.is_occupied());
        assert_eq!(*m.put(Box::new(2)).unwrap_err(), 2);
        assert_eq!(m.take().map(|b| *b), Some(1));
        assert!(m.take().is_none());
        assert!(!m.is_occupied());
    }
}
