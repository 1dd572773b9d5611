//! The live MIDI path: bytes → parser → lock-free queue → the step-by-step roll. Fed a song's notes
//! at their times (the mock keyboard), the live roll must equal the file's roll, step for step.

use std::path::PathBuf;

use awm_midi::live::{self, Message, Skip, TimedEvent, parse, song_messages};
use awm_midi::{
    LiveRoll, LoadOptions, MidiError, Note, OutOfRange, PianoRoll, RollConfig, Song, SustainEvent,
    event_channel,
};

const DT: f64 = 0.05;

fn song_file(name: &str) -> PathBuf {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/lib");
    let found = std::fs::read_dir(&root).ok().and_then(|d| {
        d.flatten()
            .map(|e| {
                e.path()
                    .join("site-packages/robopianist/music/data/rousseau")
                    .join(name)
            })
            .find(|p| p.is_file())
    });
    found.unwrap_or_else(|| {
        panic!(
            "{name} not found under {}: run scripts/setup-python (it installs robopianist)",
            root.display()
        )
    })
}

/// Replays `song` through the live path, finishing each step once the events before its end
/// have been sent (as a keyboard plays in real time), and compares every step with the file roll.
fn assert_live_equals_file(song: &Song, queue: usize) {
    let file = PianoRoll::build(song, &RollConfig::default()).unwrap();
    let msgs = song_messages(song);
    let (tx, mut rx) = event_channel(queue);
    let mut roll = LiveRoll::new(DT, 4).unwrap();
    let mut next = 0;
    for t in 0..file.n_steps() {
        let end = roll.step_end();
        while next < msgs.len() && msgs[next].0 < end {
            tx.send_raw(msgs[next].0, &msgs[next].1);
            next += 1;
        }
        assert_eq!(roll.finish_step(&mut rx), t);
        assert_eq!(
            roll.velocities(t).unwrap(),
            file.velocities(t),
            "{}: step {t}",
            song.name
        );
        assert_eq!(
            roll.sustain(t),
            Some(file.sustain(t)),
            "{}: pedal at {t}",
            song.name
        );
    }
    let s = rx.stats();
    assert_eq!(s.dropped_full, 0);
    assert_eq!(s.malformed + s.out_of_range + s.unused, 0, "{s:?}");
    assert_eq!(roll.stats().late, 0);
}

#[test]
fn both_robopianist_songs_played_live_give_the_file_roll() {
    for name in ["twinkle-twinkle-trimmed.mid", "nocturne-trimmed.mid"] {
        let song = Song::from_file(
            &song_file(name),
            &LoadOptions {
                out_of_range: OutOfRange::Drop,
            },
        )
        .unwrap();
        assert!(song.notes.len() > 30, "{name}: {} notes", song.notes.len());
        assert_live_equals_file(&song, 256);
    }
}

fn note(pitch: u8, channel: u8, velocity: u8, start: f64, end: f64) -> Note {
    Note {
        pitch,
        velocity,
        start,
        end,
        start_tick: 0,
        end_tick: 0,
        track: 0,
        channel,
        finger: 0,
    }
}

fn song(mut notes: Vec<Note>, sustain: Vec<SustainEvent>) -> Song {
    // NoteSequence order is note-off order; the roll sorts by start itself.
    notes.sort_by(|a, b| a.end.total_cmp(&b.end));
    let total_time = notes.iter().map(|n| n.end).fold(0.0, f64::max);
    Song {
        name: "hand-made".into(),
        ticks_per_quarter: 480,
        notes,
        sustain,
        total_time,
        tempo_segments: 1,
        dropped_notes: 0,
    }
}

fn pedal(time: f64, value: u8) -> SustainEvent {
    SustainEvent {
        time,
        tick: 0,
        value,
    }
}

#[test]
fn the_roll_rules_hold_for_hand_made_cases() {
    let c4 = 60;
    let cases = vec![
        // A repeated press: the one-step gap.
        song(
            vec![note(c4, 0, 80, 0.0, 0.5), note(c4, 0, 90, 0.5, 1.0)],
            vec![],
        ),
        // Shorter than a step, and ending exactly on a step boundary.
        song(
            vec![note(c4, 0, 80, 0.11, 0.12), note(62, 0, 70, 0.2, 0.35)],
            vec![],
        ),
        // Overlap on two channels: the later start gives the velocity, then the earlier returns.
        song(
            vec![note(c4, 0, 50, 0.0, 2.0), note(c4, 1, 100, 1.0, 1.5)],
            vec![],
        ),
        // A note that ends where it starts covers one step.
        song(
            vec![note(c4, 0, 50, 0.3, 0.3), note(64, 0, 60, 0.0, 1.0)],
            vec![],
        ),
        // The pedal: the last event of a step wins, the state holds between events.
        song(
            vec![note(c4, 0, 50, 0.0, 2.0)],
            vec![
                pedal(0.26, 100),
                pedal(0.27, 10),
                pedal(0.61, 64),
                pedal(1.5, 63),
            ],
        ),
    ];
    for s in &cases {
        assert_live_equals_file(s, 64);
    }
}

/// A small deterministic generator (xorshift), so the random cases replay exactly.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

#[test]
fn random_performances_played_live_give_the_file_roll() {
    // Per (channel, key), notes do not overlap (a note-off ends every open note of its key, so a
    // stream cannot carry overlapping notes of one key and channel); across channels they may.
    // Times fall on a 1/80 s grid, so many land exactly on 50 ms step boundaries.
    for seed in 1..=200_u64 {
        let mut rng = Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
        let mut notes = Vec::new();
        for ch in 0..2_u8 {
            for pitch in [21_u8, 60, 61, 108] {
                let mut t = rng.below(20);
                for _ in 0..rng.below(8) {
                    let len = 1 + rng.below(30);
                    let v = 1 + rng.below(127) as u8;
                    notes.push(note(pitch, ch, v, t as f64 / 80.0, (t + len) as f64 / 80.0));
                    t += len + rng.below(12); // a gap of 0 is a key released and struck again
                }
            }
        }
        if notes.is_empty() {
            continue;
        }
        let mut sustain: Vec<SustainEvent> = (0..rng.below(6))
            .map(|_| pedal(rng.below(400) as f64 / 80.0, rng.below(128) as u8))
            .collect();
        sustain.sort_by(|a, b| a.time.total_cmp(&b.time));
        assert_live_equals_file(&song(notes, sustain), 512);
    }
}

#[test]
fn the_parser_reads_notes_pedal_and_all_notes_off_and_skips_the_rest() {
    let on = |ch, key, velocity| Message::NoteOn {
        channel: ch,
        key,
        velocity,
    };
    assert_eq!(parse(&[0x90, 60, 100]), Ok(on(0, 39, 100)));
    assert_eq!(parse(&[0x9F, 21, 1]), Ok(on(15, 0, 1)));
    assert_eq!(
        parse(&[0x93, 108, 0]),
        Ok(Message::NoteOff {
            channel: 3,
            key: 87
        })
    );
    assert_eq!(
        parse(&[0x80, 60, 64]),
        Ok(Message::NoteOff {
            channel: 0,
            key: 39
        })
    );
    assert_eq!(
        parse(&[0xB2, 64, 127]),
        Ok(Message::Sustain {
            channel: 2,
            value: 127
        })
    );
    assert_eq!(
        parse(&[0xB0, 123, 0]),
        Ok(Message::AllNotesOff { channel: 0 })
    );
    assert_eq!(
        parse(&[0xB1, 120, 0]),
        Ok(Message::AllNotesOff { channel: 1 })
    );
    assert_eq!(parse(&[0x90, 20, 100]), Err(Skip::OutOfRange));
    assert_eq!(parse(&[0x80, 109, 0]), Err(Skip::OutOfRange));
    assert_eq!(parse(&[]), Err(Skip::Malformed));
    assert_eq!(parse(&[60, 100]), Err(Skip::Malformed)); // no status byte
    assert_eq!(parse(&[0x90, 60]), Err(Skip::Malformed)); // truncated
    assert_eq!(parse(&[0x90, 0x80, 1]), Err(Skip::Malformed)); // data byte > 127
    assert_eq!(parse(&[0xC0]), Err(Skip::Malformed));
    assert_eq!(parse(&[0xC0, 5]), Err(Skip::Unused)); // program change
    assert_eq!(parse(&[0xB0, 7, 100]), Err(Skip::Unused)); // volume
    assert_eq!(parse(&[0xF8]), Err(Skip::Unused)); // clock
    assert_eq!(parse(&[0xF0, 1, 2, 0xF7]), Err(Skip::Unused)); // system exclusive
}

#[test]
fn skipped_messages_and_a_full_queue_are_counted_and_never_fail() {
    let (tx, mut rx) = event_channel(2);
    tx.send_raw(0.0, &[0x90, 60, 100]);
    tx.send_raw(0.0, &[0x90, 62, 100]);
    tx.send_raw(0.0, &[0x90, 64, 100]); // the queue holds 2
    tx.send_raw(0.0, &[0xF8]);
    tx.send_raw(0.0, &[0x90, 10, 100]);
    tx.send_raw(0.0, &[0x90]);
    let s = tx.stats();
    assert_eq!(
        (
            s.received,
            s.queued,
            s.dropped_full,
            s.unused,
            s.out_of_range,
            s.malformed
        ),
        (6, 2, 1, 1, 1, 1)
    );
    let mut roll = LiveRoll::new(DT, 8).unwrap();
    roll.finish_step(&mut rx);
    let v = roll.velocities(0).unwrap();
    assert_eq!((v[39], v[41], v[43]), (100, 100, 0));
}

#[test]
fn an_event_after_its_step_was_finished_counts_late_and_lands_in_the_current_step() {
    let (tx, mut rx) = event_channel(16);
    let mut roll = LiveRoll::new(DT, 8).unwrap();
    roll.finish_step(&mut rx); // step 0, silent
    roll.finish_step(&mut rx); // step 1, silent
    tx.send_raw(0.06, &[0x90, 60, 90]); // belongs to step 1
    tx.send_raw(0.07, &[0x80, 60, 0]);
    assert_eq!(roll.finish_step(&mut rx), 2);
    assert_eq!(
        roll.velocities(1).unwrap()[39],
        0,
        "history is not rewritten"
    );
    assert_eq!(roll.velocities(2).unwrap()[39], 90);
    assert_eq!(roll.stats().late, 2);
    assert_eq!(roll.stats().events, 2);
    roll.finish_step(&mut rx);
    assert_eq!(roll.velocities(3).unwrap()[39], 0);
}

#[test]
fn events_of_later_steps_wait_in_the_queue() {
    let (tx, mut rx) = event_channel(16);
    tx.send_raw(0.01, &[0x90, 60, 90]);
    tx.send_raw(0.12, &[0x90, 62, 80]); // step 2
    tx.send_raw(0.16, &[0x80, 60, 0]); // step 3: C4 covered through step 3
    let mut roll = LiveRoll::new(DT, 8).unwrap();
    let mut rows = Vec::new();
    for _ in 0..5 {
        let t = roll.finish_step(&mut rx);
        let v = roll.velocities(t).unwrap();
        rows.push((v[39], v[41]));
    }
    assert_eq!(rows, [(90, 0), (90, 0), (90, 80), (90, 80), (0, 80)]);
}

#[test]
fn all_notes_off_ends_every_note_of_its_channel_only() {
    let (tx, mut rx) = event_channel(16);
    let mut roll = LiveRoll::new(DT, 8).unwrap();
    tx.send(TimedEvent {
        t: 0.0,
        msg: Message::NoteOn {
            channel: 0,
            key: 39,
            velocity: 70,
        },
    });
    tx.send_raw(0.0, &[0x91, 62, 71]);
    tx.send_raw(0.0, &[0x90, 64, 72]);
    tx.send_raw(0.05, &[0xB0, 123, 0]); // exactly at the end of step 0
    roll.finish_step(&mut rx);
    roll.finish_step(&mut rx);
    let v = roll.velocities(1).unwrap();
    assert_eq!((v[39], v[41], v[43]), (0, 71, 0));
}

#[test]
fn the_history_keeps_the_last_steps_only() {
    let (_tx, mut rx) = event_channel(4);
    let mut roll = LiveRoll::new(DT, 3).unwrap();
    assert!(roll.velocities(0).is_none(), "not finished yet");
    for _ in 0..5 {
        roll.finish_step(&mut rx);
    }
    assert_eq!(roll.steps(), 5);
    assert!(roll.velocities(1).is_none());
    assert!(roll.velocities(2).is_some());
    assert!(roll.velocities(4).is_some());
    assert!(roll.velocities(5).is_none());
    assert!(matches!(
        LiveRoll::new(0.0, 3),
        Err(MidiError::BadConfig { .. })
    ));
}

#[test]
fn opening_a_port_that_is_not_there_is_an_error_naming_it_or_the_sequencer() {
    let (tx, _rx) = event_channel(4);
    let e = live::open_port("awm-no-such-port", tx, std::time::Instant::now()).unwrap_err();
    let text = e.to_string();
    assert!(matches!(e, MidiError::Port { .. }), "{e:?}");
    // Without an ALSA sequencer (no /dev/snd here) the client cannot be created; with one, no
    // port has this name.
    assert!(
        text.contains("/dev/snd/seq") || text.contains("awm-no-such-port"),
        "{text}"
    );
    match live::list_ports() {
        Ok(ports) => assert!(ports.iter().all(|p| !p.contains("awm-no-such-port"))),
        Err(e) => assert!(e.to_string().contains("/dev/snd/seq"), "{e}"),
    }
}
