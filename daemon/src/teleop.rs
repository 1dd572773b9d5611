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
use awm_rt::cells::SeqCell;
use awm_teleop::{AnyDevice, Device, Events, Teleop, TeleopError, TeleopState};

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
}

impl TeleopStats {
    /// `polls=… deadman=… stale=… errors=… opens=… failed=… events=start/stop/success/failure/quit`
    /// for the status line.
    pub fn status_fields(&self) -> String {
        let l = |a: &AtomicU64| a.load(Ordering::Relaxed);
        format!(
            "teleop_polls={} teleop_deadman={} teleop_stale={} teleop_errors={} teleop_opens={} \
             teleop_failed={} teleop_events={}/{}/{}/{}/{}",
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
        )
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

/// Opens the configured device (at start-up: an error fails it, naming the device).
pub fn open(cfg: &TeleopToml) -> Result<Teleop<AnyDevice>, awm_teleop::OpenError> {
    cfg.device_config().open()
}

/// Starts the `awm-teleop` thread on the opened device `dev`; it runs until `stop()` is true.
pub fn spawn(
    cfg: TeleopToml,
    dev: Teleop<AnyDevice>,
    link: Arc<TeleopLink>,
    stop: impl Fn() -> bool + Send + 'static,
) -> std::io::Result<JoinHandle<()>> {
    link.stats.opens.fetch_add(1, Ordering::Relaxed);
    tracing::info!(
        target: "awm::teleop",
        device = dev.device().describe(),
        poll_ms = cfg.poll_ms,
        max_age_ms = cfg.max_age_ms,
        "teleop device open"
    );
    std::thread::Builder::new()
        .name("awm-teleop".into())
        .spawn(move || device_loop(&cfg, Some(dev), &link, stop))
}

fn device_loop(
    cfg: &TeleopToml,
    mut dev: Option<Teleop<AnyDevice>>,
    link: &TeleopLink,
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
                link.cell.write(&TeleopSample::from_state(&s));
                st.count_events(&s.events);
            }
            Some(Err(e)) => {
                link.cell.write(&TeleopSample::failed(now));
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
                link.cell.write(&TeleopSample::failed(now));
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
    link.cell
        .write(&TeleopSample::failed(MonotonicClock::now()));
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
