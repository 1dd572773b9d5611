"""Training the water models: the run's settings (`TrainConfig`, `PRESETS`), the policies'
and the autoencoder's losses, the three stages, the whole run (`train`) and its checkpoint.

Training (the paper's recipe, scaled to the real-time size and a CPU budget): the autoencoder
(AudioMAE reconstruction of 256-frame crops from two 128-frame windows), then — encoder frozen,
latents standardised per channel by folding mean/std into the encoder's last and the decoder's
first linear layer — the world model (flow matching + velocity loss, context dropout 0.5), then
the policy on ground-truth future latents (flow-matching MSE on the chunk), and the baseline
policy the same way without future audio. AdamW, lr 1.5e-4, weight decay 1e-6, 500 warm-up
steps, cosine decay; adaLN-Zero initialisation.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .. import losses
from ..config import ModelConfig
from ..models import AudioDecoder, AudioEncoder, WorldModelField
from .data import PHASE_HOLD, TICK_S, EpisodeData, fill_rate_per_s, pitch_labels, preprocess_images
from .data import pressed_centre, token_pitch
from .models import MODEL_CONFIGS, TOOL_POSITION_SCALE_M, ChunkPolicyField, build_models, build_policy
from .models import ensemble_policy

ACTION_SCALE_FLOOR = 0.02
T_WEIGHT_CLIP = 0.05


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
    # At most this many training ticks of each set of episodes (the world model's, the
    # policies'), evenly spaced (`limit_ticks`); 0 = all. Every tick costs encoder passes and,
    # with predicted futures, world-model passes: a smoke run of the paper configuration on a
    # CPU keeps a few.
    max_ticks: int = 0
    log_every: int = 50

    def __post_init__(self) -> None:
        if not 0.0 <= self.policy_future_dropout < 1.0:
            raise ValueError(f"policy_future_dropout {self.policy_future_dropout}: in [0, 1)")
        for name in ("ae_batch", "wm_batch", "policy_batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} {getattr(self, name)}: at least 1")
        if self.max_ticks < 0:
            raise ValueError(f"max_ticks {self.max_ticks}: at least 0 (0: all ticks)")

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


@torch.no_grad()
def standardise_latents(enc: AudioEncoder, dec: AudioDecoder, specs: torch.Tensor) -> dict:
    """Folds per-channel (z − mean)/std of the encoder's latents into enc.to_latent and the inverse
    into dec.from_latent (exact: both are Linear layers), so the flow targets have unit scale."""
    device = module_device(enc)
    z = torch.cat([enc(s.to(device)) for s in specs.split(64)]).reshape(-1, enc.cfg.latent_channels)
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


def _stage_record(steps: int, batch: int, wall: float, curve: Curve, device: torch.device | None = None) -> dict:
    """A stage's record; ``device``, where it trained, is recorded when given."""
    rec = {"steps": steps, "batch": batch, "wall_s": round(wall, 1)}
    if device is not None:
        rec["device"] = str(device)
    return {**rec, "curve": curve.points, "final": curve.final()}


def limit_ticks(index: list, n: int) -> list:
    """At most ``n`` entries of ``index``, evenly spaced from the first to the last; all of them
    for ``n`` = 0."""
    if not n or len(index) <= n:
        return index
    keep = np.unique(np.linspace(0, len(index) - 1, n).round().astype(np.int64))
    return [index[j] for j in keep]


def module_device(module: nn.Module) -> torch.device:
    """The device of ``module``'s parameters (the CPU for a module without any)."""
    return next((p.device for p in module.parameters()), torch.device("cpu"))


def resolve_device(name: str) -> torch.device:
    """``name`` ("cpu", "cuda" or "cuda:N") as a torch device; a ValueError saying why when it is
    not one of those, or CUDA is asked for and torch has none (or not that many)."""
    if name == "cpu":
        return torch.device("cpu")
    head, sep, index = name.partition(":")
    if head != "cuda" or (sep and not index.isdigit()):
        raise ValueError(f"{name!r}: cpu, cuda or cuda:N")
    if not torch.cuda.is_available():
        raise ValueError(f"{name!r}: torch.cuda.is_available() is false (no CUDA device, or a CPU-only torch "
                         f"{torch.__version__})")
    if index and int(index) >= torch.cuda.device_count():
        raise ValueError(f"{name!r}: torch sees {torch.cuda.device_count()} CUDA device(s)")
    return torch.device(name)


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
    device = module_device(enc)
    with torch.random.fork_rng():  # the global stream (and so the bundles without it) unchanged
        torch.manual_seed(tc.seed + 29)
        head = nn.Linear(cfg.latent_channels, 1).to(device)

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
        return torch.from_numpy(out).to(device), torch.from_numpy(pitch).to(device)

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
    return _stage_record(tc.ae_steps, tc.ae_batch, wall, curve, device)


@torch.no_grad()
def encode_ticks(enc: AudioEncoder, episodes: list[EpisodeData], index: list, cfg: ModelConfig) -> Latents:
    cur = np.empty((len(index), cfg.l_in, cfg.latent_channels), np.float32)
    fut = np.empty((len(index), cfg.l_out, cfg.latent_channels), np.float32)
    device = module_device(enc)
    for s in range(0, len(index), 256):
        chunk = index[s: s + 256]
        w = np.stack([episodes[k].window(i, cfg.t_in) for k, i in chunk])[:, None]
        f = np.stack([episodes[k].future(i, cfg.t_in, cfg.t_out) for k, i in chunk])[:, None]
        cur[s: s + len(chunk)] = enc(torch.from_numpy(w).to(device)).cpu().numpy()
        halves = [enc(torch.from_numpy(np.ascontiguousarray(h)).to(device))
                  for h in np.split(f, cfg.t_out // cfg.t_in, axis=2)]
        fut[s: s + len(chunk)] = torch.cat(halves, dim=1).cpu().numpy()
    fcond = np.stack([episodes[k].frame_cond[i] for k, i in index])
    acts = np.stack([episodes[k].actions[i] for k, i in index])
    tool = np.stack([episodes[k].tool_pos[i] for k, i in index]).astype(np.float32)
    return Latents(index, *map(torch.from_numpy, (cur, fut, fcond, acts, tool)))


def train_world_model(wm: WorldModelField, lat: Latents, tc: TrainConfig, rng: np.random.Generator,
                      gen: torch.Generator, log=print) -> dict:
    wm.train()
    device = module_device(wm)
    log(f"world model: {tc.wm_steps} steps, batch {tc.wm_batch}")

    def loss(step):
        # The latents stay on the CPU; each batch goes to the model's device.
        j = torch.from_numpy(rng.integers(len(lat.index), size=tc.wm_batch))
        fut, cur, fc = (x[j].to(device) for x in (lat.future, lat.current, lat.frame_cond))
        return losses.world_model_loss(wm, fut, cur, fc, tc.lambda_fm, tc.lambda_v, tc.context_dropout, gen)

    curve, wall = _loop("world model", wm.parameters(), tc.wm_steps, tc, loss, log)
    wm.eval()
    return _stage_record(tc.wm_steps, tc.wm_batch, wall, curve, device)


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
    device = module_device(next(iter(policies.values()))["policy_field"])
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
            imgs = preprocess_images(np.stack([episodes[lat.index[q][0]].frames[lat.index[q][1]] for q in j]),
                                     cfg).to(device)
            jt = torch.from_numpy(j)
            cur, fut, acts, tool = (x[jt].to(device) for x in (lat.current, lat.future, lat.actions, lat.tool))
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
    return {name: _stage_record(steps, tc.policy_batch, wall, st["curve"], device) for name, st in state.items()}


def drop_future(future: torch.Tensor, p: float, gen: torch.Generator) -> torch.Tensor:
    """``future`` [B, T, D] with each sample's tokens zeroed with probability ``p`` (one draw per
    sample; the others untouched)."""
    keep = torch.rand(future.shape[0], generator=gen) >= p  # drawn on the CPU generator's device
    return future * keep.to(future.device, future.dtype).reshape(-1, *([1] * (future.dim() - 1)))


@torch.no_grad()
def predict_futures(wm: WorldModelField, lat: Latents, steps: int, gen: torch.Generator,
                    batch: int = 512) -> torch.Tensor:
    """The world model's future latents at every tick (Euler from N(0, I), as the daemon runs it),
    computed on the model's device (the noise drawn on the CPU generator) and returned on the CPU."""
    from ..integrate import integrate

    device = module_device(wm)
    out = torch.empty_like(lat.future)
    for s in range(0, len(lat.index), batch):
        sl = slice(s, s + batch)
        x0 = torch.randn(lat.future[sl].shape, generator=gen).to(device)
        cur, fc = lat.current[sl].to(device), lat.frame_cond[sl].to(device)
        # integrate makes t on the CPU; it goes to the model's device with x.
        out[sl] = integrate(lambda x, t: wm(x, t.to(x.device), cur, fc), x0, steps).cpu()
    return out


def train(episodes: list[EpisodeData], tc: TrainConfig, log=print,
          policy_episodes: list[EpisodeData] | None = None, pretrained: dict | None = None,
          variants: tuple[str, ...] = ("lookahead", "no_lookahead"), parallel: bool = False,
          device: torch.device | str = "cpu") -> dict:
    """Trains the autoencoder, world model and both policies; returns modules and the record.

    ``device``: where the modules, the batches and the noise live while training (the noise is
    drawn on the CPU generators and moved, so every device draws the same numbers). The
    modules are built and come back on the CPU (export, checkpoint); the latents of the
    training ticks stay on the CPU and each batch is moved. The record says the device.

    ``policy_episodes`` (cross-fitting): the policies train on these episodes instead, with the
    world model's predictions of futures it was not trained on — what it gives at run time. On
    its own training episodes the world model predicts better than on new ones, and a policy that
    learns to trust those predictions is misled by the ones it gets in a trial.

    ``pretrained`` (a ``checkpoint`` returned by an earlier run, `load_checkpoint`): the
    autoencoder and the world model are taken from it instead of trained, and the noise
    generator continues where that run's did, so the policies come out as that run's would
    have on the same policy episodes. The result's ``checkpoint`` is what a later run resumes."""
    cfg = tc.cfg
    device = torch.device(device)
    rng = np.random.default_rng(tc.seed)
    gen = torch.Generator().manual_seed(tc.seed)
    m = build_models(cfg, tc.seed, tc.frame_cond_init_gain, tc.world_model_parametrisation)
    record: dict = {"train_config": dataclasses.asdict(tc), "device": str(device), "stages": {}}
    if pretrained is not None:
        check_resumable(pretrained, tc)
        for name, mod in m.items():
            mod.load_state_dict(pretrained["models"][name])
    for mod in m.values():
        mod.to(device)
    enc, dec = m["audio_encoder"], m["audio_decoder"]
    if pretrained is None:
        record["stages"]["autoencoder"] = train_autoencoder(enc, dec, episodes, tc, rng, log)

        # Latents of every training tick (encoder frozen, standardised).
        t0 = time.perf_counter()
        index = limit_ticks([(k, int(i)) for k, e in enumerate(episodes) for i in e.train_ticks], tc.max_ticks)
        pick = rng.choice(len(index), min(len(index), 2048), replace=False)
        sample = torch.from_numpy(np.stack([episodes[index[j][0]].window(index[j][1], cfg.t_in) for j in pick])[:, None])
        record["latent_standardisation"] = standardise_latents(enc, dec, sample)
        lat = encode_ticks(enc, episodes, index, cfg)
        log(f"latents of {len(index)} ticks in {time.perf_counter() - t0:.0f} s "
            f"(future latents: mean {lat.future.mean():.3f}, std {lat.future.std():.3f})")
        record["stages"]["latents"] = {"ticks": len(index), "wall_s": round(time.perf_counter() - t0, 1),
                                       "device": str(device)}

        record["stages"]["world_model"] = train_world_model(m["world_model_field"], lat, tc, rng, gen, log)
    else:
        for mod in m.values():
            mod.eval()
        gen.set_state(pretrained["gen_state"])
        for k in ("autoencoder", "latents", "world_model"):
            # Checkpoints from before --device were all trained on the CPU.
            record["stages"][k] = {"device": "cpu", **pretrained["record"]["stages"][k]}
        record["latent_standardisation"] = pretrained["record"]["latent_standardisation"]
        record["resumed"] = pretrained.get("source", "a checkpoint")
        log(f"autoencoder and world model from {record['resumed']}")
        if policy_episodes is None:
            policy_episodes = episodes
    checkpoint = {
        "format": CHECKPOINT_FORMAT,
        "models": {name: {k: v.detach().cpu().clone() for k, v in mod.state_dict().items()}
                   for name, mod in m.items()},
        "gen_state": gen.get_state().clone(),
        "record": {"stages": {k: record["stages"][k] for k in ("autoencoder", "latents", "world_model")},
                   "latent_standardisation": record["latent_standardisation"]},
        "train_config": dataclasses.asdict(tc),
    }

    if policy_episodes is not None:
        t0 = time.perf_counter()
        episodes = policy_episodes
        index = limit_ticks([(k, int(i)) for k, e in enumerate(episodes) for i in e.train_ticks], tc.max_ticks)
        lat = encode_ticks(enc, episodes, index, cfg)
        record["stages"]["policy_latents"] = {"episodes": len(episodes), "ticks": len(index),
                                              "wall_s": round(time.perf_counter() - t0, 1), "device": str(device)}
        log(f"policy episodes: latents of {len(index)} ticks of {len(episodes)} episodes the world "
            f"model did not see, in {time.perf_counter() - t0:.0f} s")
    if tc.policy_future == "predicted":
        t0 = time.perf_counter()
        lat = dataclasses.replace(lat, future=predict_futures(m["world_model_field"], lat, cfg.world_model_steps, gen))
        record["stages"]["predicted_futures"] = {"ticks": len(index), "steps": cfg.world_model_steps,
                                                 "wall_s": round(time.perf_counter() - t0, 1),
                                                 "device": str(device)}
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
        for variant in variants:
            trained[variant] = build_policy(pcfg, pseed, variant, scale, tc.policy_parametrisation,
                                            tc.policy_obs_deltas, centre)
            for mod in trained[variant].values():
                mod.to(device)
        if tc.policy_members > 1:
            log(f"ensemble member {k + 1} of {tc.policy_members} (policy seed {pseed})")
        member_tc = dataclasses.replace(tc, policy_train_seed=pseed, policy_members=1)
        for variant, rec in train_policies(trained, episodes, lat, member_tc, log, parallel).items():
            record["stages"][f"policy_{variant}" + (f"_member{k}" if k else "")] = rec
            members.setdefault(variant, []).append(trained[variant])
    # Back on the CPU for the export.
    for mod in [*m.values(), *(mod for ms in members.values() for p in ms for mod in p.values())]:
        mod.cpu()
    for variant, ms in members.items():
        policies[variant] = ms[0] if len(ms) == 1 else ensemble_policy(ms)
    return {"models": m, "policies": policies, "members": members, "record": record, "checkpoint": checkpoint}


CHECKPOINT_FORMAT = "awm-water-checkpoint-1"
# What the autoencoder and the world model depend on: a checkpoint resumes only a run that agrees.
RESUME_KEYS = ("model", "ae_steps", "wm_steps", "ae_batch", "wm_batch", "lr", "weight_decay", "warmup_steps",
               "lambda_fm", "lambda_v", "context_dropout", "max_grad_norm", "frame_cond_init_gain",
               "world_model_parametrisation", "ae_pitch_weight", "seed", "frame_cond", "max_ticks")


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
