"""sim_server.py: RoboPianist as its own process, in lock step over iceoryx2 (issue 7).

Each test runs the server as a subprocess with a private iceoryx2 root (a tmp dir) and namespace;
a fake daemon here publishes ``PianoStep`` on ``<ns>/piano_step`` and reads ``PianoObs`` from
``<ns>/piano_obs``, as the Rust daemon does. The scripted run is compared with
``eval_piano.run_episode`` in this process, step by step and in its final F1 (both are
deterministic, so the comparison is exact).
"""

from __future__ import annotations

import math
import os
import select
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
PY_DIR = HERE.parent
REPO = PY_DIR.parent.parent
sys.path.insert(0, str(PY_DIR))
sys.path.insert(0, str(REPO / "ipc" / "python"))
os.environ.setdefault("MUJOCO_GL", "disable")

try:
    import iceoryx2  # noqa: F401
    import robopianist.suite  # noqa: F401
except Exception as e:  # pragma: no cover - the environment decides
    pytest.skip(f"iceoryx2 or robopianist does not import: {e}", allow_module_level=True)

import awm_ipc as ipc  # noqa: E402

SERVER = PY_DIR / "sim_server.py"
H = 10
TWINKLE_STEPS = 451
PREFIX = 60


class Sim:
    """A sim_server.py subprocess and a fake daemon's two ports."""

    poll_s = 50e-6  # the fake daemon's sleep between empty polls

    def __init__(self, tmp: Path, name: str, *extra: str, spawn=None, ports_first=False) -> None:
        self.root = str(tmp / "iox") + "/"
        self.ns = f"t{os.getpid()}{name}"
        self.name = name
        self.stderr_path = tmp / f"{name}.stderr"
        env = dict(os.environ, AWM_IPC_ROOT=self.root, AWM_IPC_NAMESPACE=self.ns)
        self.node = self.pub = self.sub = None
        if ports_first:  # the fake daemon creates both services; else the server does (as awmd)
            self.open_ports()
        cmd = [sys.executable, str(SERVER), "--song", "twinkle", "--horizon", str(H), *extra]
        with open(self.stderr_path, "w") as err:
            if spawn is not None:
                self.proc = spawn(cmd, env, err)
            else:
                self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, env=env,
                                             text=True)
        self.seq = 0
        self.ready = None

    def open_ports(self) -> None:
        """The daemon's side: requests out on piano_step, answers in from piano_obs. The
        answers' subscriber must exist before the first request (no history)."""
        self.node = ipc.open_node(self.root, f"fake-daemon-{self.name}")
        self.pub = ipc.open_service(self.node, self.ns, "piano_step").publisher_builder().create()
        self.sub = (ipc.open_service(self.node, self.ns, "piano_obs").subscriber_builder()
                    .buffer_size(ipc.SERVICES["piano_obs"]["subscriber_buffer"]).create())

    def stderr(self) -> str:
        return self.stderr_path.read_text()

    def ready_line(self, timeout: float = 120.0) -> dict:
        import json

        if self.ready is not None:
            return self.ready
        deadline = time.monotonic() + timeout
        while True:
            r, _, _ = select.select([self.proc.stdout], [], [], 0.2)
            if r:
                line = self.proc.stdout.readline()
                assert line, f"server closed stdout without a line; stderr:\n{self.stderr()}"
                self.ready = json.loads(line)
                if self.node is None:
                    self.open_ports()  # after the ready line, as awmd does
                return self.ready
            assert self.proc.poll() is None, (
                f"server exited {self.proc.returncode}:\n{self.stderr()}")
            assert time.monotonic() < deadline, f"no ready line in {timeout} s:\n{self.stderr()}"

    def send(self, command, policy=ipc.PIANO_POLICY_DAEMON, step=0, seed=0, action=None,
             future=None, rows=None) -> int:
        r = ipc.PianoStep()
        r.header.schema_version = ipc.SCHEMA_VERSION
        r.header.kind = ipc.KIND_PIANO_STEP
        r.header.timestamp_ns = 1_000_000 + 50_000_000 * step
        r.header.sequence = self.seq
        self.seq += 1
        r.command, r.policy, r.step, r.episode_seed = command, policy, step, seed
        if action is not None:
            a = np.asarray(action, dtype=np.float32)
            r.action_len = a.size
            np.ctypeslib.as_array(r.action)[: a.size] = a
        if future is not None:
            f = np.asarray(future, dtype=np.float32).reshape(-1)
            r.lookahead_rows = f.size // ipc.PIANO_ROW if rows is None else rows
            np.ctypeslib.as_array(r.future)[: f.size] = f
        self.pub.send_copy(r)
        return r.header.sequence

    def receive(self, timeout: float = 30.0):
        deadline = time.monotonic() + timeout
        while True:
            s = self.sub.receive()
            if s is not None:
                o = ipc.PianoObs.from_buffer_copy(s.payload().contents)
                del s
                assert ipc.check(o) is None, ipc.check(o)
                return o
            if time.monotonic() > deadline:
                return None
            time.sleep(self.poll_s)

    def call(self, *a, timeout: float = 60.0, **kw):
        seq = self.send(*a, **kw)
        o = self.receive(timeout)
        assert o is not None, f"no answer in {timeout} s; stderr:\n{self.stderr()}"
        assert o.header.sequence == seq and o.header.kind == ipc.KIND_PIANO_OBS
        return o

    def reset(self, policy=ipc.PIANO_POLICY_DAEMON, seed=0):
        o = self.call(ipc.PIANO_CMD_RESET, policy, seed=seed)
        assert (o.status, o.step) == (ipc.PIANO_STATUS_RUNNING, 0), o.error_text()
        return o

    def wait(self, timeout: float):
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.pub = self.sub = self.node = None


def nodes(sim: Sim) -> dict:
    """pid -> "alive" / "dead" of the iceoryx2 nodes under the sim's root."""
    import iceoryx2 as iox2

    out = {}
    for st in iox2.Node.list(iox2.ServiceType.Ipc, ipc.iceoryx_config(sim.root)):
        if isinstance(st, (iox2.NodeState.Alive, iox2.NodeState.Dead)):
            d = st[0].details
            out[d.process_id if d else None] = (
                "alive" if isinstance(st, iox2.NodeState.Alive) else "dead")
    return out


def obs_vector(o) -> np.ndarray:
    return np.ctypeslib.as_array(o.observation)[: o.obs_len].copy()


def flat_sorted(observation) -> np.ndarray:
    """RoboPianist's dict observation as dm_env_wrappers' ConcatObservationWrapper flattens it."""
    from dm_env_wrappers._src.concatenate_observations import _concat

    return _concat(dict(observation)).astype(np.float32)


# ----------------------------------------------------------------------------- fixtures


def _spawn_via_middleman(cmd, env, err):
    """The server's parent is a middleman process that forwards the ready line and exits when
    the test closes its stdin."""
    src = (
        "import subprocess, sys\n"
        "p = subprocess.Popen(sys.argv[1:], stdout=subprocess.PIPE, text=True)\n"
        "sys.stdout.write(p.stdout.readline()); sys.stdout.flush()\n"
        "sys.stdin.readline()\n"
    )
    return subprocess.Popen([sys.executable, "-c", src, *cmd], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=err, env=env, text=True)


@pytest.fixture(scope="module")
def sims(tmp_path_factory):
    """Every server of the module, started at once: their ~5 s builds overlap each other and
    eval_piano's run in this process. Daemon-policy servers skip the scripted build
    (--lazy-policy)."""
    tmp = tmp_path_factory.mktemp("sim")
    made = {}
    wait = ("--idle-timeout", "600")  # they wait for their tests (the parent check still holds)
    lazy = "--lazy-policy"
    try:
        made["scripted"] = Sim(tmp, "scripted", "--max-steps", str(PREFIX), *wait,
                               ports_first=True)
        made["daemon"] = Sim(tmp, "daemon", "--max-steps", "20", lazy, *wait)
        made["die"] = Sim(tmp, "die", "--fault", "die@2", lazy, *wait)
        made["raise"] = Sim(tmp, "raise", "--fault", "raise@1", lazy, *wait)
        made["idle"] = Sim(tmp, "idle", "--idle-timeout", "1.5", lazy)
        made["orphan"] = Sim(tmp, "orphan", "--fault", "stall@1", lazy, *wait,
                             spawn=_spawn_via_middleman)
        yield made
    finally:
        for s in made.values():
            s.close()


@pytest.fixture(scope="module")
def reference(sims):
    """eval_piano.run_episode(twinkle, groundtruth, H=10, max_steps=60), with its per-step
    observations (flattened as the server does) and its ground-truth lookahead provider."""
    import eval_piano

    rec = {"obs": []}

    def on_step(env, policy, timestep, action):
        rec.setdefault("future", policy.future)
        rec.setdefault("obs_spec", env.observation_spec())
        rec["obs"].append(flat_sorted(timestep.observation))

    rec["result"] = eval_piano.run_episode("twinkle", "groundtruth", H, max_steps=PREFIX,
                                           on_step=on_step)
    return rec


@pytest.fixture(scope="module")
def daemon_sim(sims):
    return sims["daemon"]


@pytest.fixture(scope="module")
def scripted_sim(sims):
    return sims["scripted"]


# ----------------------------------------------------------------------------- tests


def test_startup_failure_is_a_json_line(tmp_path):
    p = subprocess.run([sys.executable, str(SERVER), "--song", "twinkle", "--horizon", "129",
                        "--root", str(tmp_path / "iox")], capture_output=True, text=True, timeout=60)
    import json

    assert p.returncode == 2, p.stderr
    lines = p.stdout.splitlines()
    assert len(lines) == 1 and json.loads(lines[0]) == {
        "ready": False, "error": "--horizon 129 is not in 0..128"}


def test_ready_line(daemon_sim, reference):
    r = daemon_sim.ready_line()
    spec = reference["obs_spec"]
    assert r["ready"] is True and r["song"] == "twinkle"
    assert r["env"] == "RoboPianist-debug-TwinkleTwinkleRousseau-v0"
    midi = Path(r["midi"])
    assert midi.is_absolute() and midi.is_file() and midi.name == "twinkle-twinkle-trimmed.mid"
    assert r["control_timestep"] == 0.05 and r["song_steps"] == TWINKLE_STEPS
    assert r["action_dim"] == 45 and r["horizon"] == H and r["pid"] == daemon_sim.proc.pid
    assert [k for k, _ in r["obs_layout"]] == sorted(spec)
    assert {k: n for k, n in r["obs_layout"]} == {k: int(np.prod(v.shape)) for k, v in spec.items()}
    assert r["obs_len"] == sum(n for _, n in r["obs_layout"]) == 329
    assert r["obs_lookahead"] == 1  # RoboPianist's default n_steps_lookahead: a goal of 2 rows
    assert r["part"] == "both" and len(r["fingering"]) == 34  # Twinkle's notes, both hands
    assert set(r) == {"ready", "song", "env", "midi", "control_timestep", "song_steps",
                      "obs_layout", "obs_len", "action_dim", "horizon", "obs_lookahead", "part",
                      "fingering", "pid"}


def test_reset_answer(daemon_sim, reference):
    daemon_sim.ready_line()
    seq = daemon_sim.send(ipc.PIANO_CMD_RESET, ipc.PIANO_POLICY_DAEMON, seed=0)
    o = daemon_sim.receive()
    assert o.header.sequence == seq and o.header.timestamp_ns == 1_000_000
    assert o.header.schema_version == ipc.SCHEMA_VERSION and o.header.kind == ipc.KIND_PIANO_OBS
    assert (o.status, o.step, o.song_steps) == (ipc.PIANO_STATUS_RUNNING, 0, TWINKLE_STEPS)
    assert o.obs_len == daemon_sim.ready["obs_len"] and o.reward == 0.0
    # exactly the ConcatObservationWrapper vector of eval_piano's own first observation
    np.testing.assert_array_equal(obs_vector(o), reference["obs"][0])


def test_out_of_order_step_is_rejected(daemon_sim):
    daemon_sim.reset()
    o = daemon_sim.call(ipc.PIANO_CMD_STEP, step=5, action=np.zeros(45))
    assert o.status == ipc.PIANO_STATUS_ERROR
    assert o.error_text() == "out of order: expected step 0, got 5"
    # nothing changed: step 0 is still the one expected
    o = daemon_sim.call(ipc.PIANO_CMD_STEP, step=0, action=np.zeros(45))
    assert (o.status, o.step) == (ipc.PIANO_STATUS_RUNNING, 1)


def test_nan_action_is_rejected(daemon_sim):
    daemon_sim.reset()
    a = np.zeros(45)
    a[3] = np.nan
    o = daemon_sim.call(ipc.PIANO_CMD_STEP, step=0, action=a)
    assert o.status == ipc.PIANO_STATUS_ERROR
    assert o.error_text() == "PianoStep.action[3] is NaN or infinite"
    o = daemon_sim.call(ipc.PIANO_CMD_STEP, step=0, action=np.zeros(44))
    assert o.status == ipc.PIANO_STATUS_ERROR and "action_len = 44" in o.error_text()
    o = daemon_sim.call(ipc.PIANO_CMD_STEP, ipc.PIANO_POLICY_SCRIPTED, step=0,
                        future=np.zeros((H, 89)))
    assert o.status == ipc.PIANO_STATUS_ERROR and "not the episode's" in o.error_text()


def test_daemon_policy_zero_actions(daemon_sim):
    daemon_sim.reset()
    for t in range(20):
        o = daemon_sim.call(ipc.PIANO_CMD_STEP, step=t, action=np.zeros(45))
        assert o.step == t + 1 and math.isfinite(o.reward)
        assert o.status == (ipc.PIANO_STATUS_LAST if t == 19 else ipc.PIANO_STATUS_RUNNING)
    assert all(0.0 <= v <= 1.0 for v in (o.f1, o.precision, o.recall))
    o = daemon_sim.call(ipc.PIANO_CMD_STEP, step=20, action=np.zeros(45))
    assert o.status == ipc.PIANO_STATUS_ERROR and "episode is over" in o.error_text()


def test_stop_exits_0(daemon_sim):
    pid = daemon_sim.proc.pid
    assert nodes(daemon_sim).get(pid) == "alive"
    o = daemon_sim.call(ipc.PIANO_CMD_STOP)
    assert o.status == ipc.PIANO_STATUS_STOPPED
    t0 = time.monotonic()
    assert daemon_sim.wait(10) == 0, daemon_sim.stderr()
    assert time.monotonic() - t0 < 1.5  # awmd waits 2 s before it kills
    assert pid not in nodes(daemon_sim)  # its node removed itself: nothing for a cleanup


def test_scripted_policy_matches_eval_piano(scripted_sim, reference):
    """Ground-truth rows from the fake daemon give eval_piano's own run, bit for bit."""
    ready = scripted_sim.ready_line()
    assert ready["horizon"] == H
    roll = reference["future"]
    o = scripted_sim.reset(ipc.PIANO_POLICY_SCRIPTED)
    np.testing.assert_array_equal(obs_vector(o), reference["obs"][0])
    o = scripted_sim.call(ipc.PIANO_CMD_STEP, ipc.PIANO_POLICY_SCRIPTED, step=0,
                          future=np.zeros((H - 1, 89)))
    assert o.status == ipc.PIANO_STATUS_ERROR and "lookahead_rows = 9" in o.error_text()
    for t in range(PREFIX):
        o = scripted_sim.call(ipc.PIANO_CMD_STEP, ipc.PIANO_POLICY_SCRIPTED, step=t,
                              future=roll.future_roll(t))
        assert o.step == t + 1, o.error_text()
        if t + 1 < PREFIX:
            assert o.status == ipc.PIANO_STATUS_RUNNING
            np.testing.assert_array_equal(obs_vector(o), reference["obs"][t + 1], f"step {t + 1}")
    ref = reference["result"]
    assert o.status == ipc.PIANO_STATUS_LAST and ref["steps"] == PREFIX and ref["prefix"]
    assert (o.f1, o.precision, o.recall) == (ref["f1"], ref["precision"], ref["recall"])
    o = scripted_sim.call(ipc.PIANO_CMD_STOP)
    assert o.status == ipc.PIANO_STATUS_STOPPED and scripted_sim.wait(10) == 0


def test_die_hook_exits_7(sims):
    s = sims["die"]
    s.ready_line()
    s.reset()
    for t in range(2):
        assert s.call(ipc.PIANO_CMD_STEP, step=t, action=np.zeros(45)).step == t + 1
    s.send(ipc.PIANO_CMD_STEP, step=2, action=np.zeros(45))
    assert s.wait(10) == 7, s.stderr()
    assert s.receive(0.2) is None
    # os._exit leaves a dead node, for the next AwmNode::open's cleanup to remove
    assert nodes(s).get(s.proc.pid) == "dead"


def test_exception_is_a_fatal_error_and_exit_1(sims):
    s = sims["raise"]
    s.ready_line()
    s.reset()
    assert s.call(ipc.PIANO_CMD_STEP, step=0, action=np.zeros(45)).step == 1
    o = s.call(ipc.PIANO_CMD_STEP, step=1, action=np.zeros(45))
    assert o.status == ipc.PIANO_STATUS_ERROR and o.step == 1
    assert o.error_text() == "fatal: RuntimeError: fault raise@1 (test hook)"
    assert s.wait(10) == 1, s.stderr()
    assert s.proc.pid not in nodes(s)


def test_idle_timeout_exits_3(sims):
    s = sims["idle"]
    s.ready_line(timeout=120)  # it may have timed out already: the line is still in the pipe
    assert s.wait(20) == 3, s.stderr()
    assert "no request for 1.5 s: exit 3" in s.stderr()
    assert s.proc.pid not in nodes(s)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie whose new parent does not reap it has exited too
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_stall_hook_and_parent_gone_exit_3(sims):
    """The server stalls at step 1 (no answer); then its parent, a middleman process, exits and
    the server, orphaned, exits 3 by itself."""
    s = sims["orphan"]
    pid = s.ready_line()["pid"]
    try:
        s.reset()
        assert s.call(ipc.PIANO_CMD_STEP, step=0, action=np.zeros(45)).step == 1
        s.send(ipc.PIANO_CMD_STEP, step=1, action=np.zeros(45))
        assert s.receive(1.0) is None  # stalled
        assert _alive(pid)
        s.proc.stdin.close()  # the middleman exits: the server's parent is gone
        assert s.wait(10) is not None
        deadline = time.monotonic() + 10
        while _alive(pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(pid), "orphaned server still running"
        assert "parent gone while stalled: exit 3" in s.stderr()
    finally:
        if _alive(pid):
            os.kill(pid, 9)


def test_a_part_plays_one_hands_notes_on_the_whole_songs_grid():
    """``--part``: the duet's robot plays one hand; its goals are that hand's notes alone."""
    import types

    sys.path.insert(0, str(PY_DIR))
    import sim_server

    def env_of(part):
        return sim_server.build_env(types.SimpleNamespace(song="twinkle", part=part,
                                                          obs_lookahead=1, seed=0))

    whole, fingering = env_of(None)
    notes = lambda env: [n for step in env.task._notes for n in step]  # noqa: E731
    assert len(fingering) == 34 and set(fingering) <= set(range(10))
    for part, fingers in (("left", range(5, 10)), ("right", range(0, 5))):
        env, f = env_of(part)
        assert f == fingering, "the ready line's fingering is always the whole song's"
        assert len(env.task._notes) == len(whole.task._notes) == TWINKLE_STEPS
        got = notes(env)
        assert got and all(n.fingering in fingers for n in got), part
        # each step's notes are the whole song's notes of that hand
        for a, b in zip(env.task._notes, whole.task._notes):
            assert [(n.key, n.fingering) for n in a] == [
                (n.key, n.fingering) for n in b if n.fingering in fingers]


def test_an_unknown_part_is_a_json_line(tmp_path):
    p = subprocess.run([sys.executable, str(SERVER), "--song", "twinkle", "--horizon", "0",
                        "--part", "both", "--root", str(tmp_path / "iox")],
                       capture_output=True, text=True, timeout=60)
    import json

    assert p.returncode == 2, p.stderr
    line = json.loads(p.stdout.splitlines()[0])
    assert line["ready"] is False and "--part" in line["error"], line
