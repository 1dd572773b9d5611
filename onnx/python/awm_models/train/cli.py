"""`python -m awm_models.train --dataset DIR --out BUNDLE`: the command line."""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch

from ..water.data import find_binary
from ..water.export import export_bundle
from ..water.training import PRESETS, TrainConfig
from . import dataset as rds
from . import distributed
from .episodes import FRAME_COND, compute_features, load_episodes
from .stages import LAGGED_EPISODES, train

NOTES = ("Trained from a recorded dataset (awm record: LeRobot v3.0 frames + WAV audio) with "
         "`python -m awm_models.train`, no privileged labels: the operator's recorded actions, the "
         "recordings' audio, camera and arm state. The policy reads current and predicted future audio "
         "latents, the camera image and (unless trained with --no-tool-position) the tool position.")


# The bundled water recipe's policy settings that need no privileged label (onnx/models/water's
# manifest: `--policy-obs-depth 2 --policy-future-dropout 0.25`): the depth per size, the dropout
# at both.
POLICY_OBS_DEPTH = {"realtime": 2, "tiny": 0}
POLICY_FUTURE_DROPOUT = 0.25
# The autoencoder's label-free pitch auxiliary (stages.feature_pitch_labels) at the sim recipe's
# weight: on a 100-episode recording it took `awm eval water` from 11 to 24 of 30 (seeds 0, 1) and a
# linear probe of the latents' pitch from 13.2 % to 5.0 % median error (water/README.md,
# "Teaching it by demonstration"). Off at the tiny size (the CI smoke runs: a few steps).
AE_PITCH_WEIGHT = {"realtime": 1.0, "tiny": 0.0}


def config(size: str, steps: int | None, ae: int | None, wm: int | None, pol: int | None,
           batch: int | None, seed: int, lr: float | None, policy_obs_depth: int | None = None,
           policy_future_dropout: float | None = None, ae_pitch_weight: float | None = None) -> TrainConfig:
    """The size's defaults (realtime: the water trainer's bundled run; tiny: its smoke preset),
    without the water-only supervision (the simulator's pitch labels, release-phase weights), with
    the bundled recipe's policy depth and future dropout and the label-free pitch auxiliary's
    weight (`AE_PITCH_WEIGHT`) unless given."""
    if size == "realtime":
        tc = TrainConfig()
    elif size == "tiny":
        tc = PRESETS["smoke"]
    else:
        raise ValueError(f"--size {size!r}: realtime or tiny")
    depth = POLICY_OBS_DEPTH[size] if policy_obs_depth is None else policy_obs_depth
    dropout = POLICY_FUTURE_DROPOUT if policy_future_dropout is None else policy_future_dropout
    if depth < 0:
        raise ValueError(f"--policy-obs-depth {depth}: at least 0 (0: the model configuration's)")
    if ae_pitch_weight is None:
        ae_pitch_weight = AE_PITCH_WEIGHT[size]
    if not (0.0 <= ae_pitch_weight < float("inf")):
        raise ValueError(f"--ae-pitch-weight {ae_pitch_weight}: a finite number, at least 0")
    tc = dataclasses.replace(tc, ae_pitch_weight=ae_pitch_weight, release_weight=1.0, frame_cond=FRAME_COND, seed=seed,
                             policy_obs_depth=depth, policy_future_dropout=dropout)
    over = {}
    for key, v in (("ae_steps", ae), ("wm_steps", wm), ("policy_steps", pol)):
        if v is not None or steps is not None:
            over[key] = v if v is not None else steps
    if batch is not None:
        over.update(ae_batch=batch, wm_batch=batch, policy_batch=batch)
    if lr is not None:
        over["lr"] = lr
    for key, v in over.items():
        if key.endswith("_steps") and v < 1 or key.endswith("_batch") and v < 1:
            raise ValueError(f"{key} {v}: at least 1")
    return dataclasses.replace(tc, **over)


def parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m awm_models.train", description=__doc__)
    p.add_argument("--dataset", type=Path, required=True, help="a dataset folder written by awm record")
    p.add_argument("--out", type=Path, required=True, help="the bundle folder to write")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--size", default="realtime", choices=("realtime", "tiny"))
    p.add_argument("--steps", type=int, help="steps of every stage (default: the size's)")
    p.add_argument("--ae-steps", type=int)
    p.add_argument("--wm-steps", type=int)
    p.add_argument("--policy-steps", type=int)
    p.add_argument("--batch", type=int, help="global batch of every stage (default: the size's)")
    p.add_argument("--micro-batches", type=int, default=1,
                   help="micro-batches per process and step (gradient accumulation); the global batch "
                        "is split into processes x micro-batches")
    p.add_argument("--lr", type=float)
    p.add_argument("--policy-obs-depth", type=int,
                   help="transformer blocks of policy_obs (0: the model configuration's; default: realtime 2, tiny 0)")
    p.add_argument("--policy-future-dropout", type=float,
                   help="probability that a policy sample's predicted future is zeroed, so the policy also "
                        "reads the present (default 0.25, the bundled water recipe's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--awm", type=Path, help="the awm binary (default: target/release/awm, built by cargo)")
    p.add_argument("--work", type=Path, help="features and calibration (default: a temporary folder)")
    p.add_argument("--no-tool-position", action="store_true",
                   help="the policy without the recorded tool position (policy_obs without the optional input)")
    p.add_argument("--change-weight", type=float, default=1.0,
                   help="draw the policy's ticks whose recorded chunk holds a change of command (a press, a "
                        "release) this many times as often as the others (label-free; default 1: uniform)")
    p.add_argument("--policy-labels", default="success,unlabelled",
                   help="episode labels (awm/label) the policy imitates, comma-separated; the audio "
                        "models learn from every episode (default: success,unlabelled)")
    p.add_argument("--lagged-episodes", default="train", choices=LAGGED_EPISODES,
                   help="the episodes recorded with a teleop lag (awm/teleop/lag_ms > 0): train: the policy "
                        "imitates them when labelled as --policy-labels says or failure (the lag's doing; the "
                        "labels are the operator's corrections), never device_lost; labels: selected by "
                        "--policy-labels like the others (default: train)")
    p.add_argument("--ae-pitch-weight", type=float,
                   help="weight of the autoencoder's auxiliary regression of each latent token's pitch, taken "
                        "from the recorded features themselves (label-free; stages.feature_pitch_labels); "
                        "0: off (default: 1 at the realtime size, 0 at tiny)")
    p.add_argument("--save-state", type=Path, help="also write the trained modules' state dicts here")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    if args.micro_batches < 1:
        raise SystemExit(f"--micro-batches {args.micro_batches}: at least 1")
    if not (args.change_weight >= 1.0 and args.change_weight < float("inf")):
        raise ValueError(f"--change-weight {args.change_weight}: a finite number, at least 1")
    tc = config(args.size, args.steps, args.ae_steps, args.wm_steps, args.policy_steps, args.batch,
                args.seed, args.lr, args.policy_obs_depth, args.policy_future_dropout, args.ae_pitch_weight)
    dd = distributed.setup(args.device)
    log = print if dd.main else (lambda *a, **k: None)
    tmp = None
    try:
        t_start = time.perf_counter()
        ds = rds.load(args.dataset)
        # Rank 0 computes the calibration and the features (the same for every rank) into a
        # folder every rank reads.
        if dd.main:
            awm = find_binary("awm", args.awm)
            if args.work is None:
                tmp = tempfile.mkdtemp(prefix="awm-train-")
            work = args.work or Path(tmp)
            calib = compute_features(ds, work, awm)
            log(f"calibration and features via {awm}")
        work = Path(dd.broadcast(str(work) if dd.main else None))
        dd.barrier()
        calib = work / "calib.toml"
        episodes = load_episodes(ds, work, tc.cfg, log)
        torch.manual_seed(tc.seed)
        result = train(episodes, tc, dd, args.micro_batches, log, tool_position=not args.no_tool_position,
                       policy_labels=tuple(x.strip() for x in args.policy_labels.split(",") if x.strip()),
                       change_weight=args.change_weight, lagged_episodes=args.lagged_episodes)
        if dd.main:
            rec = result["record"]
            rec["dataset"] = ds.summary()
            rec["wall_s"] = round(time.perf_counter() - t_start, 1)
            cmd = "python -m awm_models.train " + shlex.join(sys.argv[1:] if argv is None else argv)
            manifest = export_bundle(result["models"], tc.cfg, args.out, variant="lookahead", seed=tc.seed,
                                     command=cmd, dataset=ds.summary(), calib=calib, training=rec,
                                     notes=NOTES, frame_cond=FRAME_COND)
            if args.save_state:
                torch.save({k: v.state_dict() for k, v in result["models"].items()}, args.save_state)
            log(f"bundle: {args.out} ({manifest['total_bytes'] / 1e6:.1f} MB), "
                f"{rec['wall_s']:.0f} s; losses " +
                json.dumps({k: v["final"] for k, v in rec["stages"].items() if "final" in v}))
        dd.barrier()
    finally:
        distributed.teardown(dd)
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


def run(argv: list[str] | None = None) -> int:
    """`main` with a bad dataset, a missing binary or a bad setting as one line on stderr and exit
    status 2 (`python -m awm_models.train`)."""
    try:
        return main(argv)
    except (ValueError, FileNotFoundError, RuntimeError) as e:  # DatasetError is a ValueError
        print(f"error: {e}", file=sys.stderr)
        return 2
