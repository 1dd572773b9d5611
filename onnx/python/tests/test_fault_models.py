"""The fault-injected graphs of fault_models.py keep the contract and misbehave as documented:
--slow leaves every output bit unchanged (it only adds work), --nan makes every output NaN."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort

import fault_models
from awm_models.contract import validate_file

BUNDLED = Path(__file__).resolve().parents[2] / "models" / "realtime"


def _feeds(sess: ort.InferenceSession, rng: np.random.Generator) -> dict:
    return {i.name: rng.standard_normal([d if isinstance(d, int) else 1 for d in i.shape]).astype(np.float32)
            for i in sess.get_inputs()}


def _run(path: Path, feeds: dict) -> np.ndarray:
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, feeds)[0]


def test_slow_graph_keeps_contract_and_values(tmp_path):
    assert fault_models.main([str(BUNDLED), str(tmp_path), "--slow", "policy_field", "--matmuls", "2",
                              "--size", "64"]) == 0
    validate_file(tmp_path / "policy_field.onnx", "policy_field")
    base = ort.InferenceSession(str(BUNDLED / "policy_field.onnx"), providers=["CPUExecutionProvider"])
    feeds = _feeds(base, np.random.default_rng(0))
    assert np.array_equal(_run(BUNDLED / "policy_field.onnx", feeds), _run(tmp_path / "policy_field.onnx", feeds))
    # The other graphs are plain copies.
    assert (tmp_path / "audio_encoder.onnx").read_bytes() == (BUNDLED / "audio_encoder.onnx").read_bytes()


def test_nan_graph_keeps_contract_and_outputs_nan(tmp_path):
    assert fault_models.main([str(BUNDLED), str(tmp_path), "--nan", "policy_field"]) == 0
    validate_file(tmp_path / "policy_field.onnx", "policy_field")
    base = ort.InferenceSession(str(BUNDLED / "policy_field.onnx"), providers=["CPUExecutionProvider"])
    out = _run(tmp_path / "policy_field.onnx", _feeds(base, np.random.default_rng(1)))
    assert np.isnan(out).all()


def test_unknown_graph_is_an_error(tmp_path, capsys):
    assert fault_models.main([str(BUNDLED), str(tmp_path), "--nan", "no_such_graph"]) == 1
    assert "no graph 'no_such_graph'" in capsys.readouterr().err
