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
//! **Device errors.** A poll that fails (spacenavd closed or reset its socket, the pad was
//! unplugged, the terminal's input ended) publishes a zero twist with `failed` set, logs the
//! error, drops the device and tries to reopen it after `teleop.reopen_backoff_ms`, doubling up
//! to `teleop.reopen_backoff_max_ms`; until it opens, every poll period publishes zero with
//! `failed` set (so the streamer sees "failed", not merely "old"). A non-finite axis value
//! (`TeleopError::NonFinite`) publishes zero with `failed` set for that poll and keeps the
//! device. Nothing here can block the streamer: the cell is a seqlock the writer never waits on.
//! The first open happens at start-up ([`open`]): a device that cannot be opened then fails the
//! start-up naming it, as a camera that cannot be opened does.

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

use crate::config::TeleopToml;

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
    m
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

    fn send(&mut self, s: &TeleopSample, events: &Events, st: &TeleopStats) {
        let m = message(self.device, self.seq, s, events, st.event_counts());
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
                link.cell.write(&sample);
                st.count_events(&s.events);
                out.send(&sample, &s.events, st);
            }
            Some(Err(e)) => {
                let sample = TeleopSample::failed(now);
                link.cell.write(&sample);
                out.send(&sample, &Events::default(), st);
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
                let sample = TeleopSample::failed(now);
                link.cell.write(&sample);
                out.send(&sample, &Events::default(), st);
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
    out.send(&last, &Events::default(), st);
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
        let m = message(TeleopDevice::Keyboard, 9, &s, &ev, [1, 2, 3, 4, 5]);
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
        assert_eq!(m.device(), Some(TeleopDevice::Keyboard));
        let f = message(
            TeleopDevice::Spacenav,
            0,
            &TeleopSample::failed(Timestamp(1)),
            &Events::default(),
            [0; 5],
        );
        assert!(f.failed() && !f.deadman() && f.events == 0);
        assert_eq!(wire_device(DeviceKind::Gamepad), TeleopDevice::Gamepad);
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
