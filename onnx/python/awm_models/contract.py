"""Reads onnx/contract.json and checks an exported ONNX graph against it (names, dtypes, shapes
resolved from ``awm.dims``, required metadata), the same checks the Rust runtime makes at load."""

from __future__ import annotations

import json
from pathlib import Path

import onnx

CONTRACT_PATH = Path(__file__).resolve().parents[2] / "contract.json"

_DTYPES = {"float32": onnx.TensorProto.FLOAT}


class ContractError(Exception):
    pass


def load_contract(path: Path | str = CONTRACT_PATH) -> dict:
    with open(path) as f:
        return json.load(f)


def resolve_shape(shape: list, dims: dict[str, int]) -> list[int]:
    out = []
    for d in shape:
        if isinstance(d, int):
            out.append(d)
        elif d in dims:
            out.append(int(dims[d]))
        else:
            raise ContractError(f"dimension {d!r} is not in awm.dims {sorted(dims)}")
    return out


def profile_graphs(profile: str, contract: dict | None = None) -> list[str]:
    """The graphs of a task profile ('water': the six audio graphs in tick order; 'piano')."""
    contract = contract or load_contract()
    return list(contract["profiles"][profile])


def inputs_of(spec: dict, optional=()) -> list[dict]:
    """A graph spec's inputs in contract order: every required one, and the optional ones named in
    ``optional`` (a module's ``optional_inputs``; a graph may declare any subset of them)."""
    return [s for s in spec["inputs"] if not s.get("optional") or s["name"] in optional]


def module_inputs(spec: dict, module) -> list[dict]:
    """The inputs ``module`` takes: the required ones and its ``optional_inputs``."""
    return inputs_of(spec, getattr(module, "optional_inputs", ()))


def graph_metadata_keys(contract: dict, graph: str) -> list[str]:
    return list(contract["metadata_required"]) + list(contract["graphs"][graph]["metadata"])


def _value_info_shape(vi: onnx.ValueInfoProto) -> tuple[int, list]:
    tt = vi.type.tensor_type
    shape = [d.dim_value if d.HasField("dim_value") else (d.dim_param or "?") for d in tt.shape.dim]
    return tt.elem_type, shape


def validate_model(model: onnx.ModelProto, graph: str, contract: dict | None = None) -> dict[str, int]:
    """Raises ContractError on the first mismatch; returns the graph's resolved dims."""
    contract = contract or load_contract()
    if graph not in contract["graphs"]:
        raise ContractError(f"{graph!r} is not a graph of the contract")
    spec = contract["graphs"][graph]
    meta = {p.key: p.value for p in model.metadata_props}
    for key in graph_metadata_keys(contract, graph):
        if key not in meta or meta[key] == "":
            raise ContractError(f"{graph}: metadata {key!r} missing")
    if meta["awm.contract_version"] != str(contract["contract_version"]):
        raise ContractError(f"{graph}: awm.contract_version {meta['awm.contract_version']!r} != "
                            f"{contract['contract_version']}")
    if meta["awm.graph"] != graph:
        raise ContractError(f"{graph}: awm.graph is {meta['awm.graph']!r}")
    if meta["awm.trained"] not in ("true", "false"):
        raise ContractError(f"{graph}: awm.trained is {meta['awm.trained']!r}")
    try:
        dims = json.loads(meta["awm.dims"])
    except json.JSONDecodeError as e:
        raise ContractError(f"{graph}: awm.dims is not JSON: {e}") from None
    unknown = set(dims) - set(contract["dims"])
    if unknown:
        raise ContractError(f"{graph}: awm.dims has dimensions the contract lacks: {sorted(unknown)}")
    if "awm.default_steps" in spec["metadata"]:
        if not meta["awm.default_steps"].isdigit() or int(meta["awm.default_steps"]) < 1:
            raise ContractError(f"{graph}: awm.default_steps {meta['awm.default_steps']!r}")
    for key in ("awm.fbank", "awm.image_norm"):
        if key in spec["metadata"]:
            json.loads(meta[key])

    initializers = {i.name for i in model.graph.initializer}
    real_inputs = [i for i in model.graph.input if i.name not in initializers]
    # Optional inputs (contract.json "optional": true) may be declared or not.
    declared = [i.name for i in real_inputs]
    for kind, want, have in (("input", inputs_of(spec, declared), real_inputs),
                             ("output", spec["outputs"], list(model.graph.output))):
        if [w["name"] for w in want] != [h.name for h in have]:
            raise ContractError(f"{graph}: {kind}s are {[h.name for h in have]}, "
                                f"contract says {[w['name'] for w in want]}")
        for w, h in zip(want, have):
            elem, shape = _value_info_shape(h)
            if elem != _DTYPES[w["dtype"]]:
                raise ContractError(f"{graph}: {kind} {w['name']} has elem type {elem}, want {w['dtype']}")
            expect = resolve_shape(w["shape"], dims)
            if shape != expect:
                raise ContractError(f"{graph}: {kind} {w['name']} has shape {shape}, want {expect}")
    return dims


def validate_file(path: Path | str, graph: str | None = None, contract: dict | None = None) -> dict[str, int]:
    model = onnx.load(str(path))
    meta = {p.key: p.value for p in model.metadata_props}
    graph = graph or meta.get("awm.graph")
    if graph is None:
        raise ContractError(f"{path}: no awm.graph metadata")
    onnx.checker.check_model(model)
    return validate_model(model, graph, contract)
