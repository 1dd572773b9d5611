#!/usr/bin/env python3
"""A learned RoboPianist actor (issue 25): imitation of the scripted pianist with DAgger, or SAC.

    train_piano_actor.py imitate --song twinkle|nocturne|both --horizon H --iterations N --out DIR
                                 [--part left|right] [--seed S] [--device cpu|cuda]
                                 [--max-steps N] [--hidden 256] ...
    train_piano_actor.py sac --song twinkle|nocturne|both --device cuda --steps N --out DIR [...]
    train_piano_actor.py eval --actor FILE --song twinkle|nocturne|both [--horizon H] [--seed S]

**The observation** is RoboPianist's own, as ``sim_server.py`` flattens it: the environment's
observation dict in sorted key order (``fingering`` 10, ``goal`` (H+1)·89, the two hands'
``joints_pos`` 26 each, ``piano/state`` 88, ``piano/sustain_state`` 1), each array row-major, as
float32. The environment is ``eval_piano.py``'s (``suite.load("RoboPianist-debug-<Song>-v0")``,
default task settings, ``MidiEvaluationWrapper``) with RoboPianist's ``n_steps_lookahead = H``:
``goal`` carries the current step's row and the H rows after it. The actor sees the future only
there. With H = 0 the goal is the current row alone (89 values): the "no lookahead" actor is
trained on that observation, RoboPianist's own for ``n_steps_lookahead = 0``, not on a longer
goal with zeroed rows. The observation holds nothing song-specific, so one actor is trained on
both songs (``--song both``). H is at most 14 (``OBS_LOOKAHEAD_MAX``: what the daemon's
``PianoObs`` carries). ``--part left|right`` (imitate, sac, eval) is the duet's environment, the
simulator's ``--part`` (``piano_env.make``: only that hand's notes), with a one-hand teacher.

**The action** is canonical, [-1, 1] per actuator (22 per hand, right then left, then the
pedal), mapped onto the action spec as ``dm_env_wrappers.CanonicalSpecWrapper(clip=True)`` does,
as ``sim_server.py`` maps a daemon's action.

**imitate** (behaviour cloning, then DAgger). The teacher is ``piano_policy.ScriptedPianist``
with horizon H (for H > 0 its future is goal rows 1..H of the current observation, which are the
song's ground truth; H = 0 reads row 0 and the fingering only).

* Iteration 0 rolls the teacher out on each song and trains the student on its (observation,
  action) pairs. Each later iteration rolls the *student* out (its action is executed, no beta
  mixing), relabels every state it visited with the teacher's action, adds those pairs to the
  data set and trains on the aggregate (warm start). Every student rollout is a whole-song (or
  ``--max-steps``) episode with seed ``--seed``, so its RoboPianist F1 is the student's score,
  recorded per iteration; the last student's rollout is its final score.
* The teacher has state: its step counter, the finger it last assigned to each key, its forearm
  targets and its black-key slide choice. Relabelling is made well defined by running the teacher
  *in the shadow* of the executed trajectory: it is reset with the episode and called on every
  visited observation in order, exactly as if it were playing, but its action is only recorded.
  Its state at step t is therefore a deterministic function of the observations 0..t of the
  trajectory the student produced, and its label is the action it would take there, with that
  history. (A replay of the executed actions reproduces the observations and labels exactly;
  the test checks this.)
* The student is an MLP. The joint positions are standardised with the first data set's mean and
  std, the other fields (0/1 goals and fingering, key states in [0, 1]) enter as they are; the
  output is ``clip(mu + sigma * net(x), -1, 1)`` with the teacher actions' per-actuator mean and
  std (std floored at 0.02), and the loss is the MSE of ``net(x)`` against the standardised
  teacher action. This weights each actuator by its spread, so the forearm slides (a few
  hundredths of their canonical range, and the keys are 2 cm wide) count as much as the fingers.
  The normalisation is folded into the exported graph, which reads the raw observation.

**sac** is a plain Soft Actor-Critic on the same observation and action with RoboPianist's reward
(the task's own ``get_reward``): a tanh-Gaussian actor, two Q networks with target copies
(Polyak averaging), an automatically tuned temperature, uniform random actions for the first
``--warmstart`` steps. Its deterministic action ``tanh(mean)`` is exported. CUDA is refused with a
clear error naming ``--device`` when torch sees no device.

**eval** runs an exported actor graph in-process (onnxruntime, one thread) on a whole song and
prints RoboPianist's F1, precision and recall as JSON, one line per song. The horizon comes from
the graph's ``awm.obs_layout``; ``--horizon`` must agree with it.

All three are deterministic with a seed on the CPU (one torch thread).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parents[1] / "onnx" / "python"))

import numpy as np  # noqa: E402

from eval_piano import SONGS, episode_metrics  # noqa: E402

ACTION_DIM = 45
ROW = 89  # 88 keys + the sustain pedal: one goal row
OBS_LOOKAHEAD_MAX = 14  # sim_server.OBS_LOOKAHEAD_MAX, the daemon's cap (a test checks they agree)
JOINT_KEYS = ("lh_shadow_hand/joints_pos", "rh_shadow_hand/joints_pos")
OUT_STD_FLOOR = 0.02
IN_STD_FLOOR = 0.01


class UsageError(Exception):
    """A bad argument or input: printed as ``error: ...``, exit 2."""


# ---------------------------------------------------------------- environment


def song_list(song: str) -> list[str]:
    if song == "both":
        return ["twinkle", "nocturne"]
    if song not in SONGS:
        raise UsageError(f"--song {song!r}: choose twinkle, nocturne or both")
    return [song]


def make_env(song: str, horizon: int, seed: int, part=None):
    """``eval_piano.py``'s environment with ``n_steps_lookahead = horizon``; with ``part`` (the
    duet) only that hand's notes (``piano_env.make``, as the daemon's simulator builds it)."""
    import piano_env

    if not 0 <= horizon <= OBS_LOOKAHEAD_MAX:
        raise UsageError(f"--horizon {horizon}: must be in 0..{OBS_LOOKAHEAD_MAX} (the future goal "
                         "rows the daemon's PianoObs carries: sim_server.OBS_LOOKAHEAD_MAX)")
    return piano_env.make(song, part=part, obs_lookahead=int(horizon), seed=seed)[0]


def obs_layout(env) -> list[list]:
    """``[[key, size], ...]`` in sorted key order (sim_server.py's ``obs_layout``)."""
    spec = env.observation_spec()
    return [[k, int(np.prod(spec[k].shape, dtype=np.int64))] for k in sorted(spec)]


def flatten(obs, layout) -> np.ndarray:
    """The observation vector: the layout's keys concatenated, each row-major, float32."""
    return np.concatenate([np.asarray(obs[k], dtype=np.float64).ravel() for k, _ in layout]
                          ).astype(np.float32)


def horizon_of(layout) -> int:
    sizes = dict((k, n) for k, n in layout)
    if "goal" not in sizes or sizes["goal"] % ROW:
        raise UsageError(f"obs_layout {layout}: no goal field of whole {ROW}-value rows")
    return sizes["goal"] // ROW - 1


def to_spec(canon, lo, hi) -> np.ndarray:
    """``CanonicalSpecWrapper(clip=True)._scale_action``: [-1, 1] -> the action spec."""
    a = np.clip(np.asarray(canon, dtype=np.float64), -1.0, 1.0)
    return lo + 0.5 * (a + 1.0) * (hi - lo)


def to_canon(action, lo, hi) -> np.ndarray:
    """The inverse of ``to_spec`` (0 where an actuator's range is empty)."""
    span = hi - lo
    safe = np.where(span > 0, span, 1.0)
    return np.where(span > 0, 2.0 * (np.asarray(action, dtype=np.float64) - lo) / safe - 1.0, 0.0)


def record_head(args, mode: str, songs, device) -> dict:
    """The first fields of a training.json: the command, the mode and its setting."""
    return {
        "command": "train_piano_actor.py " + " ".join(getattr(args, "argv", sys.argv[1:])),
        "mode": mode,
        "songs": songs,
        "horizon": args.horizon,
        "part": getattr(args, "part", None) or "both",
        "seed": args.seed,
        "device": str(device),
    }


class ObsFuture:
    """The teacher's ``FutureRoll``: goal rows 1..H of the observation it is shown."""

    def __init__(self, horizon: int) -> None:
        self.horizon = horizon
        self.rows = np.zeros((horizon, ROW))

    def set(self, goal) -> None:
        g = np.asarray(goal, dtype=np.float64).reshape(-1, ROW)
        self.rows = g[1 : 1 + self.horizon].copy()

    def future_roll(self, t: int) -> np.ndarray:
        return self.rows


class Stage:
    """One song's environment and its teacher, built once and reused for every rollout."""

    def __init__(self, song: str, horizon: int, seed: int, teacher_samples=None,
                 part=None) -> None:
        from piano_policy import PolicyConfig, ScriptedPianist

        self.song, self.horizon, self.seed = song, horizon, seed
        self.env = make_env(song, horizon, seed, part)
        self.layout = obs_layout(self.env)
        spec = self.env.action_spec()
        if spec.shape != (ACTION_DIM,):
            raise RuntimeError(f"{song}: action spec has shape {spec.shape}, expected ({ACTION_DIM},)")
        self.lo = np.asarray(spec.minimum, dtype=np.float64)
        self.hi = np.asarray(spec.maximum, dtype=np.float64)
        self._reset_env()
        self.future = ObsFuture(horizon)
        import piano_env

        cfg = PolicyConfig(seed=seed, hands=piano_env.hands(part))
        if teacher_samples is not None:
            cfg.n_samples = int(teacher_samples)  # a cheaper pose search, for smoke tests only
        self.teacher = ScriptedPianist(self.env, horizon, future=self.future, config=cfg)

    def _reset_env(self):
        self.env.random_state.seed(self.seed)
        return self.env.reset()

    def rollout(self, student=None, max_steps=None, actions=None) -> dict:
        """One episode. The executed action is the teacher's (``student`` None), the student's
        (``student(obs_vector) -> canonical action``) or, for a replay, ``actions[t]`` (spec
        space). The teacher shadows every visited step; returns the visited observations, the
        teacher's labels (canonical), the executed actions (spec space) and the metrics."""
        ts = self._reset_env()
        self.teacher.reset()
        obs, labels, executed = [], [], []
        steps = 0
        while not ts.last():
            if max_steps is not None and steps >= max_steps:
                break
            if actions is not None and steps >= len(actions):
                break
            o = flatten(ts.observation, self.layout)
            self.future.set(ts.observation["goal"])
            teach = self.teacher(ts)  # the teacher's step at this state, with this history
            if actions is not None:
                act = np.asarray(actions[steps], dtype=np.float64)
            elif student is None:
                act = teach
            else:
                act = to_spec(student(o), self.lo, self.hi)
            obs.append(o)
            labels.append(to_canon(teach, self.lo, self.hi).astype(np.float32))
            executed.append(act)
            ts = self.env.step(act)
            steps += 1
        return {"obs": np.array(obs, dtype=np.float32).reshape(steps, -1),
                "labels": np.array(labels, dtype=np.float32).reshape(steps, ACTION_DIM),
                "executed": np.array(executed).reshape(steps, ACTION_DIM),
                "metrics": episode_metrics(self.env, ts, steps)}


# ---------------------------------------------------------------- torch helpers


def pick_device(name: str):
    import torch

    if name == "cpu":
        return torch.device("cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise UsageError(f"--device {name}: torch {torch.__version__} sees no CUDA device "
                             "(torch.cuda.is_available() is False); use --device cpu")
        dev = torch.device(name)
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise UsageError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s)")
        return dev
    raise UsageError(f"--device {name!r}: choose cpu or cuda[:N]")


def seed_torch(seed: int) -> None:
    import torch

    torch.manual_seed(seed)
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True, warn_only=True)


def mlp(sizes: list[int], act="relu"):
    import torch.nn as nn

    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU() if act == "relu" else nn.ELU())
    return nn.Sequential(*layers)


def make_student(obs_dim, hidden, depth, in_mean, in_std, out_mean, out_std):
    import torch
    import torch.nn as nn

    class Student(nn.Module):
        """``clip(out_mean + out_std * net((obs - in_mean) / in_std), -1, 1)``."""

        def __init__(self):
            super().__init__()
            self.net = mlp([obs_dim] + [hidden] * depth + [ACTION_DIM])
            self.register_buffer("in_mean", torch.as_tensor(in_mean, dtype=torch.float32))
            self.register_buffer("in_std", torch.as_tensor(in_std, dtype=torch.float32))
            self.register_buffer("out_mean", torch.as_tensor(out_mean, dtype=torch.float32))
            self.register_buffer("out_std", torch.as_tensor(out_std, dtype=torch.float32))

        def raw(self, obs):
            return self.net((obs - self.in_mean) / self.in_std)

        def forward(self, observation):
            return torch.clamp(self.out_mean + self.out_std * self.raw(observation), -1.0, 1.0)

    return Student()


def normalisation(layout, X, Y):
    """Input mean/std (joint positions only; 0/1 elsewhere) and output mean/std (floored)."""
    d = X.shape[1]
    in_mean, in_std = np.zeros(d, np.float32), np.ones(d, np.float32)
    i = 0
    for k, n in layout:
        if k in JOINT_KEYS:
            in_mean[i : i + n] = X[:, i : i + n].mean(0)
            in_std[i : i + n] = np.maximum(X[:, i : i + n].std(0), IN_STD_FLOOR)
        i += n
    out_mean = Y.mean(0).astype(np.float32)
    out_std = np.maximum(Y.std(0), OUT_STD_FLOOR).astype(np.float32)
    return in_mean, in_std, out_mean, out_std


def export(module, layout, out_dir: Path, model_config: str) -> Path:
    from export_piano_actor import export_actor

    path = out_dir / "piano_actor.onnx"
    module = module.to("cpu").eval()
    export_actor(module, layout, path, trained=True, model_config=model_config)
    return path


def write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    tmp.replace(path)


def teacher_source() -> dict:
    """Which piano_policy.py taught (it is edited as the scripted pianist improves)."""
    import hashlib

    import piano_policy

    path = Path(piano_policy.__file__).resolve()
    return {"source": str(path), "source_sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ---------------------------------------------------------------- imitate


def build_stages(songs, horizon, seed, teacher_samples=None, part=None):
    stages = [Stage(s, horizon, seed, teacher_samples, part) for s in songs]
    for st in stages[1:]:
        if st.layout != stages[0].layout:
            raise RuntimeError(f"observation layouts differ: {stages[0].song} {stages[0].layout}, "
                               f"{st.song} {st.layout}")
    return stages


def imitate(args, stages=None) -> dict:
    """Runs the imitation; returns the record (also written to ``DIR/training.json``) with the
    data set's segments under ``"_data"`` (not written)."""
    import torch

    t_start = time.monotonic()
    device = pick_device(args.device)
    if args.iterations < 0:
        raise UsageError(f"--iterations {args.iterations}: must be >= 0")
    songs = song_list(args.song)
    seed_torch(args.seed)
    if stages is None:
        stages = build_stages(songs, args.horizon, args.seed, args.teacher_samples,
                              getattr(args, "part", None))
    layout = stages[0].layout
    log(f"imitate: songs {songs}, H={args.horizon}, D_o={sum(n for _, n in layout)}, "
        f"built in {time.monotonic() - t_start:.1f} s")

    segments = []  # one per rollout: song, iteration, who acted, obs, labels
    iterations = []

    def collect(it, student_fn):
        scores = {}
        for st in stages:
            r = st.rollout(student_fn, max_steps=args.max_steps)
            segments.append({"song": st.song, "iteration": it,
                             "policy": "teacher" if student_fn is None else "student",
                             "obs": r["obs"], "labels": r["labels"], "executed": r["executed"]})
            scores[st.song] = r["metrics"]
        return scores

    teacher_scores = collect(0, None)
    log(f"teacher: {json.dumps({s: round(m['f1'], 4) for s, m in teacher_scores.items()})}")
    X = np.concatenate([s["obs"] for s in segments])
    Y = np.concatenate([s["labels"] for s in segments])
    norm = normalisation(layout, X, Y)
    student = make_student(X.shape[1], args.hidden, args.depth, *norm).to(device)
    opt = torch.optim.Adam(student.parameters(), lr=args.lr)
    gen = torch.Generator().manual_seed(args.seed)

    def train(X, Y):
        Xt = torch.from_numpy(X).to(device)
        Yt = torch.from_numpy((Y - norm[2]) / norm[3]).to(device)
        student.train()
        losses = []
        for _ in range(args.updates):
            idx = torch.randint(0, len(Xt), (min(args.batch, len(Xt)),), generator=gen).to(device)
            loss = torch.mean((student.raw(Xt[idx]) - Yt[idx]) ** 2)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(loss.detach().item())
        student.eval()
        tail = losses[-max(1, len(losses) // 10):]
        return float(np.mean(tail)) if tail else float("nan")

    def act(o):
        with torch.no_grad():
            x = torch.from_numpy(o).to(device).unsqueeze(0)
            return student(x)[0].cpu().numpy()

    for it in range(args.iterations + 1):
        t0 = time.monotonic()
        X = np.concatenate([s["obs"] for s in segments])
        Y = np.concatenate([s["labels"] for s in segments])
        loss = train(X, Y)
        t_train = time.monotonic() - t0
        scores = collect(it + 1, act)  # the student's rollout: its score, and data for the next
        iterations.append({
            "iteration": it,
            "dataset": int(len(X)),
            "loss": loss,
            "train_s": round(t_train, 2),
            "rollout_s": round(time.monotonic() - t0 - t_train, 2),
            "student": scores,
        })
        log(f"iteration {it}: {len(X)} pairs, loss {loss:.4f}, student F1 "
            f"{json.dumps({s: round(m['f1'], 4) for s, m in scores.items()})} "
            f"({time.monotonic() - t0:.1f} s)")

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = export(student, layout, out, f"imitate-H{args.horizon}")
    record = {
        **record_head(args, "imitate", songs, device),
        "torch_threads": torch.get_num_threads(),
        "teacher": {"policy": "ScriptedPianist", **teacher_source(),
                    "lookahead": "goal rows 1..H (ground truth)" if args.horizon else "none",
                    "scores": teacher_scores},
        "student": {"hidden": args.hidden, "depth": args.depth, "updates": args.updates,
                    "batch": args.batch, "lr": args.lr},
        "max_steps": args.max_steps,
        "teacher_samples": args.teacher_samples,
        "iterations": iterations,
        "final": iterations[-1]["student"],
        "obs_layout": layout,
        "actor": str(path),
        "wall_s": round(time.monotonic() - t_start, 1),
        "platform": platform.platform(),
    }
    write_json(out / "training.json", record)
    record["_data"] = segments
    record["_student"] = student
    return record


# ---------------------------------------------------------------- sac


def sac(args) -> dict:
    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    t_start = time.monotonic()
    device = pick_device(args.device)
    if args.steps < 1:
        raise UsageError(f"--steps {args.steps}: must be >= 1")
    songs = song_list(args.song)
    seed_torch(args.seed)
    rng = np.random.default_rng(args.seed)
    envs = [make_env(s, args.horizon, args.seed, args.part) for s in songs]
    layout = obs_layout(envs[0])
    for s, e in zip(songs, envs):
        if obs_layout(e) != layout:
            raise RuntimeError(f"observation layouts differ: {songs[0]} {layout}, {s} {obs_layout(e)}")
    spec = envs[0].action_spec()
    lo = np.asarray(spec.minimum, dtype=np.float64)
    hi = np.asarray(spec.maximum, dtype=np.float64)
    d_o = sum(n for _, n in layout)
    A = ACTION_DIM
    hid = [args.hidden] * args.depth

    class Actor(nn.Module):
        def __init__(self):
            super().__init__()
            self.trunk = mlp([d_o] + hid + [2 * A])

        def dist(self, obs):
            mu, log_std = self.trunk(obs).chunk(2, dim=-1)
            return mu, torch.clamp(log_std, -5.0, 2.0)

        def forward(self, observation):  # the exported deterministic action
            return torch.tanh(self.dist(observation)[0])

    class Critic(nn.Module):
        def __init__(self):
            super().__init__()
            self.q = nn.ModuleList(mlp([d_o + A] + hid + [1]) for _ in range(2))

        def forward(self, obs, a):
            x = torch.cat([obs, a], dim=-1)
            return [q(x).squeeze(-1) for q in self.q]

    actor, critic = Actor().to(device), Critic().to(device)
    target = Critic().to(device)
    target.load_state_dict(critic.state_dict())
    for p in target.parameters():
        p.requires_grad_(False)
    log_alpha = torch.tensor(np.log(args.init_temperature), dtype=torch.float32, device=device,
                             requires_grad=True)
    target_entropy = -A / 2 if args.target_entropy is None else args.target_entropy
    opt_a = torch.optim.Adam(actor.parameters(), lr=args.lr)
    opt_c = torch.optim.Adam(critic.parameters(), lr=args.lr)
    opt_t = torch.optim.Adam([log_alpha], lr=args.lr)

    cap = min(args.steps, args.buffer)
    buf_o = torch.zeros((cap, d_o), dtype=torch.float32, device=device)
    buf_a = torch.zeros((cap, A), dtype=torch.float32, device=device)
    buf_r = torch.zeros(cap, dtype=torch.float32, device=device)
    buf_d = torch.zeros(cap, dtype=torch.float32, device=device)
    buf_o2 = torch.zeros((cap, d_o), dtype=torch.float32, device=device)
    n_buf = 0

    def sample_action(o, deterministic=False):
        with torch.no_grad():
            mu, log_std = actor.dist(torch.from_numpy(o).to(device).unsqueeze(0))
            if deterministic:
                return torch.tanh(mu)[0].cpu().numpy()
            return torch.tanh(mu + log_std.exp() * torch.randn_like(mu))[0].cpu().numpy()

    def log_prob(mu, log_std):
        eps = torch.randn_like(mu)
        u = mu + log_std.exp() * eps
        a = torch.tanh(u)
        lp = (-0.5 * eps**2 - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)
        lp = lp - (2 * (np.log(2.0) - u - F.softplus(-2 * u))).sum(-1)
        return a, lp

    def update():
        idx = torch.randint(0, n_buf, (min(args.batch, n_buf),), device=device)
        o, a, r, d, o2 = buf_o[idx], buf_a[idx], buf_r[idx], buf_d[idx], buf_o2[idx]
        alpha = log_alpha.exp().detach()
        with torch.no_grad():
            a2, lp2 = log_prob(*actor.dist(o2))
            q_next = torch.min(*target(o2, a2)) - alpha * lp2
            y = r + args.discount * d * q_next
        q1, q2 = critic(o, a)
        loss_c = F.mse_loss(q1, y) + F.mse_loss(q2, y)
        opt_c.zero_grad(set_to_none=True)
        loss_c.backward()
        opt_c.step()
        a_new, lp = log_prob(*actor.dist(o))
        loss_a = (alpha * lp - torch.min(*critic(o, a_new))).mean()
        opt_a.zero_grad(set_to_none=True)
        loss_a.backward()
        opt_a.step()
        loss_t = -(log_alpha * (lp.detach() + target_entropy)).mean()
        opt_t.zero_grad(set_to_none=True)
        loss_t.backward()
        opt_t.step()
        with torch.no_grad():
            for p, pt in zip(critic.parameters(), target.parameters()):
                pt.mul_(1 - args.tau).add_(args.tau * p)
        return float(loss_c), float(loss_a), float(alpha)

    episodes = []
    ep_i, ep_ret, ep_len = 0, 0.0, 0
    env = envs[0]
    env.random_state.seed(args.seed)
    ts = env.reset()
    o = flatten(ts.observation, layout)
    last_losses = None
    for step in range(args.steps):
        if step < args.warmstart:
            a = rng.uniform(-1.0, 1.0, A).astype(np.float32)
        else:
            a = sample_action(o).astype(np.float32)
        ts = env.step(to_spec(a, lo, hi))
        o2 = flatten(ts.observation, layout)
        r = float(ts.reward or 0.0)
        ep_ret += r
        ep_len += 1
        cut = args.max_episode_steps is not None and ep_len >= args.max_episode_steps
        j = step % cap
        buf_o[j] = torch.from_numpy(o)
        buf_a[j] = torch.from_numpy(a)
        buf_r[j] = r
        # RoboPianist's own discount (1 at the song's end, 0 after a wrong-press termination);
        # a cut episode bootstraps
        buf_d[j] = 1.0 if (cut or ts.discount is None) else float(ts.discount)
        buf_o2[j] = torch.from_numpy(o2)
        n_buf = min(n_buf + 1, cap)
        o = o2
        if step >= args.warmstart and n_buf >= 2:
            for _ in range(args.updates_per_step):
                last_losses = update()
        if ts.last() or cut:
            episodes.append({"episode": ep_i, "song": songs[ep_i % len(songs)], "return": ep_ret,
                             "steps": ep_len, "at_step": step + 1})
            log(f"sac: episode {ep_i} ({songs[ep_i % len(songs)]}) return {ep_ret:.2f} "
                f"over {ep_len} steps, step {step + 1}/{args.steps}")
            ep_i += 1
            ep_ret, ep_len = 0.0, 0
            env = envs[ep_i % len(envs)]
            env.random_state.seed(args.seed + ep_i)
            ts = env.reset()
            o = flatten(ts.observation, layout)

    final = {}
    if not args.no_eval:
        actor.eval()
        for s, e in zip(songs, envs):
            e.random_state.seed(args.seed)
            t = e.reset()
            n = 0
            while not t.last():
                if args.max_episode_steps is not None and n >= args.max_episode_steps:
                    break
                t = e.step(to_spec(sample_action(flatten(t.observation, layout), True), lo, hi))
                n += 1
            final[s] = episode_metrics(e, t, n)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = export(actor, layout, out, f"sac-H{args.horizon}")
    record = {
        **record_head(args, "sac", songs, device),
        "steps": args.steps,
        "hyper": {k: getattr(args, k) for k in ("hidden", "depth", "lr", "batch", "discount",
                                                "tau", "init_temperature", "warmstart",
                                                "updates_per_step", "buffer",
                                                "max_episode_steps")},
        "target_entropy": target_entropy,
        "last_losses": None if last_losses is None else dict(zip(("critic", "actor", "alpha"),
                                                                 last_losses)),
        "episodes": episodes,
        "final": final,
        "obs_layout": layout,
        "actor": str(path),
        "wall_s": round(time.monotonic() - t_start, 1),
        "platform": platform.platform(),
    }
    write_json(out / "training.json", record)
    return record


# ---------------------------------------------------------------- eval


def evaluate(actor_path: Path, song: str, horizon=None, seed: int = 0, max_steps=None,
             part=None) -> dict:
    """The exported actor, in-process with onnxruntime, one episode of ``song``."""
    import onnx
    import onnxruntime as ort

    t0 = time.monotonic()
    if not actor_path.is_file():
        raise UsageError(f"--actor {actor_path}: no such file")
    model = onnx.load(str(actor_path))
    meta = {p.key: p.value for p in model.metadata_props}
    if meta.get("awm.graph") != "piano_actor" or "awm.obs_layout" not in meta:
        raise UsageError(f"--actor {actor_path}: not a piano_actor graph (awm.graph "
                         f"{meta.get('awm.graph')!r})")
    layout = json.loads(meta["awm.obs_layout"])
    h_graph = horizon_of(layout)
    if horizon is not None and horizon != h_graph:
        raise UsageError(f"--horizon {horizon}: {actor_path} reads {h_graph} lookahead rows "
                         f"(its awm.obs_layout goal has {(h_graph + 1) * ROW} values)")
    env = make_env(song, h_graph, seed, part)
    if obs_layout(env) != layout:
        raise UsageError(f"{actor_path}: awm.obs_layout {layout} differs from the environment's "
                         f"{obs_layout(env)}")
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(str(actor_path), so, providers=["CPUExecutionProvider"])
    spec = env.action_spec()
    lo = np.asarray(spec.minimum, dtype=np.float64)
    hi = np.asarray(spec.maximum, dtype=np.float64)
    env.random_state.seed(seed)
    ts = env.reset()
    steps = clipped = 0
    while not ts.last():
        if max_steps is not None and steps >= max_steps:
            break
        a = sess.run(["action"], {"observation": flatten(ts.observation, layout)[None]})[0][0]
        if not np.all(np.isfinite(a)):
            raise RuntimeError(f"{actor_path}: action at step {steps} is not finite")
        clipped += int(np.sum(np.abs(a) > 1.0))
        ts = env.step(to_spec(a, lo, hi))
        steps += 1
    r = {"actor": str(actor_path), "song": song, "part": part or "both", "horizon": h_graph,
         "seed": seed,
         "policy": meta.get("awm.model_config", "imported")}
    r.update(episode_metrics(env, ts, steps))
    r["clipped_values"] = clipped
    r["wall_s"] = round(time.monotonic() - t0, 2)
    return r


# ---------------------------------------------------------------- command line


def parse_args(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)

    im = sub.add_parser("imitate", help="behaviour cloning + DAgger from the scripted pianist")
    im.add_argument("--song", required=True, choices=["twinkle", "nocturne", "both"])
    im.add_argument("--horizon", type=int, default=10, help="lookahead rows H (default 10)")
    im.add_argument("--iterations", type=int, required=True,
                    help="DAgger iterations after the behaviour-cloning one")
    im.add_argument("--out", type=Path, required=True)
    im.add_argument("--seed", type=int, default=0)
    im.add_argument("--device", default="cpu")
    im.add_argument("--max-steps", type=int, default=None, help="episode prefix (smoke tests)")
    im.add_argument("--hidden", type=int, default=256)
    im.add_argument("--depth", type=int, default=2)
    im.add_argument("--updates", type=int, default=1500, help="gradient steps per iteration")
    im.add_argument("--batch", type=int, default=256)
    im.add_argument("--lr", type=float, default=1e-3)
    im.add_argument("--part", choices=["left", "right"], default=None,
                    help="the duet: imitate playing only this hand's part (default: the song)")
    im.add_argument("--teacher-samples", type=int, default=None,
                    help="the teacher's pose-search samples (default PolicyConfig's; fewer for "
                         "smoke tests only)")

    sc = sub.add_parser("sac", help="Soft Actor-Critic on RoboPianist's reward")
    sc.add_argument("--song", required=True, choices=["twinkle", "nocturne", "both"])
    sc.add_argument("--horizon", type=int, default=10)
    sc.add_argument("--device", required=True)
    sc.add_argument("--steps", type=int, required=True, help="environment steps")
    sc.add_argument("--out", type=Path, required=True)
    sc.add_argument("--seed", type=int, default=0)
    sc.add_argument("--hidden", type=int, default=256)
    sc.add_argument("--depth", type=int, default=3)
    sc.add_argument("--lr", type=float, default=3e-4)
    sc.add_argument("--batch", type=int, default=256)
    sc.add_argument("--discount", type=float, default=0.99)
    sc.add_argument("--tau", type=float, default=0.005)
    sc.add_argument("--init-temperature", type=float, default=1.0)
    sc.add_argument("--target-entropy", type=float, default=None, help="default -A/2")
    sc.add_argument("--warmstart", type=int, default=5000, help="random-action steps first")
    sc.add_argument("--updates-per-step", type=int, default=1)
    sc.add_argument("--buffer", type=int, default=1_000_000)
    sc.add_argument("--max-episode-steps", type=int, default=None,
                    help="cut episodes (and the final evaluation) at this many steps")
    sc.add_argument("--no-eval", action="store_true", help="skip the final whole-song evaluation")
    sc.add_argument("--part", choices=["left", "right"], default=None,
                    help="the duet: learn to play only this hand's part (default: the song)")

    ev = sub.add_parser("eval", help="run an exported actor in-process; RoboPianist's F1 as JSON")
    ev.add_argument("--actor", type=Path, required=True)
    ev.add_argument("--song", required=True, choices=["twinkle", "nocturne", "both"])
    ev.add_argument("--horizon", type=int, default=None, help="must match the graph's layout")
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--max-steps", type=int, default=None)
    ev.add_argument("--part", choices=["left", "right"], default=None,
                    help="the duet: play only this hand's part (default: the song)")
    args = ap.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    # Only the JSON goes to stdout: while the command runs, fd 1 points at stderr, so whatever
    # the simulator's libraries print (Python or C) cannot corrupt it (as eval_piano.py --json).
    sys.stdout.flush()
    out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    real_stdout, sys.stdout = sys.stdout, sys.stderr
    try:
        return _run(args, out)
    finally:
        out.flush()
        sys.stdout.flush()
        os.dup2(out.fileno(), 1)  # fd 1 back where it was (in-process callers, tests)
        out.close()
        sys.stdout = real_stdout


def _run(args, out) -> int:
    def emit(obj):
        out.write(json.dumps(obj) + "\n")
        out.flush()

    try:
        if args.cmd == "imitate":
            r = imitate(args)
            emit({"out": str(args.out), "final": r["final"], "wall_s": r["wall_s"]})
        elif args.cmd == "sac":
            r = sac(args)
            emit({"out": str(args.out), "final": r["final"], "wall_s": r["wall_s"]})
        else:
            for s in song_list(args.song):
                emit(evaluate(args.actor, s, args.horizon, args.seed, args.max_steps,
                              args.part))
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
