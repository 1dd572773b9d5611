"""A recorded episode as the daemon sees it at each frame (its tick): the window of log-Mel
features, the future the world model must predict, the frame condition, the action chunk.

* **Audio**: the calibration is `awm calib audio DIR/audio` over the recordings' own WAVs and the
  features `awm fbank WAV --calib` per episode — the daemon's front end and normaliser, the Rust
  binary, as the water trainer does (`water.data.calibrate`, `water.data.fbank`).
* **Windows**: frame i (tick i) happens at `awm.monotonic_ns[i]`; its window is the `T_in` fbank
  frames complete at the WAV position heard then (`dataset.audio_position`: the sample clock from
  `awm/audio/first_sample_ns`, less recorded gaps; at 44.1 kHz after the front end's resampling),
  the future the next `T_out`. Before the first `T_in` frames the window is padded with the
  episode's first frames, past the end the future repeats its last (`water.data.pad_features`).
* **Actions**: the chunk at frame i is the recorded `action` column at the contract's chunk step
  (50 ms) from frame i on, linearly interpolated between frames when the dataset's fps is not
  20 Hz, zero past the episode's end (the operator has stopped).
* **Frame condition** ("hold", the bundled world models' mode): the previous frame's chunk at its
  age, i.e. the commanded twist now (`water.data.fill_frame_cond`). It is built from what the
  streamer was given: in an episode recorded with a teleop lag L (`awm/teleop/lag_ms`) that is
  the operator's command of L ago (`lagged_actions`), so the world model learns what is heard
  when the arm does what it did; the policy's chunks stay the operator's own, unlagged command
  (the label).
* **Camera**: the frame's PNG, decoded when a batch needs it, through
  `water.data.preprocess_images` (the daemon's Preprocessor).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import ModelConfig
from ..water.data import CHUNK_STEP_S, FRAME_S, EpisodeData, calibrate, fbank, fill_frame_cond, pad_features
from . import dataset as rds

FBANK_RATE = 44_100
FBANK_FRAME_LENGTH = 1102
FBANK_FRAME_SHIFT = 441
FRAME_COND = "hold"


def chunk_actions(action: np.ndarray, fps: int, horizon: int, step_s: float = CHUNK_STEP_S) -> np.ndarray:
    """[T, H, 6]: frame i's chunk, the action at t_i + k·step (k < H), interpolated between
    frames, zero past the last frame."""
    t = action.shape[0]
    pos = np.arange(t)[:, None] + np.arange(horizon)[None, :] * (step_s * fps)
    i0 = np.floor(pos).astype(np.int64)
    a = (pos - i0)[..., None].astype(np.float32)
    valid = pos <= t - 1 + 1e-9
    lo = action[np.clip(i0, 0, t - 1)]
    hi = action[np.clip(i0 + 1, 0, t - 1)]
    out = (1 - a) * lo + a * hi
    out[~valid] = 0.0
    return np.ascontiguousarray(out, np.float32)


def lagged_actions(action: np.ndarray, monotonic_ns: np.ndarray, lag_ms: int) -> np.ndarray:
    """[T, 6]: the command the streamer was given at each frame of an episode recorded with a
    teleop lag of ``lag_ms``: the recorded (operator's) ``action`` at max(t_i - lag, t_0),
    linearly interpolated per axis on ``monotonic_ns`` between frames. t_0, the first frame's
    time, stands in for the `start` press: the daemon never replays a command from before the
    start, it holds the start's. ``lag_ms`` 0 returns ``action`` itself."""
    if lag_ms < 0:
        raise ValueError(f"lag_ms {lag_ms}: at least 0")
    if lag_ms == 0:
        return action
    t = (np.asarray(monotonic_ns, np.int64) - int(monotonic_ns[0])).astype(np.float64)
    at = np.maximum(t - lag_ms * 1e6, 0.0)
    out = np.stack([np.interp(at, t, action[:, k].astype(np.float64)) for k in range(action.shape[1])], axis=1)
    return np.ascontiguousarray(out, np.float32)


def episode_data(ep: rds.RecordedEpisode, feats: np.ndarray, fps: int, cfg: ModelConfig) -> EpisodeData:
    """The water trainer's `EpisodeData` of a recorded episode (no privileged columns: `ticks`
    holds the recorded state, named as the dataset names it)."""
    if feats.shape[0] == 0:
        raise rds.DatasetError(f"{ep.wav_path}: audio: shorter than one fbank frame")
    pos = rds.audio_position(ep, ep.monotonic_ns) * (FBANK_RATE / ep.sample_rate)
    n_avail = np.clip(rds.fbank_frames_at(pos, FBANK_FRAME_LENGTH, FBANK_FRAME_SHIFT), 0, feats.shape[0])
    padded = pad_features(feats, None, cfg.t_in, cfg.t_out)
    actions = chunk_actions(ep.action, fps, cfg.horizon)
    # The frame condition is what the streamer was given: under a teleop lag, the lagged command.
    given = actions if ep.lag_ms == 0 else chunk_actions(lagged_actions(ep.action, ep.monotonic_ns, ep.lag_ms),
                                                         fps, cfg.horizon)
    token_s = cfg.t_out * FRAME_S / cfg.l_out
    fc = np.stack([fill_frame_cond(given[i - 1] if i > 0 else None, 1.0 / fps, cfg.l_out, token_s,
                                   mode=FRAME_COND) for i in range(ep.n_frames)])
    return EpisodeData(
        name=f"episode-{ep.index:06d}", seed=ep.index, padded=padded, n_frames=feats.shape[0],
        n_avail=n_avail.astype(np.int64), frames=ep.images, actions=actions, frame_cond=fc,
        train_ticks=np.arange(ep.n_frames), ticks=ep.state,
        tool_pos=np.ascontiguousarray(ep.state[:, :3], np.float32),
        tick_columns=["x", "y", "z", "theta_x", "theta_y", "theta_z", "vx", "vy", "vz", "wx", "wy", "wz"],
        meta={"episode_index": ep.index, "task": ep.task, "label": ep.label, "data": str(ep.data_path),
              "audio": str(ep.wav_path), "lag_ms": ep.lag_ms})


def feature_path(work: Path, ep: rds.RecordedEpisode) -> Path:
    return work / "features" / f"episode-{ep.index:06d}.npy"


def compute_features(ds: rds.RecordedDataset, work: Path, awm: Path) -> Path:
    """The calibration over the recordings' WAVs (``work/calib.toml``) and every episode's
    normalised features (``work/features/``), through the awm binary."""
    calib = calibrate(ds.root / "audio", work / "calib.toml", awm)
    for ep in ds.episodes:
        fbank(ep.wav_path, feature_path(work, ep), calib, awm)
    return calib


def load_episodes(ds: rds.RecordedDataset, work: Path, cfg: ModelConfig, log=print) -> list[EpisodeData]:
    """Every episode's data from the features `compute_features` wrote."""
    out = [episode_data(ep, np.load(feature_path(work, ep)), ds.fps, cfg) for ep in ds.episodes]
    lagged = [e for e in ds.episodes if e.lag_ms > 0]
    log(f"{len(out)} episodes, {sum(e.actions.shape[0] for e in out)} frames at {ds.fps} fps"
        + (f"; {len(lagged)} recorded with a teleop lag ({min(e.lag_ms for e in lagged)}-"
           f"{max(e.lag_ms for e in lagged)} ms: frame condition from the lagged command)" if lagged else ""))
    return out
