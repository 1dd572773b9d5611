"""Policy ensembles from exported bundles, at the ONNX level (no PyTorch, no retraining).

K water bundles that share their audio graphs (the same autoencoder and world model, e.g. the
members written by ``train_water.py train --policy-members K --members-out DIR``, or separate
``--resume`` runs with other ``--policy-train-seed``) become one bundle of the same contract:

* ``image_encoder``: the K encoders side by side, ``features`` [1, K·D_img] (member k in slice k);
* ``policy_obs``: member k reads the shared latents (and tool position) and its slice of the
  features, and writes its slice of ``obs_cond`` [1, K·D_obs];
* ``policy_field``: member k's field on its slice of ``obs_cond``; the velocity is the members'
  ``mean``, or their element-wise ``median`` (K odd), so where most members say "retract" the
  chunk retracts at full strength instead of at the average of "hold" and "retract".

For the chunk parametrisation (``water.ChunkPolicyField``) every member's velocity is
``(a_k − x) / (1 − t)`` at the same ``x`` and ``t``, so the mean (median) of the velocities is
the flow through the mean (median) of the members' predicted chunks.

The audio graphs are the members' own (checked equal, metadata aside); every graph's ``awm.dims``
gets the ensemble's widths (the daemon requires all six to agree), and the policy graphs carry
``awm.policy_members`` and ``awm.policy_combine``.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from .contract import load_contract, validate_model
from .onnx_export import sha256_bytes

COMBINES = ("mean", "median")
AUDIO_GRAPHS = ("audio_encoder", "world_model_field", "audio_decoder")
# The input of each policy graph that is split between the members, and the output that is
# concatenated (None: combined by `combine`).
WIDE_INPUT = {"image_encoder": None, "policy_obs": "image_features", "policy_field": "obs_cond"}
WIDE_OUTPUT = {"image_encoder": "features", "policy_obs": "obs_cond", "policy_field": None}


class EnsembleError(ValueError):
    """Members that cannot form one ensemble (names the bundle and what differs)."""


def _meta(model: onnx.ModelProto) -> dict[str, str]:
    return {p.key: p.value for p in model.metadata_props}


def _set_meta(model: onnx.ModelProto, meta: dict[str, str]) -> None:
    del model.metadata_props[:]
    for k, v in meta.items():
        p = model.metadata_props.add()
        p.key, p.value = k, v


def _without_meta(model: onnx.ModelProto) -> bytes:
    m = onnx.ModelProto()
    m.CopyFrom(model)
    del m.metadata_props[:]
    return m.SerializeToString()


def _widen_meta(meta: dict[str, str], k: int) -> dict[str, str]:
    out = dict(meta)
    dims = json.loads(meta["awm.dims"])
    dims["D_img"], dims["D_obs"] = dims["D_img"] * k, dims["D_obs"] * k
    out["awm.dims"] = json.dumps(dims, sort_keys=True)
    if "awm.config" in meta:
        cfg = json.loads(meta["awm.config"])
        if "image_features" in cfg and "obs_cond" in cfg:
            cfg["image_features"], cfg["obs_cond"] = cfg["image_features"] * k, cfg["obs_cond"] * k
            out["awm.config"] = json.dumps(cfg, sort_keys=True)
    return out


def _median_nodes(names: list[str], out: str, tag: str) -> list[onnx.NodeProto]:
    """Element-wise median of an odd number of tensors: a bubble-sort network of Min/Max."""
    nodes, cur = [], list(names)
    n = len(cur)
    for i in range(n):
        for j in range(n - 1 - i):
            lo, hi = f"{tag}_lo_{i}_{j}", f"{tag}_hi_{i}_{j}"
            nodes.append(helper.make_node("Min", [cur[j], cur[j + 1]], [lo], name=lo))
            nodes.append(helper.make_node("Max", [cur[j], cur[j + 1]], [hi], name=hi))
            cur[j], cur[j + 1] = lo, hi
    nodes.append(helper.make_node("Identity", [cur[n // 2]], [out], name=f"{tag}_median"))
    return nodes


def _mean_nodes(names: list[str], out: str, tag: str) -> tuple[list[onnx.NodeProto], list[TensorProto]]:
    nodes, acc = [], names[0]
    for i, n in enumerate(names[1:]):
        s = f"{tag}_sum_{i}"
        nodes.append(helper.make_node("Add", [acc, n], [s], name=s))
        acc = s
    scale = numpy_helper.from_array(np.array(1.0 / len(names), np.float32), f"{tag}_inv_k")
    nodes.append(helper.make_node("Mul", [acc, scale.name], [out], name=f"{tag}_mean"))
    return nodes, [scale]


def compose_policy_graph(graph: str, members: list[onnx.ModelProto], combine: str) -> onnx.ModelProto:
    """One policy graph of the ensemble from the members' (same graph, same inputs)."""
    if graph not in WIDE_INPUT:
        raise EnsembleError(f"{graph}: not a policy graph ({', '.join(WIDE_INPUT)})")
    k = len(members)
    base = members[0].graph
    names = [i.name for i in base.input]
    for j, m in enumerate(members[1:], 1):
        if [i.name for i in m.graph.input] != names:
            raise EnsembleError(f"{graph}: member {j} has inputs {[i.name for i in m.graph.input]}, "
                                f"member 0 {names}")
    out_name = base.output[0].name
    nodes: list[onnx.NodeProto] = []
    inits: list[TensorProto] = []
    for j, m in enumerate(members):
        p = onnx.compose.add_prefix(m, prefix=f"m{j}_")
        nodes.extend(p.graph.node)
        inits.extend(p.graph.initializer)
    pre: list[onnx.NodeProto] = []  # inputs -> members' inputs
    post: list[onnx.NodeProto] = []  # members' outputs -> output
    wide = WIDE_INPUT[graph]
    inputs = []
    for i in base.input:
        vi = onnx.ValueInfoProto()
        vi.CopyFrom(i)
        if i.name == wide:
            d = vi.type.tensor_type.shape.dim[-1]
            width = d.dim_value
            d.dim_value = width * k
            sizes = numpy_helper.from_array(np.full(k, width, np.int64), f"ens_{wide}_split")
            inits.append(sizes)
            pre.append(helper.make_node("Split", [wide, sizes.name], [f"m{j}_{wide}" for j in range(k)],
                                         axis=-1, name=f"ens_split_{wide}"))
        else:
            for j in range(k):
                pre.append(helper.make_node("Identity", [i.name], [f"m{j}_{i.name}"], name=f"ens_in_{j}_{i.name}"))
        inputs.append(vi)
    output = onnx.ValueInfoProto()
    output.CopyFrom(base.output[0])
    member_outs = [f"m{j}_{out_name}" for j in range(k)]
    if WIDE_OUTPUT[graph] is not None:
        output.type.tensor_type.shape.dim[-1].dim_value *= k
        post.append(helper.make_node("Concat", member_outs, [out_name], axis=-1, name=f"ens_concat_{out_name}"))
    elif combine == "mean":
        n, c = _mean_nodes(member_outs, out_name, "ens")
        post.extend(n)
        inits.extend(c)
    elif combine == "median":
        if k % 2 == 0:
            raise EnsembleError(f"median of {k} members: give an odd number")
        post.extend(_median_nodes(member_outs, out_name, "ens"))
    else:
        raise EnsembleError(f"combine {combine!r}: one of {', '.join(COMBINES)}")
    g = helper.make_graph(pre + nodes + post, f"{graph}_ensemble{k}", inputs, [output], inits)
    model = helper.make_model(g, opset_imports=list(members[0].opset_import), producer_name="awm ensemble")
    model.ir_version = members[0].ir_version
    meta = _widen_meta(_meta(members[0]), k)
    meta["awm.policy_members"] = str(k)
    meta["awm.policy_combine"] = combine
    _set_meta(model, meta)
    return model


def build_ensemble(member_dirs: list[Path], out_dir: Path, combine: str = "mean",
                   command: str | None = None) -> dict:
    """Writes the ensemble bundle of the member bundles to ``out_dir``; returns its manifest."""
    if len(member_dirs) < 2:
        raise EnsembleError("an ensemble needs at least two member bundles")
    if combine not in COMBINES:
        raise EnsembleError(f"combine {combine!r}: one of {', '.join(COMBINES)}")
    contract = load_contract()
    manifests = []
    for d in member_dirs:
        f = Path(d) / "manifest.json"
        if not f.is_file():
            raise EnsembleError(f"{d}: no manifest.json (not a bundle)")
        manifests.append(json.loads(f.read_text()))
    k = len(member_dirs)
    for d, man in zip(member_dirs[1:], manifests[1:]):
        for key in ("variant", "model_config", "dims", "frame_cond", "contract_version"):
            if man.get(key) != manifests[0].get(key):
                raise EnsembleError(f"{d}: {key} {man.get(key)!r}, {member_dirs[0]} has {manifests[0].get(key)!r}")
    calib0 = (Path(member_dirs[0]) / "calib.toml").read_bytes()
    for d in member_dirs[1:]:
        if (Path(d) / "calib.toml").read_bytes() != calib0:
            raise EnsembleError(f"{d}: calib.toml differs from {member_dirs[0]}'s")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    graphs = {}
    for graph in contract["profiles"]["water"]:
        models = [onnx.load(Path(d) / m["graphs"][graph]["file"]) for d, m in zip(member_dirs, manifests)]
        if graph in AUDIO_GRAPHS:
            ref = _without_meta(models[0])
            for d, m in zip(member_dirs[1:], models[1:]):
                if _without_meta(m) != ref:
                    raise EnsembleError(f"{d}: {graph} differs from {member_dirs[0]}'s (members must share "
                                        "the autoencoder and the world model)")
            model = models[0]
            _set_meta(model, _widen_meta(_meta(model), k))
        else:
            model = compose_policy_graph(graph, models, combine)
        onnx.checker.check_model(model)
        onnx.shape_inference.infer_shapes(model, check_type=True, strict_mode=True)
        validate_model(model, graph, contract)
        data = model.SerializeToString()
        fname = f"{graph}.onnx"
        (out_dir / fname).write_bytes(data)
        graphs[graph] = {"file": fname, "sha256": sha256_bytes(data), "bytes": len(data),
                         "params": sum(int(np.prod(t.dims)) for t in model.graph.initializer),
                         "contract_version": contract["contract_version"], "trained": True,
                         "opset": model.opset_import[0].version,
                         "ops": sorted({n.op_type for n in model.graph.node})}
    shutil.copyfile(Path(member_dirs[0]) / "calib.toml", out_dir / "calib.toml")
    m0 = manifests[0]
    dims = dict(m0["dims"], D_img=m0["dims"]["D_img"] * k, D_obs=m0["dims"]["D_obs"] * k)
    manifest = {key: m0[key] for key in ("contract_version", "model_config", "variant", "trained", "seed",
                                          "default_steps", "frame_cond", "dataset", "camera") if key in m0}
    manifest.update({
        "dims": dims,
        "policy_members": k,
        "policy_combine": combine,
        "members": [{"bundle": str(d), "command": m.get("command"),
                     "policy_field_sha256": m["graphs"]["policy_field"]["sha256"]}
                    for d, m in zip(member_dirs, manifests)],
        "command": command,
        "calib": dict(m0.get("calib", {}), sha256=sha256_bytes((out_dir / "calib.toml").read_bytes())),
        "notes": f"An ensemble of {k} policies ({combine} of their vector fields; onnx/python/awm_models/ensemble.py). "
                 + (m0.get("notes") or ""),
        "graphs": graphs,
    })
    manifest["total_bytes"] = sum(g["bytes"] for g in graphs.values())
    (out_dir / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest
