#!/usr/bin/env python3
"""Orchestrator of scripts/bench-models: model benchmarks of awm-onnx side by side with Python.

Starts one long-lived worker per side (Rust: target/release/models serve, one engine per process;
Python: bench/python/models_worker.py), all pinned to the same CPU with taskset, then alternates
rounds: every side runs N ticks, then the next side, ... R rounds, so that machine noise hits all
sides. Same graphs, same fixture inputs, same step counts, same tick composition, 1 thread.
Sides: rust-tract, rust-ort, py-ort, py-tract, torch, and variants of the first four:
"<side>-nodec" is the tick without the audio decoder (awmd's shipped `decode_prediction = false`),
"<side>[-nodec]-wW-pP" the tick with W world-model and P policy Euler steps, e.g.
--sides rust-ort,rust-ort-nodec,py-ort,py-ort-nodec,rust-ort-nodec-w1-p4.

    bench_models.py [--rounds 6] [--ticks 50] [--calls 100] [--cpu 1] [--json PATH] [--quick]
    bench_models.py --threads [--rounds 6] [--ticks 50]   ORT intra 1/2 x spinning off/on, idle
                                                          and with a busy-loop hog on the other CPU
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
GRAPHS = ["audio_encoder", "world_model_field", "audio_decoder", "image_encoder", "policy_obs", "policy_field"]


def calls_per_tick(world_steps: int, policy_steps: int, decode: bool = True) -> dict[str, int]:
    """How often a control tick runs each graph (onnx/CONTRACT.md, "One control tick")."""
    return {"audio_encoder": 1, "world_model_field": world_steps, "audio_decoder": int(decode),
            "image_encoder": 1, "policy_obs": 1, "policy_field": policy_steps}


def pct(v: list[float], p: float) -> float:
    """Nearest-rank percentile."""
    s = sorted(v)
    if not s:
        return float("nan")
    k = max(1, int(-(-p * len(s) // 100)))  # ceil(p/100 * n)
    return s[min(k, len(s)) - 1]


def summ(v: list[float]) -> dict:
    return {"n": len(v), "p50": pct(v, 50), "p99": pct(v, 99), "max": max(v) if v else float("nan"),
            "mean": sum(v) / len(v) if v else float("nan")}


class Worker:
    def __init__(self, name: str, argv: list[str], env: dict | None = None):
        self.name = name
        self.argv = argv
        self.p = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT,
                                  env=env, bufsize=1)
        line = self.p.stdout.readline()
        if not line:
            raise SystemExit(f"worker {name} failed to start: {' '.join(argv)}")
        self.info = json.loads(line)

    def cmd(self, c: str) -> dict:
        self.p.stdin.write(c + "\n")
        self.p.stdin.flush()
        line = self.p.stdout.readline()
        if not line:
            raise SystemExit(f"worker {self.name} died on {c!r}")
        r = json.loads(line)
        if "error" in r:
            raise SystemExit(f"worker {self.name}: {r['error']}")
        return r

    def close(self):
        try:
            self.p.stdin.write("quit\n")
            self.p.stdin.flush()
        except BrokenPipeError:
            pass
        self.p.wait(timeout=30)


def rust_bin() -> str:
    if os.environ.get("AWM_BENCH_MODELS_BIN"):
        return os.environ["AWM_BENCH_MODELS_BIN"]
    return str(Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target")) / "release" / "models")


def py() -> str:
    return os.environ.get("AWM_BENCH_MODELS_PYTHON", str(ROOT / ".venv" / "bin" / "python"))


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def steps_args(a) -> list[str]:
    return ["--world-steps", str(a.world_steps), "--policy-steps", str(a.policy_steps)]


BASE_SIDES = ["rust-tract", "rust-ort", "py-ort", "py-tract", "torch"]
VARIANT = re.compile(f"^(?P<base>{'|'.join(BASE_SIDES)})" + r"(?P<nodec>-nodec)?(?:-w(?P<w>\d+)-p(?P<p>\d+))?$")


def side_variant(name: str, a) -> tuple[str, bool, int, int]:
    """(base side, decodes, world steps, policy steps) of a side name: a base side, optionally
    "-nodec" (the tick without the audio decoder, awmd's `decode_prediction = false`) and
    "-wW-pP" (W world-model and P policy Euler steps instead of --world-steps/--policy-steps)."""
    m = VARIANT.match(name)
    if not m or (m["base"] == "torch" and name != "torch"):
        raise SystemExit(f"--sides: unknown side {name!r} (one of {', '.join(BASE_SIDES)}, "
                         "optionally + -nodec and/or -wW-pP, not for torch)")
    w = int(m["w"]) if m["w"] else a.world_steps
    p = int(m["p"]) if m["p"] else a.policy_steps
    return m["base"], not m["nodec"], w, p


def main_bench(a) -> dict:
    ts = ["taskset", "-c", str(a.cpu)]
    w = str(ROOT / "bench" / "python" / "models_worker.py")
    base = {
        "rust-tract": ts + [rust_bin(), "serve", "--engine", "tract"],
        "rust-ort": ts + [rust_bin(), "serve", "--engine", "onnxruntime"],
        "py-ort": ts + [py(), w, "--side", "ort"],
        "py-tract": ts + [py(), w, "--side", "tract"],
        "torch": ts + [py(), w, "--side", "torch"],
    }
    specs = []
    for name in a.sides:
        b, decode, ws, ps = side_variant(name, a)
        specs.append((name, base[b] + ["--world-steps", str(ws), "--policy-steps", str(ps)]
                      + ([] if decode else ["--no-decode"])))
    workers = []
    for name, argv in specs:
        print(f"starting {name}: {' '.join(argv)}", file=sys.stderr)
        workers.append(Worker(name, argv))
    ticks = {wk.name: [] for wk in workers}
    # Each graph alone is the same call whatever the tick around it: only base sides time them.
    graphs = {wk.name: {g: [] for g in GRAPHS} for wk in workers if wk.name in BASE_SIDES}
    split = {wk.name: {k: [] for k in ["total", "runs"] + GRAPHS} for wk in workers if wk.name.startswith("rust")}
    t0 = time.time()
    for r in range(a.rounds):
        for wk in workers:
            ticks[wk.name] += wk.cmd(f"tick {a.ticks}")["tick"]
        for wk in workers:
            if wk.name not in graphs:
                continue
            res = wk.cmd(f"graphs {a.calls}")
            for g in GRAPHS:
                graphs[wk.name][g] += res[g]
        for wk in workers:
            if wk.name in split:
                res = wk.cmd(f"split {a.ticks}")
                for k in split[wk.name]:
                    split[wk.name][k] += res[k]
        print(f"round {r + 1}/{a.rounds} done ({time.time() - t0:.0f} s)", file=sys.stderr)
    for wk in workers:
        wk.close()
    return {"infos": {wk.name: wk.info for wk in workers}, "ticks": ticks, "graphs": graphs, "split": split}


def variant_of(side: str) -> str:
    """The variant suffix of a side name ("" for a base side)."""
    return side[len(VARIANT.match(side)["base"]):]


def variant_pairs(sides: list[str]) -> list[tuple[str, str]]:
    """Ratio pairs of the variant sides: Python against Rust of the same variant, and each base
    side against its variants."""
    out = []
    for v in sides:
        if v in BASE_SIDES:
            continue
        b = VARIANT.match(v)["base"]
        out.append((b, v))
        if b.startswith("rust-"):
            py_v = "py-" + v[len("rust-"):]
            if py_v in sides:
                out.append((py_v, v))
            out.append(("py-" + b[len("rust-"):], v))
    return out


def print_main(res: dict, a) -> None:
    S = {k: summ(v) for k, v in res["ticks"].items()}
    print(f"\n== Tick: {a.world_steps} world-model + {a.policy_steps} policy Euler steps, "
          f"{a.rounds} rounds x {a.ticks} ticks per side, all pinned to CPU {a.cpu}, 1 thread (µs) ==")
    print(f"{'side':12s} {'p50':>9s} {'p99':>9s} {'max':>9s} {'mean':>9s}   version")
    for k, s in S.items():
        print(f"{k:12s} {s['p50']:9.0f} {s['p99']:9.0f} {s['max']:9.0f} {s['mean']:9.0f}   {res['infos'][k].get('version', '')}")
    print("\nratios (>1: Rust faster)            p50     p99     max")
    for num, den in [("py-ort", "rust-ort"), ("py-tract", "rust-tract"), ("torch", "rust-ort"),
                     ("torch", "rust-tract"), ("rust-tract", "rust-ort"),
                     ] + variant_pairs(list(S)):
        if num in S and den in S:
            r = [S[num][q] / S[den][q] for q in ("p50", "p99", "max")]
            same = num.startswith("py-") and den.startswith("rust-") and variant_of(num) == variant_of(den)
            goal = "  (goal >= 1.3)" if same else ""
            print(f"  {num + ' / ' + den:30s} {r[0]:6.2f}  {r[1]:6.2f}  {r[2]:6.2f}{goal}")
    print(f"\n== Per graph, each run alone ({a.rounds} rounds x {a.calls} calls), p50 / p99 / max (µs) ==")
    sides = list(res["graphs"])
    print(f"{'graph':18s} " + " ".join(f"{s:>22s}" for s in sides))
    for g in GRAPHS:
        cells = []
        for s in sides:
            m = summ(res["graphs"][s][g])
            cells.append(f"{m['p50']:6.0f} {m['p99']:7.0f} {m['max']:7.0f}")
        print(f"{g:18s} " + " ".join(f"{c:>22s}" for c in cells))
    print("  ratios per graph p50: " + "; ".join(
        f"{g}: py-ort/rust-ort {summ(res['graphs']['py-ort'][g])['p50'] / summ(res['graphs']['rust-ort'][g])['p50']:.2f}"
        for g in GRAPHS if "py-ort" in res["graphs"] and "rust-ort" in res["graphs"]))
    for s, sp in res["split"].items():
        _, decode, ws, ps = side_variant(s, a)
        calls = calls_per_tick(ws, ps, decode)
        tot = summ(sp["total"])
        runs = summ(sp["runs"])
        over = [t - r for t, r in zip(sp["total"], sp["runs"])]
        o = summ(over)
        print(f"\n== Where the time goes, {s} (instrumented tick, every graph run timed in place; µs) ==")
        print(f"  instrumented tick p50 {tot['p50']:.0f} (Pipeline::tick p50 {summ(res['ticks'][s])['p50']:.0f}); "
              f"Σ graph runs p50 {runs['p50']:.0f}; Rust outside the runs (tick − Σ runs): "
              f"p50 {o['p50']:.1f}, p99 {o['p99']:.1f}, max {o['max']:.1f} = {100 * o['p50'] / tot['p50']:.2f} % of the tick")
        py = "py-" + s[len("rust-"):]
        if py in S:
            # The tick samples of both sides come from the same alternated rounds; the glue is paired
            # per instrumented tick. (Σ runs of the instrumented rounds is not: its rounds ran later.)
            bound = S[py]["p50"] / (S[s]["p50"] - o["p50"])
            print(f"  ceiling of {py} / {s} for any caller of these runs ({py} tick p50 / ({s} tick p50 − "
                  f"Rust outside the runs p50)): {bound:.2f} (Rust with no cost outside the engine's runs)")
        print(f"  {'graph':18s} {'calls':>5s} {'p50/tick':>9s} {'mean/tick':>9s} {'share':>7s} {'mean/call':>9s}  (share of Σ means)")
        for g in GRAPHS:
            m = summ(sp[g])
            print(f"  {g:18s} {calls[g]:5d} {m['p50']:9.0f} {m['mean']:9.0f} {100 * m['mean'] / runs['mean']:6.1f}% "
                  f"{m['mean'] / max(calls[g], 1):9.0f}")


def hog_start(cpu: int):
    return subprocess.Popen(["taskset", "-c", str(cpu), sys.executable, "-c", "while True: pass"])


def threads_bench(a) -> dict:
    variants = [(1, False), (1, True), (2, False), (2, True)]
    ncpu = os.cpu_count() or 1
    other = 0 if a.cpu != 0 else 1
    workers = []
    for intra, spin in variants:
        argv = [rust_bin(), "serve", "--engine", "onnxruntime", "--intra", str(intra), "--pin-cpu", str(a.cpu)]
        argv += (["--spin"] if spin else []) + steps_args(a)
        name = f"intra{intra}-spin{'on' if spin else 'off'}"
        print(f"starting {name}: {' '.join(argv)} (process may use all {ncpu} CPUs; control thread pinned to "
              f"CPU {a.cpu})", file=sys.stderr)
        workers.append(Worker(name, argv))
    out = {"idle": {w.name: [] for w in workers}, "hog": {w.name: [] for w in workers}}
    for r in range(a.rounds):
        for cond in ("idle", "hog"):
            hog = hog_start(other) if cond == "hog" else None
            if hog:
                time.sleep(0.2)
            try:
                for w in workers:
                    out[cond][w.name] += w.cmd(f"tick {a.ticks}")["tick"]
            finally:
                if hog:
                    hog.kill()
                    hog.wait()
        print(f"threads round {r + 1}/{a.rounds}", file=sys.stderr)
    for w in workers:
        w.close()
    return {"cpu": a.cpu, "hog_cpu": other, **out}


def print_threads(res: dict, a) -> None:
    print(f"\n== ORT threads on the tick (Rust, control thread pinned to CPU {res['cpu']}; hog = busy loop on "
          f"CPU {res['hog_cpu']}); {a.rounds} rounds x {a.ticks} ticks, µs ==")
    print(f"{'setting':18s} | {'idle p50':>9s} {'p99':>8s} {'max':>8s} | {'hog p50':>9s} {'p99':>8s} {'max':>8s}")
    for k in res["idle"]:
        i, h = summ(res["idle"][k]), summ(res["hog"][k])
        print(f"{k:18s} | {i['p50']:9.0f} {i['p99']:8.0f} {i['max']:8.0f} | {h['p50']:9.0f} {h['p99']:8.0f} {h['max']:8.0f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--ticks", type=int, default=50)
    ap.add_argument("--calls", type=int, default=100)
    ap.add_argument("--cpu", type=int, default=(os.cpu_count() or 1) - 1)
    ap.add_argument("--world-steps", type=int, default=4)
    ap.add_argument("--policy-steps", type=int, default=8)
    ap.add_argument("--sides", default="rust-tract,rust-ort,py-ort,py-tract,torch")
    ap.add_argument("--threads", action="store_true", help="the ORT thread-setting comparison instead")
    ap.add_argument("--quick", action="store_true", help="2 rounds x 10 ticks (smoke run)")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    a.sides = a.sides.split(",")
    if a.quick:
        a.rounds, a.ticks, a.calls = 2, 10, 20
    meta = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "cpu": cpu_name(),
            "ncpu": os.cpu_count(), "kernel": platform.release(), "args": {k: str(v) for k, v in vars(a).items()}}
    print(f"{meta['date']}  {meta['cpu']}, {meta['ncpu']} CPUs, kernel {meta['kernel']}")
    if a.threads:
        res = threads_bench(a)
        print_threads(res, a)
    else:
        res = main_bench(a)
        print_main(res, a)
    if a.json:
        a.json.write_text(json.dumps({"meta": meta, **res}) + "\n")
        print(f"\nsamples written to {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
