#!/usr/bin/env python3
"""One graph of two bundles side by side: the same graph name from bundle A (the anchor) and
bundle B, each an ONNX Runtime session on 1 thread with spinning off, run in alternating rounds
in one process so that machine noise hits both. Inputs are seeded normal noise of the declared
shapes (free dims = 1). Prints p50/p99/max per bundle and the ratio B / A.

    .venv/bin/python bench/python/bench_graph_pair.py A B [--graph policy_obs] [--rounds 20] [--calls 100]

Example (a previous bundle against the current one):
    git show a8b8ce7:onnx/models/water/policy_obs.onnx > /tmp/old/policy_obs.onnx
    .venv/bin/python bench/python/bench_graph_pair.py /tmp/old onnx/models/water
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort


def session(path: Path) -> ort.InferenceSession:
    o = ort.SessionOptions()
    o.intra_op_num_threads = 1
    o.inter_op_num_threads = 1
    o.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(str(path), o, providers=["CPUExecutionProvider"])


def feeds(s: ort.InferenceSession) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    shape = lambda i: [d if isinstance(d, int) else 1 for d in i.shape]
    return {i.name: rng.standard_normal(shape(i)).astype(np.float32) for i in s.get_inputs()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", type=Path, help="the anchor bundle (folder)")
    ap.add_argument("b", type=Path, help="the bundle measured against it")
    ap.add_argument("--graph", default="policy_obs")
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--calls", type=int, default=100)
    args = ap.parse_args()
    sides = {}
    for name, folder in (("A", args.a), ("B", args.b)):
        path = folder / f"{args.graph}.onnx"
        if not path.is_file():
            ap.error(f"{path}: no such graph")
        s = session(path)
        sides[name] = (s, feeds(s), [])
    for _ in range(args.rounds):
        for s, f, times in sides.values():
            for _ in range(args.calls):
                t0 = time.perf_counter_ns()
                s.run(None, f)
                times.append(time.perf_counter_ns() - t0)
    stats = {}
    for name, (_, _, times) in sides.items():
        us = np.array(times) / 1e3
        stats[name] = (np.percentile(us, 50), np.percentile(us, 99), us.max())
        folder = args.a if name == "A" else args.b
        print(f"{name} {folder}/{args.graph}.onnx: p50 {stats[name][0]:.1f} us  p99 {stats[name][1]:.1f} us  "
              f"max {stats[name][2]:.1f} us")
    a, b = stats["A"], stats["B"]
    print(f"B / A: p50 {b[0] / a[0]:.2f}  p99 {b[1] / a[1]:.2f}  max {b[2] / a[2]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
