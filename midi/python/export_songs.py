"""Exports RoboPianist's two shipped songs for the Rust MIDI front end, with RoboPianist's own
per-step arrays to compare against.

For each song (Twinkle Twinkle and Chopin's Nocturne Op. 9 No. 2, both from the YouTube channel
Rousseau, shipped in the robopianist 1.0.10 wheel under robopianist/music/data/rousseau/):

* ``SONG.mid``: the wheel's MIDI file, byte for byte;
* ``SONG.fingering.csv``: the fingering RoboPianist assigns to its notes (robopianist.music.library
  sets each NoteSequence note's ``part``), as the side-car awm-midi reads
  (``start_tick,pitch,finger``, one row per note in NoteSequence order);
* ``SONG_ref/``: RoboPianist's own construction at its default control timestep (0.05 s):
  ``keys.npy`` u8 (n, 88), ``velocity.npy`` u8 (n, 88), ``fingers.npy`` f32 (n, 88, -1 where no
  note), ``sustain.npy`` u8 (n,), from ``task._notes`` / ``task._sustains`` of
  ``PianoWithShadowHands``, and per lookahead L ``goal_L{L}.npy`` f64 (n, (L+1)*89) and
  ``fingering.npy`` f64 (n, 10) from the task's own ``_update_goal_state`` /
  ``_update_fingering_state`` at every step;
* ``SONG_plain_ref/``: the same arrays for the bare MIDI file without fingering
  (``MidiFile.from_file`` + ``NoteTrajectory.from_midi``), which is what awm-midi must give for the
  file with no side-car.

    .venv/bin/python midi/python/export_songs.py OUT_DIR [--song twinkle|nocturne ...]
"""

from __future__ import annotations

import argparse
import os
import shutil
import warnings
from pathlib import Path

import numpy as np

# RoboPianist's default lookahead (PianoWithShadowHands n_steps_lookahead=1) and the one of the
# RoboPianist paper's training runs (10 steps, 0.5 s).
LOOKAHEADS = (1, 10)
NUM_KEYS = 88

SONGS = {
    "twinkle": ("TwinkleTwinkleRousseau", "twinkle-twinkle-trimmed.mid"),
    "nocturne": ("NocturneRousseau", "nocturne-trimmed.mid"),
}


def _quiet_imports():
    os.environ.setdefault("MUJOCO_GL", "disable")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        import pretty_midi  # noqa: F401
        from robopianist import music  # noqa: F401
        from robopianist.music import midi_file  # noqa: F401
        from robopianist.suite.tasks import piano_with_shadow_hands  # noqa: F401
    return pretty_midi, music, midi_file, piano_with_shadow_hands


def song_midi_path(song: str) -> Path:
    from robopianist.music import library

    return Path(library.__file__).parent / "data" / "rousseau" / SONGS[song][1]


def _tick_of(tick_to_time: np.ndarray, t: float) -> int:
    tick = int(np.searchsorted(tick_to_time, t))
    if tick >= len(tick_to_time) or tick_to_time[tick] != t:
        raise ValueError(f"time {t!r} is not the time of a tick")
    return tick


def fingering_csv(midi_path: Path, seq) -> str:
    """The side-car text for the notes of `seq` (read from `midi_path`)."""
    pretty_midi, *_ = _quiet_imports()
    pm = pretty_midi.PrettyMIDI(str(midi_path))
    tick_to_time = pm._PrettyMIDI__tick_to_time  # the map its note times came from
    lines = [f"# fingering of {midi_path.name} (robopianist.music.library)", "start_tick,pitch,finger"]
    for note in seq.notes:
        lines.append(f"{_tick_of(tick_to_time, note.start_time)},{note.pitch},{note.part}")
    return "\n".join(lines) + "\n"


def _save(dir_: Path, **arrays) -> None:
    dir_.mkdir(parents=True, exist_ok=True)
    for name, a in arrays.items():
        np.save(dir_ / f"{name}.npy", a)


def _step_arrays(notes, sustains) -> dict:
    n = len(notes)
    keys = np.zeros((n, NUM_KEYS), np.uint8)
    velocity = np.zeros((n, NUM_KEYS), np.uint8)
    fingers = np.full((n, NUM_KEYS), -1.0, np.float32)
    for t, step in enumerate(notes):
        for note in step:
            keys[t, note.key] = 1
            velocity[t, note.key] = note.velocity
            fingers[t, note.key] = note.fingering
    return dict(keys=keys, velocity=velocity, fingers=fingers, sustain=np.asarray(sustains, np.uint8))


def reference(midi, lookaheads=LOOKAHEADS) -> dict:
    """RoboPianist's own per-step arrays for `midi` (a robopianist MidiFile), from its task."""
    _, _, _, pwsh = _quiet_imports()
    out: dict = {}
    for lookahead in lookaheads:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            task = pwsh.PianoWithShadowHands(midi=midi, n_steps_lookahead=lookahead)
        n = len(task._notes)
        if not out:
            out.update(_step_arrays(task._notes, task._sustains))
            out["control_timestep"] = np.float64(task.control_timestep)
        goals = np.zeros((n, (lookahead + 1) * (NUM_KEYS + 1)), np.float64)
        fingering = np.zeros((n, 10), np.float64)
        for t in range(n):
            task._t_idx = t
            task._update_goal_state()
            task._update_fingering_state()
            goals[t] = task._goal_state.ravel()
            fingering[t] = task._fingering_state.ravel()
        out[f"goal_L{lookahead}"] = goals
        out["fingering"] = fingering
    return out


def plain_reference(midi_path: Path, dt: float = 0.05) -> dict:
    """RoboPianist's trajectory of the bare file (no fingering): every note's part is 0."""
    _, _, midi_file, _ = _quiet_imports()
    traj = midi_file.NoteTrajectory.from_midi(midi_file.MidiFile.from_file(midi_path), dt)
    return _step_arrays(traj.notes, traj.sustains)


def export(song: str, out_dir: Path, lookaheads=LOOKAHEADS) -> dict:
    """Writes the song's MIDI file, side-car and reference arrays; returns their paths."""
    _, music, _, _ = _quiet_imports()
    out_dir.mkdir(parents=True, exist_ok=True)
    name, _ = SONGS[song]
    src = song_midi_path(song)
    mid = out_dir / f"{song}.mid"
    shutil.copyfile(src, mid)
    midi = music.load(name)  # the library's song, with its fingering, as suite.load builds it
    csv = out_dir / f"{song}.fingering.csv"
    csv.write_text(fingering_csv(src, midi.seq))
    ref = out_dir / f"{song}_ref"
    _save(ref, **reference(midi, lookaheads))
    plain = out_dir / f"{song}_plain_ref"
    _save(plain, **plain_reference(src))
    return dict(midi=mid, fingering=csv, ref=ref, plain_ref=plain, n_notes=len(midi.seq.notes))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--song", action="append", choices=sorted(SONGS))
    args = ap.parse_args()
    for song in args.song or sorted(SONGS):
        paths = export(song, args.out_dir)
        print(f"{song}: {paths['n_notes']} notes -> {paths['midi']}, {paths['fingering']}, {paths['ref']}")


if __name__ == "__main__":
    main()
