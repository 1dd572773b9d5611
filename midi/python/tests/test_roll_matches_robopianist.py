"""awm-midi's piano roll, goal states and fingering against RoboPianist's own construction, for both
songs the robopianist wheel ships, bit for bit.

Runs the awm-midi-roll binary (`cargo build -p awm-midi`, or AWM_MIDI_ROLL=path) on the wheel's
MIDI files with the fingering side-cars export_songs.py writes. Skipped, with the reason, where
robopianist is not installed (see midi/README.md, Setup) or the binary is not built.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]
BINARY = Path(os.environ.get("AWM_MIDI_ROLL", REPO / "target" / "debug" / "awm-midi-roll"))
sys.path.insert(0, str(HERE.parent))

try:
    import export_songs

    export_songs._quiet_imports()
except ImportError as e:  # robopianist or one of its dependencies is missing
    pytest.skip(
        f"robopianist is not importable ({e}); install it as midi/README.md (Setup) says",
        allow_module_level=True,
    )

SONGS = sorted(export_songs.SONGS)
STEP_ARRAYS = ("keys", "velocity", "fingers", "sustain")


def _run(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    if not BINARY.exists():
        pytest.skip(f"{BINARY} is not built: run `cargo build -p awm-midi` (or set AWM_MIDI_ROLL)")
    return subprocess.run(
        [str(BINARY), *args], capture_output=True, text=True, timeout=60, check=check
    )


@pytest.fixture(scope="module", params=SONGS)
def exported(request, tmp_path_factory):
    song = request.param
    out = tmp_path_factory.mktemp(song)
    paths = export_songs.export(song, out)
    rust = out / "rust"
    la = [a for l in export_songs.LOOKAHEADS for a in ("--lookahead", str(l))]
    _run(str(paths["midi"]), "--fingering", str(paths["fingering"]), *la, "--out", str(rust))
    plain = out / "rust_plain"
    _run(str(paths["midi"]), "--out", str(plain))
    return song, paths, rust, plain


def _load(d: Path, name: str) -> np.ndarray:
    return np.load(d / f"{name}.npy")


def _assert_same(ref: np.ndarray, got: np.ndarray, what: str) -> None:
    assert ref.shape == got.shape, f"{what}: shape {got.shape}, RoboPianist {ref.shape}"
    # Every value is a small integer (0/1, a finger, a velocity), exact in f32 and f64.
    diff = np.argwhere(ref.astype(np.float64) != got.astype(np.float64))
    assert diff.size == 0, (
        f"{what}: {len(diff)} values differ, first at {diff[0].tolist()}: "
        f"awm-midi {got[tuple(diff[0])]}, RoboPianist {ref[tuple(diff[0])]}"
    )


def test_reference_exercises_gap_sustain_and_fingering(exported):
    """The songs cover what the comparison is meant to prove: repeated presses (the one-step gap),
    pedal changes, and fingers of both hands."""
    song, paths, _, _ = exported
    ref = paths["ref"]
    assert float(_load(ref, "control_timestep")) == 0.05
    keys, sustain, fingering = _load(ref, "keys"), _load(ref, "sustain"), _load(ref, "fingering")
    gaps = (keys[:-2] == 1) & (keys[1:-1] == 0) & (keys[2:] == 1)
    assert gaps.any(), f"{song}: no key is released for a single step"
    assert 0 < sustain.sum() < len(sustain), f"{song}: the pedal never changes"
    assert fingering[:, :5].any() and fingering[:, 5:].any(), f"{song}: not both hands fingered"


@pytest.mark.parametrize("name", STEP_ARRAYS)
def test_step_arrays_match(exported, name):
    song, paths, rust, _ = exported
    _assert_same(_load(paths["ref"], name), _load(rust, name), f"{song} {name}")


@pytest.mark.parametrize("lookahead", export_songs.LOOKAHEADS)
def test_goal_states_match(exported, lookahead):
    song, paths, rust, _ = exported
    name = f"goal_L{lookahead}"
    _assert_same(_load(paths["ref"], name), _load(rust, name), f"{song} {name}")


def test_fingering_vectors_match(exported):
    song, paths, rust, _ = exported
    _assert_same(_load(paths["ref"], "fingering"), _load(rust, "fingering"), f"{song} fingering")


@pytest.mark.parametrize("name", STEP_ARRAYS)
def test_plain_file_matches_robopianist_without_fingering(exported, name):
    """Without a side-car every finger is 0, as RoboPianist's NoteSequence part default."""
    song, paths, _, plain = exported
    _assert_same(_load(paths["plain_ref"], name), _load(plain, name), f"{song} plain {name}")


def test_note_times_and_order_are_note_seqs_bits(exported):
    """The notes and sustain events themselves: same order, same f64 times as note_seq's."""
    song, paths, rust, _ = exported
    _, music, _, _ = export_songs._quiet_imports()
    seq = music.load(export_songs.SONGS[song][0]).seq
    with open(rust / "notes.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(seq.notes)
    for i, (row, note) in enumerate(zip(rows, seq.notes)):
        got = (int(row["pitch"]), int(row["velocity"]), float(row["start"]), float(row["end"]),
               int(row["finger"]))
        want = (note.pitch, note.velocity, note.start_time, note.end_time, note.part)
        assert got == want, f"{song} note {i}: awm-midi {got}, note_seq {want}"
    with open(rust / "sustain_events.csv") as f:
        events = [(float(r["time"]), int(r["value"])) for r in csv.DictReader(f)]
    want = [(c.time, c.control_value) for c in seq.control_changes if c.control_number == 64]
    assert events == want


def test_truncated_file_is_refused_with_a_message(exported, tmp_path):
    _, paths, _, _ = exported
    data = paths["midi"].read_bytes()
    bad = tmp_path / "truncated.mid"
    bad.write_bytes(data[:10])
    r = _run(str(bad), "--out", str(tmp_path / "out"), check=False)
    assert r.returncode != 0
    assert "truncated.mid" in r.stderr and "malformed MIDI" in r.stderr, r.stderr
