import math

import torch

from awm_models import REALTIME, build
from awm_models.losses import (LR, WARMUP_STEPS, WEIGHT_DECAY, autoencoder_loss, fm_sample,
                               lr_factor, make_optimizer, make_scheduler, policy_loss, train_step,
                               velocity_loss, world_model_loss)


def test_fm_sample_interpolates():
    x1 = torch.randn(5, 32, 16)
    g = torch.Generator().manual_seed(0)
    x_t, t, u = fm_sample(x1, g)
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(x1.shape, generator=g)
    tb = t[:, None, None]
    assert torch.allclose(x_t, (1 - tb) * x0 + tb * x1, atol=1e-6)
    assert torch.allclose(u, x1 - x0, atol=1e-6)
    assert ((t >= 0) & (t <= 1)).all()


def test_velocity_loss_formula():
    v, u, x_t = torch.randn(3, 8, 4), torch.randn(3, 8, 4), torch.randn(3, 8, 4)
    t = torch.rand(3)
    dv = v[:, 1:] - v[:, :-1]
    du = u[:, 1:] - u[:, :-1]
    want = torch.mean(((1 - t)[:, None, None] * (dv - du)) ** 2)
    assert torch.allclose(velocity_loss(v, u, x_t, t), want, atol=1e-6)
    assert velocity_loss(u, u, x_t, t) == 0


def test_schedule():
    assert lr_factor(0, 500, 3000) == 1 / 500
    assert lr_factor(499, 500, 3000) == 1.0
    assert lr_factor(500, 500, 3000) == 1.0
    assert math.isclose(lr_factor(1750, 500, 3000), 0.5, abs_tol=1e-9)
    assert lr_factor(3000, 500, 3000) == 0.0
    m = torch.nn.Linear(2, 2)
    opt = make_optimizer(m.parameters())
    assert isinstance(opt, torch.optim.AdamW)
    assert opt.defaults["lr"] == LR == 1.5e-4 and opt.defaults["weight_decay"] == WEIGHT_DECAY == 1e-6
    sch = make_scheduler(opt, total_steps=3000)
    assert WARMUP_STEPS == 500
    lrs = []
    for _ in range(600):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sch.step()
    assert math.isclose(lrs[0], LR / 500) and math.isclose(lrs[499], LR) and lrs[599] < LR


def test_world_model_train_step_decreases():
    torch.manual_seed(0)
    f = build(REALTIME)["world_model_field"].train()
    fut, ctx, fc = torch.randn(4, 32, 16), torch.randn(4, 16, 16), 0.1 * torch.randn(4, 32, 6)
    opt = make_optimizer(f.parameters(), lr=1e-3)
    sch = make_scheduler(opt, total_steps=20, warmup_steps=2)
    losses = []
    for _ in range(8):
        g = torch.Generator().manual_seed(0)  # fixed batch: same noise, t and dropout each step
        losses.append(train_step(lambda: world_model_loss(f, fut, ctx, fc, generator=g)[0], opt, sch))
    assert all(math.isfinite(x) for x in losses)
    assert losses[-1] < 0.9 * losses[0], losses


def test_world_model_loss_parts():
    f = build(REALTIME)["world_model_field"].train()
    fut, ctx, fc = torch.randn(2, 32, 16), torch.randn(2, 16, 16), torch.zeros(2, 32, 6)
    total, parts = world_model_loss(f, fut, ctx, fc, lambda_fm=1.0, lambda_v=0.5,
                                    generator=torch.Generator().manual_seed(1))
    assert math.isclose(float(total.detach()), float(parts["fm"] + 0.5 * parts["v"]), rel_tol=1e-5)


def test_policy_and_autoencoder_train_steps():
    torch.manual_seed(0)
    m = build(REALTIME)
    po, pf = m["policy_obs"].train(), m["policy_field"].train()
    cur, fut, img, act = torch.randn(4, 16, 16), torch.randn(4, 32, 16), torch.randn(4, 64), torch.randn(4, 16, 6)
    opt = make_optimizer(list(po.parameters()) + list(pf.parameters()), lr=1e-3)
    losses = []
    for _ in range(6):
        g = torch.Generator().manual_seed(0)
        losses.append(train_step(lambda: policy_loss(po, pf, cur, fut, img, act, g), opt))
    assert all(math.isfinite(x) for x in losses) and losses[-1] < losses[0]

    enc, dec = m["audio_encoder"].train(), m["audio_decoder"].train()
    spec = torch.rand(2, 1, 256, 128) * 2 - 1
    opt = make_optimizer(list(enc.parameters()) + list(dec.parameters()), lr=1e-3)
    losses = [train_step(lambda: autoencoder_loss(enc, dec, spec), opt) for _ in range(5)]
    assert all(math.isfinite(x) for x in losses) and losses[-1] < losses[0]


def test_residual_world_model_field_predicts_persistence_and_matches_the_fm_loss():
    """ResidualWorldModelField (water/models.py): zero-initialised it predicts the newest context latent
    for every future token; its x-space loss equals the v-space FM + velocity loss for t ≤ 0.95;
    a dropped context drops the anchor."""
    from awm_models import water

    cfg = water.REALTIME_TRAINED
    f = water.build_models(cfg, 0, 10.0, "residual")["world_model_field"].eval()
    assert isinstance(f, water.ResidualWorldModelField)
    g = torch.Generator().manual_seed(3)
    x, ctx = torch.randn(3, 32, 16, generator=g), torch.randn(3, 16, 16, generator=g)
    fc, t = 0.1 * torch.randn(3, 32, 6, generator=g), torch.tensor([0.0, 0.4, 0.75])
    x1_hat = f.predict_future(x, t, ctx, fc)
    assert torch.allclose(x1_hat, ctx[:, -1:, :].expand(-1, 32, -1))
    v = f(x, t, ctx, fc)
    assert torch.allclose(x + (1 - t)[:, None, None] * v, x1_hat, atol=1e-5)
    keep = torch.tensor([1.0, 0.0, 1.0])
    dropped = f.predict_future(x, t, ctx, fc, context_keep=keep)
    assert torch.allclose(dropped[1], torch.zeros(32, 16)) and torch.allclose(dropped[0], x1_hat[0])

    # Perturb the weights so the prediction is not the anchor, then compare the two loss forms
    # on samples with t ≤ 0.95 (identical noise, t and dropout through the same generator).
    with torch.no_grad():
        for p in f.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    fut = torch.randn(64, 32, 16, generator=g)
    ctx, fc = torch.randn(64, 16, 16, generator=g), 0.1 * torch.randn(64, 32, 6, generator=g)
    class AsVelocity(torch.nn.Module):
        def forward(self, *a, **k):
            return f(*a, **k)

    seed = next(s for s in range(1000)
                if fm_sample(fut, torch.Generator().manual_seed(s))[1].max() <= 0.95)
    x_loss, xp = world_model_loss(f, fut, ctx, fc, generator=torch.Generator().manual_seed(seed))
    v_loss, vp = world_model_loss(AsVelocity(), fut, ctx, fc, generator=torch.Generator().manual_seed(seed))
    assert math.isclose(float(xp["fm"]), float(vp["fm"]), rel_tol=1e-4), (xp, vp)
    assert math.isclose(float(xp["v"]), float(vp["v"]), rel_tol=1e-4), (xp, vp)
