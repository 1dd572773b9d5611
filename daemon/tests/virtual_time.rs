//! Virtual-time mode (`awm_daemon::virtual_time`, `awmd --virtual-time`): the same loop on a virtual
//! clock with the bundled default configuration (WAV microphone, synthetic camera, bundled
//! models on tract, kinematic arm).
//!
//! * the same configuration and seed give the same commands bit for bit (a reused runner, a
//!   freshly loaded one, one that runs the audio decoder, and two `awmd --virtual-time`
//!   processes); another seed does not;
//! * virtual time: tick deadlines advance by exactly one period, streamer cycles by exactly
//!   one streamer period, in lock step;
//! * an overrun injected through the world (a tick taking 300 ms of virtual time): missed
//!   deadlines counted, and the streamer holds the previous chunk or decays, per config;
//! * the streamer side's cycle allocates nothing.
//!
//! Nothing here asserts wall-clock timing.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, OnceLock};
use std::time::Duration;

use awm_core::Timestamp;
use awm_core::alloc_count::{CountingAlloc, count};
use awm_daemon::config::{DaemonConfig, EMBEDDED_DEFAULT, OverrunPolicy, workspace_root};
use awm_daemon::stream::{ChunkSlot, MAX_CHUNK, Outputs, StreamSettings, StreamSide};
use awm_daemon::tick::{TickOutcome, TickReport};
use awm_daemon::virtual_time::{
    DefaultWorld, RecordFormat, VirtualOptions, VirtualReport, VirtualRunner, World, run_virtual,
    write_commands,
};
use awm_ipc::{Telemetry, TwistCommand};
use awm_rt::rtlog;

mod common;

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

const AWMD: &str = env!("CARGO_BIN_EXE_awmd");
/// Ticks per run: the window fills after ~27 ticks (1.28 s + one frame), then ~13 model ticks.
const TICKS: u64 = 40;
const P: u64 = 50_000_000;
const SP: u64 = 25_000_000;

fn config() -> DaemonConfig {
    DaemonConfig::embedded_default().unwrap()
}

/// The embedded default with `policy` and the shipped calibration's velocity limits raised
/// to the streamer's own defaults (0.25 m/s, 0.8 rad/s): the bundled random-weight policy's
/// targets then stay below the clamp while they decay, so the policies' difference shows (at
/// the stop-budget limits both sit at the clamp for the whole overrun).
fn config_with(policy: OverrunPolicy) -> DaemonConfig {
    static CALIB: OnceLock<PathBuf> = OnceLock::new();
    let calib = CALIB.get_or_init(|| {
        let shipped =
            std::fs::read_to_string(workspace_root().join("calib/arm/kinova_gen3.toml")).unwrap();
        let line = shipped
            .lines()
            .find(|l| l.starts_with("max_velocity"))
            .expect("max_velocity in the shipped calibration");
        let text = shipped.replace(line, "max_velocity = [0.25, 0.25, 0.25, 0.8, 0.8, 0.8]");
        let dir = std::env::temp_dir().join(format!("awm-vt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("arm.toml");
        std::fs::write(&p, text).unwrap();
        p
    });
    let name = match policy {
        OverrunPolicy::HoldLast => "hold_last",
        OverrunPolicy::Decay => "decay",
    };
    let text = EMBEDDED_DEFAULT
        .replace(
            "on_overrun = \"decay\"",
            &format!("on_overrun = \"{name}\""),
        )
        .replace(
            "calib = \"calib/arm/kinova_gen3.toml\"",
            &format!("calib = \"{}\"", calib.display()),
        );
    assert!(text.contains(&calib.display().to_string()));
    let c = DaemonConfig::parse(&text, Path::new("test.toml"), &workspace_root()).unwrap();
    assert_eq!(c.command.on_overrun, policy);
    c
}

/// One runner (one model load) shared by the tests, one run at a time.
fn runner() -> std::sync::MutexGuard<'static, VirtualRunner> {
    static R: OnceLock<Mutex<VirtualRunner>> = OnceLock::new();
    R.get_or_init(|| Mutex::new(VirtualRunner::new(&config()).unwrap()))
        .lock()
        .unwrap_or_else(|e| e.into_inner())
}

fn run(runner: &mut VirtualRunner, world: &mut impl World, seed: Option<u64>) -> VirtualReport {
    let opts = VirtualOptions {
        seed,
        ..VirtualOptions::ticks(TICKS)
    };
    runner.run(world, &opts).unwrap()
}

fn bits(cmds: &[TwistCommand]) -> Vec<(u64, u64, [u64; 6])> {
    cmds.iter()
        .map(|c| {
            let mut v = [0u64; 6];
            for (o, x) in v.iter_mut().zip(c.linear.iter().chain(&c.angular)) {
                *o = x.to_bits();
            }
            (c.header.sequence, c.header.timestamp_ns, v)
        })
        .collect()
}

fn norm(c: &TwistCommand) -> f64 {
    c.linear
        .iter()
        .chain(&c.angular)
        .map(|x| x * x)
        .sum::<f64>()
        .sqrt()
}

#[test]
fn same_config_and_seed_give_the_same_commands_bit_for_bit() {
    let cfg = config();
    let (a, b, c) = {
        let mut r = runner();
        let a = run(&mut r, &mut DefaultWorld::from_config(&cfg).unwrap(), None);
        let b = run(&mut r, &mut DefaultWorld::from_config(&cfg).unwrap(), None);
        let c = run(
            &mut r,
            &mut DefaultWorld::from_config(&cfg).unwrap(),
            Some(1),
        );
        (a, b, c)
    };
    let ok = a.count(TickOutcome::Chunk);
    assert!(ok >= 5, "only {ok} model ticks in {TICKS}: {:?}", a.ticks);
    let moving = a.commands.iter().filter(|c| norm(c) > 0.0).count();
    assert!(moving > 0, "every command is zero: nothing to compare");
    assert_eq!(a.seed, 0);
    assert_eq!(
        bits(&a.commands),
        bits(&b.commands),
        "reused runner, same seed"
    );
    assert_eq!(a.ticks, b.ticks);
    assert_eq!(a.cycles, b.cycles);
    assert_eq!(c.seed, 1);
    assert_eq!(a.ticks.len(), c.ticks.len());
    assert_ne!(
        bits(&a.commands),
        bits(&c.commands),
        "seed 1 gave the commands of seed 0"
    );

    // A freshly loaded pipeline gives the same as the reused one.
    let fresh_commands = |cfg: &DaemonConfig| {
        let r = run_virtual(
            cfg,
            &mut DefaultWorld::from_config(cfg).unwrap(),
            &VirtualOptions::ticks(TICKS),
        )
        .unwrap();
        bits(&r.commands)
    };
    assert_eq!(
        bits(&a.commands),
        fresh_commands(&cfg),
        "fresh load, same seed"
    );

    // The shipped configuration skips the audio decoder; running it changes no command (the
    // policy reads the latents, not the decoded spectrogram).
    assert!(!cfg.pipeline.decode_prediction);
    let text = EMBEDDED_DEFAULT.replace("decode_prediction = false", "decode_prediction = true");
    let decoding = DaemonConfig::parse(&text, Path::new("test.toml"), &workspace_root()).unwrap();
    assert!(decoding.pipeline.decode_prediction);
    assert_eq!(
        bits(&a.commands),
        fresh_commands(&decoding),
        "the decoder on, same seed"
    );
    eprintln!(
        "{} commands ({moving} non-zero), {ok} model ticks, wall {:?} per run",
        a.commands.len(),
        a.wall
    );
}

#[test]
fn virtual_time_advances_one_period_per_tick_and_one_streamer_period_per_cycle() {
    let cfg = config();
    let start = Timestamp(1_000_000_000_123);
    let r = {
        let mut r = runner();
        r.run(
            &mut DefaultWorld::from_config(&cfg).unwrap(),
            &VirtualOptions {
                ticks: TICKS,
                seed: None,
                start,
            },
        )
        .unwrap()
    };
    assert_eq!(r.ticks.len() as u64, TICKS);
    assert_eq!(r.missed, 0);
    for (k, t) in r.ticks.iter().enumerate() {
        let k = k as u64 + 1;
        assert_eq!(t.index, k);
        assert_eq!(t.deadline, start.add_nanos(k * P), "tick {k}");
        assert_eq!(t.missed, 0);
        // No simulated work configured: the chunk is there at the deadline.
        assert_eq!(t.end, t.deadline);
    }
    // Cycles every 25 ms from start + 25 ms up to (not including) the deadline after the last
    // tick: two per tick, in lock step.
    assert_eq!(r.commands.len() as u64, 2 * TICKS + 1);
    for (j, c) in r.commands.iter().enumerate() {
        let j = j as u64;
        assert_eq!(c.header.sequence, j);
        assert_eq!(c.header.timestamp_ns, start.0 + (j + 1) * SP, "cycle {j}");
        assert!(c.check().is_ok());
    }
    assert_eq!(r.end, start.add_nanos((2 * TICKS + 1) * SP));
    // Every chunk reaches the streamer in the cycle at its tick's deadline.
    for t in r.ticks.iter().filter(|t| t.outcome == TickOutcome::Chunk) {
        let j = ((t.deadline.0 - start.0) / SP - 1) as usize;
        assert_eq!(r.cycles[j].chunk_deadline, Some(t.deadline));
    }
    assert!(r.cycles.iter().all(|c| !c.late && c.scale == 1.0));
    // Telemetry: one message per tick, in order, stamped with the virtual deadline.
    assert_eq!(r.telemetry.len() as u64, TICKS);
    for (t, k) in r.telemetry.iter().zip(&r.ticks) {
        assert!(t.check().is_ok());
        assert_eq!((t.tick, t.header.timestamp_ns), (k.index, k.deadline.0));
        assert_eq!(t.period_ns, P);
        assert_eq!(t.lateness_ns, 0);
        assert!(t.stage_ns[0] > 0, "sense");
        if k.outcome == TickOutcome::Chunk {
            assert!(t.stage_ns[3] > 0, "infer");
        } else {
            assert_eq!(t.stage_ns[3], 0, "infer did not run");
        }
    }
}

/// The default world with one tick taking `work` of virtual time.
fn overrun_run(policy: OverrunPolicy, at: u64, work: Duration) -> VirtualReport {
    let cfg = config_with(policy);
    let mut world = DefaultWorld::from_config(&cfg).unwrap();
    world.inject_work(at, work);
    // The policy and the limits live in the streamer side, which each run builds from the
    // runner's configuration: one runner per policy.
    let mut r = VirtualRunner::new(&cfg).unwrap();
    run(&mut r, &mut world, None)
}

#[test]
fn an_injected_overrun_holds_or_decays_per_config() {
    // Where the model ticks start, from a run without an overrun.
    let base = {
        let cfg = config_with(OverrunPolicy::Decay);
        let mut r = VirtualRunner::new(&cfg).unwrap();
        run(&mut r, &mut DefaultWorld::from_config(&cfg).unwrap(), None)
    };
    let first_ok = base
        .ticks
        .iter()
        .find(|t| t.outcome == TickOutcome::Chunk)
        .expect("no model tick")
        .index;
    let at = first_ok + 3;
    assert!(at + 8 < TICKS, "overrun too late in the run");
    let work = Duration::from_millis(300);
    let hold = overrun_run(OverrunPolicy::HoldLast, at, work);
    let decay = overrun_run(OverrunPolicy::Decay, at, work);

    for r in [&hold, &decay] {
        // The waker skipped the deadlines the overrun covered: 300 ms = 6 periods, the 6th
        // deadline is served at once (it equals "now"), 5 are missed.
        assert_eq!(r.missed, 5);
        let i = r.ticks.iter().position(|t| t.index == at).unwrap();
        assert_eq!(r.ticks[i].end, r.ticks[i].deadline.add_nanos(300_000_000));
        assert_eq!(r.ticks[i + 1].index, at + 6);
        assert_eq!(r.ticks[i + 1].missed, 5);
        assert_eq!(r.telemetry.last().unwrap().overruns, 1);
    }
    let d = Timestamp(at * P);
    // Identical to the run without an overrun before the overrun tick's deadline (from its
    // deadline on that run already has the tick's chunk), and to each other up to one period
    // later (the chunk of the tick before is due by then: the policy has not acted yet).
    let prefix = |r: &VirtualReport, until: u64| {
        bits(&r.commands)
            .into_iter()
            .take_while(|c| c.1 <= until)
            .collect::<Vec<_>>()
    };
    assert_eq!(prefix(&hold, d.0 - 1), prefix(&base, d.0 - 1));
    assert_eq!(prefix(&decay, d.0 - 1), prefix(&base, d.0 - 1));
    assert_eq!(prefix(&hold, d.0 + P), prefix(&decay, d.0 + P));
    assert_ne!(prefix(&hold, d.0 + P), prefix(&base, d.0 + P));

    // Late: from the chunk's due time (the previous tick's deadline + 2 periods = d + 50 ms) to
    // the cycle that takes the next chunk (d + 300 ms): the cycles at d + 75 … d + 275 ms.
    let late = |r: &VirtualReport| -> Vec<u64> {
        r.commands
            .iter()
            .zip(&r.cycles)
            .filter(|(_, c)| c.late)
            .map(|(cmd, _)| cmd.header.timestamp_ns)
            .collect()
    };
    let expected: Vec<u64> = (0..9).map(|k| d.0 + 75_000_000 + k * SP).collect();
    assert_eq!(late(&hold), expected);
    assert_eq!(late(&decay), expected);
    // hold_last: full scale; decay: exp(-(t - due) / 100 ms).
    let due = d.0 + P;
    for ((cmd, ch), (cmd_d, cd)) in hold
        .commands
        .iter()
        .zip(&hold.cycles)
        .zip(decay.commands.iter().zip(&decay.cycles))
        .filter(|((_, c), _)| c.late)
    {
        assert_eq!(ch.scale, 1.0);
        let t = (cmd_d.header.timestamp_ns - due) as f64;
        assert!(
            (cd.scale - (-t / 100e6).exp()).abs() < 1e-12,
            "{}",
            cd.scale
        );
        assert_eq!(cmd.header.timestamp_ns, cmd_d.header.timestamp_ns);
    }
    let last_late = |r: &VirtualReport| {
        let i = r.cycles.iter().rposition(|c| c.late).unwrap();
        norm(&r.commands[i])
    };
    let (h, dk) = (last_late(&hold), last_late(&decay));
    eprintln!("end of overrun: |twist| hold_last {h:.6}, decay {dk:.6}");
    assert!(h > 0.0, "hold_last stopped executing the previous chunk");
    assert!(dk < h, "decay did not bring the twist below hold_last's");
    let i0 = decay.cycles.iter().position(|c| c.late).unwrap();
    let i1 = decay.cycles.iter().rposition(|c| c.late).unwrap();
    let profile =
        |r: &VirtualReport| -> Vec<f64> { (i0..=i1).map(|i| norm(&r.commands[i])).collect() };
    let (ph, pd) = (profile(&hold), profile(&decay));
    eprintln!(
        "|twist| over the overrun: hold_last {ph:.4?}\n                          decay     {pd:.4?}"
    );
    // Decay stays below hold_last throughout and turns down within the overrun (ruckig is
    // jerk-limited, so the twist lags the scale).
    for (k, (h, dk)) in ph.iter().zip(&pd).enumerate() {
        assert!(
            dk <= h,
            "cycle {k} of the overrun: decay {dk} > hold_last {h}"
        );
    }
    let peak = pd.iter().cloned().fold(0.0, f64::max);
    assert!(
        pd.last().unwrap() < &peak,
        "decay never turned down: {pd:?}"
    );
    // After the overrun both follow fresh chunks again.
    assert!(hold.cycles[i1 + 1..].iter().all(|c| !c.late));
    assert!(decay.cycles[i1 + 1..].iter().all(|c| !c.late));
}

#[test]
fn awmd_virtual_time_records_the_same_commands_twice() {
    let d = tempfile::tempdir().unwrap();
    let rec = |name: &str, fmt: &str, seed: Option<&str>| -> (PathBuf, String) {
        let p = d.path().join(name);
        let mut cmd = Command::new(AWMD);
        cmd.args(["--virtual-time", "--ticks", "34", "--record"])
            .arg(&p)
            .args(["--record-format", fmt])
            .current_dir(d.path())
            .env_remove("RUST_LOG");
        if let Some(s) = seed {
            cmd.args(["--seed", s]);
        }
        let out = cmd.output().unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
        assert!(
            out.status.success(),
            "awmd --virtual-time failed:\n{stdout}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        (p, stdout)
    };
    let (a, sa) = rec("a.jsonl", "jsonl", None);
    let (b, _) = rec("b.jsonl", "jsonl", None);
    let (c, _) = rec("c.jsonl", "jsonl", Some("7"));
    let (bin, _) = rec("a.bin", "bin", None);
    assert!(sa.contains("virtual time: ticks=34"), "{sa}");
    let (ta, tb, tc) = (
        std::fs::read_to_string(&a).unwrap(),
        std::fs::read_to_string(&b).unwrap(),
        std::fs::read_to_string(&c).unwrap(),
    );
    assert_eq!(ta, tb, "two runs with the same config and seed differ");
    assert_ne!(ta, tc, "--seed 7 gave the commands of seed 0");
    let lines: Vec<&str> = ta.lines().collect();
    assert_eq!(lines.len(), 69);
    assert!(
        lines[0].starts_with("{\"seq\":0,\"t_ns\":25000000,\"frame\":\"tool\",\"linear\":["),
        "{}",
        lines[0]
    );
    for l in &lines {
        let v: serde_json::Value = serde_json::from_str(l).unwrap();
        assert_eq!(v["linear"].as_array().unwrap().len(), 3);
    }
    // The binary recording holds the same commands as the JSON lines.
    let raw = std::fs::read(&bin).unwrap();
    assert_eq!(raw.len(), 80 * lines.len());
    for (rec, l) in raw.chunks_exact(80).zip(&lines) {
        let v: serde_json::Value = serde_json::from_str(l).unwrap();
        let u64at = |o: usize| u64::from_le_bytes(rec[o..o + 8].try_into().unwrap());
        assert_eq!(u64at(16), v["seq"].as_u64().unwrap());
        assert_eq!(u64at(8), v["t_ns"].as_u64().unwrap());
        let (lin, ang) = twist_of(l);
        for (i, want) in lin.iter().chain(&ang).enumerate() {
            let x = f64::from_le_bytes(rec[24 + 8 * i..32 + 8 * i].try_into().unwrap());
            assert_eq!(x.to_bits(), want.to_bits(), "{l}");
        }
    }
}

/// `linear` and `angular` of a JSON line, parsed with `str::parse` (correctly rounded, unlike
/// serde_json's default float parser).
fn twist_of(line: &str) -> ([f64; 3], [f64; 3]) {
    let arr = |key: &str| -> [f64; 3] {
        let from = line.find(key).unwrap() + key.len();
        let to = from + line[from..].find(']').unwrap();
        let v: Vec<f64> = line[from..to]
            .split(',')
            .map(|x| x.parse().unwrap())
            .collect();
        [v[0], v[1], v[2]]
    };
    (arr("\"linear\":["), arr("\"angular\":["))
}

#[test]
fn json_lines_round_trip_bit_exactly() {
    let c = TwistCommand::new(
        Timestamp(5),
        3,
        awm_ipc::Frame::Base,
        [0.1, -1e-300, 1.0 / 3.0],
        [f64::MIN_POSITIVE, -0.0, 123456.789],
    );
    let mut out = Vec::new();
    write_commands(&mut out, RecordFormat::JsonLines, &[c]).unwrap();
    let v: serde_json::Value = serde_json::from_slice(&out).unwrap();
    assert_eq!(v["frame"], "base");
    let (lin, ang) = twist_of(std::str::from_utf8(&out).unwrap());
    for i in 0..3 {
        assert_eq!(lin[i].to_bits(), c.linear[i].to_bits());
        assert_eq!(ang[i].to_bits(), c.angular[i].to_bits());
    }
}

struct NullOut;

impl Outputs for NullOut {
    fn twist(&mut self, cmd: &TwistCommand) {
        std::hint::black_box(cmd);
    }
    fn telemetry(&mut self, t: &Telemetry) {
        std::hint::black_box(t);
    }
}

#[test]
fn the_streamer_cycle_allocates_nothing() {
    let cfg = config();
    let mut side = StreamSide::new(&cfg).unwrap();
    let slot = ChunkSlot::new(MAX_CHUNK);
    let (mut tx, mut rx) = rtlog::channel::<TickReport>(64);
    let clock = awm_core::MonotonicClock;
    let chunk: Vec<f32> = (0..16 * 6).map(|i| ((i % 7) as f32 - 3.0) * 0.01).collect();
    let report = |k: u64| TickReport {
        index: k,
        deadline: Timestamp(k * P),
        woke: Timestamp(k * P),
        lateness_ns: 0,
        missed: 0,
        outcome: TickOutcome::Chunk,
        obs: Timestamp(k * P),
        stage_ns: [1; 8],
        end: Timestamp(k * P),
    };
    let mut step = |k: u64, side: &mut StreamSide| {
        if k.is_multiple_of(2) {
            // A tick every other cycle, with its telemetry; a gap (late) from k = 60 to 80.
            if !(60..80).contains(&k) {
                slot.write(&chunk, Timestamp(k * SP), Timestamp(k * SP));
                tx.push(report(k / 2));
            }
        }
        side.cycle(Timestamp(k * SP), &slot, &mut rx, &clock, &mut NullOut)
    };
    for k in 1..20 {
        step(k, &mut side);
    }
    let (outs, n) = count(|| {
        let mut late = 0;
        for k in 20..200 {
            late += step(k, &mut side).late as u32;
        }
        late
    });
    assert_eq!(n, 0, "{n} allocations in 180 streamer cycles");
    assert!(outs > 0, "the gap was not late");
    // A reload's swap on the streamer thread: the new settings were built elsewhere.
    let mut new = StreamSettings::from_config(&config_with(OverrunPolicy::HoldLast)).unwrap();
    let ((), n) = count(|| side.core.swap_settings(&mut new));
    assert_eq!(n, 0, "swap_settings allocated {n} times");
    assert_eq!(side.core.settings().policy, OverrunPolicy::HoldLast);
    let (_, n) = count(|| step(200, &mut side));
    assert_eq!(n, 0);
}

const TICK_ALLOC_CHILD: &str = "AWM_TICK_ALLOC_CHILD";

/// The tick body (`TickCore::tick`: snapshot, frame copy, frame condition, pipeline, handoff)
/// allocates nothing after warm-up. The engine must not either, so this runs on ONNX Runtime
/// (0 Rust allocations per run, `onnx/README.md`; tract allocates inside every run), in a child
/// process because a process has one engine and the other tests here use tract. Without
/// `ORT_DYLIB_PATH` (set by `scripts/test`) it is skipped loudly (a failure under `CI=true`).
#[test]
fn the_tick_body_allocates_nothing_after_warm_up() {
    if std::env::var_os(TICK_ALLOC_CHILD).is_none() {
        if std::env::var_os("ORT_DYLIB_PATH").is_none() {
            awm_tests::skip_or_fail(
                "ORT_DYLIB_PATH is not set: the tick body's allocations were NOT measured \
                 (scripts/test sets it)",
            );
            return;
        }
        let out = Command::new(std::env::current_exe().unwrap())
            .args([
                "the_tick_body_allocates_nothing_after_warm_up",
                "--exact",
                "--nocapture",
                "--test-threads=1",
            ])
            .env(TICK_ALLOC_CHILD, "1")
            .output()
            .unwrap();
        let text = format!(
            "{}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(out.status.success(), "child failed:\n{text}");
        assert!(text.contains("TICK-ALLOC-CHILD ok"), "{text}");
        return;
    }
    let text = EMBEDDED_DEFAULT.replace("engine = \"tract\"", "engine = \"onnxruntime\"");
    let cfg = DaemonConfig::parse(&text, Path::new("ort.toml"), &workspace_root()).unwrap();
    let plain = counted_tick_allocations(&cfg, false);
    // A policy that reads the tool position: the arm state goes in through `observe_arm`
    // before each tick, inside the counted span, and the tick feeds it to the pipeline.
    let (_dir, tool_cfg) = common::tool_bundle("onnxruntime");
    let tool = counted_tick_allocations(&tool_cfg, true);
    println!(
        "TICK-ALLOC-CHILD ok: {plain} model ticks (bundle), {tool} (tool position), the last \
         {} and {} without allocation",
        plain - 2,
        tool - 2
    );
}

/// Runs 40 ticks of `cfg`'s pipeline through `TickCore::tick` in virtual time and asserts that
/// every model tick after the first two allocates nothing; with `arm`, each tick is preceded by
/// `observe_arm` (counted too). Returns the number of model ticks.
fn counted_tick_allocations(cfg: &DaemonConfig, arm: bool) -> usize {
    use awm_camera::FrameMeta;
    use awm_daemon::tick::{SensorSpec, TickCore, audio_chain, camera_chain, publish_frame};
    use awm_rt::period::{Periodic, VirtualClock};

    let mut world = DefaultWorld::from_config(cfg).unwrap();
    let rate = world.audio_rate();
    let sensors = SensorSpec::from_bundle(cfg).unwrap();
    let mut audio = audio_chain(cfg, &sensors, rate, "test").unwrap();
    let mut cam = camera_chain(&sensors).unwrap();
    let mut core = TickCore::load(
        cfg,
        audio.window.frames(),
        audio.window.bins(),
        cam.image_len,
    )
    .unwrap();
    let clock = VirtualClock::new(Timestamp(0));
    let mut waker = Periodic::starting_at(
        &clock,
        Timestamp(0),
        Duration::from_millis(50),
        Duration::ZERO,
    )
    .unwrap();
    let (w, h) = world.camera_size();
    let mut rgb = vec![0u8; w as usize * h as usize * 3];
    let block = (rate / 100) as usize;
    let mut buf = vec![0.0f32; block];
    let mut pushed = 0u64;
    let mut counted = 0;
    for k in 1..=40u64 {
        // 50 ms of audio (5 blocks) and a frame per tick, outside the counted tick body.
        for _ in 0..5 {
            world.audio(pushed * block as u64, &mut buf).unwrap();
            audio.ring.push(&buf, Timestamp(pushed * 10_000_000));
            audio.worker.poll();
            pushed += 1;
        }
        let t = Timestamp(k * P);
        world.camera(k, t, &mut rgb).unwrap();
        let meta = FrameMeta {
            ts: t,
            seq: k,
            width: w,
            height: h,
        };
        publish_frame(&mut cam.pre, &mut cam.tensor, &mut cam.tx, &rgb, meta).unwrap();
        let wake = waker.wait();
        let (r, n) = count(|| {
            if arm {
                let x = 0.45 + 1e-4 * k as f64;
                core.observe_arm(t, [x, -0.08, 0.42]);
            }
            core.tick(
                &wake,
                &audio.window,
                &mut cam.rx,
                &clock,
                &awm_core::MonotonicClock,
                |c, _| {
                    std::hint::black_box(c);
                },
            )
        });
        // Warm-up: the first model ticks (first-run allocations inside the engine).
        if r.outcome == TickOutcome::Chunk {
            counted += 1;
            if counted > 2 {
                assert_eq!(n, 0, "tick {k} allocated {n} times");
            }
        }
    }
    assert!(counted >= 8, "{counted} model ticks");
    counted
}

#[test]
fn virtual_time_refuses_a_teleop_config_naming_the_mode() {
    // Teleoperation needs a device and the real-time loop: a virtual-time run of such a config
    // must not quietly run the policy instead.
    let text = EMBEDDED_DEFAULT.replace("period_ms = 50\n", "period_ms = 50\nmode = \"teleop\"\n")
        + "\n[teleop]\ndevice = \"spacenav\"\n";
    let cfg = DaemonConfig::parse(&text, Path::new("/etc/awm/teleop.toml"), &workspace_root())
        .expect("a valid teleop config");
    let e = VirtualRunner::new(&cfg).unwrap_err().to_string();
    assert!(
        e.contains("/etc/awm/teleop.toml") && e.contains("control.mode = \"teleop\""),
        "{e}"
    );
}
