#!/usr/bin/env python3
"""Does hearing the predicted future help? The comparison of water/README.md, "The thesis on
`--scene hard`": every policy bundle closed loop through `awm eval water` on the same held-out
seeds, one JSON report per bundle, then one table (success rate with its 95 % Wilson interval per
training seed, the mean over the seeds, the trials pooled, the failures) and the gaps between the
variants.

    # run (resumable: a bundle whose report exists is not run again), then print the table
    .venv/bin/python water/python/thesis.py run --out RESULTS --trials 200 --seed 20000 --jobs 2 \\
        --scene hard onnx/models/water-hard onnx/models/water-hard-baseline ...
    .venv/bin/python water/python/thesis.py table RESULTS [--json SUMMARY] [--markdown FILE]

`scripts/bench-thesis` runs both for the committed bundles and the further training seeds.
Each bundle's variant (lookahead / no_lookahead / present) and training seed come from its
manifest.json; the table groups by them. Needs only the Python standard library.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
# The order and names of the variants in the table.
VARIANTS = {"lookahead": "lookahead (reads the predicted future)",
            "present": "repeat the present (the current window in place of the prediction)",
            "no_lookahead": "no lookahead (baseline)"}
Z95 = 1.959963984540054


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (the one `awm eval water` reports)."""
    if n <= 0:
        raise ValueError("wilson: no trials")
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def bundle_info(models: Path) -> dict:
    """Variant and training seeds of a bundle, from its manifest.json (an error naming the file
    when it is not a trained water bundle)."""
    path = Path(models) / "manifest.json"
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: not a bundle manifest ({e})") from None
    variant = m.get("variant")
    if variant not in VARIANTS:
        raise ValueError(f"{path}: variant {variant!r} is not one of {', '.join(VARIANTS)}")
    # The training settings are in the bundle's training.json (train_water.py writes it beside
    # the manifest); the manifest's own "training" holds the stages only.
    tpath = Path(models) / "training.json"
    try:
        tc = json.loads(tpath.read_text()).get("train_config") or {}
    except (OSError, ValueError) as e:
        raise ValueError(f"{tpath}: the bundle's training record is unreadable ({e})") from None
    policy_seed = tc.get("policy_train_seed")
    return {"variant": variant, "seed": m.get("seed"),
            "policy_seed": m.get("seed") if policy_seed is None else policy_seed,
            "command": m.get("command")}


def report_name(models: Path) -> str:
    return Path(models).resolve().name + ".json"


def run(bundles: list[Path], out: Path, trials: int, seed: int, jobs: int, scene: str, awm: Path,
        extra: list[str], log=print) -> list[Path]:
    """`awm eval water --json` for every bundle into OUT/<bundle folder>.json (kept if present)."""
    out.mkdir(parents=True, exist_ok=True)
    done = []
    for b in bundles:
        bundle_info(b)  # refuse a folder that is not a bundle before spending minutes on it
        dest = out / report_name(b)
        if dest.exists():
            log(f"{dest}: exists, kept")
            done.append(dest)
            continue
        cmd = [str(awm), "eval", "water", "--scene", scene, "--models", str(b), "--trials", str(trials),
               "--seed", str(seed), "--jobs", str(jobs), "--json", *extra]
        log("$ " + " ".join(cmd))
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)}: exit {r.returncode}: {r.stderr.strip()[-2000:]}")
        rep = json.loads(r.stdout)
        rep["command"] = " ".join(["awm", *cmd[1:]])
        tmp = dest.with_suffix(".part")
        tmp.write_text(json.dumps(rep) + "\n")
        tmp.replace(dest)
        log(f"{b}: {rep['successes']}/{rep['trials']}")
        done.append(dest)
    return done


def load_reports(folder: Path) -> list[dict]:
    reps = []
    for p in sorted(Path(folder).glob("*.json")):
        if p.name == "summary.json":
            continue
        r = json.loads(p.read_text())
        if r.get("format") != "awm-eval-water":
            raise ValueError(f"{p}: not an awm eval water report (format {r.get('format')!r})")
        r["_file"] = p.name
        reps.append(r)
    if not reps:
        raise ValueError(f"{folder}: no awm eval water reports")
    return reps


def summarise(reports: list[dict]) -> dict:
    """Groups the reports by variant and training seed. Every report must cover the same trial
    seeds and scene (the comparison is paired by seed); an error names the odd one."""
    first = reports[0]
    key = (first["scene"], first["seed"], first["trials"])
    for r in reports:
        if (r["scene"], r["seed"], r["trials"]) != key:
            raise ValueError(f"{r['_file']}: scene {r['scene']}, seeds {r['seed']}+{r['trials']}; "
                             f"{first['_file']} has {key[0]}, {key[1]}+{key[2]}: not the same trials")
    by_variant: dict[str, list[dict]] = {}
    for r in reports:
        info = bundle_info(Path(r["models"]))
        fails: dict[str, int] = {}
        for t in r["per_trial"]:
            if not t["success"]:
                fails[t["status"]] = fails.get(t["status"], 0) + 1
        n, k = r["trials"], r["successes"]
        by_variant.setdefault(info["variant"], []).append({
            "bundle": str(Path(r["models"]).resolve().relative_to(REPO)) if Path(r["models"]).resolve().is_relative_to(REPO)
            else r["models"],
            "policy_seed": info["policy_seed"], "world_model_seed": info["seed"], "successes": k, "trials": n,
            "rate": k / n, "wilson95": list(wilson(k, n)), "failures": dict(sorted(fails.items())),
            "success_seeds": sorted(t["seed"] for t in r["per_trial"] if t["success"]),
            "command": r.get("command")})
    variants = {}
    for v in VARIANTS:
        if v not in by_variant:
            continue
        rows = sorted(by_variant[v], key=lambda x: x["policy_seed"])
        rates = [x["rate"] for x in rows]
        k, n = sum(x["successes"] for x in rows), sum(x["trials"] for x in rows)
        mean = statistics.fmean(rates)
        sd = statistics.stdev(rates) if len(rates) > 1 else 0.0
        variants[v] = {"seeds": rows, "mean_rate": mean, "sd_rate": sd, "pooled": [k, n],
                       "pooled_wilson95": list(wilson(k, n)),
                       "min_rate": min(rates), "max_rate": max(rates)}
    gaps = {}
    for a, b in (("lookahead", "no_lookahead"), ("lookahead", "present"), ("present", "no_lookahead")):
        if a in variants and b in variants:
            va, vb = variants[a], variants[b]
            gaps[f"{a} - {b}"] = {
                "mean_pp": 100 * (va["mean_rate"] - vb["mean_rate"]),
                "pooled_intervals_separated": va["pooled_wilson95"][0] > vb["pooled_wilson95"][1]
                or vb["pooled_wilson95"][0] > va["pooled_wilson95"][1],
                "per_seed_pp": paired_gaps(va["seeds"], vb["seeds"])}
    return {"scene": key[0], "seed": key[1], "trials": key[2], "variants": variants, "gaps": gaps}


def paired_gaps(a: list[dict], b: list[dict]) -> list[float]:
    """Per training seed (matched by policy seed), the gap in percentage points."""
    bs = {x["policy_seed"]: x for x in b}
    return [100 * (x["rate"] - bs[x["policy_seed"]]["rate"]) for x in a if x["policy_seed"] in bs]


def pct(x: float) -> str:
    return f"{100 * x:.1f} %"


def markdown(s: dict) -> str:
    lines = [f"Scene `{s['scene']}`, trials seeds {s['seed']}..{s['seed'] + s['trials'] - 1} "
             f"({s['trials']} per bundle, the same for every policy); 95 % Wilson intervals.", "",
             "| policy | training seed | successes | rate (95 % CI) | failures |", "|---|---|---|---|---|"]
    for v, d in s["variants"].items():
        for row in d["seeds"]:
            f = ", ".join(f"{c} {n}" for n, c in row["failures"].items()) or "-"
            lo, hi = row["wilson95"]
            lines.append(f"| {v} | {row['policy_seed']} | {row['successes']} / {row['trials']} | "
                         f"{pct(row['rate'])} ({pct(lo)} – {pct(hi)}) | {f} |")
        lo, hi = d["pooled_wilson95"]
        lines.append(f"| **{v}**, {len(d['seeds'])} seeds | mean {pct(d['mean_rate'])} (sd {100 * d['sd_rate']:.1f} pp) | "
                     f"{d['pooled'][0]} / {d['pooled'][1]} | pooled {pct(d['pooled'][0] / d['pooled'][1])} "
                     f"({pct(lo)} – {pct(hi)}) | |")
    if s["gaps"]:
        lines += ["", "| gap | mean over seeds | per seed | pooled intervals separated |", "|---|---|---|---|"]
        for g, d in s["gaps"].items():
            lines.append(f"| {g} | {d['mean_pp']:+.1f} pp | {', '.join(f'{x:+.1f}' for x in d['per_seed_pp'])} | "
                         f"{'yes' if d['pooled_intervals_separated'] else 'no'} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="awm eval water --json for each bundle")
    r.add_argument("bundles", nargs="+", type=Path)
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--trials", type=int, default=200)
    r.add_argument("--seed", type=int, default=20000)
    r.add_argument("--jobs", type=int, default=2)
    r.add_argument("--scene", default="hard")
    r.add_argument("--awm", type=Path, default=REPO / "target" / "release" / "awm")
    r.add_argument("--eval-arg", action="append", default=[], help="passed on to awm eval water (repeatable)")
    t = sub.add_parser("table", help="the table of the reports in a folder")
    t.add_argument("results", type=Path)
    t.add_argument("--json", type=Path, help="write the summary here")
    t.add_argument("--markdown", type=Path, help="write the table here")
    a = ap.parse_args(argv)
    try:
        if a.cmd == "run":
            if a.trials < 1:
                raise ValueError(f"--trials {a.trials}: at least 1")
            run(a.bundles, a.out, a.trials, a.seed, a.jobs, a.scene, a.awm, a.eval_arg,
                log=lambda *x: print(*x, file=sys.stderr, flush=True))
            return 0
        s = summarise(load_reports(a.results))
    except (ValueError, RuntimeError, OSError) as e:
        print(f"error: thesis {a.cmd}: {e}", file=sys.stderr)
        return 1
    text = markdown(s)
    print(text, end="")
    if a.json:
        a.json.write_text(json.dumps(s, indent=1) + "\n")
    if a.markdown:
        a.markdown.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
