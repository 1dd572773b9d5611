//! Non-finite microphone samples through the daemon's own chain and tick, in virtual time: the
//! default world (the bundled WAV as the microphone, the synthetic camera) with a burst of NaN
//! and ±Inf samples injected into the audio at 2.0 s. The front end counts them and marks the
//! frames within their reach bad; every tick whose window holds such a frame skips as
//! `BadAudio` (no policy run, no chunk) until the window has slid past them, and the chunks
//! come back afterwards. Before the fix the NaNs silently became frames at the log floor and
//! every one of these ticks ran the policy on them.

use awm_core::Timestamp;
use awm_daemon::config::DaemonConfig;
use awm_daemon::tick::TickOutcome;
use awm_daemon::virtual_time::{
    DefaultWorld, VirtualOptions, VirtualRunner, World, WorldError, WorldWrapper,
};

/// The default world with samples `[from, to)` replaced by NaN / +Inf / -Inf.
struct NanWorld {
    inner: DefaultWorld,
    from: u64,
    to: u64,
}

impl WorldWrapper for NanWorld {
    type Inner = DefaultWorld;
    fn wrapped(&self) -> &DefaultWorld {
        &self.inner
    }
    fn wrapped_mut(&mut self) -> &mut DefaultWorld {
        &mut self.inner
    }
    fn audio(&mut self, first: u64, out: &mut [f32]) -> Result<(), WorldError> {
        self.inner.audio(first, out)?;
        for (i, x) in out.iter_mut().enumerate() {
            let n = first + i as u64;
            if (self.from..self.to).contains(&n) {
                *x = match n % 3 {
                    0 => f32::NAN,
                    1 => f32::INFINITY,
                    _ => f32::NEG_INFINITY,
                };
            }
        }
        Ok(())
    }
}

#[test]
fn a_window_holding_nan_samples_never_reaches_the_policy() {
    let cfg = DaemonConfig::embedded_default().unwrap();
    let inner = DefaultWorld::from_config(&cfg).unwrap();
    let rate = u64::from(inner.audio_rate());
    // 5 ms of non-finite samples at 2.0 s.
    let (from, to) = (2 * rate, 2 * rate + rate / 200);
    let mut world = NanWorld { inner, from, to };
    let mut runner = VirtualRunner::new(&cfg).unwrap();
    // 4.5 s: filling, clean, the NaN window, clean again.
    let report = runner.run(&mut world, &VirtualOptions::ticks(90)).unwrap();
    let s = |t: Timestamp| t.0 as f64 * 1e-9;
    let window_s = 128.0 * 0.010;
    let nan_s = from as f64 / rate as f64;
    let nan_end_s = to as f64 / rate as f64;
    let mut bad = 0;
    for t in &report.ticks {
        let d = s(t.deadline);
        // A tick whose 1.28 s window certainly holds a frame of the burst (a frame's 25 ms reach
        // and the front end's margin only widen the bad span).
        if d > nan_end_s + 0.05 && d < nan_s + window_s {
            assert_eq!(
                t.outcome,
                TickOutcome::BadAudio,
                "tick at {d:.3} s: its window holds the NaN burst at {nan_s:.3} s"
            );
        }
        if t.outcome == TickOutcome::BadAudio {
            bad += 1;
            // Never far outside the burst's reach.
            assert!(
                d > nan_s && d < nan_end_s + window_s + 0.2,
                "tick at {d:.3} s skipped as BadAudio, away from the burst"
            );
        }
        // Nothing else stops a tick here: the camera is fresh and the audio never stale.
        assert!(
            matches!(
                t.outcome,
                TickOutcome::Chunk | TickOutcome::Filling | TickOutcome::BadAudio
            ),
            "tick at {d:.3} s: {:?}",
            t.outcome
        );
    }
    assert!(bad >= 20, "{bad} BadAudio ticks");
    // The telemetry says so: each such tick's outcome, and the running count.
    let slot = awm_ipc::TELEMETRY_SKIP_NAMES
        .iter()
        .position(|n| *n == "bad_audio")
        .unwrap();
    let tel = &report.telemetry;
    assert_eq!(
        tel.iter()
            .filter(|t| t.outcome as usize == slot + 1)
            .count(),
        bad,
        "telemetry outcomes"
    );
    assert_eq!(
        tel.last().unwrap().skips[slot] as usize,
        bad,
        "telemetry count"
    );
    let chunks_before = report
        .ticks
        .iter()
        .filter(|t| t.outcome == TickOutcome::Chunk && s(t.deadline) < nan_s)
        .count();
    let chunks_after = report
        .ticks
        .iter()
        .filter(|t| t.outcome == TickOutcome::Chunk && s(t.deadline) > nan_end_s + window_s)
        .count();
    assert!(
        chunks_before > 5 && chunks_after > 5,
        "chunks before the burst: {chunks_before}, after it: {chunks_after}"
    );
    // The commands stay finite throughout.
    assert!(
        report
            .commands
            .iter()
            .all(|c| c.linear.iter().chain(&c.angular).all(|v| v.is_finite()))
    );
}
