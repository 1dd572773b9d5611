//! The MIDI front end of the piano duet (issue 7): a Standard MIDI File turned into RoboPianist's
//! per-step piano roll (88 keys + sustain) on the control grid, its goal state over a lookahead
//! horizon and its fingering vector, bit for bit as RoboPianist 1.0.10 builds them.
//!
//! * [`smf`]: the file read into notes and sustain events in seconds, as `note_seq`/`pretty_midi`
//!   read it ([`Song`]).
//! * [`fingering`]: the CSV side-car that carries each note's finger.
//! * [`roll`]: the roll on the control grid, built once ([`PianoRoll::build`]), and the per-step
//!   goal state and fingering vector written into the caller's buffer without allocating.
//! * [`live`]: a live MIDI port (midir, ALSA sequencer) through a lock-free queue into a roll
//!   built step by step by the same rules ([`LiveRoll`]).
//!
//! ```no_run
//! use awm_midi::{LoadOptions, PianoRoll, RollConfig, Song};
//! # fn main() -> Result<(), awm_midi::MidiError> {
//! let mut song = Song::from_file("nocturne.mid".as_ref(), &LoadOptions::default())?;
//! awm_midi::fingering::apply(&mut song, "nocturne.fingering.csv",
//!     &awm_midi::fingering::read("nocturne.fingering.csv".as_ref())?)?;
//! let roll = PianoRoll::build(&song, &RollConfig::default())?;
//! let mut goal = vec![0.0_f32; PianoRoll::goal_len(10)];
//! let mut fingers = [0.0_f32; awm_midi::FINGERING_LEN];
//! for t in 0..roll.n_steps() {
//!     roll.fill_goal(t, 10, &mut goal)?;
//!     roll.fill_fingering(t, &mut fingers)?;
//! }
//! # Ok(()) }
//! ```

pub mod error;
pub mod fingering;
pub mod live;
pub mod roll;
pub mod smf;

pub use error::MidiError;
pub use fingering::Hand;
pub use live::{EventReceiver, EventSender, LiveRoll, event_channel};
pub use roll::{DEFAULT_DT, FINGERING_LEN, GOAL_ROW, MAX_STEPS, PianoRoll, RollConfig};
pub use smf::{
    LoadOptions, MAX_PITCH, MIN_PITCH, NUM_KEYS, Note, OutOfRange, SUSTAIN_CC, Song, SustainEvent,
};
