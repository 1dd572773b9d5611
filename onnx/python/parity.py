#!/usr/bin/env python3
"""Torch vs ONNX Runtime parity of the bundled graphs, and the parity fixtures of the Rust runtime.

    .venv/bin/python onnx/python/parity.py                # check (max |diff| <= 1e-4), exit 1 if not
    .venv/bin/python onnx/python/parity.py --write        # check, then (re)write the fixtures

For every graph, the seeded inputs of ``example_inputs`` are run through the PyTorch reference
module (rebuilt from the manifest's config and seed) and through onnxruntime on the bundled .onnx
file. Fixtures (float32, C order, .npy) go to <models>/parity/:

    <graph>.<input>.in.npy   <graph>.<output>.out.npy     one graph call, PyTorch outputs
    tick.<name>.in.npy       tick.<name>.out.npy          one whole control tick (default steps)
    parity.json              shapes, step counts, tolerances, the seed
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from awm_models.config import ModelConfig, get_config  # noqa: E402
from awm_models.contract import inputs_of, load_contract  # noqa: E402
from awm_models.integrate import tick  # noqa: E402
from awm_models.models import build  # noqa: E402
from awm_models.onnx_export import example_inputs  # noqa: E402
from awm_models.runtime import load_sessions, ort_tick  # noqa: E402

DEFAULT_MODELS = Path(__file__).resolve().parents[1] / "models" / "realtime"
TOLERANCE = 1e-4
TICK_SEED = 12345


def tick_inputs(cfg: ModelConfig, seed: int = TICK_SEED) -> dict[str, np.ndarray]:
    """Seeded inputs of the whole-tick fixture: spectrogram window, image, frame condition and the
    initial noise of both Euler integrations (x0 ~ N(0, I))."""
    rng = np.random.default_rng(seed)
    d = cfg.dims()
    # A spectrogram-like window: a rising tone over a noise floor, min-max normalised to [-1, 1].
    tt = np.arange(d["T_in"])[:, None]
    mm = np.arange(d["M"])[None, :]
    tone = np.exp(-0.5 * ((mm - (20 + 0.3 * tt)) / 3.0) ** 2)
    spec = 0.2 * rng.standard_normal((d["T_in"], d["M"])) + tone
    spec = 2 * (spec - spec.min()) / (spec.max() - spec.min()) - 1
    mean = np.array(cfg.image_mean).reshape(1, 3, 1, 1)
    std = np.array(cfg.image_std).reshape(1, 3, 1, 1)
    img = (rng.integers(0, 256, (1, 3, 224, 224)) / 255.0 - mean) / std
    f32 = lambda a: np.ascontiguousarray(a, dtype=np.float32)  # noqa: E731
    return {
        "spec": f32(spec[None, None]),
        "image": f32(img),
        "frame_cond": f32(rng.uniform(-0.05, 0.05, (1, d["L_out"], d["C_f"]))),
        "noise_wm": f32(rng.standard_normal((1, d["L_out"], d["C"]))),
        "noise_policy": f32(rng.standard_normal((1, d["H"], d["A"]))),
    }


def graph_parity(models_dir: Path, cfg: ModelConfig, seed: int):
    """Yields (graph, inputs, torch outputs, ort outputs)."""
    contract = load_contract()
    modules = build(cfg, seed)
    sessions = load_sessions(models_dir)
    for graph in contract["profiles"]["water"]:
        spec = contract["graphs"][graph]
        ins = example_inputs(cfg, graph, seed)
        with torch.no_grad():
            y = modules[graph](*(torch.from_numpy(ins[s["name"]]) for s in inputs_of(spec)))
        t_out = {spec["outputs"][0]["name"]: y.numpy()}
        o_out = dict(zip([s["name"] for s in spec["outputs"]], sessions[graph].run(None, ins)))
        yield graph, ins, t_out, o_out


def tick_parity(models_dir: Path, cfg: ModelConfig, seed: int):
    modules = build(cfg, seed)
    ins = tick_inputs(cfg)
    t = {k: v.numpy() for k, v in tick(modules, *(torch.from_numpy(ins[k]) for k in
                                                  ("spec", "image", "frame_cond", "noise_wm", "noise_policy")),
                                       cfg.world_model_steps, cfg.policy_steps).items()}
    o = ort_tick(load_sessions(models_dir), ins["spec"], ins["image"], ins["frame_cond"],
                 ins["noise_wm"], ins["noise_policy"], cfg.world_model_steps, cfg.policy_steps)
    return ins, t, o


def max_abs(a: np.ndarray, b: np.ndarray) -> float:
    assert a.shape == b.shape, (a.shape, b.shape)
    return float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64))))


def run(models_dir: Path = DEFAULT_MODELS, write: bool = False, verbose: bool = True) -> dict[str, float]:
    manifest = json.loads((models_dir / "manifest.json").read_text())
    cfg = get_config(manifest["model_config"])
    seed = int(manifest["seed"])
    fixtures: dict[str, np.ndarray] = {}
    diffs: dict[str, float] = {}
    for graph, ins, t_out, o_out in graph_parity(models_dir, cfg, seed):
        for name, a in ins.items():
            fixtures[f"{graph}.{name}.in"] = a
        for name, a in t_out.items():
            diffs[f"{graph}.{name}"] = max_abs(a, o_out[name])
            fixtures[f"{graph}.{name}.out"] = a
    ins, t, o = tick_parity(models_dir, cfg, seed)
    for name, a in ins.items():
        fixtures[f"tick.{name}.in"] = a
    for name, a in t.items():
        diffs[f"tick.{name}"] = max_abs(a, o[name])
        fixtures[f"tick.{name}.out"] = a
    if verbose:
        for k, v in diffs.items():
            print(f"{k:40s} max|torch - ort| = {v:.3e}")
    bad = {k: v for k, v in diffs.items() if not v <= TOLERANCE}
    if bad:
        raise AssertionError(f"parity over {TOLERANCE}: {bad}")
    if write:
        out = models_dir / "parity"
        out.mkdir(exist_ok=True)
        for old in out.glob("*.npy"):
            old.unlink()
        for k, a in fixtures.items():
            np.save(out / f"{k}.npy", np.ascontiguousarray(a, dtype=np.float32))
        meta = {
            "model_config": cfg.name,
            "seed": seed,
            "tick_seed": TICK_SEED,
            "tolerance_torch_vs_ort": TOLERANCE,
            "world_model_steps": cfg.world_model_steps,
            "policy_steps": cfg.policy_steps,
            "max_abs_torch_vs_ort": diffs,
            "files": {f"{k}.npy": list(a.shape) for k, a in sorted(fixtures.items())},
        }
        (out / "parity.json").write_text(json.dumps(meta, indent=2) + "\n")
        if verbose:
            total = sum((out / f"{k}.npy").stat().st_size for k in fixtures)
            print(f"wrote {len(fixtures)} fixtures ({total / 1e6:.2f} MB) to {out}")
    return diffs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", type=Path, default=DEFAULT_MODELS)
    ap.add_argument("--write", action="store_true", help="(re)write the fixtures under <models>/parity/")
    a = ap.parse_args(argv)
    try:
        run(a.models, a.write)
    except AssertionError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
