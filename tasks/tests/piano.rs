//! The piano profile (`awm_tasks::piano`) against the real RoboPianist simulator process
//! (`midi/python/sim_server.py`, the project's `.venv`) over iceoryx2: the scripted pianist fed
//! the daemon's ground-truth lookahead matches RoboPianist run in-process, the daemon's front end
//! agrees with the simulator's goal at every step, an imported actor graph drives the hands, and a
//! simulator that stalls or dies ends the episode with an error naming the step, without hanging.
//! Also the MIDI grid rule of the world model on hand-made rolls.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::{Duration, Instant};

use awm_daemon::config::workspace_root;
use awm_ipc::{IpcSettings, PIANO_ROW, services};
use awm_midi::PianoRoll;
use awm_onnx::EngineConfig;
use awm_tasks::piano::{
    Actor, EpisodeOptions, FutureSource, GroundTruthFuture, Hand, LivePartner, Lookahead, MidiIn,
    PartFilter, PianoEpisode, PianoError, PolicySpec, SimSpec, expand_future, load_parts,
    load_roll, midi_step_k, or_past_blocks, past_blocks, run_real_time, run_virtual,
};

mod piano_common;
use piano_common::{roll_of, smf};

fn python() -> PathBuf {
    let py = workspace_root().join(".venv/bin/python");
    assert!(
        py.exists(),
        "{} is missing: run scripts/setup-python (it installs robopianist and iceoryx2)",
        py.display()
    );
    py
}

fn options(tag: &str, dir: &Path, song: &str, lookahead: Lookahead) -> EpisodeOptions {
    let ipc = IpcSettings::new(
        dir.join("iceoryx2"),
        format!("tp{}_{tag}", std::process::id()),
    );
    let mut sim = SimSpec::new(&workspace_root(), song, ipc);
    sim.python = python();
    sim.step_timeout = Duration::from_secs(30);
    sim.ready_timeout = Duration::from_secs(300);
    EpisodeOptions {
        sim,
        lookahead,
        horizon: 10,
        policy: PolicySpec::Scripted,
        world_model: workspace_root().join("onnx/models/midi/midi_world_model.onnx"),
        engine: EngineConfig::default(),
        midi_in: None,
        duet: None,
    }
}

// --- a tiny Standard MIDI File: 480 ticks per quarter at 120 bpm, so one 50 ms step = 48 ticks.

#[test]
fn past_blocks_or_the_steps_of_each_block_and_end_at_the_current_step() {
    // C4 (key 39) on steps 0..4, E4 (key 43) on step 5 only, G4 (key 46) on steps 8..10.
    let roll = roll_of(&[(60, 0, 4), (64, 5, 1), (67, 8, 2)]);
    assert!(roll.is_on(5, 43) && !roll.is_on(6, 43));
    let (past, k) = (4, 2);
    let mut out = vec![7.0f32; past * 88];
    // t = 5: blocks cover steps [-2,-1], [0,1], [2,3], [4,5].
    past_blocks(&roll, 5, past, k, &mut out);
    let on = |b: usize, key: usize| out[b * 88 + key] == 1.0;
    assert!(!on(0, 39), "steps before 0 are silent");
    assert!(on(1, 39) && on(2, 39));
    assert!(!on(3, 39), "C4 ends before step 4");
    assert!(
        on(3, 43),
        "E4 sounds in step 5, the last step of the last block"
    );
    assert_eq!(out.iter().filter(|v| **v != 0.0 && **v != 1.0).count(), 0);
    assert_eq!(out.iter().filter(|v| **v == 1.0).count(), 3);
    // t = 9 with k = 1: the last block is step 9 alone.
    let mut one = vec![0f32; 2 * 88];
    past_blocks(&roll, 9, 2, 1, &mut one);
    assert!(
        one[88 + 46] == 1.0 && one[46] == 1.0,
        "G4 sounds in steps 8 and 9"
    );
    assert_eq!(one.iter().filter(|v| **v == 1.0).count(), 2);
}

#[test]
fn expand_future_maps_step_t_plus_j_to_block_j_minus_1_div_k() {
    let (future, k, h) = (3, 2, 7);
    let mut prob = vec![0f32; future * 88];
    prob[10] = 0.5; // block 0, key 10: exactly the threshold counts as on
    prob[88 + 20] = 0.49; // block 1: below
    prob[88 + 21] = 0.9;
    prob[2 * 88 + 30] = 1.0; // block 2
    let mut rows = vec![9f32; h * PIANO_ROW];
    expand_future(&prob, future, k, &mut rows);
    let on = |j: usize, key: usize| rows[(j - 1) * PIANO_ROW + key] == 1.0;
    for j in 1..=h {
        assert_eq!(on(j, 10), j <= 2, "step t+{j}");
        assert!(!on(j, 20));
        assert_eq!(on(j, 21), (3..=4).contains(&j), "step t+{j}");
        assert_eq!(on(j, 30), (5..=6).contains(&j), "step t+{j}");
        assert_eq!(rows[(j - 1) * PIANO_ROW + 88], 0.0, "no pedal prediction");
    }
    assert!(
        rows[6 * PIANO_ROW..].iter().all(|v| *v == 0.0),
        "t+7 lies past the prediction"
    );
}

#[test]
fn midi_step_must_be_a_whole_number_of_control_steps() {
    assert_eq!(midi_step_k("0.05"), Ok(1));
    assert_eq!(midi_step_k(" 0.1 "), Ok(2));
    assert_eq!(midi_step_k("0.15"), Ok(3));
    for bad in ["0.07", "0", "-0.1", "abc", "1e9"] {
        let e = midi_step_k(bad).unwrap_err();
        assert!(e.contains("awm.midi_step_s"), "{bad}: {e}");
    }
}

#[test]
fn ground_truth_rows_are_the_rolls_next_steps() {
    let roll = Arc::new(roll_of(&[(60, 0, 4), (64, 5, 1), (67, 8, 2)]));
    let mut g = GroundTruthFuture::new(Arc::clone(&roll), 4);
    let mut rows = vec![0f32; 4 * PIANO_ROW];
    g.fill(4, &mut rows).unwrap();
    // Rows are steps 5, 6, 7, 8.
    assert_eq!(rows[43], 1.0);
    assert!(rows[PIANO_ROW..3 * PIANO_ROW].iter().all(|v| *v == 0.0));
    assert_eq!(rows[3 * PIANO_ROW + 46], 1.0);
    // Past the end: silent.
    g.fill(roll.n_steps() as u64 + 3, &mut rows).unwrap();
    assert!(rows.iter().all(|v| *v == 0.0));
}

#[test]
fn a_malformed_midi_file_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("broken.mid");
    std::fs::write(&p, b"MThd\x00\x00\x00\x06garbage").unwrap();
    let e = load_roll(&p).unwrap_err();
    assert!(matches!(e, PianoError::Midi(_)), "{e}");
    assert!(e.to_string().contains("broken.mid"), "{e}");
}

// --- against the simulator process.

#[test]
fn scripted_ground_truth_through_ipc_matches_robopianist_in_process() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = options("gt", dir.path(), "twinkle", Lookahead::GroundTruth);
    // Twinkle's first note is at 14.7 s (step 293): 340 steps play its first 2.3 s of notes.
    o.sim.max_steps = Some(340);
    let r = run_virtual(&o).unwrap();
    assert_eq!(r.steps, 340);
    assert_eq!(
        r.goal_mismatches, 0,
        "the daemon's roll differs from RoboPianist's goal"
    );
    assert!(r.song_steps > 60);
    // The same prefix, RoboPianist and the policy in one Python process (no daemon, no IPC).
    let out = Command::new(python())
        .arg(workspace_root().join("midi/python/eval_piano.py"))
        .args([
            "--song",
            "twinkle",
            "--lookahead",
            "groundtruth",
            "--horizon",
            "10",
        ])
        .args(["--max-steps", "340", "--json"])
        .env("MUJOCO_GL", "disable")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_slice(out.stdout.trim_ascii()).unwrap_or_else(|e| {
            panic!(
                "eval_piano.py --json printed no JSON object ({e}); stdout:\n{}\nstderr:\n{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            )
        });
    // The same episode: equal up to the last bits of the per-step means (numpy's summation
    // order depends on memory alignment; 1 ulp was seen).
    for (ours, key) in [
        (r.f1, "f1"),
        (r.precision, "precision"),
        (r.recall, "recall"),
    ] {
        let theirs = v[key].as_f64().unwrap();
        assert!(
            (ours - theirs).abs() <= 1e-12,
            "{key}: daemon {ours} vs in-process {theirs}: {r:?} vs {v}"
        );
    }
    assert!(
        r.f1 > 0.5 && r.f1 < 1.0,
        "the scripted pianist plays Twinkle's first notes, not perfectly: {r:?}"
    );
}

#[test]
fn real_time_paces_the_steps_at_20_hz() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = options("rt", dir.path(), "twinkle", Lookahead::GroundTruth);
    o.sim.max_steps = Some(20);
    let r = run_real_time(&o).unwrap();
    assert_eq!(r.steps, 20);
    assert_eq!(r.goal_mismatches, 0);
    // 20 periods of 50 ms, minus the ones the first step's calibration overran, pass on the
    // wall clock (a lower bound only: timing is measured in benchmarks, not asserted).
    let paced = (20 - r.missed_periods.min(20)) as f64 * 0.05;
    assert!(r.wall.as_secs_f64() >= paced * 0.9, "{r:?}");
}

/// A random-weight `piano_actor` for Twinkle whose observation carries `obs_lookahead` future
/// goal rows (`export_piano_actor.py --random`).
fn export_random_actor(path: &Path, obs_lookahead: usize) {
    succeeds(
        Command::new(python())
            .arg(workspace_root().join("onnx/python/export_piano_actor.py"))
            .args(["--random", "--song", "twinkle", "--obs-lookahead"])
            .arg(obs_lookahead.to_string())
            .arg("--out")
            .arg(path)
            .env("MUJOCO_GL", "disable"),
    );
}

/// Runs `cmd` and fails the test with its stderr unless it exits 0.
fn succeeds(cmd: &mut Command) -> std::process::Output {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{cmd:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

#[test]
fn an_imported_actor_graph_drives_the_hands() {
    let dir = tempfile::tempdir().unwrap();
    let actor = dir.path().join("actor.onnx");
    export_random_actor(&actor, 1);
    let mut o = options("actor", dir.path(), "twinkle", Lookahead::None);
    o.policy = PolicySpec::Actor(actor);
    o.sim.max_steps = Some(20);
    let r = run_virtual(&o).unwrap();
    assert_eq!(r.steps, 20);
    assert!(r.f1.is_finite() && r.reward.is_finite());
    // An actor that reads 3 future goal rows: the simulator builds its observation so (the ready
    // line is checked), and the daemon's lookahead fills those rows.
    let actor3 = dir.path().join("actor3.onnx");
    export_random_actor(&actor3, 3);
    let mut o = options("actor3", dir.path(), "twinkle", Lookahead::GroundTruth);
    o.policy = PolicySpec::Actor(actor3.clone());
    o.sim.max_steps = Some(20);
    let r = run_virtual(&o).unwrap();
    assert_eq!((r.steps, r.goal_mismatches), (20, 0));
    assert_eq!(r.lookahead_ns.count, 20, "the lookahead ran each step");
    // A graph of another contract entry is refused at load, naming what it expected.
    let mut o = options("notactor", dir.path(), "twinkle", Lookahead::None);
    o.policy = PolicySpec::Actor(o.world_model.clone());
    o.sim.max_steps = Some(5);
    let e = run_virtual(&o).unwrap_err();
    assert!(matches!(e, PianoError::Onnx(_)), "{e}");
}

/// Runs Twinkle with the simulator acting out `fault`; returns the episode's error.
fn episode_with_fault(tag: &str, fault: &str, step_timeout: Duration) -> PianoError {
    let dir = tempfile::tempdir().unwrap();
    let mut o = options(tag, dir.path(), "twinkle", Lookahead::GroundTruth);
    o.sim.fault = Some(fault.into());
    o.sim.step_timeout = step_timeout;
    let e = run_virtual(&o).unwrap_err();
    assert!(
        e.to_string().contains("step "),
        "the error names the step: {e}"
    );
    e
}

#[test]
fn a_stalled_simulator_ends_the_episode_at_the_timeout() {
    let t0 = Instant::now();
    let e = episode_with_fault("stall", "stall@5", Duration::from_secs(3));
    assert!(matches!(e, PianoError::Stalled { step: 5, .. }), "{e}");
    assert!(t0.elapsed() < Duration::from_secs(280), "it must not hang");
}

#[test]
fn a_simulator_that_dies_is_reported_with_its_exit_status() {
    let e = episode_with_fault("die", "die@7", Duration::from_secs(30));
    assert!(
        matches!(&e, PianoError::Died { step: 7, status, .. } if status.contains('7')),
        "expected Died at step 7 with exit status 7, got {e}"
    );
}

#[test]
fn an_exception_in_the_simulator_is_reported_with_its_text() {
    let e = episode_with_fault("raise", "raise@3", Duration::from_secs(30));
    assert!(
        matches!(&e, PianoError::Remote { step: 3, text } if text.starts_with("fatal:")),
        "expected Remote at step 3, got {e}"
    );
}

#[test]
fn the_world_model_supplies_the_lookahead() {
    let dir = tempfile::tempdir().unwrap();
    let o = options("wm", dir.path(), "twinkle", Lookahead::WorldModel);
    assert!(
        o.world_model.exists(),
        "{} is missing (onnx/python/train_midi.py train)",
        o.world_model.display()
    );
    let mut o = o;
    o.sim.max_steps = Some(40);
    let r = run_virtual(&o).unwrap();
    assert_eq!(r.steps, 40);
    assert_eq!(r.goal_mismatches, 0);
    assert!(r.f1.is_finite());
    assert_eq!(r.lookahead_ns.count, 40, "one world-model run per step");
}

#[test]
fn a_partner_replayed_through_the_live_midi_path_is_heard_as_the_song() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = options("live", dir.path(), "twinkle", Lookahead::WorldModel);
    o.midi_in = Some(MidiIn::Replay);
    o.sim.max_steps = Some(320); // Twinkle's notes start at step 293
    let r = run_virtual(&o).unwrap();
    assert_eq!(r.steps, 320);
    assert_eq!(r.goal_mismatches, 0);
    let l = r.live.expect("the live partner's counters");
    // At step t the partner has played steps 0 … t−1.
    assert_eq!(l.roll.steps, 319);
    assert!(l.roll.events > 10, "{l:?}");
    assert_eq!(
        l.differs_from_song, 0,
        "what the live path heard is the song's roll: {l:?}"
    );
    assert_eq!((l.roll.late, l.input.dropped_full), (0, 0), "{l:?}");
    assert!(r.f1.is_finite());
}

#[test]
fn live_midi_options_are_checked_before_the_simulator_starts() {
    let dir = tempfile::tempdir().unwrap();
    let t0 = Instant::now();
    let mut o = options("liveopt", dir.path(), "twinkle", Lookahead::GroundTruth);
    o.midi_in = Some(MidiIn::Replay);
    let e = run_virtual(&o).unwrap_err();
    assert!(e.to_string().contains("worldmodel"), "{e}");
    o.lookahead = Lookahead::WorldModel;
    o.midi_in = Some(MidiIn::Port("awm-no-such-keyboard".into()));
    let e = run_virtual(&o).unwrap_err();
    assert!(e.to_string().contains("--real-time"), "{e}");
    let e = run_real_time(&o).unwrap_err();
    let text = e.to_string();
    assert!(
        text.contains("/dev/snd/seq") || text.contains("awm-no-such-keyboard"),
        "{text}"
    );
    assert!(
        "port:".parse::<MidiIn>().is_err() && "keyboard".parse::<MidiIn>().is_err(),
        "bad --midi-in values are refused"
    );
    assert_eq!(
        "port:KB 1".parse::<MidiIn>(),
        Ok(MidiIn::Port("KB 1".into()))
    );
    // No simulator was started for any of these (it takes seconds to become ready).
    assert!(t0.elapsed() < Duration::from_secs(5), "{:?}", t0.elapsed());
}

#[test]
fn a_real_time_replay_sends_every_message_from_its_thread() {
    let dir = tempfile::tempdir().unwrap();
    let notes = [(60, 0, 2), (64, 1, 3), (60, 4, 2)];
    let path = dir.path().join("three.mid");
    std::fs::write(&path, smf(&notes)).unwrap();
    let roll = roll_of(&notes);
    let mut p = LivePartner::new(MidiIn::Replay, &path, true).unwrap();
    p.hear_until(0, &roll).unwrap(); // starts the keyboard thread: its time zero is now
    let deadline = Instant::now() + Duration::from_secs(60);
    while p.report().input.received < 6 {
        assert!(Instant::now() < deadline, "{:?}", p.report());
        std::thread::sleep(Duration::from_millis(10));
    }
    p.hear_until(roll.n_steps() as u64 + 2, &roll).unwrap();
    let r = p.report();
    assert_eq!((r.input.queued, r.roll.events), (6, 6), "{r:?}");
    // Which step a message lands in depends on the wall clock; which keys sounded does not.
    let heard: std::collections::BTreeSet<usize> = (0..p.roll().steps())
        .flat_map(|t| {
            let v = p.roll().velocities(t).unwrap().to_vec();
            (0..88).filter(move |&k| v[k] > 0)
        })
        .collect();
    assert_eq!(heard, [39, 43].into_iter().collect(), "C4 and E4");
}

#[test]
fn each_step_publishes_its_telemetry_on_the_daemons_service() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = options("tele", dir.path(), "twinkle", Lookahead::GroundTruth);
    o.sim.max_steps = Some(30);
    let node = awm_ipc::AwmNode::open(&o.sim.ipc, "test-telemetry").unwrap();
    let sub = services::subscriber(&services::telemetry(&node).unwrap()).unwrap();
    let run = std::thread::spawn(move || run_virtual(&o));
    let mut got = Vec::new();
    loop {
        let done = run.is_finished();
        while let Some(t) = services::receive(&sub).unwrap() {
            got.push(t);
        }
        if done {
            break;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let r = run.join().unwrap().unwrap();
    assert_eq!(r.steps, 30);
    // The subscriber keeps the newest 16 when it falls behind; the last step is always there.
    assert_eq!(
        got.last().map(|t| t.tick),
        Some(29),
        "{} received",
        got.len()
    );
    assert!(got.windows(2).all(|w| w[0].tick < w[1].tick));
    for t in &got {
        assert_eq!(t.period_ns, 50_000_000);
        let names = awm_ipc::TELEMETRY_STAGE_NAMES;
        let stage = |n: &str| t.stage_ns[names.iter().position(|&x| x == n).unwrap()];
        assert!(stage("infer") > 0 && stage("publish") > 0, "{t:?}");
        assert_eq!((stage("audio"), stage("vision")), (0, 0), "{t:?}");
    }
}

/// `awm eval piano --json` run as a user runs it; the one JSON object it prints.
fn eval_piano_json(args: &[&str]) -> serde_json::Value {
    let out = succeeds(
        Command::new(env!("CARGO_BIN_EXE_awm"))
            .args(["eval", "piano", "--song", "twinkle", "--json"])
            .args(args)
            .env("MUJOCO_GL", "disable"),
    );
    serde_json::from_slice(out.stdout.trim_ascii()).unwrap_or_else(|e| {
        panic!(
            "awm eval piano {args:?} printed no single JSON object ({e}):\n{}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

#[test]
fn lookahead_all_runs_the_three_sources_in_one_deterministic_run() {
    // Twinkle's notes start at step 293: 310 steps hold its first notes.
    let all = eval_piano_json(&["--lookahead", "all", "--max-steps", "310"]);
    assert_eq!(all["lookahead"], "all", "{all}");
    let runs = &all["runs"];
    for (name, horizon) in [("groundtruth", 20), ("worldmodel", 20), ("none", 0)] {
        let r = &runs[name];
        assert_eq!(r["lookahead"], name, "{all}");
        assert_eq!(r["steps"], 310, "{name}: {r}");
        assert_eq!(r["horizon"], horizon, "{name}: {r}");
        assert_eq!(r["goal_mismatches"], 0, "{name}: {r}");
        assert_eq!(all["f1"][name], r["f1"], "the summary is the run's own F1");
    }
    let f1 = |k: &str| all["f1"][k].as_f64().unwrap();
    let (g, w, n) = (f1("groundtruth"), f1("worldmodel"), f1("none"));
    if g != n {
        let closed = all["gap_closed"].as_f64().unwrap();
        assert!(((w - n) / (g - n) - closed).abs() < 1e-12, "{all}");
    } else {
        assert!(all["gap_closed"].is_null(), "{all}");
    }
    // The same seed and prefix run alone gives the same numbers, to the bit.
    let none = eval_piano_json(&["--lookahead", "none", "--max-steps", "310"]);
    for k in ["f1", "precision", "recall", "reward"] {
        assert_eq!(
            none[k], runs["none"][k],
            "{k}: alone {none} vs in all {all}"
        );
    }
    // A bad value names the choices.
    let out = Command::new(env!("CARGO_BIN_EXE_awm"))
        .args(["eval", "piano", "--song", "twinkle", "--lookahead", "some"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("groundtruth") && e.contains("all"), "{e}");
}

/// A `piano_actor` graph whose action 0 is the sum of its goal's row 0 and action 1 the sum of
/// its future goal rows (times 0.01, through tanh), written by export_actor.
fn probe_actor(path: &Path, goal_rows: usize) {
    let code = format!(
        "import sys, torch\n\
         sys.path.insert(0, 'onnx/python')\n\
         from pathlib import Path\n\
         from export_piano_actor import export_actor\n\
         G = {goal_rows} * 89\n\
         layout = [['fingering', 10], ['goal', G], ['lh_shadow_hand/joints_pos', 26], \
                   ['piano/state', 88], ['piano/sustain_state', 1], ['rh_shadow_hand/joints_pos', 26]]\n\
         class M(torch.nn.Module):\n\
         \x20   def forward(self, o):\n\
         \x20       g = o[:, 10:10 + G]\n\
         \x20       a = g[:, :89].sum(-1, keepdim=True) * 0.01\n\
         \x20       b = g[:, 89:].sum(-1, keepdim=True) * 0.01\n\
         \x20       return torch.tanh(torch.cat([a, b, o[:, :43] * 0], dim=-1))\n\
         export_actor(M(), layout, Path(sys.argv[1]), trained=False, model_config='probe')\n"
    );
    succeeds(
        Command::new(python())
            .current_dir(workspace_root())
            .args(["-c", &code])
            .arg(path),
    );
}

#[test]
fn the_actor_reads_the_daemons_lookahead_in_its_future_goal_rows() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("probe.onnx");
    probe_actor(&path, 4);
    let mut actor = Actor::open(&path, &EngineConfig::default()).unwrap();
    assert_eq!(actor.obs_lookahead(), 3);
    let d_o = 10 + 4 * PIANO_ROW + 26 + 88 + 1 + 26;
    let obs = vec![1.0f32; d_o]; // the simulator's goal: every cell on, row 0 and the future
    let mut future = vec![0.0f32; 3 * PIANO_ROW];
    for i in [3, 100, 200, 201, 266] {
        future[i] = 1.0;
    }
    let mut action = [0.0f32; 48];
    actor
        .act_with_future(0, &obs, &future, &mut action)
        .unwrap();
    assert!(
        (action[0] - 0.89f32.tanh()).abs() < 1e-6,
        "row 0 stays the simulator's: {action:?}"
    );
    assert!(
        (action[1] - 0.05f32.tanh()).abs() < 1e-6,
        "rows 1..3 are the daemon's: {action:?}"
    );
    // No lookahead (an empty future): the future rows are zero, not the simulator's.
    actor.act_with_future(1, &obs, &[], &mut action).unwrap();
    assert_eq!(action[1], 0.0, "{action:?}");
    assert!((action[0] - 0.89f32.tanh()).abs() < 1e-6);
    // A goal that is not whole rows is refused, naming it.
    let bad = dir.path().join("bad.onnx");
    probe_actor(&bad, 2);
    let bytes = std::fs::read(&bad).unwrap();
    let badp = dir.path().join("bad2.onnx");
    // Same length, so the protobuf framing holds; only the layout's goal size changes.
    let mut raw = bytes.clone();
    let pat: &[u8] = b"[\"goal\", 178]";
    let at = bytes.windows(pat.len()).position(|w| w == pat).unwrap() + "[\"goal\", ".len();
    raw[at..at + 3].copy_from_slice(b"177");
    std::fs::write(&badp, &raw).unwrap();
    let e = Actor::open(&badp, &EngineConfig::default()).unwrap_err();
    assert!(e.to_string().contains("goal has 177 values"), "{e}");
}

#[test]
fn the_part_filter_gives_each_predicted_key_to_the_nearer_part() {
    // The robot plays the left hand around C3 (key 27); its partner the right hand around
    // C5 (key 51): their rolls are what each part has played so far.
    let own = roll_of(&[(48, 0, 4), (50, 4, 4)]); // C3, D3
    let partner = roll_of(&[(72, 0, 8)]); // C5
    let mut f = PartFilter::new(Hand::Left);
    // The priors alone: C3 (27) and C5 (51); the boundary is key 39 (C4), which goes to the robot.
    assert!(f.is_own(39) && !f.is_own(40) && f.is_own(0) && !f.is_own(87));
    f.hear(&own, &partner, 7, 7);
    let (o, p) = f.means();
    assert!(
        (o - (27.0 + 4.0 * 27.0 + 4.0 * 29.0) / 9.0).abs() < 1e-9,
        "{o}"
    );
    assert!((p - 51.0).abs() < 1e-9, "{p}");
    // Counting again up to the same steps changes nothing.
    f.hear(&own, &partner, 7, 7);
    assert_eq!(f.means(), (o, p));
    let mut rows = vec![0f32; 2 * PIANO_ROW];
    for k in [20, 39, 40, 60] {
        rows[k] = 1.0;
        rows[PIANO_ROW + k] = 1.0;
    }
    rows[88] = 1.0; // the pedal column is not a key: left alone
    f.keep_own(&mut rows);
    let on: Vec<usize> = (0..88).filter(|&k| rows[k] == 1.0).collect();
    assert_eq!(on, [20, 39], "the boundary is (27.9 + 51) / 2 = 39.4");
    assert_eq!(rows[PIANO_ROW + 40], 0.0);
    assert_eq!(rows[88], 1.0);
    // The robot on the right hand: the mirror image.
    let mut r = PartFilter::new(Hand::Right);
    r.hear(&partner, &own, 7, 7);
    assert!(r.is_own(60) && !r.is_own(20));
}

#[test]
fn or_past_blocks_adds_the_robots_own_part_to_the_partners() {
    let partner = roll_of(&[(72, 0, 2)]);
    let own = roll_of(&[(48, 2, 2)]);
    let mut out = vec![0f32; 2 * 88];
    past_blocks(&partner, 3, 2, 2, &mut out);
    or_past_blocks(&own, 3, 2, 2, &mut out);
    let on: Vec<(usize, usize)> = (0..2)
        .flat_map(|b| (0..88).map(move |k| (b, k)))
        .filter(|&(b, k)| out[b * 88 + k] == 1.0)
        .collect();
    assert_eq!(on, [(0, 51), (1, 27)]);
}

#[test]
fn load_parts_refuses_a_fingering_that_does_not_fit_or_leaves_a_hand_empty() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("two.mid");
    std::fs::write(&path, smf(&[(60, 0, 2), (48, 0, 2)])).unwrap();
    let (own, partner) = load_parts(&path, &[1, 7], Hand::Left).unwrap();
    assert_eq!(own.notes.len(), 1);
    assert_eq!(partner.notes.len(), 1);
    assert_ne!(own.notes[0].pitch, partner.notes[0].pitch);
    let e = load_parts(&path, &[1], Hand::Left).unwrap_err().to_string();
    assert!(e.contains("1 fingers for the 2 notes"), "{e}");
    let e = load_parts(&path, &[1, 2], Hand::Left)
        .unwrap_err()
        .to_string();
    assert!(e.contains("needs notes in both hands"), "{e}");
}

#[test]
fn the_duet_plays_the_robots_hand_and_hears_the_partners_through_the_live_path() {
    let dir = tempfile::tempdir().unwrap();
    let mut o = options("duet", dir.path(), "twinkle", Lookahead::WorldModel);
    o.duet = Some(Hand::Left);
    // The file's music starts at 14.7 s (step 294); 400 steps hear both hands' first bars.
    o.sim.max_steps = Some(400);
    let ep = PianoEpisode::prepare(&o).unwrap();
    let ready = ep.ready().clone();
    assert_eq!(ready.part, "left");
    assert_eq!(ready.fingering.len(), 34, "Twinkle's 34 notes, both hands");
    let (own, partner) = load_parts(&ready.midi, &ready.fingering, Hand::Left).unwrap();
    assert_eq!((own.notes.len(), partner.notes.len()), (15, 19));
    assert!(own.notes.iter().all(|n| n.finger >= 5));
    // The daemon's roll is the robot's part: its keys are the left hand's, none of the right's.
    let keys = |roll: &PianoRoll| -> std::collections::BTreeSet<usize> {
        (0..roll.n_steps())
            .flat_map(|t| (0..88).filter(move |&k| roll.is_on(t, k)))
            .collect()
    };
    let own_keys: std::collections::BTreeSet<usize> = own
        .notes
        .iter()
        .map(|n| usize::from(n.pitch) - 21)
        .collect();
    assert_eq!(keys(ep.roll()), own_keys);
    assert_eq!(
        ep.roll().n_steps(),
        451,
        "the part keeps the whole song's length"
    );
    let r = ep
        .run(awm_rt::period::VirtualClock::new(awm_core::Timestamp(
            1_000_000_000,
        )))
        .unwrap();
    assert_eq!(r.steps, 400);
    assert_eq!(
        r.goal_mismatches, 0,
        "the simulator's goals are the robot's part, step for step"
    );
    let live = r.live.expect("the partner is heard through the live path");
    assert_eq!(live.input.received, live.roll.events);
    // The partner's notes up to step 400 (20 s): each one's note-on and note-off, and the
    // pedal's changes, all of it heard and none late.
    let heard_notes = partner.notes.iter().filter(|n| n.end < 19.9).count() as u64;
    assert!(heard_notes >= 10, "{heard_notes}");
    assert!(
        live.roll.events >= 2 * heard_notes && live.roll.late == 0,
        "{live:?}"
    );
    assert_eq!(
        live.differs_from_song, 0,
        "what was heard is the partner's part alone, step for step"
    );
}
