"""What ONNX Runtime's per-node dispatch costs in a control tick (bench/README.md, "The ceiling").

1. The cost of one small node: a chain of N `Mul` nodes by a scalar on a tensor
   the size of the policy's ([1,16,64]) and of the world model's ([1,48,96]) activations, N = 1
   and N = 101, graph optimisations off (so the chain is not folded), 1 intra-op thread, spinning
   off; (t(101) - t(1)) / 100 per node. That includes the Mul's own arithmetic, small on
   [1,16,64] (1024 elements) and less so on [1,48,96] (4608).
2. The nodes ONNX Runtime runs per graph of a bundle after its own optimisations (ORT_ENABLE_ALL,
   the setting both awm-onnx and a default Python session use), from the optimised model it saves.
3. Nodes per tick (with the bundle's default steps, with and without the decoder) x per-node cost
   (the range of the two shapes): the part of the tick that is dispatch rather than arithmetic, an
   upper bound on what running fewer nodes could save.

    .venv/bin/python bench/python/bench_node_cost.py [--bundle onnx/models/realtime] [--cpu 1]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper

from bench_models import GRAPHS, calls_per_tick  # the tick's graphs, one place (this folder)



def options(level: ort.GraphOptimizationLevel) -> ort.SessionOptions:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.graph_optimization_level = level
    return so


def mul_chain(n: int, shape: list[int]) -> bytes:
    nodes, prev = [], "x"
    for i in range(n):
        out = "y" if i == n - 1 else f"y{i}"
        nodes.append(helper.make_node("Mul", [prev, "c"], [out]))
        prev = out
    graph = helper.make_graph(
        nodes, "chain", [helper.make_tensor_value_info("x", TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, shape)],
        [helper.make_tensor("c", TensorProto.FLOAT, [1], [1.0001])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model.SerializeToString()


def per_node_us(shape: list[int], rounds: int, calls: int) -> dict:
    sessions = {n: ort.InferenceSession(mul_chain(n, shape), options(ort.GraphOptimizationLevel.ORT_DISABLE_ALL),
                                        providers=["CPUExecutionProvider"]) for n in (1, 101)}
    x = np.ones(shape, np.float32)
    samples: dict[int, list[float]] = {n: [] for n in sessions}
    for _ in range(rounds):  # alternated, so noise hits both
        for n, s in sessions.items():
            for _ in range(calls):
                t0 = time.perf_counter()
                s.run(None, {"x": x})
                samples[n].append(time.perf_counter() - t0)
    p50 = {n: float(np.percentile(v, 50)) * 1e6 for n, v in samples.items()}
    return {"shape": shape, "p50_us": p50, "per_node_us": (p50[101] - p50[1]) / 100}


def optimised_nodes(path: Path) -> int:
    with tempfile.TemporaryDirectory() as d:
        so = options(ort.GraphOptimizationLevel.ORT_ENABLE_ALL)
        so.optimized_model_filepath = str(Path(d) / "opt.onnx")
        ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        return len(onnx.load(so.optimized_model_filepath).graph.node)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=Path("onnx/models/realtime"))
    ap.add_argument("--cpu", type=int, default=(os.cpu_count() or 1) - 1)
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--calls", type=int, default=200)
    a = ap.parse_args()
    os.sched_setaffinity(0, {a.cpu})
    ort.set_default_logger_severity(3)  # saving an NCHWc-optimised model warns once per graph
    manifest = json.loads((a.bundle / "manifest.json").read_text())
    steps = manifest["default_steps"]
    print(f"onnxruntime {ort.__version__}, pinned to CPU {a.cpu}, bundle {a.bundle}")
    costs = [per_node_us(shape, a.rounds, a.calls) for shape in ([1, 16, 64], [1, 48, 96])]
    for c in costs:
        print(f"Mul chain on {c['shape']}: 1 node p50 {c['p50_us'][1]:.1f} us, 101 nodes p50 "
              f"{c['p50_us'][101]:.1f} us -> {c['per_node_us']:.2f} us per node")
    lo, hi = sorted(c["per_node_us"] for c in costs)
    calls = calls_per_tick(steps["world_model_field"], steps["policy_field"])
    nodes = {}
    for g in GRAPHS:
        f = a.bundle / manifest["graphs"][g]["file"]
        nodes[g] = optimised_nodes(f)
        print(f"{g:18s} {len(onnx.load(str(f)).graph.node):4d} nodes exported, {nodes[g]:4d} after ORT_ENABLE_ALL, "
              f"x {calls[g]} per tick")
    for decode in (True, False):
        n = sum(nodes[g] * calls_per_tick(steps["world_model_field"], steps["policy_field"], decode)[g]
                for g in GRAPHS)
        print(f"tick ({steps['world_model_field']} + {steps['policy_field']} steps, "
              f"{'with' if decode else 'without'} the decoder): {n} nodes run, x {lo:.2f}-{hi:.2f} us = "
              f"{n * lo:.0f}-{n * hi:.0f} us of dispatch")
    return 0


if __name__ == "__main__":
    sys.exit(main())
