//! Bad input gives a clear error naming the file, never a panic or a hang: empty, truncated and
//! garbage bytes, files without notes, unsupported headers, absurd tempos and ticks.

mod common;

use std::time::{Duration, Instant};

use awm_midi::{LoadOptions, MidiError, PianoRoll, RollConfig, Song};
use common::{TICKS_PER_STEP as S, TPQ, Track, format0, repeated_c4_over, smf};

fn parse(bytes: &[u8]) -> Result<Song, MidiError> {
    Song::from_bytes("bad.mid", bytes, &LoadOptions::default())
}

fn good_file() -> Vec<u8> {
    repeated_c4_over(64)
}

/// Loads and, where that works, builds the roll and every goal state: whatever the bytes, this
/// returns (the test fails on a panic).
fn load_all_the_way(bytes: &[u8]) -> Result<usize, MidiError> {
    let song = parse(bytes)?;
    let roll = PianoRoll::build(&song, &RollConfig::default())?;
    let mut g = vec![0.0_f32; PianoRoll::goal_len(3)];
    let mut f = [0.0_f32; awm_midi::FINGERING_LEN];
    for t in 0..roll.n_steps() {
        roll.fill_goal(t, 3, &mut g)?;
        roll.fill_fingering(t, &mut f)?;
    }
    Ok(roll.n_steps())
}

#[test]
fn an_empty_file_is_refused() {
    let e = parse(&[]).unwrap_err();
    assert!(matches!(e, MidiError::Malformed { .. }), "{e}");
    assert_eq!(
        e.to_string(),
        "bad.mid: malformed MIDI: the file is empty (0 bytes)"
    );
}

#[test]
fn a_missing_file_names_its_path() {
    let e = Song::from_file("/nonexistent/song.mid".as_ref(), &LoadOptions::default()).unwrap_err();
    assert!(matches!(e, MidiError::Io { .. }));
    assert!(
        e.to_string()
            .starts_with("/nonexistent/song.mid: cannot read"),
        "{e}"
    );
}

#[test]
fn files_without_notes_are_refused() {
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("no tracks", smf(1, TPQ, &[])),
        ("an empty track", smf(0, TPQ, &[Track::new()])),
        ("tempo only", format0(Track::new())),
        (
            "pedal only",
            format0(Track::new().cc(0, 0, 64, 127).cc(S, 0, 64, 0)),
        ),
        (
            "a note never closed",
            format0(Track::new().on(0, 0, 60, 80)),
        ),
        (
            "a note-off without note-on",
            format0(Track::new().off(S, 0, 60)),
        ),
    ];
    for (what, bytes) in cases {
        let e = parse(&bytes).unwrap_err();
        assert!(matches!(e, MidiError::NoNotes { .. }), "{what}: {e}");
        assert!(
            e.to_string().starts_with("bad.mid: no notes"),
            "{what}: {e}"
        );
    }
}

#[test]
fn every_truncation_of_a_good_file_is_refused_or_read_without_panicking() {
    let good = good_file();
    assert_eq!(load_all_the_way(&good).unwrap(), 21);
    let start = Instant::now();
    for len in 0..good.len() {
        match load_all_the_way(&good[..len]) {
            Ok(_) => {}
            Err(e) => {
                let msg = e.to_string();
                assert!(msg.starts_with("bad.mid: "), "{len}: {msg}");
            }
        }
        // Cut inside the header: always an error.
        if len < 14 {
            assert!(parse(&good[..len]).is_err(), "a {len}-byte prefix parsed");
        }
    }
    assert!(
        start.elapsed() < Duration::from_secs(10),
        "truncations took {:?}",
        start.elapsed()
    );
}

#[test]
fn garbage_bytes_are_refused_or_read_without_panicking() {
    // A small xorshift, so the garbage is the same on every run.
    let mut x = 0x2545_f491_4f6c_dd1d_u64;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    };
    let good = good_file();
    let start = Instant::now();
    let mut refused = 0;
    for round in 0..2_000 {
        let bytes: Vec<u8> = match round % 3 {
            // Pure noise.
            0 => (0..(next() % 200)).map(|_| next() as u8).collect(),
            // A valid header, then noise.
            1 => {
                let mut b = good[..22].to_vec();
                b.extend((0..(next() % 200)).map(|_| next() as u8));
                b
            }
            // The good file with a few bytes flipped.
            _ => {
                let mut b = good.clone();
                for _ in 0..3 {
                    let i = (next() as usize) % b.len();
                    b[i] = next() as u8;
                }
                b
            }
        };
        if load_all_the_way(&bytes).is_err() {
            refused += 1;
        }
    }
    assert!(
        refused > 1_000,
        "only {refused} of 2000 garbage inputs were refused"
    );
    assert!(
        start.elapsed() < Duration::from_secs(20),
        "garbage took {:?}",
        start.elapsed()
    );
}

#[test]
fn unsupported_headers_are_named() {
    let track = Track::new().on(0, 0, 60, 80).off(S, 0, 60).end(0);
    // SMPTE timing: -25 frames per second, 40 subframes.
    let e = parse(&smf(0, 0xe728, std::slice::from_ref(&track))).unwrap_err();
    assert!(e.to_string().contains("SMPTE timecode"), "{e}");
    // 0x80 as the frame-rate byte (-128 fps): midly 0.5.3 would overflow negating it.
    let e = parse(&smf(0, 0x8028, std::slice::from_ref(&track))).unwrap_err();
    assert!(matches!(e, MidiError::Unsupported { .. }), "{e}");
    let e = parse(b"RIFF\x10\x00\x00\x00RMIDdata").unwrap_err();
    assert!(
        e.to_string().contains("does not start with an `MThd`"),
        "{e}"
    );
    let e = parse(&smf(2, TPQ, std::slice::from_ref(&track))).unwrap_err();
    assert!(e.to_string().contains("format 2"), "{e}");
    let e = parse(&smf(0, 0, std::slice::from_ref(&track))).unwrap_err();
    assert!(e.to_string().contains("ticks per quarter note is 0"), "{e}");
}

#[test]
fn a_zero_tempo_is_refused() {
    let e = parse(&smf(
        0,
        TPQ,
        &[Track::new()
            .tempo(10, 0)
            .on(0, 0, 60, 80)
            .off(S, 0, 60)
            .end(0)],
    ))
    .unwrap_err();
    assert!(
        e.to_string()
            .contains("tempo of 0 microseconds per quarter note at tick 10"),
        "{e}"
    );
}

#[test]
fn a_huge_tick_is_taken_as_corrupt() {
    // pretty_midi refuses a largest tick over 10^7.
    let e = parse(&format0(Track::new().on(0, 0, 60, 80).off(
        0x0fff_ffff,
        0,
        60,
    )))
    .unwrap_err();
    assert!(e.to_string().contains("probably corrupt"), "{e}");
}

#[test]
fn a_song_too_long_for_the_grid_is_refused_not_allocated() {
    // 1 tick per quarter at the slowest tempo (16.8 s per quarter): 9 * 10^6 ticks would be
    // 4.7 years of music.
    let bytes = smf(
        0,
        1,
        &[Track::new()
            .tempo(0, 0x00ff_ffff)
            .on(0, 0, 60, 80)
            .off(9_000_000, 0, 60)
            .end(0)],
    );
    let song = parse(&bytes).unwrap();
    let start = Instant::now();
    let e = PianoRoll::build(&song, &RollConfig::default()).unwrap_err();
    assert!(matches!(e, MidiError::TooLong { .. }), "{e}");
    assert!(e.to_string().contains("control steps"), "{e}");
    assert!(start.elapsed() < Duration::from_secs(1));
}
