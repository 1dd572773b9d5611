"""Training objectives and optimiser of the paper.

World model (flow matching in latent space, FLOAT-style):
    x1 = future latents w^{1:L} [B, L_out, C],  x0 ~ N(0, I),  t ~ U[0, 1]
    x_t = (1 - t) x0 + t x1,                    target u = x1 - x0
    v   = field(x_t, t | context, frame_cond),  context dropped (null token) with p = 0.5
    L_fm = mean_{b,i,c} (v - u)^2
    L_v  = mean_{b,i,c} (D x1_hat - D x1)^2,    x1_hat = x_t + (1 - t) v   (predicted clean latents)
           D a_i = a_{i+1} - a_i along the time (token) axis, i = 0 .. L_out - 2;
           since x1 = x_t + (1 - t) u this is mean ((1 - t) (D v - D u))^2, the paper's
           ||D v_t - D u_t|| weighted by (1 - t)^2
    L    = lambda_fm L_fm + lambda_v L_v
The FM loss is taken over the future tokens only: the L_in prefix tokens are clean inputs, not
integrated, and the graph does not output a velocity for them.

Policy: the same flow-matching MSE on the [B, H, A] action chunk (no velocity term).
Autoencoder: MSE reconstruction of a T_out window from the latents of its T_out / T_in encoded
T_in windows.
Optimiser: AdamW, lr 1.5e-4, weight decay 1e-6 on all parameters; linear warm-up over 500 steps,
then cosine decay to 0.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from torch import nn

LR = 1.5e-4
WEIGHT_DECAY = 1e-6
WARMUP_STEPS = 500
CONTEXT_DROPOUT = 0.5


def fm_sample(x1: torch.Tensor, generator: torch.Generator | None = None):
    """(x_t, t, u) for clean targets x1: x0 ~ N(0, I), t ~ U[0, 1] per sample. The noise is drawn
    on the generator's device (the CPU for ``None``) and moved to x1's, so a run on CUDA with a CPU
    generator draws the same numbers as on the CPU (there the move is a no-op)."""
    x0 = torch.randn(x1.shape, generator=generator, dtype=x1.dtype).to(x1.device)
    t = torch.rand((x1.shape[0],), generator=generator, dtype=x1.dtype).to(x1.device)
    tb = t.reshape(-1, *([1] * (x1.dim() - 1)))
    return (1 - tb) * x0 + tb * x1, t, x1 - x0


def fm_loss(v: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    return torch.mean((v - u) ** 2)


def velocity_loss(v: torch.Tensor, u: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Frame-difference loss on the predicted clean latents (see the module doc)."""
    tb = t.reshape(-1, *([1] * (v.dim() - 1)))
    x1_hat = x_t + (1 - tb) * v
    x1 = x_t + (1 - tb) * u
    d_hat = x1_hat[:, 1:] - x1_hat[:, :-1]
    d = x1[:, 1:] - x1[:, :-1]
    return torch.mean((d_hat - d) ** 2)


def world_model_loss(field: nn.Module, future: torch.Tensor, context: torch.Tensor,
                     frame_cond: torch.Tensor, lambda_fm: float = 1.0, lambda_v: float = 1.0,
                     p_drop: float = CONTEXT_DROPOUT, generator: torch.Generator | None = None):
    """Returns (total, {"fm": ..., "v": ...})."""
    x_t, t, u = fm_sample(future, generator)
    keep = (torch.rand((future.shape[0],), generator=generator) >= p_drop).to(future.device, future.dtype)
    if hasattr(field, "predict_future"):
        # A field that predicts the clean future x1_hat and returns v = (x1_hat − x_t)/(1 − t):
        # the same two losses written on x1_hat (v − u = (x1_hat − x1)/(1 − t); L_v is already
        # (1 − t)²-weighted in v, i.e. plain in x), with 1 − t floored at 0.05 so the weight of
        # t > 0.95 is capped (those t are never integrated: t ≤ (N−1)/N).
        x1_hat = field.predict_future(x_t, t, context, frame_cond, context_keep=keep)
        w = (1 - t).clamp_min(0.05).reshape(-1, 1, 1)
        l_fm = torch.mean(((x1_hat - future) / w) ** 2)
        d_hat = x1_hat[:, 1:] - x1_hat[:, :-1]
        d = future[:, 1:] - future[:, :-1]
        l_v = torch.mean((d_hat - d) ** 2)
    else:
        v = field(x_t, t, context, frame_cond, context_keep=keep)
        l_fm = fm_loss(v, u)
        l_v = velocity_loss(v, u, x_t, t)
    return lambda_fm * l_fm + lambda_v * l_v, {"fm": l_fm.detach(), "v": l_v.detach()}


def policy_loss(policy_obs: nn.Module, policy_field: nn.Module, current: torch.Tensor,
                future: torch.Tensor, image_features: torch.Tensor, actions: torch.Tensor,
                generator: torch.Generator | None = None) -> torch.Tensor:
    """Flow-matching MSE on the action chunk; the paper trains on ground-truth future latents."""
    obs = policy_obs(current, future, image_features)
    x_t, t, u = fm_sample(actions, generator)
    return fm_loss(policy_field(obs, x_t, t), u)


def autoencoder_loss(encoder: nn.Module, decoder: nn.Module, spec_out: torch.Tensor) -> torch.Tensor:
    """spec_out [B, 1, T_out, M]: encode its T_out / T_in windows, decode, MSE."""
    t_in = encoder.cfg.t_in
    windows = spec_out.split(t_in, dim=2)
    latents = torch.cat([encoder(w) for w in windows], dim=1)
    return torch.mean((decoder(latents) - spec_out) ** 2)


def make_optimizer(params, lr: float = LR, weight_decay: float = WEIGHT_DECAY) -> torch.optim.AdamW:
    return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)


def lr_factor(step: int, warmup_steps: int, total_steps: int) -> float:
    """Linear warm-up to 1 over warmup_steps, then cosine decay to 0 at total_steps."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
    return 0.5 * (1.0 + math.cos(math.pi * progress))


def make_scheduler(optimizer: torch.optim.Optimizer, total_steps: int,
                   warmup_steps: int = WARMUP_STEPS) -> torch.optim.lr_scheduler.LambdaLR:
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, warmup_steps, total_steps))


def train_step(loss_fn: Callable[[], torch.Tensor], optimizer: torch.optim.Optimizer,
               scheduler: torch.optim.lr_scheduler.LRScheduler | None = None,
               max_grad_norm: float | None = 1.0) -> float:
    """One optimisation step of ``loss_fn()``; returns the loss before the step."""
    optimizer.zero_grad(set_to_none=True)
    loss = loss_fn()
    loss.backward()
    if max_grad_norm is not None:
        params = [p for g in optimizer.param_groups for p in g["params"] if p.grad is not None]
        torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
    optimizer.step()
    if scheduler is not None:
        scheduler.step()
    return float(loss.detach())
