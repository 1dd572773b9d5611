import pytest
import torch

from awm_models import CONFIGS, PAPER, REALTIME, build, param_count
from awm_models.contract import inputs_of, load_contract, profile_graphs, resolve_shape
from awm_models.onnx_export import example_inputs


def _check_shapes(cfg, graphs):
    contract = load_contract()
    mods = build(cfg)
    dims = cfg.dims()
    for g in graphs:
        spec = contract["graphs"][g]
        ins = example_inputs(cfg, g)
        with torch.no_grad():
            y = mods[g](*(torch.from_numpy(ins[s["name"]]) for s in inputs_of(spec)))
        assert list(y.shape) == resolve_shape(spec["outputs"][0]["shape"], dims), g
        assert y.dtype == torch.float32
        assert torch.isfinite(y).all(), g


def test_realtime_shapes():
    _check_shapes(REALTIME, profile_graphs("water"))


def test_paper_shapes():
    # Forward of every paper graph at batch 1 (a second or two on CPU).
    _check_shapes(PAPER, profile_graphs("water"))


def test_dims():
    assert REALTIME.dims() == {"T_in": 128, "T_out": 256, "M": 128, "L_in": 16, "L_out": 32, "C": 16,
                               "C_f": 6, "D_img": 64, "D_obs": 64, "H": 16, "A": 6}
    contract = load_contract()
    used = {d for g in profile_graphs("water") for side in ("inputs", "outputs")
            for t in contract["graphs"][g][side] for d in t["shape"] if isinstance(d, str)}
    assert set(PAPER.dims()) == used
    assert PAPER.l_in == 16 and PAPER.l_out == 32


def test_param_counts():
    rt = {g: param_count(m) for g, m in build(REALTIME).items()}
    assert sum(rt.values()) < 2_000_000, rt  # bundled: ~0.9 M params, 3.9 MB
    paper = {g: param_count(m) for g, m in build(PAPER).items()}
    assert 80e6 < paper["audio_encoder"] < 90e6  # ViT-B-like (12 x 768)
    assert 30e6 < paper["world_model_field"] < 45e6  # 8 x 512 DiT with adaLN
    assert 10e6 < paper["image_encoder"] < 13e6  # ResNet-18-like


def test_build_is_seeded():
    a = build(REALTIME, seed=0)["policy_field"].state_dict()
    b = build(REALTIME, seed=0)["policy_field"].state_dict()
    c = build(REALTIME, seed=1)["policy_field"].state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_world_model_uses_context_and_frame_cond():
    f = build(REALTIME)["world_model_field"]
    ins = {k: torch.from_numpy(v) for k, v in example_inputs(REALTIME, "world_model_field").items()}
    with torch.no_grad():
        base = f(**ins)
        assert not torch.allclose(base, f(**{**ins, "context": ins["context"] + 1}))
        assert not torch.allclose(base, f(**{**ins, "frame_cond": ins["frame_cond"] + 1}))
        assert not torch.allclose(base, f(**{**ins, "t": ins["t"] * 0.5}))


def test_frame_cond_is_per_token():
    # Changing the condition of future token k only changes outputs through attention, but the
    # modulation is per token: token k's output must move the most.
    f = build(REALTIME)["world_model_field"]
    ins = {k: torch.from_numpy(v) for k, v in example_inputs(REALTIME, "world_model_field").items()}
    k = 7
    fc = ins["frame_cond"].clone()
    fc[0, k] += 1.0
    with torch.no_grad():
        d = (f(**{**ins, "frame_cond": fc}) - f(**ins)).abs().sum(-1)[0]
    assert int(d.argmax()) == k


def test_context_dropout_null_token():
    f = build(REALTIME)["world_model_field"]
    ins = {k: torch.from_numpy(v) for k, v in example_inputs(REALTIME, "world_model_field").items()}
    drop = torch.zeros(1)
    with torch.no_grad():
        a = f(**ins, context_keep=drop)
        b = f(**{**ins, "context": torch.randn_like(ins["context"])}, context_keep=drop)
        c = f(**ins, context_keep=torch.ones(1))
    assert torch.allclose(a, b)
    assert torch.allclose(c, f(**ins))


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_config_json(name):
    import json
    d = json.loads(CONFIGS[name].to_json())
    assert d["name"] == name
