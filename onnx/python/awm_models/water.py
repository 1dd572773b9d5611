"""Training the water-filling models (issue 6) from `awm-water-demos` demonstrations.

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

Training (the paper's recipe, scaled to the real-time size and a CPU budget): the autoencoder
(AudioMAE reconstruction of 256-frame crops from two 128-frame windows), then — encoder frozen,
latents standardised per channel by folding mean/std into the encoder's last and the decoder's
first linear layer — the world model (flow matching + velocity loss, context dropout 0.5), then
the policy on ground-truth future latents (flow-matching MSE on the chunk), and the baseline
policy the same way without future audio. AdamW, lr 1.5e-4, weight decay 1e-6, 500 warm-up
steps, cosine decay; adaLN-Zero initialisation.

The **baseline** ("no lookahead") uses the same six graphs and the same policy architecture; its
`policy_obs` multiplies `future_latents` by zero at its input, so the predicted future cannot
reach the policy (the 32 future tokens become constant tokens: position + segment embedding),
while the graph keeps the contract's inputs and the daemon runs it unchanged. Its audio encoder,
world model and decoder are the lookahead model's (trained once), so the only difference between
the two bundles is the policy.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import json
import math
import os
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx
import torch
import torch.nn.functional as F
from torch import nn

from . import losses
from .config import REALTIME, ModelConfig, TransformerSpec
from .contract import load_contract, validate_model
from .models import AudioDecoder, AudioEncoder, ImageEncoder, PolicyField, PolicyObs, WorldModelField
from .models import param_count
from .onnx_export import OPSET, export_graph, sha256_bytes

REPO = Path(__file__).resolve().parents[3]
WATER_PYTHON = REPO / "water" / "python"
if str(WATER_PYTHON) not in sys.path:
    sys.path.insert(0, str(WATER_PYTHON))
import awm_water_data as wd  # noqa: E402

TICK_S = 0.05
CHUNK_STEP_S = 0.05
FRAME_S = 0.01
IMAGE_SIZE = 224
MAX_BUNDLE_BYTES = 20 * 1024 * 1024
POLICY_GRAPHS = ("image_encoder", "policy_obs", "policy_field")
ACTION_SCALE_FLOOR = 0.02
T_WEIGHT_CLIP = 0.05
# `expert_phase` code of the hold (water/README.md, dataset format).
PHASE_HOLD = 2
# Seconds of the recorded tail (expert done, arm still) kept as training ticks.
KEEP_TAIL_S = 1.0

# A tiny configuration for the CI smoke training (same contract dims T/M/L/H/A, small widths).
TINY = ModelConfig(
    name="tiny",
    mel_patch=32,
    latent_channels=8,
    encoder=TransformerSpec(32, 1, 2),
    decoder=TransformerSpec(32, 1, 2),
    world_model=TransformerSpec(32, 1, 2),
    image_channels=(8, 8, 16, 16),
    image_features=16,
    policy_obs=TransformerSpec(32, 1, 2),
    policy_field=TransformerSpec(32, 1, 2),
    obs_cond=16,
    adaln_zero_init=True,
)
REALTIME_TRAINED = dataclasses.replace(REALTIME, adaln_zero_init=True)
MODEL_CONFIGS = {"realtime": REALTIME_TRAINED, "tiny": TINY}


@dataclass
class TrainConfig:
    """Steps, batches and optimiser of one training run."""

    model: str = "realtime"
    ae_steps: int = 600
    wm_steps: int = 2400
    policy_steps: int = 1800
    ae_batch: int = 32
    wm_batch: int = 64
    policy_batch: int = 64
    # The paper's AdamW 1.5e-4 is for ~230k steps (3000 epochs, batch 256); with ~1 % of that on
    # two CPU cores it underfits (world model, 800 steps: FM loss 0.39 vs 0.27 at 1e-3, predicted
    # spectrogram MSE 0.063 vs 0.052), so the learning rate is 1e-3. Weight decay, warm-up (500
    # steps, at most a fifth of a stage) and the cosine decay are the paper's.
    lr: float = 1e-3
    weight_decay: float = losses.WEIGHT_DECAY
    warmup_steps: int = losses.WARMUP_STEPS
    lambda_fm: float = 1.0
    lambda_v: float = 1.0
    context_dropout: float = losses.CONTEXT_DROPOUT
    max_grad_norm: float = 1.0
    # Initial gain on the frame-condition projection: planned velocities are ~0.05 m/s, so a
    # default-initialised Linear would start them near zero (an initialisation, not a graph change).
    frame_cond_init_gain: float = 10.0
    # "chunk": ChunkPolicyField (the network predicts the chunk in action-scale units);
    # "velocity": the plain PolicyField (v-prediction).
    policy_parametrisation: str = "chunk"
    # "residual": ResidualWorldModelField (the future predicted as a correction to the last
    # context token); "velocity": the plain WorldModelField (v-prediction).
    world_model_parametrisation: str = "residual"
    # The future latents the policy is trained on: "predicted" (the trained world model's
    # prediction at every training tick, the daemon's default step count, fresh N(0, I) noise —
    # what the policy gets at run time) or "truth" (the encoded recorded future, the paper's).
    policy_future: str = "predicted"
    # Policy ticks are drawn with weight `release_weight` in the window around each release
    # decision (`release_window_s` before the end of the hold to `release_after_s` after it, from
    # the recorded expert phase), 1 elsewhere: the release is the one decision the audio must
    # time, and it is a few percent of the ticks. 1 = uniform.
    release_weight: float = 4.0
    # The release window's weight also scales with the episode's fill rate: `release_weight ×
    # (rate / median rate) ** release_rate_power`. A release late by Δt overfills by rate × Δt, so
    # at power 1 a tick's weight follows what its timing error costs in level. 0 = off.
    release_rate_power: float = 0.0
    # Auxiliary supervision of the autoencoder's latents (training only; the graphs are
    # unchanged): a linear head on every latent token regresses the resonance's log-pitch, from
    # the scene's privileged level, where water runs through the whole token; weight of that
    # MSE next to the reconstruction's. 0 = off. `pitch_labels` says why.
    ae_pitch_weight: float = 1.0
    # policy_obs sees each latent token's change from the one before (DeltaPolicyObs).
    policy_obs_deltas: bool = False
    # policy_obs reads the arm's measured tool position (the contract's optional tool_position
    # input, `add_tool_position`), both variants alike.
    policy_tool_position: bool = False
    # The world model's frame condition (FRAME_COND_MODES): "hold", the velocity executed now,
    # held on every future token (what will be heard if the robot keeps on); "plan", the previous
    # chunk's plan over the future tokens (the world model is told when the robot will let go:
    # the bundles before "hold", 16 / 30 against 22 / 30 closed loop, water/README.md).
    frame_cond: str = "hold"
    release_window_s: float = 1.0
    release_after_s: float = 0.3
    seed: int = 0
    # The policies' own seed (initialisation, tick draws, flow noise); None = `seed`. Not part of
    # a checkpoint: a resumed run may train its policies from other seeds.
    policy_train_seed: int | None = None
    # Policy ensemble: each variant's policy is `policy_members` policies trained from seeds
    # `policy_train_seed + 1000 k` (member 0 is the single policy), exported as one graph set whose
    # vector field is the members' mean (`ensemble_policy`).
    policy_members: int = 1
    # Transformer blocks of policy_obs (0: the model configuration's).
    policy_obs_depth: int = 0
    # Future dropout: each training sample's future latents are zeroed (the standardised
    # latents' mean) with this probability, so the lookahead policy must also read the present
    # window and cannot lean on the world model's prediction alone (`drop_future`). The
    # baseline reads no future, so it comes out the same. 0 = off; drawn from its own generator,
    # so at 0 nothing else changes.
    policy_future_dropout: float = 0.0
    log_every: int = 50

    def __post_init__(self) -> None:
        if not 0.0 <= self.policy_future_dropout < 1.0:
            raise ValueError(f"policy_future_dropout {self.policy_future_dropout}: in [0, 1)")

    @property
    def cfg(self) -> ModelConfig:
        return MODEL_CONFIGS[self.model]

    @property
    def policy_cfg(self) -> ModelConfig:
        """The configuration the policies are built with: `cfg` with `policy_obs_depth` applied."""
        if not self.policy_obs_depth:
            return self.cfg
        return dataclasses.replace(self.cfg, policy_obs=dataclasses.replace(self.cfg.policy_obs,
                                                                            depth=self.policy_obs_depth))

    @property
    def policy_seeds(self) -> list[int]:
        base = self.seed if self.policy_train_seed is None else self.policy_train_seed
        return [base + MEMBER_SEED_STRIDE * k for k in range(self.policy_members)]


MEMBER_SEED_STRIDE = 1000


PRESETS = {
    # The bundled models (onnx/models/water*): ≈ 25 min on the 2-core dev machine.
    "bundled": TrainConfig(),
    # CI smoke training: seconds.
    "smoke": TrainConfig(model="tiny", ae_steps=3, wm_steps=3, policy_steps=3, ae_batch=4,
                         wm_batch=8, policy_batch=8, warmup_steps=2, log_every=1),
}


# --------------------------------------------------------------------------------------------------
# Binaries and features
# --------------------------------------------------------------------------------------------------
# The workspace package of each binary the training runs.
BINARY_PACKAGES = {"awm": "awm-daemon", "awm-water-demos": "awm-water"}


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
                   early_release_labels: str = "executed") -> list[str]:
    exe = find_binary("awm-water-demos", binary)
    cmd = [str(exe), "--episodes", str(episodes), "--seed", str(seed), "--out", str(out),
           "--image-size", str(image_size), "--tail-s", str(tail_s), "--force"]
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


# --------------------------------------------------------------------------------------------------
# Models
# --------------------------------------------------------------------------------------------------
class NoLookaheadPolicyObs(PolicyObs):
    """The baseline's policy_obs: the same module with its future input multiplied by zero."""

    def forward(self, current_latents, future_latents, image_features, tool_position=None):
        return super().forward(current_latents, future_latents * 0.0, image_features, tool_position)


class DeltaPolicyObs(PolicyObs):
    """policy_obs whose every latent token also enters with its change from the token before it
    (the current and the predicted tokens as one sequence along time; the first token's change
    is zero): ``lat_in(z_i) + delta_in(z_i − z_{i−1})``. The same inputs and output as the
    contract's policy_obs.

    Why: the release must come earlier the faster the bottle fills, and the fill rate is the
    slope of the pitch, a difference between tokens. With the pitch in the latents
    (``TrainConfig.ae_pitch_weight``) the trained policies still let go at the same level
    whatever the rate (water/README.md, "Results"); the change per token makes the slope a
    linear read-out."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__(cfg)
        self.delta_in = nn.Linear(cfg.latent_channels, cfg.policy_obs.width)

    def embed_latents(self, z: torch.Tensor) -> torch.Tensor:
        prev = torch.cat([z[:, :1], z[:, :-1]], dim=1)
        return self.lat_in(z) + self.delta_in(z + prev * -1.0)


class NoLookaheadDeltaPolicyObs(DeltaPolicyObs):
    """The baseline of DeltaPolicyObs: its future input multiplied by zero."""

    def forward(self, current_latents, future_latents, image_features, tool_position=None):
        return super().forward(current_latents, future_latents * 0.0, image_features, tool_position)


# The tool position enters policy_obs as (p - centre) / TOOL_POSITION_SCALE_M: the centre is the
# median pressed pose of the training data, so the button's travel (~1 cm) is ~0.5 units and the
# approach from home a few units.
TOOL_POSITION_SCALE_M = 0.02


class ToolEmbed(nn.Module):
    """[B, 3] tool position (base frame, m) -> [B, width]: standardised by constants baked into
    the graph, then a two-layer MLP."""

    def __init__(self, width: int, centre) -> None:
        super().__init__()
        self.register_buffer("centre", torch.tensor(centre, dtype=torch.float32).reshape(1, 3))
        self.mlp = nn.Sequential(nn.Linear(3, width), nn.GELU(), nn.Linear(width, width))

    def forward(self, p: torch.Tensor) -> torch.Tensor:
        return self.mlp((p + self.centre * -1.0) * (1.0 / TOOL_POSITION_SCALE_M))


def add_tool_position(obs: PolicyObs, centre) -> PolicyObs:
    """Gives a policy_obs module the contract's optional ``tool_position`` input: one more token,
    the arm's measured position. Without it the policy cannot tell the first millimetres of its
    own retract from the hold (water/README.md, "Where it fails")."""
    obs.tool_embed = ToolEmbed(obs.cfg.policy_obs.width, centre)
    obs.optional_inputs = ("tool_position",)
    return obs


def tool_positions(ep) -> np.ndarray:
    """[T, 3] the tool position the daemon's tick `i` sees: the newest arm state before the tick,
    that of streamer cycle ``per·i − 1`` (the cycles strictly before the deadline run first;
    daemon/src/sim.rs), cycle 0's at tick 0."""
    t = ep.n_ticks
    per = max(1, ep.cycle_pose.shape[0] // max(1, t))
    idx = np.maximum(np.arange(t) * per - 1, 0)
    return np.ascontiguousarray(ep.cycle_pose[idx, :3], np.float32)


def pressed_centre(episodes: list["EpisodeData"]) -> list[float]:
    """The median tool position over the ticks with the button pressed (the press pose)."""
    pos = [e.tool_pos[e.column("button_pressed") > 0.5] for e in episodes]
    pos = np.concatenate([p for p in pos if len(p)] or [np.zeros((1, 3), np.float32)])
    return [float(v) for v in np.median(pos, axis=0)]


class ChunkPolicyField(PolicyField):
    """The policy's vector field with the action chunk as the network's prediction.

    The network (the PolicyField DiT) predicts the clean chunk in units of a per-axis action
    scale, ``a_hat = s * f(obs, x_t, t)``, and the graph returns the velocity of the straight
    flow-matching path through it, ``v = (a_hat - x_t) / (1 - t)``: the same graph inputs, output
    and Euler integration as the contract's policy_field (for a deterministic target this is the
    exact optimum of the flow-matching loss, and the last Euler step lands on ``a_hat``). Velocities
    of ~5 cm/s against N(0, I) noise need ~1 % output precision from a plain v-prediction; the
    chunk prediction in action-scale units does not. t < 1 always at inference (t ≤ (N−1)/N).
    """

    def __init__(self, cfg: ModelConfig, action_scale=None) -> None:
        super().__init__(cfg)
        scale = torch.ones(cfg.action_dim) if action_scale is None else torch.as_tensor(action_scale, dtype=torch.float32)
        self.register_buffer("action_scale", scale.reshape(1, 1, cfg.action_dim).clone())

    def predict_chunk(self, obs_cond: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return super().forward(obs_cond, x_t, t) * self.action_scale

    def forward(self, obs_cond: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        a_hat = self.predict_chunk(obs_cond, x_t, t)
        return (a_hat + x_t * -1.0) / (t * -1.0 + 1.0).reshape(-1, 1, 1)


class EnsembleImageEncoder(nn.Module):
    """K image encoders side by side: image -> [B, K·D_img], member k's features in slice k."""

    def __init__(self, members: list[nn.Module]) -> None:
        super().__init__()
        self.members = nn.ModuleList(members)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return torch.cat([m(image) for m in self.members], dim=-1)


class EnsemblePolicyObs(nn.Module):
    """K policy_obs modules: member k reads the shared latents and its own slice of the image
    features and writes its slice of obs_cond [B, K·D_obs]."""

    def __init__(self, members: list[nn.Module]) -> None:
        super().__init__()
        self.members = nn.ModuleList(members)
        opts = {tuple(getattr(m, "optional_inputs", ())) for m in members}
        if len(opts) != 1:
            raise ValueError(f"ensemble members take different optional inputs: {sorted(opts)}")
        self.optional_inputs = opts.pop()

    def forward(self, current_latents, future_latents, image_features, tool_position=None):
        feats = image_features.chunk(len(self.members), dim=-1)
        return torch.cat([m(current_latents, future_latents, f, tool_position)
                          for m, f in zip(self.members, feats)], dim=-1)


class EnsemblePolicyField(nn.Module):
    """K policy vector fields, each on its slice of obs_cond; the velocity is their mean. For the
    chunk parametrisation that is the flow through the mean of the members' predicted chunks, so
    Euler's last step lands on the members' average chunk."""

    def __init__(self, members: list[nn.Module]) -> None:
        super().__init__()
        self.members = nn.ModuleList(members)

    def forward(self, obs_cond: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        obs = obs_cond.chunk(len(self.members), dim=-1)
        v = [m(o, x_t, t) for m, o in zip(self.members, obs)]
        return torch.stack(v).mean(0)


def ensemble_policy(members: list[dict[str, nn.Module]]) -> dict[str, nn.Module]:
    """The three policy graphs of an ensemble of trained policies (each a `build_policy` dict);
    export it with `ensemble_config` (D_img and D_obs K times the member's)."""
    if len(members) < 2:
        raise ValueError("an ensemble needs at least two members")
    return {
        "image_encoder": EnsembleImageEncoder([p["image_encoder"] for p in members]),
        "policy_obs": EnsemblePolicyObs([p["policy_obs"] for p in members]),
        "policy_field": EnsemblePolicyField([p["policy_field"] for p in members]),
    }


def policy_members(policy: dict[str, nn.Module]) -> int:
    """How many policies a policy dict holds: K for an `ensemble_policy`, else 1."""
    field = policy["policy_field"]
    return len(field.members) if isinstance(field, EnsemblePolicyField) else 1


def ensemble_config(cfg: ModelConfig, members: int) -> ModelConfig:
    """The model configuration an ensemble of `members` policies exports with."""
    if members == 1:
        return cfg
    return dataclasses.replace(cfg, image_features=cfg.image_features * members,
                               obs_cond=cfg.obs_cond * members)


class ResidualWorldModelField(WorldModelField):
    """The world model's vector field with the future latents as the network's prediction,
    anchored on the present.

    The DiT (WorldModelField) predicts the clean future as a correction to persistence,
    ``x1_hat = anchor + f(x_t, t | context, frame_cond)`` with ``anchor`` the last context token
    (the newest 80 ms of the window) repeated over the L_out future tokens, and the graph returns
    the velocity of the straight path through it, ``v = (x1_hat − x_t) / (1 − t)`` — the
    contract's inputs and output, integrated by the same Euler steps (t ≤ (N−1)/N < 1 at
    inference). Trained by `losses.world_model_loss` on x1_hat, with the weight of t > 0.95
    capped, like the policy's chunk parametrisation.

    Why: with the plain v-prediction and this CPU budget the predicted futures came out as the
    band-energy average, without the resonance lines that carry the level (water/README.md,
    "Results"). Persistence keeps the present lines in the prediction from the first step, and
    the network only has to learn how they move (the pitch's rise), which is small and smooth.
    With the context dropped (training's context dropout) the anchor is dropped with it.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__(cfg)
        self.register_buffer("spread", torch.ones(1, cfg.l_out, 1), persistent=False)

    def predict_future(self, x_t: torch.Tensor, t: torch.Tensor, context: torch.Tensor,
                       frame_cond: torch.Tensor, context_keep: torch.Tensor | None = None) -> torch.Tensor:
        anchor = context[:, -1:, :] * self.spread
        if context_keep is not None:
            anchor = anchor * context_keep.reshape(-1, 1, 1).to(anchor.dtype)
        return anchor + super().forward(x_t, t, context, frame_cond, context_keep)

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, context: torch.Tensor,
                frame_cond: torch.Tensor, context_keep: torch.Tensor | None = None) -> torch.Tensor:
        x1_hat = self.predict_future(x_t, t, context, frame_cond, context_keep)
        return (x1_hat + x_t * -1.0) / (t * -1.0 + 1.0).reshape(-1, 1, 1)


def chunk_policy_loss(policy_obs: nn.Module, field: ChunkPolicyField, current: torch.Tensor,
                      future: torch.Tensor, image_features: torch.Tensor, actions: torch.Tensor,
                      generator: torch.Generator | None = None, t_clip: float = T_WEIGHT_CLIP) -> torch.Tensor:
    """The flow-matching MSE ``mean (v − u)²`` of ChunkPolicyField, computed as
    ``mean ((a_hat − a) / (1 − t))²`` (identical, since v − u = (a_hat − a)/(1 − t)) with
    ``1 − t`` floored at ``t_clip`` (t > 0.95: weight capped at 400; never used at inference)."""
    obs = policy_obs(current, future, image_features)
    x_t, t, _ = losses.fm_sample(actions, generator)
    a_hat = field.predict_chunk(obs, x_t, t)
    w = (1 - t).clamp_min(t_clip).reshape(-1, *([1] * (actions.dim() - 1)))
    return torch.mean(((a_hat - actions) / w) ** 2)


def action_scale(actions: torch.Tensor, floor: float = ACTION_SCALE_FLOOR) -> list[float]:
    """Per-axis standard deviation of the training chunks, floored (the angular axes are 0 here)."""
    return actions.reshape(-1, actions.shape[-1]).std(0).clamp_min(floor).tolist()


def build_models(cfg: ModelConfig, seed: int, frame_cond_gain: float,
                 wm_parametrisation: str = "residual") -> dict[str, nn.Module]:
    if wm_parametrisation not in ("residual", "velocity"):
        raise ValueError(f"world_model_parametrisation {wm_parametrisation!r}: 'residual' or 'velocity'")
    torch.manual_seed(seed)
    m = {
        "audio_encoder": AudioEncoder(cfg),
        "audio_decoder": AudioDecoder(cfg),
        "world_model_field": (ResidualWorldModelField if wm_parametrisation == "residual" else WorldModelField)(cfg),
    }
    with torch.no_grad():
        m["world_model_field"].cond_in.weight.mul_(frame_cond_gain)
    return m


def build_policy(cfg: ModelConfig, seed: int, lookahead: bool, scale=None,
                 parametrisation: str = "chunk", deltas: bool = False,
                 tool_centre=None) -> dict[str, nn.Module]:
    """The three policy graphs; ``tool_centre`` (the press pose, m) gives policy_obs the optional
    tool_position input (`add_tool_position`)."""
    torch.manual_seed(seed + 1)
    if deltas:
        obs = DeltaPolicyObs if lookahead else NoLookaheadDeltaPolicyObs
    else:
        obs = PolicyObs if lookahead else NoLookaheadPolicyObs
    image, obs = ImageEncoder(cfg), obs(cfg)
    if tool_centre is not None:
        add_tool_position(obs, tool_centre)
    return {
        "image_encoder": image,
        "policy_obs": obs,
        "policy_field": ChunkPolicyField(cfg, scale) if parametrisation == "chunk" else PolicyField(cfg),
    }


@torch.no_grad()
def standardise_latents(enc: AudioEncoder, dec: AudioDecoder, specs: torch.Tensor) -> dict:
    """Folds per-channel (z − mean)/std of the encoder's latents into enc.to_latent and the inverse
    into dec.from_latent (exact: both are Linear layers), so the flow targets have unit scale."""
    z = torch.cat([enc(s) for s in specs.split(64)]).reshape(-1, enc.cfg.latent_channels)
    mu, sd = z.mean(0), z.std(0).clamp_min(1e-4)
    enc.to_latent.weight.div_(sd[:, None])
    enc.to_latent.bias.sub_(mu).div_(sd)
    dec.from_latent.bias.add_(dec.from_latent.weight @ mu)
    dec.from_latent.weight.mul_(sd[None, :])
    return {"mean": mu.tolist(), "std": sd.tolist()}


# --------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------
class Curve:
    """Mean loss per `every` steps."""

    def __init__(self, every: int) -> None:
        self.every, self.buf, self.points = every, [], []

    def add(self, step: int, loss: float, **parts: float) -> None:
        self.buf.append([loss, *parts.values()])
        self._keys = ["loss", *parts]
        if len(self.buf) == self.every:
            m = np.mean(self.buf, axis=0)
            self.points.append({"step": step + 1, **{k: round(float(v), 6) for k, v in zip(self._keys, m)}})
            self.buf = []

    def final(self, n: int = 4) -> dict:
        pts = self.points[-n:]
        return {k: round(float(np.mean([p[k] for p in pts])), 6) for k in pts[0] if k != "step"} if pts else {}


def _loop(name: str, params, steps: int, tc: TrainConfig, loss_fn, log) -> tuple[Curve, float]:
    opt = losses.make_optimizer(params, lr=tc.lr, weight_decay=tc.weight_decay)
    sched = losses.make_scheduler(opt, steps, min(tc.warmup_steps, max(1, steps // 5)))
    curve = Curve(max(1, min(tc.log_every, steps)))
    t0 = time.perf_counter()
    for step in range(steps):
        parts: dict = {}

        def fn():
            loss, p = loss_fn(step)
            parts.update({k: float(v) for k, v in p.items()})
            return loss

        loss = losses.train_step(fn, opt, sched, tc.max_grad_norm)
        if not math.isfinite(loss):
            raise FloatingPointError(f"{name}: loss is {loss} at step {step}")
        curve.add(step, loss, **parts)
        if curve.points and len(curve.buf) == 0 and (len(curve.points) % 10 == 0 or step + 1 == steps):
            p = curve.points[-1]
            log(f"  {name} step {p['step']:5d}/{steps}  " +
                "  ".join(f"{k} {v:.4f}" for k, v in p.items() if k != "step") +
                f"  ({time.perf_counter() - t0:.0f} s)")
    return curve, time.perf_counter() - t0


@dataclass
class Latents:
    """Per training tick: (episode, tick), current [N, L_in, C], true future [N, L_out, C],
    frame condition [N, L_out, 6], expert chunk [N, H, 6], tool position [N, 3]."""

    index: list
    current: torch.Tensor
    future: torch.Tensor
    frame_cond: torch.Tensor
    actions: torch.Tensor
    tool: torch.Tensor


def _stage_record(steps: int, batch: int, wall: float, curve: Curve) -> dict:
    return {"steps": steps, "batch": batch, "wall_s": round(wall, 1), "curve": curve.points,
            "final": curve.final()}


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


def autoencoder_pitch_loss(enc: AudioEncoder, dec: AudioDecoder, head: nn.Module, spec_out: torch.Tensor,
                           pitch: torch.Tensor, weight: float) -> tuple[torch.Tensor, dict]:
    """``losses.autoencoder_loss`` plus ``weight`` × the MSE of ``head(latent token)`` against the
    tokens' pitch labels ``pitch`` [B, L_out] (NaN = no label; ignored)."""
    windows = spec_out.split(enc.cfg.t_in, dim=2)
    z = torch.cat([enc(w) for w in windows], dim=1)
    rec = torch.mean((dec(z) - spec_out) ** 2)
    ok = torch.isfinite(pitch)
    if weight <= 0:
        return rec, {"recon": rec.detach()}
    if not bool(ok.any()):  # no water in the batch: no auxiliary term (reported as 0)
        return rec, {"recon": rec.detach(), "pitch": torch.zeros(())}
    aux = torch.mean((head(z)[..., 0][ok] - pitch[ok]) ** 2)
    return rec + weight * aux, {"recon": rec.detach(), "pitch": aux.detach()}


def train_autoencoder(enc: AudioEncoder, dec: AudioDecoder, episodes: list[EpisodeData], tc: TrainConfig,
                      rng: np.random.Generator, log=print) -> dict:
    """AudioMAE reconstruction of random T_out crops of the (padded) feature streams, plus, with
    ``tc.ae_pitch_weight`` > 0, the latents' auxiliary pitch regression (`pitch_labels`)."""
    cfg = tc.cfg
    crop_eps = [e for e in episodes if e.padded.shape[0] >= cfg.t_out]
    aux = tc.ae_pitch_weight > 0
    labels = [pitch_labels(e, cfg.t_in) for e in crop_eps] if aux else None
    with torch.random.fork_rng():  # the global stream (and so the bundles without it) unchanged
        torch.manual_seed(tc.seed + 29)
        head = nn.Linear(cfg.latent_channels, 1)

    def batch(b: int) -> tuple[torch.Tensor, torch.Tensor]:
        out = np.empty((b, 1, cfg.t_out, cfg.n_mels), np.float32)
        pitch = np.full((b, cfg.l_out), np.nan, np.float32)
        for j in range(b):
            q = rng.integers(len(crop_eps))
            e = crop_eps[q]
            o = rng.integers(e.padded.shape[0] - cfg.t_out + 1)
            out[j, 0] = e.padded[o: o + cfg.t_out]
            if aux:
                pitch[j] = token_pitch(labels[q], o, cfg.t_out, cfg.frames_per_latent)
        return torch.from_numpy(out), torch.from_numpy(pitch)

    def loss(step):
        if not aux:
            return losses.autoencoder_loss(enc, dec, batch(tc.ae_batch)[0]), {}
        return autoencoder_pitch_loss(enc, dec, head, *batch(tc.ae_batch), tc.ae_pitch_weight)

    enc.train(), dec.train()
    log(f"autoencoder: {tc.ae_steps} steps, batch {tc.ae_batch}" +
        (f", pitch weight {tc.ae_pitch_weight:g}" if aux else ""))
    params = list(enc.parameters()) + list(dec.parameters()) + (list(head.parameters()) if aux else [])
    curve, wall = _loop("autoencoder", params, tc.ae_steps, tc, loss, log)
    enc.eval(), dec.eval()
    return _stage_record(tc.ae_steps, tc.ae_batch, wall, curve)


@torch.no_grad()
def encode_ticks(enc: AudioEncoder, episodes: list[EpisodeData], index: list, cfg: ModelConfig) -> Latents:
    cur = np.empty((len(index), cfg.l_in, cfg.latent_channels), np.float32)
    fut = np.empty((len(index), cfg.l_out, cfg.latent_channels), np.float32)
    for s in range(0, len(index), 256):
        chunk = index[s: s + 256]
        w = np.stack([episodes[k].window(i, cfg.t_in) for k, i in chunk])[:, None]
        f = np.stack([episodes[k].future(i, cfg.t_in, cfg.t_out) for k, i in chunk])[:, None]
        cur[s: s + len(chunk)] = enc(torch.from_numpy(w)).numpy()
        halves = [enc(torch.from_numpy(np.ascontiguousarray(h)))
                  for h in np.split(f, cfg.t_out // cfg.t_in, axis=2)]
        fut[s: s + len(chunk)] = torch.cat(halves, dim=1).numpy()
    fcond = np.stack([episodes[k].frame_cond[i] for k, i in index])
    acts = np.stack([episodes[k].actions[i] for k, i in index])
    tool = np.stack([episodes[k].tool_pos[i] for k, i in index]).astype(np.float32)
    return Latents(index, *map(torch.from_numpy, (cur, fut, fcond, acts, tool)))


def train_world_model(wm: WorldModelField, lat: Latents, tc: TrainConfig, rng: np.random.Generator,
                      gen: torch.Generator, log=print) -> dict:
    wm.train()
    log(f"world model: {tc.wm_steps} steps, batch {tc.wm_batch}")

    def loss(step):
        j = torch.from_numpy(rng.integers(len(lat.index), size=tc.wm_batch))
        return losses.world_model_loss(wm, lat.future[j], lat.current[j], lat.frame_cond[j], tc.lambda_fm,
                                       tc.lambda_v, tc.context_dropout, gen)

    curve, wall = _loop("world model", wm.parameters(), tc.wm_steps, tc, loss, log)
    wm.eval()
    return _stage_record(tc.wm_steps, tc.wm_batch, wall, curve)


def release_weights(episodes: list[EpisodeData], index: list, tc: TrainConfig) -> np.ndarray:
    """Sampling weight of every training tick: `tc.release_weight` from `release_window_s` before
    the end of each hold (the expert's phase leaves `hold`) to `release_after_s` after it (times
    the episode's relative fill rate to `release_rate_power`), else 1."""
    w = np.ones(len(index))
    if tc.release_weight == 1.0:
        return w
    by_ep: dict[int, np.ndarray] = {}
    for k, e in enumerate(episodes):
        phase = e.column("expert_phase")
        ends = [i for i in range(1, len(phase)) if phase[i - 1] == PHASE_HOLD and phase[i] != PHASE_HOLD]
        mark = np.zeros(len(phase), bool)
        for i in ends:
            lo = max(0, i - int(round(tc.release_window_s / TICK_S)))
            mark[lo: i + int(round(tc.release_after_s / TICK_S)) + 1] = True
        by_ep[k] = mark
    scale = np.ones(len(episodes))
    if tc.release_rate_power:
        rates = np.array([fill_rate_per_s(e) for e in episodes])
        scale = (rates / np.median(rates)) ** tc.release_rate_power
    for j, (k, i) in enumerate(index):
        if by_ep[k][i]:
            w[j] = tc.release_weight * scale[k]
    return w


def fill_rate_per_s(e: EpisodeData) -> float:
    """The level's rise while flowing, fraction of the bottle per second (privileged: the
    episode's parameters), as the scene computes it (`EpisodeParams::fill_rate_per_s`)."""
    p = e.meta["params"]
    volume_l = np.pi * float(p["bottle_radius_m"]) ** 2 * float(p["bottle_height_m"]) * 1000.0
    return float(p["flow_rate_l_per_s"]) / volume_l


def train_policies(policies: dict[str, dict[str, nn.Module]], episodes: list[EpisodeData], lat: Latents,
                   tc: TrainConfig, log=print, parallel: bool = False) -> dict[str, dict]:
    """Flow-matching policies on ground-truth future latents (the paper's recipe), trained in lock
    step: every step draws one batch (ticks, camera frames preprocessed once) and each policy takes
    its own optimiser step on it with its own noise generator seeded alike — so the lookahead and
    the baseline policy see the same data and noise in the same order, exactly as two separate
    runs with the same seed would, at the cost of one image preprocessing per step. With
    ``parallel`` the policies' steps run in threads side by side (torch releases the GIL in its
    ops): the same numbers, in about the time of one policy on two cores."""
    cfg = tc.cfg
    steps = tc.policy_steps
    seed = tc.policy_seeds[0]
    rng = np.random.default_rng(seed + 17)
    state = {}
    for name, p in policies.items():
        for mod in p.values():
            mod.train()
        params = [q for mod in p.values() for q in mod.parameters()]
        opt = losses.make_optimizer(params, lr=tc.lr, weight_decay=tc.weight_decay)
        sched = losses.make_scheduler(opt, steps, min(tc.warmup_steps, max(1, steps // 5)))
        state[name] = {"opt": opt, "sched": sched, "gen": torch.Generator().manual_seed(seed + 17),
                       "curve": Curve(max(1, min(tc.log_every, steps)))}
    drop_gen = torch.Generator().manual_seed(seed + 29)
    log(f"policies ({', '.join(policies)}): {steps} steps, batch {tc.policy_batch}" +
        (f", future dropout {tc.policy_future_dropout:g}" if tc.policy_future_dropout else ""))
    t0 = time.perf_counter()
    weights = release_weights(episodes, lat.index, tc)
    p_tick = weights / weights.sum()
    log(f"  release window: {int((weights > 1).sum())} of {len(weights)} ticks, weight {tc.release_weight:g} "
        f"({100 * p_tick[weights > 1].sum():.0f} % of the draws)")
    pool = (concurrent.futures.ThreadPoolExecutor(len(policies), thread_name_prefix="policy")
            if parallel and len(policies) > 1 else None)
    try:
        for step in range(steps):
            if tc.release_weight == 1.0:  # uniform: the draws of the earlier bundles
                j = rng.integers(len(lat.index), size=tc.policy_batch)
            else:
                j = rng.choice(len(lat.index), size=tc.policy_batch, p=p_tick)
            imgs = preprocess_images(np.stack([episodes[lat.index[q][0]].frames[lat.index[q][1]] for q in j]), cfg)
            jt = torch.from_numpy(j)
            cur, fut, acts, tool = lat.current[jt], lat.future[jt], lat.actions[jt], lat.tool[jt]
            if tc.policy_future_dropout:
                fut = drop_future(fut, tc.policy_future_dropout, drop_gen)

            def policy_step(name: str) -> float:
                p, st = policies[name], state[name]
                fn = chunk_policy_loss if isinstance(p["policy_field"], ChunkPolicyField) else losses.policy_loss
                obs_fn = p["policy_obs"]
                if "tool_position" in obs_fn.optional_inputs:
                    obs_fn = functools.partial(obs_fn, tool_position=tool)
                return losses.train_step(lambda: fn(obs_fn, p["policy_field"], cur, fut,
                                                    p["image_encoder"](imgs), acts, st["gen"]),
                                         st["opt"], st["sched"], tc.max_grad_norm)

            # Each policy's step only reads the shared batch and touches its own modules, optimiser
            # and generator, so in a pool they run side by side and come out as they do one by one.
            step_losses = (dict(zip(policies, pool.map(policy_step, policies))) if pool is not None
                           else {name: policy_step(name) for name in policies})
            for name, loss in step_losses.items():
                if not math.isfinite(loss):
                    raise FloatingPointError(f"policy {name}: loss is {loss} at step {step}")
                state[name]["curve"].add(step, loss)
            c = next(iter(state.values()))["curve"]
            if c.points and len(c.buf) == 0 and (len(c.points) % 10 == 0 or step + 1 == steps):
                log(f"  policies step {step + 1:5d}/{steps}  " +
                    "  ".join(f"{n} {st['curve'].points[-1]['loss']:.4f}" for n, st in state.items()) +
                    f"  ({time.perf_counter() - t0:.0f} s)")
        wall = time.perf_counter() - t0
    finally:
        if pool is not None:
            pool.shutdown()
    for p in policies.values():
        for mod in p.values():
            mod.eval()
    return {name: _stage_record(steps, tc.policy_batch, wall, st["curve"]) for name, st in state.items()}


def drop_future(future: torch.Tensor, p: float, gen: torch.Generator) -> torch.Tensor:
    """``future`` [B, T, D] with each sample's tokens zeroed with probability ``p`` (one draw per
    sample; the others untouched)."""
    keep = torch.rand(future.shape[0], generator=gen) >= p
    return future * keep.to(future.dtype).reshape(-1, *([1] * (future.dim() - 1)))


@torch.no_grad()
def predict_futures(wm: WorldModelField, lat: Latents, steps: int, gen: torch.Generator,
                    batch: int = 512) -> torch.Tensor:
    """The world model's future latents at every tick (Euler from N(0, I), as the daemon runs it)."""
    from .integrate import integrate

    out = torch.empty_like(lat.future)
    for s in range(0, len(lat.index), batch):
        sl = slice(s, s + batch)
        x0 = torch.randn(lat.future[sl].shape, generator=gen)
        cur, fc = lat.current[sl], lat.frame_cond[sl]
        out[sl] = integrate(lambda x, t: wm(x, t, cur, fc), x0, steps)
    return out


def train(episodes: list[EpisodeData], tc: TrainConfig, log=print,
          policy_episodes: list[EpisodeData] | None = None, pretrained: dict | None = None,
          variants: tuple[str, ...] = ("lookahead", "no_lookahead"), parallel: bool = False) -> dict:
    """Trains the autoencoder, world model and both policies; returns modules and the record.

    ``policy_episodes`` (cross-fitting): the policies train on these episodes instead, with the
    world model's predictions of futures it was not trained on — what it gives at run time. On
    its own training episodes the world model predicts better than on new ones, and a policy that
    learns to trust those predictions is misled by the ones it gets in a trial.

    ``pretrained`` (a ``checkpoint`` returned by an earlier run, `load_checkpoint`): the
    autoencoder and the world model are taken from it instead of trained, and the noise
    generator continues where that run's did, so the policies come out as that run's would
    have on the same policy episodes. The result's ``checkpoint`` is what a later run resumes."""
    cfg = tc.cfg
    rng = np.random.default_rng(tc.seed)
    gen = torch.Generator().manual_seed(tc.seed)
    m = build_models(cfg, tc.seed, tc.frame_cond_init_gain, tc.world_model_parametrisation)
    record: dict = {"train_config": dataclasses.asdict(tc), "stages": {}}
    enc, dec = m["audio_encoder"], m["audio_decoder"]
    if pretrained is None:
        record["stages"]["autoencoder"] = train_autoencoder(enc, dec, episodes, tc, rng, log)

        # Latents of every training tick (encoder frozen, standardised).
        t0 = time.perf_counter()
        index = [(k, int(i)) for k, e in enumerate(episodes) for i in e.train_ticks]
        pick = rng.choice(len(index), min(len(index), 2048), replace=False)
        sample = torch.from_numpy(np.stack([episodes[index[j][0]].window(index[j][1], cfg.t_in) for j in pick])[:, None])
        record["latent_standardisation"] = standardise_latents(enc, dec, sample)
        lat = encode_ticks(enc, episodes, index, cfg)
        log(f"latents of {len(index)} ticks in {time.perf_counter() - t0:.0f} s "
            f"(future latents: mean {lat.future.mean():.3f}, std {lat.future.std():.3f})")
        record["stages"]["latents"] = {"ticks": len(index), "wall_s": round(time.perf_counter() - t0, 1)}

        record["stages"]["world_model"] = train_world_model(m["world_model_field"], lat, tc, rng, gen, log)
    else:
        check_resumable(pretrained, tc)
        for name, mod in m.items():
            mod.load_state_dict(pretrained["models"][name])
            mod.eval()
        gen.set_state(pretrained["gen_state"])
        for k in ("autoencoder", "latents", "world_model"):
            record["stages"][k] = pretrained["record"]["stages"][k]
        record["latent_standardisation"] = pretrained["record"]["latent_standardisation"]
        record["resumed"] = pretrained.get("source", "a checkpoint")
        log(f"autoencoder and world model from {record['resumed']}")
        if policy_episodes is None:
            policy_episodes = episodes
    checkpoint = {
        "format": CHECKPOINT_FORMAT,
        "models": {name: {k: v.clone() for k, v in mod.state_dict().items()} for name, mod in m.items()},
        "gen_state": gen.get_state().clone(),
        "record": {"stages": {k: record["stages"][k] for k in ("autoencoder", "latents", "world_model")},
                   "latent_standardisation": record["latent_standardisation"]},
        "train_config": dataclasses.asdict(tc),
    }

    if policy_episodes is not None:
        t0 = time.perf_counter()
        episodes = policy_episodes
        index = [(k, int(i)) for k, e in enumerate(episodes) for i in e.train_ticks]
        lat = encode_ticks(enc, episodes, index, cfg)
        record["stages"]["policy_latents"] = {"episodes": len(episodes), "ticks": len(index),
                                              "wall_s": round(time.perf_counter() - t0, 1)}
        log(f"policy episodes: latents of {len(index)} ticks of {len(episodes)} episodes the world "
            f"model did not see, in {time.perf_counter() - t0:.0f} s")
    if tc.policy_future == "predicted":
        t0 = time.perf_counter()
        lat = dataclasses.replace(lat, future=predict_futures(m["world_model_field"], lat, cfg.world_model_steps, gen))
        record["stages"]["predicted_futures"] = {"ticks": len(index), "steps": cfg.world_model_steps,
                                                 "wall_s": round(time.perf_counter() - t0, 1)}
        log(f"world-model futures of {len(index)} ticks in {time.perf_counter() - t0:.0f} s")
    elif tc.policy_future != "truth":
        raise ValueError(f"policy_future {tc.policy_future!r}: 'predicted' or 'truth'")
    policies = {}
    scale = action_scale(lat.actions)
    record["action_scale"] = scale
    centre = None
    if tc.policy_tool_position:
        centre = pressed_centre(episodes)
        record["tool_position"] = {"centre_m": centre, "scale_m": TOOL_POSITION_SCALE_M}
    if tc.policy_members < 1:
        raise ValueError(f"policy_members {tc.policy_members}: at least 1")
    members: dict[str, list[dict[str, nn.Module]]] = {}
    pcfg = tc.policy_cfg
    for k, pseed in enumerate(tc.policy_seeds):
        trained = {}
        for variant, lookahead in (("lookahead", True), ("no_lookahead", False)):
            if variant in variants:
                trained[variant] = build_policy(pcfg, pseed, lookahead, scale, tc.policy_parametrisation,
                                                tc.policy_obs_deltas, centre)
        if tc.policy_members > 1:
            log(f"ensemble member {k + 1} of {tc.policy_members} (policy seed {pseed})")
        member_tc = dataclasses.replace(tc, policy_train_seed=pseed, policy_members=1)
        for variant, rec in train_policies(trained, episodes, lat, member_tc, log, parallel).items():
            record["stages"][f"policy_{variant}" + (f"_member{k}" if k else "")] = rec
            members.setdefault(variant, []).append(trained[variant])
    for variant, ms in members.items():
        policies[variant] = ms[0] if len(ms) == 1 else ensemble_policy(ms)
    return {"models": m, "policies": policies, "members": members, "record": record, "checkpoint": checkpoint}


CHECKPOINT_FORMAT = "awm-water-checkpoint-1"
# What the autoencoder and the world model depend on: a checkpoint resumes only a run that agrees.
RESUME_KEYS = ("model", "ae_steps", "wm_steps", "ae_batch", "wm_batch", "lr", "weight_decay", "warmup_steps",
               "lambda_fm", "lambda_v", "context_dropout", "max_grad_norm", "frame_cond_init_gain",
               "world_model_parametrisation", "ae_pitch_weight", "seed", "frame_cond")


# Settings whose default changed after checkpoints without them were written.
LEGACY_DEFAULTS = {"frame_cond": "plan"}


def check_resumable(ckpt: dict, tc: TrainConfig) -> None:
    """A checkpoint made with other autoencoder or world-model settings is an error naming them."""
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{ckpt.get('source', 'checkpoint')}: not a {CHECKPOINT_FORMAT} checkpoint")
    have = ckpt["train_config"]
    # A key a checkpoint predates had the value it had then: the default, except where the
    # default changed since (LEGACY_DEFAULTS).
    default = {f.name: f.default for f in dataclasses.fields(TrainConfig)} | LEGACY_DEFAULTS
    diff = [f"{k}: checkpoint {have.get(k, default[k])!r}, this run {getattr(tc, k)!r}" for k in RESUME_KEYS
            if have.get(k, default[k]) != getattr(tc, k)]
    if diff:
        raise ValueError(f"{ckpt.get('source', 'checkpoint')} was trained with other settings: " + "; ".join(diff))


def save_checkpoint(ckpt: dict, path: Path, **extra) -> None:
    torch.save({**ckpt, **extra}, path)


def load_checkpoint(path: Path) -> dict:
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ckpt, dict):
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} checkpoint")
    ckpt["source"] = str(path)
    return ckpt


# --------------------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------------------
def export_bundle(modules: dict[str, nn.Module], cfg: ModelConfig, out_dir: Path, *, variant: str,
                  seed: int, command: str | None, dataset: dict, calib: Path, training: dict,
                  notes: str = "", cache: dict | None = None, frame_cond: str = "plan",
                  policy_cfg: ModelConfig | None = None) -> dict:
    """Writes the six graphs (awm.trained = "true"), calib.toml, training.json and manifest.json.
    ``cache`` (a dict kept across calls) reuses the export of a module already exported.
    ``policy_cfg``: the configuration `policy_obs` was built with where it differs from ``cfg``
    (`TrainConfig.policy_cfg`, `--policy-obs-depth`); that graph's awm.config records it."""
    out_dir.mkdir(parents=True, exist_ok=True)
    contract = load_contract()
    graphs = {}
    cache = {} if cache is None else cache
    # An ensemble's graphs are wider (D_img, D_obs); all six graphs carry the same awm.dims.
    members = policy_members(modules)
    cfg, pcfg = ensemble_config(cfg, members), ensemble_config(policy_cfg or cfg, members)
    for graph in contract["profiles"]["water"]:
        module = modules[graph].eval()
        key = (id(module), graph, variant if graph in POLICY_GRAPHS else None, members)
        if key in cache:
            data, entry = cache[key]
            (out_dir / entry["file"]).write_bytes(data)
            graphs[graph] = entry
            continue
        model = export_graph(module, pcfg if graph == "policy_obs" else cfg, graph, seed)
        meta = {p.key: p.value for p in model.metadata_props}
        meta["awm.trained"] = "true"
        if graph in POLICY_GRAPHS:  # the audio graphs stay byte-identical across variants
            meta["awm.variant"] = variant
            if members > 1:
                meta["awm.policy_members"] = str(members)
        meta["awm.dataset_seed"] = str(dataset.get("seed"))
        if graph == "world_model_field" and frame_cond != "plan":  # absent "mode" = "plan"
            doc = json.loads(meta["awm.frame_cond"])
            doc["mode"] = frame_cond
            doc["meaning"] = ("the end-effector velocity (vx, vy, vz, wx, wy, wz) the latest action chunk "
                              "commands now, the same on every future token (the robot keeps on); zeros "
                              "where unknown")
            meta["awm.frame_cond"] = json.dumps(doc)
        del model.metadata_props[:]
        for k, v in meta.items():
            p = model.metadata_props.add()
            p.key, p.value = k, v
        validate_model(model, graph, contract)
        data = model.SerializeToString()
        fname = f"{graph}.onnx"
        (out_dir / fname).write_bytes(data)
        graphs[graph] = {"file": fname, "sha256": sha256_bytes(data), "bytes": len(data),
                         "params": param_count(module), "contract_version": contract["contract_version"],
                         "trained": True, "opset": OPSET, "ops": sorted({n.op_type for n in model.graph.node})}
        cache[key] = (data, graphs[graph])
    shutil.copyfile(calib, out_dir / "calib.toml")
    (out_dir / "training.json").write_text(json.dumps(training, indent=1) + "\n")
    manifest = {
        "contract_version": contract["contract_version"],
        "model_config": cfg.name,
        "variant": variant,
        "trained": True,
        "seed": seed,
        "policy_members": members,
        "dims": cfg.dims(),
        "default_steps": {"world_model_field": cfg.world_model_steps, "policy_field": cfg.policy_steps},
        "frame_cond": frame_cond,
        "command": command,
        "dataset": dataset,
        "calib": {"file": "calib.toml", "sha256": sha256_bytes((out_dir / "calib.toml").read_bytes()),
                  "note": "the daemon must normalise with this file: awmd.toml [audio] calib = "
                          f"\"{out_dir.as_posix()}/calib.toml\""},
        "camera": {"frame_size": dataset.get("image_size"), "preprocess": "whole frame, bilinear "
                   "(half-pixel, no antialias) to 224x224, ImageNet mean/std, NCHW"},
        "notes": notes,
        "training": {k: {kk: vv for kk, vv in v.items() if kk != "curve"}
                     for k, v in training.get("stages", {}).items()},
        "torch": torch.__version__.split("+")[0],
        "onnx": onnx.__version__,
        "graphs": graphs,
    }
    total = sum(g["bytes"] for g in graphs.values())
    manifest["total_bytes"] = total
    (out_dir / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


LOOKAHEAD_NOTES = ("Trained on awm-water-demos expert demonstrations (onnx/python/README.md, "
                   "'Training on the water scene'). The policy reads current and predicted future "
                   "audio latents and the camera image.")
BASELINE_NOTES = ("No-lookahead baseline: the same graphs as ../water except policy_obs, whose "
                  "future_latents input is multiplied by zero (the predicted future cannot reach the "
                  "policy; the daemon runs the graph set unchanged). Policy trained like ../water's.")
