"""The water bundles' modules: the model configurations, the policy_obs variants (the
baseline's, the token deltas, the tool position), the chunk-predicting policy field, the policy
ensemble and the residual world-model field, and the builders of the graph sets.

The **baseline** ("no lookahead") uses the same six graphs and the same policy architecture; its
`policy_obs` multiplies `future_latents` by zero at its input, so the predicted future cannot
reach the policy (the 32 future tokens become constant tokens: position + segment embedding),
while the graph keeps the contract's inputs and the daemon runs it unchanged. Its audio encoder,
world model and decoder are the lookahead model's (trained once), so the only difference between
the two bundles is the policy.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from ..config import PAPER, REALTIME, ModelConfig, TransformerSpec
from ..models import AudioDecoder, AudioEncoder, ImageEncoder, PolicyField, PolicyObs, WorldModelField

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
# "paper": the paper-size configuration (ViT-B encoder, 8 x 512 DiT world model, ResNet-18-like
# image encoder; the same contract dims T_in/T_out/M/H/A/C_f as realtime, wider C/D_img/D_obs),
# initialised for training like realtime. Its bundles are far over MAX_BUNDLE_BYTES (meant for a
# GPU, never committed; onnx/python/README.md).
MODEL_CONFIGS = {"realtime": REALTIME_TRAINED, "tiny": TINY,
                 "paper": dataclasses.replace(PAPER, adaln_zero_init=True)}


# --------------------------------------------------------------------------------------------------
# Models
# --------------------------------------------------------------------------------------------------
class NoLookaheadPolicyObs(PolicyObs):
    """The baseline's policy_obs: the same module with its future input multiplied by zero."""

    def forward(self, current_latents, future_latents, image_features, tool_position=None):
        return super().forward(current_latents, future_latents * 0.0, image_features, tool_position)


def repeat_present(current: torch.Tensor, l_out: int) -> torch.Tensor:
    """The "repeat the present" prediction: the current latent tokens [B, L_in, C] played again
    and again over the future's L_out tokens (the trivial predictor "it will keep sounding as it
    does now"; ``water_check``'s repeat-last). Concat and, when L_in does not divide L_out, Slice."""
    l_in = current.shape[1]
    reps = -(-l_out // l_in)
    tiled = torch.cat([current] * reps, dim=1) if reps > 1 else current
    return tiled if reps * l_in == l_out else tiled[:, :l_out]


class PresentPolicyObsMixin:
    """policy_obs of the "repeat the present" variant: the future input is replaced by the
    present repeated (`repeat_present`), so the policy has the lookahead policy's architecture
    and a future-shaped input, but what reaches it is only what the present window holds. The
    graph keeps the contract's inputs (the future enters multiplied by zero) and the daemon runs
    it unchanged; it isolates what the world model's prediction adds beyond seeing the present."""

    def forward(self, current_latents, future_latents, image_features, tool_position=None):
        present = repeat_present(current_latents, self.cfg.l_out) + future_latents * 0.0
        return super().forward(current_latents, present, image_features, tool_position)


class PresentPolicyObs(PresentPolicyObsMixin, PolicyObs):
    """`PresentPolicyObsMixin` on the plain policy_obs."""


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


class PresentDeltaPolicyObs(PresentPolicyObsMixin, DeltaPolicyObs):
    """`PresentPolicyObsMixin` on `DeltaPolicyObs`."""


# The policy variants: name -> (policy_obs class, policy_obs class with token deltas).
POLICY_VARIANTS = {
    "lookahead": (PolicyObs, DeltaPolicyObs),
    "no_lookahead": (NoLookaheadPolicyObs, NoLookaheadDeltaPolicyObs),
    "present": (PresentPolicyObs, PresentDeltaPolicyObs),
}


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


def build_policy(cfg: ModelConfig, seed: int, variant: str | bool, scale=None,
                 parametrisation: str = "chunk", deltas: bool = False,
                 tool_centre=None) -> dict[str, nn.Module]:
    """The three policy graphs of ``variant`` (`POLICY_VARIANTS`; True / False: "lookahead" /
    "no_lookahead"); ``tool_centre`` (the press pose, m) gives policy_obs the optional
    tool_position input (`add_tool_position`). Every variant starts from the same weights."""
    if isinstance(variant, bool):
        variant = "lookahead" if variant else "no_lookahead"
    if variant not in POLICY_VARIANTS:
        raise ValueError(f"policy variant {variant!r}: one of {', '.join(POLICY_VARIANTS)}")
    torch.manual_seed(seed + 1)
    obs = POLICY_VARIANTS[variant][1 if deltas else 0]
    image, obs = ImageEncoder(cfg), obs(cfg)
    if tool_centre is not None:
        add_tool_position(obs, tool_centre)
    return {
        "image_encoder": image,
        "policy_obs": obs,
        "policy_field": ChunkPolicyField(cfg, scale) if parametrisation == "chunk" else PolicyField(cfg),
    }
