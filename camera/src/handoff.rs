//! Lock-free latest-frame handoff between the camera thread and the control loop: the
//! `triple_buffer` crate's wait-free triple buffer of pre-allocated frame slots.
//!
//! The writer ([`FrameWriter`]) fills its private slot in place and publishes it; it never waits.
//! The reader ([`FrameReader`]) takes the most recently published slot when there is something
//! new, and otherwise keeps reading the slot it has; it never waits either. Frames the reader did
//! not get to in time are overwritten (latest wins), which is what a control loop wants from a
//! camera. (Until issue 26 this was a triple buffer of our own over one atomic byte; the crate is
//! the same protocol, well kept and tested upstream.)

use std::time::Duration;

use awm_core::Timestamp;

use crate::{CameraError, FrameMeta};

#[derive(Debug, Clone)]
struct Slot {
    meta: FrameMeta,
    len: usize,
    data: Box<[u8]>,
}

/// Creates a handoff whose slots each hold up to `capacity` bytes (e.g. the largest RGB8 frame,
/// `width * height * 3`). All memory is allocated here; publishing and reading allocate nothing.
pub fn frame_handoff(capacity: usize) -> (FrameWriter, FrameReader) {
    let empty = Slot {
        meta: FrameMeta::default(),
        len: 0,
        data: vec![0u8; capacity].into_boxed_slice(),
    };
    let (input, output) = triple_buffer::triple_buffer(&empty);
    (
        FrameWriter { input, capacity },
        FrameReader {
            output,
            has_frame: false,
        },
    )
}

/// The producer end (camera thread). Not `Clone`: one writer.
#[derive(Debug)]
pub struct FrameWriter {
    input: triple_buffer::Input<Slot>,
    capacity: usize,
}

impl FrameWriter {
    /// Slot capacity in bytes.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// The writer's private slot, all `capacity` bytes, to fill in place before
    /// [`commit`](Self::commit) (saves a copy when a conversion can write straight into it).
    pub fn slot_mut(&mut self) -> &mut [u8] {
        &mut self.input.input_buffer_mut().data
    }

    /// Publishes the first `len` bytes of the private slot as the frame `meta`, making it the
    /// latest. Never blocks.
    pub fn commit(&mut self, meta: FrameMeta, len: usize) -> Result<(), CameraError> {
        if len > self.capacity {
            return Err(CameraError::FrameTooLarge {
                len,
                capacity: self.capacity,
            });
        }
        let slot = self.input.input_buffer_mut();
        slot.meta = meta;
        slot.len = len;
        self.input.publish();
        Ok(())
    }

    /// Copies `data` into the private slot and publishes it as the frame `meta`. Never blocks.
    pub fn publish(&mut self, meta: FrameMeta, data: &[u8]) -> Result<(), CameraError> {
        if data.len() > self.capacity {
            return Err(CameraError::FrameTooLarge {
                len: data.len(),
                capacity: self.capacity,
            });
        }
        self.slot_mut()[..data.len()].copy_from_slice(data);
        self.commit(meta, data.len())
    }
}

/// Decodes a payload of native-endian f32 values (a preprocessed model input, as the daemon's
/// camera chain publishes it) into `dst`, in one pass. False, and `dst` untouched, when the
/// payload does not hold exactly `dst.len()` values.
pub fn decode_f32(bytes: &[u8], dst: &mut [f32]) -> bool {
    if bytes.len() != dst.len() * 4 {
        return false;
    }
    for (v, b) in dst.iter_mut().zip(bytes.chunks_exact(4)) {
        *v = f32::from_ne_bytes([b[0], b[1], b[2], b[3]]);
    }
    true
}

/// The latest frame as the reader sees it; borrowed from the reader's slot until the next call.
#[derive(Debug, Clone, Copy)]
pub struct LatestFrame<'a> {
    /// The frame's metadata.
    pub meta: FrameMeta,
    /// Its bytes (packed RGB8 for frames from a [`crate::CameraSource`]).
    pub data: &'a [u8],
    /// Whether this frame was published since the previous read.
    pub is_new: bool,
}

/// The consumer end (control loop). Not `Clone`: one reader.
#[derive(Debug)]
pub struct FrameReader {
    output: triple_buffer::Output<Slot>,
    has_frame: bool,
}

impl FrameReader {
    /// Whether a frame newer than the one last read is waiting. One atomic load.
    pub fn has_new(&self) -> bool {
        self.output.updated()
    }

    /// The latest complete frame, or `None` if none has been published yet. Never blocks.
    pub fn latest(&mut self) -> Option<LatestFrame<'_>> {
        let is_new = self.output.update();
        self.has_frame |= is_new;
        if !self.has_frame {
            return None;
        }
        let slot = self.output.output_buffer();
        Some(LatestFrame {
            meta: slot.meta,
            data: &slot.data[..slot.len],
            is_new,
        })
    }

    /// The latest frame if it is no older than `max_age` at `now`; [`CameraError::NoFrame`] before
    /// the first frame and [`CameraError::StaleFrame`] once the camera has stopped delivering.
    pub fn latest_fresh(
        &mut self,
        now: Timestamp,
        max_age: Duration,
    ) -> Result<LatestFrame<'_>, CameraError> {
        let f = self.latest().ok_or(CameraError::NoFrame)?;
        f.meta.check_fresh(now, max_age)?;
        Ok(f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta(seq: u64) -> FrameMeta {
        FrameMeta {
            ts: Timestamp(seq * 10),
            seq,
            width: 1,
            height: 1,
        }
    }

    #[test]
    fn decode_f32_reads_native_endian_values_or_refuses_a_wrong_length() {
        let vals = [1.5_f32, -2.0, f32::MAX];
        let bytes: Vec<u8> = vals.iter().flat_map(|v| v.to_ne_bytes()).collect();
        let mut dst = [0.0_f32; 3];
        assert!(decode_f32(&bytes, &mut dst));
        assert_eq!(dst, vals);
        let mut short = [7.0_f32; 2];
        assert!(!decode_f32(&bytes, &mut short));
        assert_eq!(short, [7.0; 2]);
    }

    #[test]
    fn latest_wins_and_new_flag() {
        let (mut w, mut r) = frame_handoff(4);
        assert!(r.latest().is_none());
        assert!(!r.has_new());
        w.publish(meta(0), &[0, 0]).unwrap();
        w.publish(meta(1), &[1, 1, 1]).unwrap();
        assert!(r.has_new());
        let f = r.latest().unwrap();
        assert_eq!((f.meta.seq, f.data, f.is_new), (1, &[1u8, 1, 1][..], true));
        let f = r.latest().unwrap();
        assert_eq!((f.meta.seq, f.is_new), (1, false));
        w.publish(meta(2), &[2]).unwrap();
        let f = r.latest().unwrap();
        assert_eq!((f.meta.seq, f.data, f.is_new), (2, &[2u8][..], true));
        assert!(matches!(
            w.publish(meta(3), &[0; 5]),
            Err(CameraError::FrameTooLarge {
                len: 5,
                capacity: 4
            })
        ));
    }

    #[test]
    fn freshness() {
        let (mut w, mut r) = frame_handoff(1);
        let max = Duration::from_millis(50);
        assert!(matches!(
            r.latest_fresh(Timestamp(0), max),
            Err(CameraError::NoFrame)
        ));
        w.publish(meta(1), &[1]).unwrap();
        assert!(r.latest_fresh(Timestamp(10 + 50_000_000), max).is_ok());
        assert!(matches!(
            r.latest_fresh(Timestamp(10 + 50_000_001), max),
            Err(CameraError::StaleFrame { seq: 1, .. })
        ));
    }
}
