//! A Standard MIDI File read into notes and sustain-pedal events in seconds, the way RoboPianist
//! reads one: `note_seq.midi_io.midi_file_to_note_sequence`, which is `pretty_midi.PrettyMIDI`
//! underneath. The parsing itself (chunks, variable-length quantities, running status, meta
//! events) is midly's; what this module reproduces is pretty_midi's interpretation of the events,
//! down to the floating-point operations of its tick-to-seconds map, so that the times, and the
//! control steps they round to, are the same bits as RoboPianist's:
//!
//! * tempo: only track 0's `set_tempo` events count; one at tick 0 replaces the default 120 bpm
//!   (the last of several wins), a later one starts a new segment unless its tick scale equals the
//!   previous segment's; tick scale = `60 / ((6e7 / tempo) * resolution)` seconds per tick, and the
//!   time of tick `k` in a segment is `segment_start_time + scale * (k - segment_start_tick)`;
//! * notes: per track, a note-on with velocity > 0 opens a note on (channel, pitch); a note-off (or a
//!   note-on with velocity 0) closes every open note of that (channel, pitch) that did not start on
//!   the same tick; notes opened on the same tick stay open if some older one was closed, and are
//!   dropped otherwise; notes never closed are dropped;
//! * order: notes belong to an "instrument" (program at note-off, channel, track), instruments in the
//!   order they were created (at their first closed note), notes in the order they were closed;
//! * control changes go to the instrument of (current program, channel, track); before that
//!   instrument exists they wait in a per-(channel, track) "straggler" list that the first
//!   instrument created on that (channel, track) adopts (shares); control changes of a (channel,
//!   track) that never gets a note are dropped.

use std::collections::HashMap;
use std::path::Path;

use midly::{Format, MetaMessage, MidiMessage, Smf, Timing, TrackEventKind};

use crate::MidiError;

/// MIDI pitch of the lowest piano key, A0.
pub const MIN_PITCH: u8 = 21;
/// MIDI pitch of the highest piano key, C8.
pub const MAX_PITCH: u8 = 108;
/// Keys of the piano.
pub const NUM_KEYS: usize = 88;
/// The sustain (damper) pedal's control number.
pub const SUSTAIN_CC: u8 = 64;
/// pretty_midi's limit on the largest tick (`MAX_TICK`): beyond it a file is taken as corrupt.
pub const MAX_TICK: u64 = 10_000_000;
/// The MIDI channel pretty_midi marks as drums (channel 10, 0-based 9).
const DRUM_CHANNEL: u8 = 9;

/// One note, as a NoteSequence note.
#[derive(Debug, Clone, PartialEq)]
pub struct Note {
    /// MIDI pitch (21..=108 once loaded).
    pub pitch: u8,
    /// Note-on velocity, 1..=127.
    pub velocity: u8,
    /// Start, seconds.
    pub start: f64,
    /// End, seconds.
    pub end: f64,
    /// Note-on tick (absolute, in the file's ticks per quarter note).
    pub start_tick: u64,
    /// Note-off tick.
    pub end_tick: u64,
    /// Track index in the file.
    pub track: usize,
    /// MIDI channel, 0-based.
    pub channel: u8,
    /// RoboPianist finger (the NoteSequence `part`): 0..=4 right thumb..pinky, 5..=9 left
    /// thumb..pinky. 0 (the proto's default) where the file carries none.
    pub finger: u8,
}

/// A sustain-pedal (CC 64) event.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SustainEvent {
    /// Seconds.
    pub time: f64,
    /// Absolute tick.
    pub tick: u64,
    /// Controller value, 0..=127 (>= 64 is pedal down).
    pub value: u8,
}

/// What to do with a note outside the 88 keys.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OutOfRange {
    /// Refuse the file, naming the note ([`MidiError::KeyOutOfRange`]).
    #[default]
    Error,
    /// Drop such notes (not drum-channel ones), as RoboPianist's `music.load` does through
    /// `transpose(0)`; the song's duration is then the last kept note's end.
    Drop,
}

/// How to load a file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LoadOptions {
    /// Notes outside the 88 keys.
    pub out_of_range: OutOfRange,
}

/// A song: its notes and sustain events in NoteSequence order, with times in seconds.
#[derive(Debug, Clone, PartialEq)]
pub struct Song {
    /// The file's path or the name it was loaded under (used in error messages).
    pub name: String,
    /// Ticks per quarter note.
    pub ticks_per_quarter: u16,
    /// Notes, in the order of the NoteSequence RoboPianist builds (instrument by instrument, each
    /// in note-off order).
    pub notes: Vec<Note>,
    /// Sustain-pedal events, in the order of the NoteSequence's control changes.
    pub sustain: Vec<SustainEvent>,
    /// The NoteSequence's `total_time`: the latest note end, seconds.
    pub total_time: f64,
    /// Tempo segments of the tick-to-seconds map (1 = constant tempo).
    pub tempo_segments: usize,
    /// Notes outside the 88 keys that were dropped ([`OutOfRange::Drop`]).
    pub dropped_notes: usize,
}

/// One segment of pretty_midi's tick-to-seconds map.
#[derive(Debug, Clone, Copy)]
struct Segment {
    start_tick: u64,
    scale: f64,
    start_time: f64,
}

/// pretty_midi's `__tick_to_time`, evaluated per tick instead of tabulated.
#[derive(Debug)]
struct TempoMap {
    segments: Vec<Segment>,
}

impl TempoMap {
    /// `scales`: pretty_midi's `_tick_scales`, (tick, seconds per tick), ticks non-decreasing.
    fn new(scales: &[(u64, f64)]) -> Self {
        let mut segments = Vec::with_capacity(scales.len());
        let mut last_end_time = 0.0_f64;
        for (i, &(start_tick, scale)) in scales.iter().enumerate() {
            segments.push(Segment {
                start_tick,
                scale,
                start_time: last_end_time,
            });
            if let Some(&(end_tick, _)) = scales.get(i + 1) {
                // numpy: last_end_time + tick_scale * arange(n); the last element.
                last_end_time += scale * (end_tick - start_tick) as f64;
            }
        }
        Self { segments }
    }

    fn time(&self, tick: u64) -> f64 {
        // The last segment starting at or before `tick` wrote this tick last (segments that start
        // on the same tick have the same start time, so a tie does not matter).
        let i = self.segments.partition_point(|s| s.start_tick <= tick);
        let s = self.segments[i.saturating_sub(1)];
        if tick < s.start_tick {
            return 0.0; // unreachable: the first segment starts at tick 0
        }
        s.start_time + s.scale * (tick - s.start_tick) as f64
    }
}

/// An instrument of pretty_midi's `_load_instruments`: its notes and the index of its
/// control-change list (shared with a straggler list when it adopted one).
#[derive(Debug)]
struct Instrument {
    notes: Vec<Note>,
    cc_list: usize,
}

impl Song {
    /// Reads a `.mid` file.
    pub fn from_file(path: &Path, options: &LoadOptions) -> Result<Self, MidiError> {
        let name = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|source| MidiError::Io {
            name: name.clone(),
            source,
        })?;
        Self::from_bytes(&name, &bytes, options)
    }

    /// Parses the bytes of a Standard MIDI File (format 0 or 1, metrical timing). `name` is used in
    /// error messages.
    pub fn from_bytes(name: &str, bytes: &[u8], options: &LoadOptions) -> Result<Self, MidiError> {
        let malformed = |why: String| MidiError::Malformed {
            name: name.to_string(),
            why,
        };
        let unsupported = |why: &str| MidiError::Unsupported {
            name: name.to_string(),
            why: why.to_string(),
        };
        if bytes.is_empty() {
            return Err(malformed("the file is empty (0 bytes)".into()));
        }
        if !bytes.starts_with(b"MThd") {
            return Err(malformed(
                "not a Standard MIDI File: it does not start with an `MThd` header chunk".into(),
            ));
        }
        // midly 0.5.3 negates the SMPTE frame rate byte as an i8, which overflows (a panic in
        // debug builds) for 0x80; this front end reads metrical timing only, so refuse SMPTE here.
        if bytes.get(12).is_some_and(|b| b & 0x80 != 0) {
            return Err(unsupported(
                "SMPTE timecode timing; only metrical timing (ticks per quarter note) is read",
            ));
        }
        // Belt and braces: whatever else the parser might trip over in these untrusted bytes
        // becomes an error, not a crash of the caller.
        let parsed = std::panic::catch_unwind(|| Smf::parse(bytes))
            .map_err(|_| malformed("the MIDI parser (midly) failed on these bytes".into()))?;
        let smf = parsed.map_err(|e| malformed(e.to_string()))?;
        if smf.header.format == Format::Sequential {
            return Err(unsupported(
                "format 2 (independent sequential tracks); only formats 0 and 1 are read",
            ));
        }
        let ticks_per_quarter = match smf.header.timing {
            Timing::Metrical(t) => t.as_int(),
            Timing::Timecode(..) => {
                return Err(unsupported(
                    "SMPTE timecode timing; only metrical timing (ticks per quarter note) is read",
                ));
            }
        };
        if ticks_per_quarter == 0 {
            return Err(malformed("the header's ticks per quarter note is 0".into()));
        }
        if smf.tracks.is_empty() {
            return Err(MidiError::NoNotes {
                name: name.to_string(),
            });
        }
        let resolution = f64::from(ticks_per_quarter);

        // Absolute ticks, and pretty_midi's corruption check on the largest one.
        let abs: Vec<Vec<u64>> = smf
            .tracks
            .iter()
            .map(|track| {
                let mut tick = 0_u64;
                track
                    .iter()
                    .map(|e| {
                        tick += u64::from(e.delta.as_int());
                        tick
                    })
                    .collect()
            })
            .collect();
        let max_tick = abs
            .iter()
            .filter_map(|t| t.last())
            .max()
            .copied()
            .unwrap_or(0)
            + 1;
        if max_tick > MAX_TICK {
            return Err(malformed(format!(
                "the largest tick is {max_tick}, over pretty_midi's limit of {MAX_TICK}: the file \
                 is probably corrupt"
            )));
        }

        // Tempo: pretty_midi's _load_tempo_changes (track 0 only).
        let mut scales: Vec<(u64, f64)> = vec![(0, 60.0 / (120.0 * resolution))];
        for (event, &tick) in smf.tracks[0].iter().zip(&abs[0]) {
            if let TrackEventKind::Meta(MetaMessage::Tempo(t)) = event.kind {
                let tempo = t.as_int();
                if tempo == 0 {
                    return Err(malformed(format!(
                        "a tempo of 0 microseconds per quarter note at tick {tick}"
                    )));
                }
                let bpm = 6e7 / f64::from(tempo);
                let scale = 60.0 / (bpm * resolution);
                if tick == 0 {
                    scales = vec![(0, scale)];
                } else if scales.last().is_some_and(|&(_, last)| scale != last) {
                    scales.push((tick, scale));
                }
            }
        }
        let tempo = TempoMap::new(&scales);

        // Notes and control changes: pretty_midi's _load_instruments.
        let mut instruments: Vec<Instrument> = Vec::new();
        let mut instrument_map: HashMap<(u8, u8, usize), usize> = HashMap::new();
        let mut stragglers: HashMap<(u8, usize), usize> = HashMap::new();
        let mut cc_lists: Vec<Vec<SustainEvent>> = Vec::new();
        for (track_idx, (track, ticks)) in smf.tracks.iter().zip(&abs).enumerate() {
            let mut open: HashMap<(u8, u8), Vec<(u64, u8)>> = HashMap::new();
            let mut program = [0_u8; 16];
            for (event, &tick) in track.iter().zip(ticks) {
                let TrackEventKind::Midi { channel, message } = event.kind else {
                    continue;
                };
                let channel = channel.as_int();
                let ch = usize::from(channel);
                match message {
                    MidiMessage::ProgramChange { program: p } => program[ch] = p.as_int(),
                    MidiMessage::NoteOn { key, vel } if vel.as_int() > 0 => {
                        open.entry((channel, key.as_int()))
                            .or_default()
                            .push((tick, vel.as_int()));
                    }
                    MidiMessage::NoteOn { key, .. } | MidiMessage::NoteOff { key, .. } => {
                        let pitch = key.as_int();
                        let Some(notes) = open.remove(&(channel, pitch)) else {
                            continue; // a spurious note-off
                        };
                        let (close, keep): (Vec<_>, Vec<_>) =
                            notes.into_iter().partition(|&(start, _)| start != tick);
                        if !close.is_empty() && !keep.is_empty() {
                            open.insert((channel, pitch), keep);
                        }
                        for (start_tick, velocity) in close {
                            let key = (program[ch], channel, track_idx);
                            let inst = match instrument_map.get(&key) {
                                Some(&i) => i,
                                None => {
                                    let cc_list = match stragglers.get(&(channel, track_idx)) {
                                        Some(&l) => l,
                                        None => {
                                            cc_lists.push(Vec::new());
                                            cc_lists.len() - 1
                                        }
                                    };
                                    instruments.push(Instrument {
                                        notes: Vec::new(),
                                        cc_list,
                                    });
                                    instrument_map.insert(key, instruments.len() - 1);
                                    instruments.len() - 1
                                }
                            };
                            instruments[inst].notes.push(Note {
                                pitch,
                                velocity,
                                start: tempo.time(start_tick),
                                end: tempo.time(tick),
                                start_tick,
                                end_tick: tick,
                                track: track_idx,
                                channel,
                                finger: 0,
                            });
                        }
                    }
                    MidiMessage::Controller { controller, value } => {
                        let list = match instrument_map.get(&(program[ch], channel, track_idx)) {
                            Some(&i) => instruments[i].cc_list,
                            None => *stragglers.entry((channel, track_idx)).or_insert_with(|| {
                                cc_lists.push(Vec::new());
                                cc_lists.len() - 1
                            }),
                        };
                        if controller.as_int() == SUSTAIN_CC {
                            cc_lists[list].push(SustainEvent {
                                time: tempo.time(tick),
                                tick,
                                value: value.as_int(),
                            });
                        }
                    }
                    _ => {}
                }
            }
        }

        // note_seq: notes instrument by instrument, then control changes likewise.
        let mut notes: Vec<Note> = Vec::new();
        let mut sustain: Vec<SustainEvent> = Vec::new();
        for inst in &instruments {
            notes.extend(inst.notes.iter().cloned());
            sustain.extend_from_slice(&cc_lists[inst.cc_list]);
        }

        let mut dropped_notes = 0;
        let in_range = |p: u8| (MIN_PITCH..=MAX_PITCH).contains(&p);
        if options.out_of_range == OutOfRange::Drop {
            let before = notes.len();
            notes.retain(|n| in_range(n.pitch) || n.channel == DRUM_CHANNEL);
            dropped_notes = before - notes.len();
        }
        if let Some(n) = notes.iter().find(|n| !in_range(n.pitch)) {
            return Err(MidiError::KeyOutOfRange {
                name: name.to_string(),
                pitch: n.pitch,
                track: n.track,
                channel: n.channel,
                tick: n.start_tick,
                time: n.start,
            });
        }
        if notes.is_empty() {
            return Err(MidiError::NoNotes {
                name: name.to_string(),
            });
        }
        let total_time = notes.iter().map(|n| n.end).fold(0.0, f64::max);
        Ok(Self {
            name: name.to_string(),
            ticks_per_quarter,
            notes,
            sustain,
            total_time,
            tempo_segments: tempo.segments.len(),
            dropped_notes,
        })
    }

    /// RoboPianist's `MidiFile.has_fingering`: more than one distinct finger, one of them not 0.
    pub fn has_fingering(&self) -> bool {
        let mut seen = [false; 256];
        for n in &self.notes {
            seen[usize::from(n.finger)] = true;
        }
        let distinct = seen.iter().filter(|&&s| s).count();
        distinct > 1 && seen[1..].iter().any(|&s| s)
    }
}
