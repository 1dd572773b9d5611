"""Export of a trained water graph set as a bundle: the six graphs, calib.toml, training.json
and manifest.json."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import onnx
import torch
from torch import nn

from ..config import ModelConfig
from ..contract import load_contract, validate_model
from ..models import param_count
from ..onnx_export import OPSET, export_graph, sha256_bytes
from .models import ensemble_config, policy_members

MAX_BUNDLE_BYTES = 20 * 1024 * 1024
POLICY_GRAPHS = ("image_encoder", "policy_obs", "policy_field")


# --------------------------------------------------------------------------------------------------
# Export
# --------------------------------------------------------------------------------------------------
def export_bundle(modules: dict[str, nn.Module], cfg: ModelConfig, out_dir: Path, *, variant: str,
                  seed: int, command: str | None, dataset: dict, calib: Path, training: dict,
                  notes: str = "", cache: dict | None = None, frame_cond: str = "plan",
                  policy_cfg: ModelConfig | None = None) -> dict:
    """Writes the six graphs (awm.trained = "true"), calib.toml, training.json and manifest.json.
    ``cache`` (a dict kept across calls) reuses the export of a module already exported.
    ``policy_cfg``: the configuration `policy_obs` was built with where it differs from ``cfg``
    (`TrainConfig.policy_cfg`, `--policy-obs-depth`); that graph's awm.config records it."""
    out_dir.mkdir(parents=True, exist_ok=True)
    contract = load_contract()
    graphs = {}
    cache = {} if cache is None else cache
    # An ensemble's graphs are wider (D_img, D_obs); all six graphs carry the same awm.dims.
    members = policy_members(modules)
    cfg, pcfg = ensemble_config(cfg, members), ensemble_config(policy_cfg or cfg, members)
    for graph in contract["profiles"]["water"]:
        module = modules[graph].eval()
        key = (id(module), graph, variant if graph in POLICY_GRAPHS else None, members)
        if key in cache:
            data, entry = cache[key]
            (out_dir / entry["file"]).write_bytes(data)
            graphs[graph] = entry
            continue
        model = export_graph(module, pcfg if graph == "policy_obs" else cfg, graph, seed)
        meta = {p.key: p.value for p in model.metadata_props}
        meta["awm.trained"] = "true"
        if graph in POLICY_GRAPHS:  # the audio graphs stay byte-identical across variants
            meta["awm.variant"] = variant
            if members > 1:
                meta["awm.policy_members"] = str(members)
        meta["awm.dataset_seed"] = str(dataset.get("seed"))
        if graph == "world_model_field" and frame_cond != "plan":  # absent "mode" = "plan"
            doc = json.loads(meta["awm.frame_cond"])
            doc["mode"] = frame_cond
            doc["meaning"] = ("the end-effector velocity (vx, vy, vz, wx, wy, wz) the latest action chunk "
                              "commands now, the same on every future token (the robot keeps on); zeros "
                              "where unknown")
            meta["awm.frame_cond"] = json.dumps(doc)
        del model.metadata_props[:]
        for k, v in meta.items():
            p = model.metadata_props.add()
            p.key, p.value = k, v
        validate_model(model, graph, contract)
        data = model.SerializeToString()
        fname = f"{graph}.onnx"
        (out_dir / fname).write_bytes(data)
        graphs[graph] = {"file": fname, "sha256": sha256_bytes(data), "bytes": len(data),
                         "params": param_count(module), "contract_version": contract["contract_version"],
                         "trained": True, "opset": OPSET, "ops": sorted({n.op_type for n in model.graph.node})}
        cache[key] = (data, graphs[graph])
    shutil.copyfile(calib, out_dir / "calib.toml")
    (out_dir / "training.json").write_text(json.dumps(training, indent=1) + "\n")
    manifest = {
        "contract_version": contract["contract_version"],
        "model_config": cfg.name,
        "variant": variant,
        "trained": True,
        "seed": seed,
        "policy_members": members,
        "dims": cfg.dims(),
        "default_steps": {"world_model_field": cfg.world_model_steps, "policy_field": cfg.policy_steps},
        "frame_cond": frame_cond,
        "command": command,
        "dataset": dataset,
        "calib": {"file": "calib.toml", "sha256": sha256_bytes((out_dir / "calib.toml").read_bytes()),
                  "note": "the daemon must normalise with this file: awmd.toml [audio] calib = "
                          f"\"{out_dir.as_posix()}/calib.toml\""},
        "camera": {"frame_size": dataset.get("image_size"), "preprocess": "whole frame, bilinear "
                   "(half-pixel, no antialias) to 224x224, ImageNet mean/std, NCHW"},
        "notes": notes,
        "training": {k: {kk: vv for kk, vv in v.items() if kk != "curve"}
                     for k, v in training.get("stages", {}).items()},
        "torch": torch.__version__.split("+")[0],
        "onnx": onnx.__version__,
        "graphs": graphs,
    }
    total = sum(g["bytes"] for g in graphs.values())
    manifest["total_bytes"] = total
    (out_dir / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


LOOKAHEAD_NOTES = ("Trained on awm-water-demos expert demonstrations (onnx/python/README.md, "
                   "'Training on the water scene'). The policy reads current and predicted future "
                   "audio latents and the camera image.")
BASELINE_NOTES = ("No-lookahead baseline: the same graphs as ../water except policy_obs, whose "
                  "future_latents input is multiplied by zero (the predicted future cannot reach the "
                  "policy; the daemon runs the graph set unchanged). Policy trained like ../water's.")
PRESENT_NOTES = ("Repeat-the-present policy: the same graphs as ../water except policy_obs, which replaces "
                 "future_latents by the current latents repeated over the future's tokens (the input is "
                 "kept, multiplied by zero; the daemon runs the graph set unchanged). It sees only the "
                 "present, in the lookahead policy's architecture. Policy trained like ../water's.")
