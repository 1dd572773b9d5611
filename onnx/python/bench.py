#!/usr/bin/env python3
"""Latency of the bundled graphs and of a whole control tick with the default step counts:
Python onnxruntime (1 intra-op thread, sequential execution, no spinning) and PyTorch eager
(torch.set_num_threads(1)). Prints p50/p99/max in ms.

    .venv/bin/python onnx/python/bench.py [--ticks 300] [--calls 300] [--models onnx/models/realtime]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from awm_models.config import get_config  # noqa: E402
from awm_models.contract import inputs_of, load_contract  # noqa: E402
from awm_models.integrate import tick  # noqa: E402
from awm_models.models import build  # noqa: E402
from awm_models.onnx_export import example_inputs  # noqa: E402
from awm_models.runtime import load_sessions, ort_tick  # noqa: E402
from parity import DEFAULT_MODELS, tick_inputs  # noqa: E402


def stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "n": len(ms)}


def timed(fn, n: int, warmup: int = 20) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", type=Path, default=DEFAULT_MODELS)
    ap.add_argument("--ticks", type=int, default=300)
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--json", type=Path, help="also write the numbers here")
    a = ap.parse_args(argv)
    manifest = json.loads((a.models / "manifest.json").read_text())
    cfg = get_config(manifest["model_config"])
    torch.set_num_threads(1)
    contract = load_contract()
    sessions = load_sessions(a.models)
    modules = build(cfg, manifest["seed"])
    results: dict[str, dict] = {"ort": {}, "torch": {}}

    for graph in contract["profiles"]["water"]:
        spec = contract["graphs"][graph]
        ins = example_inputs(cfg, graph)
        s = sessions[graph]
        results["ort"][graph] = stats(timed(lambda: s.run(None, ins), a.calls))
        targs = tuple(torch.from_numpy(ins[x["name"]]) for x in inputs_of(spec))
        m = modules[graph]

        def run_torch(m=m, targs=targs):
            with torch.no_grad():
                m(*targs)
        results["torch"][graph] = stats(timed(run_torch, a.calls))

    ti = tick_inputs(cfg)
    args = (ti["spec"], ti["image"], ti["frame_cond"], ti["noise_wm"], ti["noise_policy"],
            cfg.world_model_steps, cfg.policy_steps)
    results["ort"]["tick"] = stats(timed(lambda: ort_tick(sessions, *args), a.ticks))
    targs = tuple(torch.from_numpy(x) for x in args[:5]) + args[5:]
    results["torch"]["tick"] = stats(timed(lambda: tick(modules, *targs), a.ticks))

    print(f"config {cfg.name}: {cfg.world_model_steps} world-model + {cfg.policy_steps} policy Euler steps; "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs; 1 thread")
    print(f"{'graph':18s} | {'ORT p50':>8s} {'p99':>7s} {'max':>7s} | {'torch p50':>9s} {'p99':>7s} {'max':>7s}  (ms)")
    for g in list(contract["profiles"]["water"]) + ["tick"]:
        o, t = results["ort"][g], results["torch"][g]
        print(f"{g:18s} | {o['p50']:8.3f} {o['p99']:7.3f} {o['max']:7.3f} | "
              f"{t['p50']:9.3f} {t['p99']:7.3f} {t['max']:7.3f}")
    if a.json:
        a.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
