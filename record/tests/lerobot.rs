//! LeRobot's own `LeRobotDataset` (PyPI lerobot 0.4.4, installed by scripts/setup-python) opens a
//! dataset this crate wrote, offline, and sees the frames, actions, images, tasks and timestamps
//! that were written (record/python/check_lerobot.py does the Python side).

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use awm_record::DatasetReader;
use common::*;
use serde_json::json;

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

#[test]
fn lerobot_dataset_opens_a_recording() {
    let root = workspace();
    let python = std::env::var_os("AWM_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join(".venv/bin/python"));
    let has_lerobot = python.exists()
        && Command::new(&python)
            .args(["-c", "import lerobot.datasets.lerobot_dataset"])
            .output()
            .is_ok_and(|o| o.status.success());
    if !has_lerobot {
        awm_tests::skip_or_fail(format!(
            "{} cannot import lerobot.datasets.lerobot_dataset (run scripts/setup-python): \
             LeRobot's reading of a recorded dataset is not tested",
            python.display()
        ));
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    drop(two_episodes(&dir));

    // What the Rust side wrote, read back by the Rust reader (itself checked against the
    // generators in roundtrip.rs), as the Python check's expectations.
    let rd = DatasetReader::open(&dir).unwrap();
    let mut frames = Vec::new();
    for ep in rd.episodes() {
        let recs = rd.read_frames(ep.episode_index, true).unwrap();
        for (i, f) in recs.iter().enumerate() {
            let e = ep.episode_index;
            let i = i as u64;
            // every frame of episode 1, a few of episode 0
            if e == 0 && !matches!(i, 0 | 1 | 17 | 29) {
                continue;
            }
            let img = image(e, i);
            assert_eq!(f.state, state(e, i).to_vec());
            frames.push(json!({
                "index": f.index,
                "episode_index": e,
                "frame_index": i,
                "timestamp": f.timestamp,
                "task": ep.tasks[0],
                "state": state(e, i),
                "action": action(e, i),
                "image_rgb_sum": img.iter().map(|&b| u64::from(b)).sum::<u64>(),
                "image_first_pixel": [img[0], img[1], img[2]],
                "awm.monotonic_ns": frame_ns(e, i),
                "awm.arm_mode": arm_mode(i),
            }));
        }
    }
    let expected = json!({
        "fps": FPS,
        "width": W,
        "height": H,
        "total_frames": 53,
        "total_episodes": 2,
        "lengths": [30, 23],
        "tasks": ["pour the water", "fill the bottle"],
        "frames": frames,
    });
    let exp_path = tmp.path().join("expected.json");
    std::fs::write(&exp_path, serde_json::to_vec(&expected).unwrap()).unwrap();
    let out = Command::new(&python)
        .arg(root.join("record/python/check_lerobot.py"))
        .arg(&dir)
        .arg(&exp_path)
        .env("HF_HOME", tmp.path().join("hf"))
        .env("HF_HUB_OFFLINE", "1")
        .env("HF_DATASETS_OFFLINE", "1")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "check_lerobot.py failed ({}):\n{stdout}\n{stderr}",
        out.status
    );
    assert!(
        stdout.contains(&format!("lerobot check: {} frames ok", 4 + 23)),
        "{stdout}\n{stderr}"
    );
}
