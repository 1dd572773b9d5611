"""A scripted two-hand pianist for RoboPianist (issue 7, step 2).

No trained SAC policy for RoboPianist is reachable here, so this module plays the songs with a
hand-written controller that reads what RoboPianist's own policy reads: the goal state (the piano
roll at the current step, observation field ``goal`` row 0) and the fingering vector (observation
field ``fingering``). Its action is RoboPianist's own: 45 values, 22 actuator targets per Shadow
Hand (right hand, then left; the last two of each hand are the forearm slides ``forearm_tx``,
lateral along the keyboard, and ``forearm_ty``) and the sustain pedal. It is *not* RoboPianist's
SAC agent, and the F1 numbers it produces measure this controller, not the paper's agent.

Geometry comes from the simulator at start-up, never from hard-coded tables:

* the centre (y) and top (z) of every key from the piano model's key geoms; on a white key the
  policy aims at the middle of the part its black neighbours leave free (``aim_y``), since the
  fingertips land in the black keys' zone;
* for each finger of each hand and each key colour, a *contact*, *press* (``press_depth`` below
  the key top), *ready* and *hover* pose on one vertical line, in actuator space, plus an *idle*
  pose (``idle_lift`` above the white tops), found by a seeded random search over that finger's
  joints with MuJoCo's forward kinematics (joints set, ``mj_kinematics``, fingertip site read,
  state restored);
* the slide's gain dy/dtx (measured by moving ``forearm_tx``), and each finger's real lateral
  offset ``lateral[f]`` (fingertip y at ``forearm_tx = 0``), measured by pressing a key in the
  simulator: the physics is stepped directly for ~0.5 s per finger and colour and then restored,
  so the task's clock and key state do not move (``sim_calibration``). Kinematics alone misses
  how the tendon-coupled distal joints bend under the key's force.

Control law, at every 50 ms control step t (one ``__call__`` per observation):

1. Key -> finger: the keys of goal row 0 sorted by pitch are paired with the active fingers of the
   fingering vector sorted by their place on the keyboard (left pinky ... left thumb, right thumb
   ... right pinky); where the counts differ (two notes on one finger), each key goes to the
   nearest active finger. Each pairing is remembered (key -> hand, finger) for the lookahead.
   The thumbs cannot reach the keys' height inside the keyboard with this arm (they land on the
   front edge), so by default (``thumb_to_index``) a thumb note is played by the index finger of
   that hand when the index is free. This departs from RoboPianist's fingering; its F1 does not
   look at fingers.
2. Forearm, lateral (``forearm_tx``): a hand with notes now targets the mean of
   ``(aim_y[key] - lateral[f]) / gain`` over its (key, finger) pairs, clipped to the joint range;
   a hand with no note holds its last target (no lookahead) or pre-positions (4.). The command is
   ``target + tx_boost * (target - position)`` (at most ``tx_boost_max`` past it), because the
   slide's own position servo is slow (~0.1-0.2 s). The position is the observation's
   ``joints_pos``.
3. Forearm, toward the piano (``forearm_ty``): ``slide_ty_black`` (3 cm back) while the hand's
   notes include a black key, else ``slide_ty`` (0): the fingertips then land on the black keys,
   or on the white keys in front of them. This slide is slower still (~0.1 m/s).
4. Fingers: an assigned finger takes its press pose for its key's colour, every other finger its
   idle pose. A finger presses only once both slides are within ``tx_tolerance`` /
   ``ty_tolerance`` of their targets (a finger pressed while the hand still slides would drag
   or hit the wrong key); until then it stays idle (ready, when only ``forearm_ty`` is off). A key that the roll repeats after
   its one-step gap is released in the gap step because the goal row then has it off.
5. Lookahead (``lookahead_steps = H > 0``): the rows t+1 ... t+H come from a pluggable
   ``FutureRoll`` provider (``future_roll(t) -> [H, 89]``, the goal-state layout: 88 keys and the
   pedal). The future has keys only, no fingers (as RoboPianist's goal state): each upcoming onset
   gets the (hand, finger) remembered for that key if it was played before, else the finger of
   either hand that reaches it with the least slide motion. A hand with no note now moves both
   slides to its next onset (pre-positioning); a hand whose notes all end before an onset within
   ``blend_steps`` steps already moves part way toward it; a finger whose onset is the next step
   is lowered to its ready pose just above the key. ``GroundTruthRoll`` gives the song's own
   future; the MIDI world model will plug in its generated roll later.
6. Sustain: the pedal of goal row 0.

With ``lookahead_steps = 0`` the policy reads only the current step's goal and fingering.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional, Protocol, Sequence, Tuple

import numpy as np

N_KEYS = 88
ROW = N_KEYS + 1  # 88 keys + sustain, RoboPianist's goal-state row
# Fingering vector order (RoboPianist): right thumb..pinky (0..4), left thumb..pinky (5..9).
# Keyboard order from low to high pitch when the hands do not cross:
_KEYBOARD_ORDER = (9, 8, 7, 6, 5, 0, 1, 2, 3, 4)
_FINGER_PREFIX = ("TH", "FF", "MF", "RF", "LF")


class FutureRoll(Protocol):
    """Where the lookahead comes from: the rows of steps t+1 … t+H."""

    def future_roll(self, t: int) -> np.ndarray:
        """[H, 89] float array; row i is step t+1+i (88 keys, then the pedal); zero past the end."""
        ...


class GroundTruthRoll:
    """The song's own future, built by RoboPianist's ``NoteTrajectory`` (as the goal state is)."""

    def __init__(self, notes: Sequence[Sequence[object]], sustains: Sequence[float], horizon: int):
        self.horizon = int(horizon)
        n = len(notes)
        self._roll = np.zeros((n + self.horizon + 1, ROW), dtype=np.float64)
        for t, step in enumerate(notes):
            for note in step:
                self._roll[t, note.key] = 1.0
            self._roll[t, N_KEYS] = float(sustains[t])

    @classmethod
    def from_env(cls, env, horizon: int) -> "GroundTruthRoll":
        from robopianist.music import midi_file

        task = env.task
        traj = midi_file.NoteTrajectory.from_midi(task.midi, task.control_timestep)
        traj.add_initial_buffer_time(task._initial_buffer_time)
        return cls(traj.notes, traj.sustains, horizon)

    def future_roll(self, t: int) -> np.ndarray:
        return self._roll[t + 1 : t + 1 + self.horizon].copy()


class NoFuture:
    """No lookahead: an empty horizon."""

    def future_roll(self, t: int) -> np.ndarray:
        return np.zeros((0, ROW))


@dataclass
class _Finger:
    act_names: Tuple[str, ...]  # actuator names (without the hand prefix) this finger owns
    press: Dict[bool, np.ndarray]  # is_black -> actuator targets
    hover: Dict[bool, np.ndarray]
    ready: Dict[bool, np.ndarray]
    idle: np.ndarray
    lateral: Dict[bool, float]  # fingertip y at forearm_tx = 0, press pose
    press_tip: Dict[bool, np.ndarray]  # fingertip position (kinematics) in the press pose


class _Hand:
    def __init__(self, side: str, hand, physics, piano_geom, rng, cfg) -> None:
        import mujoco

        self.side = side
        self.hand = hand
        prefix = "rh_" if side == "right" else "lh_"
        self.prefix = prefix
        acts = list(hand.actuators)
        self.act_names = [a.name for a in acts]
        self.act_index = {n: i for i, n in enumerate(self.act_names)}
        b = physics.bind(acts)
        self.lo = b.ctrlrange[:, 0].copy()
        self.hi = b.ctrlrange[:, 1].copy()
        self.tx_i = self.act_index["forearm_tx"]
        self.ty_i = self.act_index.get("forearm_ty")
        self.base = np.clip(np.zeros(len(acts)), self.lo, self.hi)
        joints = {j.name: j for j in hand.joints}
        model, data = physics.model.ptr, physics.data.ptr
        qpos_saved = physics.data.qpos.copy()
        sites = hand.fingertip_sites

        def tip(f: int) -> np.ndarray:
            mujoco.mj_kinematics(model, data)
            return physics.bind(sites[f]).xpos.copy()

        self.tx_qi = [j.name for j in hand.joints].index("forearm_tx")
        self.ty_qi = [j.name for j in hand.joints].index("forearm_ty")
        self.wrist_i = self.act_index[prefix + "A_WRJ1"]
        self.base[self.wrist_i] = cfg.wrist
        wrist_joint = joints[prefix + "WRJ1"]
        tx_joint = joints["forearm_tx"]
        tx0 = float(physics.bind(tx_joint).qpos[0])
        physics.bind(wrist_joint).qpos = cfg.wrist
        y_a = tip(1)[1]
        physics.bind(tx_joint).qpos = tx0 + 0.05
        y_b = tip(1)[1]
        self.gain = (y_b - y_a) / 0.05  # dy/dtx, +1 for both hands in 1.0.10
        physics.bind(tx_joint).qpos = 0.0
        physics.data.qpos[:] = qpos_saved
        physics.bind(tx_joint).qpos = 0.0
        physics.bind(wrist_joint).qpos = cfg.wrist

        white_top, black_top = piano_geom["white_top"], piano_geom["black_top"]
        x_target = {False: piano_geom["white_x"], True: piano_geom["black_x"]}
        z_top = {False: white_top, True: black_top}
        self.fingers: List[_Finger] = []
        for f, fp in enumerate(_FINGER_PREFIX):
            if fp == "TH":
                jn = ["THJ5", "THJ4", "THJ2", "THJ1"]
                an = ["A_THJ5", "A_THJ4", "A_THJ2", "A_THJ1"]
                coupled = None
            else:
                jn = [fp + "J3"]
                an = ["A_" + fp + "J3", "A_" + fp + "J0"]
                coupled = (fp + "J2", fp + "J1")
            an = tuple(prefix + a for a in an)
            if fp == "TH":
                # the thumb also uses the wrist and the slide toward the piano
                an = an + (prefix + "A_WRJ1", "forearm_ty")
            jobj = [joints[prefix + j] for j in jn]
            jr = np.array([physics.bind(j).range for j in jobj])
            n = cfg.n_samples
            samples = rng.uniform(jr[:, 0], jr[:, 1], size=(n, len(jobj)))
            if fp == "TH":
                wr = rng.uniform(cfg.wrist, cfg.thumb_wrist_max, size=n)
            if coupled is not None:
                c0 = rng.uniform(0.0, 1.6, size=n)  # tendon J0 = J1 + J2, split evenly
                cj = [joints[prefix + c] for c in coupled]
            tips = np.zeros((n, 3))
            for s in range(n):
                for j, v in zip(jobj, samples[s]):
                    physics.bind(j).qpos = v
                if coupled is not None:
                    for j in cj:
                        physics.bind(j).qpos = c0[s] / 2
                if fp == "TH":
                    physics.bind(wrist_joint).qpos = wr[s]
                tips[s] = tip(f)
            physics.data.qpos[:] = qpos_saved
            physics.bind(tx_joint).qpos = 0.0
            physics.bind(wrist_joint).qpos = cfg.wrist
            for j in jobj:
                physics.bind(j).qpos = 0.0
            rest = tip(f)
            physics.data.qpos[:] = qpos_saved
            physics.bind(tx_joint).qpos = 0.0
            physics.bind(wrist_joint).qpos = cfg.wrist
            acts_v = samples if coupled is None else np.column_stack([samples, c0])
            if fp == "TH":
                ty = rng.uniform(0.0, self.hi[self.ty_i], size=n)
                tips[:, 0] -= ty  # forearm_ty moves every fingertip by -ty along x
                acts_v = np.column_stack([acts_v, wr, ty])

            def pick(x, y, z, wy=1.0, near=None, wx=1.0):
                cost = ((tips[:, 2] - z) / 0.002) ** 2 + wx * ((tips[:, 0] - x) / 0.01) ** 2
                cost += wy * ((tips[:, 1] - y) / 0.005) ** 2
                # prefer small joint angles, and poses near `near` (fast transitions)
                cost += 0.05 * np.sum(acts_v**2, axis=1)
                if near is not None:
                    cost += cfg.near_weight * np.sum((acts_v - near) ** 2, axis=1)
                s = int(np.argmin(cost))
                return acts_v[s].copy(), tips[s].copy()

            press, hover, ready, lateral, front = {}, {}, {}, {}, {}
            for black in (False, True):
                # contact pose: the pad just touches the key at the target x; the press,
                # ready and hover poses stay on that vertical line (a vertical stroke)
                xt = x_target[black] + (cfg.thumb_x_offset if fp == "TH" else 0.0)
                c, ct = pick(xt, rest[1], z_top[black] + cfg.pad_radius)
                depth = cfg.press_depth_black if black else cfg.press_depth
                p, pt = pick(ct[0], ct[1], z_top[black] - depth, wy=4.0, near=c, wx=6.0)
                h, _ = pick(ct[0], ct[1], z_top[black] + cfg.hover_height, wy=4.0, near=c, wx=6.0)
                r, _ = pick(ct[0], ct[1], z_top[black] + cfg.ready_height, wy=4.0, near=c, wx=6.0)
                press[black], hover[black], ready[black] = p, h, r
                lateral[black] = float(ct[1])
                front[black] = ct
            pt = front[False]
            idle, _ = pick(pt[0], pt[1], white_top + cfg.idle_lift, wy=4.0, near=press[False])
            self.fingers.append(_Finger(an, press, hover, ready, idle, lateral, front))
        physics.data.qpos[:] = qpos_saved
        mujoco.mj_kinematics(model, data)

    def required_tx(self, key: int, finger: int, key_y: np.ndarray, black: np.ndarray) -> float:
        """The slide position that puts `finger` (press pose) over `key` (y aim point)."""
        return (key_y[key] - self.fingers[finger].lateral[bool(black[key])]) / self.gain

    def clip_tx(self, tx: float) -> float:
        return float(np.clip(tx, self.lo[self.tx_i], self.hi[self.tx_i]))

    def set_finger(self, action: np.ndarray, f: int, values: np.ndarray) -> None:
        for name, v in zip(self.fingers[f].act_names, values):
            i = self.act_index[name]
            action[i] = v


@dataclass
class PolicyConfig:
    n_samples: int = 3000
    wrist: float = 0.0  # WRJ1 flexion held throughout: brings the fingers near the keys (rad)
    tx_tolerance: float = 0.008  # a finger presses only once its forearm is this close (m)
    ty_tolerance: float = 0.006  # likewise for the slide toward the piano (m)
    tx_boost: float = 1.0  # slide command = target + boost * (target - position)
    tx_boost_max: float = 0.04  # at most this far past the target (m)
    pad_radius: float = 0.008  # fingertip site above the pad surface (m)
    press_depth: float = 0.012  # fingertip site below the key top in the press pose (m)
    press_depth_black: float = 0.02
    hover_height: float = 0.028  # fingertip site above the key top, hover pose (m)
    ready_height: float = 0.014  # above the key top, the pose for an onset next step (m)
    idle_lift: float = 0.03  # above the white-key top, fingers with nothing to do (m)
    blend_steps: int = 2  # a hand whose notes end moves toward an onset this many steps ahead
    white_x: float = 0.6  # white keys are aimed at this fraction from the black keys' front to the white front
    near_weight: float = 0.3  # joint-space pull of the stroke poses toward the contact pose
    sim_calibration: bool = True  # measure the lateral offsets by pressing keys in the sim
    thumb_wrist_max: float = 0.0  # the thumb may bend the wrist this far (rad)
    thumb_x_offset: float = -0.03  # the thumb lands ~3 cm in front of its kinematic aim
    slide_ty: float = 0.0  # forearm_ty for white keys (m); +ty moves the fingertips away from the player
    slide_ty_black: float = 0.03  # forearm_ty while the hand's notes include a black key (m)
    thumb_to_index: bool = True  # the thumb cannot press reliably: its notes go to the index
    seed: int = 0


class ScriptedPianist:
    """The scripted policy. ``policy(timestep) -> action`` once per control step.

    ``env`` is a RoboPianist ``composer.Environment`` from ``robopianist.suite.load`` (already
    reset once, or not: geometry is read from ``env.physics``). ``lookahead_steps`` is the
    horizon H; ``future`` gives the rows t+1 … t+H (default: ground truth from the song when
    H > 0).
    """

    def __init__(
        self,
        env,
        lookahead_steps: int,
        future: Optional[FutureRoll] = None,
        config: Optional[PolicyConfig] = None,
    ) -> None:
        self.env = env
        self.task = env.task
        self.cfg = config or PolicyConfig()
        self.H = int(lookahead_steps)
        if self.H < 0:
            raise ValueError(f"lookahead_steps must be >= 0, got {lookahead_steps}")
        if future is None:
            future = GroundTruthRoll.from_env(env, self.H) if self.H > 0 else NoFuture()
        self.future = future
        physics = env.physics
        piano = self.task.piano
        geoms = [k.geom[0] for k in piano.keys]
        pos = np.array([physics.bind(g).xpos for g in geoms])
        size = np.array([physics.bind(g).size for g in geoms])
        self.key_y = pos[:, 1].copy()
        self.black = np.array([piano.is_key_black(k) for k in range(N_KEYS)])
        top = pos[:, 2] + size[:, 2]
        # Front of the black keys: white keys are pressed in front of it.
        black_front = float(np.max(pos[self.black, 0] + size[self.black, 0]))
        white_front = float(np.max(pos[~self.black, 0] + size[~self.black, 0]))
        cfg_white_x = self.cfg.white_x
        geom = {
            "white_top": float(np.median(top[~self.black])),
            "black_top": float(np.median(top[self.black])),
            "white_x": black_front + cfg_white_x * (white_front - black_front),
            "black_x": float(np.median(pos[self.black, 0])) + 0.3 * float(np.median(size[self.black, 0])),
        }
        self.geom = geom
        rng = np.random.default_rng(self.cfg.seed)
        self.hands = [
            _Hand("right", self.task.right_hand, physics, geom, rng, self.cfg),
            _Hand("left", self.task.left_hand, physics, geom, rng, self.cfg),
        ]
        # Where to aim on a white key: the middle of the part not covered by its black
        # neighbours (the fingertips land in the black keys' zone, see the sim calibration).
        half = size[:, 1]
        self.aim_y = self.key_y.copy()
        for k in np.flatnonzero(~self.black):
            lo, hi = self.key_y[k] - half[k], self.key_y[k] + half[k]
            if k > 0 and self.black[k - 1]:
                lo = max(lo, self.key_y[k - 1] + half[k - 1])
            if k + 1 < N_KEYS and self.black[k + 1]:
                hi = min(hi, self.key_y[k + 1] - half[k + 1])
            self.aim_y[k] = 0.5 * (lo + hi)
        spec = env.action_spec()
        self.spec_lo = spec.minimum.astype(np.float64)
        self.spec_hi = spec.maximum.astype(np.float64)
        self.n_act = [len(h.act_names) for h in self.hands]
        if self.cfg.sim_calibration:
            self._sim_calibrate()
        self.reset()

    def _sim_calibrate(self) -> None:
        """Measures each finger's real lateral offset by pressing a key in the simulator.

        The physics is stepped directly (not the environment, so the task's clock and key
        state do not move) and restored afterwards. Kinematics alone misses where the finger
        is stopped by the key and how the coupled distal joints share the tendon.
        """
        physics = self.env.physics
        state = physics.get_state().copy()
        ctrl = physics.data.ctrl.copy()
        time0 = physics.data.time
        nsub = int(round(self.task.control_timestep / self.task.physics_timestep))
        self.sim_tips = {}
        for hi, h in enumerate(self.hands):
            for f in range(5):
                for black in (False, True):
                    fg = h.fingers[f]
                    cands = [k for k in range(N_KEYS) if self.black[k] == black]
                    k = min(cands, key=lambda k: abs(h.required_tx(k, f, self.aim_y, self.black)))
                    tx = h.clip_tx(h.required_tx(k, f, self.aim_y, self.black))
                    physics.set_state(state)
                    physics.forward()
                    for phase, pose in (("hover", fg.hover[black]), ("press", fg.press[black])):
                        for other in self.hands:
                            a = other.base.copy()
                            for g in range(5):
                                other.set_finger(a, g, other.fingers[g].idle)
                            if other is h:
                                a[h.tx_i] = tx
                                h.set_finger(a, f, pose)
                                if f != 0:
                                    a[h.ty_i] = self.cfg.slide_ty_black if black else self.cfg.slide_ty
                            physics.bind(other.hand.actuators).ctrl = np.clip(a, other.lo, other.hi)
                        physics.step(nsub * (8 if phase == "hover" else 3))
                    tip = physics.bind(h.hand.fingertip_sites[f]).xpos.copy()
                    q = float(physics.bind(h.hand.joints[h.tx_qi]).qpos[0])
                    fg.lateral[black] = float(tip[1] - h.gain * q)
                    self.sim_tips[(hi, f, black)] = tip
        physics.set_state(state)
        physics.data.ctrl[:] = ctrl
        physics.data.time = time0
        physics.forward()

    # ------------------------------------------------------------------ state

    def reset(self) -> None:
        self.t = 0
        self.memory: Dict[int, Tuple[int, int]] = {}  # key -> (hand 0 right / 1 left, finger)
        physics = self.env.physics
        self.tx_target = []
        for h in self.hands:
            j = [j for j in h.hand.joints if j.name == "forearm_tx"][0]
            self.tx_target.append(float(physics.bind(j).qpos[0]))
        self.ty_black = [False, False]

    # --------------------------------------------------------------- helpers

    def _assign(self, keys: np.ndarray, fingering: np.ndarray) -> List[Tuple[int, int, int]]:
        """Pairs the current keys with the active fingers: [(key, hand, finger)]."""
        keys = sorted(int(k) for k in keys)
        active = [f for f in _KEYBOARD_ORDER if fingering[f] > 0.5]
        out = []
        if not keys:
            return out
        if not active:
            return [self._guess(k) for k in keys]
        if len(active) == len(keys):
            pairs = list(zip(keys, active))
        else:
            pairs = []
            for k in keys:
                best = min(active, key=lambda f: abs(self._finger_y(f) - self.key_y[k]))
                pairs.append((k, best))
        for k, f in pairs:
            hand, finger = (0, f) if f < 5 else (1, f - 5)
            out.append((k, hand, finger))
        return out

    def _finger_y(self, f: int) -> float:
        hand, finger = (0, f) if f < 5 else (1, f - 5)
        h = self.hands[hand]
        return h.fingers[finger].lateral[False] + h.gain * self.tx_target[hand]

    def _guess(self, key: int) -> Tuple[int, int, int]:
        if key in self.memory:
            hand, finger = self.memory[key]
            return key, hand, finger
        best = None
        for hi, h in enumerate(self.hands):
            for f in range(1 if self.cfg.thumb_to_index else 0, 5):
                tx = h.required_tx(key, f, self.aim_y, self.black)
                if h.clip_tx(tx) != tx:
                    continue
                cost = abs(tx - self.tx_target[hi])
                if best is None or cost < best[0]:
                    best = (cost, hi, f)
        if best is None:
            return key, (0 if self.key_y[key] > 0 else 1), 2
        return key, best[1], best[2]

    # ------------------------------------------------------------------ step

    def __call__(self, timestep) -> np.ndarray:
        obs = timestep.observation
        goal = np.asarray(obs["goal"], dtype=np.float64).reshape(-1, ROW)
        fingering = np.asarray(obs.get("fingering", np.zeros(10)), dtype=np.float64)
        row0 = goal[0]
        keys_now = np.flatnonzero(row0[:N_KEYS] > 0.5)
        now = self._assign(keys_now, fingering)
        for k, hand, finger in now:
            if self.cfg.thumb_to_index and finger == 0:
                finger = 1
            self.memory[k] = (hand, finger)

        future = self.future.future_roll(self.t) if self.H > 0 else np.zeros((0, ROW))
        future = future[: self.H]
        # Upcoming onsets per hand: (steps ahead, key, finger)
        upcoming: List[List[Tuple[int, int, int]]] = [[], []]
        prev = row0[:N_KEYS] > 0.5
        for i, row in enumerate(future):
            on = row[:N_KEYS] > 0.5
            onset = np.flatnonzero(on & ~prev)
            for k in onset:
                _, hand, finger = self._guess(int(k))
                upcoming[hand].append((i + 1, int(k), finger))
            prev = on

        q_tx, q_ty = [], []
        for h in self.hands:
            jp = obs.get(f"{h.prefix}shadow_hand/joints_pos")
            if jp is None:
                jp = self.env.physics.bind(h.hand.joints).qpos
            q_tx.append(float(np.asarray(jp)[h.tx_qi]))
            q_ty.append(float(np.asarray(jp)[h.ty_qi]))
        self.q_tx = q_tx
        action = np.zeros(sum(self.n_act) + 1)
        offset = 0
        for hi, h in enumerate(self.hands):
            a = h.base.copy()
            mine = [(k, f) for k, hand, f in now if hand == hi]
            nxt_keys = []
            if self.cfg.thumb_to_index:
                used = {f for _, f in mine}
                mine = [(k, 1 if (f == 0 and 1 not in used) else f) for k, f in mine]
            pressing = {}
            if mine:
                tx = np.mean([h.required_tx(k, f, self.aim_y, self.black) for k, f in mine])
                for k, f in mine:
                    pressing[f] = k
            else:
                tx = self.tx_target[hi]
            if upcoming[hi]:
                first = min(s for s, _, _ in upcoming[hi])
                nxt = [(k, f) for s, k, f in upcoming[hi] if s == first]
                nxt_keys = [k for k, _ in nxt]
                tx_next = np.mean([h.required_tx(k, f, self.aim_y, self.black) for k, f in nxt])
                if not mine:
                    tx = tx_next
                else:
                    # Are all current keys of this hand released before that onset?
                    still = future[first - 1, [k for k, _ in mine]] > 0.5 if first >= 1 else []
                    if first <= self.cfg.blend_steps and not np.any(still):
                        w = 0.5 if first > 1 else 0.75
                        tx = (1 - w) * tx + w * tx_next
            tx = h.clip_tx(tx)
            self.tx_target[hi] = tx
            err = tx - q_tx[hi]
            boost = np.clip(self.cfg.tx_boost * err, -self.cfg.tx_boost_max, self.cfg.tx_boost_max)
            a[h.tx_i] = h.clip_tx(tx + boost)
            pressing_all = dict(pressing)
            if abs(err) > self.cfg.tx_tolerance:
                pressing = {}  # still travelling: keep the fingers up
            ready = {}
            for s, k, f in upcoming[hi]:
                if s == 1 and f not in pressing:
                    ready[f] = k
            for f in range(5):  # thumb first: its pose also sets forearm_ty
                if f in pressing:
                    h.set_finger(a, f, h.fingers[f].press[bool(self.black[pressing[f]])])
                elif f in ready:
                    h.set_finger(a, f, h.fingers[f].ready[bool(self.black[ready[f]])])
                else:
                    h.set_finger(a, f, h.fingers[f].idle)
            thumb_alone = set(pressing) | set(ready) == {0}
            if not thumb_alone:
                # only a thumb pressing alone may bend the wrist and move the slide; otherwise
                # the slide goes back (toward the piano) for black keys: those of the notes
                # now, else (lookahead) those of the next onset, else it holds
                if pressing_all:
                    blk = any(self.black[k] for k in pressing_all.values())
                elif nxt_keys:
                    blk = any(self.black[k] for k in nxt_keys)
                else:
                    blk = self.ty_black[hi]
                self.ty_black[hi] = blk
                a[h.ty_i] = self.cfg.slide_ty_black if blk else self.cfg.slide_ty
                a[h.wrist_i] = self.cfg.wrist
            if pressing and abs(a[h.ty_i] - q_ty[hi]) > self.cfg.ty_tolerance:
                # the slide toward the piano is still moving: hover, do not drag a pressed key
                for f, k in pressing.items():
                    h.set_finger(a, f, h.fingers[f].ready[bool(self.black[k])])
                    if f == 0:
                        a[h.ty_i] = h.fingers[0].ready[bool(self.black[k])][-1]
            elif a[h.wrist_i] > self.cfg.wrist + 0.05:
                for f in range(1, 5):  # the thumb bends the wrist: lift the others clear
                    lift = h.fingers[f].idle.copy()
                    lift[0] = h.lo[h.act_index[h.fingers[f].act_names[0]]]
                    lift[1] = 0.0
                    h.set_finger(a, f, lift)
            action[offset : offset + len(a)] = a
            offset += len(a)
        action[-1] = row0[N_KEYS]
        self.t += 1
        return np.clip(action, self.spec_lo, self.spec_hi)
