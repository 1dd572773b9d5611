"""Transformer building blocks that export to plain ONNX ops (MatMul, Softmax, LayerNormalization,
Erf-based GELU, Sin/Cos) which both ONNX Runtime and tract run."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class Attention(nn.Module):
    """Multi-head self-attention (or cross-attention when ``kv`` is given)."""

    def __init__(self, width: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.head_dim = width // heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width)
        self.proj = nn.Linear(width, width)

    def forward(self, x: torch.Tensor, kv: torch.Tensor | None = None) -> torch.Tensor:
        b, n, w = x.shape
        src = x if kv is None else kv
        m = src.shape[1]
        q = self.q(x).reshape(b, n, self.heads, self.head_dim).transpose(1, 2)
        k, v = self.kv(src).reshape(b, m, 2, self.heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        att = (q * (1.0 / math.sqrt(self.head_dim))) @ k.transpose(-2, -1)
        att = att.softmax(dim=-1)
        y = (att @ v).transpose(1, 2).reshape(b, n, w)
        return self.proj(y)


class Mlp(nn.Module):
    def __init__(self, width: int, ratio: float) -> None:
        super().__init__()
        hidden = int(width * ratio)
        self.fc1 = nn.Linear(width, hidden)
        self.fc2 = nn.Linear(hidden, width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class Block(nn.Module):
    """Pre-LN ViT block."""

    def __init__(self, width: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(width)
        self.attn = Attention(width, heads)
        self.norm2 = nn.LayerNorm(width)
        self.mlp = Mlp(width, mlp_ratio)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


def split_last(x: torch.Tensor, n: int) -> list[torch.Tensor]:
    """``x.chunk(n, -1)`` with constant slice bounds (chunk exports shape-dependent ops)."""
    w = x.shape[-1] // n
    return [x[..., i * w:(i + 1) * w] for i in range(n)]


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift


class AdaLNBlock(nn.Module):
    """DiT block with adaLN modulation from a *per-token* condition ``c`` [B, N, width].

    FLOAT's frame-wise conditioning: each token's norm is shifted/scaled/gated by its own condition
    (flow time + that frame's driving condition), while self-attention runs along the time axis.
    """

    def __init__(self, width: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(width, heads)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(width, mlp_ratio)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 6 * width))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        sh1, sc1, g1, sh2, sc2, g2 = split_last(self.ada(c), 6)
        x = x + g1 * self.attn(modulate(self.norm1(x), sh1, sc1))
        return x + g2 * self.mlp(modulate(self.norm2(x), sh2, sc2))

    def zero_init(self) -> None:
        nn.init.zeros_(self.ada[1].weight)
        nn.init.zeros_(self.ada[1].bias)


class FinalLayer(nn.Module):
    """adaLN + linear read-out (DiT)."""

    def __init__(self, width: int, out: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))
        self.linear = nn.Linear(width, out)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift, scale = split_last(self.ada(c), 2)
        return self.linear(modulate(self.norm(x), shift, scale))

    def zero_init(self) -> None:
        for m in (self.ada[1], self.linear):
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)


class TimestepEmbedder(nn.Module):
    """Sinusoidal embedding of the flow time t in [0, 1] (scaled by 1000 as in DiT) + MLP."""

    def __init__(self, width: int, freq_dim: int = 128) -> None:
        super().__init__()
        half = freq_dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
        self.register_buffer("freqs", freqs, persistent=False)
        self.mlp = nn.Sequential(nn.Linear(freq_dim, width), nn.SiLU(), nn.Linear(width, width))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        # t: [B] -> [B, width]
        args = (t * 1000.0)[:, None] * self.freqs[None, :]
        return self.mlp(torch.cat([torch.cos(args), torch.sin(args)], dim=-1))


def sincos_1d(n: int, width: int) -> torch.Tensor:
    """Fixed 1-D sinusoidal position table [n, width]."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    i = torch.arange(width // 2, dtype=torch.float32)[None, :]
    ang = pos / (10000.0 ** (2 * i / width))
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)


def sincos_2d(h: int, w: int, width: int) -> torch.Tensor:
    """Fixed 2-D sinusoidal position table [h * w, width] (MAE), row-major over (h, w)."""
    half = width // 2
    eh = sincos_1d(h, half)[:, None, :].expand(h, w, half)
    ew = sincos_1d(w, half)[None, :, :].expand(h, w, half)
    return torch.cat([eh, ew], dim=-1).reshape(h * w, width)
