"""Model configurations of awm's reference models.

Two configurations ship: ``paper`` (sizes in the spirit of the paper: a ViT-B-like AudioMAE
encoder, an 8-layer 512-wide FLOAT-style vector field; for GPU training, never committed) and
``realtime`` (small enough that a whole control tick runs in a few milliseconds on two CPU cores;
the bundled models under ``onnx/models/realtime/``).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass


@dataclass(frozen=True)
class TransformerSpec:
    width: int
    depth: int
    heads: int
    mlp_ratio: float = 4.0


@dataclass(frozen=True)
class ModelConfig:
    name: str
    # Audio window geometry (fixed by the paper and the front end).
    t_in: int = 128
    t_out: int = 256
    n_mels: int = 128
    # AudioMAE-style patching: a patch spans frames_per_latent frames x mel_patch mel bins; the
    # n_mels / mel_patch patches of one time step are merged into one latent token of C channels.
    frames_per_latent: int = 8
    mel_patch: int = 16
    latent_channels: int = 16
    encoder: TransformerSpec = TransformerSpec(64, 2, 2)
    decoder: TransformerSpec = TransformerSpec(64, 2, 2)
    # World model (FLOAT-style DiT vector field).
    world_model: TransformerSpec = TransformerSpec(96, 2, 4)
    frame_cond_channels: int = 6
    # Image encoder: "cnn" (small strided CNN) or "resnet" (ResNet-18-like).
    image_encoder: str = "cnn"
    image_channels: tuple[int, ...] = (16, 32, 64, 64)
    image_features: int = 64
    # Policy.
    policy_obs: TransformerSpec = TransformerSpec(64, 1, 2)
    policy_field: TransformerSpec = TransformerSpec(64, 2, 2)
    obs_cond: int = 64
    horizon: int = 16
    action_dim: int = 6
    # Euler steps from t = 0 to t = 1.
    world_model_steps: int = 4
    policy_steps: int = 8
    # adaLN-Zero initialisation (DiT): zero the modulation and output layers. Off for the
    # untrained exports so that random-weight graphs produce non-trivial outputs for parity checks.
    adaln_zero_init: bool = False
    image_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    image_std: tuple[float, float, float] = (0.229, 0.224, 0.225)

    def __post_init__(self) -> None:
        assert self.t_in % self.frames_per_latent == 0, "t_in must be a multiple of frames_per_latent"
        assert self.t_out % self.frames_per_latent == 0, "t_out must be a multiple of frames_per_latent"
        assert self.n_mels % self.mel_patch == 0, "n_mels must be a multiple of mel_patch"
        for spec in (self.encoder, self.decoder, self.world_model, self.policy_obs, self.policy_field):
            assert spec.width % spec.heads == 0, f"width {spec.width} not divisible by heads {spec.heads}"

    @property
    def l_in(self) -> int:
        return self.t_in // self.frames_per_latent

    @property
    def l_out(self) -> int:
        return self.t_out // self.frames_per_latent

    @property
    def mel_patches(self) -> int:
        return self.n_mels // self.mel_patch

    def dims(self) -> dict[str, int]:
        """The contract's symbolic dimensions (``awm.dims``)."""
        return {
            "T_in": self.t_in,
            "T_out": self.t_out,
            "M": self.n_mels,
            "L_in": self.l_in,
            "L_out": self.l_out,
            "C": self.latent_channels,
            "C_f": self.frame_cond_channels,
            "D_img": self.image_features,
            "D_obs": self.obs_cond,
            "H": self.horizon,
            "A": self.action_dim,
        }

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)


PAPER = ModelConfig(
    name="paper",
    mel_patch=16,  # 8 x 16 patches: 8 patches per latent token, 128 encoder tokens (AudioMAE-like)
    latent_channels=64,
    encoder=TransformerSpec(768, 12, 12),  # ViT-B
    decoder=TransformerSpec(512, 8, 16),  # AudioMAE decoder
    world_model=TransformerSpec(512, 8, 8),
    image_encoder="resnet",
    image_channels=(64, 128, 256, 512),
    image_features=512,
    policy_obs=TransformerSpec(256, 2, 4),
    policy_field=TransformerSpec(256, 4, 4),
    obs_cond=256,
    world_model_steps=10,
    policy_steps=10,
)

REALTIME = ModelConfig(
    name="realtime",
    mel_patch=32,
    latent_channels=16,
    encoder=TransformerSpec(64, 2, 2),
    decoder=TransformerSpec(64, 2, 2),
    world_model=TransformerSpec(96, 2, 4),
    image_encoder="cnn",
    image_channels=(16, 32, 64, 64),
    image_features=64,
    policy_obs=TransformerSpec(64, 1, 2),
    policy_field=TransformerSpec(64, 2, 2),
    obs_cond=64,
    world_model_steps=4,
    policy_steps=8,
)

CONFIGS: dict[str, ModelConfig] = {c.name: c for c in (PAPER, REALTIME)}


def get_config(name: str) -> ModelConfig:
    try:
        return CONFIGS[name]
    except KeyError:
        raise KeyError(f"unknown model config {name!r}; known: {sorted(CONFIGS)}") from None
