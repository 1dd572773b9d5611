//! The live partner (`--midi-in`): notes heard through the live MIDI path (`awm_midi::live`) from
//! a keyboard — a MIDI input port, or the song replayed as a mock keyboard — instead of read off
//! the song's roll; the world model predicts from what has been heard ([`LivePartner`]).

use std::path::Path;
use std::str::FromStr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use awm_midi::{
    EventReceiver, EventSender, LiveRoll, LoadOptions, NUM_KEYS, OutOfRange, PianoRoll, Song,
    event_channel,
};

use super::{CONTROL_DT_S, KeyRows, PianoError};

/// Where a live partner's notes come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum MidiIn {
    /// The song's MIDI file played through the live path (the mock keyboard): in virtual time each
    /// step's messages are sent just before the step is finished, in real time a thread sends
    /// each message at its time on the wall clock.
    Replay,
    /// A live MIDI input port (midir, ALSA sequencer): the first whose name contains this text.
    Port(String),
}

impl FromStr for MidiIn {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.split_once(':') {
            _ if s == "replay" => Ok(MidiIn::Replay),
            Some(("port", name)) if !name.is_empty() => Ok(MidiIn::Port(name.to_string())),
            _ => Err(format!(
                "unknown MIDI input {s:?}: expected replay or port:NAME"
            )),
        }
    }
}

/// What a live partner's input counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LiveReport {
    /// The queue's counters (received, dropped, skipped).
    pub input: awm_midi::live::InputStats,
    /// The roll's counters (steps heard, events, late events).
    pub roll: awm_midi::live::RollStats,
    /// Steps where what was heard differs from the song's roll (a replay should have none; a
    /// partner at a port plays their own way).
    pub differs_from_song: u64,
}

enum Keyboard {
    /// Not started: starts at step 0, so that its time zero is the loop's.
    Idle(MidiIn),
    /// Replay in virtual time: the next message to send.
    Virtual(usize),
    /// Replay in real time: the sending thread (it stops when the flag is set).
    Thread(Arc<AtomicBool>, Option<std::thread::JoinHandle<()>>),
    /// A live port.
    Port(#[allow(dead_code)] awm_midi::live::PortConnection),
}

/// A partner heard through the live MIDI path (`awm_midi::live`): a keyboard (a port, or the
/// song replayed) → lock-free queue → [`LiveRoll`], finished one step per control step.
pub struct LivePartner {
    roll: LiveRoll,
    rx: EventReceiver,
    tx: EventSender,
    keyboard: Keyboard,
    messages: Arc<Vec<(f64, [u8; 3])>>,
    real_time: bool,
    differs: u64,
}

impl std::fmt::Debug for LivePartner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LivePartner")
            .field("steps", &self.roll.steps())
            .field("real_time", &self.real_time)
            .finish_non_exhaustive()
    }
}

impl Drop for LivePartner {
    fn drop(&mut self) {
        if let Keyboard::Thread(stop, handle) = &mut self.keyboard {
            stop.store(true, Ordering::Relaxed);
            if let Some(h) = handle.take() {
                let _ = h.join();
            }
        }
    }
}

/// A port needs the wall clock and must exist.
pub(super) fn check_port(name: &str, real_time: bool) -> Result<(), PianoError> {
    if !real_time {
        return Err(PianoError::Options(format!(
            "the MIDI port {name:?} plays in real time: run with --real-time"
        )));
    }
    awm_midi::live::check_port(name)?;
    Ok(())
}

impl LivePartner {
    /// A partner from `input`; `song` is the file a replay plays. `real_time`: whether the loop
    /// runs on the wall clock (a port needs it). A missing port is an error here, before the
    /// episode starts.
    pub fn new(input: MidiIn, song: &Path, real_time: bool) -> Result<Self, PianoError> {
        match &input {
            MidiIn::Replay => {
                let opts = LoadOptions {
                    out_of_range: OutOfRange::Drop,
                };
                Self::from_song(input, &Song::from_file(song, &opts)?, real_time)
            }
            MidiIn::Port(name) => {
                check_port(name, real_time)?;
                Self::with_messages(input, Vec::new(), real_time)
            }
        }
    }

    /// [`Self::new`] with the song already loaded: a replay plays `song`'s notes (in the duet,
    /// the partner's part alone); a port ignores it.
    pub fn from_song(input: MidiIn, song: &Song, real_time: bool) -> Result<Self, PianoError> {
        let messages = match &input {
            MidiIn::Replay => awm_midi::live::song_messages(song),
            MidiIn::Port(name) => {
                check_port(name, real_time)?;
                Vec::new()
            }
        };
        Self::with_messages(input, messages, real_time)
    }

    fn with_messages(
        input: MidiIn,
        messages: Vec<(f64, [u8; 3])>,
        real_time: bool,
    ) -> Result<Self, PianoError> {
        let (tx, rx) = event_channel(4096);
        Ok(Self {
            // 1024 steps (51 s) of history: more than any world model's window.
            roll: LiveRoll::new(CONTROL_DT_S, 1024)?,
            rx,
            tx,
            keyboard: Keyboard::Idle(input),
            messages: Arc::new(messages),
            real_time,
            differs: 0,
        })
    }

    /// The live roll (what has been heard).
    pub fn roll(&self) -> &LiveRoll {
        &self.roll
    }

    /// What the input counted.
    pub fn report(&self) -> LiveReport {
        LiveReport {
            input: self.rx.stats(),
            roll: self.roll.stats(),
            differs_from_song: self.differs,
        }
    }

    fn start(&mut self) -> Result<(), PianoError> {
        let Keyboard::Idle(input) = &self.keyboard else {
            return Ok(());
        };
        let origin = Instant::now();
        self.keyboard = match input.clone() {
            MidiIn::Replay if !self.real_time => Keyboard::Virtual(0),
            MidiIn::Replay => {
                let stop = Arc::new(AtomicBool::new(false));
                let (flag, tx, msgs) = (stop.clone(), self.tx.clone(), self.messages.clone());
                let h = std::thread::Builder::new()
                    .name("awm-midi-replay".into())
                    .spawn(move || {
                        for (t, bytes) in msgs.iter() {
                            let at = origin + Duration::from_secs_f64(t.max(0.0));
                            while let Some(left) = at.checked_duration_since(Instant::now()) {
                                if flag.load(Ordering::Relaxed) {
                                    return;
                                }
                                std::thread::sleep(left.min(Duration::from_millis(20)));
                            }
                            tx.send_raw(origin.elapsed().as_secs_f64(), bytes);
                        }
                    })
                    .map_err(|e| {
                        PianoError::Options(format!("cannot start the replay thread: {e}"))
                    })?;
                Keyboard::Thread(stop, Some(h))
            }
            MidiIn::Port(name) => {
                Keyboard::Port(awm_midi::live::open_port(&name, self.tx.clone(), origin)?)
            }
        };
        Ok(())
    }

    /// Finishes the steps before `t` (at step t's deadline they have been played); the first
    /// call starts the keyboard (its time zero). `song` is what a step is compared with
    /// ([`LiveReport::differs_from_song`]).
    pub fn hear_until(&mut self, t: u64, song: &PianoRoll) -> Result<(), PianoError> {
        self.start()?;
        while (self.roll.steps() as u64) < t {
            if let Keyboard::Virtual(next) = &mut self.keyboard {
                let end = self.roll.step_end();
                while let Some((at, bytes)) = self.messages.get(*next).filter(|m| m.0 < end) {
                    self.tx.send_raw(*at, bytes);
                    *next += 1;
                }
            }
            let s = self.roll.finish_step(&mut self.rx);
            if self.roll.velocities(s) != song.key_row(s).or(Some(&[0; NUM_KEYS])) {
                self.differs += 1;
            }
        }
        Ok(())
    }
}
