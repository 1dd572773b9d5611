//! The rolling spectrogram window: the last N frames, written by the front-end thread, snapshotted
//! by the control loop without ever blocking the writer.
//!
//! Frames live in a ring of `N + slack` slots of atomic cells. The writer is wait-free: it announces
//! the frame it starts (`started`), writes the cells, then publishes it (`published`). A reader
//! copies the newest N frames and afterwards checks, seqlock-style, that the writer did not reach
//! any slot it copied; if it did (the reader was stalled for `slack` frames), it retries. Cells are
//! `AtomicU32` holding `f32` bits, so a racing read is never undefined behaviour, only discarded.

use crate::sync::{Arc, AtomicU32, AtomicU64, Ordering, fence, spin};

use awm_core::Timestamp;

/// Why a snapshot could not be taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum WindowError {
    /// Fewer than N frames have been produced since start-up.
    #[error("spectrogram window still filling: {have} of {need} frames")]
    Filling {
        /// Frames produced so far.
        have: u64,
        /// Frames a snapshot needs.
        need: usize,
    },
    /// The output buffer has the wrong length.
    #[error("snapshot buffer holds {got} values, the window needs {need}")]
    BufferSize {
        /// Values in the buffer given.
        got: usize,
        /// Values needed (frames × bins).
        need: usize,
    },
    /// The writer overtook the reader on every retry (the reader is starved).
    #[error("spectrogram snapshot retried {0} times and the writer kept overtaking")]
    Contended(u32),
}

/// What a snapshot holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SnapshotMeta {
    /// Index (since start-up) of the newest frame in the snapshot.
    pub newest_frame: u64,
    /// Time of the first sample of the newest frame.
    pub newest_ts: Timestamp,
    /// Time of the first sample of the oldest frame.
    pub oldest_ts: Timestamp,
    /// Retries needed (0 unless the reader was stalled).
    pub retries: u32,
    /// Frames of the snapshot the writer marked bad ([`WindowWriter::push_marked`],
    /// [`WindowWriter::mark_all_bad`]: computed from non-finite input samples, or from input the
    /// source disowned); 0 for a clean window. A count from the newest bad frame on, so it is
    /// never below the truth.
    pub bad_frames: u64,
}

struct Shared {
    frames: usize,
    bins: usize,
    slots: usize,
    cells: Box<[AtomicU32]>,
    stamps: Box<[AtomicU64]>,
    started: AtomicU64,
    published: AtomicU64,
    /// 1 + index of the newest frame marked bad (0: none).
    bad_end: AtomicU64,
}

/// Creates a window of `frames` × `bins` with `slack` extra slots for stalled readers.
pub fn spectrogram_window(
    frames: usize,
    bins: usize,
    slack: usize,
) -> (WindowWriter, WindowReader) {
    let frames = frames.max(1);
    let slots = frames + slack.max(1);
    let shared = Arc::new(Shared {
        frames,
        bins,
        slots,
        cells: (0..slots * bins).map(|_| AtomicU32::new(0)).collect(),
        stamps: (0..slots).map(|_| AtomicU64::new(0)).collect(),
        started: AtomicU64::new(0),
        published: AtomicU64::new(0),
        bad_end: AtomicU64::new(0),
    });
    (
        WindowWriter {
            shared: shared.clone(),
        },
        WindowReader { shared },
    )
}

/// The front-end thread's end.
pub struct WindowWriter {
    shared: Arc<Shared>,
}

impl std::fmt::Debug for WindowWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WindowWriter")
            .field("published", &self.shared.published.load(Ordering::Relaxed))
            .finish_non_exhaustive()
    }
}

impl WindowWriter {
    /// Appends a frame (`bins` values; extra values are ignored, missing ones read as 0).
    pub fn push(&mut self, frame: &[f32], first_sample: Timestamp) {
        self.push_marked(frame, first_sample, false);
    }

    /// As [`WindowWriter::push`]; `bad` marks the frame bad: every snapshot that holds it
    /// reports it in [`SnapshotMeta::bad_frames`]. Wait-free, no allocation.
    pub fn push_marked(&mut self, frame: &[f32], first_sample: Timestamp, bad: bool) {
        let s = &*self.shared;
        let idx = s.published.load(Ordering::Relaxed);
        if bad {
            // Before the frame is published: a snapshot that sees it sees the mark.
            s.bad_end.store(idx + 1, Ordering::Release);
        }
        s.started.store(idx + 1, Ordering::Relaxed);
        fence(Ordering::Release);
        let slot = (idx % s.slots as u64) as usize;
        let cells = &s.cells[slot * s.bins..(slot + 1) * s.bins];
        for (i, c) in cells.iter().enumerate() {
            c.store(
                frame.get(i).copied().unwrap_or(0.0).to_bits(),
                Ordering::Relaxed,
            );
        }
        s.stamps[slot].store(first_sample.0, Ordering::Relaxed);
        s.published.store(idx + 1, Ordering::Release);
    }

    /// Frames written so far.
    pub fn frames_written(&self) -> u64 {
        self.shared.published.load(Ordering::Relaxed)
    }

    /// Marks every frame written so far bad (their input turned out to be suspect after they
    /// were computed): a snapshot is clean again once N frames have been pushed after this.
    pub fn mark_all_bad(&mut self) {
        let s = &*self.shared;
        let end = s.published.load(Ordering::Relaxed);
        s.bad_end.fetch_max(end, Ordering::Release);
    }
}

/// The control loop's end. Cloneable: any number of readers may snapshot.
#[derive(Clone)]
pub struct WindowReader {
    shared: Arc<Shared>,
}

impl std::fmt::Debug for WindowReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WindowReader")
            .field("frames", &self.shared.frames)
            .field("bins", &self.shared.bins)
            .finish_non_exhaustive()
    }
}

const MAX_RETRIES: u32 = 16;

impl WindowReader {
    /// Frames per snapshot (N).
    pub fn frames(&self) -> usize {
        self.shared.frames
    }

    /// Values per frame.
    pub fn bins(&self) -> usize {
        self.shared.bins
    }

    /// Frames written so far.
    pub fn frames_written(&self) -> u64 {
        self.shared.published.load(Ordering::Acquire)
    }

    /// Copies the newest N frames, oldest first, row-major `[N][bins]`, into `out`.
    /// Never blocks the writer and never allocates.
    pub fn snapshot(&self, out: &mut [f32]) -> Result<SnapshotMeta, WindowError> {
        let s = &*self.shared;
        let need = s.frames * s.bins;
        if out.len() != need {
            return Err(WindowError::BufferSize {
                got: out.len(),
                need,
            });
        }
        for retries in 0..MAX_RETRIES {
            let end = s.published.load(Ordering::Acquire);
            if end < s.frames as u64 {
                return Err(WindowError::Filling {
                    have: end,
                    need: s.frames,
                });
            }
            let first = end - s.frames as u64;
            for (row, f) in (first..end).enumerate() {
                let slot = (f % s.slots as u64) as usize;
                let cells = &s.cells[slot * s.bins..(slot + 1) * s.bins];
                for (o, c) in out[row * s.bins..(row + 1) * s.bins].iter_mut().zip(cells) {
                    *o = f32::from_bits(c.load(Ordering::Relaxed));
                }
            }
            let oldest = s.stamps[(first % s.slots as u64) as usize].load(Ordering::Relaxed);
            let newest = s.stamps[((end - 1) % s.slots as u64) as usize].load(Ordering::Relaxed);
            fence(Ordering::Acquire);
            // A frame f started by the writer reuses the slot of f - slots; the copy is intact if no
            // started frame reached back into [first, end).
            let started = s.started.load(Ordering::Relaxed);
            if started <= first + s.slots as u64 {
                let bad_end = s.bad_end.load(Ordering::Acquire);
                return Ok(SnapshotMeta {
                    bad_frames: bad_end.saturating_sub(first).min(s.frames as u64),
                    newest_frame: end - 1,
                    newest_ts: Timestamp(newest),
                    oldest_ts: Timestamp(oldest),
                    retries,
                });
            }
            spin();
        }
        Err(WindowError::Contended(MAX_RETRIES))
    }
}
