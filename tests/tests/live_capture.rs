//! Three processes: a fake microphone (`scripts/alsa-fifo-mic` feeding a real ALSA capture PCM
//! through a FIFO, in real time), `awm capture` recording from that device through the daemon's
//! real-time front end, and `awm fbank` computing the same WAV offline. The live features must be
//! bit-identical to the offline ones: the samples arrive exactly and both paths run the same code.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use awm_audio::npy::read_npy;
use awm_tests::{bin, root, tmpdir};

struct KillOnDrop(Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn run_live_capture(rate: u32, period: u32, name: &str) {
    let dir = tmpdir(name);
    // 3 s of a chirp plus seeded noise, 16-bit mono.
    let wav = dir.join("signal.wav");
    awm_tests::chirp_wav(&wav, rate, 3.0, 150.0, 6000.0, 11);

    let mic = Command::new(root().join("scripts/alsa-fifo-mic"))
        .arg(&dir)
        .args([
            "--name",
            "mic",
            "--rate",
            &rate.to_string(),
            "--channels",
            "1",
        ])
        .args(["--format", "S16_LE", "--period", &period.to_string()])
        .arg("--wav")
        .arg(&wav)
        .stdout(Stdio::null())
        .spawn()
        .expect("start scripts/alsa-fifo-mic (python3)");
    let _mic = KillOnDrop(mic);
    let asoundrc = dir.join(".asoundrc");
    let t0 = Instant::now();
    while !asoundrc.exists() && t0.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        asoundrc.exists(),
        "the fake microphone did not set up {}",
        asoundrc.display()
    );

    let live = dir.join("live.npy");
    let out = Command::new(bin("awm"))
        .env("HOME", &dir)
        .args(["capture", "--device", "mic", "--rate", &rate.to_string()])
        .args(["--format", "i16", "--buffer-frames", &period.to_string()])
        .args(["--seconds", "2"])
        .arg("--out")
        .arg(&live)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "awm capture failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let msg = String::from_utf8_lossy(&out.stdout);
    assert!(msg.contains("0 gaps"), "{msg}");

    let offline = dir.join("offline.npy");
    let out = Command::new(bin("awm"))
        .arg("fbank")
        .arg(&wav)
        .arg("--out")
        .arg(&offline)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let a = read_npy(&live).unwrap();
    let b = read_npy(&offline).unwrap();
    assert_eq!(a.shape, vec![200, 128]);
    // The live stream starts at the WAV's first sample (the fake microphone starts there and the
    // capture loses nothing), so frame k of both must be the same, bit for bit.
    let rows = a.shape[0];
    for k in 0..rows {
        let la = &a.data[k * 128..(k + 1) * 128];
        let lb = &b.data[k * 128..(k + 1) * 128];
        assert_eq!(
            la, lb,
            "{rate} Hz: live frame {k} differs from the offline frame"
        );
    }
}

#[test]
fn live_capture_at_44k1_matches_offline_features() {
    run_live_capture(44_100, 441, "44k1");
}

#[test]
fn live_capture_at_48k_through_the_resampler_matches_offline_features() {
    run_live_capture(48_000, 480, "48k");
}
