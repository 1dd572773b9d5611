//! `awmd` on a real ALSA capture device (`[audio] source = "device"`), no sound card needed: a
//! fake microphone (`scripts/alsa-fifo-mic`, the ALSA `file` plugin reading a FIFO fed in real
//! time; the approach of `tests/tests/live_capture.rs`) plays a WAV, and the daemon runs its
//! whole chain on it.
//!
//! 1. The samples arrive exactly: the status line's `features=N/digest` (FNV-1a over every
//!    frame the daemon's front end wrote into the window) equals the digest of the first N
//!    frames the same front end computes from the WAV file offline (what `awm fbank` runs).
//! 2. The FIFO's writer is killed mid-run (the microphone is gone; the `file` plugin then
//!    returns stale data as fast as it is read): the capture callback refuses the runaway
//!    stream, the supervisor drops it (`device_errors`), the ticks skip (no policy run while
//!    the device is gone) and the streamer's overrun policy brings the commands to zero.
//! 3. The writer comes back: the capture reopens (`device_opens=2`) and the ticks run the
//!    models again.
//!
//! No timing is asserted: every wait is a generous timeout.

use std::process::Stdio;
use std::time::{Duration, Instant};

use awm_audio::FbankConfig;
use awm_audio::frontend::Frontend;
use awm_audio::wav::read_wav;
use awm_daemon::config::{DaemonConfig, EMBEDDED_DEFAULT};
use awm_daemon::ipc_sensors::FeatureDigest;
use awm_daemon::tick::normaliser;
use awm_ipc::{TwistCommand, services};
use awm_tests::{IpcEnv, Proc};

const AWMD: &str = env!("CARGO_BIN_EXE_awmd");
const TIMEOUT: Duration = Duration::from_secs(90);
const RATE: u32 = 44_100;

/// `key=value` of the newest status line of the log.
fn newest_status(log: &str) -> Option<&str> {
    log.lines().rev().find(|l| l.contains("status: ticks="))
}

fn field<'a>(line: &'a str, key: &str) -> Option<&'a str> {
    line.split_whitespace()
        .find_map(|t| t.strip_prefix(key)?.strip_prefix('='))
}

fn num(line: &str, key: &str) -> u64 {
    field(line, key)
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no {key}= in {line}"))
}

/// Waits until the newest status line satisfies `want`; returns it.
fn wait_status(env: &IpcEnv, d: &mut Proc, what: &str, want: impl Fn(&str) -> bool) -> String {
    let t0 = Instant::now();
    loop {
        let log = env.log("awmd");
        if let Some(l) = newest_status(&log)
            && want(l)
        {
            return l.to_owned();
        }
        assert!(
            d.try_wait().is_none(),
            "awmd exited while waiting for {what}:\n{log}"
        );
        assert!(
            t0.elapsed() < TIMEOUT,
            "{what} within {TIMEOUT:?}; awmd log:\n{log}\nmic log:\n{}",
            env.log("mic")
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn still(c: &TwistCommand) -> bool {
    c.linear.iter().chain(&c.angular).all(|v| v.abs() < 1e-9)
}

#[test]
fn awmd_captures_an_alsa_device_exactly_and_survives_it_going_away() {
    let env = IpcEnv::new("awmd-device");
    // 30 s of a chirp plus seeded noise, 16-bit mono (exact through the fake microphone).
    let wav = env.dir().join("mic.wav");
    awm_tests::chirp_wav(&wav, RATE, 30.0, 150.0, 6000.0, 5);

    let text = EMBEDDED_DEFAULT.replace(
        "wav = \"audio/tests/golden/chirp_200_4000_2s.f32.wav\"",
        "source = \"device\"\ndevice = \"mic\"\nsample_rate = 44100\nformat = \"i16\"\n\
         buffer_frames = 441",
    );
    assert!(text.contains("device = \"mic\""));
    let config = env.write_config("awmd.toml", &text);
    let cfg = DaemonConfig::load(&config).unwrap();

    let mut mic = env.start_fifo_mic(&wav);
    let node = env.node("test-watcher");
    let twist = services::subscriber(&services::twist_cmd(&node).unwrap()).unwrap();
    let mut cmd = env.command(AWMD);
    cmd.arg("--config")
        .arg(&config)
        .env("HOME", env.dir())
        .env_remove("ALSA_CONFIG_PATH");
    let mut d = env.spawn_command(cmd, "awmd", Stdio::null());

    // 1. Bit for bit: the daemon's frames are the offline front end's frames of the WAV.
    let line = wait_status(&env, &mut d, "3 s of features and a model tick", |l| {
        num(l, "ok") > 0
            && field(l, "features")
                .and_then(|f| f.split('/').next()?.parse::<u64>().ok())
                .is_some_and(|n| n >= 300)
    });
    let features = field(&line, "features").unwrap();
    let frames: usize = features.split('/').next().unwrap().parse().unwrap();
    let samples = read_wav(&wav, 0).unwrap().samples;
    let fbank = FbankConfig::default();
    let mut fe = Frontend::new(
        RATE,
        fbank.clone(),
        Some(normaliser(&cfg, &fbank).unwrap()),
        "offline",
    )
    .unwrap();
    let mut offline = Vec::new();
    fe.push(&samples, |_, f| offline.extend_from_slice(f));
    assert!(
        offline.len() >= frames * 128,
        "{} offline values",
        offline.len()
    );
    let want = FeatureDigest::of(&offline[..frames * 128], 128);
    assert_eq!(
        features,
        want.to_string(),
        "the daemon's first {frames} frames differ from the offline ones"
    );
    assert_eq!(num(&line, "device_errors"), 0, "{line}");
    eprintln!("exact: {line}");

    // 2. The microphone goes away: refused, dropped, no model tick, the commands go to zero.
    mic.sigkill();
    let line = wait_status(&env, &mut d, "the device's stream error", |l| {
        num(l, "device_errors") >= 1 && field(l, "streaming") == Some("false")
    });
    eprintln!("gone: {line}");
    let ok_gone = num(&line, "ok");
    let skipped = |l: &str| num(l, "skipped_stale_audio") + num(l, "skipped_bad_audio");
    let skipped_gone = skipped(&line);
    let t0 = Instant::now();
    let mut zeros = 0;
    while zeros < 10 {
        assert!(
            t0.elapsed() < TIMEOUT,
            "the commands did not come to zero without the microphone:\n{}",
            env.log("awmd")
        );
        while let Some(c) = services::receive(&twist).unwrap() {
            zeros = if still(&c) { zeros + 1 } else { 0 };
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let line = wait_status(&env, &mut d, "skipped ticks without the microphone", |l| {
        skipped(l) >= skipped_gone + 20
    });
    assert_eq!(
        num(&line, "ok"),
        ok_gone,
        "a tick ran the models while the microphone was gone: {line}"
    );
    assert!(num(&line, "device_frames") > 0);
    let log = env.log("awmd");
    assert!(
        log.contains("audio device: stream errors, xruns or runaway frames"),
        "no warning about the device:\n{log}"
    );

    // 3. It comes back: reopened, the models run again.
    drop(mic);
    let _mic = env.start_fifo_mic(&wav);
    let line = wait_status(&env, &mut d, "model ticks after the reopen", |l| {
        num(l, "device_opens") >= 2 && num(l, "ok") > ok_gone + 5
    });
    eprintln!("back: {line}");
    let (status, log) = d.sigterm_and_wait();
    assert!(status.success(), "awmd exit {status:?}:\n{log}");
}
