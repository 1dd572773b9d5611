//! `awm-water-scene --seed S --out FILE`: the water-filling scene of seed `S` as a process, in
//! real time, on iceoryx2 (the real-time variant of `awm eval water`, water/README.md "Real
//! time").
//!
//! * **Arm**: subscribes to `awm/arm_state` (the arm driver's); the scene's tool follows the
//!   newest measured pose (`ToolCommand::Pose`). Before it starts, the arm's first state must
//!   be the scene's start pose (give the mock arm `[mock] initial_position/orientation` =
//!   this scene's tool pose), else it exits 1 naming both.
//! * **Microphone**: every `--audio-chunk-ms` (10 ms) it steps the scene to now and publishes
//!   the new 44.1 kHz samples as `AudioChunk`s (≤ 1024 samples each) on `awm/audio`, stamped
//!   with the capture time of their first sample on the monotonic clock (scene time 0 = the
//!   moment it started, after the arm check).
//! * **Camera**: every `--camera-period-ms` (50 ms) `Scene::render` at `--camera-size` (112, the
//!   size the bundled water models were trained at) as RGB8 on `awm/camera`, stamped with the
//!   scene time it shows.
//! * **End**: when the outcome is decided (`Scene::done`) or the time limit passes, it writes the
//!   outcome to `--out` as JSON (the fields of `awm eval water`'s per-trial JSON that the scene
//!   knows, plus its own counters) and exits 0.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use awm_core::{MonotonicClock, Timestamp};
use awm_ipc::{
    AUDIO_MAX_SAMPLES, ArmState, AudioChunk, AwmNode, CameraFrameHeader, IpcSettings, PixelFormat,
    services,
};
use awm_water::{Failure, SAMPLE_RATE, Scene, SceneConfig, Status, ToolCommand, ToolPose};
use serde_json::{Value, json};

#[derive(Debug, clap::Parser)]
#[command(about = "The water-filling scene in real time over iceoryx2 (audio, camera, arm state)")]
struct Args {
    /// Scene seed (the episode's parameters and its audio noise).
    #[arg(long)]
    seed: u64,
    /// Where to write the outcome (JSON).
    #[arg(long)]
    out: PathBuf,
    /// Time limit, seconds (default: the scene's, 30 s).
    #[arg(long)]
    time_limit: Option<f64>,
    /// Side of the square camera frames, pixels (the models' camera.frame_size).
    #[arg(long, default_value_t = 112)]
    camera_size: u32,
    /// Camera frame period, ms.
    #[arg(long, default_value_t = 50)]
    camera_period_ms: u64,
    /// Audio chunk period, ms.
    #[arg(long, default_value_t = 10)]
    audio_chunk_ms: u64,
    /// How long to wait for the arm's first state, seconds.
    #[arg(long, default_value_t = 10.0)]
    arm_timeout_s: f64,
    /// Print the scene's state (time, level, button, flow, outcome so far) on stdout every N ms
    /// (0: never). `awm run` shows it beside its own status line.
    #[arg(long, default_value_t = 0)]
    status_every_ms: u64,
}

/// How far the arm's first pose may be from the scene's start pose (m; quaternion components).
const POSE_TOLERANCE: f64 = 1e-6;

fn status_name(s: Status) -> &'static str {
    match s {
        Status::Success => "success",
        Status::Failed(Failure::Overflow) => "overflow",
        // Undecided at the end counts as the time limit (as in `awm eval water`).
        Status::Failed(Failure::TimeLimit) | Status::Running => "time-limit",
        Status::Failed(Failure::SecondPress) => "second-press",
        Status::Failed(Failure::OutsideWindow) => "outside-window",
    }
}

fn pose_of(s: &ArmState) -> ToolPose {
    ToolPose {
        position: s.position,
        orientation: s.orientation,
    }
}

fn same_pose(a: &ToolPose, b: &ToolPose) -> bool {
    let close = |x: &[f64], y: &[f64]| {
        x.iter()
            .zip(y)
            .all(|(p, q)| (p - q).abs() <= POSE_TOLERANCE)
    };
    let neg: Vec<f64> = b.orientation.iter().map(|x| -x).collect();
    close(&a.position, &b.position)
        && (close(&a.orientation, &b.orientation) || close(&a.orientation, &neg))
}

/// Nanoseconds of `samples` at 44.1 kHz (floor).
fn ns_of(samples: u64) -> u64 {
    u64::try_from(u128::from(samples) * 1_000_000_000 / u128::from(SAMPLE_RATE)).unwrap_or(u64::MAX)
}

/// Samples captured within `ns` (floor).
fn samples_of(ns: u64) -> u64 {
    u64::try_from(u128::from(ns) * u128::from(SAMPLE_RATE) / 1_000_000_000).unwrap_or(u64::MAX)
}

fn sleep_until(t: Timestamp) {
    loop {
        let now = MonotonicClock::now();
        if now >= t {
            return;
        }
        std::thread::sleep(Duration::from_nanos(t.since(now)));
    }
}

/// What the run counted.
#[derive(Debug, Default)]
struct Counters {
    audio_chunks: u64,
    audio_samples: u64,
    frames: u64,
    arm_states: u64,
    arm_states_invalid: u64,
    send_errors: u64,
    late_wakes: u64,
    max_late_ns: u64,
}

fn main() -> Result<()> {
    let args: Args = clap::Parser::parse();
    let mut cfg = SceneConfig::default();
    if let Some(t) = args.time_limit {
        if !(t.is_finite() && t > 0.0 && t <= 3600.0) {
            bail!("--time-limit {t}: must be in (0, 3600] seconds");
        }
        cfg.time_limit_s = t;
    }
    cfg.validate().context("the scene configuration")?;
    if !(8..=4096).contains(&args.camera_size)
        || (args.camera_size as usize).pow(2) * 3 > awm_ipc::CAMERA_MAX_BYTES
    {
        bail!(
            "--camera-size {}: must be 8..=4096 and fit awm/camera ({} bytes RGB8)",
            args.camera_size,
            awm_ipc::CAMERA_MAX_BYTES
        );
    }
    if args.audio_chunk_ms == 0 || args.audio_chunk_ms > 20 {
        // 20 ms = 882 samples, within one AudioChunk; a late wake splits into several.
        bail!("--audio-chunk-ms {}: must be 1..=20", args.audio_chunk_ms);
    }
    if args.camera_period_ms == 0 || args.camera_period_ms > 10_000 {
        bail!(
            "--camera-period-ms {}: must be 1..=10000",
            args.camera_period_ms
        );
    }
    let mut scene =
        Scene::new(&cfg, args.seed).with_context(|| format!("scene of seed {}", args.seed))?;
    let start_pose = scene.tool_pose();
    let fill_rate = scene.params().fill_rate_per_s();

    let settings = IpcSettings::from_env();
    let node = AwmNode::open(&settings, "awm-water-scene").context("opening the iceoryx2 node")?;
    let arm = services::subscriber(&services::arm_state(&node)?)?;
    let audio = services::publisher(&services::audio(&node)?)?;
    let camera = services::camera_publisher(&services::camera(&node)?)?;
    let mut n = Counters::default();

    // The arm's first state (history 1: the newest one, even if it came before us).
    let t_wait = Instant::now();
    let first = loop {
        match services::receive(&arm) {
            Ok(Some(s)) => {
                n.arm_states += 1;
                break s;
            }
            Ok(None) => {}
            Err(_) => n.arm_states_invalid += 1,
        }
        if t_wait.elapsed().as_secs_f64() > args.arm_timeout_s {
            bail!(
                "no ArmState on {} within {} s (is awm-arm running on this namespace?)",
                settings.service_name(services::ARM_STATE.suffix),
                args.arm_timeout_s
            );
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    if !same_pose(&pose_of(&first), &start_pose) {
        bail!(
            "the arm starts at position {:?} orientation {:?}, the scene's tool at {:?} {:?}: \
             start the mock arm at the scene's pose ([mock] initial_position / \
             initial_orientation)",
            first.position,
            first.orientation,
            start_pose.position,
            start_pose.orientation
        );
    }
    let mut pose = pose_of(&first);

    let side = args.camera_size;
    let mut rgb = vec![0u8; side as usize * side as usize * 3];
    let mut buf = vec![0.0f32; AUDIO_MAX_SAMPLES];
    let chunk_ns = args.audio_chunk_ms * 1_000_000;
    let frame_ns = args.camera_period_ms * 1_000_000;
    let mut audio_seq = 0u64;
    let mut frame_seq = 0u64;
    let mut next_frame = 0u64; // index of the next frame: at t0 + k·frame_ns
    let limit_ns = (cfg.time_limit_s * 1e9) as u64;
    let t0 = MonotonicClock::now();
    let wall0 = Instant::now();
    let mut k = 0u64;
    let status_ns = args.status_every_ms.saturating_mul(1_000_000);
    let mut next_status = status_ns;
    loop {
        // Frame 0 at t0 (the scene's first image), then every period; audio every chunk.
        if k > 0 {
            let due = t0.add_nanos(k * chunk_ns);
            sleep_until(due);
            let late = MonotonicClock::now().since(due);
            n.max_late_ns = n.max_late_ns.max(late);
            if late > chunk_ns {
                n.late_wakes += 1;
            }
        }
        k += 1;
        loop {
            match services::receive(&arm) {
                Ok(Some(s)) => {
                    n.arm_states += 1;
                    pose = pose_of(&s);
                }
                Ok(None) => break,
                Err(_) => n.arm_states_invalid += 1,
            }
        }
        let elapsed = MonotonicClock::now().since(t0);
        let target = samples_of(elapsed);
        // The newest frame due: the scene stepped to its instant, rendered, stamped with it.
        if next_frame * frame_ns <= elapsed {
            let f = elapsed / frame_ns;
            let at = samples_of(f * frame_ns);
            if at > scene.sample() {
                scene.step_samples(at - scene.sample(), ToolCommand::Pose(pose))?;
            }
            scene
                .render(&mut rgb, side as usize, side as usize)
                .context("rendering")?;
            let h = CameraFrameHeader::new(
                t0.add_nanos(ns_of(scene.sample())),
                frame_seq,
                side,
                side,
                PixelFormat::Rgb8,
            );
            match services::send_camera_frame(&camera, h, &rgb) {
                Ok(()) => n.frames += 1,
                Err(_) => n.send_errors += 1,
            }
            frame_seq += 1;
            next_frame = f + 1;
        }
        if target > scene.sample() {
            scene.step_samples(target - scene.sample(), ToolCommand::Pose(pose))?;
        }
        while scene.audio_ready() > 0 {
            let len = (scene.audio_ready() as usize).min(AUDIO_MAX_SAMPLES);
            let first = scene.audio_position();
            scene.audio(&mut buf[..len])?;
            let c = AudioChunk::new(
                t0.add_nanos(ns_of(first)),
                audio_seq,
                SAMPLE_RATE,
                0,
                &buf[..len],
            )?;
            audio_seq += 1;
            match services::send(&audio, c) {
                Ok(()) => {
                    n.audio_chunks += 1;
                    n.audio_samples += len as u64;
                }
                Err(_) => n.send_errors += 1,
            }
        }
        if status_ns > 0 && elapsed >= next_status {
            next_status += status_ns;
            println!(
                "scene: t={:.1}s level={:.3} button={} water={} outcome={}",
                elapsed as f64 * 1e-9,
                scene.level(),
                if scene.button_pressed() {
                    "pressed"
                } else {
                    "released"
                },
                if scene.flowing() { "flowing" } else { "off" },
                match scene.outcome().status {
                    Status::Running => "running",
                    st => status_name(st),
                },
            );
        }
        // The scene decides at its time limit by itself; the second test is a safety net.
        if scene.done() || elapsed > limit_ns.saturating_add(1_000_000_000) {
            break;
        }
    }
    let wall = wall0.elapsed().as_secs_f64();
    let o = scene.outcome();
    let status = status_name(o.status);
    let events: Vec<Value> = scene
        .events()
        .iter()
        .map(|e| {
            json!({
                "sample": e.sample,
                "time_s": e.sample as f64 / f64::from(SAMPLE_RATE),
                "kind": e.kind,
            })
        })
        .collect();
    // The outcome's fields as the dataset writes them, with the eval's status words.
    let mut v = awm_water::dataset::outcome_json(&o);
    v["status"] = json!(status);
    v["success"] = json!(o.status == Status::Success);
    let extra = json!({
        "format": "awm-water-scene",
        "version": 1,
        "seed": args.seed,
        "fill_rate_per_s": fill_rate,
        "tool_start_m": start_pose.position,
        "tool_final_m": scene.tool_pose().position,
        "scene_s": scene.time_s(),
        "wall_s": wall,
        "time_limit_s": cfg.time_limit_s,
        "camera_size": side,
        "audio_chunks": n.audio_chunks,
        "audio_samples": n.audio_samples,
        "frames": n.frames,
        "arm_states": n.arm_states,
        "arm_states_invalid": n.arm_states_invalid,
        "send_errors": n.send_errors,
        "late_wakes": n.late_wakes,
        "max_late_ms": n.max_late_ns as f64 * 1e-6,
        "events": events,
    });
    if let (Some(dst), serde_json::Value::Object(src)) = (v.as_object_mut(), extra) {
        dst.extend(src);
    }
    std::fs::write(&args.out, format!("{v}\n"))
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "awm-water-scene seed {}: {status} level_at_release={} final_level={:.3} scene_s={:.2} \
         chunks={} frames={} arm_states={}",
        args.seed,
        o.level_at_release
            .map_or("-".to_string(), |l| format!("{l:.3}")),
        o.final_level,
        scene.time_s(),
        n.audio_chunks,
        n.frames,
        n.arm_states
    );
    Ok(())
}
