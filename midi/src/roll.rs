//! The per-step piano roll on the control grid, the goal state and the fingering vector, built the
//! way RoboPianist builds them (`robopianist.music.midi_file.NoteTrajectory.seq_to_trajectory` on
//! top of `robopianist.music.piano_roll.sequence_to_pianoroll`, then `PianoWithShadowHands`'s
//! `_update_goal_state` and `_update_fingering_state`):
//!
//! * `fps = 1 / dt`; the roll has `int(total_time * fps + 1)` steps;
//! * a note covers steps `int(start * fps) .. max(int(start * fps) + 1, ceil(end * fps))` (at
//!   least one step), and its onset is its first step; notes are painted in start-time order (a
//!   stable sort of the NoteSequence order), so where notes of one key overlap, the later-starting
//!   one's velocity and finger win;
//! * a key is in step `t`'s note list if it is covered at `t`, unless it was covered at `t - 1` too
//!   and a note starts on it at `t`: a repeated press of one key therefore shows as a one-step gap;
//! * sustain: the last CC 64 event that falls in a step (`int(time * fps)`, events past the last
//!   step ignored) sets the pedal to 0 for values 0..=63 and 1 for 64..=127; steps without an event
//!   keep the previous step's state (0 before the first event);
//! * goal state at step `t` with lookahead `L`: `L + 1` rows of 89 (88 keys, then sustain) for
//!   steps `t ..= t + L`, rows past the last step all zero, row-major;
//! * fingering at step `t`: 10 values, right hand thumb..pinky then left hand thumb..pinky, 1 where
//!   a note of step `t`'s list is assigned that finger.
//!
//! The roll is built once, at load; [`PianoRoll::fill_goal`] and [`PianoRoll::fill_fingering`]
//! write into the caller's buffer and do not allocate.

use crate::MidiError;
use crate::smf::{MIN_PITCH, NUM_KEYS, Song};

/// RoboPianist's control timestep (`robopianist.suite.tasks.base._CONTROL_TIMESTEP`), 20 Hz.
pub const DEFAULT_DT: f64 = 0.05;
/// Width of one goal-state row: 88 keys and the sustain pedal.
pub const GOAL_ROW: usize = NUM_KEYS + 1;
/// Length of the fingering vector: 5 fingers of the right hand, then 5 of the left.
pub const FINGERING_LEN: usize = 10;
/// The longest roll built (about 2.8 h at 50 ms); a longer song is refused rather than allocated.
pub const MAX_STEPS: usize = 200_000;

/// The control grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RollConfig {
    /// Control timestep, seconds.
    pub dt: f64,
    /// Silence prepended to the song, seconds (`PianoWithShadowHands(initial_buffer_time=...)`):
    /// `round(initial_buffer_time / dt)` empty steps, pedal up.
    pub initial_buffer_time: f64,
}

impl Default for RollConfig {
    fn default() -> Self {
        Self {
            dt: DEFAULT_DT,
            initial_buffer_time: 0.0,
        }
    }
}

/// The song on the control grid: for each step, the keys of its note list with their velocity and
/// finger, and the sustain pedal.
#[derive(Debug, Clone, PartialEq)]
pub struct PianoRoll {
    dt: f64,
    n_steps: usize,
    /// `n_steps * 88`: the velocity of the key in the step's note list, 0 where it is not in it.
    velocity: Vec<u8>,
    /// `n_steps * 88`: the finger (0..=9) of the key in the step's note list (0 elsewhere).
    finger: Vec<u8>,
    /// `n_steps`: 0 or 1.
    sustain: Vec<u8>,
}

impl PianoRoll {
    /// Builds the roll of `song` on the grid of `config`.
    pub fn build(song: &Song, config: &RollConfig) -> Result<Self, MidiError> {
        let bad = |why: String| MidiError::BadConfig {
            name: song.name.clone(),
            why,
        };
        let dt = config.dt;
        if !(dt.is_finite() && dt > 0.0) {
            return Err(bad(format!(
                "the control timestep dt = {dt} s must be a positive number"
            )));
        }
        let ibt = config.initial_buffer_time;
        if !(ibt.is_finite() && ibt >= 0.0) {
            return Err(bad(format!(
                "the initial buffer time {ibt} s must be a non-negative number"
            )));
        }
        let fps = 1.0 / dt;
        let too_long = || MidiError::TooLong {
            name: song.name.clone(),
            duration: song.total_time,
            dt,
            max_steps: MAX_STEPS,
        };
        let frames = song.total_time * fps + 1.0;
        let pad_f = (ibt / dt).round_ties_even();
        if !(frames.is_finite() && frames < MAX_STEPS as f64 && pad_f < MAX_STEPS as f64) {
            return Err(too_long());
        }
        let n = frames as usize; // Python int(): truncation toward zero
        let pad = pad_f as usize;
        if n + pad > MAX_STEPS {
            return Err(too_long());
        }

        // sequence_to_pianoroll: velocities, onsets and fingerings, painted in start order.
        let mut velocity = vec![0_u8; n * NUM_KEYS];
        let mut finger = vec![0_u8; n * NUM_KEYS];
        let mut onset = vec![false; n * NUM_KEYS];
        let mut order: Vec<usize> = (0..song.notes.len()).collect();
        order.sort_by(|&a, &b| song.notes[a].start.total_cmp(&song.notes[b].start));
        for &i in &order {
            let note = &song.notes[i];
            let k = usize::from(note.pitch - MIN_PITCH);
            let start = (note.start * fps) as usize;
            let end = ((note.end * fps).ceil() as usize).max(start + 1).min(n);
            if start >= n {
                continue; // cannot happen: start <= total_time
            }
            onset[start * NUM_KEYS + k] = true;
            for f in start..end {
                velocity[f * NUM_KEYS + k] = note.velocity;
                finger[f * NUM_KEYS + k] = note.finger;
            }
        }

        // seq_to_trajectory: a key held from t - 1 that is struck again at t is left out of t.
        for t in (1..n).rev() {
            for k in 0..NUM_KEYS {
                let here = t * NUM_KEYS + k;
                if velocity[here] > 0 && velocity[here - NUM_KEYS] > 0 && onset[here] {
                    velocity[here] = 0;
                }
            }
        }
        for (f, v) in finger.iter_mut().zip(&velocity) {
            if *v == 0 {
                *f = 0;
            }
        }

        // Sustain: the last CC 64 event of each step, held until the next.
        let mut event: Vec<Option<u8>> = vec![None; n];
        for e in &song.sustain {
            let f = (e.time * fps) as usize;
            if f < n {
                event[f] = Some(e.value);
            }
        }
        let mut sustain = Vec::with_capacity(pad + n);
        sustain.resize(pad, 0);
        let mut state = 0_u8;
        for e in event {
            if let Some(v) = e {
                state = u8::from(v >= 64);
            }
            sustain.push(state);
        }

        if pad > 0 {
            velocity.splice(0..0, std::iter::repeat_n(0, pad * NUM_KEYS));
            finger.splice(0..0, std::iter::repeat_n(0, pad * NUM_KEYS));
        }
        Ok(Self {
            dt,
            n_steps: n + pad,
            velocity,
            finger,
            sustain,
        })
    }

    /// The control timestep, seconds.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// Number of control steps (RoboPianist's `len(task._notes)`).
    pub fn n_steps(&self) -> usize {
        self.n_steps
    }

    /// Step `t`'s velocities by key (A0 first), 0 where the key is not in the step's note list.
    /// Panics if `t >= n_steps()`.
    pub fn velocities(&self, t: usize) -> &[u8] {
        &self.velocity[t * NUM_KEYS..(t + 1) * NUM_KEYS]
    }

    /// Step `t`'s fingers by key (meaningful where [`Self::velocities`] is non-zero).
    /// Panics if `t >= n_steps()`.
    pub fn fingers(&self, t: usize) -> &[u8] {
        &self.finger[t * NUM_KEYS..(t + 1) * NUM_KEYS]
    }

    /// Whether `key` (0 = A0 .. 87 = C8) is in step `t`'s note list; false out of range.
    pub fn is_on(&self, t: usize, key: usize) -> bool {
        t < self.n_steps && key < NUM_KEYS && self.velocity[t * NUM_KEYS + key] > 0
    }

    /// The sustain pedal at step `t` (0 or 1); 0 out of range.
    pub fn sustain(&self, t: usize) -> u8 {
        self.sustain.get(t).copied().unwrap_or(0)
    }

    /// Length of the goal state for `lookahead` steps ahead: `(lookahead + 1) * 89`.
    pub fn goal_len(lookahead: usize) -> usize {
        (lookahead + 1) * GOAL_ROW
    }

    /// Writes the goal state of step `t` with `lookahead` steps ahead into `out`
    /// (`goal_len(lookahead)` values). Does not allocate.
    pub fn fill_goal(&self, t: usize, lookahead: usize, out: &mut [f32]) -> Result<(), MidiError> {
        self.check_step(t)?;
        let want = Self::goal_len(lookahead);
        if out.len() != want {
            return Err(MidiError::BufferSize {
                what: "the goal state",
                got: out.len(),
                want,
            });
        }
        out.fill(0.0);
        for (row, step) in out.chunks_exact_mut(GOAL_ROW).zip(t..self.n_steps) {
            for (o, &v) in row.iter_mut().zip(self.velocities(step)) {
                if v > 0 {
                    *o = 1.0;
                }
            }
            row[NUM_KEYS] = f32::from(self.sustain[step]);
        }
        Ok(())
    }

    /// Writes the fingering vector of step `t` into `out` (10 values: right thumb..pinky, left
    /// thumb..pinky). Does not allocate.
    pub fn fill_fingering(&self, t: usize, out: &mut [f32]) -> Result<(), MidiError> {
        self.check_step(t)?;
        if out.len() != FINGERING_LEN {
            return Err(MidiError::BufferSize {
                what: "the fingering vector",
                got: out.len(),
                want: FINGERING_LEN,
            });
        }
        out.fill(0.0);
        for (&v, &f) in self.velocities(t).iter().zip(self.fingers(t)) {
            if v > 0 {
                // Fingers are validated to 0..=9 when they are set; clamp anyway.
                out[usize::from(f).min(FINGERING_LEN - 1)] = 1.0;
            }
        }
        Ok(())
    }

    fn check_step(&self, t: usize) -> Result<(), MidiError> {
        if t >= self.n_steps {
            return Err(MidiError::StepOutOfRange {
                t,
                n_steps: self.n_steps,
            });
        }
        Ok(())
    }
}
