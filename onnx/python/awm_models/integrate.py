"""Euler integration of a flow-matching vector field, exactly as the Rust runtime does it, and the
reference control tick (the order of operations of onnx/CONTRACT.md)."""

from __future__ import annotations

from typing import Callable

import torch

Field = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def integrate(field: Field, x0: torch.Tensor, steps: int) -> torch.Tensor:
    """x <- x + dt * v(x, t) for t = 0, dt, ..., 1 - dt with dt = 1/steps (t as float32 i/steps)."""
    if steps < 1:
        raise ValueError("steps must be >= 1")
    x = x0
    dt = 1.0 / steps
    for i in range(steps):
        t = torch.full((x0.shape[0],), i / steps, dtype=torch.float32)
        x = x + dt * field(x, t)
    return x


@torch.no_grad()
def tick(models: dict, spec: torch.Tensor, image: torch.Tensor, frame_cond: torch.Tensor,
         noise_wm: torch.Tensor, noise_policy: torch.Tensor, wm_steps: int,
         policy_steps: int) -> dict[str, torch.Tensor]:
    """One control tick with the modules of ``models.build`` (or any callables with the graphs'
    signatures). Returns every intermediate, keyed by the names used in the tick fixture."""
    cur = models["audio_encoder"](spec)
    wm = models["world_model_field"]
    fut = integrate(lambda x, t: wm(x, t, cur, frame_cond), noise_wm, wm_steps)
    spec_out = models["audio_decoder"](fut)
    feats = models["image_encoder"](image)
    obs = models["policy_obs"](cur, fut, feats)
    pf = models["policy_field"]
    actions = integrate(lambda x, t: pf(obs, x, t), noise_policy, policy_steps)
    return {"current_latents": cur, "future_latents": fut, "predicted_spec": spec_out,
            "image_features": feats, "obs_cond": obs, "actions": actions}


def next_context(future_latents: torch.Tensor, l_in: int) -> torch.Tensor:
    """Autoregressive rollout: the last L_in latents of a prediction are the next window's context."""
    return future_latents[:, -l_in:, :]
