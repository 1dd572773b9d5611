//! `awm record`: record teleoperated episodes into a dataset (awm-record's recorder, issue 23).
//!
//! By default it starts `awmd --config` with the configuration rewritten into teleop mode (a
//! typed [`DaemonToml`] copy: `control.mode = "teleop"`, `ipc.publish_sensors = true`, its paths
//! absolute) and records from it; `--attach` records from a daemon that is already running (the
//! systemd unit). The arm driver is never started here (it is its own unit or process).
//! SIGINT/SIGTERM commit the episode being recorded with the label it had so far and exit 0.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use awm_daemon::config::{ControlMode, DaemonConfig, DaemonToml, base_of};
use awm_ipc::IpcSettings;
use awm_record::{Recorder, RecorderConfig};

use crate::chain::{Proc, bin_dir, sibling};

/// Options of `awm record`.
#[derive(clap::Args, Debug)]
pub struct RecordArgs {
    /// The awmd configuration; it must have a `[teleop]` table (the device). Required unless
    /// --attach.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The dataset folder (created, or appended to when it exists with the same settings).
    #[arg(long)]
    out: PathBuf,
    /// The task of every episode ("fill the bottle").
    #[arg(long)]
    task: String,
    /// Frames per second.
    #[arg(long, default_value_t = 20)]
    fps: u32,
    /// Record from an awmd that is already running (in teleop mode) instead of starting one.
    #[arg(long)]
    attach: bool,
    /// Seconds after a stop during which a success/failure press still labels the episode.
    #[arg(long, default_value_t = 2.0)]
    label_grace_s: f64,
    /// Folder of awmd (default: the folder of this executable).
    #[arg(long)]
    bin_dir: Option<PathBuf>,
}

/// The configuration awmd is started with: `config` in teleop mode, written next to `out`'s
/// parent as `awm-record-<pid>.toml`, and validated as awmd will. With `[teleop.lag]`, its
/// `first_episode` is set to the number of episodes `out` already holds, so the lag draws follow
/// the dataset's episode indices however many sessions recorded it.
fn teleop_config(config: &Path, near: &Path, out: &Path) -> Result<PathBuf> {
    let text =
        std::fs::read_to_string(config).with_context(|| format!("reading {}", config.display()))?;
    let mut raw: DaemonToml =
        toml::from_str(&text).with_context(|| format!("parsing {}", config.display()))?;
    if raw.teleop.is_none() {
        bail!(
            "{}: field `teleop`: missing; awm record runs awmd in teleop mode, which needs the \
             [teleop] table (the device: daemon/README.md, \"Teleop mode\")",
            config.display()
        );
    }
    raw.make_paths_absolute(&base_of(config));
    raw.control.mode = ControlMode::Teleop;
    raw.ipc.publish_sensors = true;
    if let Some(lag) = raw.teleop.as_mut().and_then(|t| t.lag.as_mut()) {
        lag.first_episode = if out.join("meta/info.json").exists() {
            awm_record::DatasetReader::open(out)
                .with_context(|| format!("reading the dataset {}", out.display()))?
                .info()
                .total_episodes
        } else {
            0
        };
    }
    let text = raw
        .to_toml_string()
        .context("writing the daemon configuration")?;
    std::fs::create_dir_all(near).with_context(|| format!("creating {}", near.display()))?;
    let path = near.join(format!("awm-record-{}.toml", std::process::id()));
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    DaemonConfig::load(&path).with_context(|| {
        format!(
            "the daemon configuration of this recording ({}, from {})",
            path.display(),
            config.display()
        )
    })?;
    Ok(path)
}

/// Records until a quit press or SIGINT/SIGTERM; prints each episode's summary and the total.
pub fn run(args: RecordArgs) -> Result<()> {
    let flags = awm_rt::signals::install(awm_rt::signals::Reload::No)?;
    if !(args.label_grace_s.is_finite() && args.label_grace_s >= 0.0) {
        bail!("--label-grace-s {}: must be >= 0", args.label_grace_s);
    }
    let settings = IpcSettings::from_env();
    let mut rc = RecorderConfig::new(&args.out, args.task.clone());
    rc.fps = args.fps;
    rc.label_grace = Duration::from_secs_f64(args.label_grace_s);
    let daemon = match (&args.config, args.attach) {
        (Some(_), true) => {
            bail!("--config and --attach: give one (--attach uses the running awmd)")
        }
        (None, false) => bail!("--config AWMD.toml is required (or --attach to a running awmd)"),
        (None, true) => None,
        (Some(c), false) => {
            let bin_dir = bin_dir(args.bin_dir.as_ref())?;
            let awmd = sibling(&bin_dir, "awmd")?;
            let out_abs = std::path::absolute(&args.out)
                .with_context(|| format!("--out {}", args.out.display()))?;
            let near = out_abs.parent().unwrap_or(&out_abs).to_path_buf();
            Some((awmd, teleop_config(c, &near, &out_abs)?))
        }
    };
    // Subscribed before awmd starts: nothing it publishes is missed.
    let mut recorder = Recorder::new(&settings, rc).context("starting the recorder")?;
    let mut awmd = match &daemon {
        Some((exe, cfg)) => {
            let mut cmd = Command::new(exe);
            cmd.arg("--config").arg(cfg);
            println!("awm record: starting awmd --config {}", cfg.display());
            Some(Proc::spawn("awmd", cmd)?)
        }
        None => None,
    };
    println!(
        "awm record: recording into {} (task {:?}, {} fps); start/stop/success/failure/quit on \
         the teleop device, Ctrl-C to finish",
        args.out.display(),
        args.task,
        args.fps
    );
    let mut awmd_exit = None;
    let result = recorder.run(
        || {
            if let Some(d) = awmd.as_mut()
                && awmd_exit.is_none()
            {
                match d.exited() {
                    Ok(Some(s)) => awmd_exit = Some(s.to_string()),
                    Ok(None) => {}
                    Err(e) => awmd_exit = Some(format!("{e:#}")),
                }
            }
            awmd_exit.is_some() || flags.terminate.load(Ordering::SeqCst)
        },
        |s| println!("awm record: {s}"),
    );
    if let Some(d) = awmd.as_mut()
        && awmd_exit.is_none()
    {
        d.signal(libc::SIGTERM);
        let t = Instant::now();
        loop {
            if d.exited()?.is_some() {
                break;
            }
            if t.elapsed() > Duration::from_secs(10) {
                d.signal(libc::SIGKILL);
                eprintln!("awm record: awmd did not stop within 10 s of SIGTERM: killed");
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    if let Some((_, cfg)) = &daemon {
        let _ = std::fs::remove_file(cfg);
    }
    let summary = result.context("recording")?;
    println!("awm record: {summary}");
    if let Some(s) = awmd_exit {
        bail!("awmd exited on its own ({s}); the episodes recorded until then are kept");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use awm_daemon::config::workspace_root;
    use awm_record::{Dataset, DatasetConfig, FrameRow, Label};

    /// The bundled config with every path absolute and a `[teleop]` table (lagged when `lag`).
    fn config(dir: &Path, lag: bool) -> PathBuf {
        let bundled = workspace_root().join("daemon/config/awmd.toml");
        let mut raw: DaemonToml =
            toml::from_str(&std::fs::read_to_string(&bundled).unwrap()).unwrap();
        raw.make_paths_absolute(&base_of(&bundled));
        let mut text = raw.to_toml_string().unwrap();
        text.push_str("\n[teleop]\ndevice = \"keyboard\"\n");
        if lag {
            text.push_str(
                "[teleop.lag]\nepisode_fraction = 0.35\nmin_ms = 100\nmax_ms = 800\nseed = 4\n\
                 first_episode = 99\n",
            );
        }
        let p = dir.join(if lag { "lagged.toml" } else { "plain.toml" });
        std::fs::write(&p, text).unwrap();
        p
    }

    fn dataset_with(out: &Path, episodes: u64) {
        let mut ds = Dataset::create(
            out,
            DatasetConfig {
                fps: 20,
                robot_type: "kinova_gen3".into(),
                image_width: 8,
                image_height: 8,
                audio: None,
            },
        )
        .unwrap();
        let img = [0u8; 8 * 8 * 3];
        for e in 0..episodes {
            let mut ep = ds.begin_episode("fill the bottle").unwrap();
            ep.push_frame(&FrameRow {
                monotonic_ns: 1_000_000_000 * (e as i64 + 1),
                state: [0.0; 12],
                action: [0.0; 6],
                executed: [0.0; 6],
                arm_mode: 1,
                image_rgb: &img,
            })
            .unwrap();
            ep.finish(Label::Success).unwrap();
        }
    }

    fn first_episode(path: &Path) -> Option<u64> {
        let raw: DaemonToml = toml::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        Some(raw.teleop?.lag?.first_episode)
    }

    #[test]
    fn the_lag_draws_continue_from_the_datasets_episode_count() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = config(dir.path(), true);
        let out = dir.path().join("dataset");
        // A new dataset: the first start is episode 0, whatever the file said.
        let p = teleop_config(&cfg, dir.path(), &out).unwrap();
        assert_eq!(first_episode(&p), Some(0));
        // A dataset of three episodes: the next start is episode 3.
        dataset_with(&out, 3);
        let p = teleop_config(&cfg, dir.path(), &out).unwrap();
        assert_eq!(first_episode(&p), Some(3));
        let raw: DaemonToml = toml::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        assert_eq!(raw.control.mode, ControlMode::Teleop);
        // Without [teleop.lag] nothing is added.
        let plain = config(dir.path(), false);
        let p = teleop_config(&plain, dir.path(), &out).unwrap();
        assert_eq!(first_episode(&p), None);
        // A damaged dataset is an error naming it, not episode 0.
        std::fs::write(out.join("meta/info.json"), "{").unwrap();
        let e = format!("{:#}", teleop_config(&cfg, dir.path(), &out).unwrap_err());
        assert!(e.contains("dataset") && e.contains("info.json"), "{e}");
    }
}
