"""The fault-injected graphs of fault_models.py keep the contract and misbehave as documented:
--slow leaves every output bit unchanged (it only adds work), --nan makes every output NaN."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import numpy_helper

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
    # The extra products survive an optimiser: ONNX Runtime's full graph optimisation keeps them
    # (an identity factor or a multiply-by-zero could be simplified away, and the graph would not
    # be slow; tract's counterpart is the HIL test tests/tests/hil.rs, which counts overruns).
    def products(path: Path) -> int:
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.optimized_model_filepath = str(path.with_suffix(".opt.onnx"))
        ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        opt = onnx.load(so.optimized_model_filepath)
        return sum(n.name.startswith("fault__mm") for n in opt.graph.node)

    assert products(tmp_path / "policy_field.onnx") == 2
    q = numpy_helper.to_array(next(i for i in onnx.load(str(tmp_path / "policy_field.onnx")).graph.initializer
                                   if i.name == "fault__q"))
    assert not np.allclose(q, np.eye(64)) and np.allclose(q @ q.T, np.eye(64), atol=1e-5)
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
