import copy
import json
from pathlib import Path

import onnx
import pytest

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
    assert set(manifest["graphs"]) == set(contract["graphs"])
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


def test_bundle_is_current(exported):
    """The committed bundle equals a fresh export (re-run export.py and parity.py --write if not)."""
    _, manifest = exported
    bundled = json.loads((BUNDLE / "manifest.json").read_text())
    assert bundled["command"] == (".venv/bin/python onnx/python/export.py --config realtime "
                                  "--out onnx/models/realtime --seed 0")
    total = 0
    for graph, g in bundled["graphs"].items():
        data = (BUNDLE / g["file"]).read_bytes()
        total += len(data)
        assert sha256_bytes(data) == g["sha256"], f"{graph}: file differs from manifest"
        assert g["sha256"] == manifest["graphs"][graph]["sha256"], f"{graph}: bundle is stale"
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
