//! Synthetic recordings shared by the tests: every value is a function of (episode, frame), so a
//! test can recompute what was written.
#![allow(dead_code)]

use std::path::Path;

use awm_record::{
    AudioConfig, AudioSamples, Dataset, DatasetConfig, FrameRow, Label, SampleFormat, Stream,
};

pub const W: u32 = 32;
pub const H: u32 = 24;
pub const FPS: u32 = 20;
pub const RATE: u32 = 16_000;
/// Audio block: 50 ms.
pub const BLOCK: usize = 800;
pub const T0: i64 = 5_000_000_000;

pub fn config(audio: bool) -> DatasetConfig {
    DatasetConfig {
        fps: FPS,
        robot_type: "kinova_gen3".into(),
        image_width: W,
        image_height: H,
        audio: audio.then_some(AudioConfig {
            sample_rate: RATE,
            channels: 1,
            format: SampleFormat::F32,
        }),
    }
}

pub fn state(e: u64, i: u64) -> [f32; 12] {
    std::array::from_fn(|k| e as f32 * 10.0 + i as f32 * 0.01 + k as f32 * 0.1)
}
pub fn action(e: u64, i: u64) -> [f32; 6] {
    std::array::from_fn(|k| (e as f32 + 1.0) * 0.001 * i as f32 - k as f32 * 0.02)
}
pub fn executed(e: u64, i: u64) -> [f32; 6] {
    std::array::from_fn(|k| action(e, i)[k] * 0.5)
}
pub fn arm_mode(i: u64) -> i64 {
    if i < 3 { 1 } else { 2 }
}
pub fn image(e: u64, i: u64) -> Vec<u8> {
    let mut v = Vec::with_capacity((W * H * 3) as usize);
    for y in 0..H {
        for x in 0..W {
            v.push((x * 8) as u8);
            v.push((y * 10) as u8);
            v.push((e * 50 + i * 7) as u8);
        }
    }
    v
}
/// Monotonic time of frame i of episode e (episodes 100 s apart; a little jitter).
pub fn frame_ns(e: u64, i: u64) -> i64 {
    T0 + e as i64 * 100_000_000_000 + i as i64 * 50_000_000 + (i % 3) as i64 * 1_000_000
}
pub fn sample(e: u64, n: u64) -> f32 {
    ((n as f32) * 0.01 + e as f32).sin() * 0.5
}

/// Pushes frame `i` of episode `e`.
pub fn push_frame(ep: &mut awm_record::EpisodeWriter<'_>, e: u64, i: u64) {
    let img = image(e, i);
    ep.push_frame(&FrameRow {
        monotonic_ns: frame_ns(e, i),
        state: state(e, i),
        action: action(e, i),
        executed: executed(e, i),
        arm_mode: arm_mode(i),
        image_rgb: &img,
    })
    .unwrap();
}

/// Records episode `e` (`frames` frames, audio covering them from 2 ms before frame 0, with
/// block `skip_block` never delivered when given), noting each of `lags_ms` (awmd's
/// `TeleopState::lag_ms`), and finishes it with `label`.
pub fn record_episode(
    ds: &mut Dataset,
    e: u64,
    task: &str,
    frames: u64,
    label: Label,
    skip_block: Option<usize>,
    lags_ms: &[u32],
) -> awm_record::EpisodeMeta {
    let mut ep = ds.begin_episode(task).unwrap();
    for &l in lags_ms {
        ep.note_lag(l);
    }
    assert_eq!(ep.episode_index(), e);
    ep.set_rows_per_group(8);
    let audio = ep.has_audio();
    let blocks = (frames as usize * RATE as usize / FPS as usize).div_ceil(BLOCK);
    let mut b = 0;
    for i in 0..frames {
        push_frame(&mut ep, e, i);
        // Audio blocks up to this frame's end.
        while audio
            && b < blocks
            && (b * BLOCK) as u64 * u64::from(FPS) <= (i + 1) * u64::from(RATE)
        {
            if Some(b) != skip_block {
                let s: Vec<f32> = (0..BLOCK)
                    .map(|k| sample(e, (b * BLOCK + k) as u64))
                    .collect();
                let t = frame_ns(e, 0) - 2_000_000
                    + (b * BLOCK) as i64 * 1_000_000_000 / i64::from(RATE);
                ep.push_audio(t, AudioSamples::F32(&s)).unwrap();
            }
            b += 1;
        }
    }
    ep.note_dropped(Stream::Camera, e);
    ep.finish(label).unwrap()
}

/// A dataset of two episodes (tasks "pour" and "fill"), 30 and 23 frames, with audio.
pub fn two_episodes(dir: &Path) -> Dataset {
    let mut ds = Dataset::create(dir, config(true)).unwrap();
    record_episode(&mut ds, 0, "pour the water", 30, Label::Success, None, &[]);
    record_episode(
        &mut ds,
        1,
        "fill the bottle",
        23,
        Label::Failure,
        Some(5),
        &[],
    );
    ds
}
