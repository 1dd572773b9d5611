"""awm-midi against RoboPianist on random MIDI files that stress the reading rules the two songs do
not: presses with no release between them, a note-on and note-off on the same tick, velocity-0
note-offs, spurious note-offs, program changes mid-track, pedal events before a channel's first
note and on channels that never play, several tracks and channels, many tempo changes (with
repeats), the pedal's 63/64 threshold and several pedal events in one step.

Each file goes through RoboPianist's own reader and trajectory (`MidiFile.from_file`,
`NoteTrajectory.from_midi` at 0.05 s) and through awm-midi-roll; the note lists, velocities,
fingers, pedal and the parsed note times must be identical.
"""

from __future__ import annotations

import csv
import random

import pytest

from test_roll_matches_robopianist import _assert_same, _load, _run, export_songs

mido = pytest.importorskip("mido")

N_FILES = 40


def _random_file(rng: random.Random, path) -> None:
    tpq = rng.choice([96, 120, 384, 480, 1000])
    n_tracks = rng.choice([1, 2, 3])
    mf = mido.MidiFile(type=0 if n_tracks == 1 else 1, ticks_per_beat=tpq)
    step = tpq // 10 or 1  # ~ a twentieth of a second at 120 bpm, in ticks
    # Tempo map on track 0: maybe one at tick 0, then changes (some repeating the last).
    tempo_track = mido.MidiTrack()
    tempo = rng.randint(300_000, 1_200_000)
    if rng.random() < 0.8:
        tempo_track.append(mido.MetaMessage("set_tempo", tempo=tempo, time=0))
    for _ in range(rng.randint(0, 30)):
        if rng.random() > 0.2:
            tempo = rng.randint(200_000, 1_500_000)
        tempo_track.append(mido.MetaMessage("set_tempo", tempo=tempo, time=rng.randint(1, 40 * step)))
    pitches = rng.sample(range(21, 109), rng.randint(2, 6))  # few pitches: many collisions
    channels = rng.sample(range(0, 16), rng.randint(1, 3))
    tracks = [tempo_track] + [mido.MidiTrack() for _ in range(n_tracks - 1)]
    for i, track in enumerate(tracks):
        if n_tracks > 1 and i == 0 and rng.random() < 0.5:
            continue  # a pure tempo track
        for _ in range(rng.randint(5, 80)):
            delta = rng.choice([0, 0, rng.randint(1, step), rng.randint(1, 12 * step)])
            ch = rng.choice(channels)
            r = rng.random()
            if r < 0.40:
                track.append(mido.Message("note_on", channel=ch, note=rng.choice(pitches),
                                          velocity=rng.randint(1, 127), time=delta))
            elif r < 0.60:
                track.append(mido.Message("note_on", channel=ch, note=rng.choice(pitches),
                                          velocity=0, time=delta))
            elif r < 0.75:
                track.append(mido.Message("note_off", channel=ch, note=rng.choice(pitches),
                                          velocity=rng.randint(0, 127), time=delta))
            elif r < 0.95:
                value = rng.choice([0, 63, 64, 127, rng.randint(0, 127)])
                track.append(mido.Message("control_change", channel=ch, control=64, value=value,
                                          time=delta))
            else:
                track.append(mido.Message("program_change", channel=ch,
                                          program=rng.randint(0, 3), time=delta))
    for t in tracks:
        t.append(mido.MetaMessage("end_of_track", time=rng.randint(0, 5 * step)))
        mf.tracks.append(t)
    mf.save(str(path))


@pytest.mark.parametrize("seed", range(N_FILES))
def test_random_file_matches_robopianist(seed, tmp_path):
    _, _, midi_file, _ = export_songs._quiet_imports()
    rng = random.Random(seed)
    path = tmp_path / f"random{seed}.mid"
    _random_file(rng, path)
    seq = midi_file.MidiFile.from_file(path).seq
    out = tmp_path / "rust"
    r = _run(str(path), "--out", str(out), check=False)
    if not seq.notes:
        # RoboPianist builds a 1-step empty roll; awm-midi refuses an empty song by name.
        assert r.returncode != 0 and "no notes" in r.stderr, r.stderr
        return
    assert r.returncode == 0, r.stderr
    ref = export_songs.plain_reference(path)
    for name in ("keys", "velocity", "fingers", "sustain"):
        _assert_same(ref[name], _load(out, name), f"seed {seed} {name}")
    with open(out / "notes.csv") as f:
        got = [(int(x["pitch"]), int(x["velocity"]), float(x["start"]), float(x["end"]))
               for x in csv.DictReader(f)]
    want = [(n.pitch, n.velocity, n.start_time, n.end_time) for n in seq.notes]
    assert got == want, f"seed {seed}: notes differ"
    with open(out / "sustain_events.csv") as f:
        events = [(float(x["time"]), int(x["value"])) for x in csv.DictReader(f)]
    assert events == [(c.time, c.control_value) for c in seq.control_changes
                      if c.control_number == 64], f"seed {seed}: sustain events differ"


def test_random_files_exercise_the_edge_cases(tmp_path):
    """The generator does produce what the comparison is for (else the test above proves little)."""
    _, _, midi_file, _ = export_songs._quiet_imports()
    empty = overlaps = gaps = multi_instruments = tempo_changes = 0
    for seed in range(N_FILES):
        path = tmp_path / f"r{seed}.mid"
        _random_file(random.Random(seed), path)
        seq = midi_file.MidiFile.from_file(path).seq
        if not seq.notes:
            empty += 1
            continue
        ends = {}
        for n in seq.notes:
            if (n.pitch, n.end_time) in ends and ends[(n.pitch, n.end_time)] != n.start_time:
                overlaps += 1  # two presses closed by one note-off
            ends[(n.pitch, n.end_time)] = n.start_time
        keys = export_songs.plain_reference(path)["keys"]
        gaps += int(((keys[:-2] == 1) & (keys[1:-1] == 0) & (keys[2:] == 1)).any())
        multi_instruments += int(len({n.instrument for n in seq.notes}) > 1)
        tempo_changes += int(len(seq.tempos) > 3)
    print(f"{empty=} {overlaps=} {gaps=} {multi_instruments=} {tempo_changes=}")
    assert empty < N_FILES // 4
    assert overlaps > 0 and gaps > 0 and multi_instruments > 0 and tempo_changes > 0, (
        overlaps, gaps, multi_instruments, tempo_changes)
