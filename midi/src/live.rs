//! Live MIDI input: a keyboard's bytes, stamped on arrival, through a lock-free queue into a
//! piano roll that is built step by step on the control grid, by the same rules as
//! [`crate::PianoRoll::build`] builds a file's roll.
//!
//! The data path:
//!
//! * the port's thread (midir's ALSA sequencer thread, [`open_port`]) or any other producer
//!   calls [`EventSender::send_raw`] with the message's bytes and its time in seconds since the
//!   input's origin; the bytes are parsed into a fixed-size [`TimedEvent`] and pushed into a
//!   bounded lock-free queue (`crossbeam_queue::ArrayQueue`); a full queue drops the event and
//!   counts it; nothing allocates;
//! * the control loop calls [`LiveRoll::finish_step`] once per step, after the step's interval
//!   has passed: it drains the queue up to the end of the step and appends the step's row (88
//!   keys, velocities, and the pedal) to a fixed-size history. Nothing allocates, nothing locks.
//!
//! Step `t` is the interval `[t·dt, (t+1)·dt)`. The rules are the file roll's, made causal:
//!
//! * a note-on at time `τ` falls in step `int(τ/dt)` and its key is covered there;
//! * a note-off at `τ` ends every open note of its (channel, key), as `pretty_midi` pairs a file's
//!   note-offs: the key stays covered through step `ceil(τ/dt) − 1`, and at least through the
//!   step of the latest note-on (a note covers one step at least); note-on with velocity 0 is a
//!   note-off;
//! * where notes of one key overlap, the one that started last gives the velocity;
//! * a key covered at `t − 1` that is struck again at `t` is left out of `t` (the one-step gap
//!   of a repeated press);
//! * the pedal (CC 64, any channel) is 1 from a value ≥ 64 on, 0 from a value ≤ 63 on; the last
//!   event of a step sets the step's state;
//! * CC 120 (all sound off) and CC 123 (all notes off) end every open note of their channel.
//!
//! What a live stream cannot carry: fingering (a partner does not announce fingers; the row's
//! fingers are absent) and the end of the song (the roll has no length, only a history). Fed the
//! notes of a file at their times, the live roll equals the file's roll step for step
//! (`tests/live.rs`, both RoboPianist songs).
//!
//! Events that arrive after their step was finished are applied to the current step and counted
//! as late; notes outside the 88 keys, malformed messages and messages the roll does not read
//! (system exclusive, clock, program change, ...) are counted, never an error.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Instant;

use crossbeam_queue::ArrayQueue;

use crate::MidiError;
use crate::smf::{MAX_PITCH, MIN_PITCH, NUM_KEYS, SUSTAIN_CC};

/// MIDI channels.
pub const CHANNELS: usize = 16;

/// A message the roll reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Message {
    /// Note-on with velocity 1..=127; `key` is 0 (A0) ..= 87 (C8).
    NoteOn {
        /// 0-based channel.
        channel: u8,
        /// Piano key, 0 = A0.
        key: u8,
        /// 1..=127.
        velocity: u8,
    },
    /// Note-off (or note-on with velocity 0).
    NoteOff {
        /// 0-based channel.
        channel: u8,
        /// Piano key, 0 = A0.
        key: u8,
    },
    /// Sustain pedal (CC 64) value.
    Sustain {
        /// 0-based channel.
        channel: u8,
        /// 0..=127.
        value: u8,
    },
    /// All sound off (CC 120) or all notes off (CC 123).
    AllNotesOff {
        /// 0-based channel.
        channel: u8,
    },
}

/// Why a message was not turned into a [`Message`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Skip {
    /// A message the roll does not read (system, program change, other controllers, ...).
    Unused,
    /// A note outside the 88 piano keys.
    OutOfRange,
    /// Not a MIDI message: empty, no status byte, a data byte above 127, or too short.
    Malformed,
}

/// Parses one complete MIDI message (as midir delivers it: status byte first).
pub fn parse(bytes: &[u8]) -> Result<Message, Skip> {
    let (&status, data) = bytes.split_first().ok_or(Skip::Malformed)?;
    if status < 0x80 {
        return Err(Skip::Malformed);
    }
    if status >= 0xF0 {
        return Err(Skip::Unused); // system exclusive, common and real-time messages
    }
    let channel = status & 0x0F;
    let kind = status & 0xF0;
    let need = if matches!(kind, 0xC0 | 0xD0) { 1 } else { 2 };
    if data.len() < need || data[..need].iter().any(|&b| b > 0x7F) {
        return Err(Skip::Malformed);
    }
    let key = |pitch: u8| {
        if (MIN_PITCH..=MAX_PITCH).contains(&pitch) {
            Ok(pitch - MIN_PITCH)
        } else {
            Err(Skip::OutOfRange)
        }
    };
    match kind {
        0x90 if data[1] > 0 => Ok(Message::NoteOn {
            channel,
            key: key(data[0])?,
            velocity: data[1],
        }),
        0x80 | 0x90 => Ok(Message::NoteOff {
            channel,
            key: key(data[0])?,
        }),
        0xB0 if data[0] == SUSTAIN_CC => Ok(Message::Sustain {
            channel,
            value: data[1],
        }),
        0xB0 if data[0] == 120 || data[0] == 123 => Ok(Message::AllNotesOff { channel }),
        _ => Err(Skip::Unused),
    }
}

/// A parsed message and its arrival time, seconds since the input's origin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimedEvent {
    /// Seconds since the origin (step 0 starts at 0).
    pub t: f64,
    /// The message.
    pub msg: Message,
}

awm_core::counters! {
    /// What an input has seen, counted since it was created.
    struct Counters {
        /// Messages handed to [`EventSender::send_raw`].
        received: u64,
        /// Events put into the queue.
        queued: u64,
        /// Events lost because the queue was full (the loop did not drain it).
        dropped_full: u64,
        /// Messages the roll does not read.
        unused: u64,
        /// Notes outside the 88 keys.
        out_of_range: u64,
        /// Malformed messages.
        malformed: u64,
    }
    /// A snapshot of an input's counters.
    pub struct InputStats;
}

/// The producing end: the port's callback owns it.
#[derive(Debug, Clone)]
pub struct EventSender {
    queue: Arc<ArrayQueue<TimedEvent>>,
    counters: Arc<Counters>,
}

/// The consuming end: the control loop owns it (through [`LiveRoll::finish_step`]).
#[derive(Debug)]
pub struct EventReceiver {
    queue: Arc<ArrayQueue<TimedEvent>>,
    counters: Arc<Counters>,
    /// An event popped that belongs to a later step.
    held: Option<TimedEvent>,
}

/// A queue of `capacity` events (at least 1). This allocates; sending and receiving never do.
pub fn event_channel(capacity: usize) -> (EventSender, EventReceiver) {
    let queue = Arc::new(ArrayQueue::new(capacity.max(1)));
    let counters = Arc::new(Counters::default());
    (
        EventSender {
            queue: queue.clone(),
            counters: counters.clone(),
        },
        EventReceiver {
            queue,
            counters,
            held: None,
        },
    )
}

impl EventSender {
    /// Parses `bytes` and queues the event at time `t` (seconds since the origin). Never blocks
    /// or allocates; what cannot be queued is counted.
    pub fn send_raw(&self, t: f64, bytes: &[u8]) {
        let c = &self.counters;
        c.received.fetch_add(1, Ordering::Relaxed);
        match parse(bytes) {
            Ok(msg) => self.send(TimedEvent { t, msg }),
            Err(Skip::Unused) => {
                c.unused.fetch_add(1, Ordering::Relaxed);
            }
            Err(Skip::OutOfRange) => {
                c.out_of_range.fetch_add(1, Ordering::Relaxed);
            }
            Err(Skip::Malformed) => {
                c.malformed.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Queues a parsed event.
    pub fn send(&self, event: TimedEvent) {
        if self.queue.push(event).is_ok() {
            self.counters.queued.fetch_add(1, Ordering::Relaxed);
        } else {
            self.counters.dropped_full.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// The input's counters.
    pub fn stats(&self) -> InputStats {
        self.counters.counts()
    }
}

impl EventReceiver {
    /// The input's counters.
    pub fn stats(&self) -> InputStats {
        self.counters.counts()
    }

    /// The next event whose step is at most `step` (events arrive in time order; one that belongs
    /// to a later step is kept for later).
    fn next_until(&mut self, step: usize, fps: f64) -> Option<TimedEvent> {
        let e = match self.held.take() {
            Some(e) => e,
            None => self.queue.pop()?,
        };
        if step_of(e.t, fps) > step {
            self.held = Some(e);
            return None;
        }
        Some(e)
    }
}

/// The step an event at `t` falls in (`int(t * fps)`, negative times in step 0).
fn step_of(t: f64, fps: f64) -> usize {
    let s = t * fps;
    if s > 0.0 { s as usize } else { 0 }
}

/// The first step a note-off at `t` no longer covers (`ceil(t * fps)`, 0 for negative times).
fn end_of(t: f64, fps: f64) -> usize {
    let e = (t * fps).ceil();
    if e > 0.0 { e as usize } else { 0 }
}

/// One (key, channel): its open notes and the note that closed in the current step.
#[derive(Debug, Clone, Copy, Default)]
struct Slot {
    /// Velocity and arrival number of the latest note-on while any note is open.
    open: Option<(u8, u64)>,
    /// Step of the latest note-on.
    open_step: usize,
    /// The latest-started closed note: velocity, arrival number, first step it no longer covers.
    closed: Option<(u8, u64, usize)>,
}

/// What the roll has counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RollStats {
    /// Steps finished.
    pub steps: usize,
    /// Events applied.
    pub events: u64,
    /// Events that arrived after their step was finished (applied to the step being finished).
    pub late: u64,
}

/// The piano roll of a live stream, built one step at a time; keeps the last `history` steps.
#[derive(Debug)]
pub struct LiveRoll {
    dt: f64,
    fps: f64,
    history: usize,
    /// `history × 88` velocities, step `s` at row `s % history`.
    rows: Vec<u8>,
    /// `history` pedal states.
    pedal_rows: Vec<u8>,
    slots: Vec<Slot>,
    /// Pre-gap coverage of the last finished step.
    prev_cover: [bool; NUM_KEYS],
    /// A note-on struck the key in the step being built.
    onset: [bool; NUM_KEYS],
    pedal: u8,
    seq: u64,
    stats: RollStats,
}

impl LiveRoll {
    /// A roll on a grid of `dt` seconds keeping the last `history` steps (at least 1).
    pub fn new(dt: f64, history: usize) -> Result<Self, MidiError> {
        if !(dt.is_finite() && dt > 0.0) {
            return Err(MidiError::BadConfig {
                name: "live MIDI input".into(),
                why: format!("the control timestep dt = {dt} s must be a positive number"),
            });
        }
        let history = history.max(1);
        Ok(Self {
            dt,
            fps: 1.0 / dt,
            history,
            rows: vec![0; history * NUM_KEYS],
            pedal_rows: vec![0; history],
            slots: vec![Slot::default(); NUM_KEYS * CHANNELS],
            prev_cover: [false; NUM_KEYS],
            onset: [false; NUM_KEYS],
            pedal: 0,
            seq: 0,
            stats: RollStats::default(),
        })
    }

    /// The control timestep, seconds.
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// Steps finished so far (the next [`Self::finish_step`] builds step `steps()`).
    pub fn steps(&self) -> usize {
        self.stats.steps
    }

    /// What the roll has counted.
    pub fn stats(&self) -> RollStats {
        self.stats
    }

    /// The time at which the step being built ends, seconds since the origin: call
    /// [`Self::finish_step`] once the input's clock has passed it.
    pub fn step_end(&self) -> f64 {
        (self.stats.steps + 1) as f64 * self.dt
    }

    /// Step `t`'s velocities by key (A0 first), 0 where the key is not in the step's note list;
    /// `None` if `t` is not finished yet or older than the history.
    pub fn velocities(&self, t: usize) -> Option<&[u8]> {
        if t >= self.stats.steps || t + self.history < self.stats.steps {
            return None;
        }
        let r = t % self.history;
        Some(&self.rows[r * NUM_KEYS..(r + 1) * NUM_KEYS])
    }

    /// The pedal at step `t` (0 or 1); `None` as for [`Self::velocities`].
    pub fn sustain(&self, t: usize) -> Option<u8> {
        self.velocities(t)?;
        Some(self.pedal_rows[t % self.history])
    }

    /// Applies one event to the step being built (an event of an earlier step is late).
    pub fn apply(&mut self, e: &TimedEvent) {
        let current = self.stats.steps;
        let step = step_of(e.t, self.fps);
        if step < current {
            self.stats.late += 1;
        }
        self.stats.events += 1;
        match e.msg {
            Message::NoteOn {
                channel,
                key,
                velocity,
            } => {
                self.seq += 1;
                let s = &mut self.slots[slot(key, channel)];
                s.open = Some((velocity, self.seq));
                s.open_step = step.max(current);
                self.onset[usize::from(key)] = true;
            }
            Message::NoteOff { channel, key } => {
                close(&mut self.slots[slot(key, channel)], end_of(e.t, self.fps));
            }
            Message::Sustain { value, .. } => self.pedal = u8::from(value >= 64),
            Message::AllNotesOff { channel } => {
                let end = end_of(e.t, self.fps);
                for key in 0..NUM_KEYS as u8 {
                    close(&mut self.slots[slot(key, channel)], end);
                }
            }
        }
    }

    /// Drains the events of the step being built (those before [`Self::step_end`]) from `rx`,
    /// then finishes the step: its row joins the history. Returns the step's index. Does not
    /// allocate, lock or block.
    pub fn finish_step(&mut self, rx: &mut EventReceiver) -> usize {
        let t = self.stats.steps;
        while let Some(e) = rx.next_until(t, self.fps) {
            self.apply(&e);
        }
        self.close_step()
    }

    /// Finishes the step being built from the events applied so far (see [`Self::apply`]).
    pub fn close_step(&mut self) -> usize {
        let t = self.stats.steps;
        let r = t % self.history;
        let row = &mut self.rows[r * NUM_KEYS..(r + 1) * NUM_KEYS];
        for (k, out) in row.iter_mut().enumerate() {
            let mut best: Option<(u8, u64)> = None;
            for s in &mut self.slots[k * CHANNELS..(k + 1) * CHANNELS] {
                if let Some((_, _, end)) = s.closed
                    && end <= t
                {
                    s.closed = None;
                }
                for (v, q) in [s.open, s.closed.map(|(v, q, _)| (v, q))]
                    .into_iter()
                    .flatten()
                {
                    if best.is_none_or(|(_, bq)| q > bq) {
                        best = Some((v, q));
                    }
                }
            }
            let covered = best.is_some();
            let gap = covered && self.prev_cover[k] && self.onset[k];
            *out = match best {
                Some((v, _)) if !gap => v,
                _ => 0,
            };
            self.prev_cover[k] = covered;
            self.onset[k] = false;
        }
        self.pedal_rows[r] = self.pedal;
        self.stats.steps += 1;
        t
    }
}

fn slot(key: u8, channel: u8) -> usize {
    usize::from(key) * CHANNELS + usize::from(channel & 0x0F)
}

/// Ends every open note of a slot at a note-off whose `ceil(τ/dt)` is `end`.
fn close(s: &mut Slot, end: usize) {
    if let Some((v, q)) = s.open.take() {
        s.closed = Some((v, q, end.max(s.open_step + 1)));
    }
}

/// A song's notes and pedal events as the messages a keyboard playing it would send, in arrival
/// order, with their times in seconds: at equal times note-offs come before note-ons (a key
/// released and struck again), and a note that ends where it starts sends its note-off right
/// after its own note-on. Replaying these into an [`EventSender`] is the mock keyboard of the
/// tests and of `awm midi listen --replay`.
pub fn song_messages(song: &crate::Song) -> Vec<(f64, [u8; 3])> {
    // (time, order at equal times, index, bytes)
    let mut ev: Vec<(f64, u8, usize, [u8; 3])> = Vec::with_capacity(2 * song.notes.len());
    for (i, n) in song.notes.iter().enumerate() {
        let ch = n.channel & 0x0F;
        ev.push((n.start, 2, i, [0x90 | ch, n.pitch, n.velocity.max(1)]));
        let order = if n.end > n.start { 0 } else { 3 };
        ev.push((n.end, order, i, [0x80 | ch, n.pitch, 0]));
    }
    for (i, e) in song.sustain.iter().enumerate() {
        ev.push((e.time, 1, i, [0xB0, SUSTAIN_CC, e.value]));
    }
    ev.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    ev.into_iter().map(|(t, _, _, m)| (t, m)).collect()
}

// ---------------------------------------------------------------------------------------------
// The port.

/// A connected MIDI input port; events flow until it is dropped.
pub struct PortConnection {
    name: String,
    _conn: midir::MidiInputConnection<()>,
}

impl std::fmt::Debug for PortConnection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PortConnection")
            .field("name", &self.name)
            .finish_non_exhaustive()
    }
}

impl PortConnection {
    /// The port's name.
    pub fn name(&self) -> &str {
        &self.name
    }
}

fn client() -> Result<midir::MidiInput, MidiError> {
    midir::MidiInput::new("awm").map_err(|e| MidiError::Port {
        port: "the ALSA sequencer (/dev/snd/seq)".into(),
        why: format!(
            "cannot open it: {e} (is the snd-seq kernel module loaded, and may this user open \
             /dev/snd/seq, e.g. as a member of the audio group?)"
        ),
    })
}

/// The names of the MIDI input ports the sequencer offers.
pub fn list_ports() -> Result<Vec<String>, MidiError> {
    let input = client()?;
    Ok(input
        .ports()
        .iter()
        .map(|p| input.port_name(p).unwrap_or_else(|e| format!("<{e}>")))
        .collect())
}

/// The first input port whose name contains `name`, with its full name; an error listing the
/// ports there are if none does.
fn find_port(
    input: &midir::MidiInput,
    name: &str,
) -> Result<(midir::MidiInputPort, String), MidiError> {
    let ports = input.ports();
    let names: Vec<String> = ports
        .iter()
        .map(|p| input.port_name(p).unwrap_or_default())
        .collect();
    match names.iter().position(|n| n.contains(name)) {
        Some(i) => Ok((ports[i].clone(), names[i].clone())),
        None => Err(MidiError::Port {
            port: name.into(),
            why: format!("no MIDI input port's name contains it; the ports are {names:?}"),
        }),
    }
}

/// Checks that an input port whose name contains `name` exists; returns its full name.
pub fn check_port(name: &str) -> Result<String, MidiError> {
    Ok(find_port(&client()?, name)?.1)
}

/// Connects to the first input port whose name contains `name`, and sends its messages, stamped
/// with seconds since `origin` on arrival, to `sender`.
pub fn open_port(
    name: &str,
    sender: EventSender,
    origin: Instant,
) -> Result<PortConnection, MidiError> {
    let input = client()?;
    let (port, full) = find_port(&input, name)?;
    let conn = input
        .connect(
            &port,
            "awm-midi-in",
            move |_stamp, bytes, _| sender.send_raw(origin.elapsed().as_secs_f64(), bytes),
            (),
        )
        .map_err(|e| MidiError::Port {
            port: full.clone(),
            why: format!("cannot connect: {e}"),
        })?;
    Ok(PortConnection {
        name: full,
        _conn: conn,
    })
}
