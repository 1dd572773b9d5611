#!/usr/bin/env python3
"""Trains the water-filling models from awm-water-demos demonstrations and exports them to the
ONNX contract: the world-model policy (--out) and the no-lookahead baseline (--baseline-out).

    # the bundled models (≈ 25 min on 2 cores; onnx/python/README.md, "Training on the water scene")
    nice -n 19 .venv/bin/python onnx/python/train_water.py train --episodes 100 --seed 0 \\
        --ae-pitch-weight 1.0 --policy-obs-depth 2 --frame-cond hold --policy-future-dropout 0.25 \\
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

from awm_models import ensemble, water  # noqa: E402
from awm_models.contract import validate_file  # noqa: E402


# The bundled models' demonstrations: a third of the episodes release late by 0.1-0.8 s.
LATE_RELEASE_FRACTION = 0.35
LATE_RELEASE_S = (0.1, 0.8)
# Early releases with a top-up (--early-release-fraction, off unless asked): the water stops here.
EARLY_RELEASE_LEVEL = (0.7, 0.88)
# ... and the policies train on 100 further episodes (cross-fitting, water.train).
POLICY_EPISODES = 100
# awm-water's scene presets (`awm eval water --list-scenes`).
SCENES = ("default", "shapes", "flow", "hard")
# The delay the expert allows for per scene, ms, unless --expert-delay-ms: what `awm eval water
# --scene hard --expert` gives it (the assumed arm lag's 40 ms dead time + 50 ms time constant +
# the tract latency model's 12.5 ms mean); the other presets add no delay.
SCENE_EXPERT_DELAY_MS = {"hard": 102.5}


def rel(p: Path) -> str:
    p = Path(p).resolve()
    try:
        return p.relative_to(water.REPO).as_posix()
    except ValueError:
        return p.as_posix()


def cmd_train(a: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    if not (a.out or a.baseline_out or a.present_out):
        print("error: train: give --out, --baseline-out, --present-out or several (the bundles to write)",
              file=sys.stderr)
        return 2
    delay_ms = SCENE_EXPERT_DELAY_MS.get(a.scene, 0.0) if a.expert_delay_ms is None else a.expert_delay_ms
    if not 0.0 <= delay_ms <= 1000.0:
        print(f"error: train: --expert-delay-ms {delay_ms}: in [0, 1000]", file=sys.stderr)
        return 2
    from awm_models.water.training import resolve_device

    try:
        device = resolve_device(a.device)
    except ValueError as e:
        print(f"error: train: --device {a.device}: {e}", file=sys.stderr)
        return 2
    torch.set_num_threads(a.threads)
    tc = water.PRESETS[a.preset]
    overrides = {k: getattr(a, k) for k in ("model", "ae_steps", "wm_steps", "policy_steps", "ae_batch", "wm_batch",
                                            "policy_batch", "max_ticks", "release_weight", "ae_pitch_weight",
                                            "policy_train_seed", "policy_members", "policy_obs_depth",
                                            "release_rate_power", "policy_future_dropout", "policy_future")
                 if getattr(a, k) is not None}
    if a.policy_obs_deltas:
        overrides["policy_obs_deltas"] = True
    if a.policy_tool_position:
        overrides["policy_tool_position"] = True
    if a.frame_cond is not None:
        overrides["frame_cond"] = a.frame_cond
    if a.train_seed is not None:
        overrides["seed"] = a.train_seed
    if a.policy_jobs < 1:
        print(f"error: train: --policy-jobs {a.policy_jobs}: at least 1", file=sys.stderr)
        return 2
    try:
        tc = dataclasses.replace(tc, **overrides)
    except ValueError as e:
        print(f"error: train: {e}", file=sys.stderr)
        return 2
    cfg = tc.cfg
    awm = water.find_binary("awm", a.awm)
    log = functools.partial(print, flush=True)
    pretrained = water.load_checkpoint(Path(a.resume)) if a.resume else None
    if pretrained is not None:
        water.check_resumable(pretrained, tc)
    with tempfile.TemporaryDirectory(prefix="awm-train-water-") as tmp:
        work = Path(a.work) if a.work else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        if pretrained is not None:
            # The autoencoder and world model come from the checkpoint, and so do their
            # normalisation and the description of their demonstrations.
            calib = work / "calib.toml"
            calib.write_text(pretrained["calib"])
            episodes, ds_meta = [], pretrained["dataset_meta"]
        else:
            if a.demos:
                demos = Path(a.demos)
            else:
                demos = work / "demos"
                water.generate_demos(demos, a.episodes, a.seed, a.image_size, a.tail_s,
                                     water.find_binary("awm-water-demos", a.demos_bin) if a.demos_bin else None,
                                     a.late_release_fraction, a.late_release_s,
                                     a.early_release_fraction, a.early_release_level, a.early_release_labels,
                                     a.scene, delay_ms)
                log(f"generated {a.episodes} episodes (seeds {a.seed}..{a.seed + a.episodes - 1}) in "
                    f"{time.perf_counter() - t_start:.0f} s")
            calib = water.calibrate(demos, work / "calib.toml", awm)
            episodes = water.load_demos(demos, calib, awm, work / "features", cfg, log, tc.frame_cond)
            ds_meta = json.loads((demos / "dataset.json").read_text())
        policy_episodes, pol_ds = None, None
        if a.policy_episodes > 0:
            # Cross-fitting: the policies train on another set of episodes (the next seeds), with
            # the world model's predictions of futures it has not seen; normalised with the
            # first set's calibration, as the daemon would.
            if a.policy_seed is not None:
                pol_seed = a.policy_seed
            elif pretrained is not None:  # the seeds after the checkpoint's own episodes
                pol_seed = ds_meta["seed"] + len(ds_meta["episodes"])
            else:
                pol_seed = a.seed + a.episodes if not a.demos else 100000
            pdemos = work / "policy-demos"
            pol_early = (a.early_release_fraction if a.policy_early_release_fraction is None
                         else a.policy_early_release_fraction)
            water.generate_demos(pdemos, a.policy_episodes, pol_seed, a.image_size, a.tail_s,
                                 water.find_binary("awm-water-demos", a.demos_bin) if a.demos_bin else None,
                                 a.late_release_fraction, a.late_release_s,
                                 pol_early, a.early_release_level, a.early_release_labels, a.scene, delay_ms)
            policy_episodes = water.load_demos(pdemos, calib, awm, work / "policy-features", cfg, log, tc.frame_cond)
            pol_ds = {"seeds": [pol_seed, pol_seed + a.policy_episodes - 1], "episodes": a.policy_episodes,
                      "ticks": int(sum(e.frames.shape[0] for e in policy_episodes)),
                      "early_release_fraction": pol_early}
            log(f"policy demonstrations: {a.policy_episodes} episodes (seeds {pol_seed}..{pol_seed + a.policy_episodes - 1})")
        relabelled = []
        for k, rdir in enumerate(a.relabelled or []):
            # DAgger: closed-loop trials of earlier policies, labelled by the expert
            # (`awm eval water --relabel DIR`); policy training only.
            rdir = Path(rdir)
            r_eps = water.load_demos(rdir, calib, awm, work / f"relabelled-features-{k}", cfg, log, tc.frame_cond)
            r_meta = json.loads((rdir / "dataset.json").read_text())
            relabelled.append({"dir": rel(rdir), "episodes": len(r_eps),
                               "seeds": [r_eps[0].seed, r_eps[-1].seed] if r_eps else [],
                               "successes": r_meta.get("successes"), "ticks": int(sum(e.frames.shape[0] for e in r_eps)),
                               "source": r_meta.get("source")})
            policy_episodes = (policy_episodes if policy_episodes is not None else
                               ([] if pretrained is not None else list(episodes))) + r_eps
            log(f"relabelled: {len(r_eps)} episodes from {rdir} ({r_meta.get('successes')} successes)")
        if pretrained is not None and not policy_episodes:
            print("error: --resume needs policy episodes (--policy-episodes or --relabelled)", file=sys.stderr)
            return 2
        dataset = {
            "generator": "awm-water-demos",
            "seed": ds_meta["seed"],
            "episodes": len(ds_meta["episodes"]),
            "seeds": [ds_meta["episodes"][0]["seed"], ds_meta["episodes"][-1]["seed"]],
            "successes": ds_meta["successes"],
            "late_release": ds_meta.get("late_release"),
            "perturbed": ds_meta.get("perturbed", 0),
            "early_release": ds_meta.get("early_release"),
            "early_released": ds_meta.get("early_released", 0),
            "image_size": ds_meta["image_size"],
            "tail_s": ds_meta["tail_s"],
            "scene": a.scene if not a.demos else None,
            "expert": ds_meta.get("expert"),
            "execution_delay_s": ds_meta.get("execution_delay_s", 0.0),
            "ticks": int(sum(e["ticks"] for e in ds_meta["episodes"])),
            "command": (f"awm-water-demos --episodes {len(ds_meta['episodes'])} --seed {ds_meta['seed']} "
                        f"--image-size {ds_meta['image_size']} --tail-s {ds_meta['tail_s']}" +
                        (f" --scene {a.scene}" if not a.demos and a.scene != "default" else "") +
                        (f" --expert-delay-ms {1e3 * d:g}" if (d := ds_meta.get("execution_delay_s", 0.0)) else "") +
                        (f" --late-release-fraction {lr['fraction']} --late-release-s {lr['min_s']},{lr['max_s']}"
                         if (lr := ds_meta.get("late_release")) and lr["fraction"] > 0 else "") +
                        (f" --early-release-fraction {er['fraction']} --early-release-level {er['min_level']},{er['max_level']}"
                         f" --early-release-labels {er.get('labels', 'resumed')}"
                         if (er := ds_meta.get("early_release")) and er["fraction"] > 0 else "")),
            "features": "awm calib audio DEMOS --out calib.toml; awm fbank audio.wav --calib calib.toml",
        }
        if pretrained is None:
            dataset["training_ticks"] = int(sum(len(e.train_ticks) for e in episodes))
        else:
            dataset["training_ticks"] = pretrained["dataset"].get("training_ticks")
        if pol_ds:
            dataset["policy_demos"] = pol_ds
        if relabelled:
            dataset["relabelled"] = relabelled
        variants = tuple(v for v, folder in (("lookahead", a.out), ("no_lookahead", a.baseline_out),
                                             ("present", a.present_out)) if folder)
        log(f"model {tc.model}, training on {device}")
        result = water.train(episodes, tc, log, policy_episodes, pretrained, variants,
                             parallel=a.policy_jobs > 1, device=device)
        if a.checkpoint:
            water.save_checkpoint(result["checkpoint"], Path(a.checkpoint), calib=Path(calib).read_text(),
                                  dataset_meta=ds_meta, dataset={k: v for k, v in dataset.items()
                                                                 if k not in ("policy_demos", "relabelled")})
            log(f"checkpoint (autoencoder, world model) -> {a.checkpoint}")
        train_wall = time.perf_counter() - t_start

        argv = ["nice", "-n", "19", ".venv/bin/python", "onnx/python/train_water.py", "train"]
        if a.resume:
            argv += ["--resume", rel(a.resume)]
        argv += ["--demos", a.demos] if a.demos else ["--episodes", str(a.episodes), "--seed", str(a.seed)]
        if a.scene != "default":
            argv += ["--scene", a.scene]
        if a.expert_delay_ms is not None:
            argv += ["--expert-delay-ms", f"{a.expert_delay_ms:g}"]
        if not a.demos and a.image_size != 112:
            argv += ["--image-size", str(a.image_size)]
        if not a.demos and a.tail_s != 3.0:
            argv += ["--tail-s", str(a.tail_s)]
        if not a.demos and a.late_release_fraction != LATE_RELEASE_FRACTION:
            argv += ["--late-release-fraction", str(a.late_release_fraction)]
        if not a.demos and tuple(a.late_release_s) != LATE_RELEASE_S:
            argv += ["--late-release-s", ",".join(map(str, a.late_release_s))]
        if not a.demos and a.early_release_fraction > 0:
            argv += ["--early-release-fraction", str(a.early_release_fraction)]
        if a.policy_early_release_fraction is not None and a.policy_episodes > 0:
            argv += ["--policy-early-release-fraction", str(a.policy_early_release_fraction)]
        if (not a.demos and a.early_release_fraction > 0) or (a.policy_early_release_fraction or 0) > 0:
            if tuple(a.early_release_level) != EARLY_RELEASE_LEVEL:
                argv += ["--early-release-level", ",".join(map(str, a.early_release_level))]
            if a.early_release_labels != "executed":
                argv += ["--early-release-labels", a.early_release_labels]
        if a.policy_episodes != POLICY_EPISODES:
            argv += ["--policy-episodes", str(a.policy_episodes)]
        if a.policy_seed is not None and a.policy_episodes > 0:
            argv += ["--policy-seed", str(a.policy_seed)]
        if a.preset != "bundled":
            argv += ["--preset", a.preset]
        if a.device != "cpu":
            argv += ["--device", a.device]
        for k, v in overrides.items():
            argv += [f"--{k.replace('_', '-')}"] if v is True else \
                [f"--{'train-seed' if k == 'seed' else k.replace('_', '-')}", str(v)]
        for rdir in a.relabelled or []:
            argv += ["--relabelled", rel(rdir)]
        if a.out:
            argv += ["--out", rel(a.out)]
        if a.baseline_out:
            argv += ["--baseline-out", rel(a.baseline_out)]
        if a.present_out:
            argv += ["--present-out", rel(a.present_out)]
        command = shlex.join(argv)
        record = dict(result["record"], command=command, dataset=dataset,
                      wall_s_training=round(train_wall, 1), threads=a.threads,
                      policy_jobs=min(a.policy_jobs, len(variants)))
        m, pols = result["models"], result["policies"]
        bundles = [(Path(a.out), "lookahead", pols["lookahead"], water.LOOKAHEAD_NOTES)] if a.out else []
        if a.baseline_out:
            bundles.append((Path(a.baseline_out), "no_lookahead", pols["no_lookahead"], water.BASELINE_NOTES))
        if a.present_out:
            bundles.append((Path(a.present_out), "present", pols["present"], water.PRESENT_NOTES))
        total, cache = 0, {}
        for out, variant, pol, notes in bundles:
            manifest = water.export_bundle({**m, **pol}, cfg, out, variant=variant, seed=tc.seed,
                                           command=command, dataset=dataset, calib=calib,
                                           training=record, notes=notes, cache=cache,
                                           frame_cond=tc.frame_cond, policy_cfg=tc.policy_cfg)
            for graph, g in manifest["graphs"].items():
                validate_file(out / g["file"], graph)
            total += manifest["total_bytes"]
            log(f"{variant}: {len(manifest['graphs'])} graphs, {manifest['total_bytes'] / 1e6:.2f} MB -> {out}")
        if a.members_out:
            for variant, ms in result["members"].items():
                for k, pol in enumerate(ms):
                    mout = Path(a.members_out) / f"{variant}-member{k}"
                    water.export_bundle({**m, **pol}, cfg, mout, variant=variant, seed=tc.seed,
                                        command=command, dataset=dataset, calib=calib, training=record,
                                        notes=f"member {k} of the ensemble in "
                                              f"{ {'lookahead': a.out, 'no_lookahead': a.baseline_out}.get(variant, a.present_out)}",
                                        cache=cache, frame_cond=tc.frame_cond, policy_cfg=tc.policy_cfg)
                    log(f"{variant} member {k} -> {mout}")
    log(f"done in {time.perf_counter() - t_start:.0f} s (training {train_wall:.0f} s); "
        f"bundles {total / 1e6:.2f} MB")
    # The size limit is the committed bundles' (onnx/models); the paper configuration's bundles
    # (hundreds of MB) are never committed.
    if total > water.MAX_BUNDLE_BYTES and cfg.name != "paper":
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
            delay_ms = SCENE_EXPERT_DELAY_MS.get(a.scene, 0.0) if a.expert_delay_ms is None else a.expert_delay_ms
            water.generate_demos(demos, a.episodes, a.seed, a.image_size, a.tail_s, scene=a.scene,
                                 expert_delay_ms=delay_ms)
        for b in bundles:
            manifest = json.loads((b / "manifest.json").read_text())
            cfg = water.MODEL_CONFIGS[manifest["model_config"]]
            episodes = water.load_demos(demos, b / "calib.toml", awm, work / f"features-{b.name}", cfg,
                                        log=lambda *_: None, frame_cond=manifest.get("frame_cond", "plan"))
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
                if ck := wmr.get("click"):
                    gt = ck["ground_truth"]
                    print(f"  release click: the detector on the true features found {gt['found_within_2_frames']}/"
                          f"{gt['releases']} within ±2 frames ({gt['spurious_detections']} spurious); predicted within "
                          f"±{ck['tolerance_frames']} frames by world model / repeat-last / decoded true future:")
                    for lead, v in ck["lead_bins"].items():
                        rates = " / ".join("-" if v[k] is None else f"{100 * v[k]:.0f} %"
                                           for k in ("world_model", "repeat_last", "decode_true_future"))
                        print(f"    lead {lead}: {rates} (n {v['n']}; mean score {v['world_model_mean_score'] or 0:.3f}, "
                              f"true future {v['true_future_mean_score'] or 0:.3f})")
                    bh = ck["before_heard"]
                    print(f"    predicted at every tick of its last {bh['window_s']:g} s before it is heard: world model "
                          f"{bh['world_model']}, repeat-last {bh['repeat_last']}, decoded true future "
                          f"{bh['decode_true_future']} (of {bh['releases']} releases)")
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


def cmd_ensemble(a: argparse.Namespace) -> int:
    command = shlex.join([".venv/bin/python", "onnx/python/train_water.py", "ensemble", *map(rel, a.members),
                          "--combine", a.combine, "--out", rel(a.out)])
    try:
        man = ensemble.build_ensemble(a.members, a.out, a.combine, command)
    except ensemble.EnsembleError as e:
        print(f"error: ensemble: {e}", file=sys.stderr)
        return 1
    print(f"{man['policy_members']} members ({a.combine}), {man['total_bytes'] / 1e6:.2f} MB -> {a.out}")
    if man["total_bytes"] > water.MAX_BUNDLE_BYTES:
        print(f"error: the bundle is {man['total_bytes']} bytes, over {water.MAX_BUNDLE_BYTES}", file=sys.stderr)
        return 1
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
    t.add_argument("--early-release-fraction", type=float, default=0.0,
                   help="fraction of other demonstrations that let go early, below the success band, and "
                        "then top up (water/README.md, Demonstrations); 0: none")
    t.add_argument("--early-release-level", type=lambda x: tuple(float(v) for v in x.split(",")),
                   default=EARLY_RELEASE_LEVEL,
                   help="the early release's range of the level the water stops at: MIN,MAX (below 0.9)")
    t.add_argument("--policy-early-release-fraction", type=float,
                   help="the early-release fraction of the policies' demonstrations (--policy-episodes) "
                        "alone; default: --early-release-fraction")
    t.add_argument("--early-release-labels", choices=("executed", "resumed"), default="executed",
                   help="labels while an early release backs off: the executed back-off and top-up, or the "
                        "resumed expert's decision (push back in)")
    t.add_argument("--preset", choices=sorted(water.PRESETS), default="bundled")
    t.add_argument("--model", choices=sorted(water.MODEL_CONFIGS),
                   help="the model configuration (water.MODEL_CONFIGS; default: the preset's, realtime for "
                        "bundled, tiny for smoke); paper: the paper-size models, for a GPU (--device cuda)")
    t.add_argument("--device", default="cpu",
                   help="where the models train: cpu (default), cuda or cuda:N; the export runs on the CPU")
    t.add_argument("--scene", choices=SCENES, default="default",
                   help="the scene preset the demonstrations are recorded in (awm eval water --list-scenes)")
    t.add_argument("--expert-delay-ms", type=float,
                   help="the delay the expert allows for, ms; its executed release lags its decision by it "
                        "(default: 102.5 on --scene hard, as awm eval water --scene hard --expert; else 0)")
    t.add_argument("--policy-future", choices=("predicted", "truth"),
                   help="the future latents the policies train on: the world model's predictions "
                        "(default) or the encoded recorded future (the paper's recipe)")
    t.add_argument("--ae-steps", type=int)
    t.add_argument("--wm-steps", type=int)
    t.add_argument("--policy-steps", type=int)
    t.add_argument("--ae-batch", type=int, help="autoencoder batch (default: the preset's)")
    t.add_argument("--wm-batch", type=int, help="world-model batch (default: the preset's)")
    t.add_argument("--policy-batch", type=int, help="policy batch (default: the preset's)")
    t.add_argument("--max-ticks", type=int,
                   help="train on at most this many ticks of each episode set, evenly spaced (default 0: all; "
                        "a smoke run of --model paper on a CPU)")
    t.add_argument("--train-seed", type=int)
    t.add_argument("--policy-train-seed", type=int,
                   help="the policies' own training seed (initialisation, draws, noise; default: "
                        "--train-seed); a resumed run may change it")
    t.add_argument("--policy-members", type=int,
                   help="train each policy as an ensemble of this many (seeds policy-train-seed + "
                        "1000 k), exported as one graph set whose vector field is their mean (default 1)")
    t.add_argument("--policy-obs-depth", type=int,
                   help="transformer blocks of policy_obs (default: the model configuration's, 1 in realtime)")
    t.add_argument("--members-out", type=Path,
                   help="also export each ensemble member as a bundle of its own: DIR/<variant>-member<k>")
    t.add_argument("--release-rate-power", type=float,
                   help="scale the release window's weight by (fill rate / median) ** P (default 0: off)")
    t.add_argument("--policy-future-dropout", type=float,
                   help="zero each policy training sample's future latents with this probability "
                        "(the lookahead policy must read the present too; default 0: off)")
    t.add_argument("--release-weight", type=float,
                   help="sampling weight of the policy ticks around each release (1: uniform)")
    t.add_argument("--ae-pitch-weight", type=float,
                   help="weight of the autoencoder's auxiliary pitch regression (water.pitch_labels; "
                        "training only, the graphs are unchanged); 0: off")
    t.add_argument("--policy-obs-deltas", action="store_true",
                   help="policy_obs reads each latent token's change from the one before (water.DeltaPolicyObs)")
    t.add_argument("--policy-tool-position", action="store_true",
                   help="policy_obs (both variants) reads the arm's measured tool position, the contract's "
                        "optional tool_position input (water.add_tool_position)")
    t.add_argument("--frame-cond", choices=water.FRAME_COND_MODES,
                   help="the world model's frame condition: hold (default: the velocity executed now, on "
                        "every future token) or plan (the previous chunk over the future tokens)")
    t.add_argument("--policy-episodes", type=int, default=POLICY_EPISODES,
                   help="train the policies on this many further episodes (seeds after --seed + "
                        "--episodes), with world-model predictions of unseen futures; 0: on the "
                        "world model's own training episodes")
    t.add_argument("--policy-seed", type=int,
                   help="the first seed of the policy episodes (default: the seeds after the "
                        "demonstrations', or after the checkpoint's with --resume; 100000 with --demos)")
    t.add_argument("--threads", type=int, default=1,
                   help="torch threads (1: as fast as 2 on the shared 2-core machine, measured)")
    t.add_argument("--policy-jobs", type=int, default=2,
                   help="train the lookahead and the baseline policy in this many threads side by side "
                        "(default 2; the same graphs as 1, byte for byte)")
    t.add_argument("--awm", help="the awm binary (default target/release/awm, else target/debug/awm)")
    t.add_argument("--demos-bin", help="the awm-water-demos binary")
    t.add_argument("--work", help="keep intermediate files (demos, features, calib) here")
    t.add_argument("--relabelled", action="append", metavar="DIR",
                   help="DAgger: also train the policies on this relabelled dataset (`awm eval water "
                        "--relabel DIR`: closed-loop states, expert labels); repeatable")
    t.add_argument("--checkpoint", metavar="FILE",
                   help="save the trained autoencoder and world model (and what resuming needs) here")
    t.add_argument("--resume", metavar="FILE",
                   help="take the autoencoder and world model from this --checkpoint and train only "
                        "the policies (their demonstrations and calibration come from it)")
    t.add_argument("--out", type=Path, help="the lookahead bundle's folder (its policy is trained only "
                   "when it is given)")
    t.add_argument("--present-out", type=Path,
                   help="the repeat-the-present bundle's folder: policy_obs reads the current latents "
                        "repeated in place of the prediction (what the world model adds beyond the present)")
    t.add_argument("--baseline-out", type=Path, help="the no-lookahead baseline bundle's folder (likewise; "
                   "one run per bundle gives what one run with both gives)")
    t.set_defaults(func=cmd_train)
    e = sub.add_parser("ensemble", help="one bundle from K bundles that share their audio graphs: the "
                       "policies side by side, the mean or median of their vector fields (awm_models/ensemble.py)")
    e.add_argument("members", nargs="+", type=Path, help="the member bundles (at least two)")
    e.add_argument("--combine", choices=ensemble.COMBINES, default="mean")
    e.add_argument("--out", type=Path, required=True)
    e.set_defaults(func=cmd_ensemble)
    c = sub.add_parser("check", help="offline check on held-out seeds")
    c.add_argument("--models", required=True, help="the lookahead bundle")
    c.add_argument("--baseline", help="the no-lookahead bundle")
    c.add_argument("--demos", help="an existing held-out demos folder (else generated)")
    c.add_argument("--episodes", type=int, default=20)
    c.add_argument("--seed", type=int, default=1000)
    c.add_argument("--image-size", type=int, default=112)
    c.add_argument("--tail-s", type=float, default=3.0)
    c.add_argument("--noise-seed", type=int, default=0)
    c.add_argument("--scene", choices=SCENES, default="default", help="the held-out episodes' scene preset")
    c.add_argument("--expert-delay-ms", type=float, help="as for train (default: the scene's)")
    c.add_argument("--awm")
    c.add_argument("--work")
    c.add_argument("--json", help="write the full report here")
    c.set_defaults(func=cmd_check, argv=None)
    a = ap.parse_args(argv)
    return a.func(a)


if __name__ == "__main__":
    sys.exit(main())
