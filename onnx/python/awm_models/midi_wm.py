"""The MIDI world model of the piano duet (issue 7): the grid rule, the training data, the model,
its ONNX export and the note F1.

**The grid** (onnx/CONTRACT.md, "The MIDI grid"). The control grid is RoboPianist's piano roll at
``CONTROL_DT`` = 0.05 s, 88 keys per step (key 0 = A0 = MIDI 21). A world-model step is ``k``
control steps. At control step ``t``:

* past block ``b`` (0 = oldest, ``P - 1`` = newest) covers control steps
  ``t - (P - 1 - b) * k - k + 1 .. t - (P - 1 - b) * k`` (inclusive); a key is on in the block if it
  is on in any of its control steps; steps before 0 are off (``past_blocks``);
* future block ``b`` covers control steps ``t + 1 + b * k .. t + (b + 1) * k``, so control step
  ``t + j`` (``j >= 1``) is predicted by block ``(j - 1) // k`` (``expand_future``); a key is
  predicted on where ``future_prob >= 0.5``.

**The model** (MusicVAE-style, Roberts et al. 2018, with a multi-hot output): a bidirectional LSTM
reads the ``P`` past blocks; its two final hidden states give the posterior ``q(z | past)``
(mean and log-variance). A conductor LSTM, started from ``tanh(W z)``, runs one step per bar of
``BAR`` = 16 future blocks with zero input and gives one embedding per bar. A bar's decoder LSTM is
started from ``tanh(W emb)``; at each step it reads the previous step's multi-hot row and the bar's
embedding and gives 88 logits, one independent Bernoulli per key. The previous row of the first
future step is the newest past block; across bars the previous row is the last row of the previous
bar (MusicVAE passes the previous token across bar boundaries too).

Why multi-hot rather than MusicVAE's one-hot: MusicVAE's melody model is monophonic (a softmax over
"note on / note off / no event" tokens, one pitch at a time); its drum and trio models are not
piano polyphony either. The duet's songs sound 3-4 keys at once (the Nocturne's left-hand chords
under the melody), and the policy's goal rows are 88-key multi-hot rows. A softmax over chords
(2^88 classes, or the few thousand seen) would not generalise to unseen chords; 88 independent
Bernoullis conditioned on the previous row (and through the LSTM state on the whole history) can
emit any chord and give the per-key probability the contract's ``future_prob`` is.

**Deterministic decode** (what the exported graph computes): ``z`` = posterior mean; the row fed
back to the next step is ``(prob >= 0.5)`` as 0/1 (greedy); the output is the probabilities of that
greedy decode. The loops are unrolled at export (fixed ``P``, ``F``), with the LSTM cell written out
in Gemm/Add/Mul/Sigmoid/Tanh/Slice, so the graph runs in both tract and ONNX Runtime.

Training uses teacher forcing (the true previous row) with the VAE loss (BCE + beta * KL, free
bits), optionally mixing in the model's own greedy rows (scheduled sampling).
"""

from __future__ import annotations

import dataclasses
import gzip
import hashlib
import json
import math
import os
import warnings
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import torch
import torch.nn.functional as Fn
from torch import nn

K_KEYS = 88
MIN_PITCH = 21  # MIDI number of key 0 (A0)
MAX_PITCH = MIN_PITCH + K_KEYS - 1  # C8 = 108
CONTROL_DT = 0.05  # RoboPianist's control timestep (s)
BAR = 16  # world-model steps per conductor step ("bar")
GRAPH = "midi_world_model"

SONGS = {
    "twinkle": "TwinkleTwinkleRousseau",
    "nocturne": "NocturneRousseau",
}
SONG_ENVS = {s: f"RoboPianist-debug-{n}-v0" for s, n in SONGS.items()}


# ------------------------------------------------------------------------------------------------
# The grid rule


def midi_step_s(k: int) -> str:
    """``awm.midi_step_s`` for ``k`` control steps per world-model step ("0.05", "0.1", "0.15")."""
    return repr(round(k * CONTROL_DT, 6))


def k_from_midi_step_s(text: str) -> int:
    """The inverse: ``k = round(midi_step_s / 0.05)``; refuses a value off the control grid."""
    s = float(text)
    k = int(round(s / CONTROL_DT))
    if k < 1 or abs(k * CONTROL_DT - s) > 1e-6:
        raise ValueError(f"awm.midi_step_s {text!r} is not a positive multiple of {CONTROL_DT} s")
    return k


def _keys(roll: np.ndarray) -> np.ndarray:
    roll = np.asarray(roll)
    if roll.ndim != 2 or roll.shape[1] < K_KEYS:
        raise ValueError(f"a roll is [steps, >= {K_KEYS}] (88 keys, optionally + sustain), got {roll.shape}")
    return roll[:, :K_KEYS] > 0


def block_ends(roll: np.ndarray, k: int) -> np.ndarray:
    """``out[s]`` = the block of ``k`` control steps ending at ``s`` (``s - k + 1 .. s``, steps
    before 0 off), OR over its steps, bool ``[n, 88]``. Every past and future block is one row of
    this (``past_blocks`` and ``future_blocks`` gather from it)."""
    on = _keys(roll)
    out = on.copy()
    for d in range(1, k):
        out[d:] |= on[:-d] if d < len(on) else False
    return out


def past_blocks(roll: np.ndarray, t: int, P: int, k: int) -> np.ndarray:
    """The world model's input at control step ``t``: ``[P, 88]`` float32 0/1, oldest first.

    Block ``b`` covers control steps ``t - (P-1-b)*k - k + 1 .. t - (P-1-b)*k``; the newest block
    (``b = P-1``) is ``t-k+1 .. t``. A key is on in a block if it is on in any of its steps; steps
    before 0 are off. ``roll`` is ``[n, >= 88]`` (a 89th sustain column is ignored), ``0 <= t < n``.
    """
    on = _keys(roll)
    if not 0 <= t < len(on):
        raise ValueError(f"t = {t} is outside the roll (0 .. {len(on) - 1})")
    out = np.zeros((P, K_KEYS), np.float32)
    for b in range(P):
        hi = t - (P - 1 - b) * k  # last control step of the block
        lo = hi - k + 1
        if hi < 0:
            continue
        out[b] = on[max(lo, 0) : hi + 1].any(axis=0)
    return out


def future_blocks(roll: np.ndarray, t: int, F: int, k: int) -> np.ndarray:
    """The truth the output is compared with: ``[F, 88]`` float32 0/1; block ``b`` covers control
    steps ``t + 1 + b*k .. t + (b+1)*k`` (any-on); steps past the roll's end are off."""
    on = _keys(roll)
    out = np.zeros((F, K_KEYS), np.float32)
    for b in range(F):
        lo, hi = t + 1 + b * k, t + (b + 1) * k
        if lo < len(on):
            out[b] = on[lo : min(hi, len(on) - 1) + 1].any(axis=0)
    return out


def expand_future(prob: np.ndarray, k: int, horizon: int) -> np.ndarray:
    """The world model's output on the control grid: row ``j - 1`` is control step ``t + j``
    (``j = 1 .. horizon``) and equals block ``(j - 1) // k``. ``prob`` is ``[F, 88]`` (or
    ``[1, F, 88]``); ``horizon <= F * k``. Threshold at 0.5 for the predicted keys."""
    prob = np.asarray(prob)
    if prob.ndim == 3:
        prob = prob[0]
    if horizon > prob.shape[0] * k:
        raise ValueError(f"horizon {horizon} > F*k = {prob.shape[0] * k}")
    return prob[np.arange(horizon) // k]


# ------------------------------------------------------------------------------------------------
# Piano rolls of notes (RoboPianist's rule) and of the songs


def render_notes(pitch: Sequence[int], start: Sequence[float], end: Sequence[float],
                 dt: float = CONTROL_DT) -> np.ndarray:
    """Notes (MIDI pitch, start/end in s) -> key roll ``[n, 88]`` uint8, by RoboPianist's rule
    (``NoteTrajectory.seq_to_trajectory``, note_seq's ``sequence_to_pianoroll`` with
    ``onset_window=0``): a note covers frames ``int(start/dt) .. max(that + 1, ceil(end/dt)) - 1``;
    ``n = int(max end / dt + 1)``; a key is on at a frame it is covered, except at an onset frame
    when it was also covered the frame before (the one-step gap between repeated presses).
    Pitches outside 21..108 are skipped. ``tests/test_midi_wm.py`` checks this against
    RoboPianist's own function."""
    pitch = np.asarray(pitch, np.int64)
    start = np.asarray(start, np.float64)
    end = np.asarray(end, np.float64)
    fps = 1.0 / dt
    total = float(end.max()) if len(end) else 0.0
    n = int(total * fps + 1)
    active = np.zeros((n, K_KEYS), bool)
    onset = np.zeros((n, K_KEYS), bool)
    for p, s, e in zip(pitch, start, end):
        if p < MIN_PITCH or p > MAX_PITCH:
            continue
        a = int(s * fps)
        b = max(a + 1, int(math.ceil(e * fps)))
        key = p - MIN_PITCH
        active[a:b, key] = True
        if a < n:
            onset[a, key] = True
    on = active.copy()
    on[1:] &= ~(active[:-1] & onset[1:])
    return on.astype(np.uint8)


def _quiet_robopianist():
    os.environ.setdefault("MUJOCO_GL", "disable")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from robopianist import music
        from robopianist.music import midi_file
    return music, midi_file


def song_roll(song: str) -> np.ndarray:
    """The control-grid roll ``[n, 89]`` uint8 (88 keys + sustain) of a shipped song, built as the
    environment builds it: ``music.load`` (the library's MidiFile), ``NoteTrajectory.from_midi``
    at 0.05 s, ``add_initial_buffer_time`` (the task's default, 0 s)."""
    music, midi_file = _quiet_robopianist()
    midi = music.load(SONGS[song])
    traj = midi_file.NoteTrajectory.from_midi(midi, CONTROL_DT)
    traj.add_initial_buffer_time(0.0)
    roll = np.zeros((len(traj.notes), K_KEYS + 1), np.uint8)
    for t, step in enumerate(traj.notes):
        for note in step:
            roll[t, note.key] = 1
        roll[t, K_KEYS] = int(traj.sustains[t])
    return roll


def song_notes(song: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pitch, start_s, end_s) of a shipped song's NoteSequence (for the renderer's test)."""
    music, _ = _quiet_robopianist()
    seq = music.load(SONGS[song]).seq
    return (np.array([n.pitch for n in seq.notes]), np.array([n.start_time for n in seq.notes]),
            np.array([n.end_time for n in seq.notes]))


# ------------------------------------------------------------------------------------------------
# The music21 corpus


# The training corpus: what music21's corpus (PyPI) ships, in groups.
# "chorales": Bach's four-part chorales (every .mxl/.krn/.xml under bach/, the .rntxt analyses left
# out). "keyboard": the piano pieces and songs with piano. "quartets": string quartets (four voices,
# faster figuration). Corpus v2 (issue 25) adds: "quartets2", every other quartet movement music21
# ships (Beethoven, Haydn, Mozart); "madrigals", Monteverdi's five-voice madrigals; "folk", the
# monophonic folk tunes of the Essen collection and O'Neill's 1850 (thousands of short tunes: the
# phrase repetition and steady meter of a children's song, which the art music lacks). None is
# Chopin's Nocturne Op. 9 No. 2; a piece whose melody contains the Twinkle tune's opening is
# dropped (``has_twinkle``), so neither evaluation song is seen in training.
KEYBOARD = (
    "mozart/k545", "joplin/maple_leaf_rag", "chopin/mazurka06-2", "schumann_clara/polonaise_op1n1",
    "schumann_clara/polonaise_op1n2", "schumann_clara/polonaise_op1n3", "schumann_clara/polonaise_op1n4",
    "schumann_clara/opus17", "cpebach/h186", "beach/prayer_of_a_tired_child", "schubert/Lindenbaum",
    "schumann_robert/dichterliebe_no2",
)
QUARTETS = ("haydn/opus74no1", "mozart/k458")
QUARTETS2 = ("beethoven", "haydn", "mozart")  # every movement not already in KEYBOARD/QUARTETS
MADRIGALS = ("monteverdi",)
FOLK = ("essenFolksong", "oneills1850")
# Groups of each corpus version. v1: the bundled model's (issue 7).
CORPORA = {
    "v1": ("chorales", "keyboard", "quartets"),
    "v2": ("chorales", "keyboard", "quartets", "quartets2", "madrigals", "folk"),
}
DEFAULT_CORPUS = "v1"
# Held out of training, for choosing k and watching the fit (every 20th chorale and one piano piece;
# every 20th piece of the v2 groups).
VAL_KEYBOARD = ("chopin/mazurka06-2",)
CORPUS_VERSION = 1
# The Twinkle tune's opening as melodic intervals (C C G G A A G: 0 +7 0 +2 0 -2).
TWINKLE_INTERVALS = (0, 7, 0, 2, 0, -2)
# essen's test files are parser tests, not songs.
_SKIP_FILES = ("test0", "test1", "testd", "teste")


def _best_files(root: Path, w: str, pref: dict) -> dict:
    base = root / w
    files = sorted(base.rglob("*")) if base.is_dir() else sorted(base.parent.glob(base.name + ".*"))
    best: dict[str, Path] = {}
    for f in files:
        if f.suffix not in pref:
            continue
        stem = str(f.relative_to(root).with_suffix(""))
        if stem not in best or pref[f.suffix] < pref[best[stem].suffix]:
            best[stem] = f
    return best


def corpus_paths(groups: Sequence[str] | None = None) -> list[tuple[str, str, Path]]:
    """(group, name, path) of every corpus file used, sorted, one file per piece (the first of a
    piece's formats in .mxl, .xml, .krn order; .abc for the folk collections, one file holding many
    tunes)."""
    from music21 import corpus

    groups = CORPORA["v1"] if groups is None else tuple(groups)
    root = Path(corpus.__file__).parent
    out = []
    seen = set()
    pref = {".mxl": 0, ".xml": 1, ".musicxml": 1, ".krn": 2}
    if "chorales" in groups:
        chorales = sorted((p for p in corpus.getComposer("bach") if p.suffix in pref),
                          key=lambda p: (str(p.with_suffix("")), pref[p.suffix]))
        for p in chorales:
            name = str(p.relative_to(root).with_suffix(""))
            if name not in seen:
                seen.add(name)
                out.append(("chorales", name, p))
    taken = set()
    for group, works in (("keyboard", KEYBOARD), ("quartets", QUARTETS)):
        for w in works:
            best = _best_files(root, w, pref)
            if not best:
                raise FileNotFoundError(f"music21 corpus has no {w}")
            taken.update(best)
            if group in groups:
                out.extend((group, stem, best[stem]) for stem in sorted(best))
    for group, works, p2 in (("quartets2", QUARTETS2, pref), ("madrigals", MADRIGALS, pref),
                             ("folk", FOLK, {".abc": 0})):
        if group not in groups:
            continue
        for w in works:
            best = _best_files(root, w, p2)
            if not best:
                raise FileNotFoundError(f"music21 corpus has no {w}")
            out.extend((group, stem, best[stem]) for stem in sorted(best)
                       if stem not in taken and Path(stem).name not in _SKIP_FILES)
    return out


def is_validation(name: str, index_in_group: int, group: str) -> bool:
    if group in ("chorales", "quartets2", "madrigals", "folk"):
        return index_in_group % 20 == 0
    return any(name.startswith(v) for v in VAL_KEYBOARD)


def _notes_of(score) -> dict:
    flat = score.stripTies().flatten()
    pitch, on, off = [], [], []
    for el in flat.notes:
        if type(el).__name__ == "ChordSymbol":  # an abc chord name, not a sounding note
            continue
        ql = float(el.duration.quarterLength)
        if ql <= 0:  # grace notes
            continue
        o = float(el.offset)
        for p in el.pitches:
            pitch.append(int(p.midi))
            on.append(o)
            off.append(o + ql)
    return {"pitch": pitch, "on": on, "off": off}


def has_twinkle(piece: dict) -> bool:
    """True where the melody (the highest pitch at each onset) contains the Twinkle tune's opening
    intervals in any key (``TWINKLE_INTERVALS``): such a piece would leak the evaluation song."""
    by: dict[float, int] = {}
    for p, o in zip(piece["pitch"], piece["on"]):
        by[o] = max(by.get(o, -1), p)
    mel = [by[o] for o in sorted(by)]
    iv = tuple(b - a for a, b in zip(mel, mel[1:]))
    n = len(TWINKLE_INTERVALS)
    return any(iv[i : i + n] == TWINKLE_INTERVALS for i in range(len(iv) - n + 1))


def parse_piece(path: Path) -> dict:
    """A corpus file -> its notes in quarter lengths: pitch (MIDI), onset, offset (ties joined)."""
    return parse_file(path)[0][1]


def parse_file(path: Path) -> list[tuple[str, dict]]:
    """A corpus file -> [(suffix, notes)]: one entry for a score, one per tune (suffix ``#i``) for
    an abc collection (an Opus)."""
    from music21 import converter, stream

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = converter.parse(str(path))
        if isinstance(s, stream.Opus):
            return [(f"#{i}", _notes_of(sc)) for i, sc in enumerate(s.scores)]
        return [("", _notes_of(s))]


def default_cache_dir() -> Path:
    return Path(__file__).resolve().parents[3] / "target" / "midi_wm_cache"


def load_corpus(cache_dir: Path | None = None, limit: int | None = None,
                groups: Sequence[str] | None = None, log=print,
                corpus: str = DEFAULT_CORPUS) -> list[dict]:
    """Every piece of ``corpus_paths()`` as {group, name, val, pitch, on, off}, parsed once and
    cached per group (gzip JSON under ``cache_dir``, default ``target/midi_wm_cache/``,
    git-ignored). ``corpus`` picks the groups (``CORPORA``: "v1", the bundled model's, or "v2");
    ``groups`` keeps only those of them, ``limit`` the first ``limit`` files of each (the smoke
    run). A piece whose melody holds the Twinkle tune's opening (``has_twinkle``) is dropped."""
    import music21

    if corpus not in CORPORA:
        raise ValueError(f"unknown corpus {corpus!r}: expected one of {sorted(CORPORA)}")
    cache_dir = Path(cache_dir or default_cache_dir())
    cache_dir.mkdir(parents=True, exist_ok=True)
    use = [g for g in CORPORA[corpus] if groups is None or g in groups]
    paths = corpus_paths(use)
    if corpus == "v1" and groups is None and limit is None:  # the v1 cache: one file for all
        key = hashlib.sha256(json.dumps([CORPUS_VERSION, music21.__version__,
                                         [n for _, n, _ in paths]]).encode()).hexdigest()[:16]
        old = cache_dir / f"corpus-{key}.json.gz"
        if old.exists():
            return json.loads(gzip.decompress(old.read_bytes()))
    by: dict[str, list] = {}
    for g, n, p in paths:
        by.setdefault(g, []).append((g, n, p))
    if limit is not None:
        by = {g: v[:limit] for g, v in by.items()}
    import time

    pieces = []
    for g in use:
        files = by.get(g, [])
        key = hashlib.sha256(json.dumps([CORPUS_VERSION, music21.__version__, g,
                                         [n for _, n, _ in files]]).encode()).hexdigest()[:16]
        cache = cache_dir / f"corpus-{g}-{key}.json.gz"
        if cache.exists():
            pieces += json.loads(gzip.decompress(cache.read_bytes()))
            continue
        t0 = time.time()
        got = []
        i = 0
        dropped = 0
        for group, name, path in files:
            for suffix, notes in parse_file(path):
                val = is_validation(name, i, group)  # counted over every entry, as v1 counted files
                i += 1
                if not notes["pitch"]:
                    continue
                if has_twinkle(notes):
                    dropped += 1
                    continue
                got.append({"group": group, "name": name + suffix, "val": val, **notes})
        cache.write_bytes(gzip.compress(json.dumps(got).encode()))
        log(f"parsed {len(got)} {g} pieces ({dropped} dropped: the Twinkle tune) in "
            f"{time.time() - t0:.0f} s -> {cache}")
        pieces += got
    return pieces


@dataclasses.dataclass(frozen=True)
class Augment:
    """How a corpus piece is performed: tempo (quarter notes per minute, log-uniform), transposition
    (semitones, uniform, only shifts keeping every note in the 88 keys), articulation (each note
    sounds this fraction of its written length, uniform)."""
    qpm: tuple[float, float] = (60.0, 150.0)
    shift: tuple[int, int] = (-6, 6)
    legato: tuple[float, float] = (0.55, 1.0)


def render_piece(piece: dict, rng: np.random.Generator, aug: Augment = Augment()) -> np.ndarray:
    """One seeded performance of a corpus piece on the control grid: ``[n, 88]`` uint8."""
    pitch = np.asarray(piece["pitch"])
    on = np.asarray(piece["on"])
    off = np.asarray(piece["off"])
    qpm = math.exp(rng.uniform(math.log(aug.qpm[0]), math.log(aug.qpm[1])))
    lo = max(aug.shift[0], MIN_PITCH - int(pitch.min()))
    hi = min(aug.shift[1], MAX_PITCH - int(pitch.max()))
    shift = int(rng.integers(lo, hi + 1)) if lo <= hi else 0
    legato = rng.uniform(*aug.legato)
    spq = 60.0 / qpm
    start = on * spq
    end = start + (off - on) * spq * legato
    return render_notes(pitch + shift, start, end)


class Windows:
    """Training/validation windows over rolls: each roll's ``block_ends`` rows, padded in front with
    ``P*k`` off rows, concatenated; a window (roll, t) gathers its ``P`` past and ``F`` future blocks
    from there. Only ``t`` with a full future inside the roll are drawn."""

    def __init__(self, rolls: Iterable[np.ndarray], P: int, F: int, k: int):
        self.P, self.F, self.k = P, F, k
        pad = P * k
        parts, raw, starts = [], [], []
        base = 0
        for r in rolls:
            n = len(r)
            if n - 1 - F * k < 0:
                continue
            be = block_ends(r, k)
            parts.append(np.zeros((pad, K_KEYS), bool))
            parts.append(be)
            raw.append(np.zeros((pad, K_KEYS), bool))
            raw.append(_keys(r))
            ts = np.arange(0, n - F * k)
            starts.append(base + pad + ts)
            base += pad + n
        # 0/1 rows kept as bytes (a float copy of corpus v2 would take ~8 GB); gather converts
        self.buf = (torch.from_numpy(np.concatenate(parts).astype(np.uint8)) if parts
                    else torch.zeros(0, K_KEYS, dtype=torch.uint8))
        self.raw = np.concatenate(raw) if raw else np.zeros((0, K_KEYS), bool)
        self.anchor = np.concatenate(starts) if starts else np.zeros(0, np.int64)
        self.past_off = -(P - 1 - np.arange(P)) * k
        self.fut_off = (np.arange(F) + 1) * k

    def __len__(self) -> int:
        return len(self.anchor)

    def gather(self, anchors: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        pi = anchors[:, None] + self.past_off[None, :]
        fi = anchors[:, None] + self.fut_off[None, :]
        return (self.buf[torch.from_numpy(pi)].to(torch.float32),
                self.buf[torch.from_numpy(fi)].to(torch.float32))

    def control_future(self, anchors: np.ndarray, horizon: int) -> np.ndarray:
        """The control rows t+1 .. t+horizon of each window, bool [N, horizon, 88]."""
        return self.raw[anchors[:, None] + 1 + np.arange(horizon)[None, :]]

    def sample(self, rng: np.random.Generator, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        return self.gather(self.anchor[rng.integers(0, len(self.anchor), batch)])


# ------------------------------------------------------------------------------------------------
# The model


@dataclasses.dataclass(frozen=True)
class MidiWMConfig:
    name: str = "realtime"
    P: int = 64
    F: int = 64
    k: int = 2
    enc_hidden: int = 64
    z: int = 48
    cond_hidden: int = 96
    dec_hidden: int = 160
    enc_frame: int = 4
    # The copy input (issue 25; 0 = off, the bundled v1 model): lags 1 .. copy_lags blocks. At each
    # future step the decoder also reads the roll copy_lags .. 1 blocks back (past, then its own
    # rows), weighted by a softmax over lags of how well the past repeats at each lag.
    copy_lags: int = 0
    # The decode's onset bias (issue 25; 0 = off): added to the logit of a key that is off in the
    # previous row, in the unrolled decodes only (training is unchanged), so a new note is emitted
    # at a lower probability than a held one. A decoding choice, measured in midi/README.md.
    onset_bias: float = 0.0

    def dims(self) -> dict[str, int]:
        return {"F": self.F, "K": K_KEYS, "P": self.P}

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "MidiWMConfig":
        return cls(**json.loads(text))


def _cell(g: torch.Tensor, c: torch.Tensor, H: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The LSTM cell after its gate pre-activations ``g = [i | f | g | o]`` (PyTorch's order),
    in basic ops (Split, Sigmoid, Tanh, Mul, Add)."""
    i, f, gg, o = g.split([H, H, H, H], dim=-1)
    c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(gg)
    return torch.sigmoid(o) * torch.tanh(c), c


def _param(*shape: int) -> nn.Parameter:
    return nn.Parameter(torch.empty(*shape))


class MidiWorldModel(nn.Module):
    """``forward(past_roll [B, P, 88]) -> future_prob [B, F, 88]``: the deterministic greedy decode
    (what is exported). ``teacher_forced(past, future)`` is the training pass.

    The LSTM weights are stored transposed (``[inputs, 4H]``, gates i, f, g, o) and used as they
    are by the unrolled decode, so each is one initializer of the graph under its parameter name
    (``load_from_onnx`` reads them back); training runs the same weights through PyTorch's fused
    ``torch.lstm``. The encoder reads the past in frames of ``enc_frame`` blocks (one LSTM step per
    frame, the frame's rows concatenated): the unrolled graph stays near 1,500 nodes. tract's
    load-time optimiser grows faster than linearly with the node count: a first export with a
    64-step encoder and per-gate slices had 7,000 nodes and took ~55 s to load in tract's Python
    bindings; this one loads in 6-8 s."""

    def __init__(self, cfg: MidiWMConfig):
        super().__init__()
        if cfg.F % BAR:
            raise ValueError(f"F = {cfg.F} is not a multiple of the bar ({BAR})")
        if cfg.P % cfg.enc_frame:
            raise ValueError(f"P = {cfg.P} is not a multiple of enc_frame = {cfg.enc_frame}")
        self.cfg = cfg
        K, He, Z, Hc, Hd = K_KEYS, cfg.enc_hidden, cfg.z, cfg.cond_hidden, cfg.dec_hidden
        Ke = K * cfg.enc_frame
        # encoder, forward and backward direction
        self.enc_wx = _param(Ke, 4 * He)
        self.enc_wh = _param(He, 4 * He)
        self.enc_b = _param(4 * He)
        self.enc_wx_r = _param(Ke, 4 * He)
        self.enc_wh_r = _param(He, 4 * He)
        self.enc_b_r = _param(4 * He)
        self.to_post = nn.Linear(2 * He, 2 * Z)
        self.z_to_cond = nn.Linear(Z, 2 * Hc)
        # the conductor's input is always zero (as in MusicVAE): only its recurrent weights matter
        self.cond_wh = _param(Hc, 4 * Hc)
        self.cond_b = _param(4 * Hc)
        self.emb_to_dec = nn.Linear(Hc, 2 * Hd)
        # decoder: rows [previous multi-hot row (K) | hidden (Hd)], and the bar embedding's part
        self.dec_wxh = _param(K + Hd, 4 * Hd)
        self.dec_we = _param(Hc, 4 * Hd)
        self.dec_b = _param(4 * Hd)
        self.out = nn.Linear(Hd, K)
        if cfg.copy_lags:
            if not 1 <= cfg.copy_lags <= cfg.P:
                raise ValueError(f"copy_lags = {cfg.copy_lags} is not in 1 .. P = {cfg.P}")
            L = cfg.copy_lags
            self.dec_wc = _param(K, 4 * Hd)  # the copy row's part of the decoder's input
            self.copy_sim_frames = _param(1)  # weight of the rows' self-similarity at a lag
            self.copy_sim_onsets = _param(1)  # weight of the onsets' self-similarity at a lag
            self.copy_bias = _param(L)  # a prior over lags (index l = lag l + 1)
            self.copy_gain = _param(1)  # direct logit path of the copy row
            self.prev_gain = _param(1)  # direct logit path of the previous row
            P = cfg.P
            # constants of lag_weights: for lag l+1, the flat indices (i, i - lag) of the Gram
            # matrix (padded with an index to a zero), and the masks summing |x_i|^2 over i >= lag
            # and over i < P - lag
            idx = torch.full((L, P), P * P, dtype=torch.int64)
            m_hi = torch.zeros(P, L)
            m_lo = torch.zeros(P, L)
            for lag in range(1, L + 1):
                i = torch.arange(lag, P)
                idx[lag - 1, : P - lag] = i * P + (i - lag)
                m_hi[lag:, lag - 1] = 1.0
                m_lo[: P - lag, lag - 1] = 1.0
            self.register_buffer("_lag_idx", idx, persistent=False)
            self.register_buffer("_lag_hi", m_hi, persistent=False)
            self.register_buffer("_lag_lo", m_lo, persistent=False)
        with torch.no_grad():
            if cfg.copy_lags:
                self.dec_wc.uniform_(-1 / math.sqrt(Hd), 1 / math.sqrt(Hd))
                self.copy_sim_frames.fill_(4.0)
                self.copy_sim_onsets.fill_(4.0)
                self.copy_bias.zero_()
                self.copy_gain.zero_()
                self.prev_gain.zero_()
            for w, fan in ((self.enc_wx, He), (self.enc_wh, He), (self.enc_wx_r, He), (self.enc_wh_r, He),
                           (self.cond_wh, Hc), (self.dec_wxh, Hd), (self.dec_we, Hd)):
                w.uniform_(-1 / math.sqrt(fan), 1 / math.sqrt(fan))
            nn.init.orthogonal_(self.cond_wh)
            for bias, H in ((self.enc_b, He), (self.enc_b_r, He), (self.cond_b, Hc), (self.dec_b, Hd)):
                bias.zero_()
                bias[H : 2 * H] = 1.0  # forget-gate bias 1
            self.out.bias.fill_(-4.0)  # near the prior of a key being on

    # -- shared pieces ---------------------------------------------------------------------------
    def _frames(self, past: torch.Tensor) -> torch.Tensor:
        B, P, K = past.shape
        return past.reshape(B, P // self.cfg.enc_frame, self.cfg.enc_frame * K)

    def lag_weights(self, past: torch.Tensor) -> torch.Tensor:
        """``[B, L]``, index ``l`` = lag ``L - l`` blocks (oldest first, the order of the last ``L``
        rows): a softmax over lags of ``w_f cos_frames + w_o cos_onsets + copy_bias``, where ``cos``
        at a lag is the cosine similarity of the past with itself shifted by that lag, of the rows
        and of the onsets ``relu(x_i - x_{i-1})``. The lagged products are diagonals of the Gram
        matrix, gathered by constant indices (a dozen graph nodes for all lags)."""
        B, P, K = past.shape
        ons = torch.relu(past - torch.cat([torch.zeros(B, 1, K), past[:, :-1]], dim=1))
        feats = []
        for x in (past, ons):
            gram = torch.bmm(x, x.transpose(1, 2)).reshape(B, P * P)
            gram = torch.cat([gram, torch.zeros(B, 1)], dim=1)
            num = gram[:, self._lag_idx].sum(-1)  # [B, L]
            r = (x * x).sum(-1)  # [B, P]
            den = torch.sqrt((r @ self._lag_hi) * (r @ self._lag_lo) + 1e-6)
            feats.append(num / den)  # index lag - 1
        logit = self.copy_sim_frames * feats[0] + self.copy_sim_onsets * feats[1] + self.copy_bias
        return torch.softmax(logit, dim=-1).flip(-1)

    def copy_rows(self, past: torch.Tensor, future: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """Teacher forcing: the copy row of each future step ``[B, F, 88]`` from the true rows."""
        P, L = self.cfg.P, self.cfg.copy_lags
        seq = torch.cat([past, future], dim=1)
        win = seq.unfold(1, L, 1)[:, P - L : P - L + future.shape[1]]  # [B, F, 88, L], oldest first
        return torch.einsum("bfkl,bl->bfk", win, w)

    def posterior(self, past: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """q(z | past): (mu, logvar) [B, Z], with the fused bidirectional LSTM (training)."""
        B = past.shape[0]
        He = self.cfg.enc_hidden
        zb = torch.zeros(4 * He)
        h0 = torch.zeros(2, B, He)
        _, h, _ = torch.lstm(self._frames(past), (h0, h0),
                             [self.enc_wx.t(), self.enc_wh.t(), self.enc_b, zb,
                              self.enc_wx_r.t(), self.enc_wh_r.t(), self.enc_b_r, zb],
                             True, 1, 0.0, self.training, True, True)
        mu, logvar = self.to_post(torch.cat([h[0], h[1]], dim=-1)).chunk(2, dim=-1)
        return mu, logvar

    def conductor(self, z: torch.Tensor) -> list[torch.Tensor]:
        """z [B, Z] -> one embedding [B, Hc] per bar."""
        Hc = self.cfg.cond_hidden
        h, c = torch.tanh(self.z_to_cond(z)).split([Hc, Hc], dim=-1)
        embs = []
        for _ in range(self.cfg.F // BAR):
            h, c = _cell(torch.addmm(self.cond_b, h, self.cond_wh), c, Hc)
            embs.append(h)
        return embs

    def bar_state(self, emb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        Hd = self.cfg.dec_hidden
        h, c = torch.tanh(self.emb_to_dec(emb)).split([Hd, Hd], dim=-1)
        return h, c

    # -- training --------------------------------------------------------------------------------
    def teacher_forced(self, past: torch.Tensor, future: torch.Tensor, sample: bool = True,
                       prev: torch.Tensor | None = None):
        """Logits ``[B, F, 88]`` of each future step given the true previous row (or ``prev``,
        the rows to feed back, ``[B, F, 88]``), and the posterior (mu, logvar)."""
        B, F, K = future.shape[0], self.cfg.F, K_KEYS
        Hd = self.cfg.dec_hidden
        mu, logvar = self.posterior(past)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if sample else mu
        emb = torch.stack(self.conductor(z), dim=1)  # [B, nb, Hc]
        nb = F // BAR
        if prev is None:
            prev = torch.cat([past[:, -1:], future[:, :-1]], dim=1)
        parts, w_in = [prev], [self.dec_wxh[:K]]
        if self.cfg.copy_lags:
            cp = self.copy_rows(past, future, self.lag_weights(past))
            parts.append(cp)
            w_in.append(self.dec_wc)
        x = torch.cat(parts + [emb.repeat_interleave(BAR, dim=1)], dim=-1).reshape(B * nb, BAR, -1)
        h0, c0 = self.bar_state(emb)  # [B, nb, Hd]
        w_ih = torch.cat(w_in + [self.dec_we], dim=0).t()
        w_hh = self.dec_wxh[K:].t()
        y, _, _ = torch.lstm(x, (h0.reshape(1, B * nb, Hd), c0.reshape(1, B * nb, Hd)),
                             [w_ih, w_hh, self.dec_b, torch.zeros(4 * Hd)],
                             True, 1, 0.0, self.training, False, True)
        logits = self.out(y.reshape(B, F, Hd))
        if self.cfg.copy_lags:
            logits = logits + self.copy_gain * cp + self.prev_gain * prev
        return logits, mu, logvar

    def _step(self, bar_bias, prev, h, c, win, w):
        """One decoder step of the unrolled decodes: (logit, h, c); ``win`` = the last
        ``copy_lags`` rows ``[B, L, 88]`` (copy models)."""
        Hd = self.cfg.dec_hidden
        g = torch.addmm(bar_bias, torch.cat([prev, h], dim=-1), self.dec_wxh)
        cp = None
        if self.cfg.copy_lags:
            # [B, 88]; the export (B = 1) keeps the window 2-D: one MatMul
            cp = w @ win if win.dim() == 2 else torch.bmm(w.unsqueeze(1), win).squeeze(1)
            g = g + cp @ self.dec_wc
        h, c = _cell(g, c, Hd)
        logit = self.out(h)
        if cp is not None:
            logit = logit + self.copy_gain * cp + self.prev_gain * prev
        if self.cfg.onset_bias:
            logit = logit + self.cfg.onset_bias * (1.0 - prev)
        return logit, h, c

    def free_running(self, past: torch.Tensor, future: torch.Tensor, teacher: float = 0.0,
                     sample: bool = True, gen: torch.Generator | None = None):
        """Logits ``[B, F, 88]`` of the decode that feeds back its own greedy rows, as at inference
        (scheduled sampling: each fed-back cell is the true one with probability ``teacher``).
        Trained against the truth, each output approaches the probability that the key sounds at
        that step given the past and the model's own greedy path, which is what the exported
        decode emits. The threshold passes no gradient; the LSTM state does."""
        B, F, K = future.shape[0], self.cfg.F, K_KEYS
        Hd = self.cfg.dec_hidden
        mu, logvar = self.posterior(past)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if sample else mu
        prev = past[:, -1]
        L = self.cfg.copy_lags
        w = self.lag_weights(past) if L else None
        win = past[:, past.shape[1] - L :] if L else None
        out = []
        for bar, e in enumerate(self.conductor(z)):
            h, c = self.bar_state(e)
            bar_bias = torch.addmm(self.dec_b, e, self.dec_we)
            for j in range(BAR):
                logit, h, c = self._step(bar_bias, prev, h, c, win, w)
                out.append(logit)
                prev = (logit.detach() >= 0).to(torch.float32)
                if teacher > 0:
                    s = bar * BAR + j
                    use = (torch.rand(B, 1, generator=gen) < teacher).to(torch.float32)
                    prev = use * future[:, s] + (1 - use) * prev
                if L:
                    win = torch.cat([win[:, 1:], prev.unsqueeze(1)], dim=1)
        return torch.stack(out, dim=1), mu, logvar

    # -- the deterministic decode (exported) -----------------------------------------------------
    def encode_mean(self, past: torch.Tensor) -> torch.Tensor:
        """z = posterior mean, the bidirectional LSTM unrolled in Gemm + cell steps."""
        B = past.shape[0]
        He, Z = self.cfg.enc_hidden, self.cfg.z
        n = self.cfg.P // self.cfg.enc_frame
        x = self._frames(past).reshape(B * n, -1) if B == 1 else None
        finals = []
        for wx, wh, b, order in ((self.enc_wx, self.enc_wh, self.enc_b, range(n)),
                                 (self.enc_wx_r, self.enc_wh_r, self.enc_b_r, reversed(range(n)))):
            if B == 1:  # one Gemm for every frame's input part, then one row per step
                rows = torch.addmm(b, x, wx).split(1, dim=0)
            else:
                xf = self._frames(past)
                rows = [torch.addmm(b, xf[:, j], wx) for j in range(n)]
            h = c = torch.zeros(B, He)
            for j in order:
                h, c = _cell(torch.addmm(rows[j], h, wh), c, He)
            finals.append(h)
        mu, _ = self.to_post(torch.cat(finals, dim=-1)).split([Z, Z], dim=-1)
        return mu

    def forward(self, past_roll: torch.Tensor) -> torch.Tensor:
        B, P, K = past_roll.shape
        Hd = self.cfg.dec_hidden
        z = self.encode_mean(past_roll)
        prev = past_roll[:, P - 1 : P, :].reshape(B, K)
        L = self.cfg.copy_lags
        w = self.lag_weights(past_roll) if L else None
        win = (past_roll[0, P - L :] if B == 1 else past_roll[:, P - L :]) if L else None
        probs = []
        for e in self.conductor(z):
            h, c = self.bar_state(e)
            bar_bias = torch.addmm(self.dec_b, e, self.dec_we)  # [B, 4Hd], the bar's constant part
            for _ in range(BAR):
                logit, h, c = self._step(bar_bias, prev, h, c, win, w)
                p = torch.sigmoid(logit)
                probs.append(p)
                prev = (p >= 0.5).to(torch.float32)
                if L:
                    win = (torch.cat([win[1:], prev], dim=0) if win.dim() == 2
                           else torch.cat([win[:, 1:], prev.unsqueeze(1)], dim=1))
        return torch.stack(probs, dim=1) if B > 1 else torch.cat(probs, dim=0).reshape(1, self.cfg.F, K)


def param_count(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def vae_loss(logits: torch.Tensor, future: torch.Tensor, mu: torch.Tensor, logvar: torch.Tensor,
             beta: float, free_bits: float, pos_weight: float = 1.0,
             weight: torch.Tensor | None = None
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(loss, reconstruction BCE summed over keys per step, KL per window), batch means.
    ``pos_weight`` > 1 weighs a sounding key's term up: the output then reaches 0.5 where the
    probability is ``1 / (1 + pos_weight)``, moving the fixed 0.5 threshold toward F1's optimum.
    ``weight`` (``[B, F, 88]``, optional; ``transition_weight``) multiplies each cell's term."""
    pw = None if pos_weight == 1.0 else torch.tensor(pos_weight)
    rec = Fn.binary_cross_entropy_with_logits(logits, future, reduction="none", pos_weight=pw,
                                              weight=weight).sum(-1).mean()
    kl = (0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar)).sum(-1).mean()
    loss = rec + beta * torch.clamp(kl, min=free_bits) / logits.shape[1]
    return loss, rec, kl


def transition_weight(past: torch.Tensor, future: torch.Tensor, onset: float = 1.0,
                      offset: float = 1.0) -> torch.Tensor | None:
    """Per-cell BCE weights that single out the cells "hold" gets wrong: ``onset`` where a key is
    on in a future step and off in the true step before it (a new note), ``offset`` where it is
    off and was on (a release), 1 elsewhere. ``None`` when both are 1 (the plain loss)."""
    if onset == 1.0 and offset == 1.0:
        return None
    prev = torch.cat([past[:, -1:], future[:, :-1]], dim=1)
    return 1.0 + (onset - 1.0) * future * (1 - prev) + (offset - 1.0) * (1 - future) * prev


# ------------------------------------------------------------------------------------------------
# F1


def f1_counts(pred: np.ndarray, truth: np.ndarray) -> tuple[int, int, int]:
    """(true positives, false positives, false negatives) over all cells of two equal-shape arrays
    (anything > 0 or True counts as on; pass ``prob >= 0.5`` for a model's prediction)."""
    p = np.asarray(pred) > 0
    t = np.asarray(truth) > 0
    if p.shape != t.shape:
        raise ValueError(f"shapes differ: {p.shape} vs {t.shape}")
    tp = int(np.count_nonzero(p & t))
    return tp, int(np.count_nonzero(p)) - tp, int(np.count_nonzero(t)) - tp


def f1_from_counts(tp: int, fp: int, fn: int) -> dict:
    """Micro precision, recall, F1. A ratio with nothing to count (0/0) is 1.0, as RoboPianist's
    ``zero_division=1``: predicting nothing where nothing sounds is right."""
    prec = tp / (tp + fp) if tp + fp else 1.0
    rec = tp / (tp + fn) if tp + fn else 1.0
    f1 = 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else 1.0
    return {"f1": f1, "precision": prec, "recall": rec, "tp": tp, "fp": fp, "fn": fn}


def hold_prediction(past: np.ndarray, F: int) -> np.ndarray:
    """Trivial predictor: the newest past block, repeated ``F`` times."""
    return np.repeat(np.asarray(past)[-1:], F, axis=0)


def repeat_bar_prediction(past: np.ndarray, F: int, bar: int = BAR) -> np.ndarray:
    """Trivial predictor: the last ``bar`` past blocks, repeated (block b = past[P - bar + b % bar])."""
    past = np.asarray(past)
    P = past.shape[0]
    return past[P - bar + (np.arange(F) % bar)]


# ------------------------------------------------------------------------------------------------
# ONNX export


def graph_metadata(cfg: MidiWMConfig, trained: bool, seed: int, extra: dict | None = None) -> dict[str, str]:
    from .contract import load_contract

    meta = {
        "awm.contract_version": str(load_contract()["contract_version"]),
        "awm.graph": GRAPH,
        "awm.model_config": cfg.name,
        "awm.trained": "true" if trained else "false",
        "awm.dims": json.dumps(cfg.dims(), sort_keys=True),
        "awm.midi_step_s": midi_step_s(cfg.k),
        "awm.seed": str(seed),
        "awm.config": cfg.to_json(),
        "awm.midi_grid": ("control grid 0.05 s, key 0 = MIDI 21; past block b covers control steps "
                          "t-(P-1-b)*k-k+1..t-(P-1-b)*k (any-on, before 0 off); future block b covers "
                          "t+1+b*k..t+(b+1)*k; on where future_prob >= 0.5 (onnx/CONTRACT.md)"),
    }
    meta.update(extra or {})
    return meta


def export_onnx(model: MidiWorldModel, trained: bool, seed: int,
                extra_meta: dict | None = None) -> "onnx.ModelProto":
    """The unrolled greedy decode as an ONNX graph under the contract (static shapes, opset 17,
    metadata), checked by onnx's checker, strict shape inference and ``validate_model``."""
    from .contract import load_contract
    from .onnx_export import seal, trace

    cfg = model.cfg
    contract = load_contract()
    x = torch.zeros(1, cfg.P, K_KEYS)
    m = trace(model.eval(), (x,), GRAPH, contract)
    _dedupe_constants(m)
    return seal(m, GRAPH, cfg.dims(), graph_metadata(cfg, trained, seed, extra_meta),
                "awm onnx/python/train_midi.py", contract)


def _dedupe_constants(m) -> None:
    """The tracer writes one Constant node per use (the split sizes and the 0.5 threshold of every
    unrolled step); keep one node per distinct value and point every use at it."""
    seen: dict[bytes, str] = {}
    rename: dict[str, str] = {}
    keep = []
    for node in m.graph.node:
        for i, name in enumerate(node.input):
            if name in rename:
                node.input[i] = rename[name]
        if node.op_type == "Constant" and len(node.attribute) == 1 and node.attribute[0].name == "value":
            t = node.attribute[0].t
            key = bytes([t.data_type]) + b"|" + ",".join(map(str, t.dims)).encode() + b"|" + t.raw_data
            if t.raw_data and key in seen:
                rename[node.output[0]] = seen[key]
                continue
            if t.raw_data:
                seen[key] = node.output[0]
        keep.append(node)
    for o in m.graph.output:
        if o.name in rename:
            raise AssertionError("an output is a duplicated constant")
    del m.graph.node[:]
    m.graph.node.extend(keep)


def load_from_onnx(path_or_model) -> MidiWorldModel:
    """Rebuilds the PyTorch model from an exported graph: the config from ``awm.config`` and every
    parameter from the initializer of the same name (the export keeps parameter names)."""
    import onnx
    from onnx import numpy_helper

    m = onnx.load(str(path_or_model)) if not isinstance(path_or_model, onnx.ModelProto) else path_or_model
    meta = {p.key: p.value for p in m.metadata_props}
    model = MidiWorldModel(MidiWMConfig.from_json(meta["awm.config"]))
    inits = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
    # the exporter merges initializers of equal value and names the copies through Identity nodes
    for node in m.graph.node:
        if node.op_type == "Identity" and node.input[0] in inits:
            inits.setdefault(node.output[0], inits[node.input[0]])
    state = {}
    for name, p in model.named_parameters():
        if name not in inits:
            raise KeyError(f"parameter {name} is not an initializer of the graph")
        a = inits[name]
        if tuple(a.shape) != tuple(p.shape):
            raise ValueError(f"{name}: {a.shape} vs {tuple(p.shape)}")
        state[name] = torch.from_numpy(a.copy())
    model.load_state_dict(state)
    return model.eval()


def ort_session(path):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def decision_margin(model: MidiWorldModel, past: np.ndarray) -> float:
    """The smallest |prob - 0.5| of the greedy decode (how far the fed-back rows are from
    flipping): a parity case should keep this well above the engines' rounding."""
    with torch.no_grad():
        p = model(torch.from_numpy(np.asarray(past, np.float32)[None]))
    return float((p - 0.5).abs().min())
