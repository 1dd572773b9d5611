#!/usr/bin/env python3
"""Pictures of one recorded water trial (`awm eval water --record DIR`, water/README.md,
"Pictures"):

* spectrogram.png — per column one tick of the trial: the true future spectrogram (what the
  microphone heard in the 2.56 s after the tick, through the daemon's front end) above the world
  model's prediction of it at that tick, like Fig. 2 of the paper;
* timeline.png — the water level with the success band, the button and the flow, and the
  commanded velocity, against time.

    .venv/bin/python water/python/plot_water.py REC/trial-000-seed-10000 [--out DIR] [--columns 5]

Needs NumPy and matplotlib (both in onnx/python/requirements.txt).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np


def status_text(outcome: dict) -> str:
    """`success`, `overflow`, `time-limit`, ... from trial.json's outcome status."""
    s = outcome.get("status")
    if isinstance(s, dict):
        return "; ".join(f"{k} ({v})" for k, v in s.items())
    return str(s)


def load_trial(folder: Path) -> dict:
    """The files of one recorded trial, as arrays."""
    folder = Path(folder)
    missing = [n for n in ("features.npy", "predictions.npy", "predictions.csv", "timeline.csv", "trial.json")
               if not (folder / n).is_file()]
    if missing:
        raise FileNotFoundError(f"{folder}: not a recorded trial (missing {', '.join(missing)}); "
                                f"record one with `awm eval water --record DIR`")
    with open(folder / "predictions.csv") as f:
        rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    with open(folder / "timeline.csv") as f:
        reader = csv.DictReader(f)
        cols = {k: [] for k in reader.fieldnames or []}
        for r in reader:
            for k, v in r.items():
                cols[k].append(float(v))
    preds = np.load(folder / "predictions.npy")
    if preds.shape[0] != len(rows):
        raise ValueError(f"{folder}: predictions.npy has {preds.shape[0]} rows, predictions.csv {len(rows)}")
    return {
        "features": np.load(folder / "features.npy"),
        "predictions": preds,
        "rows": rows,
        "timeline": {k: np.asarray(v) for k, v in cols.items()},
        "meta": json.loads((folder / "trial.json").read_text()),
    }


def truth_at(features: np.ndarray, frames_written: int, t_out: int) -> np.ndarray:
    """The true future of a tick: frames `frames_written ..` of the trial, NaN past its end."""
    out = np.full((t_out, features.shape[1]), np.nan, np.float32)
    n = int(frames_written)
    real = max(0, min(t_out, features.shape[0] - n))
    out[:real] = features[n:n + real]
    return out


def pick_columns(trial: dict, columns: int) -> list[int]:
    """Rows of predictions.npy to show: evenly spread over the ticks before the release (where
    the prediction matters), or over all of them when the button was never released."""
    rows = trial["rows"]
    release = trial["meta"]["outcome"].get("release_time_s")
    last = len(rows) - 1
    if release is not None:
        before = [i for i, r in enumerate(rows) if r["deadline_s"] <= release]
        if before:
            last = before[-1]
    if last < 0:
        return []
    return sorted(set(np.linspace(0, last, min(columns, last + 1)).round().astype(int).tolist()))


def plot_spectrograms(trial: dict, out: Path, columns: int = 5) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    picks = pick_columns(trial, columns)
    if not picks:
        raise ValueError("the recording has no predictions (no tick ran the models)")
    t_out = trial["predictions"].shape[1]
    fig, axes = plt.subplots(2, len(picks), figsize=(2.6 * len(picks), 5.2), squeeze=False,
                             constrained_layout=True)
    im = None
    for c, k in enumerate(picks):
        row = trial["rows"][k]
        truth = truth_at(trial["features"], row["frames_written"], t_out)
        pred = trial["predictions"][k]
        mse = float(np.nanmean((pred - truth) ** 2)) if np.isfinite(truth).any() else float("nan")
        for r, (img, name) in enumerate(((truth, "true future"), (pred, "predicted"))):
            ax = axes[r][c]
            im = ax.imshow(img.T, origin="lower", aspect="auto", vmin=-1, vmax=1, cmap="magma",
                           extent=(0, t_out * 0.01, 0, img.shape[1]))
            ax.set_title(f"t = {row['deadline_s']:.2f} s: {name}" + (f"\nMSE {mse:.3f}" if r else ""),
                         fontsize=8)
            ax.set_xlabel("seconds ahead", fontsize=7)
            if c == 0:
                ax.set_ylabel("mel bin", fontsize=7)
            ax.tick_params(labelsize=6)
    meta = trial["meta"]
    fig.suptitle(f"water trial {meta.get('trial')} (seed {meta['seed']}): {status_text(meta['outcome'])}; "
                 f"true vs world-model future spectrogram (normalised log-mel), models {Path(meta.get('models', '')).name}",
                 fontsize=9)
    fig.colorbar(im, ax=axes, shrink=0.6, label="normalised log-mel")
    path = Path(out) / "spectrogram.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_timeline(trial: dict, out: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tl, meta = trial["timeline"], trial["meta"]
    t = tl["t_s"]
    fig, (a, b, c) = plt.subplots(3, 1, figsize=(9, 6.5), sharex=True, constrained_layout=True)
    a.axhspan(0.9, 1.0, color="tab:green", alpha=0.15, label="success band 90–100 %")
    a.plot(t, tl["level"], color="tab:blue", label="level")
    a.axhline(1.0, color="tab:red", lw=0.8, ls="--", label="brim")
    release = meta["outcome"].get("release_time_s")
    for ax in (a, b, c):
        if release is not None:
            ax.axvline(release, color="k", lw=0.8, ls=":")
    a.set_ylabel("level (fraction)")
    a.legend(fontsize=7, loc="upper left")
    b.step(t, tl["button_pressed"], where="post", label="button pressed")
    b.step(t, tl["flowing"] * 0.9, where="post", label="water flowing (×0.9)")
    b.set_ylim(-0.1, 1.1)
    b.set_ylabel("state")
    b.legend(fontsize=7, loc="upper left")
    for k, name in (("cmd_vx", "vx"), ("cmd_vy", "vy"), ("cmd_vz", "vz")):
        c.plot(t, tl[k], label=name, lw=1)
    c.set_ylabel("commanded velocity (m/s)")
    c.set_xlabel("time (s)" + ("; dotted: release" if release is not None else ""))
    c.legend(fontsize=7, loc="upper left")
    lr = meta["outcome"].get("level_at_release")
    fig.suptitle(f"water trial {meta.get('trial')} (seed {meta['seed']}): {status_text(meta['outcome'])}; "
                 f"level at the last release {'-' if lr is None else f'{lr:.3f}'}; "
                 f"models {Path(meta.get('models', '')).name}", fontsize=9)
    path = Path(out) / "timeline.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("trial", type=Path, help="a trial folder of `awm eval water --record DIR`")
    ap.add_argument("--out", type=Path, help="where the PNGs go (default: the trial folder)")
    ap.add_argument("--columns", type=int, default=5, help="ticks shown in spectrogram.png")
    a = ap.parse_args(argv)
    try:
        trial = load_trial(a.trial)
        out = a.out or a.trial
        out.mkdir(parents=True, exist_ok=True)
        for p in (plot_spectrograms(trial, out, a.columns), plot_timeline(trial, out)):
            print(p)
    except (FileNotFoundError, ValueError) as e:
        print(f"plot_water: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
