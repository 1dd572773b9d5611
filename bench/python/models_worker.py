#!/usr/bin/env python3
"""Python side of scripts/bench-models: one long-lived worker per side, driven over stdin/stdout
by bench_models.py (the same line protocol as the Rust worker `models serve`).

    models_worker.py --side ort|tract|torch [--models DIR] [--world-steps 4] [--policy-steps 8]
                     [--intra 1] [--no-decode]

Commands (one per line; one JSON line answered for each):
    tick N     N control ticks on the PyTorch whole-tick fixture -> {"tick": [us, ...]}
    graphs N   N calls of each graph alone on its fixture inputs  -> {"<graph>": [us, ...], ...}
    quit

Sides, each the loop a user would write with that engine, 1 thread, no spinning:
    ort    onnxruntime.InferenceSession.run(None, feeds) with onnx/python's session options
           (1 intra-op thread, sequential, spinning off) and its ort_tick (awm_models.runtime)
    tract  the `tract` PyPI bindings: onnx().load(f).into_model().into_runnable(), run([arrays])
    torch  PyTorch eager, torch.set_num_threads(1), no_grad, awm_models.integrate.tick
Same tick composition everywhere: encoder -> WM Euler -> decoder -> image encoder -> policy_obs ->
policy Euler (--no-decode: without the decoder, as awmd's shipped configuration runs it).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "onnx" / "python"))

from awm_models.contract import inputs_of, load_contract  # noqa: E402
# The six graphs of the control tick (the contract also holds the piano task's graphs).
from bench_models import GRAPHS  # noqa: E402  (this folder)

CONTRACT = load_contract()
assert all(g in CONTRACT["graphs"] for g in GRAPHS), "the contract lost a tick graph"


def fixture(models: Path, name: str) -> np.ndarray:
    return np.ascontiguousarray(np.load(models / "parity" / name), dtype=np.float32)


def graph_inputs(models: Path, graph: str) -> dict[str, np.ndarray]:
    """Per-graph fixture inputs (<models>/parity/<graph>.<input>.in.npy)."""
    out = {}
    for spec in inputs_of(CONTRACT["graphs"][graph]):
        p = models / "parity" / f"{graph}.{spec['name']}.in.npy"
        if p.exists():
            out[spec["name"]] = fixture(models, p.name)
        else:
            raise SystemExit(f"missing fixture {p}")
    return out


def make_side(side: str, models: Path, intra: int, wm_steps: int, pol_steps: int, decode: bool = True):
    """Returns (tick(), {graph: call()}) for the side."""
    t = {k: fixture(models, f"tick.{k}.in.npy") for k in ("spec", "image", "frame_cond", "noise_wm", "noise_policy")}
    gi = {g: graph_inputs(models, g) for g in GRAPHS}
    if side == "ort":
        from awm_models.runtime import load_sessions, ort_tick

        s = load_sessions(models, intra)

        def tick():
            ort_tick(s, t["spec"], t["image"], t["frame_cond"], t["noise_wm"], t["noise_policy"], wm_steps, pol_steps,
                     decode=decode)

        calls = {g: (lambda g=g: s[g].run(None, gi[g])) for g in GRAPHS}
        return tick, calls
    if side == "tract":
        import tract

        from awm_models.runtime import euler

        r = {g: tract.onnx().load(str(models / f"{g}.onnx")).into_model().into_runnable() for g in GRAPHS}

        def run(g, *xs):
            return r[g].run(list(xs))[0].to_numpy()

        def tick():
            cur = run("audio_encoder", t["spec"])
            fut = euler(lambda x, tt: run("world_model_field", x, tt, cur, t["frame_cond"]), t["noise_wm"], wm_steps)
            if decode:
                run("audio_decoder", fut)
            feats = run("image_encoder", t["image"])
            obs = run("policy_obs", cur, fut, feats)
            euler(lambda x, tt: run("policy_field", obs, x, tt), t["noise_policy"], pol_steps)

        order = {g: [s["name"] for s in inputs_of(CONTRACT["graphs"][g])] for g in GRAPHS}
        calls = {g: (lambda g=g: run(g, *(gi[g][n] for n in order[g]))) for g in GRAPHS}
        return tick, calls
    if side == "torch":
        import torch

        from awm_models.config import get_config
        from awm_models.integrate import tick as torch_tick
        from awm_models.models import build

        torch.set_num_threads(intra)
        try:
            torch.set_num_interop_threads(1)
        except RuntimeError:
            pass
        manifest = json.loads((models / "manifest.json").read_text())
        cfg = get_config(manifest["model_config"])
        m = build(cfg, manifest["seed"])
        tt = {k: torch.from_numpy(v) for k, v in t.items()}

        def tick():
            torch_tick(m, tt["spec"], tt["image"], tt["frame_cond"], tt["noise_wm"], tt["noise_policy"], wm_steps, pol_steps)

        targs = {g: tuple(torch.from_numpy(gi[g][s["name"]]) for s in inputs_of(CONTRACT["graphs"][g])) for g in GRAPHS}

        def call(g):
            with torch.no_grad():
                m[g](*targs[g])

        calls = {g: (lambda g=g: call(g)) for g in GRAPHS}
        return tick, calls
    raise SystemExit(f"unknown side {side}")


def timed(fn, n: int) -> list[float]:
    out = []
    pc = time.perf_counter
    for _ in range(n):
        t0 = pc()
        fn()
        out.append(round((pc() - t0) * 1e6, 2))
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--side", required=True, choices=["ort", "tract", "torch"])
    ap.add_argument("--models", type=Path, default=ROOT / "onnx" / "models" / "realtime")
    ap.add_argument("--world-steps", type=int, default=4)
    ap.add_argument("--policy-steps", type=int, default=8)
    ap.add_argument("--intra", type=int, default=1)
    ap.add_argument("--no-decode", action="store_true", help="the tick skips the audio decoder (ort, tract)")
    a = ap.parse_args()
    if a.no_decode and a.side == "torch":
        ap.error("--no-decode: ort and tract sides only")
    tick, calls = make_side(a.side, a.models, a.intra, a.world_steps, a.policy_steps, decode=not a.no_decode)
    for _ in range(10):
        tick()
    for c in calls.values():
        for _ in range(5):
            c()
    import platform

    ver = {"ort": "onnxruntime", "tract": "tract", "torch": "torch"}[a.side]
    try:
        import importlib.metadata as md

        ver = f"{ver} {md.version(ver)}"
    except Exception:  # noqa: BLE001
        pass
    print(json.dumps({"ready": True, "side": a.side, "version": ver, "python": platform.python_version(),
                      "intra": a.intra}), flush=True)
    for line in sys.stdin:
        parts = line.split()
        if not parts or parts[0] == "quit":
            break
        n = int(parts[1]) if len(parts) > 1 else 1
        if parts[0] == "tick":
            print(json.dumps({"tick": timed(tick, n)}), flush=True)
        elif parts[0] == "graphs":
            print(json.dumps({g: timed(c, n) for g, c in calls.items()}), flush=True)
        else:
            print(json.dumps({"error": f"unknown command {parts[0]}"}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
