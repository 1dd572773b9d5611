"""The paper-size configuration through the same command (issue 24): `train_water.py train
--model paper` on the CPU, one step of every stage on one tiny demonstration episode and a few of
its ticks, export of the lookahead bundle, contract validation and a tick through onnxruntime;
and `--device`: the CPU recorded, CUDA refused where torch has none."""

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

import train_water
from awm_models import PAPER, REALTIME, water
from awm_models.contract import load_contract, profile_graphs, validate_model
from awm_models.runtime import load_sessions, ort_tick
from awm_models.water.training import limit_ticks, resolve_device

REPO = Path(__file__).resolve().parents[3]
DEMOS_BIN = Path(os.environ.get("AWM_WATER_DEMOS", REPO / "target" / "debug" / "awm-water-demos"))
AWM_BIN = Path(os.environ.get("AWM_BIN", REPO / "target" / "debug" / "awm"))
GRAPHS = profile_graphs("water")
# The dims the contract fixes (onnx/contract.json's "dims" doc, onnx/CONTRACT.md): the same in
# every configuration the daemon runs.
FIXED_DIMS = {"T_in": 128, "T_out": 256, "M": 128, "L_in": 16, "L_out": 32, "C_f": 6, "H": 16, "A": 6}


def _binaries():
    missing = [str(p) for p in (DEMOS_BIN, AWM_BIN) if not p.exists()]
    if missing:
        pytest.skip(f"not built: {', '.join(missing)} — run `cargo build -p awm-tasks --bin awm "
                    f"-p awm-water --bin awm-water-demos` (or set AWM_WATER_DEMOS / AWM_BIN)")


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    # One episode of tiny frames; one step of each stage at batch 1-2 on 4 of its ticks: every
    # tick costs three ViT-B encoder passes and ten world-model passes on a CPU.
    _binaries()
    root = tmp_path_factory.mktemp("train-water-paper")
    demos = root / "demos"
    water.generate_demos(demos, episodes=1, seed=7, image_size=32, tail_s=0.25, binary=DEMOS_BIN)
    out = root / "paper"
    rc = train_water.main(["train", "--demos", str(demos), "--preset", "smoke", "--model", "paper",
                           "--device", "cpu", "--awm", str(AWM_BIN), "--policy-episodes", "0",
                           "--ae-steps", "1", "--wm-steps", "1", "--policy-steps", "1",
                           "--ae-batch", "1", "--wm-batch", "2", "--policy-batch", "2", "--max-ticks", "4",
                           "--work", str(root / "work"), "--out", str(out)])
    assert rc == 0
    return out


def test_paper_config_has_the_contract_dims():
    cfg = water.MODEL_CONFIGS["paper"]
    assert cfg.name == "paper" and cfg.adaln_zero_init
    # The trained configuration is the paper's but for the initialisation.
    assert dataclasses.replace(cfg, adaln_zero_init=False) == PAPER
    dims = cfg.dims()
    assert set(dims) <= set(load_contract()["dims"])
    assert {k: dims[k] for k in FIXED_DIMS} == FIXED_DIMS
    assert {k: REALTIME.dims()[k] for k in FIXED_DIMS} == FIXED_DIMS
    # What the paper size widens.
    assert (dims["C"], dims["D_img"], dims["D_obs"]) == (64, 512, 256)


def test_paper_trains_through_the_command_and_exports_a_valid_bundle(paper):
    manifest = json.loads((paper / "manifest.json").read_text())
    assert manifest["model_config"] == "paper" and manifest["variant"] == "lookahead" and manifest["trained"]
    assert manifest["dims"] == water.MODEL_CONFIGS["paper"].dims()
    assert manifest["default_steps"] == {"world_model_field": 10, "policy_field": 10}
    # The size limit of the committed bundles does not apply to the paper's (rc was 0).
    assert manifest["total_bytes"] > water.MAX_BUNDLE_BYTES
    for graph in GRAPHS:
        # validate_file's checks, on one load of each (large) graph.
        model = onnx.load(str(paper / manifest["graphs"][graph]["file"]))
        onnx.checker.check_model(model)
        assert validate_model(model, graph) == manifest["dims"], graph
        meta = {p.key: p.value for p in model.metadata_props}
        assert meta["awm.model_config"] == "paper" and meta["awm.trained"] == "true", graph
        assert json.loads(meta["awm.config"])["encoder"]["width"] == 768, graph
    assert manifest["graphs"]["audio_encoder"]["params"] > 80e6  # ViT-B
    # The reconstructed command line names the model; the CPU is the default, so no --device.
    cmd = manifest["command"]
    assert "train_water.py train" in cmd and "--model paper" in cmd and "--device" not in cmd
    assert "--max-ticks 4" in cmd and "--ae-batch 1" in cmd
    training = json.loads((paper / "training.json").read_text())
    assert training["device"] == "cpu"
    assert training["train_config"]["model"] == "paper" and training["train_config"]["max_ticks"] == 4
    assert training["command"] == cmd
    for stage in ("autoencoder", "world_model", "policy_lookahead"):
        assert training["stages"][stage]["steps"] == 1, stage
        assert manifest["training"][stage]["device"] == "cpu", stage
    assert training["stages"]["latents"]["ticks"] == 4


def test_paper_bundle_ticks_in_onnxruntime(paper):
    m = json.loads((paper / "manifest.json").read_text())
    d = m["dims"]
    rng = np.random.default_rng(0)
    s = load_sessions(paper)
    out = ort_tick(s, rng.uniform(-1, 1, (1, 1, d["T_in"], d["M"])).astype(np.float32),
                   rng.standard_normal((1, 3, 224, 224)).astype(np.float32),
                   np.zeros((1, d["L_out"], d["C_f"]), np.float32),
                   rng.standard_normal((1, d["L_out"], d["C"])).astype(np.float32),
                   rng.standard_normal((1, d["H"], d["A"])).astype(np.float32),
                   m["default_steps"]["world_model_field"], m["default_steps"]["policy_field"])
    assert out["current_latents"].shape == (1, 16, 64)
    assert out["future_latents"].shape == (1, 32, 64)
    assert out["predicted_spec"].shape == (1, 1, 256, 128)
    assert out["actions"].shape == (1, 16, 6)
    for k, v in out.items():
        assert np.isfinite(v).all(), k


def test_device_cuda_is_refused_without_cuda(tmp_path, capsys):
    if torch.cuda.is_available():
        pytest.skip("CUDA is available here: nothing to refuse")
    for dev in ("cuda", "cuda:0"):
        out = tmp_path / dev.replace(":", "-")
        rc = train_water.main(["train", "--demos", str(tmp_path / "no-demos"), "--model", "paper",
                               "--device", dev, "--out", str(out)])
        err = capsys.readouterr().err
        assert rc == 2, err
        assert f"--device {dev}" in err and "torch.cuda.is_available() is false" in err
        assert not out.exists()
    with pytest.raises(ValueError, match="is_available"):
        resolve_device("cuda")


def test_device_names_other_than_cpu_and_cuda_are_refused(tmp_path, capsys):
    for dev in ("gpu", "cuda:x", "cuda:", "cpu:0"):
        rc = train_water.main(["train", "--demos", str(tmp_path / "no-demos"), "--device", dev,
                               "--out", str(tmp_path / "o")])
        err = capsys.readouterr().err
        assert rc == 2, dev
        assert f"--device {dev}" in err and "cpu, cuda or cuda:N" in err, err
    assert resolve_device("cpu") == torch.device("cpu")


def test_bad_batch_and_max_ticks_are_refused(tmp_path, capsys):
    for flag, value, what in (("--ae-batch", "0", "ae_batch 0"), ("--max-ticks", "-1", "max_ticks -1")):
        rc = train_water.main(["train", "--demos", str(tmp_path / "no-demos"), flag, value,
                               "--out", str(tmp_path / "o")])
        assert rc == 2
        assert what in capsys.readouterr().err


def test_limit_ticks_keeps_evenly_spaced_ticks():
    index = [(0, i) for i in range(10)] + [(1, i) for i in range(5)]
    assert limit_ticks(index, 0) == index
    assert limit_ticks(index, 20) == index
    assert limit_ticks(index, 4) == [(0, 0), (0, 5), (0, 9), (1, 4)]
    assert limit_ticks(index, 1) == [(0, 0)]
