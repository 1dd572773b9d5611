//! A damaged dataset is refused with an error that names the file and the field; `check` turns
//! each into an error of the report (and `awm dataset check` into a non-zero exit).

mod common;

use std::fs;
use std::path::Path;

use awm_record::{DatasetReader, check};
use common::*;

fn fresh() -> (tempfile::TempDir, std::path::PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("ds");
    drop(two_episodes(&dir));
    (tmp, dir)
}

fn errors(dir: &Path) -> String {
    let rep = check(dir);
    assert!(!rep.ok(), "check found nothing wrong");
    rep.errors.join("\n")
}

#[test]
fn truncated_data_file() {
    let (_t, dir) = fresh();
    let p = dir.join("data/chunk-000/file-001.parquet");
    let len = fs::metadata(&p).unwrap().len();
    fs::OpenOptions::new()
        .write(true)
        .open(&p)
        .unwrap()
        .set_len(len / 2)
        .unwrap();
    let e = errors(&dir);
    assert!(
        e.contains("episode 1:") && e.contains("file-001.parquet") && e.contains("parquet"),
        "{e}"
    );
    assert!(!e.contains("episode 0:"), "episode 0 is intact: {e}");
}

#[test]
fn missing_wav_and_wrong_sample_rate() {
    let (_t, dir) = fresh();
    fs::remove_file(dir.join("audio/chunk-000/file-000.wav")).unwrap();
    let e = errors(&dir);
    assert!(e.contains("audio/chunk-000/file-000.wav: missing"), "{e}");

    // WAV header sample rate (bytes 24..28, and the byte rate after it) rewritten: a
    // mismatched audio clock.
    let p = dir.join("audio/chunk-000/file-001.wav");
    let mut b = fs::read(&p).unwrap();
    b[24..28].copy_from_slice(&48_000u32.to_le_bytes());
    b[28..32].copy_from_slice(&(48_000u32 * 4).to_le_bytes());
    fs::write(&p, b).unwrap();
    let e = errors(&dir);
    assert!(
        e.contains("file-001.wav: field `sample_rate`: 48000 Hz"),
        "{e}"
    );
}

#[test]
fn truncated_wav() {
    let (_t, dir) = fresh();
    let p = dir.join("audio/chunk-000/file-000.wav");
    let len = fs::metadata(&p).unwrap().len();
    fs::OpenOptions::new()
        .write(true)
        .open(&p)
        .unwrap()
        .set_len(len - 4000)
        .unwrap();
    let e = errors(&dir);
    assert!(e.contains("file-000.wav"), "{e}");
}

#[test]
fn info_json_damaged_or_inconsistent() {
    let (_t, dir) = fresh();
    let p = dir.join("meta/info.json");
    let good = fs::read_to_string(&p).unwrap();

    fs::write(
        &p,
        good.replace("\"total_frames\": 53", "\"total_frames\": 50"),
    )
    .unwrap();
    let e = DatasetReader::open(&dir).unwrap_err().to_string();
    assert!(e.contains("info.json: field `total_frames`: 50"), "{e}");

    fs::write(&p, good.replace("\"fps\"", "\"fbs\"")).unwrap();
    let e = errors(&dir);
    assert!(e.contains("info.json: JSON") && e.contains("fps"), "{e}");

    fs::write(&p, good.replace("\"v3.0\"", "\"v2.1\"")).unwrap();
    let e = errors(&dir);
    assert!(e.contains("field `codebase_version`"), "{e}");

    fs::remove_file(&p).unwrap();
    let e = errors(&dir);
    assert!(e.contains("meta/info.json: missing"), "{e}");
}

#[test]
fn episodes_table_missing_or_truncated() {
    let (_t, dir) = fresh();
    let p = dir.join("meta/episodes/chunk-000/file-000.parquet");
    let b = fs::read(&p).unwrap();
    fs::write(&p, &b[..b.len() - 10]).unwrap();
    let e = errors(&dir);
    assert!(
        e.contains("meta/episodes/chunk-000/file-000.parquet: parquet"),
        "{e}"
    );
    fs::remove_file(&p).unwrap();
    let e = errors(&dir);
    assert!(e.contains("file-000.parquet: missing"), "{e}");
}

#[test]
fn data_file_of_another_episode() {
    let (_t, dir) = fresh();
    // Episode 1's file replaced by episode 0's: wrong row count and episode_index.
    fs::copy(
        dir.join("data/chunk-000/file-000.parquet"),
        dir.join("data/chunk-000/file-001.parquet"),
    )
    .unwrap();
    let e = errors(&dir);
    assert!(
        e.contains("file-001.parquet: field `(rows)`: 30 rows, the episodes table says length 23"),
        "{e}"
    );
    assert!(
        e.contains("field `episode_index`: row 0: 0, expected 1"),
        "{e}"
    );
}

#[test]
fn a_teleop_lag_beyond_the_limit_names_the_field() {
    let (_t, dir) = fresh();
    let rd = DatasetReader::open(&dir).unwrap();
    let mut eps = rd.episodes().to_vec();
    eps[1].lag_ms = awm_ipc::TELEOP_LAG_MAX_MS + 1;
    let p = dir.join(awm_record::layout::EPISODES_PATH);
    awm_record::layout::write_episodes(&p, rd.info(), &eps).unwrap();
    let e = errors(&dir);
    assert!(
        e.contains("file-000.parquet") && e.contains("awm/teleop/lag_ms") && e.contains("2001"),
        "{e}"
    );
}
