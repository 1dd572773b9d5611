//! The streamer side of a control tick, shared by the real-time streamer thread
//! ([`crate::run`]) and the virtual-time driver ([`crate::virtual_time`]): the chunk handoff
//! ([`ChunkSlot`]), the command streamer with the overrun policy ([`StreamCore`]), the per-tick
//! telemetry ([`TelemetryAcc`]) and one streamer cycle ([`StreamSide::cycle`]).
//!
//! Everything here allocates nothing after construction, takes no lock and makes no system
//! call (the caller's [`Outputs`] does the IPC).

use awm_core::{Clock, Timestamp, Twist};
use awm_ipc::{ArmState, Frame, TELEMETRY_SKIPS, TELEMETRY_STAGES, Telemetry, TwistCommand};
use awm_streamer::{ArmFeedback, ChunkRejected, Streamer, StreamerError};

use crate::config::{DaemonConfig, OverrunPolicy};
use crate::tick::TickReport;
pub use awm_rt::cells::Mailbox;
use awm_rt::cells::SeqCell;
use awm_rt::rtlog::Consumer;

/// Action chunk capacity of the handoff (H × A values).
pub const MAX_CHUNK: usize = 64 * 6;

/// The latest action chunk, its observation time and the deadline of the tick that computed it:
/// one writer (the inference worker, or the virtual-time driver), one reader (the streamer). An
/// `awm_rt::cells::SeqCell` of `[obs, deadline, len, values…]` (model-checked with loom).
#[derive(Debug)]
pub struct ChunkSlot {
    cell: SeqCell,
}

/// What [`ChunkSlot::read_new`] copied out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkMeta {
    /// The slot's sequence number of this chunk.
    pub seq: u64,
    /// Values copied.
    pub len: usize,
    /// Observation time (the newest audio frame's first sample).
    pub obs: Timestamp,
    /// Deadline of the tick that computed it.
    pub deadline: Timestamp,
}

/// Words of a [`ChunkSlot`] before the values.
const CHUNK_HEAD: usize = 3;

impl ChunkSlot {
    /// An empty slot for chunks of up to `cap` (at most [`MAX_CHUNK`]) values.
    pub fn new(cap: usize) -> Self {
        Self {
            cell: SeqCell::new(CHUNK_HEAD + cap.min(MAX_CHUNK)),
        }
    }

    /// Publishes `chunk` (single writer only). Wait-free, no allocation.
    pub fn write(&self, chunk: &[f32], obs: Timestamp, deadline: Timestamp) {
        let n = chunk.len().min(self.cell.len() - CHUNK_HEAD);
        let head = [obs.nanos(), deadline.nanos(), n as u64];
        let values = chunk[..n].iter().map(|v| u64::from(v.to_bits()));
        self.cell.write(head.into_iter().chain(values));
    }

    /// Copies the chunk into `out` if one newer than `last_seq` is there. `None`: nothing new,
    /// or the writer was mid-write on every retry. No allocation (the copy goes through a
    /// stack buffer).
    pub fn read_new(&self, last_seq: u64, out: &mut [f32]) -> Option<ChunkMeta> {
        let mut buf = [0u64; CHUNK_HEAD + MAX_CHUNK];
        let words = &mut buf[..self.cell.len()];
        let seq = self.cell.read(last_seq, words)?;
        let n = (words[2] as usize).min(out.len());
        for (o, w) in out[..n].iter_mut().zip(&words[CHUNK_HEAD..]) {
            *o = f32::from_bits(*w as u32);
        }
        Some(ChunkMeta {
            seq,
            len: n,
            obs: Timestamp(words[0]),
            deadline: Timestamp(words[1]),
        })
    }
}

/// The newest measured tool position, from the streamer thread (which receives the arm state)
/// to the control loop (a policy that reads `tool_position`, onnx/CONTRACT.md). One writer, any
/// readers; an `awm_rt::cells::SeqCell` of `[t, x, y, z]`: wait-free, no allocation, no syscall.
#[derive(Debug)]
pub struct ArmPositionCell {
    cell: SeqCell,
}

impl Default for ArmPositionCell {
    fn default() -> Self {
        Self {
            cell: SeqCell::new(4),
        }
    }
}

impl ArmPositionCell {
    /// Publishes the position `xyz` (m, arm base frame) measured at `t` (single writer only).
    pub fn write(&self, t: Timestamp, xyz: [f64; 3]) {
        self.cell.write([
            t.nanos(),
            xyz[0].to_bits(),
            xyz[1].to_bits(),
            xyz[2].to_bits(),
        ]);
    }

    /// The newest position and its measurement time; `None` before the first, or when the
    /// writer was mid-write on every retry.
    pub fn read(&self) -> Option<(Timestamp, [f64; 3])> {
        let mut w = [0u64; 4];
        self.cell.read(0, &mut w)?;
        Some((Timestamp(w[0]), [1, 2, 3].map(|i| f64::from_bits(w[i]))))
    }
}

/// The reloadable part of the streamer side: the streamer (limits, box, frames) and the overrun
/// policy. Built (allocating) off the real-time threads, handed over by [`Mailbox`].
#[derive(Debug)]
pub struct StreamSettings {
    /// The command streamer.
    pub streamer: Streamer,
    /// `command.on_overrun`.
    pub policy: OverrunPolicy,
    /// `command.overrun_decay_tau_ms` in ns.
    pub tau_ns: f64,
    /// `telemetry.stage_budget_us` in ns.
    pub budgets_ns: [u64; TELEMETRY_STAGES],
    /// `command.stall_reset_ms` in ns: a longer gap between two cycles is a stall.
    pub stall_ns: u64,
}

impl StreamSettings {
    /// From a validated configuration (allocates: the streamer's ring and ruckig).
    pub fn from_config(cfg: &DaemonConfig) -> Result<Self, StreamerError> {
        Ok(Self {
            streamer: Streamer::new(cfg.streamer_config())?,
            policy: cfg.command.on_overrun,
            tau_ns: cfg.command.overrun_decay_tau_ms * 1e6,
            budgets_ns: cfg
                .telemetry
                .stage_budget_us
                .map(|us| us.saturating_mul(1000)),
            stall_ns: (cfg.command.stall_reset_ms * 1e6) as u64,
        })
    }
}

/// What happened to a chunk in a cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChunkEvent {
    /// No new chunk.
    None,
    /// A new chunk was stored.
    Accepted(ChunkMeta),
    /// A new chunk was refused (NaN, length, outdated); nothing of it is used.
    Rejected(ChunkMeta, ChunkRejected),
    /// A new chunk from a tick whose deadline lies before the last stall's end: a plan computed
    /// before the stall, never executed.
    Stale(ChunkMeta),
}

/// A stall the streamer detected: the gap between two of its cycles exceeded
/// `command.stall_reset_ms`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stall {
    /// The cycle before the gap.
    pub from: Timestamp,
    /// The first cycle after it (the streamer restarted from rest here).
    pub to: Timestamp,
}

impl Stall {
    /// The gap, ns.
    pub fn gap_ns(&self) -> u64 {
        self.to.since(self.from)
    }
}

/// The result of one [`StreamCore::cycle`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleOut {
    /// The command to publish (timestamp = the cycle's time, sequence = the cycle's number).
    pub cmd: TwistCommand,
    /// The same twist in `f32`, as the streamer computed it.
    pub twist: Twist<f32>,
    /// The loop owed a chunk at this cycle (a tick overran its period, or skipped).
    pub late: bool,
    /// Target scale the overrun policy applied (1 unless late with `decay`).
    pub scale: f64,
    /// The new chunk, if one arrived.
    pub chunk: ChunkEvent,
    /// A stall ended at this cycle: the streamer dropped its chunks and motion state first.
    pub stall: Option<Stall>,
    /// No chunk from a tick after the last stall has been accepted yet (the command is zero
    /// until one is; the heartbeat says `Degraded`).
    pub recovering: bool,
}

/// The command streamer plus the daemon's overrun policy. One per streamer thread (or virtual
/// run).
///
/// **Overrun policy.** The tick with deadline `d` has one period of work budget, so the chunk of
/// the tick after the newest chunk's (deadline `d + P`) is due by `d + 2P`. While `now` is past
/// that, the loop is *late* (it overran, or skipped a tick): with [`OverrunPolicy::HoldLast`] the
/// streamer keeps executing the stored chunks (the previous chunk's remaining steps); with
/// [`OverrunPolicy::Decay`] their target is multiplied by `exp(-(now - (d + 2P)) / tau)` before
/// the limits and ruckig, so the twist decays to zero jerk-limited. Either way a newest chunk
/// older than the streamer's `stall.max_age_ms` gives a zero target.
///
/// **Stalls.** A gap between two cycles longer than `command.stall_reset_ms` (the whole process
/// was stopped, the VM paused, the thread starved) means the arm driver's dead-man has stopped
/// the arm: the streamer's plan and ruckig's velocity are of a motion that no longer exists.
/// The first cycle after the gap drops every stored chunk and the motion state (the command is
/// zero), and a chunk from a tick whose deadline lies before that cycle is refused
/// ([`ChunkEvent::Stale`]): the arm moves again only on a plan computed after the stall.
#[derive(Debug)]
pub struct StreamCore {
    settings: StreamSettings,
    loop_period_ns: u64,
    frame: Frame,
    steps: usize,
    chunk: Box<[f32]>,
    last_seq: u64,
    newest_deadline: Option<Timestamp>,
    feedback: ArmFeedback,
    seq: u64,
    stats: StreamStats,
    last_cycle: Option<Timestamp>,
    resumed_at: Option<Timestamp>,
}

/// Counters of a [`StreamCore`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StreamStats {
    /// Cycles run (commands produced, the zero commands of a stop included).
    pub commands: u64,
    /// Chunks accepted.
    pub chunks_accepted: u64,
    /// Chunks rejected.
    pub chunks_rejected: u64,
    /// Cycles during which the loop was late.
    pub late_cycles: u64,
    /// ArmState messages taken.
    pub arm_states: u64,
    /// Settings swapped in by reloads.
    pub reloads: u64,
    /// Stalls detected (gaps between cycles over `command.stall_reset_ms`).
    pub stalls: u64,
    /// Chunks refused as plans from before a stall.
    pub stale_chunks: u64,
    /// The longest gap between two cycles seen, ns.
    pub max_gap_ns: u64,
}

impl StreamCore {
    /// A streamer side for `cfg` (allocates).
    pub fn new(cfg: &DaemonConfig) -> Result<Self, StreamerError> {
        let settings = StreamSettings::from_config(cfg)?;
        let steps = settings.streamer.config().chunk.steps;
        Ok(Self {
            settings,
            loop_period_ns: cfg.control.period_ms * 1_000_000,
            frame: cfg.command.frame,
            steps,
            chunk: vec![0.0; MAX_CHUNK].into_boxed_slice(),
            last_seq: 0,
            newest_deadline: None,
            feedback: ArmFeedback::IDENTITY,
            seq: 0,
            stats: StreamStats::default(),
            last_cycle: None,
            resumed_at: None,
        })
    }

    /// The settings in use.
    pub fn settings(&self) -> &StreamSettings {
        &self.settings
    }

    /// The frame of the published commands.
    pub fn frame(&self) -> Frame {
        self.frame
    }

    /// Counters.
    pub fn stats(&self) -> StreamStats {
        self.stats
    }

    /// Takes a measured arm state as the streamer's feedback.
    pub fn on_arm_state(&mut self, s: &ArmState) {
        self.stats.arm_states += 1;
        self.feedback = ArmFeedback {
            tool_position_m: s.position,
            tool_orientation_xyzw: s.orientation,
        };
    }

    /// The feedback in use.
    pub fn feedback(&self) -> ArmFeedback {
        self.feedback
    }

    /// One streamer cycle at `now`: takes a new chunk from `slot`, applies the overrun policy,
    /// runs the streamer. Allocation-free.
    pub fn cycle(&mut self, now: Timestamp, slot: &ChunkSlot) -> CycleOut {
        let stall = self.detect_stall(now);
        let mut event = ChunkEvent::None;
        if let Some(meta) = slot.read_new(self.last_seq, &mut self.chunk) {
            self.last_seq = meta.seq;
            let n = meta.len;
            let r = if self.resumed_at.is_some_and(|r| meta.deadline < r) {
                None
            } else if n == self.steps * 6 {
                Some(
                    self.settings
                        .streamer
                        .submit_flat(&self.chunk[..n], meta.obs),
                )
            } else {
                Some(Err(ChunkRejected::WrongLength {
                    got: n,
                    expected: self.steps * 6,
                }))
            };
            event = match r {
                None => {
                    self.stats.stale_chunks += 1;
                    ChunkEvent::Stale(meta)
                }
                Some(Ok(())) => {
                    self.stats.chunks_accepted += 1;
                    if self.newest_deadline.is_none_or(|d| meta.deadline > d) {
                        self.newest_deadline = Some(meta.deadline);
                    }
                    // A plan from after the stall: the recovery is over.
                    self.resumed_at = None;
                    ChunkEvent::Accepted(meta)
                }
                Some(Err(e)) => {
                    self.stats.chunks_rejected += 1;
                    ChunkEvent::Rejected(meta, e)
                }
            };
        }
        let (late, scale) = self.overrun_scale(now);
        if late {
            self.stats.late_cycles += 1;
        }
        let tw = self
            .settings
            .streamer
            .cycle_scaled(now, &self.feedback, scale);
        let cmd = self.command(now, tw);
        CycleOut {
            cmd,
            twist: tw,
            late,
            scale,
            chunk: event,
            stall,
            recovering: self.resumed_at.is_some(),
        }
    }

    /// One streamer cycle of teleop mode at `now`: `target` (policy frame, m/s and rad/s; zero
    /// to stop) through `Streamer::cycle_target`, with the same stall handling; no chunk is read
    /// or used. Allocation-free.
    pub fn cycle_target(&mut self, now: Timestamp, target: [f64; 6]) -> CycleOut {
        let stall = self.detect_stall(now);
        // No plan to wait for in teleop mode: the arm moves again on the next target, from rest.
        self.resumed_at = None;
        let tw = self
            .settings
            .streamer
            .cycle_target(now, &self.feedback, target);
        let cmd = self.command(now, tw);
        CycleOut {
            cmd,
            twist: tw,
            late: false,
            scale: 1.0,
            chunk: ChunkEvent::None,
            stall,
            recovering: false,
        }
    }

    /// The command of twist `tw` at `now`, numbered.
    fn command(&mut self, now: Timestamp, tw: Twist<f32>) -> TwistCommand {
        let cmd = TwistCommand::new(
            now,
            self.seq,
            self.frame,
            tw.linear.map(f64::from),
            tw.angular.map(f64::from),
        );
        self.seq += 1;
        self.stats.commands += 1;
        cmd
    }

    /// Checks the gap since the previous cycle; after a stall, drops the plan and the motion
    /// state (the arm was stopped by its dead-man meanwhile) and remembers where it ended.
    fn detect_stall(&mut self, now: Timestamp) -> Option<Stall> {
        let prev = self.last_cycle.replace(now)?;
        let gap = now.since(prev);
        self.stats.max_gap_ns = self.stats.max_gap_ns.max(gap);
        if gap <= self.settings.stall_ns {
            return None;
        }
        self.settings.streamer.clear();
        self.newest_deadline = None;
        self.resumed_at = Some(now);
        self.stats.stalls += 1;
        Some(Stall {
            from: prev,
            to: now,
        })
    }

    /// `(late, target scale)` at `now`.
    fn overrun_scale(&self, now: Timestamp) -> (bool, f64) {
        let Some(d) = self.newest_deadline else {
            return (false, 1.0);
        };
        let due = d.add_nanos(self.loop_period_ns.saturating_mul(2));
        if now <= due {
            return (false, 1.0);
        }
        match self.settings.policy {
            OverrunPolicy::HoldLast => (true, 1.0),
            OverrunPolicy::Decay => {
                let t = now.since(due) as f64;
                (true, (-t / self.settings.tau_ns).exp())
            }
        }
    }

    /// A zero command at `now` (shutdown); clears the streamer's chunks and motion state.
    pub fn zero_command(&mut self, now: Timestamp) -> TwistCommand {
        self.settings.streamer.clear();
        let cmd = TwistCommand::zero(now, self.seq, self.frame);
        self.seq += 1;
        self.stats.commands += 1;
        cmd
    }

    /// Swaps `new` in (a reload), carrying the stored chunks and the motion state over; `new`
    /// then holds the old settings, to be dropped off the real-time thread. Allocation-free.
    pub fn swap_settings(&mut self, new: &mut StreamSettings) {
        new.streamer.continue_from(&self.settings.streamer);
        std::mem::swap(&mut self.settings, new);
        self.stats.reloads += 1;
    }
}

/// Builds the `awm/telemetry` message of each tick: per-stage durations (the loop's stages from
/// its [`TickReport`], `smooth` and `publish` from the streamer cycles since the previous
/// message), lateness, the running maximum, overrun counts and per-stage budget overruns.
#[derive(Debug, Clone)]
pub struct TelemetryAcc {
    seq: u64,
    period_ns: u64,
    max_lateness_ns: i64,
    overruns: u64,
    stage_overruns: [u32; TELEMETRY_STAGES],
    skips: [u32; TELEMETRY_SKIPS],
    smooth_ns: u64,
    publish_ns: u64,
}

impl TelemetryAcc {
    /// For a loop of `period_ns`.
    pub fn new(period_ns: u64) -> Self {
        Self {
            seq: 0,
            period_ns,
            max_lateness_ns: 0,
            overruns: 0,
            stage_overruns: [0; TELEMETRY_STAGES],
            skips: [0; TELEMETRY_SKIPS],
            smooth_ns: 0,
            publish_ns: 0,
        }
    }

    /// Adds one streamer cycle's work.
    pub fn on_cycle(&mut self, smooth_ns: u64, publish_ns: u64) {
        self.smooth_ns = self.smooth_ns.saturating_add(smooth_ns);
        self.publish_ns = self.publish_ns.saturating_add(publish_ns);
    }

    /// Ticks that overran so far (their work ended past the next deadline).
    pub fn overruns(&self) -> u64 {
        self.overruns
    }

    /// The message of tick `r` (`stalls`: the streamer's stalls so far); the streamer
    /// accumulators start afresh.
    pub fn build(
        &mut self,
        r: &TickReport,
        budgets_ns: &[u64; TELEMETRY_STAGES],
        stalls: u64,
    ) -> Telemetry {
        let mut t = Telemetry::new(r.deadline, self.seq, r.index, self.period_ns);
        self.seq += 1;
        let lateness = i64::try_from(r.lateness_ns).unwrap_or(i64::MAX);
        self.max_lateness_ns = self.max_lateness_ns.max(lateness);
        if r.overran(self.period_ns) {
            self.overruns += 1;
        }
        t.lateness_ns = lateness;
        t.max_lateness_ns = self.max_lateness_ns;
        t.stage_ns = r.stage_ns;
        t.stage_ns[awm_ipc::stage::SMOOTH] = std::mem::take(&mut self.smooth_ns);
        t.stage_ns[awm_ipc::stage::PUBLISH] = std::mem::take(&mut self.publish_ns);
        for (i, (ns, budget)) in t.stage_ns.iter().zip(budgets_ns).enumerate() {
            if ns > budget {
                self.stage_overruns[i] = self.stage_overruns[i].saturating_add(1);
            }
        }
        t.overruns = self.overruns;
        t.stage_overruns = self.stage_overruns;
        let code = r.outcome.telemetry_code();
        if let Some(n) = (code as usize)
            .checked_sub(1)
            .and_then(|i| self.skips.get_mut(i))
        {
            *n = n.saturating_add(1);
        }
        t.outcome = code;
        t.skips = self.skips;
        t.stalls = u32::try_from(stalls).unwrap_or(u32::MAX);
        t
    }
}

/// Where a streamer cycle's messages go: iceoryx2 publishers on the streamer thread, the
/// [`crate::virtual_time::World`] (and the report) in virtual time.
pub trait Outputs {
    /// Publishes a twist command.
    fn twist(&mut self, cmd: &TwistCommand);
    /// Publishes a tick's telemetry.
    fn telemetry(&mut self, t: &Telemetry);
}

/// The streamer thread's state: [`StreamCore`] + [`TelemetryAcc`].
#[derive(Debug)]
pub struct StreamSide {
    /// The streamer and overrun policy.
    pub core: StreamCore,
    /// Telemetry.
    pub tel: TelemetryAcc,
}

impl StreamSide {
    /// For `cfg` (allocates).
    pub fn new(cfg: &DaemonConfig) -> Result<Self, StreamerError> {
        Ok(Self {
            core: StreamCore::new(cfg)?,
            tel: TelemetryAcc::new(cfg.control.period_ms * 1_000_000),
        })
    }

    /// One streamer cycle at `now`: [`StreamCore::cycle`] (stage `smooth`), the twist to
    /// `out` (stage `publish`), then the telemetry of every tick reported since. `stopwatch`
    /// times the stages (the monotonic clock, also in virtual time). Allocation-free.
    pub fn cycle<O: Outputs + ?Sized>(
        &mut self,
        now: Timestamp,
        slot: &ChunkSlot,
        reports: &mut Consumer<TickReport>,
        stopwatch: &dyn Clock,
        out: &mut O,
    ) -> CycleOut {
        self.cycle_with(reports, stopwatch, out, |core| core.cycle(now, slot))
    }

    /// Teleop mode's cycle: [`StreamCore::cycle_target`] in place of [`StreamCore::cycle`],
    /// then the twist and the telemetry as in [`cycle`](Self::cycle). Allocation-free.
    pub fn cycle_target<O: Outputs + ?Sized>(
        &mut self,
        now: Timestamp,
        target: [f64; 6],
        reports: &mut Consumer<TickReport>,
        stopwatch: &dyn Clock,
        out: &mut O,
    ) -> CycleOut {
        self.cycle_with(reports, stopwatch, out, |core| {
            core.cycle_target(now, target)
        })
    }

    fn cycle_with<O: Outputs + ?Sized>(
        &mut self,
        reports: &mut Consumer<TickReport>,
        stopwatch: &dyn Clock,
        out: &mut O,
        run: impl FnOnce(&mut StreamCore) -> CycleOut,
    ) -> CycleOut {
        let t0 = stopwatch.now();
        let c = run(&mut self.core);
        let t1 = stopwatch.now();
        out.twist(&c.cmd);
        let t2 = stopwatch.now();
        self.tel.on_cycle(t1.since(t0).max(1), t2.since(t1).max(1));
        while let Some(r) = reports.pop() {
            let t = self
                .tel
                .build(&r, &self.core.settings.budgets_ns, self.core.stats.stalls);
            out.telemetry(&t);
        }
        c
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    /// A chunk of `steps` rows that all ask for `v` m/s along x.
    fn chunk(steps: usize, v: f32) -> Vec<f32> {
        (0..steps * 6)
            .map(|i| if i % 6 == 0 { v } else { 0.0 })
            .collect()
    }

    fn speed(c: &CycleOut) -> f32 {
        c.twist.linear.iter().map(|v| v.abs()).fold(0.0, f32::max)
    }

    /// Drives `core` at 25 ms with a fresh 0.2 m/s chunk every 50 ms from `t0` for `ms` ms;
    /// returns the last cycle and the time after it.
    fn drive(core: &mut StreamCore, slot: &ChunkSlot, t0: u64, ms: u64) -> (CycleOut, u64) {
        let steps = core.steps;
        let c = chunk(steps, 0.2);
        let mut t = t0;
        let mut last = None;
        while t < t0 + ms * MS {
            if (t - t0).is_multiple_of(50 * MS) {
                slot.write(&c, Timestamp(t), Timestamp(t));
            }
            last = Some(core.cycle(Timestamp(t), slot));
            t += 25 * MS;
        }
        (last.unwrap(), t)
    }

    #[test]
    fn after_a_stall_the_streamer_restarts_from_rest_and_refuses_plans_from_before_it() {
        let cfg = DaemonConfig::embedded_default().unwrap();
        let mut core = StreamCore::new(&cfg).unwrap();
        let slot = ChunkSlot::new(MAX_CHUNK);
        let (moving, t) = drive(&mut core, &slot, 1_000 * MS, 2_000);
        assert!(
            speed(&moving) > 0.02,
            "not moving before the stall: {moving:?}"
        );
        assert!(moving.stall.is_none() && !moving.recovering);

        // The process is stopped for 2 s. A tick that was running when it stopped hands over
        // its chunk (deadline before the stall) as it resumes.
        let stopped_at = t - 25 * MS;
        slot.write(
            &chunk(core.steps, 0.2),
            Timestamp(stopped_at),
            Timestamp(stopped_at),
        );
        let resume = stopped_at + 2_000 * MS;
        let first = core.cycle(Timestamp(resume), &slot);
        assert_eq!(
            first.stall,
            Some(Stall {
                from: Timestamp(stopped_at),
                to: Timestamp(resume)
            })
        );
        assert!(
            matches!(first.chunk, ChunkEvent::Stale(_)),
            "{:?}",
            first.chunk
        );
        assert_eq!(
            speed(&first),
            0.0,
            "the first command after the stall moves: {first:?}"
        );
        assert!(first.recovering);
        assert_eq!(core.settings().streamer.state(), ([0.0; 6], [0.0; 6]));

        // Until a tick after the stall delivers, every command is zero.
        let second = core.cycle(Timestamp(resume + 25 * MS), &slot);
        assert_eq!(speed(&second), 0.0);
        assert!(second.recovering && second.stall.is_none());

        // A fresh plan: the arm moves again, from rest (jerk-limited, so the first step is small).
        let fresh = resume + 40 * MS;
        slot.write(&chunk(core.steps, 0.2), Timestamp(fresh), Timestamp(fresh));
        let third = core.cycle(Timestamp(resume + 50 * MS), &slot);
        assert!(matches!(third.chunk, ChunkEvent::Accepted(_)));
        assert!(!third.recovering);
        assert!(speed(&third) > 0.0 && speed(&third) < speed(&moving));
        let s = core.stats();
        assert_eq!((s.stalls, s.stale_chunks), (1, 1));
        assert_eq!(s.max_gap_ns, 2_000 * MS);
    }

    #[test]
    fn teleop_cycles_ignore_the_chunk_slot_and_stop_on_a_zero_target() {
        let cfg = DaemonConfig::embedded_default().unwrap();
        let mut core = StreamCore::new(&cfg).unwrap();
        let slot = ChunkSlot::new(MAX_CHUNK);
        slot.write(&chunk(core.steps, 0.2), Timestamp(0), Timestamp(0));
        let mut t = 1_000 * MS;
        let mut last = None;
        for _ in 0..40 {
            last = Some(core.cycle_target(Timestamp(t), [0.0, 0.03, 0.0, 0.0, 0.0, 0.0]));
            t += 25 * MS;
        }
        let moving = last.unwrap();
        assert!((moving.twist.linear[1] - 0.03).abs() < 1e-6, "{moving:?}");
        assert_eq!(moving.chunk, ChunkEvent::None);
        assert_eq!(core.stats().chunks_accepted, 0);
        let mut n = 0;
        while speed(&core.cycle_target(Timestamp(t), [0.0; 6])) > 0.0 {
            t += 25 * MS;
            n += 1;
            assert!(n < 40, "not at rest after 1 s");
        }
        // A stall restarts from rest, without waiting for a plan.
        let c = core.cycle_target(Timestamp(t + 2_000 * MS), [0.0, 0.03, 0.0, 0.0, 0.0, 0.0]);
        assert!(c.stall.is_some() && !c.recovering);
        assert!(speed(&c) > 0.0 && speed(&c) < 0.03);
    }

    #[test]
    fn gaps_up_to_the_limit_are_not_stalls() {
        let cfg = DaemonConfig::embedded_default().unwrap();
        let limit = (cfg.command.stall_reset_ms * 1e6) as u64;
        let mut core = StreamCore::new(&cfg).unwrap();
        let slot = ChunkSlot::new(MAX_CHUNK);
        let (moving, t) = drive(&mut core, &slot, 1_000 * MS, 1_000);
        let late = core.cycle(Timestamp(t - 25 * MS + limit), &slot);
        assert!(late.stall.is_none() && !late.recovering);
        assert!(speed(&late) > 0.0, "{late:?} after {moving:?}");
        assert_eq!(core.stats().stalls, 0);
    }
}
