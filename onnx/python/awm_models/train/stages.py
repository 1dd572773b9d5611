"""The three stages on recorded episodes: the autoencoder (reconstruction), the world model
(future latents from past audio) and the policy (action chunks from the current and predicted
future audio, the image and the arm's tool position). The models, losses, latent standardisation, tick encoding and
world-model rollouts are the water trainer's (`water.models`, `water.training`, `losses`); what
differs from it is only what a recording lacks — no privileged labels: the autoencoder's pitch
auxiliary, when on (`--ae-pitch-weight`), takes its target from the recorded features themselves
(`feature_pitch_labels`) instead of the simulator's level; the policy's ticks are drawn uniformly
(the water trainer weights the expert's release phase, which a recording does not have) — and
that each step runs through `distributed` (DDP, micro-batches).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import numpy as np
import torch
from torch import nn

from .. import losses
from ..water.data import LOG_PITCH_CENTRE, EpisodeData, preprocess_images, token_pitch
from ..water.models import TOOL_POSITION_SCALE_M, build_models, build_policy
from ..water.training import (Curve, TrainConfig, _stage_record, action_scale, autoencoder_pitch_loss,
                              chunk_policy_loss, encode_ticks, predict_futures, standardise_latents)
from ..water_check import pitch_hz
from .distributed import Dist
from .episodes import FRAME_COND


def feature_pitch_labels(e: EpisodeData, t_in: int) -> np.ndarray:
    """Per row of ``e.padded``: log(f0) − LOG_PITCH_CENTRE of the strongest odd-harmonic resonance
    in that very frame of the features (`water_check.pitch_hz`), NaN in the padding. Label-free:
    computed from the recorded audio alone, on every frame (with no water running it is whatever
    the background's strongest line is). The water trainer's `pitch_labels` take the same target
    from the simulator's privileged level; without it the real-time autoencoder's latents do not
    carry the resonance (a linear probe of a recorded bundle's latents: 13 % median pitch error,
    the water bundle's with the privileged labels 3 %; water/README.md)."""
    out = np.full(e.padded.shape[0], np.nan, np.float32)
    feats = e.padded[t_in: t_in + e.n_frames]
    out[t_in: t_in + e.n_frames] = np.log(pitch_hz(feats)) - LOG_PITCH_CENTRE
    return out


class AutoencoderObjective(nn.Module):
    """Reconstruction; with ``pitch_weight`` > 0 plus the latents' regression of the features'
    own pitch (`feature_pitch_labels`) through a linear head (training only: not exported)."""

    def __init__(self, enc: nn.Module, dec: nn.Module, pitch_weight: float = 0.0, head_seed: int = 0) -> None:
        super().__init__()
        self.enc, self.dec, self.pitch_weight = enc, dec, pitch_weight
        if pitch_weight > 0:
            with torch.random.fork_rng():
                torch.manual_seed(head_seed)
                self.head = nn.Linear(enc.cfg.latent_channels, 1)

    def forward(self, parts):
        if self.pitch_weight <= 0:
            return torch.stack([losses.autoencoder_loss(self.enc, self.dec, spec) for spec, _ in parts]).mean()
        return torch.stack([autoencoder_pitch_loss(self.enc, self.dec, self.head, spec, pitch, self.pitch_weight)[0]
                            for (spec, pitch), _ in parts]).mean()


class WorldModelObjective(nn.Module):
    def __init__(self, wm: nn.Module, tc: TrainConfig) -> None:
        super().__init__()
        self.wm, self.tc = wm, tc

    def forward(self, parts):
        tc = self.tc
        return torch.stack([losses.world_model_loss(self.wm, fut, cur, fc, tc.lambda_fm, tc.lambda_v,
                                                    tc.context_dropout, gen)[0]
                            for (fut, cur, fc), gen in parts]).mean()


class PolicyObjective(nn.Module):
    def __init__(self, policy: dict[str, nn.Module]) -> None:
        super().__init__()
        self.image_encoder, self.policy_obs = policy["image_encoder"], policy["policy_obs"]
        self.policy_field = policy["policy_field"]

    def forward(self, parts):
        out = []
        for (cur, fut, img, acts, tool), gen in parts:
            obs = self.policy_obs
            if "tool_position" in getattr(obs, "optional_inputs", ()):
                obs = functools.partial(obs, tool_position=tool)
            out.append(chunk_policy_loss(obs, self.policy_field, cur, fut, self.image_encoder(img), acts, gen))
        return torch.stack(out).mean()


def _noise_seed(seed: int, stage: int, step: int, micro: int) -> int:
    return ((seed * 7919 + stage) * 1_000_003 + step) * 4099 + micro


def run_stage(name: str, stage: int, objective: nn.Module, steps: int, batch: int, tc: TrainConfig,
              dd: Dist, micro_batches: int, draw, make, log) -> dict:
    """``steps`` optimiser steps of ``objective``: ``draw(step)`` gives the global batch's sample
    keys (the same on every rank), ``make(keys)`` a micro-batch's tensors (CPU)."""
    parts_total = dd.world * micro_batches
    if batch % parts_total:
        raise ValueError(f"{name}: batch {batch} is not a multiple of {parts_total} micro-batches "
                         f"({dd.world} processes x {micro_batches})")
    per = batch // parts_total
    model = dd.wrap(objective)
    objective.train()
    params = [p for p in objective.parameters() if p.requires_grad]
    opt = losses.make_optimizer(params, lr=tc.lr, weight_decay=tc.weight_decay)
    sched = losses.make_scheduler(opt, steps, min(tc.warmup_steps, max(1, steps // 5)))
    curve = Curve(max(1, min(tc.log_every, steps)))
    log(f"{name}: {steps} steps, batch {batch} ({dd.world} x {micro_batches} micro-batches of {per})")
    t0 = time.perf_counter()
    for step in range(steps):
        keys = draw(step)
        parts = []
        for m in range(dd.rank * micro_batches, (dd.rank + 1) * micro_batches):
            tensors = tuple(x.to(dd.device) for x in make(keys[m * per: (m + 1) * per]))
            parts.append((tensors[0] if len(tensors) == 1 else tensors,
                          torch.Generator().manual_seed(_noise_seed(tc.seed, stage, step, m))))
        loss = dd.mean(losses.train_step(lambda: model(parts), opt, sched, tc.max_grad_norm))
        if not math.isfinite(loss):
            raise FloatingPointError(f"{name}: loss is {loss} at step {step}")
        curve.add(step, loss)
        if curve.points and not curve.buf and (len(curve.points) % 10 == 0 or step + 1 == steps):
            log(f"  {name} step {step + 1:5d}/{steps}  loss {curve.points[-1]['loss']:.4f}  "
                f"({time.perf_counter() - t0:.0f} s)")
    objective.eval()
    objective.to("cpu")
    return _stage_record(steps, batch, time.perf_counter() - t0, curve)


POLICY_LABELS = ("success", "unlabelled")
# What the policy does with the episodes recorded with a teleop lag (`awm/teleop/lag_ms` > 0):
# "train": imitate them when labelled as `policy_labels` say or `failure` (the outcome is the
# injected lag's doing; the labels are the operator's corrections), never `device_lost`;
# "labels": select them by `policy_labels` like the others.
LAGGED_EPISODES = ("train", "labels")


def policy_episode_indices(episodes: list[EpisodeData], policy_labels: tuple[str, ...],
                           lagged: str = "train") -> list[int]:
    """The indices of the episodes the policy imitates: those whose label (``meta["label"]``) is
    in ``policy_labels``; with ``lagged`` "train" also a lagged episode (``meta["lag_ms"]`` > 0)
    labelled `failure`, and never a lagged `device_lost` (the recorder ended it because the device
    failed: what follows the loss is no correction). With "labels" lagged episodes are selected
    like the others. An episode without ``lag_ms`` in its meta (the simulator's) has no lag."""
    if lagged not in LAGGED_EPISODES:
        raise ValueError(f"--lagged-episodes {lagged!r}: one of {', '.join(LAGGED_EPISODES)}")
    out = []
    for k, e in enumerate(episodes):
        label = e.meta.get("label")
        if lagged == "train" and int(e.meta.get("lag_ms", 0)) > 0:
            if label != "device_lost" and (label in policy_labels or label == "failure"):
                out.append(k)
        elif label in policy_labels:
            out.append(k)
    return out


# A chunk "holds a change" where two consecutive steps differ by more than this many action
# scales on some axis (the operator's press or release inside the chunk's 0.8 s).
CHANGE_THRESHOLD = 0.5


def change_weights(actions: torch.Tensor, scale: list[float], weight: float) -> np.ndarray:
    """Per tick, ``weight`` where its recorded chunk [H, A] holds a change of command (two
    consecutive steps more than CHANGE_THRESHOLD action scales apart on an axis), 1 elsewhere.
    Label-free: it is read from the recorded actions alone. It stands in for the water trainer's
    release-phase weights (which come from the simulator's expert phase): the decisions the audio
    must time — when to press, when to let go — are a few percent of the ticks."""
    a = actions.numpy() / np.asarray(scale, np.float32)
    jump = np.abs(np.diff(a, axis=1)).max(axis=(1, 2)) if a.shape[1] > 1 else np.zeros(a.shape[0])
    return np.where(jump > CHANGE_THRESHOLD, weight, 1.0)


def policy_keys(prng: np.random.Generator, ticks: np.ndarray, batch: int, future_dropout: float,
                p: np.ndarray | None = None) -> np.ndarray:
    """One policy step's global batch as keys ``[batch, 2]``: the tick drawn from ``ticks``
    (uniformly, or with probabilities ``p``) and whether that sample's future is dropped
    (probability ``future_dropout``, the water trainer's future dropout). The drop is part of the
    key, drawn once for the global batch, so every rank and every micro-batch split sees the same
    samples dropped."""
    j = ticks[prng.integers(len(ticks), size=batch)] if p is None else ticks[prng.choice(len(ticks), batch, p=p)]
    drop = prng.random(batch) < future_dropout if future_dropout else np.zeros(batch, bool)
    return np.stack([j, drop.astype(j.dtype)], axis=1)


def drop_futures(future: torch.Tensor, drop: np.ndarray) -> torch.Tensor:
    """``future`` [B, T, D] with the samples whose ``drop`` flag is set zeroed (the standardised
    latents' mean), the others untouched."""
    keep = torch.from_numpy(~np.asarray(drop, bool)).to(future.dtype)
    return future * keep.reshape(-1, *([1] * (future.dim() - 1)))


def train(episodes: list[EpisodeData], tc: TrainConfig, dd: Dist, micro_batches: int = 1, log=print,
          tool_position: bool = True, policy_labels: tuple[str, ...] = POLICY_LABELS,
          change_weight: float = 1.0, lagged_episodes: str = "train") -> dict:
    """Autoencoder, world model and the (lookahead) policy; returns the six modules and the record.
    With ``tool_position`` the policy also reads the recorded state's tool position (the
    contract's optional policy_obs input, `water.models.add_tool_position`), standardised around
    the recordings' median position. The autoencoder and the world model learn from every
    episode (what is heard is real whatever the outcome); the policy imitates only the episodes
    whose label is in ``policy_labels`` (by default not `failure` or `device_lost`) and, with
    ``lagged_episodes`` "train", the lagged `failure` episodes (`policy_episode_indices`), drawing
    the ticks whose chunk holds a change of command ``change_weight`` times as often (`change_weights`).
    Everything outside the optimiser steps (latent standardisation, tick encoding, world-model
    rollouts) runs on the CPU, identically on every rank."""
    cfg = tc.cfg
    if lagged_episodes not in LAGGED_EPISODES:
        raise ValueError(f"--lagged-episodes {lagged_episodes!r}: one of {', '.join(LAGGED_EPISODES)}")
    rng = np.random.default_rng(tc.seed)
    gen = torch.Generator().manual_seed(tc.seed)
    m = build_models(cfg, tc.seed, tc.frame_cond_init_gain, tc.world_model_parametrisation)
    enc, dec, wm = m["audio_encoder"], m["audio_decoder"], m["world_model_field"]
    record: dict = {"train_config": dataclasses.asdict(tc), "micro_batches": micro_batches,
                    "world_size": dd.world, "device": str(dd.device.type), "frame_cond": FRAME_COND,
                    "stages": {}}

    # 1. Autoencoder: random T_out crops of the padded feature streams.
    def ae_draw(step):
        q = rng.integers(len(episodes), size=tc.ae_batch)
        return [(int(k), int(rng.integers(episodes[k].padded.shape[0] - cfg.t_out + 1))) for k in q]

    pitch = [feature_pitch_labels(e, cfg.t_in) for e in episodes] if tc.ae_pitch_weight > 0 else None

    def ae_make(keys):
        spec = torch.from_numpy(np.stack([episodes[k].padded[o: o + cfg.t_out] for k, o in keys])[:, None])
        if pitch is None:
            return (spec,)
        return spec, torch.from_numpy(np.stack([token_pitch(pitch[k], o, cfg.t_out, cfg.frames_per_latent)
                                                for k, o in keys]))

    if pitch is not None:
        log(f"autoencoder: + the features' own pitch regressed from the latents, weight {tc.ae_pitch_weight:g}")
    objective = AutoencoderObjective(enc, dec, tc.ae_pitch_weight, tc.seed + 29)
    record["stages"]["autoencoder"] = run_stage("autoencoder", 0, objective, tc.ae_steps,
                                                tc.ae_batch, tc, dd, micro_batches, ae_draw, ae_make, log)
    record["autoencoder_pitch"] = {"weight": tc.ae_pitch_weight, "target": "features (water_check.pitch_hz)"}

    # Latents of every tick (encoder frozen, standardised per channel).
    t0 = time.perf_counter()
    index = [(k, int(i)) for k, e in enumerate(episodes) for i in e.train_ticks]
    pick = rng.choice(len(index), min(len(index), 2048), replace=False)
    sample = torch.from_numpy(np.stack([episodes[index[j][0]].window(index[j][1], cfg.t_in) for j in pick])[:, None])
    record["latent_standardisation"] = standardise_latents(enc, dec, sample)
    lat = encode_ticks(enc, episodes, index, cfg)
    record["stages"]["latents"] = {"ticks": len(index), "wall_s": round(time.perf_counter() - t0, 1)}
    log(f"latents of {len(index)} ticks in {time.perf_counter() - t0:.0f} s")

    # 2. World model: future latents from the current window and the frame condition.
    def wm_draw(step):
        return rng.integers(len(index), size=tc.wm_batch)

    def wm_make(j):
        jt = torch.from_numpy(np.asarray(j))
        return lat.future[jt], lat.current[jt], lat.frame_cond[jt]

    record["stages"]["world_model"] = run_stage("world model", 1, WorldModelObjective(wm, tc), tc.wm_steps,
                                                tc.wm_batch, tc, dd, micro_batches, wm_draw, wm_make, log)

    # 3. Policy, on the world model's predicted futures (what it gets at run time).
    t0 = time.perf_counter()
    lat = dataclasses.replace(lat, future=predict_futures(wm, lat, cfg.world_model_steps, gen))
    record["stages"]["predicted_futures"] = {"ticks": len(index), "steps": cfg.world_model_steps,
                                             "wall_s": round(time.perf_counter() - t0, 1)}
    scale = action_scale(lat.actions)
    record["action_scale"] = scale
    centre = None
    if tool_position:
        centre = [float(v) for v in lat.tool.median(dim=0).values]
        record["tool_position"] = {"centre_m": centre, "scale_m": TOOL_POSITION_SCALE_M}
    policy = build_policy(tc.policy_cfg, tc.policy_seeds[0], True, scale, "chunk", tool_centre=centre)
    prng = np.random.default_rng(tc.policy_seeds[0] + 17)
    policy_eps = policy_episode_indices(episodes, policy_labels, lagged_episodes)
    if not policy_eps:
        raise ValueError(f"no episode to train the policy on: none is labelled {' or '.join(policy_labels)}"
                         + (" nor is a lagged failure" if lagged_episodes == "train" else "")
                         + f" (labels: {sorted({str(e.meta.get('label')) for e in episodes})})")
    ticks = np.array([j for j, (k, _) in enumerate(index) if k in set(policy_eps)])
    ep_index = lambda k: int(episodes[k].meta.get("episode_index", k))  # noqa: E731
    record["policy_episodes"] = [ep_index(k) for k in policy_eps]
    # The lagged episodes the policy imitates, of those recorded (`awm/teleop/lag_ms` > 0).
    n_lagged = sum(int(e.meta.get("lag_ms", 0)) > 0 for e in episodes)
    lagged = [k for k in policy_eps if int(episodes[k].meta.get("lag_ms", 0)) > 0]
    record["policy_lagged_episodes"] = {"mode": lagged_episodes, "episodes": [ep_index(k) for k in lagged],
                                        "lagged_in_dataset": n_lagged}
    log(f"policy on {len(policy_eps)} of {len(episodes)} episodes ({len(ticks)} ticks; labels {', '.join(policy_labels)}; "
        f"{len(lagged)} of the {n_lagged} lagged, --lagged-episodes {lagged_episodes})")

    if tc.policy_future_dropout:
        log(f"policy future dropout {tc.policy_future_dropout:g}")
    p_tick = None
    if change_weight != 1.0:
        w = change_weights(lat.actions[torch.from_numpy(ticks)], scale, change_weight)
        p_tick = w / w.sum()
        record["policy_change_weight"] = {"weight": change_weight, "threshold_scales": CHANGE_THRESHOLD,
                                          "ticks": int((w > 1).sum()), "draw_share": float(p_tick[w > 1].sum())}
        log(f"policy: {int((w > 1).sum())} of {len(w)} ticks hold a change of command, weight {change_weight:g} "
            f"({100 * p_tick[w > 1].sum():.0f} % of the draws)")

    def p_draw(step):
        return policy_keys(prng, ticks, tc.policy_batch, tc.policy_future_dropout, p_tick)

    def p_make(keys):
        j, drop = keys[:, 0], keys[:, 1]
        jt = torch.from_numpy(np.asarray(j))
        imgs = preprocess_images(np.stack([episodes[index[q][0]].frames[index[q][1]] for q in j]), cfg)
        return lat.current[jt], drop_futures(lat.future[jt], drop), imgs, lat.actions[jt], lat.tool[jt]

    record["stages"]["policy"] = run_stage("policy", 2, PolicyObjective(policy), tc.policy_steps, tc.policy_batch,
                                           tc, dd, micro_batches, p_draw, p_make, log)
    for mod in policy.values():
        mod.eval()
    return {"models": {**m, **policy}, "record": record}
