#!/usr/bin/env python3
"""Trains the water-filling models from awm-water-demos demonstrations and exports them to the
ONNX contract: the world-model policy (--out) and the no-lookahead baseline (--baseline-out).

    # the bundled models (≈ 20 min on 2 cores; onnx/python/README.md, "Training on the water scene")
    nice -n 19 .venv/bin/python onnx/python/train_water.py train --episodes 100 --seed 0 \\
        --out onnx/models/water --baseline-out onnx/models/water-baseline

    # offline check on held-out seeds: world-model prediction vs trivial predictors, release timing
    .venv/bin/python onnx/python/train_water.py check --models onnx/models/water \\
        --baseline onnx/models/water-baseline --episodes 20 --seed 1000

`train` generates the demonstrations with target/{release,debug}/awm-water-demos unless --demos
names a folder, computes the features with `awm calib audio` + `awm fbank` (the daemon's front
end; --awm PATH, else target/release/awm, else target/debug/awm), trains, and writes each bundle:
the six graphs (awm.trained = "true"), calib.toml, training.json (loss curves), manifest.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import shlex
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402

from awm_models import water  # noqa: E402
from awm_models.contract import validate_file  # noqa: E402


# The bundled models' demonstrations: a third of the episodes release late by 0.1-0.8 s.
LATE_RELEASE_FRACTION = 0.35
LATE_RELEASE_S = (0.1, 0.8)
# ... and the policies train on 100 further episodes (cross-fitting, water.train).
POLICY_EPISODES = 100


def rel(p: Path) -> str:
    p = Path(p).resolve()
    try:
        return p.relative_to(water.REPO).as_posix()
    except ValueError:
        return p.as_posix()


def cmd_train(a: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    torch.set_num_threads(a.threads)
    tc = water.PRESETS[a.preset]
    overrides = {k: getattr(a, k) for k in ("ae_steps", "wm_steps", "policy_steps", "release_weight", "ae_pitch_weight")
                 if getattr(a, k) is not None}
    if a.policy_obs_deltas:
        overrides["policy_obs_deltas"] = True
    if a.train_seed is not None:
        overrides["seed"] = a.train_seed
    tc = dataclasses.replace(tc, **overrides)
    cfg = tc.cfg
    awm = water.find_binary("awm", a.awm)
    log = functools.partial(print, flush=True)
    with tempfile.TemporaryDirectory(prefix="awm-train-water-") as tmp:
        work = Path(a.work) if a.work else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        if a.demos:
            demos = Path(a.demos)
            demos_cmd = None
        else:
            demos = work / "demos"
            demos_cmd = water.generate_demos(demos, a.episodes, a.seed, a.image_size, a.tail_s,
                                             water.find_binary("awm-water-demos", a.demos_bin) if a.demos_bin else None,
                                             a.late_release_fraction, a.late_release_s)
            log(f"generated {a.episodes} episodes (seeds {a.seed}..{a.seed + a.episodes - 1}) in "
                f"{time.perf_counter() - t_start:.0f} s")
        calib = water.calibrate(demos, work / "calib.toml", awm)
        episodes = water.load_demos(demos, calib, awm, work / "features", cfg, log)
        policy_episodes, pol_ds = None, None
        if a.policy_episodes > 0:
            # Cross-fitting: the policies train on another set of episodes (the next seeds), with
            # the world model's predictions of futures it has not seen; normalised with the
            # first set's calibration, as the daemon would.
            pol_seed = a.seed + a.episodes if not a.demos else a.policy_seed
            pdemos = work / "policy-demos"
            water.generate_demos(pdemos, a.policy_episodes, pol_seed, a.image_size, a.tail_s,
                                 water.find_binary("awm-water-demos", a.demos_bin) if a.demos_bin else None,
                                 a.late_release_fraction, a.late_release_s)
            policy_episodes = water.load_demos(pdemos, calib, awm, work / "policy-features", cfg, log)
            pol_ds = {"seeds": [pol_seed, pol_seed + a.policy_episodes - 1], "episodes": a.policy_episodes,
                      "ticks": int(sum(e.frames.shape[0] for e in policy_episodes))}
            log(f"policy demonstrations: {a.policy_episodes} episodes (seeds {pol_seed}..{pol_seed + a.policy_episodes - 1})")
        ds_meta = json.loads((demos / "dataset.json").read_text())
        dataset = {
            "generator": "awm-water-demos",
            "seed": ds_meta["seed"],
            "episodes": len(episodes),
            "seeds": [e.seed for e in episodes][:1] + [e.seed for e in episodes][-1:],
            "successes": ds_meta["successes"],
            "late_release": ds_meta.get("late_release"),
            "perturbed": ds_meta.get("perturbed", 0),
            "image_size": ds_meta["image_size"],
            "tail_s": ds_meta["tail_s"],
            "ticks": int(sum(e.frames.shape[0] for e in episodes)),
            "training_ticks": int(sum(len(e.train_ticks) for e in episodes)),
            "command": (f"awm-water-demos --episodes {len(episodes)} --seed {ds_meta['seed']} "
                        f"--image-size {ds_meta['image_size']} --tail-s {ds_meta['tail_s']}" +
                        (f" --late-release-fraction {lr['fraction']} --late-release-s {lr['min_s']},{lr['max_s']}"
                         if (lr := ds_meta.get("late_release")) and lr["fraction"] > 0 else "")),
            "features": "awm calib audio DEMOS --out calib.toml; awm fbank audio.wav --calib calib.toml",
        }
        if pol_ds:
            dataset["policy_demos"] = pol_ds
        result = water.train(episodes, tc, log, policy_episodes)
        train_wall = time.perf_counter() - t_start

        argv = ["nice", "-n", "19", ".venv/bin/python", "onnx/python/train_water.py", "train"]
        argv += ["--demos", a.demos] if a.demos else ["--episodes", str(a.episodes), "--seed", str(a.seed)]
        if not a.demos and a.image_size != 112:
            argv += ["--image-size", str(a.image_size)]
        if not a.demos and a.tail_s != 3.0:
            argv += ["--tail-s", str(a.tail_s)]
        if not a.demos and a.late_release_fraction != LATE_RELEASE_FRACTION:
            argv += ["--late-release-fraction", str(a.late_release_fraction)]
        if not a.demos and tuple(a.late_release_s) != LATE_RELEASE_S:
            argv += ["--late-release-s", ",".join(map(str, a.late_release_s))]
        if a.policy_episodes != POLICY_EPISODES:
            argv += ["--policy-episodes", str(a.policy_episodes)]
        if a.demos and a.policy_episodes > 0:
            argv += ["--policy-seed", str(a.policy_seed)]
        if a.preset != "bundled":
            argv += ["--preset", a.preset]
        for k, v in overrides.items():
            argv += [f"--{k.replace('_', '-')}"] if v is True else \
                [f"--{'train-seed' if k == 'seed' else k.replace('_', '-')}", str(v)]
        argv += ["--out", rel(a.out)]
        if a.baseline_out:
            argv += ["--baseline-out", rel(a.baseline_out)]
        command = shlex.join(argv)
        record = dict(result["record"], command=command, dataset=dataset,
                      wall_s_training=round(train_wall, 1), threads=a.threads)
        m, pols = result["models"], result["policies"]
        bundles = [(Path(a.out), "lookahead", pols["lookahead"], water.LOOKAHEAD_NOTES)]
        if a.baseline_out:
            bundles.append((Path(a.baseline_out), "no_lookahead", pols["no_lookahead"], water.BASELINE_NOTES))
        total, cache = 0, {}
        for out, variant, pol, notes in bundles:
            manifest = water.export_bundle({**m, **pol}, cfg, out, variant=variant, seed=tc.seed,
                                           command=command, dataset=dataset, calib=calib,
                                           training=record, notes=notes, cache=cache)
            for graph, g in manifest["graphs"].items():
                validate_file(out / g["file"], graph)
            total += manifest["total_bytes"]
            log(f"{variant}: {len(manifest['graphs'])} graphs, {manifest['total_bytes'] / 1e6:.2f} MB -> {out}")
    log(f"done in {time.perf_counter() - t_start:.0f} s (training {train_wall:.0f} s); "
        f"bundles {total / 1e6:.2f} MB")
    if total > water.MAX_BUNDLE_BYTES:
        print(f"error: bundles are {total} bytes, over {water.MAX_BUNDLE_BYTES}", file=sys.stderr)
        return 1
    return 0


def cmd_check(a: argparse.Namespace) -> int:
    from awm_models import water_check

    t0 = time.perf_counter()
    awm = water.find_binary("awm", a.awm)
    bundles = [Path(a.models)] + ([Path(a.baseline)] if a.baseline else [])
    report = {"command": shlex.join(["onnx/python/train_water.py", *sys.argv[2:]]) if a.argv is None else a.argv,
              "seeds": [a.seed, a.seed + a.episodes - 1], "bundles": {}}
    with tempfile.TemporaryDirectory(prefix="awm-check-water-") as tmp:
        work = Path(a.work) if a.work else Path(tmp)
        demos = Path(a.demos) if a.demos else work / "demos"
        if not a.demos:
            water.generate_demos(demos, a.episodes, a.seed, a.image_size, a.tail_s)
        for b in bundles:
            manifest = json.loads((b / "manifest.json").read_text())
            cfg = water.MODEL_CONFIGS[manifest["model_config"]]
            episodes = water.load_demos(demos, b / "calib.toml", awm, work / f"features-{b.name}", cfg,
                                        log=lambda *_: None)
            print(f"{b}: {len(episodes)} held-out episodes")
            r = water_check.check(b, episodes, seed=a.noise_seed, log=functools.partial(print, flush=True),
                                  wm_metrics=(b == bundles[0]))
            report["bundles"][b.name] = r
            if r["world_model"]:
                wmr = r["world_model"]
                print(f"{b.name}: world-model MSE over {wmr['ticks_compared']} ticks: " +
                      ", ".join(f"{k} {v:.4f}" for k, v in wmr["mse"].items()))
                for h, p in wmr["pitch"].items():
                    print(f"  pitch {h}: MAE world model {p['mae_hz_world_model']:.0f} Hz vs repeat-last "
                          f"{p['mae_hz_repeat_last']:.0f} Hz (n {p['n']}; true rise {p['mean_true_rise_hz']:.0f} Hz, "
                          f"predicted {p['mean_predicted_rise_hz']:.0f} Hz, corr {p['trend_corr']:.2f})")
            if ap_ := r.get("autoencoder_pitch"):
                print(f"  autoencoder pitch over {ap_['ticks']} flowing ticks: features "
                      f"{100 * ap_['features_median_rel_err']:.1f} % (median error), reconstruction "
                      f"{100 * ap_['reconstruction_median_rel_err']:.1f} % ({100 * ap_['reconstruction_off_by_10pc']:.0f} % "
                      f"off by > 10 %), linear probe of the latents "
                      f"{100 * ap_.get('probe_median_rel_err', float('nan')):.1f} % "
                      f"({100 * ap_.get('probe_off_by_10pc', float('nan')):.0f} % off by > 10 %)")
                for h, q in ap_.get("predicted", {}).items():
                    print(f"    probe of the predicted pitch {h}: world model {100 * q['world_model_median_rel_err']:.1f} % "
                          f"vs repeat-last {100 * q['repeat_last_median_rel_err']:.1f} % (median error, n {q['n']})")
            for key in ("release_expert_frame_cond", "release_own_frame_cond"):
                rel = r[key]
                print(f"  {key}: {rel['released']}/{r['episodes']} released, mean |error| "
                      f"{rel['mean_abs_error_s']} s (mean {rel['mean_error_s']}, max {rel['max_abs_error_s']}), "
                      f"proxy successes {rel['proxy_successes']}/{r['episodes']}, chunk RMSE "
                      f"{rel['chunk_rmse_mps']:.4f} m/s", flush=True)
    report["wall_s"] = round(time.perf_counter() - t0, 1)
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=1) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train and export")
    t.add_argument("--demos", help="an existing awm-water-demos folder (else generated)")
    t.add_argument("--episodes", type=int, default=100)
    t.add_argument("--seed", type=int, default=0, help="dataset seed: episode i uses seed + i")
    t.add_argument("--image-size", type=int, default=112)
    t.add_argument("--tail-s", type=float, default=3.0)
    t.add_argument("--late-release-fraction", type=float, default=LATE_RELEASE_FRACTION,
                   help="fraction of demonstrations with a late release (DART-style; water/README.md)")
    t.add_argument("--late-release-s", type=lambda x: tuple(float(v) for v in x.split(",")),
                   default=LATE_RELEASE_S, help="the late release's delay range, s: MIN,MAX")
    t.add_argument("--preset", choices=sorted(water.PRESETS), default="bundled")
    t.add_argument("--ae-steps", type=int)
    t.add_argument("--wm-steps", type=int)
    t.add_argument("--policy-steps", type=int)
    t.add_argument("--train-seed", type=int)
    t.add_argument("--release-weight", type=float,
                   help="sampling weight of the policy ticks around each release (1: uniform)")
    t.add_argument("--ae-pitch-weight", type=float,
                   help="weight of the autoencoder's auxiliary pitch regression (water.pitch_labels; "
                        "training only, the graphs are unchanged); 0: off")
    t.add_argument("--policy-obs-deltas", action="store_true",
                   help="policy_obs reads each latent token's change from the one before (water.DeltaPolicyObs)")
    t.add_argument("--policy-episodes", type=int, default=POLICY_EPISODES,
                   help="train the policies on this many further episodes (seeds after --seed + "
                        "--episodes), with world-model predictions of unseen futures; 0: on the "
                        "world model's own training episodes")
    t.add_argument("--policy-seed", type=int, default=100000,
                   help="with --demos: the first seed of the policy episodes")
    t.add_argument("--threads", type=int, default=1,
                   help="torch threads (1: as fast as 2 on the shared 2-core machine, measured)")
    t.add_argument("--awm", help="the awm binary (default target/release/awm, else target/debug/awm)")
    t.add_argument("--demos-bin", help="the awm-water-demos binary")
    t.add_argument("--work", help="keep intermediate files (demos, features, calib) here")
    t.add_argument("--out", type=Path, required=True, help="the lookahead bundle's folder")
    t.add_argument("--baseline-out", type=Path, help="the no-lookahead baseline bundle's folder")
    t.set_defaults(func=cmd_train)
    c = sub.add_parser("check", help="offline check on held-out seeds")
    c.add_argument("--models", required=True, help="the lookahead bundle")
    c.add_argument("--baseline", help="the no-lookahead bundle")
    c.add_argument("--demos", help="an existing held-out demos folder (else generated)")
    c.add_argument("--episodes", type=int, default=20)
    c.add_argument("--seed", type=int, default=1000)
    c.add_argument("--image-size", type=int, default=112)
    c.add_argument("--tail-s", type=float, default=3.0)
    c.add_argument("--noise-seed", type=int, default=0)
    c.add_argument("--awm")
    c.add_argument("--work")
    c.add_argument("--json", help="write the full report here")
    c.set_defaults(func=cmd_check, argv=None)
    a = ap.parse_args(argv)
    return a.func(a)


if __name__ == "__main__":
    sys.exit(main())
