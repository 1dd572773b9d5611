"""The RoboPianist evaluation environment of a song, whole or one hand's part (the duet).

    env, fingering = make(song, part=None, obs_lookahead=1, seed=0)

``part=None`` is ``eval_piano.py``'s environment: ``MidiEvaluationWrapper(suite.load(
"RoboPianist-debug-<Song>-v0", seed=S, task_kwargs={"n_steps_lookahead": N}))``. ``part="left"``
or ``"right"`` (issue 25, the duet) keeps only that hand's notes: the notes whose RoboPianist
finger (the NoteSequence's ``part``) is 5..9 (left) or 0..4 (right); the rest of the NoteSequence
(its length, tempo and pedal) is unchanged, so the part's roll lies on the whole song's grid.
The task is built as ``suite.load`` builds one (``PianoWithShadowHands`` in
``composer_utils.Environment``), so the goals, the reward and the F1 are the part's alone.
``fingering`` is the whole song's: each note's finger in NoteSequence order, the order in which
the daemon's MIDI front end reads the file's notes, so that it can split the parts too.

Used by ``sim_server.py`` (the daemon's simulator) and ``train_piano_actor.py``.
"""

from __future__ import annotations

SONGS = {  # as eval_piano.SONGS
    "twinkle": "RoboPianist-debug-TwinkleTwinkleRousseau-v0",
    "nocturne": "RoboPianist-debug-NocturneRousseau-v0",
}
# RoboPianist's fingers (NoteSequence part) of each hand.
HANDS = {"right": range(0, 5), "left": range(5, 10)}


def make(song: str, part: str | None = None, obs_lookahead: int = 1, seed: int = 0):
    """(environment, the whole song's fingering); see the module's text."""
    from robopianist import music, suite
    from robopianist.wrappers import evaluation

    if song not in SONGS:
        raise ValueError(f"unknown song {song!r}: expected one of {sorted(SONGS)}")
    if part is not None and part not in HANDS:
        raise ValueError(f"unknown part {part!r}: expected left or right")
    name = SONGS[song]
    task_kwargs = {"n_steps_lookahead": int(obs_lookahead)}
    stem = name.removeprefix("RoboPianist-debug-").removesuffix("-v0")
    whole = music.load(stem)
    fingering = [int(n.part) for n in whole.seq.notes]
    if part is None:
        return evaluation.MidiEvaluationWrapper(
            suite.load(name, seed=seed, task_kwargs=task_kwargs)), fingering
    from mujoco_utils import composer_utils
    from note_seq.protobuf import music_pb2
    from robopianist.music import midi_file
    from robopianist.suite.tasks import piano_with_shadow_hands

    keep = HANDS[part]
    seq = music_pb2.NoteSequence()
    seq.CopyFrom(whole.seq)
    del seq.notes[:]
    seq.notes.extend(n for n in whole.seq.notes if n.part in keep)
    if not seq.notes:
        raise RuntimeError(f"{song} has no {part}-hand notes")
    task = piano_with_shadow_hands.PianoWithShadowHands(midi=midi_file.MidiFile(seq=seq),
                                                        **task_kwargs)
    env = composer_utils.Environment(task=task, random_state=seed,
                                     strip_singleton_obs_buffer_dim=True,
                                     recompile_physics=False, legacy_step=True)
    return evaluation.MidiEvaluationWrapper(env), fingering


def hands(part: str | None) -> tuple[str, ...]:
    """The scripted pianist's ``PolicyConfig.hands`` for ``part``."""
    return ("right", "left") if part is None else (part,)
