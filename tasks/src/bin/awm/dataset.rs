//! `awm dataset info|check DIR`: a recorded dataset's summary, and its full check
//! (record/README.md): counts, durations, frame-time gaps, drops, audio/video sync per episode,
//! interrupted episodes; `check` exits non-zero when it finds an error.

use std::path::PathBuf;

use anyhow::{Result, bail};
use awm_record::{CheckReport, DatasetReader, check};
use clap::Subcommand;

#[derive(Subcommand, Debug)]
pub enum DatasetCommand {
    /// What a dataset holds, from its tables (fast: no frame is read).
    Info {
        /// The dataset folder.
        dir: PathBuf,
    },
    /// Read every episode's frames, images and audio and check them against the tables;
    /// per episode: frames, duration, frame-time gaps, drops, audio/video sync error.
    Check {
        /// The dataset folder.
        dir: PathBuf,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(cmd: DatasetCommand) -> Result<()> {
    match cmd {
        DatasetCommand::Info { dir } => info(&dir),
        DatasetCommand::Check { dir, json } => {
            let rep = check(&dir);
            if json {
                println!("{}", serde_json::to_string_pretty(&rep)?);
            } else {
                print_check(&rep);
            }
            if !rep.ok() {
                bail!("{}: {} error(s)", dir.display(), rep.errors.len());
            }
            Ok(())
        }
    }
}

fn info(dir: &std::path::Path) -> Result<()> {
    let ds = DatasetReader::open(dir)?;
    let i = ds.info();
    println!(
        "{}: LeRobot {}, robot {}, {} fps, camera {}x{}",
        dir.display(),
        i.codebase_version,
        i.robot_type.as_deref().unwrap_or("?"),
        i.fps,
        i.awm.image_width,
        i.awm.image_height
    );
    match &i.awm.audio {
        Some(a) => println!(
            "audio: {} Hz, {} channel(s), {:?}, one WAV per episode",
            a.sample_rate, a.channels, a.format
        ),
        None => println!("audio: none"),
    }
    let secs = i.total_frames as f64 / f64::from(i.fps);
    println!(
        "{} episodes, {} frames ({secs:.1} s), {} tasks, {} interrupted",
        i.total_episodes, i.total_frames, i.total_tasks, i.awm.interrupted_episodes
    );
    for (k, t) in ds.tasks().iter().enumerate() {
        println!("  task {k}: {t}");
    }
    for e in ds.episodes() {
        let audio = e.audio.as_ref().map_or(String::new(), |a| {
            format!(
                ", audio {:.2} s ({} dropped samples)",
                a.frames as f64 / f64::from(a.sample_rate.max(1)),
                a.dropped_samples
            )
        });
        let lag = if e.lag_ms > 0 {
            format!(", commands lagged {} ms", e.lag_ms)
        } else {
            String::new()
        };
        println!(
            "  episode {:>4}: {:>6} frames ({:.2} s), {:<10} {:?}{audio}{lag}",
            e.episode_index,
            e.length,
            e.length as f64 / f64::from(i.fps),
            e.label.as_str(),
            e.tasks.first().map_or("", String::as_str)
        );
    }
    Ok(())
}

fn print_check(rep: &CheckReport) {
    println!(
        "{}: {} episodes, {} frames, {:.1} s at {} fps",
        rep.root.display(),
        rep.total_episodes,
        rep.total_frames,
        rep.total_duration_s,
        rep.fps
    );
    println!(
        "{:>7} {:>7} {:>8} {:>9} {:>5} {:>6} {:>9} {:>9} {:>9} {:>6}  label",
        "episode",
        "frames",
        "dur s",
        "max dt ms",
        "gaps",
        "drops",
        "a.drops",
        "a.sync ms",
        "a.dur ms",
        "lag ms"
    );
    for e in &rep.episodes {
        let d = e.drops;
        let drops = d.frames + d.camera + d.arm_state + d.teleop + d.executed;
        let (ad, sync, dur) = e
            .audio
            .as_ref()
            .map_or(("-".into(), "-".into(), "-".into()), |a| {
                (
                    a.dropped_samples.to_string(),
                    format!("{:+.1}", a.start_offset_ms),
                    format!("{:+.1}", a.duration_error_ms),
                )
            });
        println!(
            "{:>7} {:>7} {:>8.2} {:>9.1} {:>5} {:>6} {:>9} {:>9} {:>9} {:>6}  {}",
            e.episode_index,
            e.frames,
            e.duration_s,
            e.max_frame_interval_error_ms,
            e.frame_gaps,
            drops,
            ad,
            sync,
            dur,
            e.lag_ms,
            e.label
        );
    }
    println!(
        "dropped frames {}, dropped audio samples {}, largest audio sync error {:.1} ms",
        rep.total_dropped_frames, rep.total_dropped_samples, rep.max_audio_sync_error_ms
    );
    for i in &rep.interrupted {
        println!(
            "interrupted: {} (episode {}, task {:?})",
            i.folder.display(),
            i.episode_index.map_or("?".into(), |e| e.to_string()),
            i.task.as_deref().unwrap_or("?")
        );
    }
    for w in &rep.warnings {
        println!("warning: {w}");
    }
    for e in &rep.errors {
        println!("error: {e}");
    }
    println!(
        "{}",
        if rep.ok() {
            "check: ok"
        } else {
            "check: FAILED"
        }
    );
}
