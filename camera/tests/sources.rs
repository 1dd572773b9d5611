//! Sources: image-sequence ordering and looping, synthetic determinism, staleness, V4L2 errors.

use std::path::Path;
use std::time::Duration;

use awm_camera::source::synthetic::{decode_index, render};
use awm_camera::{
    CameraError, CameraSource, ImageSequenceConfig, ImageSequenceSource, PixelFormat, SourceSpec,
    SyntheticConfig, SyntheticSource, V4l2Config, V4l2Source, frame_handoff, list_video_devices,
    open_source, video_device_paths,
};
use awm_core::clock::ManualClock;
use awm_core::{Clock, Timestamp};

const Z: Duration = Duration::ZERO;

/// A `w×h` PNG whose every pixel is `(v, v, v)`.
fn write_png(path: &Path, w: u32, h: u32, v: u8) {
    let data = vec![v; (w * h * 3) as usize];
    let file = std::fs::File::create(path).unwrap();
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header().unwrap().write_image_data(&data).unwrap();
}

fn write_jpeg(path: &Path, w: u16, h: u16, v: u8) {
    let data = vec![v; w as usize * h as usize * 3];
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, 95)
        .encode(&data, w, h, jpeg_encoder::ColorType::Rgb)
        .unwrap();
    std::fs::write(path, out).unwrap();
}

/// Reads frames until `n` are delivered, returning the first pixel's value of each.
fn take(src: &mut dyn CameraSource, n: usize) -> Vec<u8> {
    let clock = ManualClock::new(Timestamp(0));
    let mut buf = Vec::new();
    let mut out = Vec::new();
    for _ in 0..n {
        let meta = src
            .next_frame(&clock, Z, &mut buf)
            .unwrap()
            .expect("unpaced source delivers");
        assert_eq!(buf.len(), meta.rgb_len());
        out.push(buf[0]);
    }
    out
}

#[test]
fn image_folder_plays_in_sorted_order_and_loops() {
    let dir = tempfile::tempdir().unwrap();
    // Written out of order; names sort as frame_000 < frame_001 < frame_002 < frame_010.
    write_png(&dir.path().join("frame_010.png"), 8, 6, 40);
    write_png(&dir.path().join("frame_000.png"), 8, 6, 10);
    write_jpeg(&dir.path().join("frame_002.JPG"), 8, 6, 30);
    write_png(&dir.path().join("frame_001.png"), 8, 6, 20);
    std::fs::write(dir.path().join("notes.txt"), "not an image").unwrap();

    let unpaced = ImageSequenceConfig {
        fps: 0.0,
        looped: true,
    };
    let mut src = ImageSequenceSource::open(dir.path(), unpaced).unwrap();
    assert_eq!(src.files().len(), 4);
    assert_eq!((src.info().width, src.info().height), (8, 6));
    let got = take(&mut src, 9);
    let close = |a: u8, b: u8| a.abs_diff(b) <= 2; // the JPEG frame is lossy
    let want = [10, 20, 30, 40, 10, 20, 30, 40, 10];
    assert!(got.iter().zip(want).all(|(&g, w)| close(g, w)), "{got:?}");

    // Not looped: four frames, then EndOfStream (and again on every later call).
    let mut once = ImageSequenceSource::open(
        dir.path(),
        ImageSequenceConfig {
            fps: 0.0,
            looped: false,
        },
    )
    .unwrap();
    assert_eq!(take(&mut once, 4).len(), 4);
    let clock = ManualClock::new(Timestamp(0));
    let mut buf = Vec::new();
    for _ in 0..2 {
        let e = once.next_frame(&clock, Z, &mut buf).unwrap_err();
        assert!(
            matches!(e, CameraError::EndOfStream { frames: 4, .. }),
            "{e}"
        );
    }

    // A glob over the same folder picks a subset.
    let glob = dir.path().join("frame_00?.png");
    let mut g = ImageSequenceSource::open(&glob, unpaced).unwrap();
    assert_eq!(take(&mut g, 3), [10, 20, 10]);
}

#[test]
fn single_image_and_pacing_on_a_manual_clock() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("one.png");
    write_png(&file, 4, 4, 77);
    let mut src = ImageSequenceSource::open(
        &file,
        ImageSequenceConfig {
            fps: 20.0,
            looped: true,
        },
    )
    .unwrap();
    assert_eq!(src.info().fps, Some(20.0));
    assert_eq!(src.info().native_format, PixelFormat::Rgb8);
    let clock = ManualClock::new(Timestamp(1_000_000_000));
    let mut buf = Vec::new();
    let m0 = src.next_frame(&clock, Z, &mut buf).unwrap().unwrap();
    assert_eq!((m0.seq, m0.ts, buf[0]), (0, Timestamp(1_000_000_000), 77));
    assert!(
        src.next_frame(&clock, Z, &mut buf).unwrap().is_none(),
        "next frame not due yet"
    );
    clock.advance(50_000_000);
    let m1 = src.next_frame(&clock, Z, &mut buf).unwrap().unwrap();
    assert_eq!((m1.seq, m1.ts), (1, Timestamp(1_050_000_000)));
}

#[test]
fn image_source_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = ImageSequenceConfig::default();
    let e = ImageSequenceSource::open(dir.path(), cfg).unwrap_err();
    assert!(matches!(e, CameraError::NoImages { .. }), "{e}");
    let e = ImageSequenceSource::open(dir.path().join("missing.png"), cfg).unwrap_err();
    assert!(e.to_string().contains("missing.png"), "{e}");

    write_png(&dir.path().join("a.png"), 4, 4, 1);
    write_png(&dir.path().join("b.png"), 6, 4, 2);
    let mut src = ImageSequenceSource::open(
        dir.path(),
        ImageSequenceConfig {
            fps: 0.0,
            looped: true,
        },
    )
    .unwrap();
    let clock = ManualClock::new(Timestamp(0));
    let mut buf = Vec::new();
    src.next_frame(&clock, Z, &mut buf).unwrap().unwrap();
    let e = src.next_frame(&clock, Z, &mut buf).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("b.png") && msg.contains("6x4") && msg.contains("4x4"),
        "{msg}"
    );

    std::fs::write(dir.path().join("c.png"), b"GIF89a-not-a-png").unwrap();
    let e = awm_camera::load_image_rgb(&dir.path().join("c.png"), &mut buf).unwrap_err();
    assert!(
        matches!(e, CameraError::UnknownImageFormat { .. }) && e.to_string().contains("c.png"),
        "{e}"
    );
    std::fs::write(dir.path().join("d.jpg"), [0xff, 0xd8, 0xff, 0xe0, 0, 16, 1]).unwrap();
    let e = awm_camera::load_image_rgb(&dir.path().join("d.jpg"), &mut buf).unwrap_err();
    assert!(
        matches!(e, CameraError::Jpeg { .. }) && e.to_string().contains("d.jpg"),
        "{e}"
    );
}

#[test]
fn synthetic_source_is_deterministic_and_encodes_the_index() {
    let cfg = SyntheticConfig {
        width: 64,
        height: 48,
        fps: 0.0,
    };
    let mut a = SyntheticSource::new(cfg).unwrap();
    let mut b = SyntheticSource::new(cfg).unwrap();
    let clock = ManualClock::new(Timestamp(5));
    let (mut fa, mut fb) = (Vec::new(), Vec::new());
    let mut prev: Option<Vec<u8>> = None;
    for n in 0..5u64 {
        let ma = a.next_frame(&clock, Z, &mut fa).unwrap().unwrap();
        let mb = b.next_frame(&clock, Z, &mut fb).unwrap().unwrap();
        assert_eq!(ma, mb);
        assert_eq!(fa, fb, "frame {n} differs between two identical sources");
        assert_eq!(ma.seq, n);
        assert_eq!(decode_index(&fa), Some(n as u32));
        let mut r = vec![0u8; fa.len()];
        render(n, 64, 48, &mut r).unwrap();
        assert_eq!(r, fa);
        if let Some(p) = &prev {
            assert_ne!(p, &fa, "the pattern moves");
        }
        prev = Some(fa.clone());
    }
    render(70_000, 64, 48, &mut fa).unwrap();
    assert_eq!(decode_index(&fa), Some(70_000));
    assert!(
        SyntheticSource::new(SyntheticConfig {
            width: 3,
            height: 2,
            fps: 0.0
        })
        .is_err()
    );
    assert!(
        SyntheticSource::new(SyntheticConfig {
            width: 8,
            height: 0,
            fps: 0.0
        })
        .is_err()
    );
    assert!(
        SyntheticSource::new(SyntheticConfig {
            width: 8,
            height: 8,
            fps: -3.0
        })
        .is_err()
    );
}

#[test]
fn a_camera_that_stops_is_seen_as_stale() {
    let mut src = open_source(&SourceSpec::Synthetic(SyntheticConfig {
        width: 16,
        height: 8,
        fps: 30.0,
    }))
    .unwrap();
    let info = src.info().clone();
    let (mut tx, mut rx) = frame_handoff(info.rgb_len());
    let clock = ManualClock::new(Timestamp(0));
    let max_age = Duration::from_millis(100);
    let mut buf = Vec::new();

    assert!(matches!(
        rx.latest_fresh(clock.now(), max_age),
        Err(CameraError::NoFrame)
    ));
    // Running: a frame every 33.3 ms, the consumer always sees a fresh one.
    for _ in 0..30 {
        if let Some(meta) = src.next_frame(&clock, Z, &mut buf).unwrap() {
            tx.publish(meta, &buf).unwrap();
        }
        let f = rx.latest_fresh(clock.now(), max_age).unwrap();
        assert!(f.meta.age_ns(clock.now()) < 40_000_000);
        clock.advance(10_000_000);
    }
    // The camera stops delivering; time goes on.
    let last_seq = rx.latest().unwrap().meta.seq;
    clock.advance(100_000_000);
    match rx.latest_fresh(clock.now(), max_age) {
        Err(CameraError::StaleFrame {
            seq,
            age_ms,
            max_age_ms,
        }) => {
            assert_eq!(seq, last_seq);
            assert!(age_ms > 100.0 && (max_age_ms - 100.0).abs() < 1e-9);
        }
        other => panic!("expected StaleFrame, got {other:?}"),
    }
    let f = rx.latest().unwrap();
    assert!(!f.is_new && f.meta.is_stale(clock.now(), max_age));
}

#[test]
fn missing_v4l2_device_lists_what_exists() {
    let cfg = V4l2Config {
        path: "/dev/video-awm-test-missing".into(),
        ..V4l2Config::default()
    };
    let e = V4l2Source::open(&cfg).unwrap_err();
    let CameraError::DeviceNotFound { ref available, .. } = e else {
        panic!("expected DeviceNotFound, got {e}");
    };
    let present = video_device_paths();
    if present.is_empty() {
        assert_eq!(available, "none");
    } else {
        assert!(available.contains(&present[0].display().to_string()));
    }
    let msg = e.to_string();
    assert!(
        msg.contains("/dev/video-awm-test-missing") && msg.contains("video devices present"),
        "{msg}"
    );
    // A path that exists but is no V4L2 node fails at QUERYCAP, naming it.
    let cfg = V4l2Config {
        path: "/dev/null".into(),
        ..V4l2Config::default()
    };
    let e = V4l2Source::open(&cfg).unwrap_err();
    assert!(
        matches!(
            e,
            CameraError::Ioctl {
                op: "VIDIOC_QUERYCAP",
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("/dev/null"));
    // Bad configuration is rejected before touching the device.
    let cfg = V4l2Config {
        format: PixelFormat::Rgb8,
        ..V4l2Config::default()
    };
    assert!(matches!(
        V4l2Source::open(&cfg),
        Err(CameraError::Config(_))
    ));
}

#[test]
fn list_video_devices_matches_dev_nodes() {
    let list = list_video_devices();
    let paths = video_device_paths();
    assert_eq!(list.len(), paths.len());
    for (d, p) in list.iter().zip(&paths) {
        assert_eq!(&d.path, p);
        assert!(d.error.is_some() || d.driver.is_some());
    }
}
