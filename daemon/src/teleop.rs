//! Teleop mode (`[control] mode = "teleop"`): the device thread and its handoff to the streamer.
//!
//! The `awm-teleop` thread is **not real-time**: it opens the `[teleop]` device
//! (`awm_teleop::TeleopConfig::open`), polls it every `teleop.poll_ms` and publishes the newest
//! state into a [`TeleopCell`] (an `awm_rt::cells::SeqCell` of `[timestamp, vx vy vz wx wy wz as
//! f64 bits, flags]`). The streamer thread reads the cell in every cycle (no allocation, no
//! lock, no system call) and takes the twist as its target only when [`TeleopSample::target`]
//! says so: dead-man held, not stale, not failed, and younger than `teleop.max_age_ms`; anything
//! else is a zero target, which ruckig brings to rest within the jerk limits.
//!
//! **Label events** (`start`, `stop`, `success`, `failure`, `quit`: press edges of the mapping's
//! buttons) are counted in [`TeleopStats`] (atomics, read by the supervisor's status line and,
//! later, the recorder) and logged with `tracing` on this thread, one line each. There is no
//! event queue: a reader that needs every edge compares the counters between two reads.
//!
//! **Published on `awm/teleop`** (for recorders and viewers): after every poll the thread sends
//! an `awm_ipc::TeleopState` from its own iceoryx2 node (`<ipc.node_name>-teleop`): the device's
//! twist as mapped, before the streamer's limits; dead-man, stale, failed; this poll's label
//! events and the running count of each (the [`TeleopStats`] counters after this poll). The
//! service overwrites the oldest sample for a subscriber that falls behind, so the counts are
//! what makes the events lossless for it: it compares them between two samples it received.
//! A failed poll (or a device being reopened) publishes zero with `failed`, as the cell does.
//! Sends never block (safe overflow); a failed send is counted (`publish_errors`).
//!
//! **Lag injection** (`[teleop.lag]`, off unless configured; for recording demonstrations): in
//! a drawn fraction of the episodes (a `start` press to the next `stop`, `quit` or device
//! failure) the cell the streamer reads gets the device's twist of `lag` ago ([`LagInjector`];
//! the twist of the start press until `lag` has passed), while `awm/teleop` carries the device's
//! twist now and `lag_ms`. The flags are never delayed: with the dead-man released (or the device
//! stale or failed) the target is zero at once, and the history is dropped, so nothing from
//! before the release is replayed after it. DART (Laskey et al. 2017): the recording then holds
//! states the operator alone never visits, labelled with the operator's own commands.
//!
//! **Device errors.** A poll that fails (spacenavd closed or reset its socket, the pad was
//! unplugged, the terminal's input ended) publishes a zero twist with `failed` set, logs the
//! error, drops the device and tries to reopen it after `teleop.reopen_backoff_ms`, doubling up
//! to `teleop.reopen_backoff_max_ms`; until it opens, every poll period publishes zero with
//! `failed` set (so the streamer sees "failed", not merely "old"). A non-finite axis value
//! (`TeleopError::NonFinite`) publishes zero with `failed` set for that poll and keeps the
//! device. Nothing here can block the streamer: the cell is a seqlock the writer never waits on.
//! The first open happens at start-up ([`open`]): a device that cannot be opened then fails the
//! start-up naming it, as a camera that cannot be opened does.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use awm_core::{MonotonicClock, Timestamp};
use awm_ipc::{
    AwmNode, IpcSettings, TeleopDevice, TeleopFlags, TeleopState as TeleopMsg, services,
    teleop_event,
};
use awm_rt::cells::SeqCell;
use awm_teleop::{AnyDevice, Device, DeviceKind, Events, Teleop, TeleopError, TeleopState};

use crate::config::{TeleopLagToml, TeleopToml};

/// Flag bit: the dead-man button is held (and the device is not stale).
pub const FLAG_DEADMAN: u64 = 1;
/// Flag bit: no report from the device for longer than its mapping's `stale_after_ms`.
pub const FLAG_STALE: u64 = 1 << 1;
/// Flag bit: the last poll failed, or the device is closed and being reopened.
pub const FLAG_FAILED: u64 = 1 << 2;

/// One published teleop state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeleopSample {
    /// When the device was polled (monotonic clock).
    pub timestamp: Timestamp,
    /// `[vx, vy, vz, wx, wy, wz]` (m/s, rad/s), the mapping's output: zero unless `deadman`.
    pub twist: [f64; 6],
    /// The dead-man button is held and the device is not stale.
    pub deadman: bool,
    /// The device is stale.
    pub stale: bool,
    /// The poll failed, or the device is being reopened.
    pub failed: bool,
}

impl TeleopSample {
    /// From a successful poll.
    pub fn from_state(s: &TeleopState) -> Self {
        Self {
            timestamp: s.timestamp,
            twist: s.twist.to_array(),
            deadman: s.deadman,
            stale: s.stale,
            failed: false,
        }
    }

    /// Zero, dead-man released, `failed` set: what a failed poll publishes.
    pub fn failed(now: Timestamp) -> Self {
        Self {
            timestamp: now,
            twist: [0.0; 6],
            deadman: false,
            stale: false,
            failed: true,
        }
    }

    /// The streamer's target at `now`: the twist when the dead-man is held, the device is
    /// neither stale nor failed, and the sample is at most `max_age_ns` old; else `None` (a
    /// zero target).
    pub fn target(&self, now: Timestamp, max_age_ns: u64) -> Option<[f64; 6]> {
        (self.deadman && !self.stale && !self.failed && now.since(self.timestamp) <= max_age_ns)
            .then_some(self.twist)
    }

    fn flags(&self) -> u64 {
        let bit = |on: bool, f: u64| if on { f } else { 0 };
        bit(self.deadman, FLAG_DEADMAN)
            | bit(self.stale, FLAG_STALE)
            | bit(self.failed, FLAG_FAILED)
    }
}

/// The newest [`TeleopSample`]: one writer (the teleop thread), any readers (the streamer). An
/// `awm_rt::cells::SeqCell` of 8 words: wait-free for the writer, no allocation, no syscall.
#[derive(Debug)]
pub struct TeleopCell {
    cell: SeqCell,
}

impl Default for TeleopCell {
    fn default() -> Self {
        Self {
            cell: SeqCell::new(8),
        }
    }
}

impl TeleopCell {
    /// Publishes `s` (single writer only).
    pub fn write(&self, s: &TeleopSample) {
        let t = s.twist;
        self.cell.write([
            s.timestamp.nanos(),
            t[0].to_bits(),
            t[1].to_bits(),
            t[2].to_bits(),
            t[3].to_bits(),
            t[4].to_bits(),
            t[5].to_bits(),
            s.flags(),
        ]);
    }

    /// The newest sample; `None` before the first, or when the writer was mid-write on every
    /// retry (the caller keeps its previous sample: the age check covers it).
    pub fn read(&self) -> Option<TeleopSample> {
        let mut w = [0u64; 8];
        self.cell.read(0, &mut w)?;
        let flags = w[7];
        Some(TeleopSample {
            timestamp: Timestamp(w[0]),
            twist: std::array::from_fn(|i| f64::from_bits(w[1 + i])),
            deadman: flags & FLAG_DEADMAN != 0,
            stale: flags & FLAG_STALE != 0,
            failed: flags & FLAG_FAILED != 0,
        })
    }
}

/// Counters of the teleop thread (atomics; the status line and the recorder read them).
#[derive(Debug, Default)]
pub struct TeleopStats {
    /// Device polls that succeeded.
    pub polls: AtomicU64,
    /// Successful polls with the dead-man held.
    pub deadman_polls: AtomicU64,
    /// Successful polls that found the device stale.
    pub stale_polls: AtomicU64,
    /// Failed polls (device errors and non-finite axes).
    pub errors: AtomicU64,
    /// Successful opens (the first included).
    pub opens: AtomicU64,
    /// Failed reopen attempts.
    pub open_failures: AtomicU64,
    /// The device is closed and being reopened.
    pub failed: AtomicBool,
    /// `start` label presses.
    pub start: AtomicU64,
    /// `stop` label presses.
    pub stop: AtomicU64,
    /// `success` label presses.
    pub success: AtomicU64,
    /// `failure` label presses.
    pub failure: AtomicU64,
    /// `quit` presses.
    pub quit: AtomicU64,
    /// `TeleopState` messages sent on `awm/teleop`.
    pub published: AtomicU64,
    /// Sends on `awm/teleop` that failed (the sample is dropped).
    pub publish_errors: AtomicU64,
}

impl TeleopStats {
    /// `polls=… deadman=… stale=… errors=… opens=… failed=… events=start/stop/success/failure/quit`
    /// for the status line.
    pub fn status_fields(&self) -> String {
        let l = |a: &AtomicU64| a.load(Ordering::Relaxed);
        format!(
            "teleop_polls={} teleop_deadman={} teleop_stale={} teleop_errors={} teleop_opens={} \
             teleop_failed={} teleop_events={}/{}/{}/{}/{} teleop_published={} \
             teleop_publish_errors={}",
            l(&self.polls),
            l(&self.deadman_polls),
            l(&self.stale_polls),
            l(&self.errors),
            l(&self.opens),
            self.failed.load(Ordering::Relaxed),
            l(&self.start),
            l(&self.stop),
            l(&self.success),
            l(&self.failure),
            l(&self.quit),
            l(&self.published),
            l(&self.publish_errors),
        )
    }

    /// The running count of each label event, in `awm_ipc::TELEOP_EVENT_NAMES` order.
    pub fn event_counts(&self) -> [u64; awm_ipc::TELEOP_EVENTS] {
        let mut c = [0; awm_ipc::TELEOP_EVENTS];
        c[teleop_event::START] = self.start.load(Ordering::Relaxed);
        c[teleop_event::STOP] = self.stop.load(Ordering::Relaxed);
        c[teleop_event::SUCCESS] = self.success.load(Ordering::Relaxed);
        c[teleop_event::FAILURE] = self.failure.load(Ordering::Relaxed);
        c[teleop_event::QUIT] = self.quit.load(Ordering::Relaxed);
        c
    }

    fn count_events(&self, e: &Events) {
        for (on, counter, name) in [
            (e.start, &self.start, "start"),
            (e.stop, &self.stop, "stop"),
            (e.success, &self.success, "success"),
            (e.failure, &self.failure, "failure"),
            (e.quit, &self.quit, "quit"),
        ] {
            if on {
                let n = counter.fetch_add(1, Ordering::Relaxed) + 1;
                tracing::info!(target: "awm::teleop", event = name, count = n, "teleop label: {name}");
            }
        }
    }
}

/// What the teleop thread shares with the streamer and the supervisor.
#[derive(Debug, Default)]
pub struct TeleopLink {
    /// The newest state (teleop thread → streamer thread).
    pub cell: TeleopCell,
    /// Counters.
    pub stats: TeleopStats,
}

/// The wire value of a device kind.
pub fn wire_device(kind: DeviceKind) -> TeleopDevice {
    match kind {
        DeviceKind::Spacenav => TeleopDevice::Spacenav,
        DeviceKind::Gamepad => TeleopDevice::Gamepad,
        DeviceKind::Keyboard => TeleopDevice::Keyboard,
    }
}

/// The `awm/teleop` message of one poll: `s`, this poll's `events` and the counts after them.
pub fn message(
    device: TeleopDevice,
    sequence: u64,
    s: &TeleopSample,
    events: &Events,
    counts: [u64; awm_ipc::TELEOP_EVENTS],
    lag_ms: u32,
) -> TeleopMsg {
    let t = s.twist;
    let mut m = TeleopMsg::new(
        s.timestamp,
        sequence,
        device,
        [t[0], t[1], t[2]],
        [t[3], t[4], t[5]],
    );
    m.flags = s.flags() as u32 & TeleopFlags::ALL;
    let bit = |on: bool, slot: usize| if on { 1u32 << slot } else { 0 };
    m.events = bit(events.start, teleop_event::START)
        | bit(events.stop, teleop_event::STOP)
        | bit(events.success, teleop_event::SUCCESS)
        | bit(events.failure, teleop_event::FAILURE)
        | bit(events.quit, teleop_event::QUIT);
    m.event_counts = counts;
    m.lag_ms = lag_ms;
    m
}

/// `[teleop.lag]` on the teleop thread: which episodes are lagged, by how much, and the twist the
/// streamer is given meanwhile (module docs). Its history is allocated once, at
/// construction, for `max_ms` of polls.
#[derive(Debug)]
pub struct LagInjector {
    cfg: Option<TeleopLagToml>,
    /// `(poll time, device twist)` of the polls since the episode's start or the last dead-man
    /// release, oldest first; trimmed to the newest at or before `now − lag`.
    history: VecDeque<(Timestamp, [f64; 6])>,
    /// Until a history entry is `lag` old: the start press's twist (zero after a release).
    hold: [f64; 6],
    /// The current episode's lag, ns; 0: not lagged (or no episode).
    lag_ns: u64,
    in_episode: bool,
    /// Episodes started since this daemon started.
    starts: u64,
}

impl LagInjector {
    /// For `cfg` (`None`: never lags) at `poll_ms` polls.
    pub fn new(cfg: Option<TeleopLagToml>, poll_ms: u64) -> Self {
        let cap = cfg
            .as_ref()
            .map_or(0, |c| u64::from(c.max_ms) / poll_ms.max(1) + 4) as usize;
        Self {
            cfg,
            history: VecDeque::with_capacity(cap),
            hold: [0.0; 6],
            lag_ns: 0,
            in_episode: false,
            starts: 0,
        }
    }

    /// The lag of episode number `episode` in ms, `None` if it is not lagged: drawn from
    /// `awm_onnx::Noise` seeded by `seed` and `episode` (the same on every run and machine).
    pub fn draw(cfg: &TeleopLagToml, episode: u64) -> Option<u32> {
        let mut n = awm_onnx::Noise::new(cfg.seed ^ episode.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        if n.uniform() > cfg.episode_fraction {
            return None;
        }
        let span = f64::from(cfg.max_ms - cfg.min_ms);
        // uniform() is in (0, 1]: 1 − u covers [0, 1).
        Some(cfg.min_ms + ((1.0 - n.uniform()) * (span + 1.0)).floor().min(span) as u32)
    }

    /// The current episode's lag, ms (0: none).
    pub fn lag_ms(&self) -> u32 {
        (self.lag_ns / 1_000_000) as u32
    }

    /// The device failed (or is being reopened): the episode ends, as the recorder ends it.
    pub fn device_failed(&mut self) {
        self.in_episode = false;
        self.lag_ns = 0;
        self.history.clear();
    }

    /// One successful poll `s` with its label `events`: the sample for the streamer (the twist
    /// lagged when the episode is, the timestamp and flags as polled) and the lag in ms.
    pub fn apply(&mut self, s: &TeleopSample, events: &Events) -> (TeleopSample, u32) {
        if events.stop || events.quit {
            self.in_episode = false;
            self.lag_ns = 0;
        }
        if events.start && !self.in_episode {
            self.in_episode = true;
            self.history.clear();
            self.hold = s.twist;
            let k = self.starts;
            self.starts += 1;
            self.lag_ns = 0;
            if let Some(c) = &self.cfg
                && let Some(ms) = Self::draw(c, c.first_episode + k)
            {
                self.lag_ns = u64::from(ms) * 1_000_000;
                tracing::info!(
                    target: "awm::teleop",
                    episode = c.first_episode + k,
                    lag_ms = ms,
                    "teleop lag injection: this episode's executed command lags the device's"
                );
            }
        }
        if self.lag_ns == 0 {
            return (*s, 0);
        }
        if !s.deadman || s.stale || s.failed {
            // Never delayed, and nothing from before it replayed after it.
            self.history.clear();
            self.hold = [0.0; 6];
            return (
                TeleopSample {
                    twist: [0.0; 6],
                    ..*s
                },
                self.lag_ms(),
            );
        }
        if self.history.len() == self.history.capacity() {
            self.history.pop_front();
        }
        self.history.push_back((s.timestamp, s.twist));
        let cutoff = s.timestamp.nanos().saturating_sub(self.lag_ns);
        while self.history.len() >= 2 && self.history[1].0.nanos() <= cutoff {
            self.history.pop_front();
        }
        let twist = match self.history.front() {
            Some(&(t, tw)) if t.nanos() <= cutoff => tw,
            _ => self.hold,
        };
        (TeleopSample { twist, ..*s }, self.lag_ms())
    }
}

/// The `awm/teleop` publisher of the teleop thread (created on it).
struct Publish {
    _node: AwmNode,
    publisher: iceoryx2::port::publisher::Publisher<awm_ipc::Svc, TeleopMsg, ()>,
    device: TeleopDevice,
    seq: u64,
}

impl Publish {
    fn open(settings: &IpcSettings, node_name: &str, device: TeleopDevice) -> Result<Self, String> {
        let service = settings.service_name(services::TELEOP.suffix);
        let open = || -> Result<_, awm_ipc::IpcError> {
            let node = AwmNode::open(settings, node_name)?;
            let publisher = services::publisher(&services::teleop(&node)?)?;
            Ok((node, publisher))
        };
        let (node, publisher) = open().map_err(|e| format!("publishing on {service}: {e}"))?;
        Ok(Self {
            _node: node,
            publisher,
            device,
            seq: 0,
        })
    }

    fn send(&mut self, s: &TeleopSample, events: &Events, lag_ms: u32, st: &TeleopStats) {
        let m = message(self.device, self.seq, s, events, st.event_counts(), lag_ms);
        self.seq += 1;
        match services::send(&self.publisher, m) {
            Ok(()) => st.published.fetch_add(1, Ordering::Relaxed),
            Err(_) => st.publish_errors.fetch_add(1, Ordering::Relaxed),
        };
    }
}

/// Where the teleop thread publishes `awm/teleop`: the iceoryx2 root and namespace and its own
/// node's name.
#[derive(Debug, Clone)]
pub struct TeleopPublish {
    /// The iceoryx2 root and namespace.
    pub settings: IpcSettings,
    /// The thread's node (`<ipc.node_name>-teleop`).
    pub node_name: String,
}

/// Opens the configured device (at start-up: an error fails it, naming the device).
pub fn open(cfg: &TeleopToml) -> Result<Teleop<AnyDevice>, awm_teleop::OpenError> {
    cfg.device_config().open()
}

/// Starts the `awm-teleop` thread on the opened device `dev`; it runs until `stop()` is true.
/// The thread opens its `awm/teleop` publisher first; an error (spawning, or the publisher)
/// is returned, naming the service.
pub fn spawn(
    cfg: TeleopToml,
    dev: Teleop<AnyDevice>,
    link: Arc<TeleopLink>,
    publish: TeleopPublish,
    stop: impl Fn() -> bool + Send + 'static,
) -> Result<JoinHandle<()>, String> {
    link.stats.opens.fetch_add(1, Ordering::Relaxed);
    tracing::info!(
        target: "awm::teleop",
        device = dev.device().describe(),
        poll_ms = cfg.poll_ms,
        max_age_ms = cfg.max_age_ms,
        "teleop device open"
    );
    let device = wire_device(cfg.device);
    let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel::<Result<(), String>>(1);
    let thread = std::thread::Builder::new()
        .name("awm-teleop".into())
        .spawn(move || {
            let out = match Publish::open(&publish.settings, &publish.node_name, device) {
                Ok(p) => p,
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return;
                }
            };
            let _ = ready_tx.send(Ok(()));
            device_loop(&cfg, Some(dev), &link, out, stop)
        })
        .map_err(|e| format!("spawning awm-teleop: {e}"))?;
    match ready_rx.recv_timeout(Duration::from_secs(10)) {
        Ok(Ok(())) => Ok(thread),
        Ok(Err(e)) => {
            let _ = thread.join();
            Err(e)
        }
        Err(_) => Err("the teleop thread did not open awm/teleop within 10 s".into()),
    }
}

fn device_loop(
    cfg: &TeleopToml,
    mut dev: Option<Teleop<AnyDevice>>,
    link: &TeleopLink,
    mut out: Publish,
    stop: impl Fn() -> bool,
) {
    let poll = Duration::from_millis(cfg.poll_ms);
    let first_backoff = Duration::from_millis(cfg.reopen_backoff_ms);
    let max_backoff = Duration::from_millis(cfg.reopen_backoff_max_ms);
    let mut backoff = first_backoff;
    let mut next_open = MonotonicClock::now();
    let mut last_open_error = String::new();
    let mut lag = LagInjector::new(cfg.lag.clone(), cfg.poll_ms);
    let st = &link.stats;
    while !stop() {
        let now = MonotonicClock::now();
        match dev.as_mut().map(|d| d.poll(now)) {
            Some(Ok(s)) => {
                st.polls.fetch_add(1, Ordering::Relaxed);
                if s.deadman {
                    st.deadman_polls.fetch_add(1, Ordering::Relaxed);
                }
                if s.stale {
                    st.stale_polls.fetch_add(1, Ordering::Relaxed);
                }
                let sample = TeleopSample::from_state(&s);
                let (executed, lag_ms) = lag.apply(&sample, &s.events);
                link.cell.write(&executed);
                st.count_events(&s.events);
                out.send(&sample, &s.events, lag_ms, st);
            }
            Some(Err(e)) => {
                lag.device_failed();
                let sample = TeleopSample::failed(now);
                link.cell.write(&sample);
                out.send(&sample, &Events::default(), 0, st);
                st.errors.fetch_add(1, Ordering::Relaxed);
                if matches!(e, TeleopError::NonFinite { .. }) {
                    tracing::warn!(target: "awm::teleop", "{e}; zero target for this poll");
                } else {
                    tracing::warn!(
                        target: "awm::teleop",
                        "teleop device failed: {e}; commanding zero and reopening it in {backoff:?}"
                    );
                    dev = None;
                    st.failed.store(true, Ordering::Relaxed);
                    next_open = now.add_nanos(backoff.as_nanos() as u64);
                }
            }
            None => {
                lag.device_failed();
                let sample = TeleopSample::failed(now);
                link.cell.write(&sample);
                out.send(&sample, &Events::default(), 0, st);
                if now >= next_open {
                    match open(cfg) {
                        Ok(d) => {
                            st.opens.fetch_add(1, Ordering::Relaxed);
                            st.failed.store(false, Ordering::Relaxed);
                            tracing::info!(
                                target: "awm::teleop",
                                device = d.device().describe(),
                                "teleop device reopened"
                            );
                            dev = Some(d);
                            backoff = first_backoff;
                            last_open_error.clear();
                        }
                        Err(e) => {
                            st.open_failures.fetch_add(1, Ordering::Relaxed);
                            let msg = e.to_string();
                            // Once per distinct error, not once per attempt.
                            if msg != last_open_error {
                                tracing::warn!(
                                    target: "awm::teleop",
                                    "teleop device reopen failed: {msg}; retrying with back-off \
                                     up to {max_backoff:?}"
                                );
                                last_open_error = msg;
                            }
                            backoff = (backoff * 2).min(max_backoff);
                            next_open = now.add_nanos(backoff.as_nanos() as u64);
                        }
                    }
                }
            }
        }
        std::thread::sleep(poll);
    }
    let last = TeleopSample::failed(MonotonicClock::now());
    link.cell.write(&last);
    out.send(&last, &Events::default(), 0, st);
    let l = |a: &AtomicU64| a.load(Ordering::Relaxed);
    tracing::info!(
        target: "awm::teleop",
        polls = l(&st.polls),
        errors = l(&st.errors),
        opens = l(&st.opens),
        "teleop thread stopped"
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn the_message_carries_the_sample_events_and_counts() {
        let s = TeleopSample {
            timestamp: Timestamp(5 * MS),
            twist: [0.01, -0.02, 0.03, 0.1, -0.2, 0.3],
            deadman: true,
            stale: false,
            failed: false,
        };
        let ev = Events {
            success: true,
            quit: true,
            ..Events::default()
        };
        let m = message(TeleopDevice::Keyboard, 9, &s, &ev, [1, 2, 3, 4, 5], 250);
        m.check().unwrap();
        assert_eq!(m.header.sequence, 9);
        assert_eq!(m.header.timestamp(), Timestamp(5 * MS));
        assert_eq!(
            (m.linear, m.angular),
            ([0.01, -0.02, 0.03], [0.1, -0.2, 0.3])
        );
        assert!(m.deadman() && !m.stale() && !m.failed());
        assert_eq!(
            m.events,
            (1 << teleop_event::SUCCESS) | (1 << teleop_event::QUIT)
        );
        assert_eq!(m.event_counts, [1, 2, 3, 4, 5]);
        assert_eq!(m.lag_ms, 250);
        assert_eq!(m.device(), Some(TeleopDevice::Keyboard));
        let f = message(
            TeleopDevice::Spacenav,
            0,
            &TeleopSample::failed(Timestamp(1)),
            &Events::default(),
            [0; 5],
            0,
        );
        assert!(f.failed() && !f.deadman() && f.events == 0);
        assert_eq!(wire_device(DeviceKind::Gamepad), TeleopDevice::Gamepad);
    }

    fn lag_cfg(fraction: f64, min_ms: u32, max_ms: u32) -> TeleopLagToml {
        TeleopLagToml {
            episode_fraction: fraction,
            min_ms,
            max_ms,
            seed: 7,
            first_episode: 0,
        }
    }

    fn held(t_ms: u64, vz: f64) -> TeleopSample {
        TeleopSample {
            timestamp: Timestamp(t_ms * MS),
            twist: [0.0, 0.0, vz, 0.0, 0.0, 0.0],
            deadman: true,
            stale: false,
            failed: false,
        }
    }

    const START: Events = Events {
        start: true,
        stop: false,
        success: false,
        failure: false,
        quit: false,
    };
    const NONE: Events = Events {
        start: false,
        stop: false,
        success: false,
        failure: false,
        quit: false,
    };

    #[test]
    fn lag_draws_are_keyed_by_seed_and_episode_and_stay_in_range() {
        let c = lag_cfg(0.35, 100, 800);
        let draws: Vec<Option<u32>> = (0..4000).map(|e| LagInjector::draw(&c, e)).collect();
        assert_eq!(
            draws,
            (0..4000)
                .map(|e| LagInjector::draw(&c, e))
                .collect::<Vec<_>>()
        );
        let lagged: Vec<u32> = draws.iter().flatten().copied().collect();
        let rate = lagged.len() as f64 / 4000.0;
        assert!((0.32..0.38).contains(&rate), "lagged fraction {rate}");
        assert!(lagged.iter().all(|l| (100..=800).contains(l)));
        assert!(*lagged.iter().min().unwrap() < 110 && *lagged.iter().max().unwrap() > 790);
        let other = TeleopLagToml {
            seed: 8,
            ..c.clone()
        };
        assert_ne!(
            draws[..64],
            (0..64)
                .map(|e| LagInjector::draw(&other, e))
                .collect::<Vec<_>>()[..]
        );
        assert!((0..200).all(|e| LagInjector::draw(&lag_cfg(0.0, 100, 800), e).is_none()));
        assert!((0..200).all(|e| LagInjector::draw(&lag_cfg(1.0, 300, 300), e) == Some(300)));
        // The k-th start of a daemon told `first_episode = 5` is episode 5 + k.
        let at5 = TeleopLagToml {
            first_episode: 5,
            ..lag_cfg(0.5, 100, 800)
        };
        let mut inj = LagInjector::new(Some(at5.clone()), 10);
        for k in 0..6u64 {
            let (_, lag) = inj.apply(&held(1000 * k, 0.0), &START);
            assert_eq!(
                lag,
                LagInjector::draw(&at5, 5 + k).unwrap_or(0),
                "start {k}"
            );
            inj.apply(&held(1000 * k + 500, 0.0), &Events { stop: true, ..NONE });
        }
    }

    #[test]
    fn a_lagged_episode_gives_the_streamer_the_device_twist_of_lag_ago() {
        let mut inj = LagInjector::new(Some(lag_cfg(1.0, 100, 100)), 10);
        // Before any start nothing is lagged.
        assert_eq!(inj.apply(&held(0, 0.3), &NONE), (held(0, 0.3), 0));
        // The start press's twist is held until 100 ms have passed, then the device's of 100 ms
        // ago follows (the device's twist at t ms is t / 1000 from 10 ms on).
        let (out, lag) = inj.apply(&held(1000, 0.05), &START);
        assert_eq!((out.twist[2], lag), (0.05, 100));
        for t in (1010..=1400).step_by(10) {
            let dev = held(t, t as f64 / 1000.0);
            let (out, lag) = inj.apply(&dev, &NONE);
            assert_eq!(lag, 100);
            assert_eq!((out.timestamp, out.deadman), (dev.timestamp, true));
            let want = if t <= 1100 {
                0.05
            } else {
                (t - 100) as f64 / 1000.0
            };
            assert_eq!(out.twist[2], want, "t = {t} ms");
        }
        // A stop ends the lag at once: the device's twist passes through.
        let (out, lag) = inj.apply(&held(1410, 0.9), &Events { stop: true, ..NONE });
        assert_eq!((out.twist[2], lag), (0.9, 0));
        assert_eq!(inj.apply(&held(1420, 0.8), &NONE).0.twist[2], 0.8);
    }

    #[test]
    fn the_deadman_is_never_delayed_and_nothing_is_replayed_after_it() {
        let mut inj = LagInjector::new(Some(lag_cfg(1.0, 200, 200)), 10);
        inj.apply(&held(0, 0.0), &START);
        for t in (10..=500).step_by(10) {
            inj.apply(&held(t, 0.04), &NONE);
        }
        assert_eq!(inj.apply(&held(510, -0.04), &NONE).0.twist[2], 0.04);
        // Released: zero at once, not 200 ms later.
        let off = TeleopSample {
            deadman: false,
            twist: [0.0; 6],
            ..held(520, 0.0)
        };
        let (out, lag) = inj.apply(&off, &NONE);
        assert_eq!((out.twist, out.deadman, lag), ([0.0; 6], false, 200));
        // Stale or failed: zero at once too (the streamer zeroes on the flags as well).
        for bad in [
            TeleopSample {
                stale: true,
                ..held(530, 0.04)
            },
            TeleopSample {
                failed: true,
                ..held(540, 0.04)
            },
        ] {
            assert_eq!(inj.apply(&bad, &NONE).0.twist, [0.0; 6], "{bad:?}");
        }
        // Pressed again: zero for 200 ms (what came before the release is gone), then the
        // device's twist of 200 ms ago.
        for t in (550..=760).step_by(10) {
            let (out, _) = inj.apply(&held(t, -0.02), &NONE);
            assert_eq!(
                out.twist[2],
                if t < 750 { 0.0 } else { -0.02 },
                "t = {t} ms"
            );
        }
        // A device failure ends the episode's lag.
        inj.device_failed();
        assert_eq!(inj.apply(&held(770, 0.07), &NONE), (held(770, 0.07), 0));
    }

    #[test]
    fn without_a_lag_table_or_in_an_unlagged_episode_the_twist_passes_through() {
        let mut none = LagInjector::new(None, 10);
        let mut zero = LagInjector::new(Some(lag_cfg(0.0, 100, 800)), 10);
        for inj in [&mut none, &mut zero] {
            for (t, ev) in [(0, START), (10, NONE), (20, NONE)] {
                let s = held(t, 0.01 * t as f64);
                assert_eq!(inj.apply(&s, &ev), (s, 0));
            }
        }
        // A start during an episode draws nothing new: the episode keeps its lag.
        let mut inj = LagInjector::new(Some(lag_cfg(1.0, 300, 300)), 10);
        inj.apply(&held(0, 0.0), &START);
        assert_eq!(inj.apply(&held(100, 0.5), &START).0.twist[2], 0.0);
        assert_eq!(inj.starts, 1);
    }

    #[test]
    fn the_cell_round_trips_every_field() {
        let c = TeleopCell::default();
        assert!(c.read().is_none());
        for (deadman, stale, failed) in [
            (true, false, false),
            (false, true, false),
            (false, false, true),
            (true, true, true),
        ] {
            let s = TeleopSample {
                timestamp: Timestamp(123 * MS),
                twist: [0.1, -0.2, 0.03, 0.4, -0.5, f64::MIN_POSITIVE],
                deadman,
                stale,
                failed,
            };
            c.write(&s);
            assert_eq!(c.read(), Some(s));
        }
    }

    #[test]
    fn the_target_needs_the_deadman_freshness_and_no_fault() {
        let s = TeleopSample {
            timestamp: Timestamp(1_000 * MS),
            twist: [0.05, 0.0, 0.0, 0.0, 0.0, 0.1],
            deadman: true,
            stale: false,
            failed: false,
        };
        let max = 100 * MS;
        assert_eq!(s.target(Timestamp(1_000 * MS), max), Some(s.twist));
        assert_eq!(s.target(Timestamp(1_100 * MS), max), Some(s.twist));
        assert_eq!(s.target(Timestamp(1_100 * MS + 1), max), None, "too old");
        // A sample stamped after `now` (written between the streamer's clock read and its
        // cell read) is fresh.
        assert_eq!(s.target(Timestamp(999 * MS), max), Some(s.twist));
        for off in [
            TeleopSample {
                deadman: false,
                ..s
            },
            TeleopSample { stale: true, ..s },
            TeleopSample { failed: true, ..s },
            TeleopSample::failed(Timestamp(1_000 * MS)),
        ] {
            assert_eq!(off.target(Timestamp(1_000 * MS), max), None, "{off:?}");
        }
    }
}
