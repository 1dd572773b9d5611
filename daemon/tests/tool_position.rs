//! A policy that reads the tool position (the contract's optional `policy_obs` input): the tick
//! feeds it the newest arm state, and skips (no chunk, the arm decays to zero) when there is
//! none fresh enough (`control.arm_state_max_age_ms`). Virtual time, tract, the realtime bundle
//! with its `policy_obs` replaced by a graph that declares `tool_position`.

use std::path::Path;
use std::time::Duration;

use awm_core::Timestamp;
use awm_daemon::config::{DaemonConfig, EMBEDDED_DEFAULT, workspace_root};
use awm_daemon::sim::{
    DefaultWorld, VirtualOptions, VirtualReport, VirtualRunner, World, WorldError,
};
use awm_daemon::tick::TickOutcome;
use awm_ipc::{ArmState, TwistCommand};
use awm_onnx::proto::build::{Attr, Graph, fixed};

const F32: i32 = 1;

/// policy_obs at the bundle's dims: `obs_cond = image_features + Σ tool_position` (D_img =
/// D_obs in the realtime configuration).
fn policy_obs_tool(dims: &serde_json::Value) -> Graph {
    let d = |k: &str| dims[k].as_i64().unwrap();
    assert_eq!(d("D_img"), d("D_obs"));
    let mut g = Graph::new(13);
    g.input("current_latents", F32, &fixed(&[1, d("L_in"), d("C")]))
        .input("future_latents", F32, &fixed(&[1, d("L_out"), d("C")]))
        .input("image_features", F32, &fixed(&[1, d("D_img")]))
        .input("tool_position", F32, &fixed(&[1, 3]))
        .output("obs_cond", F32, &fixed(&[1, d("D_obs")]))
        .init_i64("axes", &[1], &[1])
        .node(
            "ReduceSum",
            &["tool_position", "axes"],
            &["s"],
            &[("keepdims", Attr::Int(1))],
        )
        .node("Add", &["image_features", "s"], &["obs_cond"], &[]);
    g.meta("awm.contract_version", "1")
        .meta("awm.graph", "policy_obs")
        .meta("awm.model_config", "realtime")
        .meta("awm.trained", "false")
        .meta("awm.dims", &dims.to_string());
    g
}

/// The realtime bundle with the tool-position policy_obs, and a config that runs it.
fn setup() -> (tempfile::TempDir, DaemonConfig) {
    let root = workspace_root();
    let src = root.join("onnx/models/realtime");
    let dir = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(&src).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "onnx") {
            std::fs::copy(&p, dir.path().join(p.file_name().unwrap())).unwrap();
        }
    }
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("manifest.json")).unwrap()).unwrap();
    std::fs::write(
        dir.path().join("policy_obs.onnx"),
        policy_obs_tool(&manifest["dims"]).to_bytes(),
    )
    .unwrap();
    let text = EMBEDDED_DEFAULT.replace(
        "model_dir = \"onnx/models/realtime\"",
        &format!("model_dir = \"{}\"", dir.path().display()),
    );
    assert_ne!(text, EMBEDDED_DEFAULT);
    let cfg = DaemonConfig::parse(&text, Path::new("tool.toml"), &root).unwrap();
    assert_eq!(cfg.control.arm_state_max_age_ms, 100);
    (dir, cfg)
}

/// The default world whose arm reports its state only before `until` (`None`: always).
struct ArmUntil {
    inner: DefaultWorld,
    until: Option<Timestamp>,
    last: Option<Timestamp>,
}

impl World for ArmUntil {
    fn audio_rate(&self) -> u32 {
        self.inner.audio_rate()
    }
    fn audio(&mut self, first: u64, out: &mut [f32]) -> Result<(), WorldError> {
        self.inner.audio(first, out)
    }
    fn camera_size(&self) -> (u32, u32) {
        self.inner.camera_size()
    }
    fn camera_period(&self) -> Duration {
        self.inner.camera_period()
    }
    fn camera(&mut self, index: u64, t: Timestamp, rgb: &mut [u8]) -> Result<(), WorldError> {
        self.inner.camera(index, t, rgb)
    }
    fn arm_state(&mut self, t: Timestamp) -> Option<ArmState> {
        let s = self.inner.arm_state(t);
        if self.until.is_some_and(|u| t >= u) {
            return None;
        }
        self.last = Some(t);
        s
    }
    fn command(&mut self, cmd: &TwistCommand) {
        self.inner.command(cmd)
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
    let (_dir, cfg) = setup();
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
