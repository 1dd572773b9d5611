//! The daemon's IPC sensor sources (`[audio] source = "ipc"`, `[camera] source = "ipc"`), each
//! test on its own iceoryx2 root and namespace (`awm_tests::IpcEnv`):
//!
//! * in process: known chunks published from the test reach the spectrogram window through
//!   `IpcAudioSource` and the daemon's own audio chain bit for bit as the front end computes
//!   them from the same samples (what a WAV source feeds), stamped with the chunks' times; a
//!   sequence gap restarts the chain and is counted; wrong rate / channel / NaN chunks are
//!   counted and dropped. Camera frames reach the latest-frame handoff exactly as the
//!   preprocessing computes them (also from a padded-stride frame); wrong size / format and
//!   sequence gaps are counted.
//! * `awmd` as a process with both sources on IPC: while nothing is published it never runs
//!   the models; once this test publishes audio and frames in real time it does (telemetry
//!   with an inference time), a chunk of the wrong rate is reported and survived, and SIGTERM
//!   stops it cleanly with the totals logged.
//!
//! No timing assertions: waits are generous timeouts.

use std::process::Stdio;
use std::time::{Duration, Instant};

use awm_audio::FbankConfig;
use awm_audio::frontend::{Frontend, FrontendWorker};
use awm_audio::source::{AudioSource, EventSink};
use awm_camera::{Norm, PreprocessConfig, Preprocessor};
use awm_core::{MonotonicClock, Timestamp};
use awm_daemon::config::{DaemonConfig, EMBEDDED_DEFAULT};
use awm_daemon::ipc_sensors::{IpcAudioSource, IpcCamera, IpcCameraStats};
use awm_daemon::tick::{SensorSpec, audio_chain, camera_chain, normaliser};
use awm_ipc::{AudioChunk, CameraFrameHeader, PixelFormat, services};
use awm_tests::IpcEnv;

const AWMD: &str = env!("CARGO_BIN_EXE_awmd");
const TIMEOUT: Duration = Duration::from_secs(60);

/// A test signal: a rising tone plus a little deterministic noise.
fn signal(n: usize) -> Vec<f32> {
    let mut x = 12345u32;
    (0..n)
        .map(|i| {
            x = x.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            let t = i as f32 / 44_100.0;
            let noise = (x >> 8) as f32 / (1u32 << 24) as f32 - 0.5;
            0.3 * (2.0 * std::f32::consts::PI * (300.0 + 400.0 * t) * t).sin() + 0.01 * noise
        })
        .collect()
}

fn eventually(what: &str, mut f: impl FnMut() -> bool) {
    let end = Instant::now() + TIMEOUT;
    while !f() {
        assert!(Instant::now() < end, "{what} within {TIMEOUT:?}");
        std::thread::sleep(Duration::from_millis(1));
    }
}

#[test]
fn ipc_audio_reaches_the_window_exactly_as_the_front_end_computes_it() {
    let env = IpcEnv::new("ipcaudio");
    let cfg = DaemonConfig::embedded_default().unwrap();
    let chain = audio_chain(
        &cfg,
        &SensorSpec::from_bundle(&cfg).unwrap(),
        44_100,
        "ipc test",
    )
    .unwrap();
    let mut worker = chain.worker;
    let src = IpcAudioSource::new(env.settings(), "awmd-audio", 44_100, 0);
    let stats = src.stats();
    // A source of another rate than its ring is refused.
    let other = audio_chain(
        &cfg,
        &SensorSpec::from_bundle(&cfg).unwrap(),
        48_000,
        "other",
    )
    .unwrap();
    let e = Box::new(IpcAudioSource::new(env.settings(), "x", 44_100, 0))
        .start(other.ring, EventSink::none())
        .unwrap_err()
        .to_string();
    assert!(e.contains("44100") && e.contains("48000"), "{e}");
    let handle = Box::new(src).start(chain.ring, EventSink::none()).unwrap();

    let node = env.node("test-mic");
    let publisher = services::publisher(&services::audio(&node).unwrap()).unwrap();
    let samples = signal(44_100);
    let t0 = MonotonicClock::now();
    let mut frames: Vec<(u64, Timestamp, Vec<f32>)> = Vec::new();
    let poll = |worker: &mut FrontendWorker, frames: &mut Vec<(u64, Timestamp, Vec<f32>)>| {
        worker.poll_each(|i, ts, f| frames.push((i, ts, f.to_vec())));
    };
    // 100 chunks of 441 samples (10 ms each), flow-controlled: never more than 8 queued.
    for (k, c) in samples.chunks(441).enumerate() {
        let ts = t0.add_nanos(k as u64 * 10_000_000);
        services::send(
            &publisher,
            AudioChunk::new(ts, k as u64, 44_100, 0, c).unwrap(),
        )
        .unwrap();
        if k % 8 == 7 {
            eventually("the source takes the chunks", || {
                stats.chunks.load(std::sync::atomic::Ordering::Relaxed) == k as u64 + 1
            });
            poll(&mut worker, &mut frames);
        }
    }
    eventually("all 100 chunks", || stats.counts().chunks == 100);
    poll(&mut worker, &mut frames);

    // The reference: the same front end over the same samples in one go.
    let fbank = FbankConfig::default();
    let mut fe = Frontend::new(
        44_100,
        fbank.clone(),
        Some(normaliser(&cfg, &fbank).unwrap()),
        "ref",
    )
    .unwrap();
    let mut want: Vec<Vec<f32>> = Vec::new();
    fe.push(&samples, |_, f| want.push(f.to_vec()));
    assert!(want.len() > 90, "{} reference frames", want.len());
    assert_eq!(frames.len(), want.len());
    for (i, ((idx, ts, got), w)) in frames.iter().zip(&want).enumerate() {
        assert_eq!(*idx, i as u64);
        assert_eq!(got, w, "frame {i} differs");
        // Frame i starts at sample 441 i: 10 ms after the previous one, on the chunks' clock.
        assert_eq!(*ts, t0.add_nanos(i as u64 * 10_000_000), "frame {i} time");
    }
    let c = stats.counts();
    assert_eq!(
        (c.samples, c.gaps, c.wrong_rate, c.invalid),
        (44_100, 0, 0, 0)
    );
    assert_eq!(worker.stats().gaps, 0);

    // Refused chunks: another rate, another channel, a NaN sample — counted, not pushed.
    let next = t0.add_nanos(1_000_000_000);
    let block = &samples[..441];
    services::send(
        &publisher,
        AudioChunk::new(next, 100, 48_000, 0, block).unwrap(),
    )
    .unwrap();
    services::send(
        &publisher,
        AudioChunk::new(next, 101, 44_100, 3, block).unwrap(),
    )
    .unwrap();
    let mut nan = block.to_vec();
    nan[7] = f32::NAN;
    services::send(
        &publisher,
        AudioChunk::new(next, 102, 44_100, 0, &nan).unwrap(),
    )
    .unwrap();
    eventually("the refused chunks are counted", || {
        let c = stats.counts();
        c.wrong_rate == 1 && c.other_channel == 1 && c.invalid == 1
    });
    assert_eq!(stats.counts().samples, 44_100);
    // A gap: sequence 103 and 104 never come (20 ms): counted, and the chain restarts.
    services::send(
        &publisher,
        AudioChunk::new(next, 102, 44_100, 0, block).unwrap(),
    )
    .unwrap();
    let later = next.add_nanos(30_000_000);
    services::send(
        &publisher,
        AudioChunk::new(later, 105, 44_100, 0, block).unwrap(),
    )
    .unwrap();
    eventually("the gap is counted", || stats.counts().gaps == 1);
    let c = stats.counts();
    assert_eq!((c.chunks, c.lost_samples), (102, 882));
    poll(&mut worker, &mut frames);
    assert_eq!(
        worker.stats().gaps,
        1,
        "the front end restarts after the gap"
    );
    handle.stop();
}

fn pattern(w: usize, h: usize, seed: u8) -> Vec<u8> {
    (0..w * h * 3)
        .map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed))
        .collect()
}

#[test]
fn ipc_camera_frames_reach_the_handoff_as_preprocessed() {
    let env = IpcEnv::new("ipccam");
    let cfg = DaemonConfig::embedded_default().unwrap();
    let mut chain = camera_chain(&SensorSpec::from_bundle(&cfg).unwrap()).unwrap();
    let stats = std::sync::Arc::new(IpcCameraStats::default());
    let mut cam = IpcCamera::open(&env.settings(), "awmd-camera", 112, 112, stats.clone()).unwrap();
    let node = env.node("test-camera");
    let publisher = services::camera_publisher(&services::camera(&node).unwrap()).unwrap();
    let mut reference = Preprocessor::new(PreprocessConfig {
        norm: Norm::ImageNet,
        ..PreprocessConfig::default()
    })
    .unwrap();
    let mut want = vec![0.0f32; reference.output_len()];
    let poll_until = |cam: &mut IpcCamera, chain: &mut awm_daemon::tick::CameraChain, n| {
        let mut got = 0;
        eventually("frames handed over", || {
            got += cam.poll(&mut chain.pre, &mut chain.tensor, &mut chain.tx);
            got >= n
        });
    };
    let check = |chain: &mut awm_daemon::tick::CameraChain, want: &[f32], ts: Timestamp| {
        let f = chain.rx.latest().expect("a frame in the handoff");
        assert_eq!(f.meta.ts, ts);
        assert_eq!((f.meta.width, f.meta.height), (112, 112));
        let got: Vec<f32> = f
            .data
            .chunks_exact(4)
            .map(|b| f32::from_ne_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        assert_eq!(got, want);
    };

    // A packed RGB8 frame.
    let rgb = pattern(112, 112, 1);
    let ts = Timestamp(1_000_000_000);
    services::send_camera_frame(
        &publisher,
        CameraFrameHeader::new(ts, 0, 112, 112, PixelFormat::Rgb8),
        &rgb,
    )
    .unwrap();
    poll_until(&mut cam, &mut chain, 1);
    reference.process(&rgb, 112, 112, &mut want).unwrap();
    check(&mut chain, &want, ts);

    // Refused: another size, another format; both counted, the handoff keeps the last frame.
    services::send_camera_frame(
        &publisher,
        CameraFrameHeader::new(Timestamp(2), 1, 64, 64, PixelFormat::Rgb8),
        &pattern(64, 64, 2),
    )
    .unwrap();
    let gray = vec![7u8; 112 * 112];
    services::send_camera_frame(
        &publisher,
        CameraFrameHeader::new(Timestamp(3), 2, 112, 112, PixelFormat::Gray8),
        &gray,
    )
    .unwrap();
    eventually("the refused frames are counted", || {
        cam.poll(&mut chain.pre, &mut chain.tensor, &mut chain.tx);
        let c = stats.counts();
        c.wrong_size == 1 && c.wrong_format == 1
    });
    assert!(!chain.rx.has_new());

    // A padded frame (stride = row + 4 bytes) after a sequence gap (3 and 4 missing).
    let rgb2 = pattern(112, 112, 9);
    let stride = 112 * 3 + 4;
    let mut padded = vec![0xAAu8; stride * 112];
    for (dst, src) in padded
        .chunks_exact_mut(stride)
        .zip(rgb2.chunks_exact(112 * 3))
    {
        dst[..112 * 3].copy_from_slice(src);
    }
    let mut h = CameraFrameHeader::new(Timestamp(5_000_000_000), 5, 112, 112, PixelFormat::Rgb8);
    h.stride = stride as u32;
    h.byte_len = (stride * 112) as u32;
    services::send_camera_frame(&publisher, h, &padded).unwrap();
    poll_until(&mut cam, &mut chain, 1);
    reference.process(&rgb2, 112, 112, &mut want).unwrap();
    check(&mut chain, &want, Timestamp(5_000_000_000));
    let c = stats.counts();
    assert_eq!(
        (c.frames, c.gaps, c.invalid, c.preprocess_errors),
        (2, 1, 0, 0)
    );
    // The handoff meta counts the frames delivered, from 0.
    assert_eq!(chain.rx.latest().unwrap().meta.seq, 1);
}

/// The embedded default with both sensors on IPC (112×112 frames, 44.1 kHz audio).
fn ipc_config() -> String {
    let text = EMBEDDED_DEFAULT
        .replace(
            "wav = \"audio/tests/golden/chirp_200_4000_2s.f32.wav\"",
            "source = \"ipc\"\nsample_rate = 44100",
        )
        .replace(
            "source = \"synthetic\"\nwidth = 640\nheight = 480",
            "source = \"ipc\"\nwidth = 112\nheight = 112",
        );
    assert!(text.contains("sample_rate = 44100") && text.contains("width = 112"));
    text
}

#[test]
fn awmd_runs_its_models_on_ipc_audio_and_camera_only_once_they_arrive() {
    let env = IpcEnv::new("awmdipc");
    let config = env.write_config("awmd.toml", &ipc_config());
    let node = env.node("test-sensors");
    let telemetry = services::subscriber(&services::telemetry(&node).unwrap()).unwrap();
    let mic = services::publisher(&services::audio(&node).unwrap()).unwrap();
    let camera = services::camera_publisher(&services::camera(&node).unwrap()).unwrap();
    let mut d = env.spawn(
        AWMD,
        &["--config".as_ref(), config.as_os_str()],
        "awmd",
        Stdio::null(),
    );

    // Ticking (telemetry), but with nothing published the window never fills: no model runs.
    let end = Instant::now() + TIMEOUT;
    let mut ticks = 0u64;
    while ticks < 10 {
        assert!(Instant::now() < end, "no telemetry:\n{}", env.log("awmd"));
        assert!(d.try_wait().is_none(), "awmd exited:\n{}", env.log("awmd"));
        while let Some(t) = services::receive(&telemetry).unwrap() {
            ticks += 1;
            assert_eq!(t.stage_ns[3], 0, "a model tick without audio: {t:?}");
        }
        std::thread::sleep(Duration::from_millis(5));
    }

    // Publish in real time: 10 ms chunks, a frame every 50 ms, until a tick runs the models.
    let samples = signal(44_100 * 20);
    let rgb = pattern(112, 112, 3);
    let t0 = MonotonicClock::now();
    let mut model_ticks = 0u64;
    let mut k = 0u64;
    let mut seq = 0u64;
    while model_ticks < 5 {
        assert!(
            Instant::now() < end && (k as usize + 1) * 441 <= samples.len(),
            "no model ticks after {k} chunks:\n{}",
            env.log("awmd")
        );
        assert!(d.try_wait().is_none(), "awmd exited:\n{}", env.log("awmd"));
        let due = t0.add_nanos((k + 1) * 10_000_000);
        while MonotonicClock::now() < due {
            std::thread::sleep(Duration::from_micros(500));
        }
        let first = t0.add_nanos(k * 10_000_000);
        let block = &samples[k as usize * 441..(k as usize + 1) * 441];
        services::send(&mic, AudioChunk::new(first, seq, 44_100, 0, block).unwrap()).unwrap();
        seq += 1;
        if k.is_multiple_of(5) {
            let h =
                CameraFrameHeader::new(MonotonicClock::now(), k / 5, 112, 112, PixelFormat::Rgb8);
            services::send_camera_frame(&camera, h, &rgb).unwrap();
        }
        if k == 50 {
            // One chunk of the wrong rate, in sequence: refused and counted, survived.
            let bad = AudioChunk::new(first, seq, 48_000, 0, block).unwrap();
            services::send(&mic, bad).unwrap();
            seq += 1;
        }
        k += 1;
        while let Some(t) = services::receive(&telemetry).unwrap() {
            if t.stage_ns[3] > 0 {
                model_ticks += 1;
            }
        }
    }
    let (status, _) = d.sigterm_and_wait();
    let log = env.log("awmd");
    assert!(status.success(), "awmd exit {status:?}:\n{log}");
    assert!(
        log.contains("ipc audio: chunks refused or missing") && log.contains("wrong_rate=1"),
        "the wrong-rate chunk was not reported:\n{log}"
    );
    let totals = log
        .lines()
        .find(|l| l.contains("ipc audio totals:"))
        .unwrap_or_else(|| panic!("no audio totals:\n{log}"));
    assert!(!totals.contains(" chunks=0 "), "{totals}");
    assert!(log.contains("ipc camera totals: frames="), "{log}");
    assert!(!log.contains("ipc camera totals: frames=0 "), "{log}");
}
