//! `awm eval water --record DIR`: what a trial heard, predicted and did, as files that
//! `water/python/plot_water.py` turns into pictures (water/README.md, "Pictures").
//!
//! Per trial, in `DIR/trial-<i>-seed-<seed>/`:
//! * `features.npy` — `[F, 128]` f32: the trial's whole microphone signal through the daemon's
//!   own front end (resample, fbank, the bundle's normalisation), frame `k` covering
//!   `10 k ms ..`; the ground truth the world model predicts.
//! * `predictions.npy` — `[K, T_out, 128]` f32: the predicted future spectrogram of every
//!   `--record-every`-th tick that ran the models; `predictions.csv` gives, per row, the tick
//!   index, its deadline and `frames_written`: the prediction is of frames
//!   `frames_written .. frames_written + T_out` of `features.npy`.
//! * `timeline.csv` — per streamer cycle (40 Hz): time, level, button, flow, the published twist
//!   (command frame) and the tool position.
//! * `trial.json` — seed, episode parameters, outcome and the scene's events.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use awm_audio::npy::write_npy_f32;
use awm_audio::{FbankConfig, Frontend};
use awm_daemon::config::DaemonConfig;
use awm_daemon::tick::normaliser;
use awm_daemon::virtual_time::{TickView, World, WorldError, WorldWrapper};
use awm_ipc::TwistCommand;
use awm_tasks::water::WaterWorld;
use serde_json::json;

/// A [`WaterWorld`] that keeps what a recording needs.
pub struct RecordingWorld {
    inner: WaterWorld,
    every: u64,
    audio: Vec<f32>,
    predictions: Vec<f32>,
    rows: String,
    timeline: String,
    t_out: usize,
    bins: usize,
}

impl RecordingWorld {
    /// Records `inner`, keeping the prediction of every `every`-th model tick.
    pub fn new(inner: WaterWorld, every: u64) -> Self {
        let timeline = String::from(
            "t_s,level,button_pressed,flowing,cmd_vx,cmd_vy,cmd_vz,cmd_wx,cmd_wy,cmd_wz,tool_x,tool_y,tool_z\n",
        );
        Self {
            inner,
            every: every.max(1),
            audio: Vec::new(),
            predictions: Vec::new(),
            rows: String::from("row,tick,deadline_s,frames_written\n"),
            timeline,
            t_out: 0,
            bins: 0,
        }
    }

    /// The recorded world.
    pub fn inner(&self) -> &WaterWorld {
        &self.inner
    }

    /// The recorded world, without recording.
    pub fn into_inner(self) -> WaterWorld {
        self.inner
    }

    /// Writes the files into `dir` (created), features through the front end of `cfg`.
    pub fn write(&self, dir: &Path, cfg: &DaemonConfig, trial: serde_json::Value) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let fbank = FbankConfig::default();
        let bins = fbank.n_mels;
        let norm = normaliser(cfg, &fbank).context("the recording's normaliser")?;
        let mut fe = Frontend::new(awm_water::SAMPLE_RATE, fbank, Some(norm), "recording")
            .context("the recording's front end")?;
        let mut features = Vec::new();
        fe.push(&self.audio, |_, frame| features.extend_from_slice(frame));
        let frames = features.len() / bins;
        write_npy_f32(&dir.join("features.npy"), &[frames, bins], &features)?;
        let k = self
            .predictions
            .len()
            .checked_div(self.t_out * self.bins)
            .unwrap_or(0);
        write_npy_f32(
            &dir.join("predictions.npy"),
            &[k, self.t_out, self.bins],
            &self.predictions,
        )?;
        let trial = format!("{trial:#}\n");
        let files = [
            ("predictions.csv", self.rows.as_str()),
            ("timeline.csv", self.timeline.as_str()),
            ("trial.json", trial.as_str()),
        ];
        for (name, text) in files {
            let p = dir.join(name);
            std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
        }
        Ok(())
    }
}

/// The folder of trial `i` of seed `seed` under `root`.
pub fn trial_dir(root: &Path, i: usize, seed: u64) -> PathBuf {
    root.join(format!("trial-{i:03}-seed-{seed}"))
}

/// `trial.json`'s scene part: the episode parameters and events.
pub fn scene_json(w: &WaterWorld) -> serde_json::Value {
    let s = w.scene();
    json!({
        "seed": s.seed(),
        "params": s.params(),
        "volume_l": s.params().volume_l(),
        "fill_rate_per_s": s.params().fill_rate_per_s(),
        "outcome": s.outcome(),
        "events": s.events(),
        "sample_rate_hz": awm_water::SAMPLE_RATE,
    })
}

/// Records the audio, the timeline and the predictions; the rest is the water world's.
impl WorldWrapper for RecordingWorld {
    type Inner = WaterWorld;
    fn wrapped(&self) -> &WaterWorld {
        &self.inner
    }
    fn wrapped_mut(&mut self) -> &mut WaterWorld {
        &mut self.inner
    }
    fn audio(&mut self, first: u64, out: &mut [f32]) -> Result<(), WorldError> {
        self.inner.audio(first, out)?;
        self.audio.extend_from_slice(out);
        Ok(())
    }
    fn command(&mut self, cmd: &TwistCommand) {
        self.inner.command(cmd);
        let s = self.inner.scene();
        let p = s.tool_pose().position;
        let (l, a) = (cmd.linear, cmd.angular);
        // Writing to a String cannot fail.
        let _ = writeln!(
            self.timeline,
            "{:.4},{:.5},{},{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.5},{:.5},{:.5}",
            cmd.header.timestamp_ns as f64 * 1e-9,
            s.level(),
            u8::from(s.button_pressed()),
            u8::from(s.flowing()),
            l[0],
            l[1],
            l[2],
            a[0],
            a[1],
            a[2],
            p[0],
            p[1],
            p[2]
        );
    }
    fn tick_output(&mut self, tick: &TickView<'_>) {
        if !tick.index.is_multiple_of(self.every) {
            return;
        }
        let spec = &tick.output.predicted_spec;
        self.bins = awm_audio::N_MELS;
        self.t_out = spec.len() / self.bins;
        let row = self.predictions.len() / spec.len().max(1);
        self.predictions.extend_from_slice(spec);
        let _ = writeln!(
            self.rows,
            "{row},{},{:.4},{}",
            tick.index,
            tick.deadline.0 as f64 * 1e-9,
            tick.frames_written
        );
    }
}
