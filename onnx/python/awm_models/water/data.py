"""The daemon's view of a water-scene demonstration: the binaries (`awm`, `awm-water-demos`),
demonstrations, audio calibration and features, episodes, camera preprocessing and the
autoencoder's pitch labels.

The data path is the daemon's, step for step:

* **Audio**: `awm calib audio DEMOS --out calib.toml` (min/max over every training WAV) and
  `awm fbank audio.wav --calib calib.toml` per episode — the daemon's own front end and normaliser
  (the Rust binary, not a Python re-implementation). The calibration file is bundled with the
  models: the daemon must run with `audio.calib` pointing at it.
* **Windows**: at tick `i` (t = 50 ms · i) the daemon's window is the last `T_in` complete frames,
  `feats[n_i − T_in : n_i]` with `n_i = fbank_frames_available(i)`; the world-model target is the
  next `T_out` frames `feats[n_i : n_i + T_out]`.
  - Ticks before the window is full (n_i < T_in, the first 1.3 s) never run in the daemon: it
    skips them and the arm waits at its start pose. Its first tick therefore sees a window of
    background noise and the arm at rest at the start, which is the demonstration's tick 0 with a
    full window of background. Those ticks are kept, their missing frames filled with the
    episode's own pre-press background frames (the expert never presses before 1.8 s), so the
    policy learns to start from the start pose after the lead-in.
  - Future frames past the end of the recording (only for the last 2.56 s, all in the tail where
    the expert is done and the scene is silent but for background) repeat the recording's last
    frames. Demonstrations are recorded with `--tail-s 3.0` so real future exists wherever the
    expert is still moving; of the tail, the first second of ticks is kept ("stay still").
* **Frame condition**: the daemon's `fill_frame_cond` (daemon/src/tick.rs) of the previous tick's
  chunk — here the expert's chunk at tick i − 1 as executed (zeros at tick 0), 50 ms old. Mode
  "hold" (`TrainConfig.frame_cond`, the default): its velocity now on all 32 future tokens; mode
  "plan": resampled onto the 80 ms future tokens, zero past its 800 ms horizon. The low-level
  loaders default to "plan", the meaning of bundles that do not say.
* **Camera**: the frame of tick i through the daemon's `Preprocessor` (whole frame, bilinear
  half-pixel resize without anti-aliasing to 224×224, the same as PyTorch's
  `F.interpolate(bilinear, align_corners=False)`, ImageNet normalisation, NCHW).
* **Actions**: the expert's chunk at tick i, `[16, 6]`, tool frame, m/s and rad/s.
"""

from __future__ import annotations

import math
import os
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..config import ModelConfig

REPO = Path(__file__).resolve().parents[4]
WATER_PYTHON = REPO / "water" / "python"
if str(WATER_PYTHON) not in sys.path:
    sys.path.insert(0, str(WATER_PYTHON))
import awm_water_data as wd  # noqa: E402

TICK_S = 0.05
CHUNK_STEP_S = 0.05
FRAME_S = 0.01
IMAGE_SIZE = 224
# `expert_phase` code of the hold (water/README.md, dataset format).
PHASE_HOLD = 2
# Seconds of the recorded tail (expert done, arm still) kept as training ticks.
KEEP_TAIL_S = 1.0


# --------------------------------------------------------------------------------------------------
# Binaries and features
# --------------------------------------------------------------------------------------------------
# The workspace package of each binary the training runs.
BINARY_PACKAGES = {"awm": "awm-tasks", "awm-water-demos": "awm-water"}


def find_binary(name: str, explicit: str | os.PathLike | None = None) -> Path:
    """`explicit` as it is; else target/release/NAME, built first with cargo so that it is the
    code of this checkout (a binary left from an older checkout would generate demonstrations of
    an older scene and expert without any sign of it). Without cargo: the newest of
    target/release/NAME and target/debug/NAME, with a warning that it may be stale."""
    if explicit:
        p = Path(explicit)
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such binary")
        return p
    cargo = shutil.which("cargo")
    if cargo and name in BINARY_PACKAGES:
        cmd = [cargo, "build", "--release", "--quiet", "-p", BINARY_PACKAGES[name], "--bin", name]
        r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"`{shlex.join(cmd)}` failed ({r.returncode}):\n{r.stderr.strip()}")
        return REPO / "target" / "release" / name
    found = [p for p in (REPO / "target" / prof / name for prof in ("release", "debug")) if p.exists()]
    if not found:
        raise FileNotFoundError(
            f"{name} is not built (looked in target/release and target/debug) and cargo is not on "
            f"PATH: build it (`cargo build --release -p {BINARY_PACKAGES.get(name, '?')} --bin {name}`), "
            f"or pass its path")
    p = max(found, key=lambda q: q.stat().st_mtime)
    print(f"warning: cargo is not on PATH; using {p} as built (it may be older than this checkout)",
          file=sys.stderr)
    return p


def run_tool(cmd: list[str]) -> str:
    r = subprocess.run([str(c) for c in cmd], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"`{shlex.join(str(c) for c in cmd)}` failed ({r.returncode}):\n{r.stderr.strip()}")
    return r.stdout


def generate_demos(out: Path, episodes: int, seed: int, image_size: int = 112, tail_s: float = 3.0,
                   binary: Path | None = None, late_release_fraction: float = 0.0,
                   late_release_s: tuple[float, float] = (0.1, 0.8), early_release_fraction: float = 0.0,
                   early_release_level: tuple[float, float] = (0.7, 0.88),
                   early_release_labels: str = "executed", scene: str = "default",
                   expert_delay_ms: float = 0.0) -> list[str]:
    """`awm-water-demos` into ``out``; ``scene`` is the preset, ``expert_delay_ms`` the delay the
    expert allows for (and the executed release lags by). Returns the command."""
    exe = find_binary("awm-water-demos", binary)
    cmd = [str(exe), "--episodes", str(episodes), "--seed", str(seed), "--out", str(out),
           "--image-size", str(image_size), "--tail-s", str(tail_s), "--force"]
    if scene != "default":
        cmd += ["--scene", scene]
    if expert_delay_ms:
        cmd += ["--expert-delay-ms", f"{expert_delay_ms:g}"]
    if late_release_fraction > 0:
        cmd += ["--late-release-fraction", str(late_release_fraction),
                "--late-release-s", f"{late_release_s[0]},{late_release_s[1]}"]
    if early_release_fraction > 0:
        cmd += ["--early-release-fraction", str(early_release_fraction),
                "--early-release-level", f"{early_release_level[0]},{early_release_level[1]}",
                "--early-release-labels", early_release_labels]
    run_tool(cmd)
    return cmd


def calibrate(demos: Path, out: Path, awm: Path) -> Path:
    """`awm calib audio DEMOS --out OUT` over every WAV of the demonstrations."""
    out.parent.mkdir(parents=True, exist_ok=True)
    run_tool([awm, "calib", "audio", demos, "--out", out])
    return out


def fbank(wav: Path, out: Path, calib: Path, awm: Path) -> np.ndarray:
    """`awm fbank WAV --calib CALIB`: normalised features [frames, 128] exactly as the daemon."""
    out.parent.mkdir(parents=True, exist_ok=True)
    run_tool([awm, "fbank", wav, "--out", out, "--calib", calib])
    return np.load(out)


# --------------------------------------------------------------------------------------------------
# The daemon's view of an episode
# --------------------------------------------------------------------------------------------------
# The frame condition's modes (the world model's `awm.frame_cond` "mode"; absent = "plan").
FRAME_COND_MODES = ("plan", "hold")


def fill_frame_cond(prev_chunk: np.ndarray | None, age_s: float, l_out: int, token_s: float,
                    step_s: float = CHUNK_STEP_S, mode: str = "plan") -> np.ndarray:
    """daemon/src/tick.rs `fill_frame_cond`. "plan": token k = the previous chunk at
    age + (k + 0.5)·token, linearly interpolated between its steps; zeros past its horizon.
    "hold": every token = the previous chunk now (at age), the velocity the robot executes:
    the world model predicts what will be heard if the robot keeps doing what it does, and
    never sees the decisions the chunk plans further on; zeros when now is past its horizon."""
    if mode not in FRAME_COND_MODES:
        raise ValueError(f"frame condition mode {mode!r}: one of {FRAME_COND_MODES}")
    out = np.zeros((l_out, 6), np.float32)
    if prev_chunk is None:
        return out
    steps = prev_chunk.shape[0]
    for k in range(l_out):
        p = (age_s + (k + 0.5) * token_s) / step_s if mode == "plan" else age_s / step_s
        if p >= steps:
            break
        i0 = int(math.floor(p))
        i1 = min(i0 + 1, steps - 1)
        a = np.float32(p - i0)
        out[k] = (np.float32(1.0) - a) * prev_chunk[i0] + a * prev_chunk[i1]
    return out


@dataclass
class EpisodeData:
    """One episode as the daemon sees it. `padded` = [T_in background | feats | T_out tail]."""

    name: str
    seed: int
    padded: np.ndarray  # [T_in + F + T_out, M] float32
    n_frames: int  # F, real frames
    n_avail: np.ndarray  # [T] complete frames at each tick
    frames: np.ndarray  # [T, S, S, 3] uint8 (memory-mapped)
    actions: np.ndarray  # [T, H, 6] float32
    frame_cond: np.ndarray  # [T, L_out, 6] float32
    train_ticks: np.ndarray  # tick indices used for the world model and the policy
    ticks: np.ndarray  # [T, 14] state (privileged; evaluation only)
    tool_pos: np.ndarray  # [T, 3] the tool position each tick sees (`tool_positions`)
    tick_columns: list
    meta: dict

    def window(self, i: int, t_in: int) -> np.ndarray:
        n = int(self.n_avail[i])
        return self.padded[n: n + t_in]  # padded is offset by t_in

    def future(self, i: int, t_in: int, t_out: int) -> np.ndarray:
        n = int(self.n_avail[i])
        return self.padded[t_in + n: t_in + n + t_out]

    def column(self, name: str) -> np.ndarray:
        return self.ticks[:, self.tick_columns.index(name)]


def pad_features(feats: np.ndarray, press_sample: int | None, t_in: int, t_out: int) -> np.ndarray:
    f = feats.shape[0]
    if press_sample is not None and press_sample > wd.FBANK_FRAME_LENGTH:
        n_pre = max(1, min(f, 1 + (press_sample - wd.FBANK_FRAME_LENGTH) // wd.FBANK_FRAME_SHIFT - 2))
    else:
        n_pre = max(1, min(f, 50))
    front = np.take(feats[:n_pre], np.arange(-t_in, 0) % n_pre, axis=0)
    k = max(1, min(f, 100))
    back = np.take(feats[f - k:], np.arange(t_out) % k, axis=0)
    return np.ascontiguousarray(np.concatenate([front, feats, back]), dtype=np.float32)


def load_episode(ep: "wd.Episode", feats: np.ndarray, cfg: ModelConfig, tail_s: float,
                 frame_cond: str = "plan") -> EpisodeData:
    t = ep.n_ticks
    n_avail = np.array([wd.fbank_frames_available(i) for i in range(t)], np.int64)
    if n_avail[-1] > feats.shape[0]:
        raise ValueError(f"{ep.path}: {feats.shape[0]} feature frames, tick {t - 1} needs {n_avail[-1]}")
    presses = [e["sample"] for e in ep.meta["events"] if e["kind"] == "press"]
    padded = pad_features(feats, presses[0] if presses else None, cfg.t_in, cfg.t_out)
    token_s = cfg.t_out * FRAME_S / cfg.l_out
    # The frame condition is the previous tick's chunk *as executed* (in the daemon, the policy's
    # chunk, which the streamer then executes): `plans`, which differ from the labels only during
    # a late-release perturbation.
    fc = np.stack([fill_frame_cond(ep.plans[i - 1] if i > 0 else None, TICK_S, cfg.l_out, token_s,
                                   mode=frame_cond)
                   for i in range(t)])
    drop = max(0, int(round((tail_s - KEEP_TAIL_S) / TICK_S))) if tail_s > KEEP_TAIL_S else 0
    return EpisodeData(
        name=ep.path.name, seed=int(ep.meta["seed"]), padded=padded, n_frames=feats.shape[0],
        n_avail=n_avail, frames=ep.frames, actions=np.ascontiguousarray(ep.actions, np.float32),
        frame_cond=fc, train_ticks=np.arange(max(1, t - drop)), ticks=ep.ticks,
        tool_pos=tool_positions(ep), tick_columns=list(ep.tick_columns), meta=ep.meta)


def load_demos(demos: Path, calib: Path, awm: Path, feat_dir: Path, cfg: ModelConfig,
               log=print, frame_cond: str = "plan") -> list[EpisodeData]:
    ds = wd.load_dataset(demos)
    tail_s = float(ds.meta.get("tail_s", 0.25))
    out = []
    for ep in ds:
        feats = fbank(ep.path / ep.meta["files"]["audio"], feat_dir / f"{ep.path.name}.npy", calib, awm)
        out.append(load_episode(ep, feats, cfg, tail_s, frame_cond))
    log(f"{len(out)} episodes, {sum(e.frames.shape[0] for e in out)} ticks "
        f"({sum(len(e.train_ticks) for e in out)} for training), features via {awm}")
    return out


def preprocess_images(frames: np.ndarray, cfg: ModelConfig) -> torch.Tensor:
    """uint8 [B, S, S, 3] -> [B, 3, 224, 224] as awm_camera::Preprocessor (whole frame, bilinear
    half-pixel resize without anti-aliasing, ImageNet normalisation). The per-channel affine
    normalisation commutes with the resize (its weights sum to 1), so it is applied first, on the
    smaller image."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).to(torch.float32)
    mean = torch.tensor(cfg.image_mean).reshape(1, 3, 1, 1)
    std = torch.tensor(cfg.image_std).reshape(1, 3, 1, 1)
    x = (x / 255.0 - mean) / std
    if x.shape[-2:] != (IMAGE_SIZE, IMAGE_SIZE):
        x = F.interpolate(x, size=(IMAGE_SIZE, IMAGE_SIZE), mode="bilinear", align_corners=False,
                          antialias=False)
    return x.contiguous()


def tool_positions(ep) -> np.ndarray:
    """[T, 3] the tool position the daemon's tick `i` sees: the newest arm state before the tick,
    that of streamer cycle ``per·i − 1`` (the cycles strictly before the deadline run first;
    daemon/src/virtual_time.rs), cycle 0's at tick 0."""
    t = ep.n_ticks
    per = max(1, ep.cycle_pose.shape[0] // max(1, t))
    idx = np.maximum(np.arange(t) * per - 1, 0)
    return np.ascontiguousarray(ep.cycle_pose[idx, :3], np.float32)


def pressed_centre(episodes: list["EpisodeData"]) -> list[float]:
    """The median tool position over the ticks with the button pressed (the press pose)."""
    pos = [e.tool_pos[e.column("button_pressed") > 0.5] for e in episodes]
    pos = np.concatenate([p for p in pos if len(p)] or [np.zeros((1, 3), np.float32)])
    return [float(v) for v in np.median(pos, axis=0)]


# --------------------------------------------------------------------------------------------------
# Pitch labels (the autoencoder's auxiliary target)
# --------------------------------------------------------------------------------------------------
SPEED_OF_SOUND_M_S = 343.0
END_CORRECTION = 0.6
# log(f0 / Hz) - LOG_PITCH_CENTRE is the auxiliary target (f0: 330 Hz - 5.1 kHz → about ±1.4).
LOG_PITCH_CENTRE = 7.0


def pitch_labels(e: EpisodeData, t_in: int) -> np.ndarray:
    """Per frame of ``e.padded``: log(f0) − LOG_PITCH_CENTRE of the air column's resonance, from
    the scene's privileged level (water/README.md, "Audio": f0 = c / 4 (H (1 − level) + 0.6 r)),
    NaN where no water runs (both ticks around the frame's centre must be flowing) and in the
    padding.

    Why: trained on reconstruction alone, the real-time autoencoder keeps the band energies but
    not the resonance line: the pitch of its reconstructions is off by a median 178 % against
    1.9 % for the features themselves (held-out seeds 1000..1004), so no policy downstream can
    read the level, let alone its rate, from the latents. The line is a few of 128 bins; its
    share of the reconstruction MSE is small next to the noise's."""
    n = e.n_frames
    out = np.full(e.padded.shape[0], np.nan, np.float32)
    p = e.meta["params"]
    h, r = float(p["bottle_height_m"]), float(p["bottle_radius_m"])
    level, flowing = e.column("level"), e.column("flowing")
    t = (np.arange(n) * wd.FBANK_FRAME_SHIFT + wd.FBANK_FRAME_LENGTH / 2) / 44100.0
    k = np.minimum((t / TICK_S).astype(np.int64), len(level) - 1)
    k1 = np.minimum(k + 1, len(level) - 1)
    lev = np.interp(t, np.arange(len(level)) * TICK_S, level)
    f0 = SPEED_OF_SOUND_M_S / (4.0 * (h * (1.0 - lev) + END_CORRECTION * r))
    ok = (flowing[k] > 0) & (flowing[k1] > 0)
    out[t_in: t_in + n] = np.where(ok, np.log(f0) - LOG_PITCH_CENTRE, np.nan)
    return out


def token_pitch(labels: np.ndarray, offset: int, frames: int, per_token: int) -> np.ndarray:
    """Mean label of each token of the crop ``labels[offset: offset + frames]``; NaN if any frame
    of the token has none."""
    return labels[offset: offset + frames].reshape(frames // per_token, per_token).mean(axis=1)


def fill_rate_per_s(e: EpisodeData) -> float:
    """The level's rise while flowing, fraction of the bottle per second (privileged: the
    episode's parameters), as the scene computes it (`EpisodeParams::fill_rate_per_s`)."""
    p = e.meta["params"]
    volume_l = np.pi * float(p["bottle_radius_m"]) ** 2 * float(p["bottle_height_m"]) * 1000.0
    return float(p["flow_rate_l_per_s"]) / volume_l
