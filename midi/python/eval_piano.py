#!/usr/bin/env python3
"""One episode of a whole song in RoboPianist, played by the scripted policy (issue 7, step 2).

    eval_piano.py --song twinkle|nocturne --lookahead groundtruth|none [--horizon 20] [--json]

The environment is RoboPianist's own (``robopianist.suite.load``, default task settings: control
timestep 0.05 s, ``n_steps_lookahead`` 1), and the numbers are RoboPianist's own: its
``MidiEvaluationWrapper`` computes key-press precision, recall and F1 at the episode's last step
(per-step binary scores over the 88 keys, averaged over the steps; a step with no note and no
press scores 1, sklearn's ``zero_division=1``). The policy is ``piano_policy.ScriptedPianist``,
a scripted controller, not a trained SAC agent. ``--lookahead groundtruth`` feeds it the song's
own next ``--horizon`` steps; ``none`` lets it read only the current step's goal and fingering.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

sys.path.insert(0, str(Path(__file__).resolve().parent))

SONGS = {
    "twinkle": "RoboPianist-debug-TwinkleTwinkleRousseau-v0",
    "nocturne": "RoboPianist-debug-NocturneRousseau-v0",
}


DEFAULT_HORIZON = 20  # 1 s: chosen by measurement (midi/README.md, "Scripted policy and F1")


def run_episode(
    song: str, lookahead: str, horizon: int = DEFAULT_HORIZON, max_steps=None, seed: int = 0, on_step=None
):
    """Runs one episode; returns RoboPianist's metrics and the run's facts as a dict.

    ``on_step(env, policy, timestep, action)``, if given, is called before each step.
    """
    from robopianist import suite
    from robopianist.wrappers import evaluation

    from piano_policy import GroundTruthRoll, NoFuture, PolicyConfig, ScriptedPianist

    if song not in SONGS:
        raise ValueError(f"unknown song {song!r}; choose from {sorted(SONGS)}")
    if lookahead not in ("groundtruth", "none"):
        raise ValueError(f"unknown lookahead {lookahead!r}; choose groundtruth or none")
    if lookahead == "groundtruth" and horizon < 1:
        raise ValueError(f"horizon {horizon}: the ground-truth lookahead needs at least 1 step")
    t0 = time.monotonic()
    env = evaluation.MidiEvaluationWrapper(suite.load(SONGS[song], seed=seed))
    timestep = env.reset()
    if lookahead == "groundtruth":
        H, future = horizon, GroundTruthRoll.from_env(env, horizon)
    else:
        H, future = 0, NoFuture()
    policy = ScriptedPianist(env, H, future=future, config=PolicyConfig(seed=seed))
    n_song = len(env.task._notes)
    steps = 0
    while not timestep.last():
        if max_steps is not None and steps >= max_steps:
            break
        action = policy(timestep)
        if on_step is not None:
            on_step(env, policy, timestep, action)
        timestep = env.step(action)
        steps += 1
    m = episode_metrics(env, timestep, steps)
    return {
        "song": song,
        "lookahead": lookahead,
        "horizon": H,
        "policy": "scripted",
        **m,
        "song_steps": n_song,
        "wall_s": round(time.monotonic() - t0, 2),
    }


def episode_metrics(env, timestep, steps: int) -> dict:
    """RoboPianist's F1/precision/recall at the end of an episode of ``steps`` steps: the
    wrapper's ``get_musical_metrics`` at the last step, or on a prefix (``--max-steps``) the same
    wrapper computation on the steps that ran (``prefix`` true)."""
    if timestep.last():
        m = env.get_musical_metrics()
        prefix = False
    else:
        task = env.task
        notes, task._notes = task._notes, task._notes[:steps]
        try:
            k = env._compute_key_press_metrics()
        finally:
            task._notes = notes
        m = {"precision": k.precision, "recall": k.recall, "f1": k.f1}
        prefix = True
    return {"f1": float(m["f1"]), "precision": float(m["precision"]),
            "recall": float(m["recall"]), "steps": steps,
            "song_steps": len(env.task._notes), "prefix": prefix}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--song", required=True, choices=sorted(SONGS))
    ap.add_argument("--lookahead", required=True, choices=["groundtruth", "none"])
    ap.add_argument("--horizon", type=int, default=DEFAULT_HORIZON,
                    help=f"lookahead steps (groundtruth); default {DEFAULT_HORIZON} = {DEFAULT_HORIZON * 0.05:g} s")
    ap.add_argument("--max-steps", type=int, default=None, help="stop after this many steps (a prefix)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    out = sys.stdout
    if args.json:
        # Only the JSON object goes to stdout: while the episode runs, fd 1 points at stderr, so
        # whatever the simulator's libraries print (Python or C) cannot corrupt it.
        sys.stdout.flush()
        out = os.fdopen(os.dup(1), "w")
        os.dup2(2, 1)
        sys.stdout = sys.stderr
    r = run_episode(args.song, args.lookahead, args.horizon, args.max_steps, args.seed)
    if args.json:
        out.write(json.dumps(r) + "\n")
        out.flush()
    else:
        what = f"first {r['steps']} of {r['song_steps']} steps" if r["prefix"] else f"{r['steps']} steps"
        print(
            f"{r['song']}, lookahead {r['lookahead']} (H={r['horizon']}), scripted policy, {what}: "
            f"F1 {r['f1']:.4f}  precision {r['precision']:.4f}  recall {r['recall']:.4f}  "
            f"({r['wall_s']:.1f} s)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
