import numpy as np
import torch

from awm_models import REALTIME, build, integrate, next_context, tick
from awm_models.runtime import euler


def test_euler_constant_and_linear_fields():
    x0 = torch.zeros(1, 3)
    assert torch.allclose(integrate(lambda x, t: torch.ones_like(x), x0, 4), torch.ones(1, 3))
    # v = t: exact integral 1/2, left Riemann sum with N steps = (N - 1) / (2N)
    out = integrate(lambda x, t: t[:, None].expand_as(x), x0, 8)
    assert torch.allclose(out, torch.full((1, 3), 7 / 16))
    # A straight-line flow v = x1 - x0 (the FM target) is integrated exactly in one step.
    a, b = torch.randn(1, 5), torch.randn(1, 5)
    assert torch.allclose(integrate(lambda x, t: b - a, a, 1), b)


def test_numpy_euler_matches_torch():
    a = torch.randn(1, 4, 3)
    f = lambda x, t: torch.sin(x) * (1 + t)  # noqa: E731
    fn = lambda x, t: np.sin(x) * (1 + t)  # noqa: E731
    assert np.allclose(integrate(f, a, 5).numpy(), euler(fn, a.numpy(), 5), atol=1e-6)


def test_tick_shapes_and_rollout():
    m = build(REALTIME)
    d = REALTIME.dims()
    out = tick(m, torch.rand(1, 1, 128, 128) * 2 - 1, torch.randn(1, 3, 224, 224),
               torch.zeros(1, d["L_out"], d["C_f"]), torch.randn(1, d["L_out"], d["C"]),
               torch.randn(1, d["H"], d["A"]), REALTIME.world_model_steps, REALTIME.policy_steps)
    assert out["actions"].shape == (1, 16, 6)
    assert out["predicted_spec"].shape == (1, 1, 256, 128)
    ctx = next_context(out["future_latents"], d["L_in"])
    assert ctx.shape == (1, 16, 16)
    assert torch.equal(ctx, out["future_latents"][:, 16:])
