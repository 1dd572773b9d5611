//! A recorder killed with SIGKILL in the middle of an episode: reopening the dataset keeps every
//! earlier episode intact and readable, moves the interrupted one aside marked, and recording
//! goes on with the next episode.
//!
//! The recorder is this test binary itself, run again with `AWM_RECORD_CRASH_CHILD=DIR`
//! (test `crash_child`, which does nothing without it).

mod common;

use std::io::{BufRead as _, BufReader};
use std::process::{Command, Stdio};

use awm_record::{Dataset, DatasetReader, Label, Recovered, check};
use common::*;

const CHILD_ENV: &str = "AWM_RECORD_CRASH_CHILD";
const COMMIT_CHILD_ENV: &str = "AWM_RECORD_COMMIT_CRASH_CHILD";

/// The child of the second test: two episodes, then a third that dies at its commit point.
#[test]
fn commit_crash_child() {
    let Some(dir) = std::env::var_os(COMMIT_CHILD_ENV) else {
        return;
    };
    let mut ds = two_episodes(std::path::Path::new(&dir));
    awm_record::writer::testing::CRASH_AFTER_COMMIT
        .store(true, std::sync::atomic::Ordering::Relaxed);
    record_episode(&mut ds, 2, "pour the water", 7, Label::Success, None, &[]);
    unreachable!("finish aborts the process after its commit point");
}

#[test]
fn crash_after_the_commit_point_completes_the_episode_on_open() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let out = Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "commit_crash_child",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(COMMIT_CHILD_ENV, &dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(!out.success(), "the child should have aborted");
    assert!(dir.join("awm/staging/episode-000002/COMMIT.json").exists());
    // Nothing renamed yet: readers still see two episodes.
    assert_eq!(DatasetReader::open(&dir).unwrap().episodes().len(), 2);

    let ds = Dataset::open(&dir).unwrap();
    assert_eq!(ds.recovered(), [Recovered::Completed { episode_index: 2 }]);
    assert_eq!(ds.episodes().len(), 3);
    drop(ds);
    let rd = DatasetReader::open(&dir).unwrap();
    assert_eq!(rd.episodes()[2].length, 7);
    let f = rd.read_frames(2, false).unwrap();
    assert!(
        f.iter()
            .enumerate()
            .all(|(i, f)| f.state == state(2, i as u64))
    );
    assert_eq!(rd.read_audio(2).unwrap().samples[0], sample(2, 0));
    let rep = check(&dir);
    assert!(rep.ok(), "{:#?}", rep.errors);
    assert!(rep.staging.is_empty() && rep.interrupted.is_empty());
}

/// The child: two finished episodes, then a third that is being written (with row groups and
/// audio already on disk) when it is killed.
#[test]
fn crash_child() {
    let Some(dir) = std::env::var_os(CHILD_ENV) else {
        return;
    };
    let mut ds = two_episodes(std::path::Path::new(&dir));
    let mut ep = ds.begin_episode("pour the water").unwrap();
    ep.set_rows_per_group(4);
    for i in 0..10 {
        push_frame(&mut ep, 2, i);
    }
    println!("READY");
    use std::io::Write as _;
    std::io::stdout().flush().unwrap();
    std::thread::sleep(std::time::Duration::from_secs(600));
    unreachable!("the parent kills this process");
}

#[test]
fn killed_mid_episode_keeps_earlier_episodes_and_marks_the_interrupted_one() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "crash_child", "--nocapture", "--test-threads=1"])
        .env(CHILD_ENV, &dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut ready = false;
    for line in BufReader::new(child.stdout.take().unwrap()).lines() {
        if line.unwrap().contains("READY") {
            ready = true;
            break;
        }
    }
    assert!(ready, "the child recorder never got to its third episode");
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();

    // Before a writer opens it, check reports the episode left in staging.
    let rep = check(&dir);
    assert!(rep.ok(), "{:#?}", rep.errors);
    assert_eq!(rep.staging.len(), 1);
    assert_eq!(rep.staging[0].episode_index, Some(2));

    let mut ds = Dataset::open(&dir).unwrap();
    let moved = match ds.recovered() {
        [Recovered::Interrupted { moved_to }] => moved_to.clone(),
        other => panic!("expected one interrupted episode, got {other:?}"),
    };
    assert!(moved.starts_with(dir.join("awm/interrupted")));
    assert!(moved.join("INTERRUPTED.json").exists());
    // The partial data stays for inspection; its first row groups (4 frames each) were on disk
    // before the kill: frames stream to the file, they are not held until the finish.
    let partial = std::fs::metadata(moved.join("data.parquet")).unwrap().len();
    let one_png = 200; // a 32x24 PNG of this pattern is larger than this
    assert!(partial > 8 * one_png, "{partial} bytes of partial data");
    assert_eq!(ds.info().awm.interrupted_episodes, 1);
    assert_eq!(ds.episodes().len(), 2);
    // Recording goes on: the next episode takes index 2.
    record_episode(&mut ds, 2, "fill the bottle", 5, Label::Success, None, &[]);
    drop(ds);

    let rd = DatasetReader::open(&dir).unwrap();
    assert_eq!(rd.episodes().len(), 3);
    for (e, n) in [(0u64, 30u64), (1, 23), (2, 5)] {
        let frames = rd.read_frames(e, false).unwrap();
        assert_eq!(frames.len() as u64, n);
        assert!(
            frames
                .iter()
                .enumerate()
                .all(|(i, f)| f.state == state(e, i as u64))
        );
    }
    let rep = check(&dir);
    assert!(rep.ok(), "{:#?}", rep.errors);
    assert!(rep.staging.is_empty());
    assert_eq!(rep.interrupted.len(), 1);
    assert_eq!(rep.interrupted[0].episode_index, Some(2));
    assert_eq!(rep.interrupted[0].task.as_deref(), Some("pour the water"));
}
