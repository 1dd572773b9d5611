//! The crate's one error type. Every variant names the input (a file path, or the name given to
//! [`crate::Song::from_bytes`]) and what is wrong with it.

/// What went wrong while reading a MIDI file or a fingering side-car, or building a roll from them.
#[derive(Debug, thiserror::Error)]
pub enum MidiError {
    /// The file could not be read.
    #[error("{name}: cannot read: {source}")]
    Io {
        /// The path.
        name: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The bytes are not a Standard MIDI File (or are truncated or corrupt).
    #[error("{name}: malformed MIDI: {why}")]
    Malformed {
        /// The input.
        name: String,
        /// What the parser found.
        why: String,
    },
    /// A valid MIDI file that this front end does not read (SMPTE timing, format 2).
    #[error("{name}: unsupported MIDI: {why}")]
    Unsupported {
        /// The input.
        name: String,
        /// What is not supported.
        why: String,
    },
    /// The file holds no note (an empty song has no piano roll and no goal state).
    #[error("{name}: no notes: a song needs at least one note-on/note-off pair")]
    NoNotes {
        /// The input.
        name: String,
    },
    /// A note lies outside the 88 piano keys (MIDI 21 = A0 ..= 108 = C8).
    #[error(
        "{name}: note {pitch} (track {track}, channel {channel}, tick {tick}, {time:.3} s) is \
         outside the 88 piano keys (MIDI 21..=108); load with OutOfRange::Drop to drop such notes \
         as RoboPianist's music.load does"
    )]
    KeyOutOfRange {
        /// The input.
        name: String,
        /// The MIDI pitch.
        pitch: u8,
        /// The track index.
        track: usize,
        /// The MIDI channel, 0-based.
        channel: u8,
        /// The note-on tick.
        tick: u64,
        /// The note-on time in seconds.
        time: f64,
    },
    /// The song is too long for a piano roll at this timestep (or its times are not finite).
    #[error(
        "{name}: {duration} s at dt = {dt} s is more than the limit of {max_steps} control steps"
    )]
    TooLong {
        /// The input.
        name: String,
        /// The song's duration in seconds.
        duration: f64,
        /// The control timestep.
        dt: f64,
        /// The limit.
        max_steps: usize,
    },
    /// A roll parameter is out of its range.
    #[error("{name}: {why}")]
    BadConfig {
        /// The input.
        name: String,
        /// Which parameter and why.
        why: String,
    },
    /// The fingering side-car is malformed or does not match the MIDI file's notes.
    #[error("{path}: {why}")]
    Fingering {
        /// The side-car's path (or name).
        path: String,
        /// What is wrong, with the line number where there is one.
        why: String,
    },
    /// A live MIDI port could not be opened or connected.
    #[error("MIDI input {port}: {why}")]
    Port {
        /// The port asked for (or the sequencer).
        port: String,
        /// What failed.
        why: String,
    },
    /// A goal state or fingering vector was asked for past the last control step.
    #[error("step {t} is past the end of the piano roll ({n_steps} steps)")]
    StepOutOfRange {
        /// The step asked for.
        t: usize,
        /// The roll's length.
        n_steps: usize,
    },
    /// The caller's buffer has the wrong length.
    #[error("buffer holds {got} values, {what} needs {want}")]
    BufferSize {
        /// What was being filled.
        what: &'static str,
        /// The buffer's length.
        got: usize,
        /// The length needed.
        want: usize,
    },
}
