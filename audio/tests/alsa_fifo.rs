//! Real cpal/ALSA capture, no sound card needed: an asoundrc defines a capture PCM through the
//! ALSA `file` plugin whose `infile` is a FIFO, a writer thread feeds a known pattern into the FIFO
//! paced in real time, and the test asserts that [`DeviceSource`] delivers exactly that pattern
//! (the configured channel, converted to `f32`) into the ring.
//!
//! How it is made robust:
//!
//! * ALSA finds the asoundrc through `$HOME/.asoundrc`, and `HOME` is process-global, so each case
//!   runs in a child process: the test re-executes its own binary with `HOME=<temp dir>` and an
//!   environment variable naming the case; in that child, [`alsa_fifo_child_role`] does the work
//!   (in a normal run it does nothing). The parent waits with a generous timeout and requires the
//!   child's success marker, so a filter that matches nothing cannot pass silently.
//! * Every PCM open (config probing and device listing included) opens the FIFO again. The writer
//!   opens the FIFO `O_RDWR | O_NONBLOCK` once, before anything opens the PCM: the FIFO then always
//!   has a writer (a PCM open never blocks, a reader never sees EOF — after EOF the `file` plugin
//!   would return stale data) and always has a reader (the writer never gets EPIPE). What is
//!   written while only probes have it open stays in the pipe for the next reader, so nothing is
//!   lost between opens.
//! * The `file` plugin reads the FIFO once per period and fills what a short read leaves unread
//!   with stale data, so the writer writes exactly one period per `write` (atomic: at most
//!   `PIPE_BUF` bytes) and the device is opened with that period (`buffer_frames`).
//! * No timing is asserted: waits are bounded at a minute, the ring holds everything.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::sync_channel;
use std::thread;
use std::time::{Duration, Instant};

use awm_audio::convert::{I24, IntoF32};
use awm_audio::device::{DeviceConfig, DeviceFormat, DeviceSource, list_input_devices};
use awm_audio::ring::sample_ring;
use awm_audio::source::{AudioSource, EventSink, SourceEvent};
use awm_core::MonotonicClock;

const CASE_ENV: &str = "AWM_ALSA_FIFO_CASE";
const FIFO_ENV: &str = "AWM_ALSA_FIFO_PATH";
const OK_MARK: &str = "AWM_ALSA_FIFO_CHILD_OK";
const CHILD_TIMEOUT: Duration = Duration::from_secs(180);

#[derive(Debug, Clone, Copy)]
struct Case {
    name: &'static str,
    /// The ALSA format of the FIFO's raw frames (and of the PCM opened: no conversion).
    alsa_format: &'static str,
    format: DeviceFormat,
    channels: u16,
    channel: u16,
    rate: u32,
    /// Frames per period = per FIFO write.
    period: u32,
}

const CASES: [Case; 5] = [
    Case {
        name: "i16_mono_44100",
        alsa_format: "S16_LE",
        format: DeviceFormat::I16,
        channels: 1,
        channel: 0,
        rate: 44_100,
        period: 256,
    },
    Case {
        name: "i16_stereo_48000_ch1",
        alsa_format: "S16_LE",
        format: DeviceFormat::I16,
        channels: 2,
        channel: 1,
        rate: 48_000,
        period: 240,
    },
    Case {
        name: "i24_stereo_44100_ch1",
        alsa_format: "S24_LE",
        format: DeviceFormat::I24,
        channels: 2,
        channel: 1,
        rate: 44_100,
        period: 256,
    },
    Case {
        name: "i32_quad_96000_ch3",
        alsa_format: "S32_LE",
        format: DeviceFormat::I32,
        channels: 4,
        channel: 3,
        rate: 96_000,
        period: 256,
    },
    Case {
        name: "f32_mono_48000",
        alsa_format: "FLOAT_LE",
        format: DeviceFormat::F32,
        channels: 1,
        channel: 0,
        rate: 48_000,
        period: 480,
    },
];

impl Case {
    fn by_name(name: &str) -> Case {
        *CASES
            .iter()
            .find(|c| c.name == name)
            .unwrap_or_else(|| panic!("unknown case {name}"))
    }

    fn pcm(&self) -> String {
        format!("awmcap_{}", self.name)
    }

    fn asoundrc(&self, fifo: &Path) -> String {
        format!(
            "pcm.filecap {{ type file slave.pcm \"null\" file \"/dev/null\" infile \"{}\" \
             format \"raw\" }}\n\
             pcm.{} {{ type plug slave {{ pcm \"filecap\" format {} channels {} rate {} }} }}\n",
            fifo.display(),
            self.pcm(),
            self.alsa_format,
            self.channels,
            self.rate
        )
    }

    fn bytes_per_sample(&self) -> usize {
        match self.format {
            DeviceFormat::I16 => 2,
            _ => 4,
        }
    }

    fn frame_bytes(&self) -> usize {
        self.bytes_per_sample() * self.channels as usize
    }

    /// A per-channel counter pattern: bijective in `frame` modulo 2^bits, different per channel.
    fn code(frame: u64, ch: u16, bits: u32) -> u64 {
        (frame.wrapping_mul(2 * ch as u64 + 1) + ch as u64 * 12_345) & ((1u64 << bits) - 1)
    }

    /// Appends the raw little-endian bytes of sample (`frame`, `ch`).
    fn push_raw(&self, frame: u64, ch: u16, out: &mut Vec<u8>) {
        match self.format {
            DeviceFormat::I16 => {
                out.extend_from_slice(&(Self::code(frame, ch, 16) as u16 as i16).to_le_bytes())
            }
            DeviceFormat::I24 => out.extend_from_slice(&self.i24(frame, ch).to_le_bytes()),
            DeviceFormat::I32 => out.extend_from_slice(&Self::i32(frame, ch).to_le_bytes()),
            DeviceFormat::F32 => out.extend_from_slice(&Self::f32(frame, ch).to_le_bytes()),
        }
    }

    fn i24(&self, frame: u64, ch: u16) -> i32 {
        // 24 significant bits, sign-extended into the 32-bit container (S24_LE).
        (((Self::code(frame, ch, 24) as u32) << 8) as i32) >> 8
    }

    fn i32(frame: u64, ch: u16) -> i32 {
        // Low 8 bits zero, so the value is exact in f32.
        ((Self::code(frame, ch, 24) as u32) << 8) as i32
    }

    fn f32(frame: u64, ch: u16) -> f32 {
        Self::code(frame, ch, 24) as f32 / (1u32 << 23) as f32 - 1.0
    }

    /// What the ring must hold for frame `frame` of the configured channel.
    fn expected(&self, frame: u64) -> f32 {
        let ch = self.channel;
        match self.format {
            DeviceFormat::I16 => (Self::code(frame, ch, 16) as u16 as i16).into_f32(),
            DeviceFormat::I24 => I24(self.i24(frame, ch)).into_f32(),
            DeviceFormat::I32 => Self::i32(frame, ch).into_f32(),
            DeviceFormat::F32 => Self::f32(frame, ch),
        }
    }
}

fn mkfifo(path: &Path) {
    let c = std::ffi::CString::new(path.as_os_str().as_encoded_bytes()).unwrap();
    // SAFETY: `c` is a valid NUL-terminated path.
    let rc = unsafe { libc::mkfifo(c.as_ptr(), 0o600) };
    assert_eq!(
        rc,
        0,
        "mkfifo {}: {}",
        path.display(),
        std::io::Error::last_os_error()
    );
}

/// The parent side: a temp HOME with the asoundrc and the FIFO, then the child.
fn run_case(name: &str) {
    let case = Case::by_name(name);
    let dir = tempfile::Builder::new()
        .prefix(&format!("awm-alsa-fifo-{name}-"))
        .tempdir()
        .unwrap();
    let fifo = dir.path().join("mic.fifo");
    mkfifo(&fifo);
    std::fs::write(dir.path().join(".asoundrc"), case.asoundrc(&fifo)).unwrap();
    let out_path = dir.path().join("child.stdout");
    let err_path = dir.path().join("child.stderr");
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "alsa_fifo_child_role",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(CASE_ENV, name)
        .env(FIFO_ENV, &fifo)
        .env("HOME", dir.path())
        .env_remove("ALSA_CONFIG_PATH")
        .stdin(Stdio::null())
        .stdout(File::create(&out_path).unwrap())
        .stderr(File::create(&err_path).unwrap())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break Some(s);
        }
        if t0.elapsed() > CHILD_TIMEOUT {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        thread::sleep(Duration::from_millis(50));
    };
    let stdout = std::fs::read_to_string(&out_path).unwrap_or_default();
    let stderr = std::fs::read_to_string(&err_path).unwrap_or_default();
    let ok = status.is_some_and(|s| s.success()) && stdout.contains(&format!("{OK_MARK} {name} "));
    assert!(
        ok,
        "case {name}: child {} \n--- stdout ---\n{stdout}\n--- stderr ---\n{stderr}",
        match status {
            Some(s) => format!("exited with {s}"),
            None => format!("killed after {CHILD_TIMEOUT:?}"),
        }
    );
    // Show what the child measured (visible with --nocapture).
    for line in stdout
        .lines()
        .filter(|l| l.contains(&format!("case {name}:")) || l.contains(OK_MARK))
    {
        println!("{line}");
    }
}

#[test]
fn fifo_capture_i16_mono_44100() {
    run_case("i16_mono_44100");
}

#[test]
fn fifo_capture_i16_stereo_48000_channel_1() {
    run_case("i16_stereo_48000_ch1");
}

#[test]
fn fifo_capture_i24_stereo_44100_channel_1() {
    run_case("i24_stereo_44100_ch1");
}

#[test]
fn fifo_capture_i32_quad_96000_channel_3() {
    run_case("i32_quad_96000_ch3");
}

#[test]
fn fifo_capture_f32_mono_48000() {
    run_case("f32_mono_48000");
}

/// Writes the pattern, one period per `write`, paced at the case's rate. Returns when `stop`.
fn write_pattern(
    mut fifo: File,
    case: Case,
    stop: &AtomicBool,
    written: &AtomicU64,
) -> Result<(), String> {
    let period = case.period as u64;
    let chunk_bytes = case.period as usize * case.frame_bytes();
    assert!(
        chunk_bytes <= libc::PIPE_BUF,
        "a period must be one atomic pipe write"
    );
    let chunk = Duration::from_nanos(period * 1_000_000_000 / case.rate as u64);
    let mut buf = Vec::with_capacity(chunk_bytes);
    let mut frame = 0u64;
    let mut due = Instant::now();
    while !stop.load(Ordering::Acquire) {
        buf.clear();
        for f in frame..frame + period {
            for ch in 0..case.channels {
                case.push_raw(f, ch, &mut buf);
            }
        }
        loop {
            if stop.load(Ordering::Acquire) {
                return Ok(());
            }
            match fifo.write(&buf) {
                Ok(n) if n == buf.len() => break,
                Ok(n) => return Err(format!("short write of {n} of {} bytes", buf.len())),
                // The pipe is full (nobody reads yet, or the reader is behind): try again.
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    thread::sleep(Duration::from_millis(1))
                }
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(format!("write: {e}")),
            }
        }
        frame += period;
        written.store(frame, Ordering::Release);
        due += chunk;
        let now = Instant::now();
        if due > now {
            thread::sleep(due - now);
        } else if now - due > Duration::from_millis(100) {
            due = now; // fell behind (pipe full or a stalled vCPU): pace from here
        }
    }
    Ok(())
}

/// The child side; does nothing unless the parent set [`CASE_ENV`].
#[test]
fn alsa_fifo_child_role() {
    let Ok(name) = std::env::var(CASE_ENV) else {
        return;
    };
    let case = Case::by_name(&name);
    let fifo_path = PathBuf::from(std::env::var(FIFO_ENV).unwrap());

    // The writer end first, so that no PCM open ever blocks on the FIFO or reads EOF.
    let fifo = OpenOptions::new()
        .read(true)
        .write(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(&fifo_path)
        .unwrap();
    let stop_writer = Arc::new(AtomicBool::new(false));
    let written = Arc::new(AtomicU64::new(0));
    let writer = {
        let (stop, written) = (stop_writer.clone(), written.clone());
        thread::spawn(move || write_pattern(fifo, case, &stop, &written))
    };

    // The device is listed by its asoundrc name, with the configuration we need.
    let devices = list_input_devices().expect("list_input_devices");
    let names: Vec<&str> = devices.iter().map(|d| d.name.as_str()).collect();
    let mine = devices
        .iter()
        .find(|d| d.name == case.pcm())
        .unwrap_or_else(|| panic!("{} not among the listed devices {names:?}", case.pcm()));
    assert!(
        mine.error.is_none(),
        "probing {} failed: {:?}",
        mine.name,
        mine.error
    );
    assert!(
        mine.configs.iter().any(|c| c.channels == case.channels
            && c.device_format() == Some(case.format)
            && c.contains_rate(case.rate)),
        "{mine}"
    );
    println!(
        "case {name}: listed devices {names:?}; {}",
        mine.to_string().trim_end()
    );

    let mut cfg = DeviceConfig::new(case.pcm(), case.rate, case.channels, case.format);
    cfg.channel = case.channel;
    cfg.buffer_frames = Some(case.period);
    let source = DeviceSource::open(cfg).expect("DeviceSource::open");
    assert_eq!(source.info().sample_rate, case.rate);
    assert_eq!(source.info().channels, case.channels);
    assert_eq!(source.info().channel, case.channel);
    assert_eq!(source.info().format, case.format.as_str());

    let n_check = (case.rate / 2) as usize; // half a second of samples compared one by one
    let (producer, mut consumer) = sample_ring(1 << 20, case.rate);
    let (events_tx, events_rx) = sync_channel(256);
    let t_start = MonotonicClock::now();
    let handle = Box::new(source)
        .start(producer, EventSink::new(events_tx))
        .expect("start");

    let mut got: Vec<f32> = Vec::with_capacity(n_check + 8192);
    let mut buf = vec![0.0f32; 8192];
    let mut first_stamp = None;
    let deadline = Instant::now() + Duration::from_secs(60);
    while got.len() < n_check {
        let (n, index) = consumer.pop(&mut buf);
        if n == 0 {
            assert!(
                Instant::now() < deadline,
                "only {} of {n_check} samples arrived in 60 s (writer wrote {} frames)",
                got.len(),
                written.load(Ordering::Acquire)
            );
            thread::sleep(Duration::from_millis(2));
            continue;
        }
        if first_stamp.is_none() {
            assert_eq!(index, 0);
            first_stamp = Some(consumer.timestamp_of(index));
        }
        got.extend_from_slice(&buf[..n]);
    }
    let t_end = MonotonicClock::now();
    // Stop capture while the writer still feeds the FIFO (the file plugin blocks in read()).
    handle.stop();
    stop_writer.store(true, Ordering::Release);
    writer.join().unwrap().expect("writer");
    let events: Vec<SourceEvent> = events_rx.try_iter().collect();
    let frames_written = written.load(Ordering::Acquire);

    assert!(
        matches!(events.first(), Some(SourceEvent::Started { .. })),
        "events: {events:?}"
    );
    assert!(
        !events
            .iter()
            .any(|e| matches!(e, SourceEvent::Reopening { .. })),
        "the stream was reopened: {events:?}"
    );
    assert_eq!(consumer.overruns().samples, 0, "ring overrun");

    // Find where in the written sequence the capture starts (a leading offset is allowed), then
    // every following sample must be exactly the written one.
    let probe = got.len().min(8);
    let offset = (0..=frames_written)
        .find(|&f0| (0..probe).all(|i| got[i].to_bits() == case.expected(f0 + i as u64).to_bits()))
        .unwrap_or_else(|| {
            panic!(
                "the first samples {:?} are nowhere in the {} written frames (expected from 0: {:?})",
                &got[..probe],
                frames_written,
                (0..probe as u64).map(|f| case.expected(f)).collect::<Vec<_>>()
            )
        });
    for (i, &g) in got.iter().take(n_check).enumerate() {
        let want = case.expected(offset + i as u64);
        assert!(
            g.to_bits() == want.to_bits(),
            "sample {i} (frame {}): got {g}, want {want}; around it got {:?}",
            offset + i as u64,
            &got[i.saturating_sub(4)..(i + 4).min(got.len())]
        );
    }

    // The stamps lie on the monotonic clock between start and the end of collection (no timing
    // assertion beyond that: at most a few buffers before the callback).
    let first_stamp = first_stamp.unwrap();
    assert!(
        first_stamp.0 + 1_000_000_000 >= t_start.0 && first_stamp <= t_end,
        "first sample stamped {first_stamp:?}, start {t_start:?}, end {t_end:?}"
    );

    println!(
        "case {name}: {n_check} samples exact from written frame {offset}; writer wrote \
         {frames_written} frames; events {events:?}"
    );
    println!("{OK_MARK} {name} offset={offset}");
}
