import copy
import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from awm_models import REALTIME, build
from awm_models.contract import ContractError, load_contract, validate_file, validate_model
from awm_models.onnx_export import export_all, export_graph, sha256_bytes

BUNDLE = Path(__file__).resolve().parents[2] / "models" / "realtime"
FORBIDDEN_OPS = {"Shape", "Expand", "Where", "If", "Loop", "ConstantOfShape", "NonZero", "Scan"}


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("realtime")
    return out, export_all(REALTIME, out, seed=0)


def test_export_validates_against_contract(exported):
    out, manifest = exported
    contract = load_contract()
    assert set(manifest["graphs"]) == set(contract["profiles"]["water"])
    for graph, g in manifest["graphs"].items():
        dims = validate_file(out / g["file"], graph)
        assert dims == REALTIME.dims()
        m = onnx.load(str(out / g["file"]))
        assert m.opset_import[0].version == 17
        meta = {p.key: p.value for p in m.metadata_props}
        assert meta["awm.trained"] == "false" and meta["awm.model_config"] == "realtime"
        ops = {n.op_type for n in m.graph.node}
        assert not ops & FORBIDDEN_OPS, (graph, ops & FORBIDDEN_OPS)
    meta = {p.key: p.value for p in onnx.load(str(out / "audio_encoder.onnx")).metadata_props}
    assert json.loads(meta["awm.fbank"])["frame_length"] == 1102
    assert meta["awm.normalisation"] == "min_max_[-1,1]"


def test_export_is_deterministic(exported, tmp_path):
    out, manifest = exported
    again = export_all(REALTIME, tmp_path, seed=0)
    for graph in manifest["graphs"]:
        assert again["graphs"][graph]["sha256"] == manifest["graphs"][graph]["sha256"], graph


def _tensors(model: onnx.ModelProto) -> dict:
    """Every initializer and Constant-node tensor of a graph, by name."""
    out = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    for n in model.graph.node:
        for a in n.attribute:
            if n.op_type == "Constant" and a.type == onnx.AttributeProto.TENSOR:
                out[n.output[0]] = numpy_helper.to_array(a.t)
    return out


def _same_but_rounding(fresh: Path, committed: Path) -> str | None:
    """None if the two graphs have the same nodes and tensors up to float32 rounding (1e-6
    relative): torch's vectorised exp/sin differ in the last bit between CPU generations, so a
    folded constant (the time embedding's frequencies) may differ by an ulp from machine to
    machine. Otherwise what differs."""
    a, b = onnx.load(str(fresh)), onnx.load(str(committed))
    strip = [(n.op_type, list(n.input), list(n.output)) for n in a.graph.node]
    if strip != [(n.op_type, list(n.input), list(n.output)) for n in b.graph.node]:
        return "the nodes differ"
    if a.metadata_props != b.metadata_props:
        return "the metadata differs"
    ta, tb = _tensors(a), _tensors(b)
    if set(ta) != set(tb):
        return f"tensors differ: {sorted(set(ta) ^ set(tb))[:5]}"
    for k, v in ta.items():
        if v.shape != tb[k].shape or v.dtype != tb[k].dtype:
            return f"{k}: shape or dtype differs"
        if v.dtype.kind == "f":
            if not np.allclose(v, tb[k], rtol=1e-6, atol=1e-12):
                return f"{k}: values differ beyond rounding"
        elif not np.array_equal(v, tb[k]):
            return f"{k}: values differ"
    return None


def test_bundle_is_current(exported):
    """The committed bundle equals a fresh export (re-run export.py and parity.py --write if not):
    byte for byte on the machine that exported it, up to float32 rounding of folded constants
    on another CPU."""
    out, manifest = exported
    bundled = json.loads((BUNDLE / "manifest.json").read_text())
    assert bundled["command"] == (".venv/bin/python onnx/python/export.py --config realtime "
                                  "--out onnx/models/realtime --seed 0")
    total = 0
    for graph, g in bundled["graphs"].items():
        data = (BUNDLE / g["file"]).read_bytes()
        total += len(data)
        assert sha256_bytes(data) == g["sha256"], f"{graph}: file differs from manifest"
        if g["sha256"] != manifest["graphs"][graph]["sha256"]:
            why = _same_but_rounding(out / g["file"], BUNDLE / g["file"])
            assert why is None, f"{graph}: bundle is stale ({why})"
        assert g["trained"] is False and g["contract_version"] == 1
    assert total <= 20 * 1024 * 1024


def test_validation_rejects_mismatches():
    model = export_graph(build(REALTIME)["policy_field"], REALTIME, "policy_field", 0)
    validate_model(model, "policy_field")

    bad = copy.deepcopy(model)
    bad.graph.input[0].name = "obs"
    with pytest.raises(ContractError, match="inputs"):
        validate_model(bad, "policy_field")

    bad = copy.deepcopy(model)
    for p in bad.metadata_props:
        if p.key == "awm.dims":
            p.value = json.dumps({**REALTIME.dims(), "H": 8})
    with pytest.raises(ContractError, match="shape"):
        validate_model(bad, "policy_field")

    bad = copy.deepcopy(model)
    keep = [p for p in bad.metadata_props if p.key != "awm.action_units"]
    del bad.metadata_props[:]
    bad.metadata_props.extend(keep)
    with pytest.raises(ContractError, match="awm.action_units"):
        validate_model(bad, "policy_field")

    with pytest.raises(ContractError, match="awm.graph"):
        validate_model(model, "world_model_field")
