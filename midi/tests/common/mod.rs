//! Hand-made Standard MIDI Files for the tests, written byte by byte (so a test can also write
//! running status or break the file on purpose).
#![allow(dead_code)]

/// One track's event bytes (delta-time + event), without the chunk header.
#[derive(Debug, Default, Clone)]
pub struct Track {
    pub bytes: Vec<u8>,
}

fn vlq(mut v: u32, out: &mut Vec<u8>) {
    let mut buf = [0_u8; 5];
    let mut i = buf.len() - 1;
    buf[i] = (v & 0x7f) as u8;
    v >>= 7;
    while v > 0 {
        i -= 1;
        buf[i] = 0x80 | (v & 0x7f) as u8;
        v >>= 7;
    }
    out.extend_from_slice(&buf[i..]);
}

impl Track {
    pub fn new() -> Self {
        Self::default()
    }
    /// A raw event after `delta` ticks.
    pub fn raw(mut self, delta: u32, event: &[u8]) -> Self {
        vlq(delta, &mut self.bytes);
        self.bytes.extend_from_slice(event);
        self
    }
    pub fn tempo(self, delta: u32, us_per_quarter: u32) -> Self {
        let t = us_per_quarter.to_be_bytes();
        self.raw(delta, &[0xff, 0x51, 0x03, t[1], t[2], t[3]])
    }
    pub fn on(self, delta: u32, ch: u8, key: u8, vel: u8) -> Self {
        self.raw(delta, &[0x90 | ch, key, vel])
    }
    pub fn off(self, delta: u32, ch: u8, key: u8) -> Self {
        self.raw(delta, &[0x80 | ch, key, 64])
    }
    pub fn cc(self, delta: u32, ch: u8, control: u8, value: u8) -> Self {
        self.raw(delta, &[0xb0 | ch, control, value])
    }
    pub fn program(self, delta: u32, ch: u8, program: u8) -> Self {
        self.raw(delta, &[0xc0 | ch, program])
    }
    pub fn end(self, delta: u32) -> Self {
        self.raw(delta, &[0xff, 0x2f, 0x00])
    }
}

/// A whole file: header (format, ticks per quarter) and the tracks.
pub fn smf(format: u16, division: u16, tracks: &[Track]) -> Vec<u8> {
    let mut out = b"MThd".to_vec();
    out.extend_from_slice(&6_u32.to_be_bytes());
    out.extend_from_slice(&format.to_be_bytes());
    out.extend_from_slice(&(tracks.len() as u16).to_be_bytes());
    out.extend_from_slice(&division.to_be_bytes());
    for t in tracks {
        out.extend_from_slice(b"MTrk");
        out.extend_from_slice(&(t.bytes.len() as u32).to_be_bytes());
        out.extend_from_slice(&t.bytes);
    }
    out
}

/// 480 ticks per quarter at 120 bpm: 960 ticks a second, so 48 ticks are one 50 ms step.
pub const TPQ: u16 = 480;
pub const TICKS_PER_STEP: u32 = 48;

/// A format 0 file with one track at 120 bpm holding `track`'s events after the tempo.
pub fn format0(track: Track) -> Vec<u8> {
    let mut t = Track::new().tempo(0, 500_000);
    t.bytes.extend_from_slice(&track.bytes);
    smf(0, TPQ, &[t.end(0)])
}

/// A small song: the pedal down, C4 pressed twice in a row (the one-step gap) over a held
/// `held` key, format 0 at [`TPQ`], 10 steps per press.
pub fn repeated_c4_over(held: u8) -> Vec<u8> {
    let s = 10 * TICKS_PER_STEP;
    format0(
        Track::new()
            .cc(0, 0, 64, 127)
            .on(0, 0, 60, 80)
            .on(0, 0, held, 80)
            .off(s, 0, 60)
            .on(0, 0, 60, 90)
            .off(s, 0, 60)
            .off(0, 0, held),
    )
}
