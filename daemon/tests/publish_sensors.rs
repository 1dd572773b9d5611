//! `[ipc] publish_sensors`: `awmd` publishes the microphone and camera it owns on `awm/audio`
//! and `awm/camera`, real iceoryx2, real `awmd` processes, each test on its own root and
//! namespace (`awm_tests::IpcEnv`):
//!
//! * the bundled WAV (looped, paced in real time) and a 320×240 synthetic camera: the chunks a
//!   subscriber receives carry exactly the file's samples, in order, with no gap in the
//!   sequence, each stamped with its first sample's capture time (the WAV source's ideal clock);
//!   the frames come as captured (320×240 RGB8, not the model's input size; every pixel the
//!   synthetic pattern's frame) with increasing sequence and timestamps;
//! * a real ALSA capture device (the FIFO-fed `file` plugin of `scripts/alsa-fifo-mic`, as in
//!   `tests/awmd_device.rs`) playing a 16-bit WAV: the chunks carry exactly the WAV's samples
//!   from its first, in order, with no gap, stamped with increasing capture times;
//! * `publish_sensors = false`: awmd runs on both sensors and nothing is published;
//! * `[audio] source = "ipc"`: awmd takes this test's chunks and does not republish them (the
//!   only chunks on the service are the test's own), while its synthetic camera is published.
//!
//! No timing is asserted: every wait is a generous timeout.

use std::process::Stdio;
use std::time::{Duration, Instant};

use awm_core::{MonotonicClock, Timestamp};
use awm_daemon::config::EMBEDDED_DEFAULT;
use awm_ipc::{AUDIO_MAX_SAMPLES, AudioChunk, CameraFrameHeader, PixelFormat, Svc, services};
use awm_tests::{IpcEnv, Proc, root};
use iceoryx2::port::subscriber::Subscriber;

const AWMD: &str = env!("CARGO_BIN_EXE_awmd");
const TIMEOUT: Duration = Duration::from_secs(90);
const WAV: &str = "audio/tests/golden/chirp_200_4000_2s.f32.wav";
const CAMERA_DEFAULT: &str = "source = \"synthetic\"\nwidth = 640\nheight = 480\nfps = 30.0";
const CAMERA_SMALL: &str = "source = \"synthetic\"\nwidth = 320\nheight = 240\nfps = 30.0";

fn config(edit: impl Fn(String) -> String) -> String {
    assert!(EMBEDDED_DEFAULT.contains(CAMERA_DEFAULT));
    assert!(EMBEDDED_DEFAULT.contains("publish_sensors = true"));
    edit(EMBEDDED_DEFAULT.replace(CAMERA_DEFAULT, CAMERA_SMALL))
}

fn awmd(env: &IpcEnv, text: &str) -> Proc {
    let cfg = env.write_config("awmd.toml", text);
    env.spawn(
        AWMD,
        &["--config".as_ref(), cfg.as_os_str()],
        "awmd",
        Stdio::null(),
    )
}

fn num(line: &str, key: &str) -> u64 {
    line.split_whitespace()
        .find_map(|t| t.strip_prefix(key)?.strip_prefix('=')?.parse().ok())
        .unwrap_or_else(|| panic!("no {key}= in {line}"))
}

fn newest_status(env: &IpcEnv) -> Option<String> {
    env.log("awmd")
        .lines()
        .rev()
        .find(|l| l.contains("status: ticks="))
        .map(str::to_owned)
}

/// What the test subscribes to (created before awmd starts, so nothing is missed).
struct Subs {
    audio: Subscriber<Svc, AudioChunk, ()>,
    camera: Subscriber<Svc, [u8], CameraFrameHeader>,
    chunks: Vec<AudioChunk>,
    frames: Vec<CameraFrameHeader>,
    /// Per frame: the synthetic pattern's frame index read from its pixels, and whether every
    /// pixel equals that frame as the source renders it.
    pattern: Vec<(u32, bool)>,
    scratch: Vec<u8>,
}

impl Subs {
    fn new(node: &awm_ipc::AwmNode) -> Self {
        Self {
            audio: services::subscriber(&services::audio(node).unwrap()).unwrap(),
            camera: services::camera_subscriber(&services::camera(node).unwrap()).unwrap(),
            chunks: Vec::new(),
            frames: Vec::new(),
            pattern: Vec::new(),
            scratch: Vec::new(),
        }
    }

    fn pump(&mut self) {
        while let Some(c) = services::receive(&self.audio).expect("an invalid AudioChunk") {
            self.chunks.push(c);
        }
        while let Some(s) = self.camera.receive().unwrap() {
            let h = *s.user_header();
            h.check(s.payload().len()).expect("an invalid camera frame");
            let px = s.payload();
            let index = awm_camera::source::synthetic::decode_index(px).unwrap();
            self.scratch.resize(px.len(), 0);
            let same = awm_camera::source::synthetic::render(
                u64::from(index),
                h.width,
                h.height,
                &mut self.scratch,
            )
            .is_ok()
                && self.scratch == px;
            self.pattern.push((index, same));
            self.frames.push(h);
        }
    }

    /// Pumps until `f` holds, asserting awmd stays alive; panics after [`TIMEOUT`].
    fn until(&mut self, what: &str, env: &IpcEnv, d: &mut Proc, mut f: impl FnMut(&Self) -> bool) {
        let deadline = Instant::now() + TIMEOUT;
        loop {
            self.pump();
            if f(self) {
                return;
            }
            assert!(
                d.try_wait().is_none(),
                "awmd exited while waiting for {what}:\n{}",
                env.log("awmd")
            );
            assert!(
                Instant::now() < deadline,
                "{what}: not within {TIMEOUT:?}\n{}",
                env.log("awmd")
            );
            std::thread::sleep(Duration::from_millis(1));
        }
    }
}

fn stop(env: &IpcEnv, d: &mut Proc) {
    let (st, _) = d.sigterm_and_wait();
    assert!(st.success(), "awmd exit {st:?}:\n{}", env.log("awmd"));
}

#[test]
fn awmd_publishes_the_wav_it_plays_and_the_frames_it_captures() {
    let env = IpcEnv::new("pub-sensors");
    let wav = awm_audio::wav::read_wav(&root().join(WAV), 0).unwrap();
    let n = wav.samples.len();
    let rate = wav.sample_rate;
    let node = env.node("pub-test");
    let mut subs = Subs::new(&node);
    let t_start = MonotonicClock::now();
    let mut d = awmd(&env, &config(|t| t));
    // More than one pass through the (looped) file: 2 s of it, then 1.5 s more.
    let want = n + n * 3 / 4;
    subs.until("the WAV's samples and frames", &env, &mut d, |s| {
        s.chunks.iter().map(|c| c.count as usize).sum::<usize>() >= want && s.frames.len() >= 10
    });

    // Audio: sequence 0, 1, 2, … (no gap), full chunks, exactly the file's samples in order.
    let mut i = 0usize;
    for (k, c) in subs.chunks.iter().enumerate() {
        assert_eq!(c.header.sequence, k as u64, "a gap before chunk {k}");
        assert_eq!((c.sample_rate_hz, c.channel), (rate, 0), "chunk {k}");
        assert_eq!(c.count as usize, AUDIO_MAX_SAMPLES, "chunk {k} not full");
        for (j, x) in c.samples().iter().enumerate() {
            let want = wav.samples[(i + j) % n];
            assert_eq!(
                x.to_bits(),
                want.to_bits(),
                "chunk {k} sample {j} (file sample {})",
                (i + j) % n
            );
        }
        i += c.count as usize;
    }
    // Each chunk is stamped with its first sample's capture time: the WAV source's clock is
    // ideal (start + index / rate), so the stamps lie on that line (integer ns rounding aside).
    let t0 = subs.chunks[0].header.timestamp();
    assert!(t0 >= t_start, "a timestamp before the test started: {t0:?}");
    for (k, c) in subs.chunks.iter().enumerate() {
        let ideal = t0.0 as f64 + (k * AUDIO_MAX_SAMPLES) as f64 * 1e9 / f64::from(rate);
        let off = c.header.timestamp_ns as f64 - ideal;
        assert!(
            off.abs() <= 4.0,
            "chunk {k} stamped {off} ns off its sample clock"
        );
    }

    // Camera: as captured (the source's size, RGB8, packed), increasing sequence and time.
    for (k, h) in subs.frames.iter().enumerate() {
        assert_eq!((h.width, h.height, h.stride), (320, 240, 960), "frame {k}");
        assert_eq!(h.format(), Some(PixelFormat::Rgb8));
        assert!(h.header.timestamp() >= t_start);
    }
    for w in subs.frames.windows(2) {
        assert!(w[1].header.sequence > w[0].header.sequence, "{w:?}");
        assert!(w[1].header.timestamp_ns > w[0].header.timestamp_ns, "{w:?}");
    }
    assert_eq!(
        subs.frames[0].header.sequence, 0,
        "the first frame was not seen"
    );
    // Pixel for pixel the synthetic source's frames, in its order.
    assert!(subs.pattern.iter().all(|p| p.1), "{:?}", subs.pattern);
    for w in subs.pattern.windows(2) {
        assert!(w[1].0 > w[0].0, "{:?}", subs.pattern);
    }

    // The status line counts what went out.
    let line = newest_status(&env).expect("no status line");
    assert!(num(&line, "published_audio_chunks") > 0, "{line}");
    assert!(num(&line, "published_camera_frames") > 0, "{line}");
    assert_eq!(num(&line, "publish_errors"), 0, "{line}");
    assert_eq!(num(&line, "published_audio_gaps"), 0, "{line}");
    stop(&env, &mut d);
}

#[test]
fn with_publish_sensors_false_nothing_is_published() {
    let env = IpcEnv::new("pub-off");
    let node = env.node("pub-test");
    let mut subs = Subs::new(&node);
    let mut d = awmd(
        &env,
        &config(|t| t.replace("publish_sensors = true", "publish_sensors = false")),
    );
    // awmd hears and sees: its front end made frames, its camera thread delivered.
    let deadline = Instant::now() + TIMEOUT;
    let line = loop {
        subs.pump();
        if let Some(l) = newest_status(&env)
            && num(&l, "audio_frames") >= 100
            && num(&l, "camera_frames") >= 10
        {
            break l;
        }
        assert!(d.try_wait().is_none(), "awmd exited:\n{}", env.log("awmd"));
        assert!(
            Instant::now() < deadline,
            "awmd never ran:\n{}",
            env.log("awmd")
        );
        std::thread::sleep(Duration::from_millis(5));
    };
    subs.pump();
    assert!(
        subs.chunks.is_empty(),
        "{} chunks published",
        subs.chunks.len()
    );
    assert!(
        subs.frames.is_empty(),
        "{} frames published",
        subs.frames.len()
    );
    assert!(!line.contains("published_"), "{line}");
    stop(&env, &mut d);
}

#[test]
fn an_ipc_audio_source_is_not_republished_but_the_own_camera_is() {
    let env = IpcEnv::new("pub-ipc");
    let node = env.node("pub-test");
    let mut subs = Subs::new(&node);
    let publisher = services::publisher(&services::audio(&node).unwrap()).unwrap();
    let mut d = awmd(
        &env,
        &config(|t| {
            t.replace(
                &format!("wav = \"{WAV}\""),
                "source = \"ipc\"\nsample_rate = 44100",
            )
        }),
    );
    // Chunks of 441 samples (10 ms) in real time, each a distinct pattern; awmd's own camera
    // frames arrive meanwhile.
    let start = MonotonicClock::now();
    let mut sent: Vec<AudioChunk> = Vec::new();
    let deadline = Instant::now() + TIMEOUT;
    loop {
        let due = sent.len() as u64 * 10_000_000;
        if MonotonicClock::now().since(start) >= due {
            let k = sent.len();
            let s: Vec<f32> = (0..441)
                .map(|j| (((k * 441 + j) % 1000) as f32 / 1000.0 - 0.5) * 0.5)
                .collect();
            let c = AudioChunk::new(Timestamp(start.0 + due), k as u64, 44_100, 0, &s).unwrap();
            services::send(&publisher, c).unwrap();
            sent.push(c);
        }
        subs.pump();
        let heard = newest_status(&env).is_some_and(|l| num(&l, "audio_frames") >= 100);
        if heard && subs.frames.len() >= 10 {
            break;
        }
        assert!(d.try_wait().is_none(), "awmd exited:\n{}", env.log("awmd"));
        assert!(
            Instant::now() < deadline,
            "awmd never ran:\n{}",
            env.log("awmd")
        );
        std::thread::sleep(Duration::from_millis(1));
    }
    subs.pump();
    // Only this test's chunks are on the service (a subscriber of the test's own publisher sees
    // them): none from awmd.
    assert!(!subs.chunks.is_empty());
    for c in &subs.chunks {
        let mine = sent.get(c.header.sequence as usize);
        assert_eq!(
            mine,
            Some(c),
            "a chunk this test did not send: {:?}",
            c.header
        );
    }
    let line = newest_status(&env).unwrap();
    assert_eq!(num(&line, "published_audio_chunks"), 0, "{line}");
    assert!(num(&line, "published_camera_frames") > 0, "{line}");
    assert!(
        subs.frames
            .iter()
            .all(|h| (h.width, h.height) == (320, 240))
    );
    stop(&env, &mut d);
}

#[test]
fn awmd_publishes_what_an_alsa_microphone_delivers_exactly() {
    let env = IpcEnv::new("pub-device");
    // 20 s of a chirp plus seeded noise, 16-bit (exact through the fake microphone).
    let rate = 44_100;
    let wav = env.dir().join("mic.wav");
    awm_tests::chirp_wav(&wav, rate, 20.0, 200.0, 5000.0, 11);
    let samples = awm_audio::wav::read_wav(&wav, 0).unwrap().samples;

    let text = config(|t| {
        t.replace(
            &format!("wav = \"{WAV}\""),
            "source = \"device\"\ndevice = \"mic\"\nsample_rate = 44100\nformat = \"i16\"\n\
             buffer_frames = 441",
        )
    });
    assert!(text.contains("device = \"mic\""));
    let config = env.write_config("awmd.toml", &text);
    let _mic = env.start_fifo_mic(&wav);
    let node = env.node("pub-test");
    let mut subs = Subs::new(&node);
    let mut cmd = env.command(AWMD);
    cmd.arg("--config")
        .arg(&config)
        .env("HOME", env.dir())
        .env_remove("ALSA_CONFIG_PATH");
    let mut d = env.spawn_command(cmd, "awmd", Stdio::null());
    subs.until("3 s of the microphone", &env, &mut d, |s| {
        s.chunks.iter().map(|c| c.count as usize).sum::<usize>() >= 3 * rate as usize
    });
    let mut i = 0usize;
    for (k, c) in subs.chunks.iter().enumerate() {
        assert_eq!(c.header.sequence, k as u64, "a gap before chunk {k}");
        assert_eq!((c.sample_rate_hz, c.channel), (rate, 0));
        assert_eq!(c.count as usize, AUDIO_MAX_SAMPLES, "chunk {k} not full");
        for (j, x) in c.samples().iter().enumerate() {
            assert_eq!(
                x.to_bits(),
                samples[i + j].to_bits(),
                "chunk {k} sample {j} (file sample {})",
                i + j
            );
        }
        i += c.count as usize;
    }
    for w in subs.chunks.windows(2) {
        assert!(
            w[1].header.timestamp_ns > w[0].header.timestamp_ns,
            "{:?}",
            w[1].header
        );
    }
    let line = newest_status(&env).expect("no status line");
    assert_eq!(num(&line, "device_errors"), 0, "{line}");
    stop(&env, &mut d);
}
