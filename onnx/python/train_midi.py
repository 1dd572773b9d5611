#!/usr/bin/env python3
"""Trains the MIDI world model of the piano duet (issue 7) on the music21 corpus, exports it to the
ONNX contract (graph ``midi_world_model``) and measures it on RoboPianist's two shipped songs.

    # the bundled model (corpus only, no window of the two songs; ~8 min on 2 busy cores)
    nice -n 19 .venv/bin/python onnx/python/train_midi.py train --out onnx/models/midi

    # note F1 on both songs, model vs "hold" vs "repeat the last bar" (JSON on stdout)
    nice -n 19 .venv/bin/python onnx/python/train_midi.py eval --model onnx/models/midi/midi_world_model.onnx

    # true vs generated piano roll of one Nocturne window
    nice -n 19 .venv/bin/python onnx/python/train_midi.py plot --out midi/docs/nocturne_roll.png

    # a few steps on two chorales, exported and checked (< 30 s; what the tests run)
    .venv/bin/python onnx/python/train_midi.py train --smoke --out /tmp/midi_smoke

``train`` writes into --out: ``midi_world_model.onnx`` (awm.trained = "true"), ``manifest.json``
(sha256, contract version, the command, the training data, wall time), ``parity.json`` (three
song windows: control-grid rows, ``past_roll``, onnxruntime's ``future_prob``; the Rust test
``onnx/tests/midi_graph.rs`` replays them) and ``eval.json`` (the ``eval`` table). ``--smoke``
writes the model and manifest only. The corpus is parsed once and cached under
``target/midi_wm_cache/`` (git-ignored). ``--include-songs`` adds the two songs to the training
data: an in-sample experiment, never the bundled model (its eval is labelled in-sample).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import shlex
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from awm_models import midi_wm as mw  # noqa: E402
from awm_models.contract import load_contract, validate_file  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
MODEL_FILE = "midi_world_model.onnx"
LOOKAHEAD = 10  # the policy's lookahead, control steps (0.5 s)
PARITY_CASES = (("twinkle", 330), ("nocturne", 200), ("nocturne", 450))
PLOT_T = 300
SONG_COPIES = 50  # --include-songs: copies of each song's roll among the training rolls


def rel(p: Path) -> str:
    p = Path(p).resolve()
    try:
        return p.relative_to(REPO).as_posix()
    except ValueError:
        return p.as_posix()


def log(*a) -> None:
    print(*a, file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------------
# train


@dataclasses.dataclass
class TrainConfig:
    steps: int = 2000
    # None: teacher forcing throughout; N: steps from N on feed back the model's own greedy rows
    # (tried: worse than teacher forcing in this budget, midi/README.md)
    free_running_from: int | None = None
    batch: int = 64
    lr: float = 2e-3
    lr_final: float = 1e-4
    beta: float = 0.2  # KL weight
    free_bits: float = 16.0  # nats per window the KL may use for free
    renderings: int = 3  # seeded performances (tempo, transposition, articulation) per piece
    pos_weight: float = 2.0  # BCE weight of a sounding key (vae_loss): on where p >= 1/3
    prev_dropout: float = 0.0  # fraction of teacher-forced "on" cells of the previous row set off
    onset_weight: float = 1.0  # BCE weight factor of a cell that starts a note (mw.transition_weight)
    offset_weight: float = 1.0  # BCE weight factor of a cell that releases a note
    val_windows: int = 1024


def make_rolls(pieces: list[dict], renderings: int, seed: int) -> tuple[list, list]:
    rng = np.random.default_rng(seed)
    train, val = [], []
    for p in pieces:
        for _ in range(renderings):
            (val if p["val"] else train).append(mw.render_piece(p, rng))
    return train, val


def corrupt_prev(prev: torch.Tensor, rate: float, gen: torch.Generator) -> torch.Tensor:
    if rate <= 0:
        return prev
    keep = torch.rand(prev.shape, generator=gen) >= rate
    return prev * keep


def greedy_f1(model: mw.MidiWorldModel, windows: mw.Windows, n: int, seed: int, k: int) -> dict:
    """Block-grid and lookahead F1 of the greedy decode on ``n`` seeded validation windows."""
    rng = np.random.default_rng(seed)
    anchors = windows.anchor[rng.choice(len(windows.anchor), min(n, len(windows.anchor)), replace=False)]
    past, fut = windows.gather(anchors)
    out = {}
    with torch.no_grad():
        probs = torch.cat([model(past[i : i + 256]) for i in range(0, len(past), 256)])
    truth_c = windows.control_future(anchors, LOOKAHEAD)
    hold = np.repeat(past.numpy()[:, -1:], fut.shape[1], axis=1)
    for name, pr in (("model", probs.numpy()), ("hold", hold)):
        out[name] = {
            "blocks": round(mw.f1_from_counts(*mw.f1_counts(pr >= 0.5, fut.numpy()))["f1"], 4),
            "lookahead": round(mw.f1_from_counts(*mw.f1_counts(
                pr[:, np.arange(LOOKAHEAD) // k] >= 0.5, truth_c))["f1"], 4),
        }
    return out


def train_model(cfg: mw.MidiWMConfig, tc: TrainConfig, train_rolls: list, val_rolls: list,
                seed: int, time_limit_s: float | None = None) -> tuple[mw.MidiWorldModel, dict]:
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed + 1)
    gen = torch.Generator().manual_seed(seed + 2)
    tw = mw.Windows(train_rolls, cfg.P, cfg.F, cfg.k)
    vw = mw.Windows(val_rolls, cfg.P, cfg.F, cfg.k) if val_rolls else None
    model = mw.MidiWorldModel(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=tc.lr)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: (tc.lr_final / tc.lr) ** (s / max(1, tc.steps - 1)))
    curve = []
    t0 = time.perf_counter()
    model.train()
    acc = {"loss": 0.0, "rec": 0.0, "kl": 0.0, "n": 0}
    for step in range(tc.steps):
        past, fut = tw.sample(rng, tc.batch)
        if tc.free_running_from is None or step < tc.free_running_from:
            prev = corrupt_prev(torch.cat([past[:, -1:], fut[:, :-1]], dim=1), tc.prev_dropout, gen)
            logits, mu, logvar = model.teacher_forced(past, fut, prev=prev)
        else:
            logits, mu, logvar = model.free_running(past, fut, gen=gen)
        weight = mw.transition_weight(past, fut, tc.onset_weight, tc.offset_weight)
        loss, rec, kl = mw.vae_loss(logits, fut, mu, logvar, tc.beta, tc.free_bits, tc.pos_weight,
                                    weight=weight)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        for key, v in (("loss", loss), ("rec", rec), ("kl", kl)):
            acc[key] += v.item()
        acc["n"] += 1
        if (step + 1) % 200 == 0 or step + 1 == tc.steps:
            row = {"step": step + 1, "wall_s": round(time.perf_counter() - t0, 1)}
            row.update({key: round(acc[key] / acc["n"], 4) for key in ("loss", "rec", "kl")})
            acc = {"loss": 0.0, "rec": 0.0, "kl": 0.0, "n": 0}
            curve.append(row)
            log(f"step {row['step']:5d}  loss {row['loss']:.3f}  bce/step {row['rec']:.3f}  "
                f"kl {row['kl']:.1f}  {row['wall_s']:.0f} s")
        if time_limit_s is not None and time.perf_counter() - t0 > time_limit_s:
            raise SystemExit(f"training passed its time limit of {time_limit_s} s at step {step + 1}")
    model.eval()
    info = {"curve": curve, "train_windows": len(tw), "train_s": round(time.perf_counter() - t0, 1)}
    if vw is not None and len(vw):
        info["val_windows"] = len(vw)
        info["val"] = greedy_f1(model, vw, tc.val_windows, seed + 3, cfg.k)
        log(f"corpus validation ({tc.val_windows} windows): {info['val']}")
    return model, info


def data_summary(pieces: list[dict], train_rolls: list, val_rolls: list, tc: TrainConfig,
                 songs: bool) -> dict:
    groups: dict = {}
    for p in pieces:
        g = groups.setdefault(p["group"], {"pieces": 0, "val_pieces": 0, "notes": 0})
        g["val_pieces" if p["val"] else "pieces"] += 1
        g["notes"] += len(p["pitch"])
    import music21

    aug = mw.Augment()
    return {
        "source": f"music21 {music21.__version__} corpus (PyPI), polyphonic pieces; "
                  + ("PLUS the two evaluation songs (in-sample experiment)" if songs else
                     "no window of the two evaluation songs (they are not in the corpus list)"),
        "groups": groups,
        "pieces": {g: sorted({p['name'].split('/')[0] + '/' + p['name'].split('/')[1]
                              for p in pieces if p['group'] == g}) for g in groups if g != "chorales"},
        "validation_rule": "every 20th chorale (sorted), every 20th piece of the v2 groups, and "
                           + ", ".join(mw.VAL_KEYBOARD),
        "dropped": "pieces whose melody holds the Twinkle tune's opening (midi_wm.has_twinkle)",
        "renderings_per_piece": tc.renderings,
        "augment": dataclasses.asdict(aug),
        "train_control_steps": int(sum(len(r) for r in train_rolls)),
        "val_control_steps": int(sum(len(r) for r in val_rolls)),
        "train_hours": round(sum(len(r) for r in train_rolls) * mw.CONTROL_DT / 3600, 2),
    }


def cmd_train(a: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    torch.set_num_threads(1)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = mw.MidiWMConfig(k=a.k, name="smoke" if a.smoke else "realtime", copy_lags=a.copy_lags)
    corpus = a.corpus or mw.DEFAULT_CORPUS
    tc = TrainConfig()
    if a.smoke:
        tc = dataclasses.replace(tc, steps=a.steps or 4, free_running_from=2, batch=8, renderings=1,
                                 val_windows=16)
        pieces = mw.load_corpus(a.cache, limit=2, groups=("chorales",), log=log, corpus=corpus)
        for p in pieces:  # one for training, one for validation
            p["val"] = p is pieces[-1]
    else:
        if a.steps:
            tc = dataclasses.replace(tc, steps=a.steps)
        pieces = mw.load_corpus(a.cache, log=log, corpus=corpus)
    if a.renderings is not None:
        tc = dataclasses.replace(tc, renderings=a.renderings)
    if a.free_running_from is not None:
        tc = dataclasses.replace(tc, free_running_from=a.free_running_from)
    if a.prev_dropout is not None:
        tc = dataclasses.replace(tc, prev_dropout=a.prev_dropout)
    if a.pos_weight is not None:
        tc = dataclasses.replace(tc, pos_weight=a.pos_weight)
    if a.onset_weight is not None:
        tc = dataclasses.replace(tc, onset_weight=a.onset_weight)
    if a.offset_weight is not None:
        tc = dataclasses.replace(tc, offset_weight=a.offset_weight)
    train_rolls, val_rolls = make_rolls(pieces, tc.renderings, a.seed)
    if a.include_songs:  # each song 50 times (~5 % of the windows), unaugmented
        for song in mw.SONGS:
            train_rolls += [mw.song_roll(song)[:, : mw.K_KEYS]] * SONG_COPIES
    log(f"{len(pieces)} pieces, {len(train_rolls)} training rolls "
        f"({sum(map(len, train_rolls)) * mw.CONTROL_DT / 3600:.2f} h), k = {cfg.k}, "
        f"{mw.param_count(mw.MidiWorldModel(cfg))} parameters, {tc.steps} steps")
    model, info = train_model(cfg, tc, train_rolls, val_rolls, a.seed,
                              time_limit_s=None if a.smoke else a.time_limit)
    extra = {"awm.training": "in-sample: the two songs are in the training data" if a.include_songs
             else "music21 corpus only (no window of the evaluation songs)"}
    m = mw.export_onnx(model, trained=True, seed=a.seed, extra_meta=extra)
    data = m.SerializeToString()
    extra_data = {"corpus": corpus, "groups": list(mw.CORPORA[corpus])}
    path = out / MODEL_FILE
    path.write_bytes(data)
    validate_file(path, mw.GRAPH)
    manifest = {
        "graph": mw.GRAPH,
        "file": MODEL_FILE,
        "sha256": hashlib.sha256(data).hexdigest(),
        "bytes": len(data),
        "params": mw.param_count(model),
        "contract_version": load_contract()["contract_version"],
        "model_config": cfg.name,
        "trained": True,
        "in_sample": bool(a.include_songs),
        "config": dataclasses.asdict(cfg),
        "midi_step_s": mw.midi_step_s(cfg.k),
        "dims": cfg.dims(),
        "opset": 17,
        "nodes": len(m.graph.node),
        "ops": sorted({n.op_type for n in m.graph.node}),
        "seed": a.seed,
        "train": dataclasses.asdict(tc),
        "data": {**extra_data, **data_summary(pieces, train_rolls, val_rolls, tc, a.include_songs)},
        "training": info,
        "command": "nice -n 19 .venv/bin/python onnx/python/train_midi.py " + shlex.join(sys.argv[1:]),
        "torch": torch.__version__.split("+")[0],
    }
    if not a.smoke:
        table = evaluate(path)
        table["in_sample"] = bool(a.include_songs)
        (out / "eval.json").write_text(json.dumps(table, indent=2) + "\n")
        (out / "parity.json").write_text(json.dumps(parity_fixture(path, model), indent=None) + "\n")
    manifest["wall_s"] = round(time.perf_counter() - t_start, 1)
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    log(f"wrote {rel(path)} ({len(data)} bytes, {len(m.graph.node)} nodes) in {manifest['wall_s']} s")
    return 0


# ------------------------------------------------------------------------------------------------
# parity fixture


def parity_fixture(path: Path, model: mw.MidiWorldModel) -> dict:
    """Three song windows with the rows the Rust side needs to build ``past_roll`` itself, the
    input, and onnxruntime's output. A case whose greedy decode has a probability within 1e-3 of
    0.5 moves on by one step (an engine's rounding could flip that row)."""
    import onnx

    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    cfg = mw.MidiWMConfig.from_json(meta["awm.config"])
    sess = mw.ort_session(path)
    cases = []
    for song, t in PARITY_CASES:
        roll = mw.song_roll(song)
        while True:
            past = mw.past_blocks(roll, t, cfg.P, cfg.k)
            margin = mw.decision_margin(model, past)
            if margin > 1e-3:
                break
            t += 1
        prob = sess.run(None, {"past_roll": past[None]})[0]
        with torch.no_grad():
            torch_prob = model(torch.from_numpy(past[None])).numpy()
        start = max(0, t - cfg.P * cfg.k + 1)
        cases.append({
            "song": song,
            "env": mw.SONG_ENVS[song],
            "t": t,
            "control_rows_start": start,
            "control_rows_keys_on": [np.nonzero(r)[0].tolist() for r in roll[start : t + 1, : mw.K_KEYS]],
            "past_roll": past.astype(np.int64).ravel().tolist(),
            "future_prob": [float(v) for v in prob.astype(np.float32).ravel()],
            "min_margin": margin,
            "torch_vs_ort_max_abs": float(np.abs(torch_prob - prob).max()),
        })
    return {
        "graph": mw.GRAPH,
        "model": MODEL_FILE,
        "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
        "k": cfg.k, "P": cfg.P, "F": cfg.F, "K": mw.K_KEYS,
        "midi_step_s": meta["awm.midi_step_s"],
        "control_dt": mw.CONTROL_DT,
        "tolerance": 1e-4,
        "doc": "control_rows_keys_on[i] = keys on at control step control_rows_start + i (steps "
               "before control_rows_start are before the song's start: off); past_roll = "
               "past_blocks(rows, t, P, k) flattened [P, K] row-major; future_prob = onnxruntime "
               "1.31.1's output [1, F, K] flattened (float32 values)",
        "cases": cases,
    }


# ------------------------------------------------------------------------------------------------
# eval


def evaluate(path: Path, stride: int = 1) -> dict:
    """Note F1 on both songs at every control step t with a full future (t + F*k <= n - 1), for
    the model and the two trivial predictors, over the next F world-model steps (block grid) and
    the next LOOKAHEAD control steps."""
    import onnx

    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    cfg = mw.MidiWMConfig.from_json(meta["awm.config"])
    k, P, F = mw.k_from_midi_step_s(meta["awm.midi_step_s"]), cfg.P, cfg.F
    sess = mw.ort_session(path)
    t0 = time.perf_counter()
    songs = {}
    for song in mw.SONGS:
        roll = mw.song_roll(song)[:, : mw.K_KEYS]
        n = len(roll)
        ts = list(range(0, n - F * k, stride))
        counts = {p: {"blocks": np.zeros(3, np.int64), "lookahead": np.zeros(3, np.int64)}
                  for p in ("model", "hold", "repeat_bar")}
        for t in ts:
            past = mw.past_blocks(roll, t, P, k)
            truth_b = mw.future_blocks(roll, t, F, k)
            truth_c = roll[t + 1 : t + 1 + LOOKAHEAD]
            preds = {
                "model": sess.run(None, {"past_roll": past[None]})[0][0],
                "hold": mw.hold_prediction(past, F),
                "repeat_bar": mw.repeat_bar_prediction(past, F),
            }
            for name, pr in preds.items():
                counts[name]["blocks"] += mw.f1_counts(pr >= 0.5, truth_b)
                counts[name]["lookahead"] += mw.f1_counts(mw.expand_future(pr, k, LOOKAHEAD) >= 0.5, truth_c)
        songs[song] = {
            "control_steps": n,
            "windows": len(ts),
            "t_range": [ts[0], ts[-1]],
            **{name: {h: mw.f1_from_counts(*map(int, c[h])) for h in c} for name, c in counts.items()},
        }
    return {
        "model": rel(path),
        "sha256": hashlib.sha256(Path(path).read_bytes()).hexdigest(),
        "k": k, "P": P, "F": F,
        "horizons": {"blocks": f"the next F = {F} world-model steps ({F * k * mw.CONTROL_DT:.1f} s), "
                               "against the true blocks (any-on)",
                     "lookahead": f"the next {LOOKAHEAD} control steps ({LOOKAHEAD * mw.CONTROL_DT} s), "
                                  "the prediction expanded to the control grid (expand_future)"},
        "f1": "micro F1 over (step, key) cells of every window; precision/recall alike",
        "predictors": {"model": "the ONNX graph (onnxruntime), on where future_prob >= 0.5",
                       "hold": "the last past block repeated",
                       "repeat_bar": f"the last {mw.BAR} past blocks repeated"},
        "songs": songs,
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def cmd_eval(a: argparse.Namespace) -> int:
    table = evaluate(Path(a.model), a.stride)
    if a.write:
        Path(a.write).write_text(json.dumps(table, indent=2) + "\n")
    print(json.dumps(table, indent=2))
    return 0


# ------------------------------------------------------------------------------------------------
# plot


def cmd_plot(a: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import onnx

    path = Path(a.model)
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    cfg = mw.MidiWMConfig.from_json(meta["awm.config"])
    k, P, F = mw.k_from_midi_step_s(meta["awm.midi_step_s"]), cfg.P, cfg.F
    roll = mw.song_roll("nocturne")[:, : mw.K_KEYS].astype(np.float32)
    t = a.t
    past = mw.past_blocks(roll, t, P, k)
    prob = mw.ort_session(path).run(None, {"past_roll": past[None]})[0][0]
    lo, hi = t - P * k + 1, t + F * k
    idx = np.arange(lo, hi + 1)
    truth = np.where((idx >= 0)[:, None], roll[np.clip(idx, 0, len(roll) - 1)], 0)
    gen = truth.copy()
    gen[idx > t] = mw.expand_future(prob, k, F * k)
    used = np.nonzero(truth.any(0) | (gen >= 0.5).any(0))[0]
    k0, k1 = max(0, used.min() - 3), min(mw.K_KEYS - 1, used.max() + 3)
    x0, x1 = (lo - t - 0.5) * mw.CONTROL_DT, (hi - t + 0.5) * mw.CONTROL_DT
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True, constrained_layout=True)
    panels = (("true piano roll (Nocturne, RoboPianist's roll at 0.05 s)", truth),
              (f"heard (left of 0: the {P} past blocks' control rows) and generated "
               f"(right: future_prob, k = {k}, shade = probability)", gen))
    for ax, (title, img) in zip(axes, panels):
        ax.imshow(img[:, k0 : k1 + 1].T, origin="lower", aspect="auto", cmap="Greys", vmin=0, vmax=1,
                  extent=(x0, x1, MIN_MIDI(k0) - 0.5, MIN_MIDI(k1) + 0.5), interpolation="nearest")
        ax.axvline(0, color="tab:red", lw=1)
        ax.set_title(title, fontsize=10)
        ax.set_ylabel("MIDI pitch")
    future_pred = (gen[idx > t] >= 0.5)
    tb = mw.f1_from_counts(*mw.f1_counts(future_pred, truth[idx > t]))
    axes[1].text(0.99, 0.97, f"F1 of this window's future: {tb['f1']:.2f}", transform=axes[1].transAxes,
                 ha="right", va="top", fontsize=9, color="tab:red")
    axes[1].set_xlabel(f"time relative to the current control step t = {t} (s)")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    log(f"wrote {rel(out)} (t = {t}, window F1 {tb['f1']:.3f})")
    return 0


def MIN_MIDI(key: int) -> int:  # noqa: N802
    return key + mw.MIN_PITCH


# ------------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train, export, measure")
    t.add_argument("--out", default=str(REPO / "onnx/models/midi"))
    t.add_argument("--k", type=int, default=2, choices=(1, 2, 3), help="control steps per world-model step")
    t.add_argument("--steps", type=int, default=None, help="optimiser steps (default 2000; smoke 4)")
    t.add_argument("--free-running-from", type=int, default=None,
                   help="first free-running step (default: none, teacher forcing throughout; smoke 2)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--prev-dropout", type=float, default=None)
    t.add_argument("--pos-weight", type=float, default=None, help="BCE weight of a sounding key (default 2)")
    t.add_argument("--onset-weight", type=float, default=None,
                   help="BCE weight factor of cells that start a note (default 1: off)")
    t.add_argument("--offset-weight", type=float, default=None,
                   help="BCE weight factor of cells that release a note (default 1: off)")
    t.add_argument("--smoke", action="store_true", help="a few steps on two chorales (< 30 s)")
    t.add_argument("--include-songs", action="store_true",
                   help="in-sample experiment: the two songs join the training data")
    t.add_argument("--cache", default=None, help="corpus cache folder (default target/midi_wm_cache)")
    t.add_argument("--corpus", default=None, choices=sorted(mw.CORPORA),
                   help=f"training corpus (midi_wm.CORPORA; default {mw.DEFAULT_CORPUS})")
    t.add_argument("--copy-lags", type=int, default=0,
                   help="the decoder's copy input over lags 1..N world-model steps (0: off)")
    t.add_argument("--renderings", type=int, default=None,
                   help="seeded performances per piece (default 3)")
    t.add_argument("--time-limit", type=float, default=600.0, help="fail if training runs longer (s)")
    e = sub.add_parser("eval", help="note F1 table on both songs (JSON)")
    e.add_argument("--model", default=str(REPO / "onnx/models/midi" / MODEL_FILE))
    e.add_argument("--stride", type=int, default=1)
    e.add_argument("--write", default=None, help="also write the JSON here")
    p = sub.add_parser("plot", help="true vs generated piano roll of a Nocturne window (PNG)")
    p.add_argument("--model", default=str(REPO / "onnx/models/midi" / MODEL_FILE))
    p.add_argument("--t", type=int, default=PLOT_T)
    p.add_argument("--out", default=str(REPO / "midi/docs/nocturne_roll.png"))
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    return {"train": cmd_train, "eval": cmd_eval, "plot": cmd_plot}[a.cmd](a)


if __name__ == "__main__":
    raise SystemExit(main())
