//! Write → read: every frame, image, audio sample, label, drop and gap comes back as written;
//! a reopened dataset appends; an aborted episode leaves no trace; `check` finds nothing wrong.

mod common;

use awm_record::{
    AudioSamples, Dataset, DatasetReader, FrameRow, Label, RecordError, check, decode_png,
};
use common::*;

#[test]
fn frames_audio_and_tables_read_back_as_written() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    drop(two_episodes(&dir));

    let rd = DatasetReader::open(&dir).unwrap();
    assert_eq!(rd.info().codebase_version, "v3.0");
    assert_eq!(rd.info().total_episodes, 2);
    assert_eq!(rd.info().total_frames, 53);
    assert_eq!(rd.tasks(), ["pour the water", "fill the bottle"]);
    let eps = rd.episodes();
    assert_eq!((eps[0].length, eps[1].length), (30, 23));
    assert_eq!(
        (eps[1].dataset_from_index, eps[1].dataset_to_index),
        (30, 53)
    );
    assert_eq!(
        (eps[0].label, eps[1].label),
        (Label::Success, Label::Failure)
    );
    assert_eq!(eps[1].drops.camera, 1);
    assert_eq!(eps[0].start_ns, frame_ns(0, 0));

    for ep in eps {
        let e = ep.episode_index;
        let frames = rd.read_frames(e, true).unwrap();
        assert_eq!(frames.len() as u64, ep.length);
        for (i, f) in frames.iter().enumerate() {
            let i = i as u64;
            assert_eq!(f.frame_index, i as i64);
            assert_eq!(f.index, (ep.dataset_from_index + i) as i64);
            assert_eq!(f.episode_index, e as i64);
            assert_eq!(f.task_index, e as i64);
            assert!((f.timestamp - i as f64 / f64::from(FPS)).abs() < 1e-6);
            assert_eq!(f.monotonic_ns, frame_ns(e, i));
            assert_eq!(f.state, state(e, i));
            assert_eq!(f.action, action(e, i));
            assert_eq!(f.executed, executed(e, i));
            assert_eq!(f.arm_mode, arm_mode(i));
            let (w, h, rgb) = decode_png(f.image_png.as_ref().unwrap()).unwrap();
            assert_eq!((w, h), (W, H));
            assert_eq!(rgb, image(e, i), "episode {e} frame {i}: image");
        }
    }

    // Audio: episode 0 whole; episode 1 without block 5, which is counted, not filled.
    let a0 = rd.read_audio(0).unwrap();
    let blocks0 = (30 * RATE as usize / FPS as usize).div_ceil(BLOCK);
    assert_eq!(a0.samples.len(), blocks0 * BLOCK);
    assert!(
        a0.samples
            .iter()
            .enumerate()
            .all(|(n, &s)| s == sample(0, n as u64))
    );
    let m0 = eps[0].audio.as_ref().unwrap();
    assert_eq!((m0.dropped_samples, m0.gaps.len()), (0, 0));
    assert_eq!(m0.first_sample_ns, frame_ns(0, 0) - 2_000_000);
    assert_eq!(m0.sample_rate, RATE);

    let a1 = rd.read_audio(1).unwrap();
    let m1 = eps[1].audio.as_ref().unwrap();
    let blocks1 = (23 * RATE as usize / FPS as usize).div_ceil(BLOCK);
    assert_eq!(a1.samples.len(), (blocks1 - 1) * BLOCK);
    assert_eq!(m1.dropped_samples, BLOCK as u64);
    assert_eq!(m1.gaps.len(), 1);
    assert_eq!(
        (m1.gaps[0].at, m1.gaps[0].missing),
        (5 * BLOCK as u64, BLOCK as u64)
    );
    // After the gap the WAV goes on with block 6's samples.
    assert_eq!(a1.samples[5 * BLOCK], sample(1, 6 * BLOCK as u64));

    let rep = check(&dir);
    assert!(rep.ok(), "{:#?}", rep.errors);
    assert_eq!(rep.total_frames, 53);
    assert_eq!(rep.total_dropped_samples, BLOCK as u64);
    assert!(
        (rep.max_audio_sync_error_ms - 2.0).abs() < 1e-6,
        "{}",
        rep.max_audio_sync_error_ms
    );
    assert_eq!(rep.episodes[1].audio.as_ref().unwrap().gaps, 1);
    // Frames were 50 ms apart with up to 2 ms of jitter.
    assert!((rep.episodes[0].max_frame_interval_error_ms - 2.0).abs() < 1e-6);
    assert_eq!(rep.episodes[0].frame_gaps, 0);
    assert!(rep.interrupted.is_empty() && rep.staging.is_empty());

    // stats.json counts every frame.
    let stats: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("meta/stats.json")).unwrap()).unwrap();
    assert_eq!(stats["observation.state"]["count"][0], 53);
    assert_eq!(stats["frame_index"]["max"][0], 29.0);
    assert_eq!(
        stats["observation.images.camera"]["mean"]
            .as_array()
            .unwrap()
            .len(),
        3
    );
}

#[test]
fn reopened_dataset_appends_and_abort_leaves_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    drop(two_episodes(&dir));

    let mut ds = Dataset::open_or_create(&dir, config(true)).unwrap();
    assert!(ds.recovered().is_empty());
    // An aborted episode: its index is given to the next one.
    let mut ep = ds.begin_episode("pour the water").unwrap();
    push_frame(&mut ep, 2, 0);
    ep.abort().unwrap();
    record_episode(
        &mut ds,
        2,
        "pour the water",
        12,
        Label::Unlabelled,
        None,
        &[],
    );
    // An episode without frames is refused, and discarded.
    let ep = ds.begin_episode("nothing").unwrap();
    let err = ep.finish(Label::Success).unwrap_err();
    assert!(err.to_string().contains("no frames"), "{err}");
    // An episode recorded with awmd's teleop lag: the largest noted is kept.
    record_episode(
        &mut ds,
        3,
        "pour the water",
        6,
        Label::Failure,
        None,
        &[120, 250, 0],
    );
    drop(ds);

    let rd = DatasetReader::open(&dir).unwrap();
    assert_eq!(rd.episodes().len(), 4);
    let lags: Vec<u32> = rd.episodes().iter().map(|e| e.lag_ms).collect();
    assert_eq!(lags, [0, 0, 0, 250]);
    assert_eq!(
        rd.tasks().len(),
        2,
        "the task of episode 2 was already there"
    );
    assert_eq!(rd.episodes()[2].label, Label::Unlabelled);
    assert_eq!(rd.episodes()[2].dataset_from_index, 53);
    let f = rd.read_frames(2, false).unwrap();
    assert_eq!(f[11].index, 64);
    assert_eq!(f[11].task_index, 0);
    let rep = check(&dir);
    assert!(rep.ok(), "{:#?}", rep.errors);
    assert!(rep.staging.is_empty());
    assert_eq!(rep.episodes[3].lag_ms, 250);

    // A different configuration is refused.
    let mut other = config(true);
    other.fps = 30;
    let err = Dataset::open_or_create(&dir, other).unwrap_err();
    assert!(err.to_string().contains("info.json"), "{err}");
}

#[test]
fn bad_input_is_refused_with_what_and_where() {
    let tmp = tempfile::tempdir().unwrap();
    let mut ds = Dataset::create(tmp.path(), config(true)).unwrap();
    assert!(Dataset::create(tmp.path(), config(true)).is_err(), "exists");
    let mut ep = ds.begin_episode("t").unwrap();
    let img = image(0, 0);
    let mut row = FrameRow {
        monotonic_ns: 10,
        state: state(0, 0),
        action: action(0, 0),
        executed: executed(0, 0),
        arm_mode: 2,
        image_rgb: &img[..10],
    };
    let e = ep.push_frame(&row).unwrap_err();
    assert!(
        matches!(&e, RecordError::Invalid { what, .. } if what.contains("image_rgb")),
        "{e}"
    );
    row.image_rgb = &img;
    row.action[3] = f32::NAN;
    let e = ep.push_frame(&row).unwrap_err();
    assert!(e.to_string().contains("action[3]"), "{e}");
    row.action[3] = 0.0;
    ep.push_frame(&row).unwrap();
    let e = ep.push_frame(&row).unwrap_err();
    assert!(e.to_string().contains("monotonic_ns"), "{e}");
    let e = ep.push_audio(0, AudioSamples::I16(&[1, 2])).unwrap_err();
    assert!(e.to_string().contains("F32"), "{e}");
    ep.finish(Label::Success).unwrap();
}
