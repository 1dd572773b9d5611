//! MIDI files built byte by byte for the piano profile's tests: one track, 480 ticks per quarter at
//! 120 bpm, so that 48 ticks are one 50 ms control step.
#![allow(dead_code)]

use awm_midi::{LoadOptions, PianoRoll, RollConfig, Song};

fn vlq(mut v: u32, out: &mut Vec<u8>) {
    let mut bytes = vec![(v & 0x7f) as u8];
    v >>= 7;
    while v > 0 {
        bytes.push(((v & 0x7f) as u8) | 0x80);
        v >>= 7;
    }
    out.extend(bytes.iter().rev());
}

/// `notes`: (MIDI pitch, first step, steps held).
pub fn smf(notes: &[(u8, u32, u32)]) -> Vec<u8> {
    let mut ev: Vec<(u32, [u8; 3])> = Vec::new();
    for &(p, s, d) in notes {
        ev.push((s * 48, [0x90, p, 80]));
        ev.push(((s + d) * 48, [0x80, p, 0]));
    }
    ev.sort_by_key(|(t, m)| (*t, m[0] == 0x90));
    let mut trk = Vec::new();
    let mut now = 0;
    for (t, m) in ev {
        vlq(t - now, &mut trk);
        now = t;
        trk.extend(m);
    }
    trk.extend([0x00, 0xff, 0x2f, 0x00]);
    let mut f = b"MThd".to_vec();
    f.extend([0, 0, 0, 6, 0, 0, 0, 1, 0x01, 0xe0]);
    f.extend(b"MTrk");
    f.extend((trk.len() as u32).to_be_bytes());
    f.extend(trk);
    f
}

pub fn roll_of(notes: &[(u8, u32, u32)]) -> PianoRoll {
    let song = Song::from_bytes("test.mid", &smf(notes), &LoadOptions::default()).unwrap();
    PianoRoll::build(&song, &RollConfig::default()).unwrap()
}
