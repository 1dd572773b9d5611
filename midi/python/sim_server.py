#!/usr/bin/env python3
"""RoboPianist as its own process, in lock step with the daemon over iceoryx2 (issue 7).

    sim_server.py --song twinkle|nocturne --horizon H [--root PATH] [--namespace NS] [--seed S]
                  [--idle-timeout SECONDS] [--fault stall@N|die@N|raise@N] [--max-steps N]
                  [--lazy-policy] [--part left|right]

The environment is built as ``eval_piano.py`` builds it:
``MidiEvaluationWrapper(suite.load("RoboPianist-debug-<Song>-v0", seed=S))``, default task
settings (control timestep 0.05 s), ``MUJOCO_GL=disable``. ``--part left|right`` (the duet,
issue 25) plays only that hand's notes of the song (``piano_env.make``): the goals, the reward and
the F1 are then the robot's part alone, and the scripted pianist plays with that hand only. The server then opens its iceoryx2
node (root ``--root`` / ``$AWM_IPC_ROOT`` / ``/run/awm/iceoryx2/``), a subscriber on
``<namespace>/piano_step`` and a publisher on ``<namespace>/piano_obs`` (the limits of
``ipc/src/services.rs``; whoever starts first creates the service), and prints exactly one JSON
line on stdout: ``{"ready": true, ...}`` (see ``ready_line``), or ``{"ready": false, "error":
...}`` and exit 2. Everything else goes to stderr (fd 1 is pointed at fd 2 during start-up, so
not even a C library can write to stdout).

Then, for each ``PianoStep`` (``awm_ipc.PianoStep``) one ``PianoObs`` answer, echoing the
request's ``header.sequence`` and ``header.timestamp_ns`` (the daemon's virtual time):

* ``Reset`` (policy Daemon or Scripted: the episode's policy): reseeds the environment's random
  state with ``episode_seed`` and resets it; answer ``Running``, step 0, the observation,
  ``song_steps``. The first Scripted reset also builds ``piano_policy.ScriptedPianist``
  (``lookahead_steps = H``, ``PolicyConfig(seed=--seed)``, ~6 s of calibration); later Scripted
  resets only reset it.
* ``Step`` with ``step`` = the simulator's current step: Daemon: ``action[:45]`` is canonical
  [-1, 1], clipped and mapped onto the action spec as RoboPianist's ``CanonicalSpecWrapper(clip=
  True)`` does; Scripted: the policy computes the action, its lookahead ``future[:H * 89]``
  (``lookahead_rows`` must equal H). Answer ``Running`` at step t+1 with the reward and the
  observation, or ``Last`` at the episode's end (or at ``--max-steps``) with RoboPianist's
  F1/precision/recall.
* ``Stop``: answer ``Stopped``, exit 0.

A request that fails validation (``awm_ipc.check``, i.e. ``PianoStep::check`` of msg.rs; a step
out of order; a wrong ``action_len`` / ``lookahead_rows``; a policy other than the episode's; a
step before any reset or after the last one) is answered with ``Error`` and changes nothing:
the server waits for the next request. An exception while simulating is answered with
``Error`` whose text starts with ``fatal:``, and the server exits 1. No request for
``--idle-timeout`` seconds, or a parent that is gone (``os.getppid()`` changed): exit 3.
SIGTERM/SIGINT: exit 143/130 without an answer. Test hooks, when asked for step N:
``--fault stall@N`` stops answering (it still exits 3 once its parent is gone), ``die@N`` calls
``os._exit(7)``, ``raise@N`` raises (a fatal ``Error`` answer, exit 1).

The observation is RoboPianist's dict flattened in **sorted key order**, each array row-major, as
float32: the order of ``dm_env_wrappers.ConcatObservationWrapper`` (``tree.flatten`` sorts dict
keys), which RoboPianist's training uses, so an imported SAC actor reads it unchanged. The ready
line's ``obs_layout`` lists ``[key, size]`` in that order.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from pathlib import Path

os.environ["MUJOCO_GL"] = "disable"  # no display: building the task needs no renderer

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent.parent / "ipc" / "python"))

import awm_ipc as ipc  # noqa: E402

SONGS = {  # as eval_piano.SONGS (not imported from it: it pulls nothing heavy, but stays apart)
    "twinkle": "RoboPianist-debug-TwinkleTwinkleRousseau-v0",
    "nocturne": "RoboPianist-debug-NocturneRousseau-v0",
}
MIDI_FILES = {  # robopianist/music/library.py: twinkle_twinkle_rousseau, nocturne_rousseau
    "twinkle": ("rousseau", "twinkle-twinkle-trimmed.mid"),
    "nocturne": ("rousseau", "nocturne-trimmed.mid"),
}
ACTION_DIM = 45
HANDS = ("left", "right")  # --part (piano_env.HANDS)
EXIT_OK, EXIT_FATAL, EXIT_STARTUP, EXIT_ORPHAN, EXIT_DIE_HOOK = 0, 1, 2, 3, 7
FAST_POLL_S = 100e-6  # sleep between empty polls right after an answer
SLOW_POLL_S = 1e-3  # ... once no request came for FAST_WINDOW_S
FAST_WINDOW_S = 0.02
PARENT_CHECK_S = 0.05
LINGER_S = 0.2  # before a clean exit: a reader that never polled still connects and gets it


def log(msg: str) -> None:
    print(f"sim_server[{os.getpid()}]: {msg}", file=sys.stderr, flush=True)


class _ArgError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # a JSON line rather than argparse's usage + exit 2
        raise _ArgError(message)


# Future goal rows an observation may carry: (1 + 14) * 89 goal values and 151 others (fingering
# 10, the hands' joints 2 * 26, the keys 88 and the pedal) make 1486, which fits PianoObs's 1536;
# H = 15 makes 1575, which does not (actor.rs OBS_LOOKAHEAD_MAX).
OBS_LOOKAHEAD_MAX = 14


def parse_args(argv):
    ap = _Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--song", required=True, choices=sorted(SONGS))
    ap.add_argument("--horizon", required=True, type=int,
                    help=f"lookahead rows H of a Scripted step, 0..{ipc.PIANO_LOOKAHEAD_MAX}")
    ap.add_argument("--root", default=os.environ.get(ipc.ROOT_PATH_ENV) or ipc.DEFAULT_ROOT_PATH)
    ap.add_argument("--namespace",
                    default=os.environ.get(ipc.NAMESPACE_ENV) or ipc.DEFAULT_NAMESPACE)
    ap.add_argument("--seed", type=int, default=0,
                    help="suite.load seed and the scripted policy's seed (default 0)")
    ap.add_argument("--idle-timeout", type=float, default=30.0,
                    help="exit 3 after this many seconds without a request (default 30)")
    ap.add_argument("--fault", default=None, help="test hook: stall@N, die@N or raise@N")
    ap.add_argument("--max-steps", type=int, default=None,
                    help="end the episode with Last at this step (a prefix)")
    ap.add_argument("--obs-lookahead", type=int, default=1,
                    help="RoboPianist's n_steps_lookahead: future rows in the observation's goal "
                         f"(default 1, the task's; 0..{OBS_LOOKAHEAD_MAX}; an imported actor's)")
    ap.add_argument("--part", choices=sorted(HANDS), default=None,
                    help="play only this hand's notes of the song (the duet: the partner plays "
                         "the other hand); default: the whole song")
    ap.add_argument("--lazy-policy", action="store_true",
                    help="build the scripted policy at the first Scripted Reset, not before the "
                         "ready line (a Daemon-policy run starts ~6 s sooner)")
    args = ap.parse_args(argv)
    if not 0 <= args.horizon <= ipc.PIANO_LOOKAHEAD_MAX:
        raise _ArgError(f"--horizon {args.horizon} is not in 0..{ipc.PIANO_LOOKAHEAD_MAX}")
    if not 0 <= args.obs_lookahead <= OBS_LOOKAHEAD_MAX:
        raise _ArgError(f"--obs-lookahead {args.obs_lookahead} is not in 0..{OBS_LOOKAHEAD_MAX}")
    if args.max_steps is not None and args.max_steps < 1:
        raise _ArgError(f"--max-steps {args.max_steps} must be >= 1")
    if not args.idle_timeout > 0:
        raise _ArgError(f"--idle-timeout {args.idle_timeout} must be > 0")
    args.fault_kind, args.fault_step = None, None
    if args.fault is not None:
        kind, _, n = args.fault.partition("@")
        if kind not in ("stall", "die", "raise") or not n.isdigit():
            raise _ArgError(f"--fault {args.fault!r}: expected stall@N, die@N or raise@N")
        args.fault_kind, args.fault_step = kind, int(n)
    return args


class DaemonFuture:
    """The ``FutureRoll`` of the scripted policy: the rows the daemon sent with this step."""

    def __init__(self, horizon: int) -> None:
        import numpy as np

        self.horizon = horizon
        self.t = None
        self.rows = np.zeros((horizon, ipc.PIANO_ROW))

    def set(self, t: int, future) -> None:
        import numpy as np

        n = self.horizon * ipc.PIANO_ROW
        flat = np.frombuffer(future, dtype=np.float32, count=n)
        self.rows = flat.astype(np.float64).reshape(self.horizon, ipc.PIANO_ROW)
        self.t = t

    def future_roll(self, t: int):
        if t != self.t:
            raise RuntimeError(f"policy asked for the future of step {t}, the daemon sent {self.t}")
        return self.rows


class Terminated(Exception):
    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class Server:
    def __init__(self, args, env) -> None:
        import numpy as np

        self.np = np
        self.args = args
        self.env = env
        self.pub = self.sub = None  # the ports, opened after the (slow) builds
        spec = env.action_spec()
        self.act_lo = np.asarray(spec.minimum, dtype=np.float64)
        self.act_hi = np.asarray(spec.maximum, dtype=np.float64)
        if spec.shape != (ACTION_DIM,):
            raise RuntimeError(f"action spec has shape {spec.shape}, expected ({ACTION_DIM},)")
        ospec = env.observation_spec()
        self.obs_keys = sorted(ospec)  # ConcatObservationWrapper's order (tree.flatten sorts)
        self.obs_layout = [[k, int(np.prod(ospec[k].shape, dtype=np.int64))] for k in self.obs_keys]
        self.obs_len = sum(n for _, n in self.obs_layout)
        if self.obs_len > ipc.PIANO_OBS_MAX:
            raise RuntimeError(f"observation has {self.obs_len} floats, PianoObs holds "
                               f"{ipc.PIANO_OBS_MAX}")
        self.song_steps = len(env.task._notes)
        self.t = None  # current step of the episode; None before the first reset
        self.over = False  # the last answer was Last
        self.episode_policy = None
        self.timestep = None
        self.policy = None
        self.future = DaemonFuture(args.horizon)
        self.served = 0
        self.fingering = []  # the whole song's, in note order (build_env)

    # ------------------------------------------------------------------ answers

    def answer(self, req, status: int, step: int, error: str | None = None):
        msg = ipc.PianoObs()
        msg.header.schema_version = ipc.SCHEMA_VERSION
        msg.header.kind = ipc.KIND_PIANO_OBS
        msg.header.timestamp_ns = req.header.timestamp_ns if req is not None else 0
        msg.header.sequence = req.header.sequence if req is not None else 0
        msg.step = step
        msg.status = status
        msg.song_steps = self.song_steps
        if error is not None:
            msg.set_error(error)
        return msg

    def with_obs(self, msg, timestep):
        np = self.np
        obs = timestep.observation
        parts = [np.asarray(obs[k], dtype=np.float64).ravel() for k in self.obs_keys]
        flat = np.concatenate(parts).astype(np.float32)
        bad = np.flatnonzero(~np.isfinite(flat))
        if bad.size:
            i = int(bad[0])
            for k, n in self.obs_layout:
                if i < n:
                    raise RuntimeError(f"observation {k}[{i}] is not finite")
                i -= n
        np.ctypeslib.as_array(msg.observation)[: self.obs_len] = flat
        msg.obs_len = self.obs_len
        reward = 0.0 if timestep.reward is None else float(timestep.reward)
        if not math.isfinite(reward):
            raise RuntimeError(f"reward {reward} is not finite")
        msg.reward = reward
        return msg

    def send(self, msg) -> None:
        self.pub.send_copy(msg)
        self.served += 1

    # ------------------------------------------------------------------ requests

    def reject(self, req, text: str):
        step = 0 if self.t is None else self.t
        return self.answer(req, ipc.PIANO_STATUS_ERROR, step, text)

    def handle(self, req):
        """One request -> (answer, exit code or None). Raises on a simulator failure."""
        problem = ipc.check(req)
        if problem is not None:
            return self.reject(req, problem), None
        if req.command == ipc.PIANO_CMD_STOP:
            return self.answer(req, ipc.PIANO_STATUS_STOPPED, self.t or 0), EXIT_OK
        if req.command == ipc.PIANO_CMD_RESET:
            return self.reset(req), None
        return self.step(req)

    def build_policy(self) -> None:
        """The scripted pianist, built once, on the environment as its last reset left it."""
        from piano_policy import PolicyConfig, ScriptedPianist

        t0 = time.monotonic()
        import piano_env

        hands = piano_env.hands(self.args.part)
        self.policy = ScriptedPianist(self.env, self.args.horizon, future=self.future,
                                      config=PolicyConfig(seed=self.args.seed, hands=hands))
        log(f"scripted policy built (H={self.args.horizon}) in {time.monotonic() - t0:.1f} s")

    def reset(self, req):
        seed = int(req.episode_seed)
        self.env.random_state.seed(seed if seed < 2**32 else [seed & 0xFFFFFFFF, seed >> 32])
        self.timestep = self.env.reset()
        self.t, self.over = 0, False
        self.episode_policy = req.policy
        if req.policy == ipc.PIANO_POLICY_SCRIPTED:
            if self.policy is None:
                self.build_policy()  # --lazy-policy: the first Scripted reset pays for it
            else:
                self.policy.reset()
        return self.with_obs(self.answer(req, ipc.PIANO_STATUS_RUNNING, 0), self.timestep)

    def step(self, req):
        np = self.np
        a = self.args
        if a.fault_kind is not None and req.step == a.fault_step:
            if a.fault_kind == "die":
                log(f"fault die@{a.fault_step}: os._exit({EXIT_DIE_HOOK})")
                os._exit(EXIT_DIE_HOOK)
            if a.fault_kind == "raise":
                raise RuntimeError(f"fault raise@{a.fault_step} (test hook)")
            log(f"fault stall@{a.fault_step}: no more answers")
            self.stall()
        if self.t is None:
            return self.reject(req, "no episode: send Reset first"), None
        if self.over:
            return self.reject(req, f"episode is over (step {self.t} was the last): send Reset "
                                    "or Stop"), None
        if req.step != self.t:
            return self.reject(req, f"out of order: expected step {self.t}, got {req.step}"), None
        if req.policy != self.episode_policy:
            names = ipc.PIANO_POLICIES
            return self.reject(req, f"PianoStep.policy {names[req.policy]} is not the episode's "
                                    f"({names[self.episode_policy]}, set by Reset)"), None
        if req.policy == ipc.PIANO_POLICY_DAEMON:
            if req.action_len != ACTION_DIM:
                return self.reject(req, f"PianoStep.action_len = {req.action_len}, the action "
                                        f"has {ACTION_DIM} values"), None
            canon = np.frombuffer(req.action, dtype=np.float32, count=ACTION_DIM)
            # dm_env_wrappers CanonicalSpecWrapper._scale_action, clip=True (RoboPianist's train.py)
            action = np.clip(canon.astype(np.float64), -1.0, 1.0)
            action = 0.5 * (action + 1.0)
            action *= self.act_hi - self.act_lo
            action += self.act_lo
        else:
            if req.lookahead_rows != a.horizon:
                return self.reject(req, f"PianoStep.lookahead_rows = {req.lookahead_rows}, the "
                                        f"server's horizon is {a.horizon}"), None
            self.future.set(self.t, req.future)
            self.policy.t = self.t
            action = self.policy(self.timestep)
        self.timestep = self.env.step(action)
        self.t += 1
        last = self.timestep.last()
        prefix = not last and a.max_steps is not None and self.t >= a.max_steps
        status = ipc.PIANO_STATUS_LAST if (last or prefix) else ipc.PIANO_STATUS_RUNNING
        msg = self.with_obs(self.answer(req, status, self.t), self.timestep)
        if last:
            m = self.env.get_musical_metrics()  # as eval_piano.run_episode reads them
        elif prefix:
            m = self.prefix_metrics()
        if last or prefix:
            msg.f1, msg.precision, msg.recall = (float(m[k]) for k in ("f1", "precision", "recall"))
            self.over = True
            log(f"episode ended at step {self.t}{' (--max-steps)' if prefix else ''}: "
                f"F1 {msg.f1:.4f} precision {msg.precision:.4f} recall {msg.recall:.4f}")
        return msg, None

    def prefix_metrics(self) -> dict:
        """The wrapper's own computation on the steps played (eval_piano.run_episode's prefix):
        MidiEvaluationWrapper only scores at the episode's real end."""
        task = self.env.task
        notes, task._notes = task._notes, task._notes[: self.t]
        try:
            k = self.env._compute_key_press_metrics()
        finally:
            task._notes = notes
        return {"precision": k.precision, "recall": k.recall, "f1": k.f1}

    # ------------------------------------------------------------------ loop

    def stall(self) -> None:
        while True:
            time.sleep(0.2)
            if os.getppid() != self.ppid:
                log("parent gone while stalled: exit 3")
                sys.stderr.flush()
                os._exit(EXIT_ORPHAN)

    def run(self, ppid: int) -> int:
        try:
            return self._run(ppid)
        except Terminated:
            raise
        except Exception as e:  # the ports themselves failed: no answer can go out
            log(f"fatal: iceoryx2: {type(e).__name__}: {e}")
            return EXIT_FATAL

    def _run(self, ppid: int) -> int:
        self.ppid = ppid
        if os.getppid() != ppid:
            log(f"parent {ppid} is gone (during start-up): exit 3")
            return EXIT_ORPHAN
        idle = self.args.idle_timeout
        last_activity = time.monotonic()
        next_parent_check = last_activity + PARENT_CHECK_S
        while True:
            sample = self.sub.receive()
            if sample is None:
                now = time.monotonic()
                if now - last_activity > idle:
                    log(f"no request for {idle:g} s: exit 3")
                    return EXIT_ORPHAN
                if now >= next_parent_check:
                    next_parent_check = now + PARENT_CHECK_S
                    if os.getppid() != self.ppid:
                        log(f"parent {self.ppid} is gone: exit 3")
                        return EXIT_ORPHAN
                time.sleep(FAST_POLL_S if now - last_activity < FAST_WINDOW_S else SLOW_POLL_S)
                continue
            req = ipc.PianoStep.from_buffer_copy(sample.payload().contents)
            del sample
            try:
                msg, code = self.handle(req)
            except Terminated:
                raise
            except Exception as e:  # the simulator failed: say why, then exit 1
                text = f"fatal: {type(e).__name__}: {e}"
                log(text)
                step = 0 if self.t is None else self.t
                self.send(self.answer(req, ipc.PIANO_STATUS_ERROR, step, text))
                return EXIT_FATAL
            self.send(msg)
            if msg.status == ipc.PIANO_STATUS_ERROR:
                log(f"rejected request {req.header.sequence}: {msg.error_text()}")
            if code is not None:
                return code
            last_activity = time.monotonic()


def build_env(args):
    """``piano_env.make`` for the arguments: (environment, the whole song's fingering)."""
    import piano_env

    return piano_env.make(args.song, part=args.part, obs_lookahead=args.obs_lookahead,
                          seed=args.seed)


def ready_line(args, server) -> dict:
    from robopianist.music import library

    sub, name = MIDI_FILES[args.song]
    midi = (Path(library.__file__).resolve().parent / "data" / sub / name)
    if not midi.is_file():
        raise RuntimeError(f"the wheel has no {midi}")
    return {
        "ready": True,
        "song": args.song,
        "env": SONGS[args.song],
        "midi": str(midi),
        "control_timestep": float(server.env.task.control_timestep),
        "song_steps": server.song_steps,
        "obs_layout": server.obs_layout,
        "obs_len": server.obs_len,
        "action_dim": ACTION_DIM,
        "horizon": args.horizon,
        "obs_lookahead": args.obs_lookahead,
        "part": args.part or "both",
        "fingering": server.fingering,
        "pid": os.getpid(),
    }


def main(argv=None) -> int:
    ppid = os.getppid()  # before anything slow: a parent that dies during start-up is seen too
    # The ready line goes to the real stdout; fd 1 itself points at stderr from here on.
    out = os.fdopen(os.dup(1), "w")
    sys.stdout.flush()
    os.dup2(2, 1)
    sys.stdout = sys.stderr

    def say(obj) -> None:
        out.write(json.dumps(obj) + "\n")
        out.flush()

    def on_signal(signum, _frame):
        raise Terminated(signum)

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    t0 = time.monotonic()
    try:
        args = parse_args(argv)
        env, fingering = build_env(args)
        server = Server(args, env)
        server.fingering = fingering
        if not args.lazy_policy:
            env.reset()  # as eval_piano: the policy calibrates on the freshly reset scene
            server.build_policy()
        node = ipc.open_node(args.root, f"awm-sim-piano-{os.getpid()}")
        step_svc = ipc.open_service(node, args.namespace, "piano_step")
        obs_svc = ipc.open_service(node, args.namespace, "piano_obs")
        subscriber = (step_svc.subscriber_builder()
                      .buffer_size(ipc.SERVICES["piano_step"]["subscriber_buffer"]).create())
        publisher = obs_svc.publisher_builder().create()
        server.pub, server.sub = publisher, subscriber
        ready = ready_line(args, server)
    except Terminated as e:
        log(f"{e} during start-up")
        return 128 + e.signum
    except BaseException as e:  # noqa: BLE001 - every start-up failure becomes the JSON line
        if isinstance(e, SystemExit) and e.code in (0, None):  # --help
            return 0
        text = str(e) if isinstance(e, _ArgError) else f"{type(e).__name__}: {e}"
        log(f"start-up failed: {text}")
        say({"ready": False, "error": text})
        return EXIT_STARTUP
    say(ready)
    log(f"ready in {time.monotonic() - t0:.1f} s: {args.song}, H={args.horizon}, "
        f"{args.namespace}/piano_step -> {args.namespace}/piano_obs under {args.root}")
    t1 = time.monotonic()
    try:
        code = server.run(ppid)
        log(f"exit {code}: {server.served} answers in {time.monotonic() - t1:.1f} s")
        if server.served and code in (EXIT_OK, EXIT_FATAL):
            time.sleep(LINGER_S)
    except Terminated as e:
        log(f"{e}: exit without an answer")
        code = 128 + e.signum
    # The iceoryx2 ports and node go first, explicitly (their files under the root are removed).
    server.pub = server.sub = None
    del publisher, subscriber, step_svc, obs_svc, node
    return code


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    # main() has closed the iceoryx2 resources; skip the interpreter's teardown of MuJoCo and
    # co. (~1.3 s), so that the daemon sees the exit well within its grace period.
    os._exit(code)
