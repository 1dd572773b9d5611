//! `awm replay` and its world (`awm_tasks::replay`).
//!
//! * A recording made here: the water scene run in virtual time with the bundled water models
//!   (4 s), its microphone, camera frames, arm state (at the 20 Hz frame times, which is what the
//!   models were fed) and executed commands written with awm-record. Replayed twice through the
//!   binary: the same JSON and CSV, byte for byte. Replayed with the same models and seed: the
//!   commands the models give are the recorded run's, bit for bit, and equal the recorded
//!   (f32) executed twists to 1e-8 (see `TOLERANCE`).
//! * A gap in the recorded audio replays as silence, later samples at their recorded time.
//! * A recording that does not fit the bundle (image size, audio rate, no audio) and a missing
//!   episode are refused, naming the file and field, before anything runs.
//!
//! Nothing here asserts timing.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use awm_core::Timestamp;
use awm_core::euler::quaternion_to_euler_xyz;
use awm_daemon::config::DaemonConfig;
use awm_daemon::virtual_time::{VirtualOptions, VirtualRunner, World, WorldError, WorldWrapper};
use awm_ipc::{ArmMode, ArmState, TwistCommand};
use awm_record::{
    AudioConfig, AudioSamples, Dataset, DatasetConfig, FrameRow, Label, SampleFormat,
};
use awm_tasks::replay::{BundleNeeds, Episode};
use awm_tasks::water::{WaterWorld, WaterWorldOptions};
use awm_water::{Scene, SceneConfig};
use serde_json::Value;

const AWM: &str = env!("CARGO_BIN_EXE_awm");

/// The largest difference (norm of the 6-vector, m/s and rad/s) allowed between the replayed
/// commands and the ones recorded from the same models: the f32 rounding of the recorded twists
/// (≤ 0.1 · 2⁻²⁴ ≈ 6e-9 at these speeds). The models see the same audio, images and (f32) tool
/// position bit for bit; the streamer's orientation feedback is the recorded f32 Euler angles in
/// degrees, ~1e-7 rad off the original run's, which only the workspace box would use. Measured:
/// 0 exactly (the replay gives the run's commands bit for bit, asserted through the digest too);
/// with the camera frame off by one, 4e-5.
const TOLERANCE: f64 = 1e-8;

const SEED: u64 = 10_003;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn water_models() -> PathBuf {
    root().join("onnx/models/water")
}

fn tmp(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("awm-replay-{name}-"))
        .tempdir()
        .unwrap()
}

/// The water world, recording what the chain is fed: every audio sample, camera frame `k` and
/// the arm state at each frame time `k · 50 ms` (handed to the streamer only then, as a 20 Hz
/// driver would), and every command.
struct Recorder {
    inner: WaterWorld,
    audio: Vec<f32>,
    images: Vec<Option<Vec<u8>>>,
    states: Vec<ArmState>,
    /// Frame 0's state, handed out at the first cycle.
    first: Option<ArmState>,
    commands: Vec<TwistCommand>,
}

const FRAME_NS: u64 = 50_000_000;

impl Recorder {
    fn new(mut inner: WaterWorld) -> Self {
        let (w, h) = World::camera_size(&inner);
        let mut rgb = vec![0u8; w as usize * h as usize * 3];
        inner.camera(0, Timestamp(0), &mut rgb).unwrap();
        let s0 = inner.arm_state(Timestamp(0)).unwrap();
        Self {
            inner,
            audio: Vec::new(),
            images: vec![Some(rgb)],
            states: vec![s0],
            first: Some(s0),
            commands: Vec::new(),
        }
    }
}

impl WorldWrapper for Recorder {
    type Inner = WaterWorld;
    fn wrapped(&self) -> &WaterWorld {
        &self.inner
    }
    fn wrapped_mut(&mut self) -> &mut WaterWorld {
        &mut self.inner
    }
    fn audio(&mut self, first: u64, out: &mut [f32]) -> Result<(), WorldError> {
        self.inner.audio(first, out)?;
        self.audio.extend_from_slice(out);
        Ok(())
    }
    fn camera(&mut self, index: u64, t: Timestamp, rgb: &mut [u8]) -> Result<(), WorldError> {
        self.inner.camera(index, t, rgb)?;
        let i = index as usize;
        if self.images.len() <= i {
            self.images.resize(i + 1, None);
        }
        self.images[i] = Some(rgb.to_vec());
        Ok(())
    }
    fn arm_state(&mut self, t: Timestamp) -> Option<ArmState> {
        let s = self.inner.arm_state(t)?;
        if t.0.is_multiple_of(FRAME_NS) {
            assert_eq!(
                self.states.len() as u64,
                t.0 / FRAME_NS,
                "a frame time skipped"
            );
            self.states.push(s);
            self.first = None;
            Some(s)
        } else {
            self.first.take()
        }
    }
    fn command(&mut self, cmd: &TwistCommand) {
        self.inner.command(cmd);
        self.commands.push(*cmd);
    }
}

/// The configuration `awm replay --models onnx/models/water` runs.
fn water_config() -> DaemonConfig {
    let mut cfg = DaemonConfig::embedded_default().unwrap();
    let dir = std::fs::canonicalize(water_models()).unwrap();
    cfg.audio.calib = Some(dir.join("calib.toml")).filter(|p| p.is_file());
    cfg.pipeline.model_dir = dir;
    cfg
}

fn f32x6(l: [f64; 3], a: [f64; 3]) -> [f32; 6] {
    [l[0], l[1], l[2], a[0], a[1], a[2]].map(|v| v as f32)
}

/// Runs the water scene (seed `SEED`) for `ticks` ticks with the water models and writes it as
/// episode 0 of a dataset at `dir`; the commands of the run.
fn record_water_episode(dir: &Path, ticks: u64) -> Vec<TwistCommand> {
    let cfg = water_config();
    let scene = Scene::new(&SceneConfig::default(), SEED).unwrap();
    let opts = WaterWorldOptions::default();
    let (w, h) = opts.camera_size;
    let mut rec = Recorder::new(WaterWorld::new(scene, opts).unwrap());
    let mut runner = VirtualRunner::new(&cfg).unwrap();
    let report = runner
        .run(
            &mut rec,
            &VirtualOptions {
                seed: Some(SEED),
                ..VirtualOptions::ticks(ticks)
            },
        )
        .unwrap();
    assert_eq!(report.commands, rec.commands);
    assert!(
        report.ticks.iter().any(|t| t.outcome.ran_pipeline()),
        "the models never ran in {ticks} ticks"
    );
    let mut ds = Dataset::create(
        dir,
        DatasetConfig {
            fps: 20,
            robot_type: "awm-water-scene".into(),
            image_width: w,
            image_height: h,
            audio: Some(AudioConfig {
                sample_rate: awm_water::SAMPLE_RATE,
                channels: 1,
                format: SampleFormat::F32,
            }),
        },
    )
    .unwrap();
    let mut ep = ds.begin_episode("fill the bottle").unwrap();
    for (i, block) in rec.audio.chunks(441).enumerate() {
        let t = i as u64 * 10_000_000;
        ep.push_audio(t as i64, AudioSamples::F32(block)).unwrap();
    }
    let mut next = 0;
    let mut executed = [0f32; 6];
    assert_eq!(rec.states.len() as u64, ticks + 1);
    for (k, s) in rec.states.iter().enumerate() {
        let t = k as u64 * FRAME_NS;
        while let Some(c) = rec.commands.get(next)
            && c.header.timestamp_ns <= t
        {
            executed = f32x6(c.linear, c.angular);
            next += 1;
        }
        let e = quaternion_to_euler_xyz(s.orientation).map(f64::to_degrees);
        let pose = f32x6(s.position, e);
        let tw = f32x6(s.twist_linear, s.twist_angular);
        let mut state = [0f32; 12];
        state[..6].copy_from_slice(&pose);
        state[6..].copy_from_slice(&tw);
        let image = rec.images[k].as_deref().expect("every frame rendered");
        ep.push_frame(&FrameRow {
            monotonic_ns: t as i64,
            state,
            action: [0.0; 6],
            executed,
            arm_mode: ArmMode::Velocity as i64,
            image_rgb: image,
        })
        .unwrap();
    }
    ep.finish(Label::Unlabelled).unwrap();
    rec.commands
}

/// FNV-1a (64-bit) over every command's time and twist bits, as `awm replay` prints it.
fn digest(cmds: &[TwistCommand]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for c in cmds {
        let words = std::iter::once(c.header.timestamp_ns)
            .chain(c.linear.iter().chain(&c.angular).map(|x| x.to_bits()));
        for b in words.flat_map(u64::to_le_bytes) {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    format!("{h:016x}")
}

fn replay(args: &[&str]) -> Output {
    Command::new(AWM)
        .arg("replay")
        .args(args)
        .current_dir(root())
        .output()
        .unwrap()
}

fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "awm replay failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout.clone()).unwrap()
}

fn refused(out: &Output) -> String {
    assert!(!out.status.success(), "awm replay should have refused");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn a_recording_of_the_water_models_replays_bit_identically_and_to_its_own_commands() {
    let d = tmp("water");
    let ds = d.path().join("ds");
    let ticks = 80; // 4 s: the window fills in 1.28 s, then the models run
    let original = record_water_episode(&ds, ticks);
    let ds_s = ds.to_str().unwrap();
    let models = water_models();
    let models_s = models.to_str().unwrap();
    let seed = SEED.to_string();
    let csv = [d.path().join("a.csv"), d.path().join("b.csv")];
    let rec_dir = d.path().join("pictures");
    let a = ok(&replay(&[
        ds_s,
        "--models",
        models_s,
        "--seed",
        &seed,
        "--json",
        "--out",
        csv[0].to_str().unwrap(),
        "--record",
        rec_dir.to_str().unwrap(),
    ]));
    let b = ok(&replay(&[
        ds_s,
        "--episode",
        "0",
        "--models",
        models_s,
        "--seed",
        &seed,
        "--json",
        "--out",
        csv[1].to_str().unwrap(),
    ]));
    assert_eq!(a, b, "two replays differ");
    let csv_a = std::fs::read_to_string(&csv[0]).unwrap();
    assert_eq!(csv_a, std::fs::read_to_string(&csv[1]).unwrap());
    assert_eq!(
        csv_a.lines().count() as u64,
        ticks + 2,
        "a header and a row per frame"
    );
    let v: Value = serde_json::from_str(a.trim()).unwrap();
    assert_eq!(v["ticks"].as_u64(), Some(ticks));
    assert_eq!(v["frames"].as_u64(), Some(ticks + 1));
    assert_eq!(v["seed"].as_u64(), Some(SEED));
    assert_eq!(v["audio"]["gaps_as_silence"].as_u64(), Some(0));
    assert!(v["model_ticks"].as_u64().unwrap() > 20, "{v}");
    // The same commands as the recorded run: the world fed what was recorded.
    assert_eq!(v["commands"].as_u64(), Some(original.len() as u64));
    assert_eq!(
        v["commands_fnv1a"].as_str(),
        Some(digest(&original).as_str()),
        "the replay's commands differ from the recorded run's"
    );
    let max = v["executed"]["max"].as_f64().unwrap();
    assert!(max <= TOLERANCE, "replayed vs recorded: max {max}: {v}");
    assert_eq!(v["executed"]["over"].as_u64(), Some(0), "{v}");
    // The recording moved the arm: the comparison is not of zeros.
    assert!(
        original
            .iter()
            .any(|c| c.linear.iter().chain(&c.angular).any(|x| x.abs() > 1e-3)),
        "the models commanded nothing"
    );
    // Against the (zero) teleop action, the commands show.
    assert!(v["action"]["max"].as_f64().unwrap() > 1e-3, "{v}");
    // --record: the features and the predictions, as awm eval water --record writes them.
    for f in [
        "features.npy",
        "predictions.npy",
        "predictions.csv",
        "replay.json",
    ] {
        assert!(rec_dir.join(f).is_file(), "--record: no {f}");
    }
    let rows = std::fs::read_to_string(rec_dir.join("predictions.csv")).unwrap();
    assert_eq!(
        rows.lines().count() as u64 - 1,
        v["model_ticks"].as_u64().unwrap()
    );

    // Another seed gives other commands (the digest sees them).
    let c = ok(&replay(&[
        ds_s, "--models", models_s, "--seed", "1", "--json",
    ]));
    let w: Value = serde_json::from_str(c.trim()).unwrap();
    assert_ne!(w["commands_fnv1a"], v["commands_fnv1a"]);
    // The text report names the summary.
    let text = ok(&replay(&[ds_s, "--models", models_s, "--seed", &seed]));
    assert!(text.contains("vs recorded executed twist: rms"), "{text}");
    assert!(
        text.contains(v["commands_fnv1a"].as_str().unwrap()),
        "{text}"
    );
}

/// A small dataset: `frames` frames of `w`×`h` at 20 Hz from 1 s, and audio at `rate` (none
/// when `None`) in 10 ms blocks, the block `gap_block` pushed 30 ms late (a gap of 30 ms).
fn small_dataset(dir: &Path, w: u32, h: u32, rate: Option<u32>, gap_block: Option<usize>) {
    let mut ds = Dataset::create(
        dir,
        DatasetConfig {
            fps: 20,
            robot_type: "test".into(),
            image_width: w,
            image_height: h,
            audio: rate.map(|sample_rate| AudioConfig {
                sample_rate,
                channels: 1,
                format: SampleFormat::F32,
            }),
        },
    )
    .unwrap();
    let mut ep = ds.begin_episode("t").unwrap();
    let t0: i64 = 1_000_000_000;
    if let Some(rate) = rate {
        let n = (rate / 100) as usize;
        let mut late = 0;
        for b in 0..30usize {
            if Some(b) == gap_block {
                late = 30_000_000;
            }
            // Sample value = the block's number + 1 (never zero).
            let block = vec![(b + 1) as f32; n];
            ep.push_audio(t0 + b as i64 * 10_000_000 + late, AudioSamples::F32(&block))
                .unwrap();
        }
    }
    let img = vec![7u8; w as usize * h as usize * 3];
    for k in 0..6i64 {
        ep.push_frame(&FrameRow {
            monotonic_ns: t0 + k * 50_000_000,
            state: [0.0; 12],
            action: [0.0; 6],
            executed: [0.0; 6],
            arm_mode: ArmMode::Velocity as i64,
            image_rgb: &img,
        })
        .unwrap();
    }
    ep.finish(Label::Unlabelled).unwrap();
}

#[test]
fn a_counted_audio_gap_replays_as_silence_and_later_samples_keep_their_time() {
    let d = tmp("gap");
    small_dataset(d.path(), 16, 16, Some(48_000), Some(10));
    let needs = BundleNeeds {
        manifest: PathBuf::from("unused/manifest.json"),
        frame_size: None,
    };
    let ep = Episode::load(d.path(), 0, &needs, 0).unwrap();
    assert_eq!((ep.gaps, ep.gap_samples), (1, 1440));
    assert_eq!(ep.audio_rate, 48_000);
    // Blocks 0..10 at their times, then 30 ms (1440 samples) of silence, then block 10 on.
    let n = 480;
    for b in 0..10 {
        assert!(
            ep.audio[b * n..(b + 1) * n]
                .iter()
                .all(|&x| x == (b + 1) as f32)
        );
    }
    assert!(ep.audio[10 * n..13 * n].iter().all(|&x| x == 0.0));
    assert!(ep.audio[13 * n..14 * n].iter().all(|&x| x == 11.0));
    assert!(
        ep.audio[(13 + 19) * n..(14 + 19) * n]
            .iter()
            .all(|&x| x == 30.0)
    );
    // After the WAV's last sample: silence.
    assert!(ep.audio[(14 + 19) * n..].iter().all(|&x| x == 0.0));
    // 6 frames 50 ms apart: the replay's 5 ticks end at the last frame.
    assert_eq!(ep.ticks(std::time::Duration::from_millis(50)), 5);
    assert_eq!(ep.start(), Timestamp(1_000_000_000));
}

#[test]
fn a_recording_that_does_not_fit_the_bundle_or_a_missing_episode_is_refused() {
    let models = water_models();
    let models_s = models.to_str().unwrap();
    // Images of another size than the bundle's camera.frame_size (112).
    let d = tmp("size");
    small_dataset(d.path(), 64, 48, Some(48_000), None);
    let p = d.path().to_str().unwrap();
    let e = refused(&replay(&[p, "--models", models_s]));
    assert!(
        e.contains("meta/info.json")
            && e.contains("awm.image_width")
            && e.contains("64×48")
            && e.contains("camera.frame_size"),
        "{e}"
    );
    // Audio at a rate the front end does not resample from.
    let d = tmp("rate");
    small_dataset(d.path(), 112, 112, Some(16_000), None);
    let p = d.path().to_str().unwrap();
    let e = refused(&replay(&[p, "--models", models_s]));
    assert!(
        e.contains("meta/info.json") && e.contains("awm.audio.sample_rate") && e.contains("16000"),
        "{e}"
    );
    // No audio.
    let d = tmp("mute");
    small_dataset(d.path(), 112, 112, None, None);
    let p = d.path().to_str().unwrap();
    let e = refused(&replay(&[p, "--models", models_s]));
    assert!(
        e.contains("meta/info.json") && e.contains("`awm.audio`") && e.contains("no microphone"),
        "{e}"
    );
    // A missing episode.
    let d = tmp("episode");
    small_dataset(d.path(), 112, 112, Some(48_000), None);
    let p = d.path().to_str().unwrap();
    let e = refused(&replay(&[p, "--episode", "3", "--models", models_s]));
    assert!(
        e.contains("episode 3") && e.contains("has 1 episodes") && e.contains("meta/episodes"),
        "{e}"
    );
    // A folder that is not a bundle.
    let e = refused(&replay(&[p, "--models", d.path().to_str().unwrap()]));
    assert!(e.contains("no manifest.json"), "{e}");
}

#[test]
fn i16_audio_is_scaled_to_full_scale_and_the_configured_channel_is_played() {
    let d = tmp("i16");
    let mut ds = Dataset::create(
        d.path(),
        DatasetConfig {
            fps: 20,
            robot_type: "test".into(),
            image_width: 8,
            image_height: 8,
            audio: Some(AudioConfig {
                sample_rate: 44_100,
                channels: 2,
                format: SampleFormat::I16,
            }),
        },
    )
    .unwrap();
    let mut ep = ds.begin_episode("t").unwrap();
    // Starts 20 ms after frame 0: 882 samples of silence first. Left 1000, right -16384.
    let block: Vec<i16> = (0..441).flat_map(|_| [1000i16, -16_384]).collect();
    for b in 0..10i64 {
        ep.push_audio(20_000_000 + b * 10_000_000, AudioSamples::I16(&block))
            .unwrap();
    }
    let img = vec![0u8; 8 * 8 * 3];
    for k in 0..3i64 {
        ep.push_frame(&FrameRow {
            monotonic_ns: k * 50_000_000,
            state: [0.0; 12],
            action: [0.0; 6],
            executed: [0.0; 6],
            arm_mode: ArmMode::Velocity as i64,
            image_rgb: &img,
        })
        .unwrap();
    }
    ep.finish(Label::Unlabelled).unwrap();
    let needs = BundleNeeds {
        manifest: PathBuf::from("unused/manifest.json"),
        frame_size: None,
    };
    let right = Episode::load(d.path(), 0, &needs, 1).unwrap();
    assert!(right.audio[..882].iter().all(|&x| x == 0.0));
    assert!(right.audio[882..882 + 4410].iter().all(|&x| x == -0.5));
    assert!(right.audio[882 + 4410..].iter().all(|&x| x == 0.0));
    let left = Episode::load(d.path(), 0, &needs, 0).unwrap();
    assert!(
        left.audio[882..882 + 4410]
            .iter()
            .all(|&x| x == 1000.0 / 32_768.0)
    );
    // A channel the WAV does not have is refused, naming the field.
    let e = Episode::load(d.path(), 0, &needs, 2)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("meta/info.json") && e.contains("awm.audio.channels"),
        "{e}"
    );
}
