"""train_piano_actor.py (issue 25): the learned actor's observation, DAgger's relabelling, the
imitate and sac commands end to end (tiny), and their exported graphs against the contract.

Everything runs on short prefixes of the Nocturne (its first note is at step 188) with a small
network and a cheaper teacher pose search, so the module takes well under a minute and a half.
Skipped when robopianist does not import (a failure under CI=true, conftest.py).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "disable")
HERE = Path(__file__).resolve().parents[1]
ROOT = HERE.parents[1]
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(ROOT / "onnx" / "python"))

pytest.importorskip("robopianist", reason="robopianist is not installed (see midi/README.md, Setup)")
pytest.importorskip("robopianist.suite", reason="robopianist.suite does not import")
pytest.importorskip("torch", reason="torch is not installed (onnx/python/requirements.lock)")
ort = pytest.importorskip("onnxruntime", reason="onnxruntime is not installed")

import onnx  # noqa: E402
import torch  # noqa: E402
from awm_models.contract import validate_model  # noqa: E402

import train_piano_actor as tpa  # noqa: E402

SONG = "nocturne"
STEPS = 200  # 12 steps of notes after the first onset at 188
HORIZON = 3
SCRIPT = HERE / "train_piano_actor.py"


def imitate_args(out: Path, **kw) -> argparse.Namespace:
    a = dict(song=SONG, horizon=HORIZON, iterations=1, out=out, seed=0, device="cpu",
             max_steps=STEPS, hidden=32, depth=2, updates=30, batch=64, lr=1e-3,
             teacher_samples=300, argv=["imitate", "(test)"])
    a.update(kw)
    return argparse.Namespace(**a)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One tiny imitation (behaviour cloning + 1 DAgger iteration) on a 200-step prefix."""
    out = tmp_path_factory.mktemp("imitate")
    stages = tpa.build_stages([SONG], HORIZON, 0, teacher_samples=300)
    record = tpa.imitate(imitate_args(out), stages=stages)
    return {"out": out, "record": record, "stage": stages[0]}


def test_observation_layout_is_the_environments(run):
    st = run["stage"]
    spec = st.env.observation_spec()
    # sim_server.py's order: the keys sorted, each flattened row-major
    assert st.layout == [[k, int(np.prod(spec[k].shape))] for k in sorted(spec)]
    assert [k for k, _ in st.layout] == ["fingering", "goal", "lh_shadow_hand/joints_pos",
                                         "piano/state", "piano/sustain_state",
                                         "rh_shadow_hand/joints_pos"]
    assert dict(st.layout)["goal"] == (HORIZON + 1) * 89
    assert tpa.horizon_of(st.layout) == HORIZON
    ts = st.env.reset()
    v = tpa.flatten(ts.observation, st.layout)
    i = 0
    for k, n in st.layout:
        np.testing.assert_array_equal(v[i : i + n], np.asarray(ts.observation[k], np.float32).ravel())
        i += n
    assert v.shape == (i,) and v.dtype == np.float32
    # the exported graph declares that layout, and the student's data has its width
    model = onnx.load(str(run["out"] / "piano_actor.onnx"))
    meta = {p.key: p.value for p in model.metadata_props}
    assert json.loads(meta["awm.obs_layout"]) == st.layout
    assert run["record"]["_data"][0]["obs"].shape[1] == i


def test_teacher_future_is_the_goal_rows_ground_truth(run):
    """The teacher reads goal rows 1..H, which are the song's own next H rows."""
    from piano_policy import GroundTruthRoll

    st = run["stage"]
    gt = GroundTruthRoll.from_env(st.env, HORIZON)
    rows = run["record"]["_data"][0]["obs"]
    goal_at = _span(st.layout, "goal")[0]
    for t in (0, 150, 185, 186, 187, 190, 199):
        goal = rows[t, goal_at : goal_at + (HORIZON + 1) * 89].reshape(HORIZON + 1, 89)
        np.testing.assert_array_equal(goal[1:], gt.future_roll(t))
    future = rows[185:188, goal_at + 89 : goal_at + (HORIZON + 1) * 89]
    assert future.any(), "the prefix's future rows hold no note"


def test_dagger_relabels_the_states_the_student_visited(run):
    rec, st = run["record"], run["stage"]
    data = rec["_data"]
    assert [(d["iteration"], d["policy"]) for d in data] == [(0, "teacher"), (1, "student"),
                                                              (2, "student")]
    # the data set grows by each student rollout's length
    assert [it["dataset"] for it in rec["iterations"]] == [STEPS, 2 * STEPS]
    teacher, student = data[0], data[1]
    assert len(student["obs"]) == STEPS
    # the teacher acted in its own rollout: its labels are what ran
    np.testing.assert_allclose(tpa.to_canon(teacher["executed"], st.lo, st.hi), teacher["labels"],
                               atol=1e-5)
    # in the student's rollout the student acted, and it went elsewhere
    gap = np.abs(tpa.to_canon(student["executed"], st.lo, st.hi) - student["labels"]).max()
    assert gap > 1e-2
    joints = slice(*_span(st.layout, "rh_shadow_hand/joints_pos"))
    assert np.abs(student["obs"][:, joints] - teacher["obs"][:, joints]).max() > 1e-3
    # the labels are the teacher's action at those states: replaying the student's executed
    # actions, with the teacher shadowing, gives the same observations and the same labels
    replay = st.rollout(actions=student["executed"])
    np.testing.assert_array_equal(replay["obs"], student["obs"])
    np.testing.assert_array_equal(replay["labels"], student["labels"])
    # and the labels differ from the teacher's own rollout (they depend on the state)
    assert np.abs(student["labels"] - teacher["labels"]).max() > 1e-3


def _span(layout, key):
    i = 0
    for k, n in layout:
        if k == key:
            return i, i + n
        i += n
    raise KeyError(key)


def test_imitate_exports_a_contract_graph_and_its_record(run):
    out, rec = run["out"], run["record"]
    model = onnx.load(str(out / "piano_actor.onnx"))
    dims = validate_model(model, "piano_actor")
    assert dims == {"D_o": 10 + (HORIZON + 1) * 89 + 26 + 88 + 1 + 26, "A_p": 45}
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["awm.trained"] == "true" and meta["awm.action_space"] == "canonical_[-1,1]"
    # the graph computes the trained student
    x = run["record"]["_data"][1]["obs"][-5:]
    sess = ort.InferenceSession(str(out / "piano_actor.onnx"), providers=["CPUExecutionProvider"])
    for row in x:
        got = sess.run(["action"], {"observation": row[None]})[0][0]
        with torch.no_grad():
            want = rec["_student"](torch.from_numpy(row[None]))[0].numpy()
        np.testing.assert_allclose(got, want, atol=1e-5)
        assert np.all(np.abs(got) <= 1.0)
    written = json.loads((out / "training.json").read_text())
    assert written["seed"] == 0 and written["horizon"] == HORIZON and written["songs"] == [SONG]
    assert [it["iteration"] for it in written["iterations"]] == [0, 1]
    for it in written["iterations"]:
        m = it["student"][SONG]
        assert 0.0 <= m["f1"] <= 1.0 and m["steps"] == STEPS and m["prefix"] is True
    assert written["teacher"]["scores"][SONG]["steps"] == STEPS
    assert written["wall_s"] > 0 and written["command"].startswith("train_piano_actor.py imitate")


def test_imitate_is_deterministic_on_the_cpu(run, tmp_path):
    """The same seed on the same stages gives the same graph, bit for bit."""
    rec = tpa.imitate(imitate_args(tmp_path, iterations=0), stages=[run["stage"]])
    again = tpa.imitate(imitate_args(tmp_path / "again", iterations=0), stages=[run["stage"]])
    a = onnx.load(str(tmp_path / "piano_actor.onnx")).graph.initializer
    b = onnx.load(str(tmp_path / "again" / "piano_actor.onnx")).graph.initializer
    assert [x.raw_data for x in a] == [x.raw_data for x in b]
    assert rec["final"] == again["final"]


def _cli(*args, timeout=120):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def test_sac_smoke_and_eval(tmp_path):
    """A few SAC steps on the CPU export a contract graph, and eval runs it on a prefix."""
    out = tmp_path / "sac"
    p = _cli("sac", "--song", SONG, "--horizon", HORIZON, "--device", "cpu", "--steps", 12,
             "--warmstart", 4, "--batch", 8, "--hidden", 32, "--depth", 2,
             "--max-episode-steps", 5, "--out", out)
    assert p.returncode == 0, p.stderr[-3000:]
    summary = json.loads(p.stdout)
    rec = json.loads((out / "training.json").read_text())
    assert rec["mode"] == "sac" and rec["device"] == "cpu"
    assert [e["steps"] for e in rec["episodes"]] == [5, 5]
    assert rec["last_losses"] is not None and np.isfinite(list(rec["last_losses"].values())).all()
    assert summary["final"][SONG]["steps"] == 5
    model = onnx.load(str(out / "piano_actor.onnx"))
    assert validate_model(model, "piano_actor")["D_o"] == 10 + (HORIZON + 1) * 89 + 141
    # eval: the graph in-process, RoboPianist's metrics as JSON
    e = _cli("eval", "--actor", out / "piano_actor.onnx", "--song", SONG, "--max-steps", 5)
    assert e.returncode == 0, e.stderr[-3000:]
    r = json.loads(e.stdout)
    assert r["horizon"] == HORIZON and r["steps"] == 5 and r["prefix"] is True
    assert r["f1"] == summary["final"][SONG]["f1"]
    # a horizon the graph does not read is refused by name
    bad = _cli("eval", "--actor", out / "piano_actor.onnx", "--song", SONG, "--horizon", 10)
    assert bad.returncode == 2 and "--horizon 10" in bad.stderr and "reads 3" in bad.stderr


def test_cuda_is_refused_naming_device(tmp_path, monkeypatch, capfd):
    """Where torch sees no CUDA device (forced here, so that a GPU machine checks it too)."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for cmd in (["sac", "--song", SONG, "--device", "cuda", "--steps", "5"],
                ["imitate", "--song", SONG, "--device", "cuda:1", "--iterations", "1"]):
        assert tpa.main(cmd + ["--out", str(tmp_path)]) == 2
        err = capfd.readouterr().err
        assert f"--device {cmd[4]}" in err and "no CUDA device" in err, err
    assert not (tmp_path / "piano_actor.onnx").exists()


def test_a_duet_stage_imitates_one_hands_part():
    """``--part left``: the environment is the left hand's part (the daemon's duet simulator's,
    ``piano_env.make``), and the teacher plays with that hand only."""
    st = tpa.Stage(SONG, HORIZON, 0, teacher_samples=300, part="left")
    notes = [n for step in st.env.task._notes for n in step]
    assert notes and all(5 <= n.fingering <= 9 for n in notes)
    assert st.teacher.cfg.hands == ("left",)
    steps = 240  # the left hand's first notes are at steps 206, 220 and 232
    r = st.rollout(max_steps=steps)
    assert r["obs"].shape == (steps, sum(n for _, n in st.layout))
    # the right hand never gets a key to play: its fingering columns stay 0 at every step
    fing = [k for k, _ in st.layout].index("fingering")
    off = sum(n for _, n in st.layout[:fing])
    assert r["obs"][:, off:off + 5].max() == 0.0 and r["obs"][:, off + 5:off + 10].max() == 1.0


def test_the_horizon_cap_is_the_daemons_and_what_a_piano_obs_holds():
    sys.path.insert(0, str(ROOT / "ipc" / "python"))
    import awm_ipc
    import sim_server

    assert tpa.OBS_LOOKAHEAD_MAX == sim_server.OBS_LOOKAHEAD_MAX == 14
    # RoboPianist's observation: (1 + H) goal rows and 151 other values
    other = 10 + 2 * 26 + 88 + 1
    assert (1 + 14) * tpa.ROW + other <= awm_ipc.PIANO_OBS_MAX < (1 + 15) * tpa.ROW + other
    with pytest.raises(tpa.UsageError, match="--horizon 15: must be in 0..14"):
        tpa.make_env(SONG, 15, 0)
