"""Export of the six graphs of a configuration to ONNX with the contract's names, static shapes
(batch 1), float32, opset 17 and the awm.* metadata."""

from __future__ import annotations

import hashlib
import io
import json
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch

from .config import ModelConfig
from .contract import inputs_of, load_contract, module_inputs, resolve_shape, validate_model
from .models import build, param_count

OPSET = 17

FBANK = {"sample_rate": 44100, "frame_length": 1102, "frame_shift": 441, "n_mels": 128,
         "low_freq": 20.0, "high_freq": 0.0, "preemphasis": 0.97, "remove_dc_offset": True}
NORMALISATION = "min_max_[-1,1]"


def frame_cond_doc(cfg: ModelConfig) -> dict:
    return {
        "meaning": "planned end-effector velocity (vx, vy, vz, wx, wy, wz) of the latest action chunk, "
                   "resampled onto the future latent tokens; zeros where unknown",
        "units": "m/s,rad/s",
        "frame": "tool",
        "token_period_s": cfg.frames_per_latent * FBANK["frame_shift"] / FBANK["sample_rate"],
    }


def graph_metadata(cfg: ModelConfig, graph: str, seed: int) -> dict[str, str]:
    contract = load_contract()
    meta = {
        "awm.contract_version": str(contract["contract_version"]),
        "awm.graph": graph,
        "awm.model_config": cfg.name,
        "awm.trained": "false",
        "awm.dims": json.dumps(cfg.dims(), sort_keys=True),
        "awm.seed": str(seed),
        "awm.frames_per_latent": str(cfg.frames_per_latent),
        "awm.config": cfg.to_json(),
    }
    if graph in ("audio_encoder", "audio_decoder"):
        meta["awm.fbank"] = json.dumps(FBANK)
        meta["awm.normalisation"] = NORMALISATION
    if graph == "world_model_field":
        meta["awm.default_steps"] = str(cfg.world_model_steps)
        meta["awm.frame_cond"] = json.dumps(frame_cond_doc(cfg))
    if graph == "image_encoder":
        meta["awm.image_norm"] = json.dumps({"mean": list(cfg.image_mean), "std": list(cfg.image_std)})
    if graph in ("policy_obs", "policy_field"):
        meta["awm.action_frame"] = "tool"
        meta["awm.action_units"] = "m/s,rad/s"
    if graph == "policy_field":
        meta["awm.default_steps"] = str(cfg.policy_steps)
    return meta


def example_inputs(cfg: ModelConfig, graph: str, seed: int = 0, optional=()) -> dict[str, np.ndarray]:
    """Seeded, plausibly ranged float32 inputs for a graph (C order), keyed by contract name: the
    required inputs and the optional ones named in ``optional``."""
    contract = load_contract()
    dims = cfg.dims()
    rng = np.random.default_rng(seed * 7919 + list(contract["graphs"]).index(graph))
    out: dict[str, np.ndarray] = {}
    for spec in inputs_of(contract["graphs"][graph], optional):
        shape = resolve_shape(spec["shape"], dims)
        name = spec["name"]
        if name == "spec":
            a = rng.uniform(-1.0, 1.0, shape)
        elif name == "image":
            mean = np.array(cfg.image_mean).reshape(1, 3, 1, 1)
            std = np.array(cfg.image_std).reshape(1, 3, 1, 1)
            a = (rng.integers(0, 256, shape) / 255.0 - mean) / std
        elif name == "t":
            a = rng.uniform(0.0, 1.0, shape)
        elif name == "frame_cond":
            a = rng.uniform(-0.1, 0.1, shape)
        elif name == "tool_position":  # near the water scene's press point, m
            a = np.array([[0.45, 0.0, 0.3]]) + rng.uniform(-0.05, 0.05, shape)
        else:
            a = rng.standard_normal(shape)
        out[name] = np.ascontiguousarray(a, dtype=np.float32)
    return out


def trace(module: torch.nn.Module, args: tuple, graph: str, contract: dict) -> onnx.ModelProto:
    """``torch.onnx.export`` of ``module`` on ``args`` with the contract's tensor names for ``graph``
    (the module's own optional inputs included; opset 17, constants folded)."""
    spec = contract["graphs"][graph]
    buf = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module, args, buf, dynamo=False, opset_version=OPSET,
            input_names=[s["name"] for s in module_inputs(spec, module)],
            output_names=[s["name"] for s in spec["outputs"]],
            do_constant_folding=True, export_params=True,
        )
    return onnx.load_from_string(buf.getvalue())


def seal(model: onnx.ModelProto, graph: str, dims: dict, metadata: dict[str, str], producer: str,
         contract: dict) -> onnx.ModelProto:
    """Declares the contract's static output shapes (the exporter leaves some symbolic after a
    Slice), lets strict ONNX shape inference confirm them, writes the producer and the metadata,
    and checks the result with onnx's checker and ``validate_model``."""
    for out, s in zip(model.graph.output, contract["graphs"][graph]["outputs"]):
        del out.type.tensor_type.shape.dim[:]
        for d in resolve_shape(s["shape"], dims):
            out.type.tensor_type.shape.dim.add().dim_value = d
    del model.graph.value_info[:]
    onnx.shape_inference.infer_shapes(model, check_type=True, strict_mode=True)
    model.doc_string = ""
    model.producer_name = producer
    model.producer_version = f"torch {torch.__version__.split('+')[0]}"
    del model.metadata_props[:]
    for k, v in metadata.items():
        p = model.metadata_props.add()
        p.key, p.value = k, v
    onnx.checker.check_model(model)
    validate_model(model, graph, contract)
    return model


def export_graph(module: torch.nn.Module, cfg: ModelConfig, graph: str, seed: int) -> onnx.ModelProto:
    contract = load_contract()
    spec = contract["graphs"][graph]
    ins = example_inputs(cfg, graph, seed, getattr(module, "optional_inputs", ()))
    args = tuple(torch.from_numpy(ins[s["name"]]) for s in module_inputs(spec, module))
    model = trace(module, args, graph, contract)
    return seal(model, graph, cfg.dims(), graph_metadata(cfg, graph, seed),
                "awm onnx/python/export.py", contract)


def sha256_bytes(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def export_all(cfg: ModelConfig, out_dir: Path, seed: int, command: str | None = None) -> dict:
    """Writes <graph>.onnx for the six graphs and manifest.json; returns the manifest."""
    out_dir.mkdir(parents=True, exist_ok=True)
    contract = load_contract()
    modules = build(cfg, seed)
    graphs = {}
    for graph in contract["profiles"]["water"]:
        model = export_graph(modules[graph], cfg, graph, seed)
        data = model.SerializeToString()
        fname = f"{graph}.onnx"
        (out_dir / fname).write_bytes(data)
        graphs[graph] = {
            "file": fname,
            "sha256": sha256_bytes(data),
            "bytes": len(data),
            "params": param_count(modules[graph]),
            "contract_version": contract["contract_version"],
            "trained": False,
            "opset": OPSET,
            "ops": sorted({n.op_type for n in model.graph.node}),
        }
    manifest = {
        "contract_version": contract["contract_version"],
        "model_config": cfg.name,
        "trained": False,
        "seed": seed,
        "dims": cfg.dims(),
        "default_steps": {"world_model_field": cfg.world_model_steps, "policy_field": cfg.policy_steps},
        "command": command,
        "torch": torch.__version__.split("+")[0],
        "onnx": onnx.__version__,
        "graphs": graphs,
    }
    (out_dir / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest
