"""The scripted RoboPianist policy: its slide model, and on Twinkle it runs, stays in bounds,
pre-positions and pre-shapes with the lookahead, and plays better with it than without.

The episode tests run the first ``STEPS`` control steps of Twinkle Twinkle (Rousseau) in
RoboPianist, once with the ground-truth lookahead (``HORIZON`` steps) and once without. The song
is silent until step 293, so 400 steps hold its first ~100 steps of notes (both hands, the
opening bars). They are skipped when robopianist does not import; the slide-model tests need
numpy only.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "disable")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import piano_policy  # noqa: E402

STEPS = 400
HORIZON = 20
# Measured on 2026-12-24 for the 400-step prefix (seed 0): F1 0.9902 with the ground-truth
# lookahead, 0.9657 without (+0.024). The margin asserted is half of that, for other MuJoCo
# builds and machines; a policy that presses nothing gets 0.7575 on this prefix (303 of its 400
# steps have no note, and RoboPianist counts a step with no note and no press as 1).
F1_FLOOR = 0.9
F1_MARGIN = 0.012


# ------------------------------------------------------------------- the slide model (numpy)


def _servo(mass=3.5, damping=67.5, kp=300.0, dt=0.005, nsub=10):
    """A position servo's control-step model, as ``_identify_slides`` composes it."""
    return piano_policy.servo_model(mass, damping, kp, dt, nsub)


def test_slide_command_brings_the_slide_to_rest_at_its_goal():
    A, B = _servo()
    slide = piano_policy._Slide(A, B, -0.76, 0.46, dmax=0.3, nmax=12)
    for goal in (0.02, -0.1, 0.25):
        s = np.array([0.0, 0.0])
        for step in range(12):
            u, _ = slide.command(float(s[0]), float(s[1]), goal)
            assert -0.76 <= u <= 0.46 and abs(u - goal) <= 0.3 + 1e-9
            s = A @ s + B * u
        assert abs(s[0] - goal) < 1e-4 and abs(s[1]) < 1e-3, (goal, s)
    # the plain servo (command = goal) is far slower: after 3 steps it has covered 40 % of a
    # 0.25 m move, the planner 70 %
    s_plain, s_plan = np.zeros(2), np.zeros(2)
    for _ in range(3):
        s_plain = A @ s_plain + B * 0.25
        s_plan = A @ s_plan + B * slide.command(float(s_plan[0]), float(s_plan[1]), 0.25)[0]
    assert s_plain[0] < 0.5 * 0.25 and s_plan[0] > 0.6 * 0.25, (s_plain, s_plan)


def test_slide_observer_recovers_the_velocity_from_positions():
    A, B = _servo()
    slide = piano_policy._Slide(A, B, -0.76, 0.46, dmax=0.3, nmax=12)
    rng = np.random.default_rng(0)
    s, v_est = np.array([0.0, 0.0]), 0.0
    for _ in range(20):
        u = float(rng.uniform(-0.3, 0.3))
        s_next = A @ s + B * u
        v_est = slide.observe(float(s[0]), v_est, float(s_next[0]))
        s = s_next
    assert abs(v_est - s[1]) < 1e-9, (v_est, s[1])


# ------------------------------------------------------------------------ episodes (robopianist)


def _run(lookahead: str):
    pytest.importorskip("robopianist", reason="robopianist is not installed (see midi/README.md, Setup)")
    pytest.importorskip("robopianist.suite", reason="robopianist.suite does not import")
    import eval_piano

    log = {"actions": [], "q_tx": [], "assigned": [], "spec": None, "notes": None, "policy": None}

    def on_step(env, policy, timestep, action):
        if log["spec"] is None:
            log["spec"] = env.action_spec()
            log["notes"] = env.task._notes
            log["policy"] = policy
        log["actions"].append(np.array(action, copy=True))
        log["q_tx"].append(list(policy.q_tx))
        log["assigned"].append([dict(a) for a in policy.assigned])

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
    assert runs["groundtruth"][0]["horizon"] == HORIZON and runs["none"][0]["horizon"] == 0


def test_actions_inside_action_spec(runs):
    for name, (_, log) in runs.items():
        spec = log["spec"]
        a = np.stack(log["actions"])
        assert a.shape == (STEPS,) + spec.shape, name
        assert np.all(np.isfinite(a))
        assert np.all(a >= spec.minimum - 1e-9), name
        assert np.all(a <= spec.maximum + 1e-9), name


def _onsets(log):
    """(step, hand, key, finger) for each key a hand starts, with the finger the policy gave it."""
    notes = log["notes"]
    out = []
    for t in range(1, STEPS):
        before = {n.key for n in notes[t - 1]}
        for hi in (0, 1):
            for k, f in log["assigned"][t][hi].items():
                if k not in before:
                    out.append((t, hi, k, f))
    return out


def _onset_distances(log):
    """|forearm - the position its key needs| at each onset (the observation of that step)."""
    policy = log["policy"]
    q = np.array(log["q_tx"])
    return np.array([abs(q[t, hi] - policy._req(policy.hands[hi], k, f)) for t, hi, k, f in _onsets(log)])


def test_lookahead_prepositions_the_forearm(runs):
    d_look = _onset_distances(runs["groundtruth"][1])
    d_none = _onset_distances(runs["none"][1])
    assert len(d_look) >= 15 and len(d_none) >= 15
    tol = runs["none"][1]["policy"].cfg.tx_tolerance
    print("forearm distance at onset, m: lookahead", d_look.round(4), "none", d_none.round(4))
    # With the lookahead the forearm is mostly there when the note starts (measured: mean 4 mm,
    # 2 of 21 onsets out of reach, both where the plan gives up a held key to move early);
    # without it the hand is often still where its last note was (mean 11 mm, 6 of 19 out of
    # reach).
    out_look, out_none = np.mean(d_look > tol), np.mean(d_none > tol)
    assert d_look.mean() < 0.6 * d_none.mean(), (d_look.mean(), d_none.mean())
    assert out_none > 0.15 and out_look < 0.5 * out_none, (out_look, out_none)


def _preshaped(log):
    """For each onset on a white key: was its finger already in its ready pose a step before?"""
    policy = log["policy"]
    out = []
    for t, hi, k, f in _onsets(log):
        if policy.black[k]:
            continue
        h = policy.hands[hi]
        offset = 0 if hi == 0 else policy.n_act[0]
        idx = [offset + h.act_index[n] for n in h.fingers[f].act_names]
        out.append(bool(np.allclose(log["actions"][t - 1][idx], h.fingers[f].ready[False])))
    return np.array(out)


def test_lookahead_preshapes_the_fingers(runs):
    ready_look = _preshaped(runs["groundtruth"][1])
    ready_none = _preshaped(runs["none"][1])
    print("pre-shaped onsets: lookahead", ready_look.mean(), "none", ready_none.mean())
    # A finger pressing a white key from its ready pose gets the key down within the onset's
    # step; from idle it needs two. Measured: 18 of 21 onsets with lookahead, none without.
    assert ready_look.mean() > 0.6
    assert ready_none.mean() < 0.1


def test_groundtruth_lookahead_plays_better_than_none(runs):
    look, none = runs["groundtruth"][0], runs["none"][0]
    print("prefix F1: lookahead", look["f1"], "none", none["f1"])
    assert look["f1"] > F1_FLOOR, look
    assert look["f1"] - none["f1"] > F1_MARGIN, (look["f1"], none["f1"])


def test_a_one_hand_pianist_guesses_every_lookahead_key_onto_that_hand(runs):
    """The duet (``PolicyConfig.hands``): a key not yet played goes only to a hand that plays."""
    import dataclasses

    policy = runs["groundtruth"][1]["policy"]
    keep = policy.cfg, dict(policy.memory)
    try:
        both = {policy._guess(k)[1] for k in range(88)}
        assert both == {0, 1}, "with both hands, each takes the keys on its side"
        for side, idx in (("left", 1), ("right", 0)):
            policy.cfg = dataclasses.replace(keep[0], hands=(side,))
            policy.memory = {}
            assert {policy._guess(k)[1] for k in range(88)} == {idx}, side
    finally:
        policy.cfg, policy.memory = keep
