"""Fault-injected copies of a model folder, for the hardware-in-the-loop tests of the daemon.

A copy of every graph and the manifest of MODEL_DIR goes to OUT; one graph is then rewritten so
that it still satisfies the contract (same inputs, outputs, shapes, dtypes, metadata) but
misbehaves the way a bad model does in the field:

  --nan GRAPH                  every output value becomes NaN (output * NaN)
  --slow GRAPH [--matmuls K]   K extra [N,N] matrix products that depend on the first input and
             [--size N]        add exactly 0 to the output: same values, much slower

The extra products cannot be constant-folded or simplified away: they depend on an input, the
factor is a random orthogonal matrix (not the identity, which an optimiser may drop; orthogonal
keeps the values bounded), and their result reaches every output through relu(-1 - r²), which is
exactly 0 for every finite r but is only known at run time. So the output is unchanged to the
last bit on both engines, and the graph is really that much slower.

    .venv/bin/python onnx/python/fault_models.py onnx/models/realtime /tmp/nan --nan policy_field
    .venv/bin/python onnx/python/fault_models.py onnx/models/realtime /tmp/slow --slow image_encoder --matmuls 8
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


def _reroute_output(graph: onnx.GraphProto, name: str) -> str:
    """Renames the tensor that produces graph output `name` and returns the new internal name;
    the caller then produces `name` itself."""
    inner = f"{name}__before_fault"
    for node in graph.node:
        for i, o in enumerate(node.output):
            if o == name:
                node.output[i] = inner
    return inner


def inject_nan(model: onnx.ModelProto) -> onnx.ModelProto:
    g = model.graph
    for out in g.output:
        inner = _reroute_output(g, out.name)
        nan = numpy_helper.from_array(np.array(np.nan, dtype=np.float32), f"{out.name}__nan")
        g.initializer.append(nan)
        g.node.append(helper.make_node("Mul", [inner, nan.name], [out.name], name=f"{out.name}__nan_mul"))
    return model


def inject_slow(model: onnx.ModelProto, matmuls: int, size: int) -> onnx.ModelProto:
    g = model.graph
    first = g.input[0].name
    q, _ = np.linalg.qr(np.random.default_rng(0).standard_normal((size, size)))
    ortho = numpy_helper.from_array(q.astype(np.float32), "fault__q")
    eye = numpy_helper.from_array(np.eye(size, dtype=np.float32), "fault__eye")
    minus_one = numpy_helper.from_array(np.array(-1.0, dtype=np.float32), "fault__minus_one")
    g.initializer.extend([ortho, eye, minus_one])
    nodes = [
        # s = mean(first input): a scalar that depends on the input (no constant folding).
        helper.make_node("ReduceMean", [first], ["fault__s"], keepdims=0, name="fault__mean"),
        helper.make_node("Add", [eye.name, "fault__s"], ["fault__m0"], name="fault__add"),
    ]
    for k in range(matmuls):
        nodes.append(
            helper.make_node("MatMul", [f"fault__m{k}", ortho.name], [f"fault__m{k + 1}"], name=f"fault__mm{k}")
        )
    nodes += [
        helper.make_node("ReduceMean", [f"fault__m{matmuls}"], ["fault__r"], keepdims=0, name="fault__mean2"),
        # z = relu(-1 - r*r) = 0 for every finite r, known only at run time.
        helper.make_node("Mul", ["fault__r", "fault__r"], ["fault__r2"], name="fault__square"),
        helper.make_node("Sub", [minus_one.name, "fault__r2"], ["fault__neg"], name="fault__below0"),
        helper.make_node("Relu", ["fault__neg"], ["fault__z"], name="fault__zero"),
    ]
    g.node.extend(nodes)
    for out in g.output:
        inner = _reroute_output(g, out.name)
        g.node.append(helper.make_node("Add", [inner, "fault__z"], [out.name], name=f"{out.name}__plus0"))
    return model


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model_dir", type=Path)
    p.add_argument("out", type=Path)
    kind = p.add_mutually_exclusive_group(required=True)
    kind.add_argument("--nan", metavar="GRAPH")
    kind.add_argument("--slow", metavar="GRAPH")
    p.add_argument("--matmuls", type=int, default=8)
    p.add_argument("--size", type=int, default=512)
    a = p.parse_args(argv)

    manifest_path = a.model_dir / "manifest.json"
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, ValueError) as e:
        print(f"fault_models: {manifest_path}: {e}", file=sys.stderr)
        return 1
    graph = a.nan or a.slow
    if graph not in manifest.get("graphs", {}):
        print(f"fault_models: {manifest_path} has no graph {graph!r} "
              f"(has {sorted(manifest.get('graphs', {}))})", file=sys.stderr)
        return 1
    a.out.mkdir(parents=True, exist_ok=True)
    for f in a.model_dir.iterdir():
        if f.is_file():
            shutil.copy2(f, a.out / f.name)
    file = manifest["graphs"][graph]["file"]
    model = onnx.load(a.model_dir / file)
    model = inject_nan(model) if a.nan else inject_slow(model, a.matmuls, a.size)
    onnx.checker.check_model(model)
    onnx.save(model, a.out / file)
    # The faulty bundle is a bundle of its own: its manifest describes the rewritten graph (the
    # daemon refuses a graph whose SHA-256 differs from its manifest's).
    data = (a.out / file).read_bytes()
    manifest["graphs"][graph]["sha256"] = hashlib.sha256(data).hexdigest()
    manifest["graphs"][graph]["bytes"] = len(data)
    manifest["fault_injected"] = {"graph": graph, "kind": "nan" if a.nan else "slow",
                                  "matmuls": a.matmuls if a.slow else 0, "size": a.size if a.slow else 0}
    (a.out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    print(f"fault_models: {a.out / file}: {manifest['fault_injected']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
