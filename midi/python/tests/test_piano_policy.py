"""The scripted RoboPianist policy (issue 7, step 2): runs, stays in bounds, pre-positions, plays.

Each test runs the first ``STEPS`` control steps of Twinkle Twinkle (Rousseau) in RoboPianist.
The song is silent until step 293, so 400 steps hold its first ~100 steps of notes (both hands,
all ten fingers' shares of the opening bars). Skipped when robopianist does not import.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "disable")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

pytest.importorskip("robopianist", reason="robopianist is not installed (see midi/README.md, Setup)")
pytest.importorskip("robopianist.suite", reason="robopianist.suite does not import")

import eval_piano  # noqa: E402

STEPS = 400
HORIZON = 10
# Measured on 2026-12-17 for the 400-step prefix (seed 0): F1 0.953 with groundtruth lookahead,
# 0.923 without. The floor is set well below, so that it holds across MuJoCo builds and machines,
# but above what silence scores: a policy that presses nothing gets 0.7575 on this prefix (303 of
# its 400 steps have no note, and RoboPianist counts a step with no note and no press as 1).
F1_FLOOR = 0.85


def _run(lookahead: str):
    log = {"actions": [], "q_tx": [], "t": [], "spec": None, "notes": None}

    def on_step(env, policy, timestep, action):
        if log["spec"] is None:
            log["spec"] = env.action_spec()
            log["notes"] = env.task._notes
            log["policy"] = policy
        log["actions"].append(np.array(action, copy=True))
        log["q_tx"].append(list(policy.q_tx))

    r = eval_piano.run_episode("twinkle", lookahead, HORIZON, max_steps=STEPS, on_step=on_step)
    return r, log


@pytest.fixture(scope="module")
def runs():
    return {"groundtruth": _run("groundtruth"), "none": _run("none")}


def test_short_episode_runs(runs):
    for name, (r, log) in runs.items():
        assert r["steps"] == STEPS, name
        assert r["prefix"] is True
        assert r["policy"] == "scripted"
        assert len(log["actions"]) == STEPS
        assert 0.0 <= r["f1"] <= 1.0


def test_actions_inside_action_spec(runs):
    for name, (_, log) in runs.items():
        spec = log["spec"]
        a = np.stack(log["actions"])
        assert a.shape == (STEPS,) + spec.shape, name
        assert np.all(np.isfinite(a))
        assert np.all(a >= spec.minimum - 1e-9), name
        assert np.all(a <= spec.maximum + 1e-9), name


def _onset_distances(log):
    """|forearm - required position| at each onset that a hand reaches from rest."""
    policy = log["policy"]
    notes = log["notes"]
    q = np.array(log["q_tx"])  # forearm positions read at each step's observation
    out = []
    for t in range(1, STEPS):
        for hi, hand in enumerate(policy.hands):
            mine = [n for n in notes[t] if (n.fingering < 5) == (hi == 0)]
            before = [n for n in notes[t - 1] if (n.fingering < 5) == (hi == 0)]
            if not mine or before:
                continue
            fingers = [n.fingering % 5 for n in mine]
            if policy.cfg.thumb_to_index and 1 not in fingers:
                fingers = [1 if f == 0 else f for f in fingers]  # as the policy plays them
            req = np.mean(
                [
                    hand.required_tx(n.key, f, policy.aim_y, policy.black)
                    for n, f in zip(mine, fingers)
                ]
            )
            out.append(abs(q[t, hi] - hand.clip_tx(req)))
    return np.array(out)


def test_lookahead_prepositions_the_forearm(runs):
    d_look = _onset_distances(runs["groundtruth"][1])
    d_none = _onset_distances(runs["none"][1])
    assert len(d_look) == len(d_none) and len(d_look) >= 10
    # With the lookahead the forearm is already (nearly) there when the note starts; without it
    # the hand is still where its previous note was.
    print("forearm distance at onset, m: lookahead", d_look.round(4), "none", d_none.round(4))
    assert d_look.mean() < 0.5 * d_none.mean(), (d_look.mean(), d_none.mean())
    assert np.median(d_look) < 0.005


def test_f1_with_groundtruth_lookahead_above_floor(runs):
    r, _ = runs["groundtruth"]
    assert r["f1"] > F1_FLOOR, r
