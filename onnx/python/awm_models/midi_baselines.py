"""The MIDI world model's yardstick (issue 25): three deterministic baselines on the control grid
and the two scores a world model is measured by (``onnx/python/eval_midi_wm.py`` runs them).

Every predictor has one interface: ``predict(past, H)`` takes the last ``T`` heard control rows
(``past`` bool ``[T, 88]``, oldest first, ``past[-1]`` = control step ``t``; rows before the
song's start are off, as the contract's grid rule says) and returns the predicted rows of control
steps ``t + 1 .. t + H`` (bool ``[H, 88]``). They all hear ``PAST_STEPS`` = 160 rows (8 s, the
paper's ~8 s; the bundled world model hears 6.4 s).

1. ``Hold``: the last heard row, repeated.
2. ``RepeatBar``: the past continued at the period it repeats at. The period is the lag ``L`` in
   ``LAG_MIN .. LAG_MAX`` control steps (0.4-4 s) with the highest *onset agreement*: the share of
   onsets (key by key) in the last ``T - L`` rows that have an onset of the same key ``L`` steps
   earlier, times the share of the earlier onsets that recur, averaged between a match within
   one control step (the renderer's 50 ms quantisation moves an onset of a repeated bar by a
   step) and an exact one (which tells the period from its neighbours); ties go to the shortest
   lag (a strictly periodic roll scores 1 at every multiple of its period). The
   prediction of step ``t + j`` is the heard row ``t + j - L * ceil(j / L)``. No onset in the
   past, or none that recurs: hold.
   Why onsets and not frames: a frame agreement is highest at the shortest lag wherever notes are
   held longer than 0.4 s (the lag then copies the sustain, a worse "hold"), while an onset recurs
   only where the music does. Measured on training-split windows (``eval_midi_wm.py --ablation``,
   the docstring of that file has the numbers).
3. ``NGram``: a Markov model over *runs* (maximal stretches of identical rows), trained by counting
   on the world model's training split only. A row is a token relative to a reference key (the
   lowest key of the latest sounding run), so a progression learnt in one key serves every
   transposition. Two tables, each with backoff from ``order`` runs of context to one:
   * the next run's row given the last ``m`` runs' tokens;
   * a run's length, in eighth-octave bins of the ratio to the tempo unit (the median
     inter-onset interval of the heard rows), given the last ``m`` runs' tokens and the ``m - 1``
     previous lengths. The current run's length is conditioned on what has been heard of it:
     only lengths at least its elapsed steps count (equal: it ends now).
   The rollout continues the current run to its predicted length, then the predicted next run,
   and so on to ``H``. A context seen fewer than ``min_count`` times backs off; with none left
   (or no tempo: fewer than two onsets heard) the rest is held. Ties go to the token or bin that
   sorts first. Options (order, relative vs absolute tokens) were chosen on a development split
   carved from the training pieces (``--ablation``), never on the held-out pieces or the songs.

**Scores** (``Scores`` accumulates them; micro over windows):
* frame: true/false positives over (step, key) cells of steps ``t + 1 .. t + H``;
* onset: a key off in the previous row (the last heard row for ``t + 1``) and on in this one.
  Predicted onsets are matched one-to-one to true onsets of the same key within ``ONSET_TOL`` = 1
  control step (50 ms, mir_eval's onset tolerance), by the greedy sweep ``match_onsets`` (optimal
  for a fixed window on a line).
"""

from __future__ import annotations

import dataclasses
import gzip
import hashlib
import json
import math
import pickle
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

K_KEYS = 88
PAST_STEPS = 160  # control rows every baseline hears (8 s)
HORIZONS = (10, 20, 40)  # +0.5 s, +1 s, +2 s
LAG_MIN, LAG_MAX = 8, 80  # RepeatBar's period search, control steps (0.4 s .. 4 s)
ONSET_TOL = 1  # control steps (50 ms)
NGRAM_VERSION = 1


# ------------------------------------------------------------------------------------------------
# Heard rows


def as_keys(roll: np.ndarray) -> np.ndarray:
    """``[n, 88]`` bool from a roll ``[n, >= 88]`` (a 89th sustain column is ignored)."""
    roll = np.asarray(roll)
    if roll.ndim != 2 or roll.shape[1] < K_KEYS:
        raise ValueError(f"a roll is [steps, >= {K_KEYS}] (88 keys, optionally + sustain), got {roll.shape}")
    return roll[:, :K_KEYS] > 0


def control_past(roll: np.ndarray, t: int, T: int = PAST_STEPS) -> np.ndarray:
    """The heard rows at control step ``t``: rows ``t - T + 1 .. t`` of ``roll``, bool ``[T, 88]``;
    rows before 0 (the song's start) are off."""
    on = as_keys(roll)
    if not 0 <= t < len(on):
        raise ValueError(f"t = {t} is outside the roll (0 .. {len(on) - 1})")
    out = np.zeros((T, K_KEYS), bool)
    lo = t - T + 1
    src = on[max(lo, 0) : t + 1]
    out[T - len(src) :] = src
    return out


def onsets(rows: np.ndarray, prev: np.ndarray) -> np.ndarray:
    """Onsets of ``rows`` ``[H, 88]``: on in a row and off in the row before; the row before the
    first is ``prev`` ``[88]`` (the last heard row)."""
    r = np.asarray(rows, bool)
    before = np.concatenate([np.asarray(prev, bool).reshape(1, -1), r[:-1]], axis=0)
    return r & ~before


def match_onsets(pred_on: np.ndarray, true_on: np.ndarray, tol: int = ONSET_TOL) -> int:
    """The number of one-to-one matches between predicted and true onsets (bool ``[H, 88]``) of
    the same key at most ``tol`` steps apart. Per key, both onset times sorted, a sweep matches
    the earliest unmatched pair in reach (for a fixed tolerance window on a line this greedy
    matching is a maximum one)."""
    pred_on = np.asarray(pred_on, bool)
    true_on = np.asarray(true_on, bool)
    if pred_on.shape != true_on.shape:
        raise ValueError(f"shapes differ: {pred_on.shape} vs {true_on.shape}")
    tp = 0
    for key in np.flatnonzero(pred_on.any(0) & true_on.any(0)):
        ps = np.flatnonzero(pred_on[:, key])
        ts = np.flatnonzero(true_on[:, key])
        i = j = 0
        while i < len(ps) and j < len(ts):
            if ts[j] < ps[i] - tol:
                j += 1
            elif ts[j] > ps[i] + tol:
                i += 1
            else:
                tp += 1
                i += 1
                j += 1
    return tp


def prf(tp: int, fp: int, fn: int) -> dict:
    """Micro precision, recall and F1; a ratio with nothing to count (0/0) is 1.0 (as
    ``midi_wm.f1_from_counts``: predicting nothing where nothing happens is right)."""
    return {
        "f1": 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else 1.0,
        "precision": tp / (tp + fp) if tp + fp else 1.0,
        "recall": tp / (tp + fn) if tp + fn else 1.0,
        "tp": int(tp), "fp": int(fp), "fn": int(fn),
    }


class Scores:
    """Onset and frame counts per horizon, pooled over windows."""

    def __init__(self, horizons: Sequence[int] = HORIZONS):
        self.horizons = tuple(horizons)
        self.c = {h: {"onset": np.zeros(3, np.int64), "frame": np.zeros(3, np.int64)} for h in self.horizons}
        self.windows = 0

    def add(self, last: np.ndarray, pred: np.ndarray, truth: np.ndarray) -> None:
        """One window: ``last`` the last heard row ``[88]``, ``pred`` and ``truth`` the rows of
        steps ``t + 1 .. t + max(horizons)`` ``[>= H, 88]``."""
        pred = np.asarray(pred, bool)
        truth = np.asarray(truth, bool)
        hmax = max(self.horizons)
        if pred.shape[0] < hmax or truth.shape[0] < hmax:
            raise ValueError(f"a window needs {hmax} rows, got prediction {pred.shape}, truth {truth.shape}")
        po_all, to_all = onsets(pred[:hmax], last), onsets(truth[:hmax], last)
        for h in self.horizons:
            p, t = pred[:h], truth[:h]
            tp = int(np.count_nonzero(p & t))
            self.c[h]["frame"] += (tp, int(np.count_nonzero(p)) - tp, int(np.count_nonzero(t)) - tp)
            po, to = po_all[:h], to_all[:h]
            m = match_onsets(po, to)
            self.c[h]["onset"] += (m, int(np.count_nonzero(po)) - m, int(np.count_nonzero(to)) - m)
        self.windows += 1

    def result(self) -> dict:
        return {str(h): {m: prf(*map(int, v)) for m, v in c.items()} for h, c in self.c.items()}


# ------------------------------------------------------------------------------------------------
# 1. Hold


class Hold:
    name = "hold"
    doc = "the last heard control row, repeated"

    def predict(self, past: np.ndarray, H: int = max(HORIZONS)) -> np.ndarray:
        past = np.asarray(past, bool)
        return np.repeat(past[-1:], H, axis=0)


# ------------------------------------------------------------------------------------------------
# 2. Repeat the last bar at the detected period


def _dilate(on: np.ndarray, tol: int) -> np.ndarray:
    out = on.copy()
    for d in range(1, tol + 1):
        out[d:] |= on[:-d]
        out[:-d] |= on[d:]
    return out


class RepeatBar:
    """The heard rows continued at their detected period (the module's docstring says how)."""

    name = "repeat_bar"

    def __init__(self, lag_min: int = LAG_MIN, lag_max: int = LAG_MAX, signal: str = "onset",
                 tol: int = ONSET_TOL):
        if signal not in ("onset", "frame", "both"):
            raise ValueError(f"RepeatBar signal is 'onset', 'frame' or 'both', got {signal!r}")
        self.lag_min, self.lag_max, self.signal, self.tol = lag_min, lag_max, signal, tol
        self.doc = (f"the heard rows continued at the detected period ({lag_min}-{lag_max} control "
                    f"steps, the best {signal} agreement)")

    def scores(self, past: np.ndarray) -> np.ndarray:
        """Agreement of the heard rows with themselves ``L`` steps earlier, for ``L`` in
        ``lag_min .. lag_max`` (index ``L - lag_min``; lags with no overlap score 0)."""
        past = np.asarray(past, bool)
        if self.signal == "both":
            return self._agreement(past, "onset") * self._agreement(past, "frame")
        return self._agreement(past, self.signal)

    def _agreement(self, past: np.ndarray, signal: str) -> np.ndarray:
        """Per lag, (share of the recent events found ``L`` earlier) x (share of the earlier events
        found ``L`` later). Onsets: the mean of that within ``tol`` steps and exactly (the exact
        part tells a period from its neighbours, which match as well within the tolerance)."""
        T = len(past)
        if signal == "onset":
            x = onsets(past, np.zeros(past.shape[1], bool))
            refs = (_dilate(x, self.tol), x)
        else:
            x = past
            refs = (x,)
        out = np.zeros(self.lag_max - self.lag_min + 1)
        for i, L in enumerate(range(self.lag_min, self.lag_max + 1)):
            if L >= T:
                break
            late, early = x[L:], x[: T - L]
            n_late, n_early = np.count_nonzero(late), np.count_nonzero(early)
            if not n_late or not n_early:
                continue
            for ref in refs:
                a = np.count_nonzero(late & ref[: T - L]) / n_late
                b = np.count_nonzero(early & ref[L:]) / n_early
                out[i] += a * b / len(refs)
        return out

    def period(self, past: np.ndarray) -> int | None:
        s = self.scores(past)
        if not len(s) or s.max() <= 0:
            return None
        return self.lag_min + int(np.argmax(s))  # argmax: the first (shortest) of equal scores

    def predict(self, past: np.ndarray, H: int = max(HORIZONS)) -> np.ndarray:
        past = np.asarray(past, bool)
        L = self.period(past)
        if L is None:
            return Hold().predict(past, H)
        T = len(past)
        j = np.arange(1, H + 1)
        return past[T - 1 + j - L * ((j + L - 1) // L)]


# ------------------------------------------------------------------------------------------------
# 3. The n-gram over runs


@dataclasses.dataclass(frozen=True)
class NGramConfig:
    order: int = 3  # runs of context (backoff to 1)
    relative: bool = True  # tokens relative to the latest sounding run's lowest key
    min_count: int = 2  # a context seen fewer times backs off
    bins_per_octave: int = 8  # run-length bins (ratio to the tempo unit)
    max_bin: int = 40  # |bin| cap (5 octaves)
    past_steps: int = PAST_STEPS


def runs_of(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[tuple[int, ...]]]:
    """(start, length, keys) of each maximal run of identical rows of ``rows`` bool ``[n, 88]``."""
    rows = np.asarray(rows, bool)
    n = len(rows)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), []
    change = np.flatnonzero(np.any(rows[1:] != rows[:-1], axis=1)) + 1
    starts = np.concatenate([[0], change]).astype(np.int64)
    lengths = np.diff(np.append(starts, n))
    return starts, lengths, [tuple(int(k) for k in np.flatnonzero(rows[s])) for s in starts]


def onset_steps(rows: np.ndarray) -> np.ndarray:
    """Control steps (indices of ``rows``) where any key starts (the row before index 0: off)."""
    rows = np.asarray(rows, bool)
    return np.flatnonzero(onsets(rows, np.zeros(rows.shape[1], bool)).any(1))


def tempo_unit(steps: np.ndarray) -> float | None:
    """The median interval between successive onset steps, or None with fewer than two."""
    if len(steps) < 2:
        return None
    return float(np.median(np.diff(steps)))


class NGram:
    """The run n-gram (the module's docstring says how). Build with ``NGram.fit(rolls)``."""

    name = "ngram"

    def __init__(self, cfg: NGramConfig, rows: dict, lengths: dict, trained_on: list[str],
                 n_runs: int):
        self.cfg = cfg
        self.rows = rows  # context -> (total count, best next token)
        self.lengths = lengths  # context -> ((bin, count), ...) sorted by bin
        self.trained_on = trained_on
        self.n_runs = n_runs
        self.doc = (f"a run n-gram of order {cfg.order} ({'transposition-relative' if cfg.relative else 'absolute'}"
                    f" tokens), counted on the training split ({len(trained_on)} rolls, {n_runs} runs), "
                    "backoff to hold")

    # -- tokens ----------------------------------------------------------------------------------
    @staticmethod
    def _bin_of(cfg: NGramConfig, length: float, unit: float) -> int:
        b = int(round(cfg.bins_per_octave * math.log2(length / unit)))
        return max(-cfg.max_bin, min(cfg.max_bin, b))

    def _bin(self, length: float, unit: float) -> int:
        return self._bin_of(self.cfg, length, unit)

    def _length(self, b: int, unit: float) -> int:
        return max(1, int(round(unit * 2.0 ** (b / self.cfg.bins_per_octave))))

    @staticmethod
    def _refs(keys: list[tuple[int, ...]], relative: bool) -> list[int | None]:
        """Per run, the reference key: the lowest key of the latest sounding run up to it (None
        before any; 0 for absolute tokens)."""
        if not relative:
            return [0] * len(keys)
        out, cur = [], None
        for k in keys:
            if k:
                cur = k[0]
            out.append(cur)
        return out

    @staticmethod
    def _tok(k: tuple[int, ...], ref: int) -> tuple[int, ...]:
        return tuple(x - ref for x in k) if ref else k

    # -- fitting ---------------------------------------------------------------------------------
    @classmethod
    def fit(cls, rolls: Iterable[np.ndarray], names: Sequence[str], cfg: NGramConfig = NGramConfig()) -> "NGram":
        """Counts over ``rolls`` (each ``[n, >= 88]``, named by ``names`` for the record). Each
        roll is preceded by ``past_steps`` off rows, as a song's first window hears silence."""
        rolls = list(rolls)
        if len(rolls) != len(names):
            raise ValueError(f"{len(rolls)} rolls but {len(names)} names")
        row_counts: dict = {}
        len_counts: dict = {}
        n_runs = 0
        for roll in rolls:
            on = as_keys(roll)
            rows = np.concatenate([np.zeros((cfg.past_steps, K_KEYS), bool), on])
            starts, lengths, keys = runs_of(rows)
            refs = cls._refs(keys, cfg.relative)
            ons = onset_steps(rows)
            n = len(keys)
            n_runs += n
            for i in range(n):
                ref = refs[i]
                if ref is None:
                    continue
                lo = max(0, i - cfg.order + 1)
                toks = [cls._tok(keys[j], ref) for j in range(lo, min(i + 2, n))]
                cur = i - lo  # index of run i in toks
                if i + 1 < n:  # the next run's row
                    nxt = toks[cur + 1]
                    for m in range(1, cur + 2):
                        ctx = (m, tuple(toks[cur - m + 1 : cur + 1]))
                        key = (ctx, nxt)
                        row_counts[key] = row_counts.get(key, 0) + 1
                if i == 0 or i + 1 == n:  # the padding and the last run (cut by the roll's end)
                    continue
                s = int(starts[i])
                o0, o1 = np.searchsorted(ons, [s - cfg.past_steps, s], side="right")
                unit = tempo_unit(ons[o0:o1])
                if unit is None:
                    continue
                bins = [None if j == 0 else cls._bin_of(cfg, float(lengths[j]), unit) for j in range(lo, i + 1)]
                b = bins[-1]
                for m in range(1, cur + 2):
                    ctx = (m, tuple(toks[cur - m + 1 : cur + 1]), tuple(bins[cur - m + 1 : cur]))
                    key = (ctx, b)
                    len_counts[key] = len_counts.get(key, 0) + 1
        rows_tab: dict = {}
        for (ctx, nxt), c in row_counts.items():
            total, best, best_c = rows_tab.get(ctx, (0, None, 0))
            if c > best_c or (c == best_c and nxt < best):
                best, best_c = nxt, c
            rows_tab[ctx] = (total + c, best, best_c)
        rows_tab = {ctx: (v[0], v[1]) for ctx, v in rows_tab.items()}
        len_tab: dict = {}
        for (ctx, b), c in len_counts.items():
            len_tab.setdefault(ctx, []).append((b, c))
        len_tab = {ctx: tuple(sorted(v)) for ctx, v in len_tab.items()}
        return cls(cfg, rows_tab, len_tab, list(names), n_runs)

    # -- prediction ------------------------------------------------------------------------------
    def _next_row(self, keys: list, ref: int) -> tuple[int, ...] | None:
        toks = [self._tok(k, ref) for k in keys[-self.cfg.order :]]
        for m in range(len(toks), 0, -1):
            hit = self.rows.get((m, tuple(toks[-m:])))
            if hit is not None and hit[0] >= self.cfg.min_count:
                return tuple(k for k in (x + ref for x in hit[1]) if 0 <= k < K_KEYS)
        return None

    def _run_length(self, keys: list, bins: list, ref: int, unit: float, elapsed: int) -> int | None:
        """The predicted length of the last run of ``keys``, at least ``elapsed`` (equal: it ends
        now)."""
        toks = [self._tok(k, ref) for k in keys[-self.cfg.order :]]
        prev = bins[-len(toks) :][:-1]
        for m in range(len(toks), 0, -1):
            hist = self.lengths.get((m, tuple(toks[-m:]), tuple(prev[len(prev) - m + 1 :]) if m > 1 else ()))
            if hist is None:
                continue
            fits = [(c, b) for b, c in hist if self._length(b, unit) >= elapsed]
            if sum(c for c, _ in fits) >= self.cfg.min_count:
                c, b = max(fits, key=lambda cb: (cb[0], -cb[1]))  # most counts, then the lower bin
                return self._length(b, unit)
        return None

    def predict(self, past: np.ndarray, H: int = max(HORIZONS)) -> np.ndarray:
        past = np.asarray(past, bool)
        out = np.repeat(past[-1:], H, axis=0)  # hold, where the rollout stops
        unit = tempo_unit(onset_steps(past))
        starts, lengths, keys = runs_of(past)
        refs = self._refs(keys, self.cfg.relative)
        if unit is None or refs[-1] is None:
            return out
        keys = list(keys)
        bins: list = [None if j == 0 else self._bin(float(lengths[j]), unit) for j in range(len(keys) - 1)]
        bins.append(None)  # the current run's, unknown
        elapsed = int(lengths[-1])
        ref = refs[-1]
        pos = 0  # rows of out filled with the rollout
        while pos < H:
            total = self._run_length(keys, bins, ref, unit, elapsed)
            if total is None:
                out[pos:] = _row(keys[-1])
                return out
            stay = total - elapsed
            out[pos : pos + stay] = _row(keys[-1])
            pos += stay
            if pos >= H:
                break
            nxt = self._next_row(keys, ref)
            if nxt is None or nxt == keys[-1]:
                out[pos:] = _row(keys[-1])
                return out
            bins[-1] = self._bin(float(total), unit)
            keys.append(nxt)
            bins.append(None)
            if nxt and self.cfg.relative:
                ref = nxt[0]
            elapsed = 0
        return out

    # -- cache -----------------------------------------------------------------------------------
    def save(self, path: Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_bytes(gzip.compress(pickle.dumps(
            {"version": NGRAM_VERSION, "cfg": dataclasses.asdict(self.cfg), "rows": self.rows,
             "lengths": self.lengths, "trained_on": self.trained_on, "n_runs": self.n_runs},
            protocol=pickle.HIGHEST_PROTOCOL), compresslevel=3))
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> "NGram":
        d = pickle.loads(gzip.decompress(Path(path).read_bytes()))
        if d.get("version") != NGRAM_VERSION:
            raise ValueError(f"{path}: n-gram cache version {d.get('version')}, expected {NGRAM_VERSION}")
        return cls(NGramConfig(**d["cfg"]), d["rows"], d["lengths"], d["trained_on"], d["n_runs"])


def _row(keys: tuple[int, ...]) -> np.ndarray:
    r = np.zeros(K_KEYS, bool)
    r[list(keys)] = True
    return r


def ngram_cache_key(names: Sequence[str], cfg: NGramConfig, extra: object = None) -> str:
    """A short hash of what the counts depend on (the training rolls' names and how they were
    made, the config, the version)."""
    blob = json.dumps([NGRAM_VERSION, dataclasses.asdict(cfg), list(names), extra], sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]
