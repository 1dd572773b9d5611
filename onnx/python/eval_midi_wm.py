#!/usr/bin/env python3
"""Scores MIDI world models against three baselines (issue 25): does a model predict the music
better than holding the last notes, repeating the last bar at its detected period, or a run
n-gram counted on the model's training split? (``awm_models/midi_baselines.py`` defines them.)

    # the bundled model and the baselines, the table for a README (~2-3 min on 2 busy cores)
    nice -n 10 .venv/bin/python onnx/python/eval_midi_wm.py \\
        --model onnx/models/midi/midi_world_model.onnx --json target/midi_eval.json --markdown

    # the baselines alone; several --model flags score several graphs on the same windows
    nice -n 10 .venv/bin/python onnx/python/eval_midi_wm.py --markdown

    # the baseline variants on a development split of the training pieces (the design choices)
    nice -n 10 .venv/bin/python onnx/python/eval_midi_wm.py --ablation

**Sets.** ``heldout``: the corpus pieces ``midi_wm.load_corpus`` marks as validation (corpus v1:
every 20th chorale and the mazurka, 22 pieces; ``--corpus`` names another), each performed ``renderings`` times by ``midi_wm.render_piece`` with a
generator seeded by the piece's name (so the held-out windows stay the same when the training
corpus grows), ``--heldout-windows`` (2,000) windows drawn seeded (0) from every ``(roll, t)``
with a full future. ``twinkle`` and ``nocturne``: RoboPianist's rolls (``midi_wm.song_roll``),
every control step ``t = 0 .. n - 41`` (the full +2 s future exists). Rows before a roll's start
are silence, for the models (``midi_wm.past_blocks``) and the baselines alike.

**Predictors.** Each ``--model`` graph through onnxruntime: ``past_blocks`` at its ``k`` (from
``awm.midi_step_s``) and ``P`` (``awm.dims``), the output expanded to the control grid
(``expand_future``), on where ``future_prob >= 0.5``. The baselines hear the last
``midi_baselines.PAST_STEPS`` control rows. The n-gram is counted on the world model's training
split exactly as ``train_midi.py`` renders it (``train_midi.make_rolls``, the pieces not held
out, ``TrainConfig.renderings`` performances, seed 0) and cached under ``--cache``.

**Metrics** at +0.5, +1 and +2 s (10, 20, 40 control steps): frame and onset precision, recall,
F1, micro over windows (``midi_baselines.Scores``).

**The design choices, measured** (``--ablation``: 2,000 windows of a development split, every
10th training piece, the n-gram counted on the other training pieces; F1 onset / frame):

| variant | +0.5 s | +1 s | +2 s |
|---|---|---|---|
| hold | 0.000 / 0.585 | 0.000 / 0.440 | 0.000 / 0.330 |
| repeat_bar onset (chosen) | 0.174 / 0.294 | 0.172 / 0.273 | 0.160 / 0.244 |
| repeat_bar frame | 0.118 / 0.395 | 0.110 / 0.331 | 0.103 / 0.275 |
| repeat_bar both (product) | 0.170 / 0.304 | 0.168 / 0.281 | 0.156 / 0.250 |
| ngram order 1 relative | 0.043 / 0.409 | 0.030 / 0.266 | 0.017 / 0.160 |
| ngram order 2 relative | 0.141 / 0.490 | 0.110 / 0.362 | 0.083 / 0.268 |
| ngram order 3 relative (chosen) | 0.184 / 0.525 | 0.135 / 0.402 | 0.100 / 0.305 |
| ngram order 4 relative | 0.191 / 0.527 | 0.135 / 0.400 | 0.094 / 0.296 |
| ngram order 3 absolute | 0.110 / 0.472 | 0.089 / 0.359 | 0.068 / 0.272 |

(corpus v1, 41 development pieces, 67 s with the counts cached.) The period from onsets predicts
the most onsets at every horizon; from frames it keeps more of the sounding notes but still
scores below ``hold`` on frames, which stays the frame yardstick. Transposition-relative tokens beat absolute
ones by +0.05-0.07 onset F1 and +0.03-0.05 frame F1 at every horizon: the counts generalise
across keys. Order 4 is level with 3 (better onsets at +0.5 s, worse at +2 s) at twice the
counts (11 vs 6 MB cached); order 3 is the default.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from awm_models import midi_baselines as mb  # noqa: E402
from awm_models import midi_wm as mw  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
HELDOUT_WINDOWS = 2000
SEED = 0
SETS = ("heldout", "twinkle", "nocturne")
SET_LABEL = {"heldout": "held-out", "twinkle": "Twinkle", "nocturne": "Nocturne", "dev": "dev"}


def log(*a) -> None:
    print(*a, file=sys.stderr, flush=True)


def rel(p: Path) -> str:
    p = Path(p).resolve()
    try:
        return p.relative_to(REPO).as_posix()
    except ValueError:
        return p.as_posix()


# ------------------------------------------------------------------------------------------------
# Data


def training_renderings(a: argparse.Namespace | None = None) -> int:
    """``--renderings``, or ``train_midi.TrainConfig``'s default."""
    if a is not None and a.renderings is not None:
        return a.renderings
    import train_midi

    return train_midi.TrainConfig().renderings


def load_pieces(a: argparse.Namespace) -> list[dict]:
    """``midi_wm.load_corpus`` with the CLI's corpus options (``--corpus`` only where it takes one)."""
    kw = {}
    if a.corpus is not None:
        import inspect

        if "corpus" not in inspect.signature(mw.load_corpus).parameters:
            raise SystemExit("--corpus: this midi_wm.load_corpus has a single corpus")
        kw["corpus"] = a.corpus
    return mw.load_corpus(a.cache, limit=a.corpus_limit, groups=a.corpus_groups, log=log, **kw)


def training_rolls(pieces: list[dict], renderings: int, seed: int = SEED) -> tuple[list, list[str]]:
    """The world model's training rolls, as ``train_midi.py train`` makes them (the pieces not
    held out), and one name per roll (``piece#rendering``)."""
    import train_midi

    train, val = train_midi.make_rolls(pieces, renderings, seed)
    names = [f"{p['name']}#{r}" for p in pieces if not p["val"] for r in range(renderings)]
    if len(names) != len(train) or len(val) != renderings * sum(p["val"] for p in pieces):
        raise AssertionError("train_midi.make_rolls no longer returns renderings rolls per piece, "
                             "training pieces first: eval_midi_wm.training_rolls must follow it")
    return train, names


def piece_rolls(pieces: list[dict], renderings: int, seed: int = SEED) -> tuple[list, list[str]]:
    """Each piece performed ``renderings`` times, by a generator seeded by its name."""
    rolls, names = [], []
    for p in pieces:
        h = int(hashlib.sha256(p["name"].encode()).hexdigest()[:8], 16)
        rng = np.random.default_rng([seed, h])
        for r in range(renderings):
            rolls.append(mw.render_piece(p, rng))
            names.append(f"{p['name']}#{r}")
    return rolls, names


def heldout_pieces(pieces: list[dict]) -> list[dict]:
    return [p for p in pieces if p["val"]]


def all_windows(rolls: list[np.ndarray], H: int) -> list[tuple[int, int]]:
    """Every (roll index, t) with the full future ``t + 1 .. t + H`` inside the roll."""
    return [(i, t) for i, r in enumerate(rolls) for t in range(0, len(r) - H)]


def sample_windows(rolls: list[np.ndarray], H: int, n: int | None, seed: int = SEED) -> tuple[list, int]:
    """(windows, how many there were): all of them, or ``n`` drawn without replacement (seeded),
    in order."""
    w = all_windows(rolls, H)
    if n is None or n >= len(w):
        return w, len(w)
    idx = np.sort(np.random.default_rng(seed).choice(len(w), n, replace=False))
    return [w[i] for i in idx], len(w)


# ------------------------------------------------------------------------------------------------
# Predictors


class OnnxModel:
    """A ``midi_world_model`` graph as a predictor over a whole roll (it reads its own past)."""

    def __init__(self, path: Path):
        import onnx

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"--model {path}: no such file")
        meta = {p.key: p.value for p in onnx.load(str(self.path), load_external_data=False).metadata_props}
        for key in ("awm.midi_step_s", "awm.dims"):
            if key not in meta:
                raise ValueError(f"--model {path}: metadata {key} missing (is it a midi_world_model graph?)")
        self.k = mw.k_from_midi_step_s(meta["awm.midi_step_s"])
        dims = json.loads(meta["awm.dims"])
        self.P, self.F = int(dims["P"]), int(dims["F"])
        self.sess = mw.ort_session(self.path)
        self.sha256 = hashlib.sha256(self.path.read_bytes()).hexdigest()
        self.doc = (f"{rel(self.path)} (onnxruntime; k = {self.k}, hears {self.P * self.k * mw.CONTROL_DT:.1f} s), "
                    "on where future_prob >= 0.5")

    def predict_at(self, roll: np.ndarray, t: int, H: int) -> np.ndarray:
        if H > self.F * self.k:
            raise ValueError(f"{self.path}: horizon {H} > F*k = {self.F * self.k}")
        past = mw.past_blocks(roll, t, self.P, self.k)
        prob = self.sess.run(None, {"past_roll": past[None]})[0]
        return mw.expand_future(prob, self.k, H) >= 0.5

    def info(self) -> dict:
        return {"doc": self.doc, "file": rel(self.path), "sha256": self.sha256, "k": self.k,
                "P": self.P, "F": self.F}


class Baseline:
    """A ``midi_baselines`` predictor over a whole roll."""

    def __init__(self, pred, past_steps: int = mb.PAST_STEPS):
        self.pred, self.past_steps = pred, past_steps
        self.doc = pred.doc

    def predict_at(self, roll: np.ndarray, t: int, H: int) -> np.ndarray:
        return self.pred.predict(mb.control_past(roll, t, self.past_steps), H)

    def info(self) -> dict:
        out = {"doc": self.doc, "hears_control_steps": self.past_steps}
        if isinstance(self.pred, mb.NGram):
            out.update({"config": self.pred.cfg.__dict__, "trained_on_rolls": len(self.pred.trained_on),
                        "trained_on_pieces": len({n.split("#")[0] for n in self.pred.trained_on}),
                        "runs": self.pred.n_runs})
        return out


def model_names(paths: list[str]) -> list[str]:
    stems = [Path(p).stem for p in paths]
    return [f"model:{s}" if stems.count(s) == 1 else f"model:{rel(Path(p))}" for s, p in zip(stems, paths)]


def fit_ngram(rolls: list, names: list[str], cfg: mb.NGramConfig, cache: Path | None,
              extra: object = None) -> mb.NGram:
    """The n-gram counted on ``rolls``, loaded from ``cache`` when it holds these counts."""
    path = None
    if cache is not None:
        path = Path(cache) / f"ngram-{mb.ngram_cache_key(names, cfg, extra)}.pkl.gz"
        if path.exists():
            return mb.NGram.load(path)
    t0 = time.perf_counter()
    ng = mb.NGram.fit(rolls, names, cfg)
    log(f"n-gram counted on {len(rolls)} rolls ({ng.n_runs} runs) in {time.perf_counter() - t0:.0f} s"
        + (f" -> {rel(path)}" if path else ""))
    if path is not None:
        ng.save(path)
    return ng


# ------------------------------------------------------------------------------------------------
# Scoring


def score(predictors: dict, sets: dict, H: int = max(mb.HORIZONS)) -> tuple[dict, dict]:
    """(results[predictor][set][horizon][onset|frame], seconds per predictor)."""
    results: dict = {}
    secs: dict = {}
    for name, pr in predictors.items():
        t0 = time.perf_counter()
        results[name] = {}
        for sname, (rolls, windows) in sets.items():
            sc = mb.Scores()
            for i, t in windows:
                roll = rolls[i]
                sc.add(roll[t], pr.predict_at(roll, t, H), roll[t + 1 : t + 1 + H])
            results[name][sname] = sc.result()
        secs[name] = round(time.perf_counter() - t0, 1)
        log(f"{name}: {secs[name]} s")
    return results, secs


def markdown(results: dict, sets: list[str], horizons=mb.HORIZONS) -> str:
    """Rows predictor, columns set x horizon x metric (F1)."""
    cols = [(s, h, m) for s in sets for h in horizons for m in ("onset", "frame")]
    head = ["predictor"] + [f"{SET_LABEL.get(s, s)} +{h * mw.CONTROL_DT:g} s {m}" for s, h, m in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in results.items():
        cells = [f"{r[s][str(h)][m]['f1']:.3f}" for s, h, m in cols]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def song_sets(H: int, n: int | None = None) -> tuple[dict, dict]:
    """Each song's roll and its windows: every ``t`` with the full future (or ``n`` of them,
    drawn seeded: a smoke run)."""
    import contextlib

    sets, info = {}, {}
    for song in mw.SONGS:
        with contextlib.redirect_stdout(sys.stderr):  # robopianist's import prints; stdout is the table
            roll = mb.as_keys(mw.song_roll(song))
        w, of = sample_windows([roll], H, n, SEED)
        sets[song] = ([roll], w)
        info[song] = {"env": mw.SONG_ENVS[song], "control_steps": len(roll), "windows": len(w),
                      "of_windows": of, "t_range": [w[0][1], w[-1][1]]}
    return sets, info


def run_eval(a: argparse.Namespace) -> dict:
    t_start = time.perf_counter()
    H = max(mb.HORIZONS)
    models = [OnnxModel(Path(p)) for p in a.model]
    pieces = load_pieces(a)
    renderings = training_renderings(a)
    held = heldout_pieces(pieces)
    if not held:
        raise SystemExit("the corpus has no held-out piece (midi_wm.is_validation marks none)")
    train_rolls, train_names = training_rolls(pieces, renderings)
    held_rolls, held_names = piece_rolls(held, renderings)
    held_rolls = [r > 0 for r in held_rolls]
    # the n-gram never sees a held-out piece or a song
    overlap = {n.split("#")[0] for n in train_names} & {p["name"] for p in held}
    if overlap:
        raise AssertionError(f"held-out pieces among the n-gram's training rolls: {sorted(overlap)}")
    ng = fit_ngram(train_rolls, train_names, mb.NGramConfig(), a.cache,
                   extra=["train_midi.make_rolls", renderings, SEED])
    windows, of = sample_windows(held_rolls, H, a.heldout_windows, SEED)
    sets = {"heldout": (held_rolls, windows)}
    info = {"heldout": {"pieces": [p["name"] for p in held], "rolls": len(held_rolls),
                        "renderings": renderings, "windows": len(windows), "of_windows": of,
                        "seed": SEED}}
    s, si = song_sets(H, a.song_windows)
    sets.update(s)
    info.update(si)
    predictors = {"hold": Baseline(mb.Hold()), "repeat_bar": Baseline(mb.RepeatBar()),
                  "ngram": Baseline(ng)}
    for name, m in zip(model_names(a.model), models):
        predictors[name] = m
    results, secs = score(predictors, sets, H)
    return {
        "tool": "onnx/python/eval_midi_wm.py",
        "command": "nice -n 10 .venv/bin/python onnx/python/eval_midi_wm.py " + shlex.join(a.argv),
        "horizons": {str(h): f"+{h * mw.CONTROL_DT:g} s (control steps t+1..t+{h})" for h in mb.HORIZONS},
        "metrics": {
            "frame": "micro precision/recall/F1 over (step, key) cells of steps t+1..t+H, pooled over windows",
            "onset": f"a key off in the previous row (the last heard row for t+1) and on in this one; "
                     f"predicted vs true onsets of t+1..t+H matched one-to-one per key within "
                     f"+-{mb.ONSET_TOL} control step ({mb.ONSET_TOL * mw.CONTROL_DT * 1000:g} ms), micro over windows",
        },
        "sets": info,
        "predictors": {n: p.info() for n, p in predictors.items()},
        "results": results,
        "predictor_s": secs,
        "wall_s": round(time.perf_counter() - t_start, 1),
    }


# ------------------------------------------------------------------------------------------------
# Ablation: the baselines' design choices on a development split of the training pieces


def run_ablation(a: argparse.Namespace) -> dict:
    t_start = time.perf_counter()
    H = max(mb.HORIZONS)
    pieces = load_pieces(a)
    renderings = training_renderings(a)
    train = [p for p in pieces if not p["val"]]
    dev = train[::10]
    fit_pieces = [p for i, p in enumerate(train) if i % 10]
    fit_rolls, fit_names = training_rolls(fit_pieces, renderings)
    dev_rolls, _ = piece_rolls(dev, renderings)
    dev_rolls = [r > 0 for r in dev_rolls]
    windows, of = sample_windows(dev_rolls, H, a.heldout_windows, SEED)
    predictors = {"hold": Baseline(mb.Hold()),
                  "repeat_bar onset": Baseline(mb.RepeatBar(signal="onset")),
                  "repeat_bar frame": Baseline(mb.RepeatBar(signal="frame")),
                  "repeat_bar both": Baseline(mb.RepeatBar(signal="both"))}
    variants = [mb.NGramConfig(order=o) for o in (1, 2, 3, 4)] + [mb.NGramConfig(relative=False)]
    for cfg in variants:
        ng = fit_ngram(fit_rolls, fit_names, cfg, a.cache, extra=["ablation", renderings, SEED])
        predictors[f"ngram order {cfg.order} {'relative' if cfg.relative else 'absolute'}"] = Baseline(ng)
    results, secs = score(predictors, {"dev": (dev_rolls, windows)}, H)
    return {"dev_pieces": [p["name"] for p in dev], "windows": len(windows), "of_windows": of,
            "results": results, "predictor_s": secs, "wall_s": round(time.perf_counter() - t_start, 1)}


def ablation_markdown(results: dict) -> str:
    hs = mb.HORIZONS
    head = ["variant"] + [f"+{h * mw.CONTROL_DT:g} s" for h in hs]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in results.items():
        d = r["dev"]
        lines.append(f"| {name} | " + " | ".join(
            f"{d[str(h)]['onset']['f1']:.3f} / {d[str(h)]['frame']['f1']:.3f}" for h in hs) + " |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", action="append", default=[], metavar="FILE.onnx",
                    help="a midi_world_model graph to score (repeatable)")
    ap.add_argument("--cache", default=None,
                    help="corpus and n-gram cache folder (default target/midi_wm_cache)")
    ap.add_argument("--json", default=None, metavar="OUT", help="write every number here")
    ap.add_argument("--markdown", action="store_true", help="print the F1 table (markdown) on stdout")
    ap.add_argument("--heldout-windows", type=int, default=HELDOUT_WINDOWS,
                    help=f"held-out corpus windows, drawn seeded (default {HELDOUT_WINDOWS}; 0: all)")
    ap.add_argument("--song-windows", type=int, default=None,
                    help="score only this many windows of each song, drawn seeded (default: all)")
    ap.add_argument("--corpus", default=None,
                    help="the corpus version midi_wm.load_corpus reads (the model's training corpus; "
                         "default: load_corpus's default); its held-out pieces are the held-out set")
    ap.add_argument("--renderings", type=int, default=None,
                    help="performances per piece (default: train_midi.TrainConfig's)")
    ap.add_argument("--corpus-limit", type=int, default=None,
                    help="only the first N pieces of each corpus group (a smoke run; default: all)")
    ap.add_argument("--corpus-groups", nargs="+", default=None, metavar="GROUP",
                    help="only these corpus groups (chorales, keyboard, quartets; default: all)")
    ap.add_argument("--ablation", action="store_true",
                    help="score the baselines' variants on a development split of the training pieces")
    argv = sys.argv[1:] if argv is None else list(argv)
    a = ap.parse_args(argv)
    a.argv = argv
    if a.heldout_windows is not None and a.heldout_windows <= 0:
        a.heldout_windows = None
    a.cache = Path(a.cache) if a.cache else mw.default_cache_dir()
    if a.ablation:
        out = run_ablation(a)
        print(ablation_markdown(out["results"]))
    else:
        out = run_eval(a)
        if a.markdown:
            print(markdown(out["results"], list(SETS)))
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(out, indent=2) + "\n")
        log(f"wrote {a.json}")
    if not a.markdown and not a.json and not a.ablation:
        print(json.dumps(out, indent=2))
    log(f"wall time {out['wall_s']} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
