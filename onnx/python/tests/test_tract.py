"""The bundled graphs run in tract 0.23 (the Rust runtime's pure-Rust engine) and match the
PyTorch fixtures."""

from pathlib import Path

import numpy as np
import pytest

from awm_models.contract import inputs_of, load_contract, profile_graphs

tract = pytest.importorskip("tract")

BUNDLE = Path(__file__).resolve().parents[2] / "models" / "realtime"


@pytest.mark.parametrize("graph", profile_graphs("water"))
def test_tract_matches_fixtures(graph):
    spec = load_contract()["graphs"][graph]
    fix = BUNDLE / "parity"
    ins = [np.load(fix / f"{graph}.{s['name']}.in.npy") for s in inputs_of(spec)]
    want = np.load(fix / f"{graph}.{spec['outputs'][0]['name']}.out.npy")
    model = tract.onnx().load(str(BUNDLE / f"{graph}.onnx")).into_model().into_runnable()
    got = model.run(ins)[0].to_numpy()
    assert got.shape == want.shape
    assert float(np.max(np.abs(got - want))) <= 1e-4
