//! The roll, goal state and fingering on small hand-made MIDI files: the one-step gap of a repeated
//! key, sustain, tempo changes, overlapping notes, running status, fingering side-cars.

mod common;

use awm_midi::{
    GOAL_ROW, LoadOptions, MidiError, OutOfRange, PianoRoll, RollConfig, Song, fingering,
};
use common::{TICKS_PER_STEP as S, TPQ, Track, format0, smf};

const C4: u8 = 60;
const E4: u8 = 64;
const KEY_C4: usize = 39; // 60 - 21
const KEY_E4: usize = 43;

fn load(bytes: &[u8]) -> Song {
    Song::from_bytes("test.mid", bytes, &LoadOptions::default()).unwrap()
}

fn roll(song: &Song) -> PianoRoll {
    PianoRoll::build(song, &RollConfig::default()).unwrap()
}

fn on_steps(r: &PianoRoll, key: usize) -> Vec<usize> {
    (0..r.n_steps()).filter(|&t| r.is_on(t, key)).collect()
}

fn sustain(r: &PianoRoll) -> Vec<u8> {
    (0..r.n_steps()).map(|t| r.sustain(t)).collect()
}

/// C4 twice (0-0.5 s, 0.5-1.0 s) while E4 is held for the whole second.
fn repeated_c4() -> Track {
    Track::new()
        .on(0, 0, E4, 70)
        .on(0, 0, C4, 80)
        .off(10 * S, 0, C4)
        .on(0, 0, C4, 90)
        .off(10 * S, 0, C4)
        .off(0, 0, E4)
}

#[test]
fn a_repeated_key_is_released_for_exactly_one_step() {
    let song = load(&format0(repeated_c4()));
    assert_eq!(song.notes.len(), 3);
    assert_eq!(song.total_time, 1.0);
    let r = roll(&song);
    assert_eq!(r.n_steps(), 21, "int(1.0 * 20 + 1)");
    let want: Vec<usize> = (0..10).chain(11..20).collect();
    assert_eq!(on_steps(&r, KEY_C4), want, "step 10 is the gap");
    assert_eq!(
        on_steps(&r, KEY_E4),
        (0..20).collect::<Vec<_>>(),
        "a held key has no gap"
    );
    assert_eq!(r.velocities(9)[KEY_C4], 80);
    assert_eq!(r.velocities(11)[KEY_C4], 90);
    assert_eq!(r.velocities(10)[KEY_C4], 0);
}

#[test]
fn note_on_with_velocity_zero_is_a_note_off_and_running_status_parses() {
    // The same song as repeated_c4 (without E4), written with running status and note-on
    // velocity 0 for the note-offs.
    let t = Track::new()
        .raw(0, &[0x90, C4, 80])
        .raw(10 * S, &[C4, 0])
        .raw(0, &[C4, 90])
        .raw(10 * S, &[C4, 0]);
    let a = load(&format0(t));
    let b = load(&format0(
        Track::new()
            .on(0, 0, C4, 80)
            .off(10 * S, 0, C4)
            .on(0, 0, C4, 90)
            .off(10 * S, 0, C4),
    ));
    assert_eq!(a.notes.len(), 2);
    let (ra, rb) = (roll(&a), roll(&b));
    assert_eq!(ra, rb);
    assert!(!ra.is_on(10, KEY_C4) && ra.is_on(11, KEY_C4));
}

#[test]
fn overlapping_presses_of_one_key_follow_pretty_midi() {
    // C4 struck at 0 and again at 0.25 s with no note-off between; one note-off at 0.5 s closes
    // both (pretty_midi), so both end at 0.5 s. The second press shows as a gap at step 5, and its
    // velocity wins from there on.
    let song = load(&format0(
        Track::new()
            .on(0, 0, C4, 80)
            .on(5 * S, 0, C4, 100)
            .off(5 * S, 0, C4),
    ));
    let ends: Vec<f64> = song.notes.iter().map(|n| n.end).collect();
    assert_eq!(ends, vec![0.5, 0.5]);
    let r = roll(&song);
    assert_eq!(on_steps(&r, KEY_C4), vec![0, 1, 2, 3, 4, 6, 7, 8, 9]);
    assert_eq!(r.velocities(4)[KEY_C4], 80);
    assert_eq!(r.velocities(6)[KEY_C4], 100);
}

#[test]
fn a_note_on_and_off_on_the_same_tick_is_dropped() {
    let song = load(&format0(
        Track::new()
            .on(0, 0, E4, 80)
            .off(0, 0, E4)
            .on(0, 0, C4, 80)
            .off(S, 0, C4),
    ));
    assert_eq!(song.notes.len(), 1);
    assert_eq!(song.notes[0].pitch, C4);
}

#[test]
fn sustain_follows_cc64_with_the_last_event_of_a_step_winning() {
    let half = S / 2;
    let t = Track::new()
        .cc(0, 0, 64, 100) // before the channel's first note: a straggler that its instrument adopts
        .cc(0, 5, 64, 127) // a channel that never plays a note: dropped, as pretty_midi drops it
        .on(0, 0, C4, 80)
        .cc(5 * S + half, 0, 64, 0) // step 5: up
        .cc(4 * S, 0, 64, 64) // step 9.5: 64 is down
        .cc(S / 4, 0, 64, 30) // step 9.75, same step: the last one (up) wins
        .cc(2 * S, 0, 64, 63) // step 11.75: 63 is up
        .cc(S, 0, 64, 127) // step 12.75: down
        .off(2 * S + half, 0, C4); // 15.5 steps
    let song = load(&format0(t));
    assert_eq!(song.sustain.len(), 6, "the channel-5 event is dropped");
    let r = roll(&song);
    assert_eq!(r.n_steps(), 16);
    let mut want = vec![1_u8; 5];
    want.extend([0; 7]); // 5..=11
    want.extend([1; 4]); // 12..=15, held to the end
    assert_eq!(sustain(&r), want);
    assert_eq!(r.sustain(1_000), 0, "out of range reads as pedal up");
}

#[test]
fn tempo_changes_map_ticks_to_seconds_as_pretty_midi() {
    // 100 ticks per quarter; 1 s per quarter, then from tick 100 on 0.5 s per quarter (a repeat of
    // the same tempo at tick 150 adds no segment). A tempo event on track 1 is ignored.
    let track0 = Track::new()
        .tempo(0, 1_000_000)
        .tempo(100, 500_000)
        .tempo(50, 500_000)
        .end(0);
    let track1 = Track::new()
        .tempo(0, 250_000)
        .on(100, 0, C4, 80)
        .off(50, 0, C4)
        .on(50, 0, E4, 80)
        .off(100, 0, E4)
        .end(0);
    let song = load(&smf(1, 100, &[track0, track1]));
    assert_eq!(song.tempo_segments, 2);
    let times: Vec<(f64, f64)> = song.notes.iter().map(|n| (n.start, n.end)).collect();
    assert_eq!(times, vec![(1.0, 1.25), (1.5, 2.0)]);
    let r = roll(&song);
    assert_eq!(r.n_steps(), 41);
    assert_eq!(on_steps(&r, KEY_C4), (20..25).collect::<Vec<_>>());
    assert_eq!(on_steps(&r, KEY_E4), (30..40).collect::<Vec<_>>());
}

#[test]
fn many_tempo_changes_accumulate_segment_by_segment() {
    // 8 ticks per quarter and a tempo change every 10 ticks, alternating 0.5 s and 0.25 s per
    // quarter (1/16 and 1/32 s per tick, exact in binary): segment i starts at the sum of the
    // earlier segments' lengths, so a note at tick 200 starts at 10 * 0.625 + 10 * 0.3125 s.
    let mut t0 = Track::new();
    for i in 0..20 {
        t0 = t0.tempo(
            if i == 0 { 0 } else { 10 },
            if i % 2 == 0 { 500_000 } else { 250_000 },
        );
    }
    let t1 = Track::new().on(200, 0, C4, 80).off(10, 0, C4).end(0);
    let song = load(&smf(1, 8, &[t0.end(0), t1]));
    assert_eq!(song.tempo_segments, 20);
    assert_eq!((song.notes[0].start, song.notes[0].end), (9.375, 9.6875));
    let r = roll(&song);
    assert_eq!(on_steps(&r, KEY_C4), (187..194).collect::<Vec<_>>());
}

fn row(g: &[f32], i: usize) -> &[f32] {
    &g[i * GOAL_ROW..(i + 1) * GOAL_ROW]
}

#[test]
fn goal_state_stacks_the_lookahead_and_zeroes_past_the_end() {
    let song = load(&format0(repeated_c4().cc(0, 0, 64, 127)));
    let r = roll(&song);
    let mut g = vec![-1.0_f32; PianoRoll::goal_len(2)];
    assert_eq!(g.len(), 3 * GOAL_ROW);
    r.fill_goal(8, 2, &mut g).unwrap();
    assert_eq!(row(&g, 0)[KEY_C4], 1.0);
    assert_eq!(row(&g, 1)[KEY_C4], 1.0);
    assert_eq!(row(&g, 2)[KEY_C4], 0.0, "step 10 is the gap");
    assert_eq!(row(&g, 2)[KEY_E4], 1.0);
    assert_eq!(
        g.iter().filter(|&&v| v != 0.0).count(),
        5,
        "only C4, E4; no stale values"
    );
    // The pedal goes down at 1.0 s = step 20, the last step.
    let last = r.n_steps() - 1;
    r.fill_goal(last, 2, &mut g).unwrap();
    assert_eq!(row(&g, 0)[GOAL_ROW - 1], 1.0);
    assert!(row(&g, 0)[..GOAL_ROW - 1].iter().all(|&v| v == 0.0));
    assert!(
        g[GOAL_ROW..].iter().all(|&v| v == 0.0),
        "rows past the end are zero"
    );
    // Lookahead 0 is the current step alone.
    let mut g0 = vec![0.0_f32; GOAL_ROW];
    r.fill_goal(0, 0, &mut g0).unwrap();
    assert_eq!((g0[KEY_C4], g0[KEY_E4], g0[GOAL_ROW - 1]), (1.0, 1.0, 0.0));
}

#[test]
fn goal_and_fingering_refuse_bad_buffers_and_steps() {
    let r = roll(&load(&format0(repeated_c4())));
    let mut g = vec![0.0_f32; PianoRoll::goal_len(1) - 1];
    assert!(matches!(
        r.fill_goal(0, 1, &mut g),
        Err(MidiError::BufferSize {
            got: 177,
            want: 178,
            ..
        })
    ));
    let mut g = vec![0.0_f32; PianoRoll::goal_len(1)];
    let n = r.n_steps();
    let e = r.fill_goal(n, 1, &mut g).unwrap_err();
    assert!(matches!(e, MidiError::StepOutOfRange { t, n_steps } if t == n && n_steps == n));
    assert!(e.to_string().contains("past the end"), "{e}");
    let mut f = [0.0_f32; 9];
    assert!(matches!(
        r.fill_fingering(0, &mut f),
        Err(MidiError::BufferSize { want: 10, .. })
    ));
}

#[test]
fn fingering_side_car_sets_the_fingering_vector() {
    let mut song = load(&format0(repeated_c4()));
    assert!(!song.has_fingering(), "no side-car: every finger 0");
    let text = format!(
        "# test\n{}\n0,{E4},7\n0,{C4},1\n{},{C4},3\n",
        fingering::HEADER,
        10 * S
    );
    let rows = fingering::parse("test.csv", &text).unwrap();
    fingering::apply(&mut song, "test.csv", &rows).unwrap();
    assert!(song.has_fingering());
    let r = roll(&song);
    let mut f = [0.0_f32; awm_midi::FINGERING_LEN];
    r.fill_fingering(0, &mut f).unwrap();
    assert_eq!(
        f,
        [0., 1., 0., 0., 0., 0., 0., 1., 0., 0.],
        "right index + left index (7)"
    );
    r.fill_fingering(10, &mut f).unwrap();
    assert_eq!(
        f,
        [0., 0., 0., 0., 0., 0., 0., 1., 0., 0.],
        "the gap step: only E4"
    );
    r.fill_fingering(11, &mut f).unwrap();
    assert_eq!(f, [0., 0., 0., 1., 0., 0., 0., 1., 0., 0.]);
    r.fill_fingering(20, &mut f).unwrap();
    assert_eq!(f, [0.0; 10], "no note, no finger");
    // The side-car written back reads back to the same fingers.
    let again = fingering::parse("again", &fingering::to_text(&song)).unwrap();
    let mut plain = load(&format0(repeated_c4()));
    fingering::apply(&mut plain, "again", &again).unwrap();
    assert_eq!(plain, song);
}

#[test]
fn fingering_side_car_errors_name_the_line_and_the_note() {
    let song = load(&format0(repeated_c4()));
    let h = fingering::HEADER;
    let e = fingering::parse("f.csv", &format!("{h}\n0,60,10\n")).unwrap_err();
    assert!(
        e.to_string().starts_with("f.csv: line 2: finger `10`"),
        "{e}"
    );
    let e = fingering::parse("f.csv", "0,60,1\n").unwrap_err();
    assert!(e.to_string().contains("expected the header"), "{e}");
    let e = fingering::parse("f.csv", &format!("{h}\n0,60\n")).unwrap_err();
    assert!(e.to_string().contains("line 2: expected 3 fields"), "{e}");
    let e = fingering::parse("f.csv", "").unwrap_err();
    assert!(e.to_string().contains("no header"), "{e}");

    // One note without a row; then one row too many.
    let missing = fingering::parse("f.csv", &format!("{h}\n0,{E4},7\n0,{C4},1\n")).unwrap();
    let mut s = song.clone();
    let e = fingering::apply(&mut s, "f.csv", &missing).unwrap_err();
    assert!(
        e.to_string()
            .contains("no row for the note of pitch 60 at tick 480"),
        "{e}"
    );
    assert_eq!(s, song, "unchanged on error");
    let extra = fingering::parse(
        "f.csv",
        &format!("{h}\n0,{E4},7\n0,{C4},1\n480,{C4},3\n999,{C4},3\n"),
    )
    .unwrap();
    let e = fingering::apply(&mut s, "f.csv", &extra).unwrap_err();
    assert!(e.to_string().contains("1 row(s) match no note"), "{e}");
    assert!(e.to_string().contains("tick 999 pitch 60"), "{e}");
}

#[test]
fn initial_buffer_time_prepends_silent_steps() {
    let song = load(&format0(repeated_c4().cc(0, 0, 64, 127)));
    let plain = roll(&song);
    let padded = PianoRoll::build(
        &song,
        &RollConfig {
            initial_buffer_time: 0.1,
            ..RollConfig::default()
        },
    )
    .unwrap();
    assert_eq!(padded.n_steps(), plain.n_steps() + 2);
    assert!(!padded.is_on(0, KEY_E4) && !padded.is_on(1, KEY_E4));
    for t in 0..plain.n_steps() {
        assert_eq!(padded.velocities(t + 2), plain.velocities(t));
        assert_eq!(padded.sustain(t + 2), plain.sustain(t));
    }
}

#[test]
fn a_different_timestep_changes_the_grid() {
    let song = load(&format0(repeated_c4()));
    let r = PianoRoll::build(
        &song,
        &RollConfig {
            dt: 0.1,
            ..RollConfig::default()
        },
    )
    .unwrap();
    assert_eq!(r.n_steps(), 11);
    assert_eq!(on_steps(&r, KEY_C4), vec![0, 1, 2, 3, 4, 6, 7, 8, 9]);
    for dt in [0.0, -0.05, f64::NAN, f64::INFINITY] {
        let e = PianoRoll::build(
            &song,
            &RollConfig {
                dt,
                ..RollConfig::default()
            },
        )
        .unwrap_err();
        assert!(matches!(e, MidiError::BadConfig { .. }), "dt {dt}: {e}");
    }
}

#[test]
fn out_of_range_notes_are_refused_or_dropped_on_request() {
    for pitch in [20_u8, 109, 0, 127] {
        let bytes = format0(
            Track::new()
                .on(0, 0, C4, 80)
                .on(S, 0, pitch, 80)
                .off(S, 0, pitch)
                .off(S, 0, C4),
        );
        let e = Song::from_bytes("song.mid", &bytes, &LoadOptions::default()).unwrap_err();
        match &e {
            MidiError::KeyOutOfRange { pitch: p, tick, .. } => {
                assert_eq!((*p, *tick), (pitch, u64::from(S)))
            }
            other => panic!("pitch {pitch}: {other}"),
        }
        let msg = e.to_string();
        assert!(msg.starts_with("song.mid: note"), "{msg}");
        assert!(msg.contains("outside the 88 piano keys"), "{msg}");
        let dropped = Song::from_bytes(
            "song.mid",
            &bytes,
            &LoadOptions {
                out_of_range: OutOfRange::Drop,
            },
        )
        .unwrap();
        assert_eq!((dropped.notes.len(), dropped.dropped_notes), (1, 1));
    }
    // On the drum channel a note is kept by Drop (as note_seq's transpose keeps drums), so it is
    // still refused.
    let drums = format0(Track::new().on(0, 9, 20, 80).off(S, 9, 20));
    let opts = LoadOptions {
        out_of_range: OutOfRange::Drop,
    };
    assert!(matches!(
        Song::from_bytes("d.mid", &drums, &opts),
        Err(MidiError::KeyOutOfRange {
            pitch: 20,
            channel: 9,
            ..
        })
    ));
    // Dropping every note leaves no song.
    let only_low = format0(Track::new().on(0, 0, 5, 80).off(S, 0, 5));
    assert!(matches!(
        Song::from_bytes("low.mid", &only_low, &opts),
        Err(MidiError::NoNotes { .. })
    ));
}

#[test]
fn notes_keep_note_seq_order_instrument_by_instrument() {
    // Two tracks; in track 1 the program changes between notes, making a second instrument. Order:
    // instruments by creation (first closed note), notes in note-off order.
    let t1 = Track::new()
        .on(0, 0, 62, 80)
        .on(0, 0, 60, 80)
        .off(S, 0, 60) // closes first: 60 before 62
        .off(S, 0, 62)
        .program(0, 0, 5)
        .on(0, 0, 64, 80)
        .off(S, 0, 64)
        .end(0);
    let t2 = Track::new().on(0, 1, 48, 80).off(S, 1, 48).end(0);
    let t0 = Track::new().tempo(0, 500_000).end(0);
    let song = load(&smf(1, TPQ, &[t0, t1, t2]));
    let order: Vec<(u8, usize)> = song.notes.iter().map(|n| (n.pitch, n.track)).collect();
    assert_eq!(order, vec![(60, 1), (62, 1), (64, 1), (48, 2)]);
}

fn two_notes() -> Song {
    // C4 then E4, one after the other, on one track.
    load(&format0(
        Track::new()
            .on(0, 0, C4, 80)
            .off(4 * S, 0, C4)
            .on(0, 0, E4, 80)
            .off(4 * S, 0, E4)
            .end(0),
    ))
}

#[test]
fn a_part_keeps_its_hands_notes_and_the_songs_length() {
    let mut s = two_notes();
    fingering::set_in_order(&mut s, "ready line", &[1, 7]).unwrap();
    let right = s.part(awm_midi::Hand::Right);
    let left = s.part(awm_midi::Hand::Left);
    assert_eq!(
        right.notes.iter().map(|n| n.pitch).collect::<Vec<_>>(),
        [C4]
    );
    assert_eq!(left.notes.iter().map(|n| n.pitch).collect::<Vec<_>>(), [E4]);
    assert_eq!(right.total_time, s.total_time);
    assert_eq!(left.total_time, s.total_time);
    // Each part's roll lies on the whole song's grid.
    let (whole, l) = (roll(&s), roll(&left));
    assert_eq!(l.n_steps(), whole.n_steps());
    assert!(l.is_on(5, KEY_E4) && !l.is_on(1, KEY_C4));
    use awm_midi::Hand;
    assert!(Hand::Left.plays(9) && !Hand::Left.plays(4) && !Hand::Left.plays(10));
    assert!(Hand::Right.plays(0) && !Hand::Right.plays(5));
    assert_eq!(Hand::Left.other(), Hand::Right);
    assert_eq!("left".parse::<Hand>(), Ok(Hand::Left));
    assert!("both".parse::<Hand>().is_err());
}

#[test]
fn fingers_in_order_are_refused_when_they_do_not_fit() {
    let mut s = two_notes();
    let e = fingering::set_in_order(&mut s, "ready line", &[1])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("ready line") && e.contains("1 fingers for the 2 notes"),
        "{e}"
    );
    let e = fingering::set_in_order(&mut s, "ready line", &[1, 12])
        .unwrap_err()
        .to_string();
    assert!(e.contains("note 1: finger 12"), "{e}");
    assert!(matches!(
        fingering::set_in_order(&mut s, "x", &[]),
        Err(MidiError::Fingering { .. })
    ));
}
