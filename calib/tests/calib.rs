//! Computing, writing and loading the audio calibration, and the Python reader agreeing with it.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use awm_audio::FbankConfig;
use awm_audio::frontend::Frontend;
use awm_audio::source::Signal;
use awm_audio::wav::write_wav_f32;
use awm_calib::{
    AudioCalibration, CalibError, CalibrationFile, compute_audio_stats, load_normaliser,
};

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("awm-calib-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn sample_set(d: &Path) -> Vec<(PathBuf, Vec<f32>, u32)> {
    let a = Signal::Sine {
        freq: 440.0,
        amplitude: 0.5,
    }
    .render(44_100, 30_000);
    let b = Signal::Noise {
        seed: 3,
        amplitude: 0.2,
    }
    .render(96_000, 70_000);
    std::fs::create_dir_all(d.join("sub")).unwrap();
    let pa = d.join("a.wav");
    let pb = d.join("sub/b.WAV");
    write_wav_f32(&pa, &a, 44_100).unwrap();
    write_wav_f32(&pb, &b, 96_000).unwrap();
    std::fs::write(d.join("notes.txt"), "not audio").unwrap();
    vec![(pa, a, 44_100), (pb, b, 96_000)]
}

#[test]
fn statistics_cover_every_frame_of_every_file_through_the_front_end() {
    let d = dir("stats");
    let set = sample_set(&d);
    let cfg = FbankConfig::default();
    let stats = compute_audio_stats(&d, &cfg, 0).unwrap();
    assert_eq!(
        stats.files,
        vec!["a.wav".to_string(), "sub/b.WAV".to_string()]
    );
    let mut all = Vec::new();
    for (_, x, rate) in &set {
        let mut fe = Frontend::new(*rate, cfg.clone(), None, "t").unwrap();
        all.extend(fe.process_all(x));
    }
    assert_eq!(stats.frames as usize, all.len() / 128);
    let min = all.iter().cloned().fold(f32::MAX, f32::min) as f64;
    let max = all.iter().cloned().fold(f32::MIN, f32::max) as f64;
    let mean = all.iter().map(|&x| x as f64).sum::<f64>() / all.len() as f64;
    let std =
        (all.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / all.len() as f64).sqrt();
    assert_eq!((stats.min, stats.max), (min, max));
    assert!((stats.mean - mean).abs() < 1e-9 && (stats.std - std).abs() < 1e-6);
    let bin5: Vec<f64> = all.chunks(128).map(|f| f[5] as f64).collect();
    let m5 = bin5.iter().sum::<f64>() / bin5.len() as f64;
    assert!((stats.bin_mean[5] - m5).abs() < 1e-9);
    assert_eq!(
        stats.bin_max[5],
        bin5.iter().cloned().fold(f64::MIN, f64::max)
    );
}

#[test]
fn file_round_trips_and_the_normaliser_maps_the_range_to_plus_minus_one() {
    let d = dir("roundtrip");
    sample_set(&d);
    let cfg = FbankConfig::default();
    let stats = compute_audio_stats(&d, &cfg, 0).unwrap();
    let file = CalibrationFile::with_audio(AudioCalibration {
        fbank: cfg.clone(),
        stats: stats.clone(),
        clip: true,
    });
    let p = d.join("calib.toml");
    file.save(&p).unwrap();
    assert_eq!(CalibrationFile::load(&p).unwrap(), file);
    let n = load_normaliser(&p, &cfg).unwrap();
    let mut v = [
        stats.min as f32,
        stats.max as f32,
        ((stats.min + stats.max) / 2.0) as f32,
        1e9,
    ];
    n.apply(&mut v);
    assert!((v[0] + 1.0).abs() < 1e-6 && (v[1] - 1.0).abs() < 1e-6 && v[2].abs() < 1e-5);
    assert_eq!(v[3], 1.0, "clip");
}

#[test]
fn bad_files_are_refused_with_what_and_where() {
    let d = dir("bad");
    let p = d.join("c.toml");
    let cfg = FbankConfig::default();
    let e = load_normaliser(&d.join("missing.toml"), &cfg)
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing.toml"), "{e}");

    std::fs::write(
        &p,
        "format = \"awm-calibration\"\nversion = 1\ncolour = 3\n",
    )
    .unwrap();
    let e = load_normaliser(&p, &cfg).unwrap_err().to_string();
    assert!(
        e.contains("c.toml") && e.contains("colour"),
        "unknown key must be named: {e}"
    );

    std::fs::write(&p, "format = \"awm-calibration\"\nversion = 9\n").unwrap();
    let e = load_normaliser(&p, &cfg).unwrap_err().to_string();
    assert!(e.contains("version 9"), "{e}");

    std::fs::write(&p, "format = \"awm-calibration\"\nversion = 1\n").unwrap();
    let e = load_normaliser(&p, &cfg).unwrap_err().to_string();
    assert!(e.contains("no [audio] section"), "{e}");

    // Statistics computed with a different front end are refused.
    sample_set(&d);
    let stats = compute_audio_stats(&d, &cfg, 0).unwrap();
    let other = FbankConfig {
        n_mels: 64,
        ..cfg.clone()
    };
    let mut s64 = stats.clone();
    for v in [
        &mut s64.bin_min,
        &mut s64.bin_max,
        &mut s64.bin_mean,
        &mut s64.bin_std,
    ] {
        v.truncate(64);
    }
    CalibrationFile::with_audio(AudioCalibration {
        fbank: other,
        stats: s64,
        clip: true,
    })
    .save(&p)
    .unwrap();
    let e = load_normaliser(&p, &cfg).unwrap_err();
    assert!(
        matches!(
            e,
            CalibError::Mismatch {
                field: "n_mels",
                ..
            }
        ),
        "{e}"
    );

    // Per-bin arrays must match n_mels.
    let mut short = stats;
    short.bin_std.pop();
    CalibrationFile::with_audio(AudioCalibration {
        fbank: cfg.clone(),
        stats: short,
        clip: true,
    })
    .save(&p)
    .unwrap();
    let e = load_normaliser(&p, &cfg).unwrap_err().to_string();
    assert!(e.contains("bin_std has 127 values"), "{e}");

    let empty = dir("empty");
    let e = compute_audio_stats(&empty, &cfg, 0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("no WAV files"), "{e}");
}

#[test]
fn python_reader_normalises_to_the_same_numbers() {
    let d = dir("python");
    sample_set(&d);
    let cfg = FbankConfig::default();
    let stats = compute_audio_stats(&d, &cfg, 0).unwrap();
    let p = d.join("calib.toml");
    CalibrationFile::with_audio(AudioCalibration {
        fbank: cfg.clone(),
        stats,
        clip: true,
    })
    .save(&p)
    .unwrap();
    let values: Vec<f32> = (-40..40).map(|i| i as f32 * 0.5).collect();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/awm_calib.py");
    let mut child = Command::new("python3")
        .arg(&script)
        .arg(&p)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("python3 is needed for this test (installed by scripts/setup)");
    {
        let mut stdin = child.stdin.take().unwrap();
        for v in &values {
            writeln!(stdin, "{v}").unwrap();
        }
    }
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let py: Vec<f64> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| l.parse().unwrap())
        .collect();
    let mut ours = values.clone();
    load_normaliser(&p, &cfg).unwrap().apply(&mut ours);
    assert_eq!(py.len(), ours.len());
    for (i, (a, b)) in ours.iter().zip(&py).enumerate() {
        assert!(
            (*a as f64 - b).abs() < 1e-5,
            "value {i}: rust {a} python {b}"
        );
    }
    assert!(py.contains(&1.0) && py.contains(&-1.0), "range is clipped");
}
