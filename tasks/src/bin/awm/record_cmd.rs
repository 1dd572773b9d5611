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
/// parent as `awm-record-<pid>.toml`, and validated as awmd will.
fn teleop_config(config: &Path, near: &Path) -> Result<PathBuf> {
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
            Some((awmd, teleop_config(c, &near)?))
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
