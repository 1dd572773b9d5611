//! WAV decoding of every sample format, bad files, and the paced WAV and synthetic sources.

use std::path::PathBuf;
use std::sync::mpsc::sync_channel;
use std::time::{Duration, Instant};

use awm_audio::ring::sample_ring;
use awm_audio::source::{
    AudioSource, EventSink, Pacing, Signal, SourceEvent, SyntheticSource, WavSource,
};
use awm_audio::wav::{read_wav, write_wav_f32, write_wav_int};
use awm_core::MonotonicClock;

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("awm-wav-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn every_integer_format_decodes_the_chosen_channel() {
    for bits in [8u16, 16, 24, 32] {
        let full = 1i64 << (bits - 1);
        // Three channels; channel 1 carries a ramp of known fractions of full scale.
        let frames: Vec<[i64; 3]> = (0..100).map(|i| [7, (i - 50) * full / 64, -3]).collect();
        let interleaved: Vec<i32> = frames.iter().flatten().map(|&v| v as i32).collect();
        let p = tmp(&format!("i{bits}.wav"));
        write_wav_int(&p, &interleaved, 96_000, 3, bits).unwrap();
        let w = read_wav(&p, 1).unwrap();
        assert_eq!((w.sample_rate, w.channels), (96_000, 3));
        assert_eq!(w.samples.len(), 100);
        for (i, &s) in w.samples.iter().enumerate() {
            let expect = (i as f32 - 50.0) / 64.0;
            assert!(
                (s - expect).abs() < 1e-6,
                "{bits}-bit sample {i}: {s} vs {expect}"
            );
        }
    }
}

#[test]
fn float_wav_round_trips() {
    let p = tmp("f32.wav");
    let x: Vec<f32> = (0..1000).map(|i| (i as f32 * 0.01).sin()).collect();
    write_wav_f32(&p, &x, 192_000).unwrap();
    let w = read_wav(&p, 0).unwrap();
    assert_eq!(w.samples, x);
    assert_eq!(w.format, "f32");
    assert_eq!(w.sample_rate, 192_000);
}

#[test]
fn bad_files_get_errors_that_name_the_file() {
    let missing = tmp("does-not-exist.wav");
    let e = read_wav(&missing, 0).unwrap_err().to_string();
    assert!(e.contains("does-not-exist.wav"), "{e}");

    let text = tmp("not-a-wav.wav");
    std::fs::write(&text, b"this is not audio at all, just some text").unwrap();
    let e = read_wav(&text, 0).unwrap_err().to_string();
    assert!(
        e.contains("not-a-wav.wav") && e.contains("not a readable WAV"),
        "{e}"
    );

    let empty_file = tmp("zero-bytes.wav");
    std::fs::write(&empty_file, b"").unwrap();
    assert!(read_wav(&empty_file, 0).is_err());

    let no_samples = tmp("no-samples.wav");
    write_wav_f32(&no_samples, &[], 44_100).unwrap();
    let e = read_wav(&no_samples, 0).unwrap_err().to_string();
    assert!(e.contains("no samples"), "{e}");

    let good = tmp("to-truncate.wav");
    write_wav_int(&good, &vec![1000; 4000], 48_000, 1, 16).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let cut = tmp("truncated.wav");
    std::fs::write(&cut, &bytes[..bytes.len() - 3001]).unwrap();
    let e = read_wav(&cut, 0).unwrap_err().to_string();
    assert!(
        e.contains("truncated") && e.contains("truncated.wav"),
        "{e}"
    );

    let e = read_wav(&good, 1).unwrap_err().to_string();
    assert!(e.contains("channel 1"), "{e}");
}

#[test]
fn as_fast_as_possible_never_drops_and_reports_end_of_stream() {
    let p = tmp("fast.wav");
    let x: Vec<f32> = (0..50_000).map(|i| (i % 1000) as f32 / 1000.0).collect();
    write_wav_f32(&p, &x, 48_000).unwrap();
    let src = WavSource::open(&p, 0, Pacing::AsFastAsPossible, false).unwrap();
    // A ring much smaller than the file: the source must wait for space, not overrun.
    let (tx, mut rx) = sample_ring(2048, 48_000);
    let (etx, erx) = sync_channel(16);
    let handle = Box::new(src).start(tx, EventSink::new(etx)).unwrap();
    let mut got = Vec::new();
    let mut buf = [0.0f32; 512];
    let deadline = Instant::now() + Duration::from_secs(30);
    while got.len() < x.len() && Instant::now() < deadline {
        let (n, _) = rx.pop(&mut buf);
        got.extend_from_slice(&buf[..n]);
        if n == 0 {
            std::thread::sleep(Duration::from_millis(1));
        }
    }
    assert_eq!(got, x);
    assert_eq!(rx.overruns().samples, 0);
    handle.join();
    let events: Vec<SourceEvent> = erx.try_iter().collect();
    assert!(
        matches!(events.first(), Some(SourceEvent::Started { .. })),
        "{events:?}"
    );
    assert!(
        events.iter().any(|e| matches!(
            e,
            SourceEvent::EndOfStream {
                samples: 50_000,
                ..
            }
        )),
        "{events:?}"
    );
}

#[test]
fn real_time_pacing_never_delivers_a_sample_before_its_capture_time() {
    let p = tmp("paced.wav");
    let x: Vec<f32> = (0..4410).map(|i| i as f32 / 4410.0).collect(); // 100 ms
    write_wav_f32(&p, &x, 44_100).unwrap();
    let src = WavSource::open(&p, 0, Pacing::RealTime, false).unwrap();
    let (tx, mut rx) = sample_ring(1 << 14, 44_100);
    let handle = Box::new(src).start(tx, EventSink::none()).unwrap();
    let mut got = 0usize;
    let mut buf = [0.0f32; 4410];
    let mut stamps = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(30);
    while got < x.len() && Instant::now() < deadline {
        let (n, first) = rx.pop(&mut buf);
        if n == 0 {
            std::thread::sleep(Duration::from_micros(500));
            continue;
        }
        let now = MonotonicClock::now();
        // Causality: the newest sample we hold was captured no later than now.
        let newest = rx.timestamp_of(first + n as u64 - 1);
        assert!(
            newest <= now,
            "sample {} delivered before it was captured",
            first + n as u64
        );
        assert_eq!(&buf[..n], &x[got..got + n]);
        stamps.push((first, rx.timestamp_of(first)));
        got += n;
    }
    assert_eq!(got, x.len());
    // Stamps are spaced exactly at the sample rate.
    let (i0, t0) = stamps[0];
    for &(i, t) in &stamps {
        assert_eq!(t.since(t0), (i - i0) * 1_000_000_000 / 44_100);
    }
    handle.join();
}

#[test]
fn looped_source_repeats_and_synthetic_source_is_deterministic() {
    let p = tmp("loop.wav");
    let x: Vec<f32> = (0..700).map(|i| i as f32).collect();
    write_wav_f32(&p, &x, 44_100).unwrap();
    let src = WavSource::open(&p, 0, Pacing::AsFastAsPossible, true).unwrap();
    let (tx, mut rx) = sample_ring(4096, 44_100);
    let handle = Box::new(src).start(tx, EventSink::none()).unwrap();
    let mut got = Vec::new();
    let mut buf = [0.0f32; 256];
    while got.len() < 2500 {
        let (n, _) = rx.pop(&mut buf);
        got.extend_from_slice(&buf[..n]);
        std::thread::yield_now();
    }
    handle.stop();
    for (i, &v) in got.iter().enumerate() {
        assert_eq!(v, (i % 700) as f32, "looped sample {i}");
    }

    let signal = Signal::Noise {
        seed: 7,
        amplitude: 0.5,
    };
    let expect = signal.render(48_000, 5000);
    let src = SyntheticSource::new(signal, 48_000, Some(5000), Pacing::AsFastAsPossible, false);
    let (tx, mut rx) = sample_ring(8192, 48_000);
    Box::new(src).start(tx, EventSink::none()).unwrap().join();
    let mut out = vec![0.0f32; 8192];
    let (n, _) = rx.pop(&mut out);
    assert_eq!(&out[..n], &expect[..]);
    assert!(expect.iter().all(|v| v.abs() <= 0.5) && expect.iter().any(|v| v.abs() > 0.4));
}

#[test]
fn a_ring_of_the_wrong_rate_is_refused() {
    let src = SyntheticSource::new(Signal::Silence, 48_000, None, Pacing::RealTime, false);
    let (tx, _rx) = sample_ring(1024, 44_100);
    let e = Box::new(src)
        .start(tx, EventSink::none())
        .unwrap_err()
        .to_string();
    assert!(e.contains("48000") && e.contains("44100"), "{e}");
}
