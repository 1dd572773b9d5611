import json
from pathlib import Path

import numpy as np
import pytest

import parity
from awm_models.contract import inputs_of, load_contract

BUNDLE = Path(__file__).resolve().parents[2] / "models" / "realtime"
FIX = BUNDLE / "parity"


@pytest.fixture(scope="module")
def diffs():
    return parity.run(BUNDLE, write=False, verbose=False)


def test_torch_vs_onnxruntime(diffs):
    assert len(diffs) == 6 + 6
    for k, v in diffs.items():
        assert v <= 1e-4, (k, v)


def test_fixtures_complete_and_small():
    contract = load_contract()
    meta = json.loads((FIX / "parity.json").read_text())
    files = set(meta["files"])
    for graph in contract["profiles"]["water"]:
        spec = contract["graphs"][graph]
        for s in inputs_of(spec):
            assert f"{graph}.{s['name']}.in.npy" in files
        for s in spec["outputs"]:
            assert f"{graph}.{s['name']}.out.npy" in files
    for name in ("spec", "image", "frame_cond", "noise_wm", "noise_policy"):
        assert f"tick.{name}.in.npy" in files
    for name in ("current_latents", "future_latents", "predicted_spec", "image_features", "obs_cond", "actions"):
        assert f"tick.{name}.out.npy" in files
    total = 0
    for f, shape in meta["files"].items():
        a = np.load(FIX / f)
        assert a.dtype == np.float32 and a.flags.c_contiguous and list(a.shape) == shape, f
        total += (FIX / f).stat().st_size
    assert total <= 3 * 1024 * 1024
    assert np.load(FIX / "tick.actions.out.npy").shape == (1, 16, 6)


def test_fixtures_are_current():
    """The committed fixtures equal what the code computes now (re-run parity.py --write if not)."""
    manifest = json.loads((BUNDLE / "manifest.json").read_text())
    cfg = parity.get_config(manifest["model_config"])
    for graph, ins, t_out, _ in parity.graph_parity(BUNDLE, cfg, manifest["seed"]):
        for name, a in {**{f"{k}.in": v for k, v in ins.items()},
                        **{f"{k}.out": v for k, v in t_out.items()}}.items():
            np.testing.assert_allclose(np.load(FIX / f"{graph}.{name}.npy"), a, atol=1e-5, err_msg=graph)
    ins, t, _ = parity.tick_parity(BUNDLE, cfg, manifest["seed"])
    for k, v in ins.items():
        np.testing.assert_array_equal(np.load(FIX / f"tick.{k}.in.npy"), v)
    for k, v in t.items():
        np.testing.assert_allclose(np.load(FIX / f"tick.{k}.out.npy"), v, atol=1e-5, err_msg=k)
