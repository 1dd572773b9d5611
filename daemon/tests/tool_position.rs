//! A policy that reads the tool position (the contract's optional `policy_obs` input): the tick
//! feeds it the newest arm state, and skips (no chunk, the arm decays to zero) when there is
//! none fresh enough (`control.arm_state_max_age_ms`). Virtual time, tract, the realtime bundle
//! with its `policy_obs` replaced by a graph that declares `tool_position`.

use awm_core::Timestamp;
use awm_daemon::config::DaemonConfig;
use awm_daemon::tick::TickOutcome;
use awm_daemon::virtual_time::{
    DefaultWorld, VirtualOptions, VirtualReport, VirtualRunner, World, WorldWrapper,
};
use awm_ipc::ArmState;

mod common;

/// The default world whose arm reports its state only before `until` (`None`: always).
struct ArmUntil {
    inner: DefaultWorld,
    until: Option<Timestamp>,
    last: Option<Timestamp>,
}

impl WorldWrapper for ArmUntil {
    type Inner = DefaultWorld;
    fn wrapped(&self) -> &DefaultWorld {
        &self.inner
    }
    fn wrapped_mut(&mut self) -> &mut DefaultWorld {
        &mut self.inner
    }
    fn arm_state(&mut self, t: Timestamp) -> Option<ArmState> {
        let s = self.inner.arm_state(t);
        if self.until.is_some_and(|u| t >= u) {
            return None;
        }
        self.last = Some(t);
        s
    }
}

fn run(
    runner: &mut VirtualRunner,
    cfg: &DaemonConfig,
    until: Option<Timestamp>,
) -> (VirtualReport, Option<Timestamp>) {
    let mut w = ArmUntil {
        inner: DefaultWorld::from_config(cfg).unwrap(),
        until,
        last: None,
    };
    let r = runner.run(&mut w, &VirtualOptions::ticks(48)).unwrap();
    (r, w.last)
}

#[test]
fn the_tick_feeds_the_newest_arm_state_and_skips_without_a_fresh_one() {
    let (_dir, cfg) = common::tool_bundle("tract");
    let mut runner = VirtualRunner::new(&cfg).unwrap();
    assert!(runner.config().pipeline.model_dir.exists());

    // Arm state every streamer cycle: every tick after the window fills gives a chunk.
    let (always, _) = run(&mut runner, &cfg, None);
    let full: Vec<_> = always
        .ticks
        .iter()
        .filter(|t| t.outcome != TickOutcome::Filling)
        .collect();
    assert!(full.len() >= 10, "{} ticks past the window", full.len());
    assert!(
        full.iter().all(|t| t.outcome == TickOutcome::Chunk),
        "{full:?}"
    );

    // None at all: every such tick is skipped, no chunk reaches the streamer, the arm is still.
    let (never, _) = run(&mut runner, &cfg, Some(Timestamp(0)));
    for (a, b) in always.ticks.iter().zip(&never.ticks) {
        let want = if a.outcome == TickOutcome::Filling {
            TickOutcome::Filling
        } else {
            TickOutcome::StaleArm
        };
        assert_eq!(b.outcome, want, "tick {}", b.index);
    }
    assert!(never.cycles.iter().all(|c| c.chunk_deadline.is_none()));
    assert!(
        never
            .commands
            .iter()
            .all(|c| c.linear.iter().chain(&c.angular).all(|v| *v == 0.0)),
        "a skipped tick commands nothing"
    );

    // Arm states stop mid-run: chunks while the newest is at most 100 ms old, then skips.
    let first_full = full[0].deadline;
    let stop = first_full.add_nanos(300_000_000);
    let (cut, last) = run(&mut runner, &cfg, Some(stop));
    let last = last.unwrap();
    let mut chunks_after = 0;
    for t in cut
        .ticks
        .iter()
        .filter(|t| t.outcome != TickOutcome::Filling)
    {
        let fresh = t.deadline.since(last) <= 100_000_000;
        let want = if fresh {
            TickOutcome::Chunk
        } else {
            TickOutcome::StaleArm
        };
        assert_eq!(
            t.outcome, want,
            "tick at {:?}, last arm state {last:?}",
            t.deadline
        );
        chunks_after += usize::from(fresh && t.deadline > last);
    }
    assert!(
        chunks_after >= 2,
        "ticks within the age limit after the last state: {chunks_after}"
    );
    assert!(cut.ticks.iter().any(|t| t.outcome == TickOutcome::StaleArm));
}
