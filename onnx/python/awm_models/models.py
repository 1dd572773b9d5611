"""PyTorch reference models of awm, one module per ONNX graph of onnx/contract.json.

Each module's ``forward`` takes exactly the contract's inputs (same order, same layout) and returns
its single output, so ``torch.onnx.export`` of the module is the graph.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import ModelConfig
from .layers import AdaLNBlock, Block, FinalLayer, TimestepEmbedder, sincos_1d, sincos_2d


# --------------------------------------------------------------------------------------------------
# Audio autoencoder (AudioMAE-style ViT)
# --------------------------------------------------------------------------------------------------
class AudioEncoder(nn.Module):
    """spec [B, 1, T_in, M] in [-1, 1] -> latents [B, L_in, C].

    Patches of frames_per_latent x mel_patch (a strided conv), fixed 2-D sin-cos positions, pre-LN
    ViT blocks; the M / mel_patch patch tokens of each time step are then merged (concatenated and
    projected) into one latent token of C channels.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        w = cfg.encoder.width
        self.cfg = cfg
        self.patch = nn.Conv2d(1, w, kernel_size=(cfg.frames_per_latent, cfg.mel_patch),
                               stride=(cfg.frames_per_latent, cfg.mel_patch))
        self.register_buffer("pos", sincos_2d(cfg.l_in, cfg.mel_patches, w)[None], persistent=False)
        self.blocks = nn.ModuleList(Block(w, cfg.encoder.heads, cfg.encoder.mlp_ratio)
                                    for _ in range(cfg.encoder.depth))
        self.norm = nn.LayerNorm(w)
        self.to_latent = nn.Linear(cfg.mel_patches * w, cfg.latent_channels)

    def forward(self, spec: torch.Tensor) -> torch.Tensor:
        b = spec.shape[0]
        x = self.patch(spec)  # [B, w, L, F]
        x = x.reshape(b, self.cfg.encoder.width, self.cfg.l_in * self.cfg.mel_patches)
        x = x.transpose(1, 2) + self.pos  # [B, L*F, w], row-major over (L, F)
        for blk in self.blocks:
            x = blk(x)
        x = self.norm(x)
        x = x.reshape(b, self.cfg.l_in, self.cfg.mel_patches * self.cfg.encoder.width)
        return self.to_latent(x)


class AudioDecoder(nn.Module):
    """latents [B, L_out, C] -> spec [B, 1, T_out, M] (normalised log-Mel, nominally [-1, 1]).

    Each latent token is expanded into its M / mel_patch patch tokens, ViT blocks with 2-D sin-cos
    positions, then a linear read-out of every patch's pixels (MAE decoder).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        w = cfg.decoder.width
        self.cfg = cfg
        self.from_latent = nn.Linear(cfg.latent_channels, cfg.mel_patches * w)
        self.register_buffer("pos", sincos_2d(cfg.l_out, cfg.mel_patches, w)[None], persistent=False)
        self.blocks = nn.ModuleList(Block(w, cfg.decoder.heads, cfg.decoder.mlp_ratio)
                                    for _ in range(cfg.decoder.depth))
        self.norm = nn.LayerNorm(w)
        self.to_pixels = nn.Linear(w, cfg.frames_per_latent * cfg.mel_patch)

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        c = self.cfg
        b = latents.shape[0]
        x = self.from_latent(latents).reshape(b, c.l_out * c.mel_patches, c.decoder.width) + self.pos
        for blk in self.blocks:
            x = blk(x)
        x = self.to_pixels(self.norm(x))  # [B, L*F, fpl*mp]
        x = x.reshape(b, c.l_out, c.mel_patches, c.frames_per_latent, c.mel_patch)
        x = x.permute(0, 1, 3, 2, 4)  # [B, L, fpl, F, mp]
        return x.reshape(b, 1, c.t_out, c.n_mels)


# --------------------------------------------------------------------------------------------------
# World model: FLOAT-style DiT vector field
# --------------------------------------------------------------------------------------------------
class WorldModelField(nn.Module):
    """v(x_t, t | context, frame_cond): x_t [B, L_out, C], t [B], context [B, L_in, C],
    frame_cond [B, L_out, C_f] -> velocity [B, L_out, C].

    The L_in context latents are prefix tokens of the sequence (the paper's
    x_t = [w^{-L':0} | phi_t(x0)]); self-attention runs over all L_in + L_out tokens along time.
    Conditioning is frame-wise (FLOAT): every token's adaLN modulation comes from its own condition
    c_i = emb(t) + cond_i, where cond_i = proj(frame_cond_i) for a future token and a learned
    "context" embedding for a prefix token. The read-out keeps the future tokens only.

    ``context_keep`` (training only; None in the exported graph) is a [B] 0/1 mask: where 0, the
    context tokens are replaced by a learned null token (the paper's context dropout, p = 0.5).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        w = cfg.world_model.width
        self.cfg = cfg
        self.x_in = nn.Linear(cfg.latent_channels, w)
        self.ctx_in = nn.Linear(cfg.latent_channels, w)
        self.null_ctx = nn.Parameter(torch.zeros(1, cfg.l_in, w))
        self.register_buffer("pos", sincos_1d(cfg.l_in + cfg.l_out, w)[None], persistent=False)
        self.t_emb = TimestepEmbedder(w)
        self.cond_in = nn.Linear(cfg.frame_cond_channels, w)
        self.ctx_cond = nn.Parameter(torch.randn(1, 1, w) * 0.02)
        prefix = torch.zeros(1, cfg.l_in + cfg.l_out, 1)
        prefix[:, : cfg.l_in] = 1.0
        self.register_buffer("prefix", prefix, persistent=False)
        place = torch.cat([torch.zeros(cfg.l_in, cfg.l_out), torch.eye(cfg.l_out)], dim=0)
        self.register_buffer("place", place, persistent=False)
        self.blocks = nn.ModuleList(AdaLNBlock(w, cfg.world_model.heads, cfg.world_model.mlp_ratio)
                                    for _ in range(cfg.world_model.depth))
        self.final = FinalLayer(w, cfg.latent_channels)
        if cfg.adaln_zero_init:
            for blk in self.blocks:
                blk.zero_init()
            self.final.zero_init()

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, context: torch.Tensor,
                frame_cond: torch.Tensor, context_keep: torch.Tensor | None = None) -> torch.Tensor:
        c = self.cfg
        ctx = self.ctx_in(context)
        if context_keep is not None:
            keep = context_keep.reshape(-1, 1, 1).to(ctx.dtype)
            ctx = keep * ctx + (1 - keep) * self.null_ctx
        x = torch.cat([ctx, self.x_in(x_t)], dim=1) + self.pos  # [B, L_in + L_out, w]
        te = self.t_emb(t)[:, None, :]  # [B, 1, w]
        # Per-token condition: prefix tokens get the learned context embedding, future tokens their
        # projected frame condition. `place` [L_in + L_out, L_out] (zeros over identity) puts the
        # future rows in place with one MatMul, keeping the graph free of shape-dependent ops.
        cond = self.place @ self.cond_in(frame_cond) + self.ctx_cond * self.prefix + te
        for blk in self.blocks:
            x = blk(x, cond)
        x = self.final(x, cond)
        return x[:, c.l_in:, :]


# --------------------------------------------------------------------------------------------------
# Image encoder
# --------------------------------------------------------------------------------------------------
class SmallCnn(nn.Module):
    """Strided CNN: 224 -> 56 -> 28 -> 14 -> 7, global average pool, linear."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        ch = cfg.image_channels
        layers: list[nn.Module] = [nn.Conv2d(3, ch[0], 5, stride=4, padding=2), nn.ReLU()]
        for a, b in zip(ch[:-1], ch[1:]):
            layers += [nn.Conv2d(a, b, 3, stride=2, padding=1), nn.ReLU()]
        self.features = nn.Sequential(*layers)
        self.head = nn.Linear(ch[-1], cfg.image_features)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(image).mean(dim=(2, 3)))


class BasicBlock(nn.Module):
    def __init__(self, a: int, b: int, stride: int) -> None:
        super().__init__()
        self.c1 = nn.Conv2d(a, b, 3, stride, 1, bias=False)
        self.n1 = nn.BatchNorm2d(b)
        self.c2 = nn.Conv2d(b, b, 3, 1, 1, bias=False)
        self.n2 = nn.BatchNorm2d(b)
        self.down = None
        if stride != 1 or a != b:
            self.down = nn.Sequential(nn.Conv2d(a, b, 1, stride, bias=False), nn.BatchNorm2d(b))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.n2(self.c2(F.relu(self.n1(self.c1(x)))))
        return F.relu(y + (x if self.down is None else self.down(x)))


class ResNetLike(nn.Module):
    """ResNet-18-like: 7x7/2 stem, max-pool, four stages of two basic blocks, average pool, linear."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        ch = cfg.image_channels
        self.stem = nn.Sequential(nn.Conv2d(3, ch[0], 7, 2, 3, bias=False), nn.BatchNorm2d(ch[0]),
                                  nn.ReLU(), nn.MaxPool2d(3, 2, 1))
        stages: list[nn.Module] = []
        prev = ch[0]
        for i, c in enumerate(ch):
            stride = 1 if i == 0 else 2
            stages += [BasicBlock(prev, c, stride), BasicBlock(c, c, 1)]
            prev = c
        self.stages = nn.Sequential(*stages)
        self.head = nn.Linear(ch[-1], cfg.image_features)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.head(self.stages(self.stem(image)).mean(dim=(2, 3)))


class ImageEncoder(nn.Module):
    """image [B, 3, 224, 224], RGB, (x/255 - mean)/std -> features [B, D_img]."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.image_encoder == "cnn":
            self.net: nn.Module = SmallCnn(cfg)
        elif cfg.image_encoder == "resnet":
            self.net = ResNetLike(cfg)
        else:
            raise ValueError(f"unknown image encoder {cfg.image_encoder!r}")

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.net(image)


# --------------------------------------------------------------------------------------------------
# Flow-matching policy
# --------------------------------------------------------------------------------------------------
class PolicyObs(nn.Module):
    """current_latents [B, L_in, C], future_latents [B, L_out, C], image_features [B, D_img]
    -> obs_cond [B, D_obs].

    One token per latent (current and predicted, with a learned segment embedding and 1-D
    positions over the joint time axis), one image token and a read-out token (the image token
    plus a learned embedding); ViT blocks; the read-out token, normed and projected, is the
    conditioning vector.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        w = cfg.policy_obs.width
        self.cfg = cfg
        self.lat_in = nn.Linear(cfg.latent_channels, w)
        self.img_in = nn.Linear(cfg.image_features, w)
        self.segment = nn.Parameter(torch.randn(2, w) * 0.02)  # current, future
        self.readout = nn.Parameter(torch.randn(1, 1, w) * 0.02)
        self.img_type = nn.Parameter(torch.randn(1, 1, w) * 0.02)
        seg_mask = torch.zeros(1, cfg.l_in + cfg.l_out, 2)
        seg_mask[:, : cfg.l_in, 0] = 1.0
        seg_mask[:, cfg.l_in :, 1] = 1.0
        self.register_buffer("seg_mask", seg_mask, persistent=False)
        self.register_buffer("pos", sincos_1d(cfg.l_in + cfg.l_out, w)[None], persistent=False)
        self.blocks = nn.ModuleList(Block(w, cfg.policy_obs.heads, cfg.policy_obs.mlp_ratio)
                                    for _ in range(cfg.policy_obs.depth))
        self.norm = nn.LayerNorm(w)
        self.out = nn.Linear(w, cfg.obs_cond)

    def embed_latents(self, z: torch.Tensor) -> torch.Tensor:
        """[B, L_in + L_out, C] (current then predicted) -> [B, L_in + L_out, width]."""
        return self.lat_in(z)

    # The contract's optional inputs this module takes (export and checks read it); a subclass or
    # `awm_models.water.add_tool_position` adds "tool_position".
    optional_inputs: tuple[str, ...] = ()

    def embed_tool(self, tool_position: torch.Tensor) -> torch.Tensor:
        """[B, 3] tool position -> [B, width], for modules with the optional input (a
        ``tool_embed`` submodule)."""
        emb = getattr(self, "tool_embed", None)
        if emb is None:
            raise TypeError(f"{type(self).__name__} has no tool_position input")
        return emb(tool_position)

    def forward(self, current_latents: torch.Tensor, future_latents: torch.Tensor,
                image_features: torch.Tensor, tool_position: torch.Tensor | None = None) -> torch.Tensor:
        lat = self.embed_latents(torch.cat([current_latents, future_latents], dim=1)) + self.pos
        lat = lat + self.seg_mask[..., 0:1] * self.segment[0] + self.seg_mask[..., 1:2] * self.segment[1]
        img = self.img_in(image_features)[:, None, :]  # [B, 1, w]
        # The read-out token starts as the image token plus a learned embedding.
        toks = [img + self.readout, img + self.img_type]
        if tool_position is not None:  # one more token: the arm's own position
            toks.append(self.embed_tool(tool_position)[:, None, :])
        x = torch.cat(toks + [lat], dim=1)
        for blk in self.blocks:
            x = blk(x)
        return self.out(self.norm(x[:, 0, :]))


class PolicyField(nn.Module):
    """obs_cond [B, D_obs], x_t [B, H, A], t [B] -> velocity [B, H, A].

    A DiT over the H action tokens; every block is adaLN-modulated by emb(t) + proj(obs_cond).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        w = cfg.policy_field.width
        self.x_in = nn.Linear(cfg.action_dim, w)
        self.register_buffer("pos", sincos_1d(cfg.horizon, w)[None], persistent=False)
        self.t_emb = TimestepEmbedder(w)
        self.obs_in = nn.Linear(cfg.obs_cond, w)
        self.blocks = nn.ModuleList(AdaLNBlock(w, cfg.policy_field.heads, cfg.policy_field.mlp_ratio)
                                    for _ in range(cfg.policy_field.depth))
        self.final = FinalLayer(w, cfg.action_dim)
        if cfg.adaln_zero_init:
            for blk in self.blocks:
                blk.zero_init()
            self.final.zero_init()

    def forward(self, obs_cond: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        x = self.x_in(x_t) + self.pos
        cond = (self.t_emb(t) + self.obs_in(obs_cond))[:, None, :]  # [B, 1, w]
        for blk in self.blocks:
            x = blk(x, cond)
        return self.final(x, cond)


GRAPH_CLASSES: dict[str, type[nn.Module]] = {
    "audio_encoder": AudioEncoder,
    "world_model_field": WorldModelField,
    "audio_decoder": AudioDecoder,
    "image_encoder": ImageEncoder,
    "policy_obs": PolicyObs,
    "policy_field": PolicyField,
}


def build(cfg: ModelConfig, seed: int = 0) -> dict[str, nn.Module]:
    """All six graphs' modules in eval mode, with weights drawn from ``torch.manual_seed(seed)``
    (each graph seeded separately, in contract order, so one graph's size doesn't change another's
    weights)."""
    out: dict[str, nn.Module] = {}
    for i, (name, cls) in enumerate(GRAPH_CLASSES.items()):
        torch.manual_seed(seed * 1000 + i)
        out[name] = cls(cfg).eval()
    return out


def param_count(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())
