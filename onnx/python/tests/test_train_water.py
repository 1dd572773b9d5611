"""Smoke training of the water models (CI): 2 tiny episodes from awm-water-demos, features through
the awm binary, a few steps of every stage on a tiny configuration, export of both bundles,
contract validation and a tick through onnxruntime. Plus checks of the bundled trained models."""

import dataclasses
import json
import os
import re
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

import train_water
from awm_models import water
import awm_water_data  # noqa: E402  (on the path through awm_models.water)
from awm_models.contract import load_contract, profile_graphs, validate_file
from awm_models.onnx_export import sha256_bytes
from awm_models.runtime import load_sessions, ort_tick, wants_tool_position

REPO = Path(__file__).resolve().parents[3]
DEMOS_BIN = Path(os.environ.get("AWM_WATER_DEMOS", REPO / "target" / "debug" / "awm-water-demos"))
AWM_BIN = Path(os.environ.get("AWM_BIN", REPO / "target" / "debug" / "awm"))
BUNDLES = {"water": "lookahead", "water-baseline": "no_lookahead"}
GRAPHS = profile_graphs("water")
# onnx/CONTRACT.md: the ops the realtime graphs use (tract and ONNX Runtime run all of them).
ALLOWED_OPS = {"Add", "Concat", "Constant", "Conv", "Cos", "Div", "Erf", "Gather", "Gemm", "Identity",
               "LayerNormalization", "MatMul", "Mul", "ReduceMean", "Relu", "Reshape", "Sigmoid", "Sin",
               "Slice", "Softmax", "Split", "Squeeze", "Transpose", "Unsqueeze"}


def _binaries():
    missing = [str(p) for p in (DEMOS_BIN, AWM_BIN) if not p.exists()]
    if missing:
        pytest.skip(f"not built: {', '.join(missing)} — run `cargo build -p awm-tasks --bin awm "
                    f"-p awm-water --bin awm-water-demos` (or set AWM_WATER_DEMOS / AWM_BIN)")


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    _binaries()
    root = tmp_path_factory.mktemp("train-water")
    demos = root / "demos"
    water.generate_demos(demos, episodes=2, seed=7, image_size=32, tail_s=0.25, binary=DEMOS_BIN)
    out, base = root / "water", root / "water-baseline"
    rc = train_water.main(["train", "--demos", str(demos), "--preset", "smoke", "--awm", str(AWM_BIN),
                           "--policy-episodes", "1", "--policy-seed", "50", "--image-size", "32",
                           "--tail-s", "0.25", "--late-release-fraction", "1.0",
                           "--ae-pitch-weight", "1", "--policy-obs-deltas", "--policy-tool-position",
                           "--work", str(root / "work"), "--checkpoint", str(root / "checkpoint.pt"),
                           "--out", str(out), "--baseline-out", str(base), "--present-out", str(root / "present")])
    assert rc == 0
    return {"root": root, "demos": demos, "out": out, "base": base, "present": root / "present",
            "checkpoint": root / "checkpoint.pt"}


def test_generated_demos_can_release_early_and_top_up(tmp_path):
    # train_water's --early-release-fraction reaches the binary, and the reader sees the result:
    # two presses, the drawn level, labels that differ from the executed chunks while backing off.
    if not DEMOS_BIN.exists():
        pytest.skip(f"not built: {DEMOS_BIN}")
    for labels in ("executed", "resumed"):
        demos = tmp_path / labels
        cmd = water.generate_demos(demos, episodes=1, seed=77, image_size=16, tail_s=0.25, binary=DEMOS_BIN,
                                   early_release_fraction=1.0, early_release_level=(0.8, 0.8),
                                   early_release_labels=labels)
        assert "--early-release-fraction" in cmd
        meta = json.loads((demos / "dataset.json").read_text())
        assert meta["early_release"] == {"fraction": 1.0, "min_level": 0.8, "max_level": 0.8, "labels": labels}
        assert meta["early_released"] == 1 and meta["perturbed"] == 0
        (ep,) = list(awm_water_data.load_dataset(demos))
        assert ep.meta["early_release_level"] == 0.8 and ep.meta["late_release_s"] is None
        assert len(ep.event_times("press")) == 2
        assert ep.meta["outcome"]["success"]
        differ = np.any(ep.plans != ep.actions, axis=(1, 2))
        if labels == "executed":
            assert not differ.any()
        else:
            assert 2 <= differ.sum() < 30
    with pytest.raises(RuntimeError, match="early_release"):
        water.generate_demos(tmp_path / "bad", episodes=1, seed=77, image_size=16, tail_s=0.25,
                             binary=DEMOS_BIN, early_release_fraction=1.0, early_release_level=(0.8, 0.95))


def _tick(model_dir: Path, seed: int = 0, future_scale: float | None = None):
    m = json.loads((model_dir / "manifest.json").read_text())
    d = m["dims"]
    rng = np.random.default_rng(seed)
    s = load_sessions(model_dir)
    spec = rng.uniform(-1, 1, (1, 1, d["T_in"], d["M"])).astype(np.float32)
    image = rng.standard_normal((1, 3, 224, 224)).astype(np.float32)
    fc = np.zeros((1, d["L_out"], d["C_f"]), np.float32)
    out = ort_tick(s, spec, image, fc, rng.standard_normal((1, d["L_out"], d["C"])).astype(np.float32),
                   rng.standard_normal((1, d["H"], d["A"])).astype(np.float32),
                   m["default_steps"]["world_model_field"], m["default_steps"]["policy_field"],
                   tool_position=np.array([[0.45, 0.0, 0.3]], np.float32))
    return s, out


def test_smoke_training_exports_valid_bundles(smoke):
    for folder, variant in ((smoke["out"], "lookahead"), (smoke["base"], "no_lookahead")):
        manifest = json.loads((folder / "manifest.json").read_text())
        assert manifest["trained"] is True and manifest["variant"] == variant
        assert manifest["dataset"]["seed"] == 7 and manifest["dataset"]["episodes"] == 2
        assert "train_water.py train" in manifest["command"]
        # Cross-fitting: the policies trained on one further episode (seed 50), generated with a
        # late release; the world model on the two demos.
        assert manifest["dataset"]["policy_demos"]["seeds"] == [50, 50]
        assert "--policy-episodes 1 --policy-seed 50" in manifest["command"]
        assert manifest["training"]["policy_latents"]["episodes"] == 1
        assert (folder / "calib.toml").exists() and (folder / "training.json").exists()
        for graph in GRAPHS:
            g = manifest["graphs"][graph]
            data = (folder / g["file"]).read_bytes()
            assert sha256_bytes(data) == g["sha256"] and g["trained"] is True
            validate_file(folder / g["file"], graph)
            model = onnx.load(str(folder / g["file"]))
            assert {n.op_type for n in model.graph.node} <= ALLOWED_OPS, graph
            meta = {p.key: p.value for p in model.metadata_props}
            assert meta["awm.trained"] == "true"
            if graph in water.POLICY_GRAPHS:
                assert meta["awm.variant"] == variant
        training = json.loads((folder / "training.json").read_text())
        for stage in ("autoencoder", "world_model", "policy_lookahead", "policy_no_lookahead"):
            assert training["stages"][stage]["curve"], stage
            assert all(np.isfinite(p["loss"]) for p in training["stages"][stage]["curve"])


def test_smoke_bundles_run_in_onnxruntime(smoke):
    for folder in (smoke["out"], smoke["base"]):
        _, out = _tick(folder)
        assert out["actions"].shape == (1, 16, 6) and np.all(np.isfinite(out["actions"]))
        assert out["predicted_spec"].shape == (1, 1, 256, 128) and np.all(np.isfinite(out["predicted_spec"]))


def test_baseline_shares_audio_graphs_and_ignores_the_future(smoke):
    a = json.loads((smoke["out"] / "manifest.json").read_text())["graphs"]
    b = json.loads((smoke["base"] / "manifest.json").read_text())["graphs"]
    for g in ("audio_encoder", "world_model_field", "audio_decoder"):
        assert a[g]["sha256"] == b[g]["sha256"], g
    _assert_future_ignored(smoke["base"], expect_ignored=True)


def test_present_bundle_shares_audio_graphs_and_ignores_the_prediction(smoke):
    a = json.loads((smoke["out"] / "manifest.json").read_text())
    p = json.loads((smoke["present"] / "manifest.json").read_text())
    assert p["variant"] == "present" and "--present-out" in p["command"]
    for g in ("audio_encoder", "world_model_field", "audio_decoder"):
        assert a["graphs"][g]["sha256"] == p["graphs"][g]["sha256"], g
    assert a["graphs"]["policy_obs"]["sha256"] != p["graphs"]["policy_obs"]["sha256"]
    training = json.loads((smoke["present"] / "training.json").read_text())
    assert training["stages"]["policy_present"]["curve"]
    _assert_future_ignored(smoke["present"], expect_ignored=True)
    _, out = _tick(smoke["present"])
    assert out["actions"].shape == (1, 16, 6) and np.all(np.isfinite(out["actions"]))


def test_repeat_present_tiles_the_current_tokens():
    cur = torch.arange(2 * 3 * 2, dtype=torch.float32).reshape(2, 3, 2)
    r = water.repeat_present(cur, 7)
    assert r.shape == (2, 7, 2)
    assert torch.equal(r[:, :3], cur) and torch.equal(r[:, 3:6], cur) and torch.equal(r[:, 6], cur[:, 0])
    assert torch.equal(water.repeat_present(cur, 3), cur)
    assert torch.equal(water.repeat_present(cur, 6), torch.cat([cur, cur], 1))


@pytest.mark.parametrize("deltas", [False, True])
def test_present_policy_obs_is_the_lookahead_fed_the_present(deltas):
    """The "present" variant: the lookahead policy_obs (same weights, same architecture) with
    the current tokens repeated in place of the prediction; what it is given as the future
    does not matter."""
    cfg = water.TINY
    look = water.build_policy(cfg, 0, "lookahead", None, "chunk", deltas=deltas)["policy_obs"].eval()
    pres = water.build_policy(cfg, 0, "present", None, "chunk", deltas=deltas)["policy_obs"].eval()
    assert isinstance(pres, water.models.PresentPolicyObsMixin)
    # Every variant starts from the same weights.
    assert all(torch.equal(v, pres.state_dict()[k]) for k, v in look.state_dict().items())
    g = torch.Generator().manual_seed(1)
    cur = torch.randn(2, cfg.l_in, cfg.latent_channels, generator=g)
    fut = torch.randn(2, cfg.l_out, cfg.latent_channels, generator=g)
    img = torch.randn(2, cfg.image_features, generator=g)
    with torch.no_grad():
        want = look(cur, water.repeat_present(cur, cfg.l_out), img)
        assert torch.allclose(pres(cur, fut, img), want, atol=1e-6)
        assert torch.allclose(pres(cur, fut * 3.0 - 1.0, img), want, atol=1e-6)
        assert not torch.allclose(look(cur, fut, img), want, atol=1e-4)
    with pytest.raises(ValueError, match="policy variant 'sideways'"):
        water.build_policy(cfg, 0, "sideways")


def test_generated_demos_for_a_scene_preset_with_its_delay(tmp_path):
    """train_water's --scene and --expert-delay-ms reach awm-water-demos (dataset.json says so)."""
    _binaries()
    demos = tmp_path / "hard"
    cmd = water.generate_demos(demos, episodes=1, seed=5, image_size=16, tail_s=0.25, binary=DEMOS_BIN,
                               scene="hard", expert_delay_ms=102.5)
    assert cmd[-4:] == ["--scene", "hard", "--expert-delay-ms", "102.5"]
    meta = json.loads((demos / "dataset.json").read_text())
    assert meta["scene_config"]["success_rule"] == "one-press"
    assert meta["execution_delay_s"] == pytest.approx(0.1025)
    assert meta["expert"]["actuation_delay_s"] == pytest.approx(0.1025)
    assert train_water.SCENE_EXPERT_DELAY_MS["hard"] == 102.5


def _assert_future_ignored(folder: Path, expect_ignored: bool):
    m = json.loads((folder / "manifest.json").read_text())
    d = m["dims"]
    s = load_sessions(folder)
    rng = np.random.default_rng(3)
    cur = rng.standard_normal((1, d["L_in"], d["C"])).astype(np.float32)
    img = rng.standard_normal((1, d["D_img"])).astype(np.float32)
    extra = {"tool_position": np.array([[0.45, 0.0, 0.3]], np.float32)} if wants_tool_position(s["policy_obs"]) else {}
    outs = [s["policy_obs"].run(None, {"current_latents": cur, "image_features": img, **extra,
                                       "future_latents": rng.standard_normal((1, d["L_out"], d["C"])).astype(np.float32)})[0]
            for _ in range(2)]
    same = np.allclose(outs[0], outs[1], atol=1e-6)
    assert same == expect_ignored


def test_daemon_view_of_an_episode(smoke):
    """Windows, targets and frame conditions are the daemon's (daemon/src/tick.rs)."""
    cfg = water.TINY
    eps = water.load_demos(smoke["demos"], smoke["root"] / "work" / "calib.toml", AWM_BIN,
                           smoke["root"] / "work" / "features-test", cfg, log=lambda *_: None)
    ep = eps[0]
    feats = np.load(smoke["root"] / "work" / "features-test" / f"{ep.name}.npy")
    for i in (26, 40, ep.frames.shape[0] - 1):
        n = water.wd.fbank_frames_available(i)
        assert n >= 128
        assert np.array_equal(ep.window(i, 128), feats[n - 128:n])
        fut = ep.future(i, 128, 256)
        real = max(0, min(256, feats.shape[0] - n))
        assert fut.shape == (256, 128) and np.array_equal(fut[:real], feats[n:n + real])
    # Before the window is full: background frames in front of the frames heard so far.
    n = water.wd.fbank_frames_available(10)
    assert np.array_equal(ep.window(10, 128)[128 - n:], feats[:n])
    # The frame condition: the previous chunk 50 ms old at 80 ms tokens (tick.rs's unit test).
    chunk = np.zeros((16, 6), np.float32)
    chunk[:, 0] = np.arange(16)
    fc = water.fill_frame_cond(chunk, 0.0, 32, 0.08)
    assert abs(fc[0, 0] - 0.8) < 1e-6 and abs(fc[1, 0] - 2.4) < 1e-5 and fc[10, 0] == 0.0
    assert np.array_equal(water.fill_frame_cond(None, 0.05, 32, 0.08), np.zeros((32, 6), np.float32))
    assert np.array_equal(ep.frame_cond[5], water.fill_frame_cond(ep.actions[4], 0.05, 32, 0.08))
    assert not ep.frame_cond[0].any()
    # "hold" (tick.rs's frame_cond_hold_... test): the velocity now on every token.
    chunk[:, 5] = -np.arange(16)
    fc = water.fill_frame_cond(chunk, 0.075, 32, 0.08, mode="hold")
    assert np.allclose(fc[:, 0], 1.5) and np.allclose(fc[:, 5], -1.5)
    assert not water.fill_frame_cond(chunk, 0.9, 32, 0.08, mode="hold").any()
    with pytest.raises(ValueError, match="frame condition mode"):
        water.fill_frame_cond(chunk, 0.0, 32, 0.08, mode="later")


def test_image_preprocessing_matches_the_camera_crate():
    cfg = water.TINY
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (1, 224, 224, 3), dtype=np.uint8)
    x = water.preprocess_images(img, cfg).numpy()
    want = (img[0].astype(np.float64) / 255.0 - np.array(cfg.image_mean)) / np.array(cfg.image_std)
    assert np.allclose(x[0].transpose(1, 2, 0), want, atol=1e-5)  # identity resize at 224
    # Upscaling 2x with half-pixel centres: output pixel 1 samples input 0.25 (clamped at 0 for 0).
    small = np.zeros((1, 2, 2, 3), np.uint8)
    small[0, 0, 1] = 255
    up = water.preprocess_images(small, cfg).numpy()[0, 0] * cfg.image_std[0] + cfg.image_mean[0]
    assert abs(up[0, 0]) < 1e-6 and abs(up[0, 223] - 1.0) < 1e-6


@pytest.mark.parametrize("name", sorted(BUNDLES))
def test_bundled_trained_models(name):
    folder = REPO / "onnx" / "models" / name
    if not (folder / "manifest.json").exists():
        pytest.skip(f"{folder} has not been trained yet")
    m = json.loads((folder / "manifest.json").read_text())
    assert m["trained"] is True and m["variant"] == BUNDLES[name] and m["model_config"] == "realtime"
    assert m["command"].startswith("nice -n 19 .venv/bin/python onnx/python/train_water.py train")
    assert sha256_bytes((folder / "calib.toml").read_bytes()) == m["calib"]["sha256"]
    for graph in GRAPHS:
        g = m["graphs"][graph]
        assert sha256_bytes((folder / g["file"]).read_bytes()) == g["sha256"], graph
        assert g["trained"] is True and set(g["ops"]) <= ALLOWED_OPS, graph
        validate_file(folder / g["file"], graph)
    total = sum(json.loads((REPO / "onnx" / "models" / n / "manifest.json").read_text())["total_bytes"]
                for n in BUNDLES if (REPO / "onnx" / "models" / n / "manifest.json").exists())
    assert total <= 20 * 1024 * 1024
    _, out = _tick(folder)
    assert np.all(np.isfinite(out["actions"])) and np.abs(out["actions"]).max() < 1.0
    _assert_future_ignored(folder, expect_ignored=(BUNDLES[name] == "no_lookahead"))


def test_chunk_policy_field_is_a_flow_matching_field():
    """ChunkPolicyField's loss is the flow-matching MSE (t ≤ 0.95), and Euler's last step lands
    on the predicted chunk."""
    import torch

    from awm_models.losses import fm_loss, fm_sample

    torch.manual_seed(0)
    cfg = water.TINY
    p = water.build_policy(cfg, 0, True, [0.02, 0.02, 0.06, 0.02, 0.02, 0.02])
    for m in p.values():  # adaLN-Zero starts at zero output; perturb so the check means something
        for q in m.parameters():
            q.data.add_(0.05 * torch.randn_like(q))
    obs_m, field = p["policy_obs"], p["policy_field"]
    cur, fut = torch.randn(4, cfg.l_in, cfg.latent_channels), torch.randn(4, cfg.l_out, cfg.latent_channels)
    feats, acts = torch.randn(4, cfg.image_features), 0.05 * torch.randn(4, cfg.horizon, cfg.action_dim)
    g = torch.Generator().manual_seed(1)
    _, t, u = fm_sample(acts, g)
    t = t * 0.95  # the loss floors 1 - t at 0.05
    x0 = acts - u
    x_t = (1 - t)[:, None, None] * x0 + t[:, None, None] * acts
    with torch.no_grad():
        obs = obs_m(cur, fut, feats)
        want = fm_loss(field(obs, x_t, t), u)
        got = water.chunk_policy_loss(obs_m, field, cur, fut, feats, acts, torch.Generator().manual_seed(1))
    # chunk_policy_loss draws the same x0 and t from the same generator, but t unscaled: recompute
    with torch.no_grad():
        a_hat = field.predict_chunk(obs, x_t, t)
        direct = torch.mean(((a_hat - acts) / (1 - t)[:, None, None]) ** 2)
    assert torch.allclose(want, direct, rtol=1e-4)
    assert torch.isfinite(got)
    # The last Euler step of an 8-step run (t = 7/8, dt = 1/8) lands on the predicted chunk.
    x = torch.randn(4, cfg.horizon, cfg.action_dim)
    t8 = torch.full((4,), 7 / 8)
    with torch.no_grad():
        assert torch.allclose(x + (1 / 8) * field(obs, x, t8), field.predict_chunk(obs, x, t8), atol=1e-5)


@pytest.mark.parametrize("name", sorted(BUNDLES))
def test_bundled_trained_models_run_in_tract(name):
    """tract (the daemon's built-in engine) gives onnxruntime's outputs on every trained graph."""
    tract = pytest.importorskip("tract")
    from awm_models.onnx_export import example_inputs

    folder = REPO / "onnx" / "models" / name
    if not (folder / "manifest.json").exists():
        pytest.skip(f"{folder} has not been trained yet")
    cfg = water.MODEL_CONFIGS[json.loads((folder / "manifest.json").read_text())["model_config"]]
    sessions = load_sessions(folder)
    contract = load_contract()
    for graph in GRAPHS:
        names = [i.name for i in sessions[graph].get_inputs()]  # with the optional ones it declares
        ins = example_inputs(cfg, graph, seed=1, optional=names)
        want = sessions[graph].run(None, ins)[0]
        model = tract.onnx().load(str(folder / f"{graph}.onnx")).into_model().into_runnable()
        got = model.run([ins[n] for n in names])[0].to_numpy()
        tol = 1e-4 * max(1.0, float(np.max(np.abs(want))))  # policy_field divides by 1 - t
        assert got.shape == want.shape and float(np.max(np.abs(got - want))) <= tol, graph


def test_pitch_labels_follow_the_recorded_sound(smoke):
    """The autoencoder's auxiliary pitch labels (water.pitch_labels) come from the privileged
    level through the scene's c / 4 L_air; checked against the pitch heard in the features
    themselves, and absent (NaN) wherever no water runs and in the padding."""
    from awm_models.water_check import pitch_hz

    cfg = water.TINY
    eps = water.load_demos(smoke["demos"], smoke["root"] / "work" / "calib.toml", AWM_BIN,
                           smoke["root"] / "work" / "features-pitch", cfg, log=lambda *_: None)
    for ep in eps:
        lab = water.pitch_labels(ep, cfg.t_in)
        assert lab.shape == (ep.padded.shape[0],)
        assert np.isnan(lab[: cfg.t_in]).all() and np.isnan(lab[cfg.t_in + ep.n_frames:]).all()
        real = lab[cfg.t_in: cfg.t_in + ep.n_frames]
        ok = np.isfinite(real)
        assert 20 < ok.sum() < ep.n_frames, "labels only while water runs"
        # Frames without flow at either neighbouring tick carry no label.
        t = (np.arange(ep.n_frames) * 441 + 551) / 44100.0
        k = np.minimum((t / water.TICK_S).astype(int), ep.frames.shape[0] - 1)
        assert not ok[ep.column("flowing")[k] == 0].any()
        # What the features' own resonance says (the estimator is within 1.9 % median).
        heard = pitch_hz(ep.padded[cfg.t_in: cfg.t_in + ep.n_frames][ok])
        labelled = np.exp(real[ok] + water.LOG_PITCH_CENTRE)
        assert labelled.min() > 250 and labelled.max() < 5200
        assert np.median(np.abs(heard - labelled) / labelled) < 0.05
    # Token labels: the mean over a token's frames, NaN when one frame has none.
    lab = np.array([np.nan, 1, 2, 3, 4, 5, 6, 7], np.float32)
    assert np.isnan(water.token_pitch(lab, 0, 8, 4)[0]) and water.token_pitch(lab, 0, 8, 4)[1] == 5.5


def test_autoencoder_pitch_loss():
    """Weight 0 (the bundled recipe) is the plain reconstruction loss; labels move the loss by
    the head's regression error only where they exist; the head receives gradient."""
    import torch
    from awm_models import losses
    from awm_models.models import AudioDecoder, AudioEncoder

    cfg = water.TINY
    torch.manual_seed(0)
    enc, dec, head = AudioEncoder(cfg), AudioDecoder(cfg), torch.nn.Linear(cfg.latent_channels, 1)
    spec = torch.rand(2, 1, cfg.t_out, cfg.n_mels) * 2 - 1
    none = torch.full((2, cfg.l_out), float("nan"))
    plain = losses.autoencoder_loss(enc, dec, spec)
    l0, _ = water.autoencoder_pitch_loss(enc, dec, head, spec, none, 1.0)
    assert torch.allclose(l0, plain)
    lw0, _ = water.autoencoder_pitch_loss(enc, dec, head, spec, torch.zeros(2, cfg.l_out), 0.0)
    assert torch.allclose(lw0, plain)
    pitch = none.clone()
    pitch[0, 3] = 0.5
    loss, parts = water.autoencoder_pitch_loss(enc, dec, head, spec, pitch, 2.0)
    z = torch.cat([enc(w) for w in spec.split(cfg.t_in, dim=2)], dim=1)
    want = (head(z)[0, 3, 0] - 0.5) ** 2
    assert torch.allclose(loss, plain + 2.0 * want, atol=1e-6) and torch.allclose(parts["pitch"], want.detach())
    loss.backward()
    assert head.weight.grad is not None and head.weight.grad.abs().sum() > 0


def test_delta_policy_obs_reads_the_change_between_tokens():
    """DeltaPolicyObs: the contract's policy_obs inputs and output; each token enters with its
    change from the one before; its baseline ignores the future."""
    import torch

    cfg = water.TINY
    p = water.build_policy(cfg, 0, True, None, "chunk", deltas=True)["policy_obs"].eval()
    b = water.build_policy(cfg, 0, False, None, "chunk", deltas=True)["policy_obs"].eval()
    assert isinstance(p, water.DeltaPolicyObs) and isinstance(b, water.NoLookaheadDeltaPolicyObs)
    g = torch.Generator().manual_seed(0)
    cur = torch.randn(2, cfg.l_in, cfg.latent_channels, generator=g)
    fut = torch.randn(2, cfg.l_out, cfg.latent_channels, generator=g)
    img = torch.randn(2, cfg.image_features, generator=g)
    with torch.no_grad():
        out = p(cur, fut, img)
        assert out.shape == (2, cfg.obs_cond)
        assert not torch.allclose(out, p(cur, fut + 1.0, img), atol=1e-5), "the future matters"
        assert torch.allclose(b(cur, fut, img), b(cur, fut * 5.0 + 1.0, img)), "the baseline ignores it"
        # With delta_in zeroed it is PolicyObs with the same weights.
        plain = water.PolicyObs(cfg).eval()
        plain.load_state_dict({k: v for k, v in p.state_dict().items() if not k.startswith("delta_in")})
        p.delta_in.weight.zero_(), p.delta_in.bias.zero_()
        assert torch.allclose(p(cur, fut, img), plain(cur, fut, img), atol=1e-6)
        # ... and the delta path alone carries the change: with lat_in zeroed, shifting every
        # token by the same vector changes nothing but the first token (whose change stays 0).
        p.delta_in.weight.normal_(generator=g)
        p.lat_in.weight.zero_()
        p.lat_in.bias.zero_()
        shift = torch.randn(1, 1, cfg.latent_channels, generator=g)
        assert torch.allclose(p(cur, fut, img), p(cur + shift, fut + shift, img), atol=1e-5)
        assert not torch.allclose(p(cur, fut, img), p(cur + shift, fut, img), atol=1e-5)


def _resume(smoke, root: Path, *extra: str, out=("--out", "water", "--baseline-out", "water-baseline")) -> int:
    """The smoke training's policies again, from its checkpoint (same policy episodes)."""
    outs = [a if a.startswith("--") else str(root / a) for a in out]
    return train_water.main(["train", "--resume", str(smoke["checkpoint"]), "--preset", "smoke",
                             "--awm", str(AWM_BIN), "--policy-episodes", "1", "--policy-seed", "50",
                             "--image-size", "32", "--tail-s", "0.25", "--late-release-fraction", "1.0",
                             "--ae-pitch-weight", "1", "--policy-obs-deltas", "--policy-tool-position",
                             "--work", str(root / "work"),
                             *extra, *outs])


def _graph_sha(folder: Path) -> dict:
    return {g: v["sha256"] for g, v in json.loads((folder / "manifest.json").read_text())["graphs"].items()}


def test_resuming_from_the_checkpoint_reproduces_the_full_run(smoke, tmp_path):
    # The autoencoder and world model from the checkpoint, the noise generator where that run
    # left it: the same policy episodes give the same six graphs, byte for byte.
    assert _resume(smoke, tmp_path) == 0
    for name in ("water", "water-baseline"):
        assert _graph_sha(tmp_path / name) == _graph_sha(smoke["root"] / name), name
    man = json.loads((tmp_path / "water" / "manifest.json").read_text())
    assert man["command"].split().count("--resume") == 1
    assert (tmp_path / "water" / "calib.toml").read_text() == (smoke["out"] / "calib.toml").read_text()


def test_one_policy_per_run_gives_what_the_lockstep_run_gives(smoke, tmp_path):
    # The smoke run trained both policies in lock step; the baseline alone comes out the same.
    assert _resume(smoke, tmp_path, out=("--baseline-out", "water-baseline")) == 0
    assert _graph_sha(tmp_path / "water-baseline") == _graph_sha(smoke["base"])
    assert not (tmp_path / "water").exists()


def test_policies_in_threads_come_out_as_one_after_the_other(smoke, tmp_path):
    # The smoke run trained its two policies in two threads (--policy-jobs 2, the default);
    # one thread gives the same six graphs, byte for byte.
    assert json.loads((smoke["out"] / "training.json").read_text())["policy_jobs"] == 2
    assert _resume(smoke, tmp_path, "--policy-jobs", "1") == 0
    assert json.loads((tmp_path / "water" / "training.json").read_text())["policy_jobs"] == 1
    for name in ("water", "water-baseline"):
        assert _graph_sha(tmp_path / name) == _graph_sha(smoke["root"] / name), name


def test_resume_refuses_a_checkpoint_of_other_settings(smoke, tmp_path):
    with pytest.raises(ValueError, match="ae_pitch_weight: checkpoint 1.0, this run 0.0"):
        _resume(smoke, tmp_path, "--ae-pitch-weight", "0")


class _PhaseOnly:
    """What `water.release_weights` reads of an episode: the expert's phase and the parameters."""

    def __init__(self, phase, flow_rate_l_per_s):
        self.phase = np.asarray(phase, float)
        self.meta = {"params": {"bottle_radius_m": 0.03, "bottle_height_m": 0.2,
                                "flow_rate_l_per_s": flow_rate_l_per_s}}

    def column(self, name):
        assert name == "expert_phase"
        return self.phase


def test_release_weights_scale_with_the_fill_rate():
    # Two episodes whose hold ends at tick 30; the second fills 3x as fast. The window is
    # release_window_s (1 s = 20 ticks) before the end to release_after_s (0.3 s) after it.
    hold, other = water.PHASE_HOLD, water.PHASE_HOLD + 1
    phase = [hold] * 30 + [other] * 20
    eps = [_PhaseOnly(phase, 0.02), _PhaseOnly(phase, 0.06)]
    index = [(k, i) for k in range(2) for i in range(50)]
    volume = np.pi * 0.03 ** 2 * 0.2 * 1000.0
    assert water.fill_rate_per_s(eps[1]) == pytest.approx(0.06 / volume)
    plain = water.release_weights(eps, index, water.PRESETS["bundled"])
    w = plain.reshape(2, 50)
    assert set(np.flatnonzero(w[0] > 1)) == set(range(10, 37)), "1 s before to 0.3 s after the end"
    assert np.array_equal(w[0], w[1]) and w.max() == 4.0
    tc = dataclasses.replace(water.PRESETS["bundled"], release_rate_power=1.0)
    w = water.release_weights(eps, index, tc).reshape(2, 50)
    # The median of 1x and 3x is 2x: weights 4 * 0.5 and 4 * 1.5 in the window, 1 outside.
    assert w[0, 20] == pytest.approx(2.0) and w[1, 20] == pytest.approx(6.0)
    assert w[0, 0] == 1.0 and w[1, 45] == 1.0


def test_future_dropout_zeroes_whole_samples_at_its_rate():
    fut = torch.randn(4000, 3, 5) + 2.0
    got = water.drop_future(fut, 0.25, torch.Generator().manual_seed(1))
    zeroed = (got == 0).all(dim=(1, 2))
    kept = (got == fut).all(dim=(1, 2))
    assert bool((zeroed | kept).all()), "a sample is dropped whole or kept whole"
    assert 0.22 < zeroed.float().mean() < 0.28
    assert torch.equal(water.drop_future(fut, 0.0, torch.Generator()), fut)


def test_future_dropout_trains_only_the_lookahead_policy_differently(smoke, tmp_path, capsys):
    """--policy-future-dropout: the baseline reads no future and comes out byte for byte the
    run without it; the lookahead policy's graphs change, its audio graphs do not, and the
    manifest's command carries the flag."""
    assert _resume(smoke, tmp_path, "--policy-future-dropout", "0.5") == 0
    la, ref = _graph_sha(tmp_path / "water"), _graph_sha(smoke["out"])
    for g in ("audio_encoder", "world_model_field", "audio_decoder"):
        assert la[g] == ref[g], g
    assert la["policy_obs"] != ref["policy_obs"] and la["policy_field"] != ref["policy_field"]
    assert _graph_sha(tmp_path / "water-baseline") == _graph_sha(smoke["base"])
    man = json.loads((tmp_path / "water" / "manifest.json").read_text())
    assert "--policy-future-dropout 0.5" in man["command"]
    assert _resume(smoke, tmp_path / "bad", "--policy-future-dropout", "1") == 2
    assert "policy_future_dropout 1.0: in [0, 1)" in capsys.readouterr().err


def test_a_deeper_policy_obs_is_trained_exported_and_run_by_the_daemon(smoke, tmp_path):
    """--policy-obs-depth 2 (with --release-rate-power): the audio graphs stay the checkpoint's,
    policy_obs has two blocks and says so in awm.config, the contract check passes and the daemon
    runs it closed loop."""
    assert _resume(smoke, tmp_path, "--policy-obs-depth", "2", "--release-rate-power", "1",
                   out=("--out", "water")) == 0
    got, ref = _graph_sha(tmp_path / "water"), _graph_sha(smoke["out"])
    for g in ("audio_encoder", "world_model_field", "audio_decoder"):
        assert got[g] == ref[g], g
    assert got["policy_obs"] != ref["policy_obs"]
    conf = lambda d: json.loads({p.key: p.value for p in onnx.load(d / "policy_obs.onnx").metadata_props}
                                ["awm.config"])
    depth = conf(tmp_path / "water")["policy_obs"]["depth"]
    assert depth == 2 and conf(smoke["out"])["policy_obs"]["depth"] != 2
    n_blocks = lambda d: len({n.name.split("/")[1] for n in onnx.load(d / "policy_obs.onnx").graph.node
                              if n.name.startswith("/blocks.")})
    assert n_blocks(tmp_path / "water") == 2 and n_blocks(smoke["out"]) == conf(smoke["out"])["policy_obs"]["depth"]
    validate_file(tmp_path / "water" / "policy_obs.onnx", "policy_obs", load_contract())
    assert _eval_one(tmp_path / "water")["model_ticks"] > 0


def _eval_one(bundle: Path) -> dict:
    import subprocess

    r = subprocess.run([str(AWM_BIN), "eval", "water", "--models", str(bundle), "--trials", "1",
                        "--seed", "300", "--time-limit", "2", "--engine", "tract", "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)["per_trial"][0]


def test_a_policy_ensemble_is_its_members_side_by_side_with_the_mean_field(smoke, tmp_path):
    """--policy-members 3: member 0 is the single policy (same seed, same graphs); the ensemble's
    image features and obs_cond are the members' side by side, its velocity their mean; all six
    graphs agree on the wider dims, and the daemon runs it. The ONNX-level composer
    (`train_water.py ensemble`) gives the same mean from the member bundles, and the median."""
    from awm_models import ensemble

    members = tmp_path / "members"
    assert _resume(smoke, tmp_path, "--policy-members", "3", "--members-out", str(members)) == 0
    single = _graph_sha(smoke["out"])
    for variant, name in (("lookahead", "water"), ("no_lookahead", "water-baseline")):
        m0, m1 = _graph_sha(members / f"{variant}-member0"), _graph_sha(members / f"{variant}-member1")
        assert m0 == _graph_sha(smoke["root"] / name), variant
        assert m1["policy_field"] != m0["policy_field"] and m1["audio_encoder"] == m0["audio_encoder"]
        man = json.loads((tmp_path / name / "manifest.json").read_text())
        assert man["policy_members"] == 3 and "--policy-members 3" in man["command"]
        one = json.loads((members / f"{variant}-member0" / "manifest.json").read_text())
        assert man["dims"]["D_obs"] == 3 * one["dims"]["D_obs"] and man["dims"]["D_img"] == 3 * one["dims"]["D_img"]
        for graph, g in man["graphs"].items():
            validate_file(tmp_path / name / g["file"], graph)
    assert _graph_sha(tmp_path / "water")["policy_field"] != single["policy_field"]

    dirs = [members / f"lookahead-member{k}" for k in range(3)]
    for combine in ensemble.COMBINES:
        assert train_water.main(["ensemble", *map(str, dirs), "--combine", combine,
                                 "--out", str(tmp_path / f"onnx-{combine}")]) == 0
        man = json.loads((tmp_path / f"onnx-{combine}" / "manifest.json").read_text())
        assert man["policy_members"] == 3 and man["policy_combine"] == combine
        for graph, g in man["graphs"].items():
            validate_file(tmp_path / f"onnx-{combine}" / g["file"], graph)
            assert set(g["ops"]) <= ALLOWED_OPS | {"Min", "Max"}, graph

    torch_ens, mean_ens, median_ens = (load_sessions(d) for d in
                                       (tmp_path / "water", tmp_path / "onnx-mean", tmp_path / "onnx-median"))
    mem = [load_sessions(d) for d in dirs]
    rng = np.random.default_rng(3)
    img = rng.standard_normal((1, 3, 224, 224)).astype(np.float32)
    feats = [s["image_encoder"].run(None, {"image": img})[0] for s in mem]
    for ens in (torch_ens, mean_ens, median_ens):
        np.testing.assert_allclose(ens["image_encoder"].run(None, {"image": img})[0], np.concatenate(feats, -1),
                                   atol=1e-5)
    cur = rng.standard_normal((1, 16, 8)).astype(np.float32)
    fut = rng.standard_normal((1, 32, 8)).astype(np.float32)
    tool = np.array([[0.6, -0.08, 0.42]], np.float32)
    obs_in = lambda f: {"current_latents": cur, "future_latents": fut, "image_features": f, "tool_position": tool}
    obs = [s["policy_obs"].run(None, obs_in(f))[0] for s, f in zip(mem, feats)]
    ens_obs = torch_ens["policy_obs"].run(None, obs_in(np.concatenate(feats, -1)))[0]
    np.testing.assert_allclose(ens_obs, np.concatenate(obs, -1), atol=1e-5)
    np.testing.assert_allclose(mean_ens["policy_obs"].run(None, obs_in(np.concatenate(feats, -1)))[0], ens_obs,
                               atol=1e-5)
    x = rng.standard_normal((1, 16, 6)).astype(np.float32)
    t = np.array([0.375], np.float32)
    field = lambda s, o: s["policy_field"].run(None, {"obs_cond": o, "x_t": x, "t": t})[0]
    v = np.stack([field(s, o) for s, o in zip(mem, obs)])
    assert not np.allclose(v[0], v[1], atol=1e-4), "the members must differ for the mean to say anything"
    np.testing.assert_allclose(field(torch_ens, ens_obs), v.mean(0), atol=1e-5)
    np.testing.assert_allclose(field(mean_ens, ens_obs), v.mean(0), atol=1e-5)
    np.testing.assert_allclose(field(median_ens, ens_obs), np.median(v, axis=0), atol=1e-6)
    assert not np.allclose(np.median(v, axis=0), v.mean(0), atol=1e-5)

    assert _eval_one(tmp_path / "water")["model_ticks"] > 0
    # The median of three copies of one policy is that policy: the daemon's commands, bit for bit.
    same = tmp_path / "same"
    assert train_water.main(["ensemble", *[str(smoke["out"])] * 3, "--combine", "median", "--out", str(same)]) == 0
    assert _eval_one(same)["commands_fnv1a"] == _eval_one(smoke["out"])["commands_fnv1a"]


def test_the_ensemble_composer_refuses_members_that_do_not_fit(smoke, tmp_path, capsys):
    from awm_models import ensemble

    def refused(*members, combine="mean"):
        rc = train_water.main(["ensemble", *map(str, members), "--combine", combine, "--out", str(tmp_path / "e")])
        assert rc == 1
        return capsys.readouterr().err

    assert "at least two" in refused(smoke["out"])
    assert "median of 2 members: give an odd number" in refused(smoke["out"], smoke["out"], combine="median")
    assert "variant 'no_lookahead'" in refused(smoke["out"], smoke["base"])
    err = refused(smoke["out"], REPO / "onnx" / "models" / "water")
    assert "model_config" in err or "differs" in err, err
    assert "not a bundle" in refused(smoke["out"], tmp_path)
    with pytest.raises(ensemble.EnsembleError, match="not a policy graph"):
        ensemble.compose_policy_graph("audio_encoder", [], "mean")


def test_a_dagger_round_relabels_closed_loop_trials_and_trains_on_them(smoke, tmp_path):
    import subprocess
    import awm_water_data as wd

    # The smoke policy in closed loop for 2 s, every state labelled by the expert.
    rel = tmp_path / "relabelled"
    subprocess.run([str(AWM_BIN), "eval", "water", "--models", str(smoke["out"]), "--trials", "2",
                    "--seed", "300", "--time-limit", "2", "--engine", "tract", "--jobs", "2",
                    "--relabel", str(rel), "--json"], check=True, capture_output=True)
    ds = wd.load_dataset(rel)  # checks every shape against episode.json
    assert [ep.meta["seed"] for ep in ds] == [300, 301]
    assert ds.meta["source"]["models"] == str(smoke["out"].resolve())
    for ep in ds:
        assert ep.n_ticks == 40 and ep.frames.shape[1:] == (32, 32, 3)
        assert np.isfinite(ep.actions).all()
        # The labels are the expert's: at the start (tool at rest, far from the button) it
        # approaches along the tool's z axis (the button's axis), which the random-ish smoke
        # policy does not do.
        assert ep.actions[0, 4, 2] > 0.05
        assert ep.column("expert_phase")[0] == 0  # approach
        # plans: the policy's chunks at the ticks the models ran, zeros before.
        ran = np.abs(ep.plans).sum(axis=(1, 2)) > 0
        assert not ran[0] and ran[-1]
        assert not np.allclose(ep.plans[ran], ep.actions[ran])
    assert _resume(smoke, tmp_path, "--relabelled", str(rel)) == 0
    man = json.loads((tmp_path / "water" / "manifest.json").read_text())
    assert man["dataset"]["relabelled"][0]["episodes"] == 2
    assert "--relabelled" in man["command"]
    new, old = _graph_sha(tmp_path / "water"), _graph_sha(smoke["out"])
    for g in ("audio_encoder", "world_model_field", "audio_decoder"):
        assert new[g] == old[g], g
    assert new["policy_field"] != old["policy_field"]


def test_the_frame_condition_modes_are_trained_exported_and_run_by_the_daemon(smoke, tmp_path):
    """The default, "hold": the world model's training condition is the executed velocity held
    on every token, and the graph's awm.frame_cond says so (the daemon reads it). --frame-cond
    plan gives graphs as before "hold" existed (no "mode"). A checkpoint of the other mode is
    refused; one that predates the setting counts as "plan"."""
    import subprocess

    with pytest.raises(ValueError, match="frame_cond: checkpoint 'hold', this run 'plan'"):
        _resume(smoke, tmp_path, "--frame-cond", "plan")
    ckpt = torch.load(smoke["checkpoint"], map_location="cpu", weights_only=False)
    del ckpt["train_config"]["frame_cond"]
    ckpt["source"] = "old.pt"
    with pytest.raises(ValueError, match="frame_cond: checkpoint 'plan', this run 'hold'"):
        water.check_resumable(ckpt, dataclasses.replace(water.PRESETS["smoke"], ae_pitch_weight=1.0,
                                                        seed=ckpt["train_config"]["seed"]))
    out = tmp_path / "plan"
    rc = train_water.main(["train", "--demos", str(smoke["demos"]), "--preset", "smoke", "--awm", str(AWM_BIN),
                           "--policy-episodes", "0", "--image-size", "32", "--tail-s", "0.25",
                           "--frame-cond", "plan", "--work", str(smoke["root"] / "work"), "--out", str(out)])
    assert rc == 0
    meta = lambda d: {p.key: p.value for p in onnx.load(d / "world_model_field.onnx").metadata_props}
    assert json.loads((out / "manifest.json").read_text())["frame_cond"] == "plan"
    assert "mode" not in json.loads(meta(out)["awm.frame_cond"]), "plan graphs stay as they were"
    assert json.loads((smoke["out"] / "manifest.json").read_text())["frame_cond"] == "hold"
    assert json.loads(meta(smoke["out"])["awm.frame_cond"])["mode"] == "hold"
    # The daemon loads both (the contract check reads the mode) and runs them closed loop.
    for bundle in (out, smoke["out"]):
        r = subprocess.run([str(AWM_BIN), "eval", "water", "--models", str(bundle), "--trials", "1",
                            "--seed", "300", "--time-limit", "2", "--engine", "tract", "--json"],
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["per_trial"][0]["model_ticks"] > 0


def test_binaries_are_built_from_this_checkout_before_use(tmp_path, monkeypatch):
    """Without an explicit path the training builds its binaries with cargo (a stale
    target/release/awm-water-demos once generated demonstrations of an older scene); an explicit
    path is used as it is; cargo failing is an error naming the command."""
    log = tmp_path / "cargo.log"
    fake = tmp_path / "cargo"
    fake.write_text(f"#!/bin/sh\necho \"$@\" >> {log}\nexit ${{FAKE_CARGO_RC:-0}}\n")
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", f"{tmp_path}:{os.environ['PATH']}")
    assert water.find_binary("awm-water-demos") == REPO / "target" / "release" / "awm-water-demos"
    assert water.find_binary("awm") == REPO / "target" / "release" / "awm"
    assert log.read_text().splitlines() == [
        "build --release --quiet -p awm-water --bin awm-water-demos",
        "build --release --quiet -p awm-tasks --bin awm",
    ]
    explicit = tmp_path / "my-demos"
    explicit.write_text("")
    assert water.find_binary("awm-water-demos", explicit) == explicit
    assert len(log.read_text().splitlines()) == 2, "an explicit binary is not rebuilt"
    with pytest.raises(FileNotFoundError, match="no such binary"):
        water.find_binary("awm", tmp_path / "missing")
    monkeypatch.setenv("FAKE_CARGO_RC", "3")
    with pytest.raises(RuntimeError, match=r"cargo build --release --quiet -p awm-tasks --bin awm.*failed \(3\)"):
        water.find_binary("awm")


def test_closed_loop_ticks_replay_in_python(tmp_path):
    """The daemon in closed loop computes what the Python reference computes from what it
    recorded: one virtual trial of the bundled lookahead policy through `awm eval water
    --relabel` (the daemon's streaming front end, camera preprocessing, frame condition and
    pipeline, on tract), with zero initial noise on both integrations so both sides are
    deterministic; then every tick with a full window again through `runtime.ort_tick` from the
    dataset's WAV (`awm fbank`, the bundle's calib), frames and previous chunks. Each chunk must
    match the one the daemon produced (`plans`)."""
    if not AWM_BIN.exists():
        pytest.skip(f"not built: {AWM_BIN}")
    bundle = REPO / "onnx" / "models" / "water"
    if not (bundle / "manifest.json").exists():
        pytest.skip("no trained water bundle")
    conf = (REPO / "daemon" / "config" / "awmd.toml").read_text()
    assert "\nseed = 0\n" in conf
    # A copy elsewhere resolves its relative paths against its own folder only (the daemon's
    # config rule): point the bundled file's WAV, models and calibration at the repository.
    conf = re.sub(r'^(\s*(?:wav|model_dir|calib|path)\s*=\s*")(?!/)', lambda m: m.group(1) + str(REPO) + "/",
                  conf, flags=re.M)
    cfg_file = tmp_path / "zero-noise.toml"
    cfg_file.write_text(conf.replace("\nseed = 0\n", '\nseed = 0\nworld_noise = "zero"\npolicy_noise = "zero"\n', 1))
    rdir = tmp_path / "relabel"
    water.run_tool([AWM_BIN, "eval", "water", "--trials", "1", "--seed", "10006", "--time-limit", "8",
                    "--jobs", "1", "--config", cfg_file, "--relabel", rdir])
    man = json.loads((bundle / "manifest.json").read_text())
    cfg = water.MODEL_CONFIGS[man["model_config"]]
    (ep,) = water.load_demos(rdir, bundle / "calib.toml", AWM_BIN, tmp_path / "features", cfg,
                             log=lambda *_: None, frame_cond=man["frame_cond"])
    (raw,) = list(water.wd.load_dataset(rdir))
    s = load_sessions(bundle)
    steps = (man["default_steps"]["world_model_field"], man["default_steps"]["policy_field"])
    z_wm = np.zeros((1, cfg.l_out, cfg.latent_channels), np.float32)
    z_p = np.zeros((1, cfg.horizon, cfg.action_dim), np.float32)
    compared, worst = 0, 0.0
    for i in range(ep.frames.shape[0]):
        if int(ep.n_avail[i]) < cfg.t_in:
            assert not raw.plans[i].any(), f"tick {i}: a chunk before the window was full"
            continue
        spec = ep.window(i, cfg.t_in)[None, None].astype(np.float32)
        image = water.preprocess_images(ep.frames[i][None], cfg).numpy()
        out = ort_tick(s, spec, image, ep.frame_cond[i][None], z_wm, z_p, *steps,
                       tool_position=ep.tool_pos[i][None])
        worst = max(worst, float(np.abs(out["actions"][0] - raw.plans[i]).max()))
        compared += 1
    assert compared > 100, compared
    assert np.abs(raw.plans).max() > 0.01, "the policy commanded something"
    assert worst < 1e-4, f"max |daemon − Python| over {compared} ticks: {worst:.2e}"


def test_smoke_bundles_read_the_tool_position(smoke):
    """--tool-position: both variants' policy_obs declare the contract's optional input, and
    its value reaches the conditioning (a millimetre of the press moves it)."""
    for folder in (smoke["out"], smoke["base"]):
        m = json.loads((folder / "manifest.json").read_text())
        d = m["dims"]
        validate_file(folder / "policy_obs.onnx")
        s = load_sessions(folder)
        assert wants_tool_position(s["policy_obs"]), folder
        shapes = {i.name: i.shape for i in s["policy_obs"].get_inputs()}
        assert shapes["tool_position"] == [1, 3]
        rng = np.random.default_rng(5)
        feeds = {"current_latents": rng.standard_normal((1, d["L_in"], d["C"])).astype(np.float32),
                 "future_latents": rng.standard_normal((1, d["L_out"], d["C"])).astype(np.float32),
                 "image_features": rng.standard_normal((1, d["D_img"])).astype(np.float32)}
        centre = json.loads((folder / "training.json").read_text())["tool_position"]["centre_m"]
        at = np.array([centre], np.float32)
        a = s["policy_obs"].run(None, {**feeds, "tool_position": at})[0]
        b = s["policy_obs"].run(None, {**feeds, "tool_position": at + np.float32([0.0, 0.0, 0.001])})[0]
        assert not np.allclose(a, b, atol=1e-7), folder
        with pytest.raises(ValueError, match="tool_position"):
            ort_tick(s, np.zeros((1, 1, d["T_in"], d["M"]), np.float32), np.zeros((1, 3, 224, 224), np.float32),
                     np.zeros((1, d["L_out"], d["C_f"]), np.float32), np.zeros((1, d["L_out"], d["C"]), np.float32),
                     np.zeros((1, d["H"], d["A"]), np.float32), 1, 1)


def test_tool_positions_are_the_newest_arm_state_before_each_tick():
    """`tool_positions`: tick i sees streamer cycle 2i - 1 (the cycles before the deadline run
    first in daemon/src/virtual_time.rs), tick 0 cycle 0; the module standardises by its baked centre;
    a policy_obs without the input refuses one."""
    import torch

    class Ep:
        n_ticks = 4
        cycle_pose = np.arange(8 * 7, dtype=np.float32).reshape(8, 7)

    got = water.tool_positions(Ep())
    assert np.array_equal(got, Ep.cycle_pose[[0, 1, 3, 5], :3])
    cfg = water.TINY
    obs = water.build_policy(cfg, 0, True, None, "chunk", tool_centre=[0.4, 0.0, 0.3])["policy_obs"].eval()
    assert obs.optional_inputs == ("tool_position",)
    e = obs.tool_embed
    p = torch.tensor([[0.42, 0.01, 0.29]])
    with torch.no_grad():
        want = e.mlp((p - torch.tensor([[0.4, 0.0, 0.3]])) / water.TOOL_POSITION_SCALE_M)
        assert torch.allclose(e(p), want, atol=1e-6)
    plain = water.build_policy(cfg, 0, True, None, "chunk")["policy_obs"]
    assert plain.optional_inputs == ()
    with pytest.raises(TypeError, match="tool_position"):
        plain(torch.zeros(1, cfg.l_in, cfg.latent_channels), torch.zeros(1, cfg.l_out, cfg.latent_channels),
              torch.zeros(1, cfg.image_features), torch.zeros(1, 3))
