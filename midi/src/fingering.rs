//! The fingering side-car: a small CSV file beside a `.mid` that gives each note its RoboPianist
//! finger, since a Standard MIDI File has no place for one (RoboPianist keeps it in the
//! NoteSequence's `part` field). One row per note, matched to the file's notes by note-on tick and
//! pitch:
//!
//! ```text
//! # comment lines and blank lines are ignored
//! start_tick,pitch,finger
//! 0,72,1
//! 0,48,9
//! ```
//!
//! `finger` is 0..=4 for the right hand's thumb..pinky and 5..=9 for the left hand's. The match is
//! one to one: every note needs a row and every row a note. Where several notes share a tick and a
//! pitch (a MIDI file can hold that, e.g. on two channels), their rows are taken in file order for
//! the notes in [`crate::Song::notes`] order.

use std::collections::{HashMap, VecDeque};
use std::path::Path;

use crate::{MidiError, Song};

/// One side-car row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FingeringRow {
    /// Note-on tick.
    pub start_tick: u64,
    /// MIDI pitch.
    pub pitch: u8,
    /// RoboPianist finger, 0..=9.
    pub finger: u8,
}

/// The header line of a side-car.
pub const HEADER: &str = "start_tick,pitch,finger";

/// Parses side-car text; `name` is used in error messages.
pub fn parse(name: &str, text: &str) -> Result<Vec<FingeringRow>, MidiError> {
    let err = |line: usize, why: String| MidiError::Fingering {
        path: name.to_string(),
        why: format!("line {line}: {why}"),
    };
    let mut rows = Vec::new();
    let mut header_seen = false;
    for (i, raw) in text.lines().enumerate() {
        let line_no = i + 1;
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        if !header_seen {
            if line.replace(' ', "") != HEADER {
                return Err(err(
                    line_no,
                    format!("expected the header `{HEADER}`, found `{line}`"),
                ));
            }
            header_seen = true;
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let [tick, pitch, finger] = fields[..] else {
            return Err(err(
                line_no,
                format!("expected 3 fields ({HEADER}), found {}", fields.len()),
            ));
        };
        let start_tick = tick
            .parse::<u64>()
            .map_err(|e| err(line_no, format!("start_tick `{tick}`: {e}")))?;
        let pitch = small_int(pitch, 127).ok_or_else(|| {
            err(
                line_no,
                format!("pitch `{pitch}` is not a MIDI pitch 0..=127"),
            )
        })?;
        let finger = small_int(finger, 9).ok_or_else(|| {
            err(
                line_no,
                format!(
                    "finger `{finger}` is not 0..=9 (0-4 right thumb..pinky, 5-9 left \
                         thumb..pinky)"
                ),
            )
        })?;
        rows.push(FingeringRow {
            start_tick,
            pitch,
            finger,
        });
    }
    if !header_seen {
        return Err(MidiError::Fingering {
            path: name.to_string(),
            why: format!("no header `{HEADER}`: not a fingering side-car"),
        });
    }
    Ok(rows)
}

/// Reads a side-car file.
pub fn read(path: &Path) -> Result<Vec<FingeringRow>, MidiError> {
    let name = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| MidiError::Io {
        name: name.clone(),
        source,
    })?;
    parse(&name, &text)
}

/// Gives every note of `song` its finger from `rows` (one to one); `name` names the side-car in
/// errors. On error `song` is left unchanged.
pub fn apply(song: &mut Song, name: &str, rows: &[FingeringRow]) -> Result<(), MidiError> {
    let err = |why: String| MidiError::Fingering {
        path: name.to_string(),
        why,
    };
    let mut by_key: HashMap<(u64, u8), VecDeque<u8>> = HashMap::new();
    for r in rows {
        by_key
            .entry((r.start_tick, r.pitch))
            .or_default()
            .push_back(r.finger);
    }
    let mut fingers = Vec::with_capacity(song.notes.len());
    for n in &song.notes {
        let f = by_key
            .get_mut(&(n.start_tick, n.pitch))
            .and_then(VecDeque::pop_front)
            .ok_or_else(|| {
                err(format!(
                    "no row for the note of pitch {} at tick {} (track {}, {:.3} s) of {}",
                    n.pitch, n.start_tick, n.track, n.start, song.name
                ))
            })?;
        fingers.push(f);
    }
    let mut left: Vec<(u64, u8)> = by_key
        .iter()
        .filter(|(_, v)| !v.is_empty())
        .map(|(k, _)| *k)
        .collect();
    if !left.is_empty() {
        left.sort_unstable();
        let (tick, pitch) = left[0];
        return Err(err(format!(
            "{} row(s) match no note of {}, the first at tick {tick} pitch {pitch}",
            left.len(),
            song.name
        )));
    }
    for (n, f) in song.notes.iter_mut().zip(fingers) {
        n.finger = f;
    }
    Ok(())
}

/// Writes the side-car text for `song`'s fingers (in [`Song::notes`] order).
pub fn to_text(song: &Song) -> String {
    let mut s = format!("# fingering of {}\n{HEADER}\n", song.name);
    for n in &song.notes {
        s.push_str(&format!("{},{},{}\n", n.start_tick, n.pitch, n.finger));
    }
    s
}

/// `s` as an integer in `0..=max`, or `None`.
fn small_int(s: &str, max: u8) -> Option<u8> {
    s.parse::<u8>().ok().filter(|v| *v <= max)
}

/// A hand of the pianist, by RoboPianist's finger numbers: 0..=4 the right hand's, 5..=9 the
/// left's. The duet splits a song into the hands' parts ([`Song::part`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Hand {
    /// Fingers 5..=9.
    Left,
    /// Fingers 0..=4.
    Right,
}

impl Hand {
    /// Whether `finger` (0..=9) is one of this hand's.
    pub const fn plays(self, finger: u8) -> bool {
        match self {
            Hand::Right => finger <= 4,
            Hand::Left => finger >= 5 && finger <= 9,
        }
    }

    /// The other hand.
    pub const fn other(self) -> Hand {
        match self {
            Hand::Left => Hand::Right,
            Hand::Right => Hand::Left,
        }
    }

    /// `left` or `right`.
    pub const fn name(self) -> &'static str {
        match self {
            Hand::Left => "left",
            Hand::Right => "right",
        }
    }
}

impl std::str::FromStr for Hand {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "left" => Ok(Hand::Left),
            "right" => Ok(Hand::Right),
            _ => Err(format!("unknown hand {s:?}: expected left or right")),
        }
    }
}

/// Sets each note's finger from `fingers`, one per note in [`Song::notes`] order (the
/// NoteSequence order, as RoboPianist's library annotates its songs); `source` names where the
/// list came from in errors. The count must match and every finger be 0..=9.
pub fn set_in_order(song: &mut Song, source: &str, fingers: &[u8]) -> Result<(), MidiError> {
    let err = |why: String| MidiError::Fingering {
        path: source.to_string(),
        why,
    };
    if fingers.len() != song.notes.len() {
        return Err(err(format!(
            "{} fingers for the {} notes of {}",
            fingers.len(),
            song.notes.len(),
            song.name
        )));
    }
    if let Some((i, f)) = fingers.iter().enumerate().find(|(_, f)| **f > 9) {
        return Err(err(format!("note {i}: finger {f} is not 0..=9")));
    }
    for (n, &f) in song.notes.iter_mut().zip(fingers) {
        n.finger = f;
    }
    Ok(())
}

impl Song {
    /// The part `hand` plays: the notes whose finger is one of its fingers, in the same order;
    /// the sustain events and the length (`total_time`) unchanged, so that the part's roll lies
    /// on the whole song's time grid.
    pub fn part(&self, hand: Hand) -> Song {
        Song {
            name: format!("{} ({} hand)", self.name, hand.name()),
            notes: self
                .notes
                .iter()
                .filter(|n| hand.plays(n.finger))
                .cloned()
                .collect(),
            ..self.clone()
        }
    }
}
