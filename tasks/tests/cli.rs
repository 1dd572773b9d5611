//! The `awm` binary, run as a user runs it.

use std::path::{Path, PathBuf};
use std::process::Command;

use awm_audio::npy::read_npy;
use awm_audio::wav::{read_wav, write_wav_f32, write_wav_int};

fn awm() -> Command {
    Command::new(env!("CARGO_BIN_EXE_awm"))
}

fn golden(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../audio/tests/golden")
        .join(name)
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("awm-cli-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "awm failed: {stderr}");
    String::from_utf8_lossy(&out.stdout).into_owned()
}

#[test]
fn fbank_of_the_golden_chirp_matches_torchaudio() {
    let out = tmp("chirp.npy");
    run_ok(
        awm()
            .arg("fbank")
            .arg(golden("chirp_200_4000_2s.f32.wav"))
            .arg("--out")
            .arg(&out),
    );
    let ours = read_npy(&out).unwrap();
    let reference = read_npy(&golden("chirp_200_4000_2s.fbank_torchaudio_f32.npy")).unwrap();
    assert_eq!(ours.shape, reference.shape);
    for (a, r) in ours.data.iter().zip(&reference.data) {
        let tol = if *r >= -8.0 { 5e-4 } else { 1e-2 };
        assert!((a - r).abs() <= tol, "{a} vs {r}");
    }
}

#[test]
fn fbank_resamples_other_rates_and_normalises_with_a_calibration() {
    // The chirp at 96 kHz, 24-bit, stereo (the signal in channel 1) must give nearly the same
    // features as the 44.1 kHz original after resampling.
    let chirp = read_wav(&golden("chirp_200_4000_2s.f32.wav"), 0)
        .unwrap()
        .samples;
    let n96 = chirp.len() * 96_000 / 44_100;
    let hi: Vec<i32> = (0..n96)
        .flat_map(|i| {
            let t = i as f64 / 96_000.0;
            let phase = 200.0 * t + 0.5 * (4000.0 - 200.0) / 2.0 * t * t;
            let s = 0.5 * (2.0 * std::f64::consts::PI * phase).sin();
            [0, (s * 8_388_607.0) as i32]
        })
        .collect();
    let wav96 = tmp("chirp96.wav");
    write_wav_int(&wav96, &hi, 96_000, 2, 24).unwrap();
    let out96 = tmp("chirp96.npy");
    run_ok(
        awm()
            .arg("fbank")
            .arg(&wav96)
            .args(["--channel", "1", "--out"])
            .arg(&out96),
    );
    let a = read_npy(&out96).unwrap();
    let b = read_npy(&golden("chirp_200_4000_2s.fbank_torchaudio_f32.npy")).unwrap();
    assert_eq!(a.shape, b.shape);
    // Away from the log floor the resampled features agree to a small fraction of a nat.
    let mut worst = 0.0f64;
    for (x, r) in a.data.iter().zip(&b.data) {
        if *r > -5.0 {
            worst = worst.max((x - r).abs());
        }
    }
    assert!(
        worst < 0.05,
        "96 kHz input deviates by {worst} nats from the 44.1 kHz reference"
    );

    // Calibrate on the folder, then normalise: values land in [-1, 1] and use the full range.
    let dir = tmp("calibset");
    std::fs::create_dir_all(&dir).unwrap();
    write_wav_f32(&dir.join("chirp.wav"), &chirp, 44_100).unwrap();
    let cal = tmp("calib.toml");
    let msg = run_ok(
        awm()
            .args(["calib", "audio"])
            .arg(&dir)
            .arg("--out")
            .arg(&cal),
    );
    assert!(msg.contains("1 files"), "{msg}");
    let outn = tmp("chirp-norm.npy");
    run_ok(
        awm()
            .arg("fbank")
            .arg(dir.join("chirp.wav"))
            .arg("--calib")
            .arg(&cal)
            .arg("--out")
            .arg(&outn),
    );
    let n = read_npy(&outn).unwrap();
    assert!(n.data.iter().all(|v| (-1.0..=1.0).contains(v)));
    let lo = n.data.iter().cloned().fold(f64::MAX, f64::min);
    let hi = n.data.iter().cloned().fold(f64::MIN, f64::max);
    assert!(
        (lo + 1.0).abs() < 1e-5 && (hi - 1.0).abs() < 1e-5,
        "{lo} {hi}"
    );
}

#[test]
fn bad_input_fails_with_a_message_naming_the_file() {
    let junk = tmp("junk.wav");
    std::fs::write(&junk, b"RIFF????WAVEjunk").unwrap();
    let out = awm()
        .arg("fbank")
        .arg(&junk)
        .arg("--out")
        .arg(tmp("x.npy"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("junk.wav"), "{err}");

    let odd = tmp("odd-rate.wav");
    write_wav_f32(&odd, &[0.0; 4000], 22_050).unwrap();
    let out = awm()
        .arg("fbank")
        .arg(&odd)
        .arg("--out")
        .arg(tmp("y.npy"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("22050") && err.contains("odd-rate.wav"),
        "{err}"
    );

    let out = awm()
        .arg("fbank")
        .arg(golden("chirp_200_4000_2s.f32.wav"))
        .arg("--calib")
        .arg(tmp("no-such-calib.toml"))
        .arg("--out")
        .arg(tmp("z.npy"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no-such-calib.toml"));
}

#[test]
fn devices_lists_both_kinds_without_failing_on_a_machine_without_hardware() {
    let out = run_ok(awm().arg("devices"));
    assert!(out.contains("audio capture devices"), "{out}");
    assert!(out.contains("video devices"), "{out}");
}
