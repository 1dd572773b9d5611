#!/usr/bin/env python3
"""Exports the six awm graphs of a configuration to ONNX (seeded random weights) and writes
manifest.json beside them.

    .venv/bin/python onnx/python/export.py --config realtime --out onnx/models/realtime --seed 0
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from awm_models.config import get_config  # noqa: E402
from awm_models.contract import validate_file  # noqa: E402
from awm_models.onnx_export import export_all  # noqa: E402

MAX_BUNDLE_BYTES = 20 * 1024 * 1024


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="realtime", help="model configuration: realtime or paper")
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    cfg = get_config(a.config)
    command = f".venv/bin/python onnx/python/export.py --config {a.config} --out {a.out.as_posix()} --seed {a.seed}"
    manifest = export_all(cfg, a.out, a.seed, command)
    total = 0
    for graph, g in manifest["graphs"].items():
        validate_file(a.out / g["file"], graph)
        total += g["bytes"]
        print(f"{graph:18s} {g['params']:>10d} params {g['bytes'] / 1e6:8.2f} MB  {g['sha256'][:16]}")
    print(f"{'total':18s} {sum(g['params'] for g in manifest['graphs'].values()):>10d} params "
          f"{total / 1e6:8.2f} MB  -> {a.out}")
    if cfg.name == "realtime" and total > MAX_BUNDLE_BYTES:
        print(f"error: bundle is {total} bytes, over {MAX_BUNDLE_BYTES}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
