//! What `DeviceSource::open` / `start` and `list_input_devices` say when something is wrong, and
//! that none of it panics or hangs.
//!
//! Configuration errors need no device and run in this process. The device errors run in a child
//! process (this binary re-executed with an environment variable naming the case) so that ALSA's
//! configuration can be controlled: `HOME=<temp dir>` with an `.asoundrc`, or `ALSA_CONFIG_PATH`
//! pointing at an empty file for a system with no devices at all. [`device_errors_child_role`]
//! does nothing in a normal run.

use std::fs::File;
use std::process::{Command, Stdio};
use std::thread;
use std::time::{Duration, Instant};

use awm_audio::AudioError;
use awm_audio::device::{DeviceConfig, DeviceFormat, DeviceSource, list_input_devices};
use awm_audio::ring::sample_ring;
use awm_audio::source::{AudioSource, EventSink, SourceEvent};

const CASE_ENV: &str = "AWM_DEVICE_ERRORS_CASE";
const OK_MARK: &str = "AWM_DEVICE_ERRORS_CHILD_OK";
const CHILD_TIMEOUT: Duration = Duration::from_secs(120);

/// A linear-only PCM over `null`: any rate and channel count, integer formats only (no float),
/// no FIFO and no clock.
const ASOUNDRC: &str = "pcm.awm_l16 { type linear slave { pcm \"null\" format S16_LE } }\n";

fn cfg(name: &str, rate: u32, channels: u16, format: DeviceFormat) -> DeviceConfig {
    DeviceConfig::new(name, rate, channels, format)
}

// ---- configuration errors: no device needed -------------------------------------------------

#[test]
fn unsupported_rate_is_a_clear_unsupported_rate_error() {
    let err = DeviceSource::open(cfg("mic", 22_050, 1, DeviceFormat::I16)).unwrap_err();
    match &err {
        AudioError::UnsupportedRate {
            what,
            rate,
            supported,
        } => {
            assert_eq!(*rate, 22_050);
            assert!(what.contains("mic"), "{err}");
            assert!(
                supported.contains("44100") && supported.contains("48000"),
                "{err}"
            );
        }
        other => panic!("expected UnsupportedRate, got {other:?}"),
    }
    let msg = err.to_string();
    assert!(msg.contains("22050") && msg.contains("44100"), "{msg}");
}

#[test]
fn channel_out_of_range_is_a_config_error() {
    let mut c = cfg("mic", 48_000, 2, DeviceFormat::I16);
    c.channel = 2;
    match DeviceSource::open(c).unwrap_err() {
        AudioError::Config { why, .. } => {
            assert!(
                why.contains("channel 2") && why.contains("2 channel"),
                "{why}"
            )
        }
        other => panic!("expected Config, got {other:?}"),
    }
    let c = cfg("mic", 48_000, 0, DeviceFormat::I16);
    assert!(matches!(
        DeviceSource::open(c),
        Err(AudioError::Config { .. })
    ));
}

#[test]
fn other_bad_values_are_config_errors() {
    let mut c = cfg("mic", 48_000, 1, DeviceFormat::I16);
    c.buffer_frames = Some(0);
    assert!(matches!(c.validate(), Err(AudioError::Config { .. })));
    let mut c = cfg("mic", 48_000, 1, DeviceFormat::I16);
    c.reopen_backoff_ms = 0;
    assert!(matches!(c.validate(), Err(AudioError::Config { .. })));
    let mut c = cfg("mic", 48_000, 1, DeviceFormat::I16);
    c.reopen_backoff_max_ms = 10;
    assert!(matches!(c.validate(), Err(AudioError::Config { .. })));
    let c = cfg("  ", 48_000, 1, DeviceFormat::I16);
    assert!(matches!(c.validate(), Err(AudioError::Config { .. })));
    assert!(cfg("mic", 96_000, 8, DeviceFormat::F32).validate().is_ok());
}

#[test]
fn config_deserializes_with_defaults_and_rejects_unknown_fields() {
    let c: DeviceConfig = toml::from_str(
        r#"
        name = "hw:1,0"
        sample_rate = 48000
        channels = 2
        channel = 1
        format = "i24"
        "#,
    )
    .unwrap();
    assert_eq!(c.name, "hw:1,0");
    assert_eq!(c.format, DeviceFormat::I24);
    assert_eq!((c.channels, c.channel), (2, 1));
    assert_eq!(c.buffer_frames, None);
    assert_eq!((c.reopen_backoff_ms, c.reopen_backoff_max_ms), (100, 5000));
    c.validate().unwrap();

    let full: DeviceConfig = toml::from_str(
        r#"
        name = "mic"
        sample_rate = 44100
        channels = 1
        format = "f32"
        buffer_frames = 441
        reopen_backoff_ms = 50
        reopen_backoff_max_ms = 2000
        "#,
    )
    .unwrap();
    assert_eq!(full.buffer_frames, Some(441));
    assert_eq!(full.channel, 0);

    let unknown = toml::from_str::<DeviceConfig>(
        "name = \"mic\"\nsample_rate = 44100\nchannels = 1\nformat = \"i16\"\nrate = 1\n",
    );
    assert!(unknown.is_err());
    let bad_format = toml::from_str::<DeviceConfig>(
        "name = \"mic\"\nsample_rate = 44100\nchannels = 1\nformat = \"s16\"\n",
    );
    assert!(bad_format.is_err());
}

// ---- device errors in this process's own ALSA configuration ---------------------------------

#[test]
fn missing_device_here_lists_the_devices_that_exist() {
    let name = "awm-no-such-device";
    match DeviceSource::open(cfg(name, 44_100, 1, DeviceFormat::I16)) {
        Err(AudioError::Device { name: n, why }) => {
            assert_eq!(n, name);
            assert!(why.contains("no such ALSA capture device"), "{why}");
            if let Ok(devices) = list_input_devices() {
                for d in &devices {
                    assert!(why.contains(&d.name), "{} missing from: {why}", d.name);
                }
                if devices.is_empty() {
                    assert!(why.contains("none"), "{why}");
                }
            }
        }
        other => panic!("expected AudioError::Device, got {other:?}"),
    }
}

#[test]
fn list_input_devices_here_does_not_panic() {
    // Whatever this machine has (typically only ALSA's `null`): Ok with names, or a clear error.
    match list_input_devices() {
        Ok(devices) => {
            for d in devices {
                assert!(!d.name.is_empty());
                let _ = d.to_string();
            }
        }
        Err(e) => assert!(matches!(e, AudioError::Device { .. }), "{e:?}"),
    }
}

// ---- device errors under a controlled ALSA configuration (child processes) ------------------

fn run_child(case: &str) {
    let dir = tempfile::Builder::new()
        .prefix(&format!("awm-device-errors-{case}-"))
        .tempdir()
        .unwrap();
    std::fs::write(dir.path().join(".asoundrc"), ASOUNDRC).unwrap();
    let empty = dir.path().join("empty-alsa.conf");
    std::fs::write(&empty, "").unwrap();
    let out_path = dir.path().join("child.stdout");
    let err_path = dir.path().join("child.stderr");
    let mut cmd = Command::new(std::env::current_exe().unwrap());
    cmd.args([
        "--exact",
        "device_errors_child_role",
        "--nocapture",
        "--test-threads=1",
    ])
    .env(CASE_ENV, case)
    .env("HOME", dir.path())
    .env_remove("ALSA_CONFIG_PATH")
    .stdin(Stdio::null())
    .stdout(File::create(&out_path).unwrap())
    .stderr(File::create(&err_path).unwrap());
    if case == "no_devices" {
        // Replaces ALSA's whole configuration: no PCM is defined at all (not even `null`).
        cmd.env("ALSA_CONFIG_PATH", &empty);
    }
    let mut child = cmd.spawn().unwrap();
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
    assert!(
        status.is_some_and(|s| s.success()) && stdout.contains(&format!("{OK_MARK} {case}")),
        "case {case}: child {status:?} (None = killed after {CHILD_TIMEOUT:?})\n--- stdout ---\n\
         {stdout}\n--- stderr ---\n{stderr}"
    );
}

#[test]
fn missing_device_lists_the_asoundrc_devices() {
    run_child("missing");
}

#[test]
fn unsupported_format_lists_what_the_device_supports() {
    run_child("unsupported_format");
}

#[test]
fn wrong_ring_rate_is_refused_and_a_started_source_stops() {
    run_child("start_stop");
}

#[test]
fn no_devices_at_all_neither_hangs_nor_panics() {
    run_child("no_devices");
}

#[test]
fn device_errors_child_role() {
    let Ok(case) = std::env::var(CASE_ENV) else {
        return;
    };
    match case.as_str() {
        "missing" => {
            let err = DeviceSource::open(cfg("mic", 44_100, 1, DeviceFormat::I16)).unwrap_err();
            let AudioError::Device { name, why } = &err else {
                panic!("expected Device, got {err:?}");
            };
            assert_eq!(name, "mic");
            assert!(why.contains("awm_l16") && why.contains("null"), "{why}");
            println!("missing: {err}");
        }
        "unsupported_format" => {
            // The linear plugin converts between integer formats only.
            let err = DeviceSource::open(cfg("awm_l16", 44_100, 1, DeviceFormat::F32)).unwrap_err();
            let AudioError::Device { name, why } = &err else {
                panic!("expected Device, got {err:?}");
            };
            assert_eq!(name, "awm_l16");
            assert!(why.contains("does not support 1 ch 44100 Hz f32"), "{why}");
            assert!(
                why.contains("i16, 1-64 ch") && !why.contains("f32,"),
                "{why}"
            );
            println!("unsupported_format: {err}");
            // The integer formats open.
            for f in [DeviceFormat::I16, DeviceFormat::I24, DeviceFormat::I32] {
                DeviceSource::open(cfg("awm_l16", 48_000, 2, f)).unwrap();
            }
        }
        "start_stop" => {
            let source = DeviceSource::open(cfg("awm_l16", 44_100, 1, DeviceFormat::I16)).unwrap();
            let (producer, _consumer) = sample_ring(4096, 48_000);
            let err = Box::new(source)
                .start(producer, EventSink::none())
                .unwrap_err();
            assert!(matches!(err, AudioError::Config { .. }), "{err:?}");

            // `null` has no clock: capture runs flat out, delivering silence. It must start,
            // deliver and stop when asked.
            let source = DeviceSource::open(cfg("awm_l16", 44_100, 2, DeviceFormat::I16)).unwrap();
            let (producer, mut consumer) = sample_ring(1 << 16, 44_100);
            let (tx, rx) = std::sync::mpsc::sync_channel(64);
            let handle = Box::new(source)
                .start(producer, EventSink::new(tx))
                .unwrap();
            let mut buf = vec![1.0f32; 1024];
            let deadline = Instant::now() + Duration::from_secs(60);
            let n = loop {
                let (n, _) = consumer.pop(&mut buf);
                if n > 0 {
                    break n;
                }
                assert!(Instant::now() < deadline, "no samples from null in 60 s");
                thread::sleep(Duration::from_millis(5));
            };
            assert!(buf[..n].iter().all(|&x| x == 0.0));
            assert!(!handle.is_finished());
            handle.stop();
            let events: Vec<SourceEvent> = rx.try_iter().collect();
            assert!(
                matches!(events.first(), Some(SourceEvent::Started { .. })),
                "{events:?}"
            );
            println!("start_stop: events {events:?}");
        }
        "no_devices" => {
            let devices = list_input_devices().expect("an empty list, not an error");
            assert!(devices.is_empty(), "{devices:?}");
            let err = DeviceSource::open(cfg("mic", 44_100, 1, DeviceFormat::I16)).unwrap_err();
            let AudioError::Device { why, .. } = &err else {
                panic!("expected Device, got {err:?}");
            };
            assert!(why.contains("none"), "{why}");
            // "default" is always tried, and fails with a reason.
            let err = DeviceSource::open(cfg("default", 44_100, 1, DeviceFormat::I16)).unwrap_err();
            assert!(matches!(err, AudioError::Device { .. }), "{err:?}");
            println!("no_devices: {err}");
        }
        other => panic!("unknown case {other}"),
    }
    println!("{OK_MARK} {case}");
}
