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
  how the tendon-coupled distal joints bend under the key's force. The same presses pick the
  pose a finger waits in before its press (``calibrate_ready``): of the ready, hover and idle
  poses, the one from which the key, and only it, goes down soonest;
* each forearm slide's servo (``_Slide``): its moving mass from one physics step's response, its
  gain and damping from the model, composed into a linear model over one control step.

Control law, at every 50 ms control step t (one ``__call__`` per observation):

1. Key -> hand: the keys of goal row 0 sorted by pitch are paired with the active fingers of the
   fingering vector sorted by their place on the keyboard (left pinky ... right pinky); where the
   counts differ, each key goes to the nearest active finger. The hand is the fingering's; a key
   in the lookahead goes to the hand that played it last, else to the nearer one.
2. Key -> finger, and where the forearm goes (``_options``, ``_plan``): only the index to little
   fingers press; the thumbs reach the keys only at the keyboard's front edge with this arm and
   do not press in the simulator. A hand's *option* pairs some of its keys with its fingers in
   keyboard order, each key within ``fit_tolerance`` (``fit_tolerance_black``) of the slide
   position it needs, ``(aim_y[key] - lateral[f]) / gain``; the option's slide interval plays
   them all. Keys no position plays together are left out (a span wider than the hand). A held
   key keeps its finger.
   - Without lookahead: the option with the most keys, held keys kept; ties go to the fingers
     assigned before, then to no slide motion, then to the fingering vector's own finger (a
     thumb's note counted as the index's).
   - With lookahead (``lookahead_steps = H > 0``): the hand's *events* are now and its next
     onsets in the lookahead (``plan_events`` in all), and a plan picks one option per event.
     A plan is worth the key-steps it sounds up to the horizon, each step weighed by one over
     its number of notes (F1 is a mean over steps); a key pressed anew counts from when the
     slide can be there (``_travel_steps`` of the distance, less the steps the hand is free
     before the onset). The best plan's option now is played, a held key dropped when that is
     worth more; where one position also plays the next event's option, the forearm goes there
     now (pre-positioning), and a hand with nothing to play goes to its next event's position.
3. Forearm, lateral (``forearm_tx``): the target is the option's interval, held where it already
   is inside it, else its centre. The command comes from ``_Slide.command``: the fewest-step
   plan that brings the slide to rest at the target, the command at most ``slide_dmax`` past the
   target; within ``slide_soft`` of the target, target plus error. The slide's velocity is
   inferred from successive positions (``joints_pos``) with the same model.
4. Forearm, toward the piano (``forearm_ty``): ``slide_ty_black`` (3 cm back) while the hand's
   keys include a black key, else ``slide_ty``; with lookahead, a hand with nothing to play
   takes that of its next event. The same planner drives it.
5. Fingers: a finger presses its key once the slide is within ``tx_tolerance``
   (``tx_tolerance_black``) of the key's position and will be at the next step, starting only
   below ``press_max_speed``, and once ``forearm_ty`` is within ``ty_tolerance``; a finger whose
   press is due at the next step (its key now, the slide arriving; with lookahead, its planned
   key at the next onset) waits in its ready pose; every other finger is idle. A key that the
   roll repeats after its one-step gap is released in the gap step because the goal row then
   has it off.
6. The wrist's sideways joint (WRJ2) and the fingers' spread joints (J4) are commanded past their
   zero pose by their measured deviation (``lateral_hold``): a finger pressing near a key's edge
   otherwise pushes the hand sideways off the key.
7. Sustain: the pedal of goal row 0.

The lookahead rows t+1 ... t+H come from a pluggable ``FutureRoll`` provider
(``future_roll(t) -> [H, 89]``, the goal-state layout: 88 keys and the pedal); they have keys
only, no fingers, as RoboPianist's goal state. ``GroundTruthRoll`` gives the song's own future;
the daemon sends the MIDI world model's rows through the same interface. With
``lookahead_steps = 0`` the policy reads only the current step's goal, fingering and joint
positions.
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
        # sideways joints held against the keys' push: (actuator index, joint index)
        jnames = [j.name for j in hand.joints]
        self.lateral_joints = [
            (self.act_index[prefix + "A_" + n], jnames.index(prefix + n))
            for n in ("WRJ2", "FFJ4", "MFJ4", "RFJ4", "LFJ4")
        ]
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

    @property
    def finger_order(self) -> List[int]:
        """The fingers that press (index to little finger; the thumbs cannot reach inside the
        keyboard with this arm), sorted by their place along the keyboard."""
        return sorted(range(1, 5), key=lambda f: self.fingers[f].lateral[False])

    def required_tx(self, key: int, finger: int, key_y: np.ndarray, black: np.ndarray) -> float:
        """The slide position that puts `finger` (press pose) over `key` (y aim point)."""
        return (key_y[key] - self.fingers[finger].lateral[bool(black[key])]) / self.gain

    def clip_tx(self, tx: float) -> float:
        return float(np.clip(tx, self.lo[self.tx_i], self.hi[self.tx_i]))

    def set_finger(self, action: np.ndarray, f: int, values: np.ndarray) -> None:
        for name, v in zip(self.fingers[f].act_names, values):
            i = self.act_index[name]
            action[i] = v


def servo_model(mass: float, damping: float, kp: float, dt: float, nsub: int):
    """A position servo on a mass with damping, discretised (semi-implicit Euler, step ``dt``) and
    composed over ``nsub`` physics steps: the control step's ``x' = A x + B u`` for the state
    (position, velocity) and the commanded position ``u``."""
    den = mass + dt * damping
    ad = np.array([[1 - dt * dt * kp / den, dt * mass / den], [-dt * kp / den, mass / den]])
    bd = np.array([dt * dt * kp / den, dt * kp / den])
    A, B = np.eye(2), np.zeros(2)
    for _ in range(nsub):
        A, B = ad @ A, ad @ B + bd
    return A, B


class _Slide:
    """A forearm slide's position servo over one control step, as a linear model measured at
    start-up: s' = A s + B u, s = (position, velocity), u = the actuator's target (held for the
    step). ``command`` gives the target that brings the slide to rest at a goal in the fewest
    steps, with the target at most ``dmax`` past the goal; ``observe`` infers the velocity from
    two positions (the command actually applied is not observed)."""

    def __init__(self, A: np.ndarray, B: np.ndarray, lo: float, hi: float, dmax: float, nmax: int):
        self.A, self.B = A, B
        self.lo, self.hi = float(lo), float(hi)
        self.dmax = float(dmax)
        self.soft, self.soft_gain = 0.0, 1.0
        self.plans = []
        for n in range(2, nmax + 1):
            an = np.linalg.matrix_power(A, n)
            g = np.column_stack([np.linalg.matrix_power(A, n - 1 - i) @ B for i in range(n)])
            self.plans.append((n, an, np.linalg.pinv(g), g.sum(axis=1)))

    def command(self, x: float, v: float, goal: float) -> Tuple[float, int]:
        if abs(goal - x) <= self.soft and abs(v) <= self.soft / 0.05:
            # near the goal: the servo's own approach, pushed by the error (a deadbeat command
            # would ring against the model's error while a finger holds a key)
            u = goal + self.soft_gain * (goal - x)
            return float(np.clip(u, self.lo, self.hi)), 1
        s = np.array([x, v])
        for n, an, gp, g1 in self.plans:
            d = gp @ (np.array([goal, 0.0]) - an @ s - g1 * goal)
            if np.max(np.abs(d)) <= self.dmax:
                break
        u = goal + float(np.clip(d[0], -self.dmax, self.dmax))
        return float(np.clip(u, self.lo, self.hi)), n

    def predict(self, x: float, v: float, u: float) -> float:
        return float(self.A[0, 0] * x + self.A[0, 1] * v + self.B[0] * u)

    def observe(self, x_prev: float, v_prev: float, x: float) -> float:
        u = (x - self.A[0, 0] * x_prev - self.A[0, 1] * v_prev) / self.B[0]
        return float(self.A[1, 0] * x_prev + self.A[1, 1] * v_prev + self.B[1] * u)


@dataclass
class PolicyConfig:
    n_samples: int = 3000
    wrist: float = 0.0  # WRJ1 flexion held throughout: brings the fingers near the keys (rad)
    tx_tolerance: float = 0.008  # a finger presses only once its forearm is this close (m)
    tx_tolerance_black: float = 0.005  # the same for a black key
    ty_tolerance: float = 0.006  # likewise for the slide toward the piano (m)
    fit_tolerance: float = 0.007  # one forearm position plays notes this far (m) from their own
    fit_tolerance_black: float = 0.004  # the same for a black key (narrower)
    lateral_hold: float = 1.0  # gain against the sideways push on the wrist and finger spread
    press_max_speed: float = 0.2  # a press starts only while the slide is this slow (m/s), and
    # where the slide will still be in reach at the next step
    slide_dmax: float = 0.3  # a slide's command goes at most this far past its goal (m)
    slide_nmax: int = 12  # the slide planner's longest plan (steps)
    slide_soft: float = 0.005  # within this of its goal (m), the slide's command is goal + error
    plan_events: int = 3  # the fingering plan looks this many events ahead (now included)
    pad_radius: float = 0.008  # fingertip site above the pad surface (m)
    press_depth: float = 0.012  # fingertip site below the key top in the press pose (m)
    press_depth_black: float = 0.02
    hover_height: float = 0.028  # fingertip site above the key top, hover pose (m)
    ready_height: float = 0.014  # above the key top, the pose for an onset next step (m)
    idle_lift: float = 0.03  # above the white-key top, fingers with nothing to do (m)
    white_x: float = 0.6  # white keys are aimed at this fraction from the black keys' front to the white front
    near_weight: float = 0.3  # joint-space pull of the stroke poses toward the contact pose
    sim_calibration: bool = True  # measure the lateral offsets by pressing keys in the sim
    calibrate_ready: bool = True  # the waiting pose before a press: whichever presses soonest
    thumb_wrist_max: float = 0.0  # the thumb may bend the wrist this far (rad)
    thumb_x_offset: float = -0.03  # the thumb lands ~3 cm in front of its kinematic aim
    slide_ty: float = 0.01  # forearm_ty for white keys (m); +ty moves the fingertips away from the player
    slide_ty_black: float = 0.03  # forearm_ty while the hand's notes include a black key (m)
    # The hands that play (the duet's robot plays one hand's part: the other hand's fingers
    # never appear in the fingering vector, so no lookahead key may be guessed onto it).
    hands: Tuple[str, ...] = ("right", "left")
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
        self._identify_slides()
        self.reset()

    def _sim_calibrate(self) -> None:
        """Measures each finger's real lateral offset by pressing a key in the simulator, then
        which pose to wait in before a press.

        The physics is stepped directly (not the environment, so the task's clock and key
        state do not move) and restored afterwards. Kinematics alone misses where the finger
        is stopped by the key and how the coupled distal joints share the tendon. The waiting
        pose (``ready``) is, of the ready, hover and idle poses, the one from which the press
        activates the key, and only that key, in the fewest control steps: on a black key the
        low ready pose can catch the key's front and never press it.
        """
        physics = self.env.physics
        state = physics.get_state().copy()
        ctrl = physics.data.ctrl.copy()
        time0 = physics.data.time
        nsub = int(round(self.task.control_timestep / self.task.physics_timestep))
        piano_joints = physics.bind(self.task.piano.joints)
        key_range = piano_joints.range.copy()

        def run(h, f, black, tx, poses):
            """Holds each (pose, control steps) in turn; returns the fingertip and slide
            position at the end of each, and the keys active after each step of the last."""
            physics.set_state(state)
            physics.forward()
            ends, active = [], []
            for n, (pose, steps) in enumerate(poses):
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
                for _ in range(steps):
                    physics.step(nsub)
                    if n == len(poses) - 1:
                        qk = np.clip(piano_joints.qpos, key_range[:, 0], key_range[:, 1])
                        active.append(np.abs(qk - key_range[:, 1]) <= 0.00872665)  # RoboPianist's
                q = float(physics.bind(h.hand.joints[h.tx_qi]).qpos[0])
                ends.append((physics.bind(h.hand.fingertip_sites[f]).xpos.copy(), q))
            return ends, active

        self.sim_tips = {}
        self.ready_from = {}
        for hi, h in enumerate(self.hands):
            for f in range(5):
                for black in (False, True):
                    fg = h.fingers[f]
                    cands = [k for k in range(N_KEYS) if self.black[k] == black]
                    k = min(cands, key=lambda k: abs(h.required_tx(k, f, self.aim_y, self.black)))
                    tx = h.clip_tx(h.required_tx(k, f, self.aim_y, self.black))
                    ends, _ = run(h, f, black, tx, [(fg.hover[black], 8), (fg.press[black], 3)])
                    tip, q = ends[-1]
                    fg.lateral[black] = float(tip[1] - h.gain * q)
                    self.sim_tips[(hi, f, black)] = tip
                    if f == 0 or not self.cfg.calibrate_ready:
                        continue
                    tx = h.clip_tx(h.required_tx(k, f, self.aim_y, self.black))
                    best = None
                    waits = (("ready", fg.ready[black]), ("hover", fg.hover[black]), ("idle", fg.idle))
                    for name, pose in waits:
                        _, active = run(h, f, black, tx, [(fg.idle, 8), (pose, 4), (fg.press[black], 3)])
                        hit = [n for n, act in enumerate(active) if act[k] and int(act.sum()) == 1]
                        steps = hit[0] + 1 if hit else 99
                        if best is None or steps < best[0]:
                            best = (steps, name, pose)
                    fg.ready[black] = best[2].copy()
                    self.ready_from[(hi, f, black)] = (best[1], best[0])
        physics.set_state(state)
        physics.data.ctrl[:] = ctrl
        physics.data.time = time0
        physics.forward()

    def _identify_slides(self) -> None:
        """Measures each forearm slide's servo: its moving mass from one physics step's response
        (the gain and damping are read from the model), then the model over a control step,
        MuJoCo's Euler step with implicit damping composed over the substeps."""
        physics = self.env.physics
        model = physics.model.ptr
        state = physics.get_state().copy()
        ctrl = physics.data.ctrl.copy()
        time0 = physics.data.time
        dt = float(model.opt.timestep)
        nsub = int(round(self.task.control_timestep / self.task.physics_timestep))
        for h in self.hands:
            for name in ("forearm_tx", "forearm_ty"):
                joint = [j for j in h.hand.joints if j.name == name][0]
                act = [a for a in h.hand.actuators if a.name == name][0]
                bj, ba = physics.bind(joint), physics.bind(act)
                dof = int(np.atleast_1d(bj.dofadr)[0])
                damping = float(model.dof_damping[dof])
                kp = float(np.atleast_2d(ba.gainprm)[0, 0])
                lo, hi = (float(v) for v in np.atleast_2d(ba.ctrlrange)[0])
                physics.set_state(state)
                physics.forward()
                x0 = float(bj.qpos[0])
                step = 0.01 if x0 + 0.01 <= hi else -0.01
                ba.ctrl = x0 + step
                physics.step(1)
                v1 = float(bj.qvel[0])
                if not np.isfinite(v1) or v1 * step <= 0:
                    raise RuntimeError(f"{h.side} hand {name}: the slide did not move when commanded")
                mass = dt * kp * step / v1 - dt * damping
                A, B = servo_model(mass, damping, kp, dt, nsub)
                slide = _Slide(A, B, lo, hi, self.cfg.slide_dmax, self.cfg.slide_nmax)
                slide.soft = self.cfg.slide_soft
                if name == "forearm_tx":
                    h.slide_tx = slide
                else:
                    h.slide_ty = slide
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
        self.fingers_held: List[Dict[int, int]] = [{}, {}]  # key -> finger pressed at the last step
        self._travel_cache: Dict[Tuple[str, float], int] = {}
        self._options_memo: Dict[tuple, list] = {}
        self.plan: List[Dict[int, int]] = [{}, {}]  # key -> finger chosen for the next onset
        self.assigned: List[Dict[int, int]] = [{}, {}]  # key -> finger assigned at the last step
        self.slide_state = [dict(x_prev=None, v=0.0, y_prev=None, w=0.0) for _ in self.hands]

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
            if h.side not in self.cfg.hands:
                continue
            for f in range(1, 5):  # the thumbs do not press (``_Hand.finger_order``)
                tx = h.required_tx(key, f, self.aim_y, self.black)
                if h.clip_tx(tx) != tx:
                    continue
                cost = abs(tx - self.tx_target[hi])
                if best is None or cost < best[0]:
                    best = (cost, hi, f)
        if best is None:
            side = 0 if self.key_y[key] > 0 else 1
            if self.hands[side].side not in self.cfg.hands:
                side = 1 - side
            return key, side, 2
        return key, best[1], best[2]

    # ------------------------------------------------------------------ step

    def _req(self, h: "_Hand", key: int, finger: int) -> float:
        return h.clip_tx(h.required_tx(key, finger, self.aim_y, self.black))

    def _options(self, h: "_Hand", keys: Sequence[int], fixed: Dict[int, int]):
        """Every way one forearm position plays some of `keys`: [(assignment, lo, hi)].

        An assignment pairs keys with the hand's fingers in keyboard order (no crossing, one key
        per finger), keys left out allowed except those in `fixed` (key -> finger: held keys keep
        their finger). [lo, hi] holds the slide positions within ``fit_tolerance`` of every
        assigned key's required one; only non-empty intervals are kept.
        """
        keys = sorted(keys, key=lambda k: self.key_y[k])
        memo = (h.side, tuple(keys), tuple(sorted(fixed.items())))
        if memo in self._options_memo:  # geometry only: the same keys give the same options
            return self._options_memo[memo]
        tols = (self.cfg.fit_tolerance, self.cfg.fit_tolerance_black)
        order = h.finger_order
        out = []

        def rec(i, last, asg, lo, hi):
            if i == len(keys):
                out.append((tuple(asg), lo, hi))
                return
            k = keys[i]
            if k in fixed:
                choices = [order.index(fixed[k])] if fixed[k] in order else []
            else:
                rec(i + 1, last, asg, lo, hi)
                choices = range(len(order))
            for j in choices:
                if j <= last:
                    continue
                r = self._req(h, k, order[j])
                tol = tols[int(self.black[k])]
                lo2, hi2 = max(lo, r - tol), min(hi, r + tol)
                if lo2 <= hi2:
                    rec(i + 1, j, asg + [(k, order[j])], lo2, hi2)

        rec(0, -1, [], -np.inf, np.inf)
        self._options_memo[memo] = out
        return out

    def _plan(self, h, events, held, pref, given, plan, slide):
        """This hand's fingering and slide target now, planned over its coming onsets.

        ``events``: [(step, {key: its worth from each step on that it sounds, up to the next
        event})], the first one now, the others this hand's onsets in the lookahead
        (``_events``). Every event has its options (``_options``); a plan picks one per event,
        a key kept from one event to the next keeping its finger. A plan is worth the key-steps
        it sounds, each weighed by one over the number of notes at that step (F1 is a mean over
        steps); a key newly pressed at an event counts from when the slide gets there
        (``_travel_steps`` of the distance between the two positions, less the steps the hand
        is free before the onset). Without lookahead the most keys win, held keys kept. Ties go
        to the fingers planned (``plan``), then to no slide motion from ``pref``, then to the
        fingering's own (``given``). ``slide``: the slide's (position, velocity). Returns
        (assignment now, assignment at the next onset, slide target).
        """
        look = self.H > 0
        keys0 = sorted(events[0][1])
        if look:
            opts0 = [o for o in self._options(h, keys0, {}) if all(held.get(k, f) == f for k, f in o[0])]
        else:
            opts0 = self._options(h, keys0, {k: f for k, f in held.items() if k in events[0][1]})
        if look:  # a hand with nothing to play now is where its slide is going
            opts0 = [o if o[0] else ((), pref, pref) for o in opts0]
        if not opts0:
            opts0 = [((), -np.inf, np.inf)]
        opts = [opts0] + [self._options(h, sorted(run), {}) for _, run in events[1:]]

        def worth(w, delay):
            return float(w[delay]) if delay < len(w) else 0.0

        def free_from(e, o, kept):
            """The step from which the hand is free to leave option `o` of event `e`."""
            t_e, run = events[e]
            ends = [t_e + len(run[k]) for k, _ in o[0] if k not in kept]
            return max(ends, default=t_e)

        def gain(e, prev, o):
            """What option `o` of event `e` is worth after option `prev` of event e-1."""
            t_e, run = events[e]
            pf = dict(prev[0])
            if any(pf.get(k, f) != f for k, f in o[0]):
                return None  # a held key would change finger
            kept = {k for k, f in o[0] if pf.get(k) == f}
            gap = max(0.0, o[1] - prev[2], prev[1] - o[2])
            delay = 0
            if gap > 0.0:
                delay = max(0, self._travel_steps(h, gap) - max(0, t_e - free_from(e - 1, prev, kept)))
            return sum(worth(run[k], 0 if k in kept else delay) for k, _ in o[0])

        # backward: the best continuation after each option
        best_next = [[(0, None)] * len(o) for o in opts]
        for e in range(len(events) - 1, 0, -1):
            for a, prev in enumerate(opts[e - 1]):
                cand = ((-1, 0.0), None)
                for b, o in enumerate(opts[e]):
                    g = gain(e, prev, o)
                    if g is None:
                        continue
                    gap = max(0.0, o[1] - prev[2], prev[1] - o[2])
                    score = (round(g + best_next[e][b][0], 6), -round(gap * 1e3))
                    if score > cand[0]:
                        cand = (score, b)
                best_next[e - 1][a] = (max(cand[0][0], 0.0), cand[1])
        run0 = events[0][1]
        best = None
        for a, (asg, lo, hi_) in enumerate(opts0):
            move = max(0.0, lo - pref, pref - hi_)
            if look:
                delay = 0
                if move > 0.0 and slide is not None:
                    _, delay = h.slide_tx.command(slide[0], slide[1], 0.5 * (lo + hi_))
                now = sum(worth(run0[k], 0 if held.get(k) == f else delay) for k, f in asg)
                total = now + best_next[0][a][0]
            else:
                total = len(asg)
            planned = sum(1 for k, f in asg if plan.get(k) == f)
            agree = sum(1 for k, f in asg if given.get(k) == f)
            score = (round(total, 6), planned, -round(move * 1e3), agree)
            if best is None or score > best[0]:
                best = (score, a)
        a = best[1]
        asg, lo, hi_ = opts0[a]
        nxt: Tuple[Tuple[int, int], ...] = ()
        b = best_next[0][a][1]
        if b is not None:
            nxt, lo1, hi1 = opts[1][b]
            if not asg:  # nothing to play now: go where the next onset is played
                lo, hi_ = lo1, hi1
            elif max(lo, lo1) <= min(hi_, hi1):  # one position plays both: go there now
                lo, hi_ = max(lo, lo1), min(hi_, hi1)
        if not np.isfinite(lo) and not np.isfinite(hi_):
            return asg, nxt, pref
        target = pref if lo <= pref <= hi_ else 0.5 * (lo + hi_)
        return asg, nxt, target

    def _travel_steps(self, h: "_Hand", dist: float) -> int:
        """Control steps the lateral slide needs to move `dist` from rest (the planner's own)."""
        key = (h.side, round(abs(dist), 3))
        if key not in self._travel_cache:
            self._travel_cache[key] = h.slide_tx.command(0.0, 0.0, key[1])[1]
        return self._travel_cache[key]

    def _events(self, hi: int, now, rows: np.ndarray):
        """This hand's events over the lookahead (``_plan``): now, then each step where one of
        its keys starts. A key sounding now belongs to the hand playing it; a coming key to the
        hand that played it last, else the nearer one. At most ``plan_events`` events."""
        n = len(rows)
        hand_now = {k: hand for k, hand, _ in now}

        def hand_of(k: int) -> int:
            return hand_now[k] if k in hand_now else self._guess(k)[1]

        on = rows > 0.5
        events = []
        for i in range(n):
            if i > 0:
                starts = [int(k) for k in np.flatnonzero(on[i] & ~on[i - 1])]
                if not any(hand_of(k) == hi for k in starts):
                    continue
            keys = [int(k) for k in np.flatnonzero(on[i]) if hand_of(int(k)) == hi]
            events.append((i, keys))
            if len(events) == self.cfg.plan_events:
                break
        # a key-step is worth its share of that step's notes: F1 is averaged over steps
        weight = 1.0 / np.maximum(on.sum(axis=1), 1)
        out = []
        for e, (i, keys) in enumerate(events):
            end = events[e + 1][0] if e + 1 < len(events) else n
            run = {}
            for k in keys:
                seg = on[i:end, k]
                m = int(np.argmin(seg)) if not seg.all() else len(seg)
                run[k] = np.cumsum(weight[i : i + m][::-1])[::-1]  # worth from each step on
            out.append((i, run))
        return out

    def __call__(self, timestep) -> np.ndarray:
        obs = timestep.observation
        cfg = self.cfg
        goal = np.asarray(obs["goal"], dtype=np.float64).reshape(-1, ROW)
        fingering = np.asarray(obs.get("fingering", np.zeros(10)), dtype=np.float64)
        row0 = goal[0]
        keys_now = np.flatnonzero(row0[:N_KEYS] > 0.5)
        now = self._assign(keys_now, fingering)

        future = self.future.future_roll(self.t) if self.H > 0 else np.zeros((0, ROW))
        future = np.asarray(future, dtype=np.float64)[: self.H]
        rows = np.vstack([row0[None, :N_KEYS], future[:, :N_KEYS]])

        q_tx, q_ty, q_all = [], [], []
        for h in self.hands:
            jp = obs.get(f"{h.prefix}shadow_hand/joints_pos")
            if jp is None:
                jp = self.env.physics.bind(h.hand.joints).qpos
            jp = np.asarray(jp, dtype=np.float64)
            q_all.append(jp)
            q_tx.append(float(jp[h.tx_qi]))
            q_ty.append(float(jp[h.ty_qi]))
        self.q_tx = q_tx
        action = np.zeros(sum(self.n_act) + 1)
        offset = 0
        for hi, h in enumerate(self.hands):
            a = h.base.copy()
            # slide velocities, inferred from the positions (the applied command is not observed)
            st = self.slide_state[hi]
            if st["x_prev"] is None:
                v_tx = v_ty = 0.0
            else:
                v_tx = h.slide_tx.observe(st["x_prev"], st["v"], q_tx[hi])
                v_ty = h.slide_ty.observe(st["y_prev"], st["w"], q_ty[hi])
            st.update(x_prev=q_tx[hi], v=v_tx, y_prev=q_ty[hi], w=v_ty)

            given = {k: (1 if f == 0 else f) for k, hand, f in now if hand == hi}
            events = self._events(hi, now, rows)
            plan = dict(self.plan[hi])
            plan.update(self.assigned[hi])
            play, nxt_asg, tx = self._plan(
                h, events, self.fingers_held[hi], self.tx_target[hi], given, plan, (q_tx[hi], v_tx)
            )
            nxt_step = events[1][0] if len(events) > 1 else None
            for k, f in play:
                self.memory[k] = (hi, f)
            self.plan[hi] = dict(nxt_asg)
            self.assigned[hi] = dict(play)
            tx = h.clip_tx(tx)
            self.tx_target[hi] = tx
            u_tx, _ = h.slide_tx.command(q_tx[hi], v_tx, tx)
            a[h.tx_i] = u_tx
            x_next = h.slide_tx.predict(q_tx[hi], v_tx, u_tx)

            def near(k, f, x):
                tol = cfg.tx_tolerance_black if self.black[k] else cfg.tx_tolerance
                return abs(x - self._req(h, k, f)) <= tol

            pressing, ready = {}, {}
            for k, f in play:
                held_now = self.fingers_held[hi].get(k) == f
                settled = abs(v_tx) <= cfg.press_max_speed and near(k, f, x_next)
                if near(k, f, q_tx[hi]) and (held_now or settled):
                    pressing[f] = k
                elif near(k, f, x_next):
                    ready[f] = k
            if nxt_step == 1:
                for k, f in nxt_asg:
                    if f not in pressing and near(k, f, x_next):
                        ready[f] = k
            # forearm_ty: back (toward the piano) for black keys: the notes now, else (lookahead)
            # those of the next onset, else it holds
            if play:
                blk = any(self.black[k] for k, _ in play)
            elif nxt_asg:
                blk = any(self.black[k] for k, _ in nxt_asg)
            else:
                blk = self.ty_black[hi]
            self.ty_black[hi] = blk
            ty = cfg.slide_ty_black if blk else cfg.slide_ty
            if abs(ty - q_ty[hi]) > cfg.ty_tolerance:
                # the slide toward the piano is still moving: hover, do not drag a pressed key
                ready.update({f: k for f, k in pressing.items()})
                pressing = {}
            for f in range(5):
                if f in pressing:
                    h.set_finger(a, f, h.fingers[f].press[bool(self.black[pressing[f]])])
                elif f in ready:
                    h.set_finger(a, f, h.fingers[f].ready[bool(self.black[ready[f]])])
                else:
                    h.set_finger(a, f, h.fingers[f].idle)
            # after the fingers: the thumb's poses also name the wrist and forearm_ty
            a[h.ty_i], _ = h.slide_ty.command(q_ty[hi], v_ty, ty)
            a[h.wrist_i] = cfg.wrist
            if cfg.lateral_hold > 0.0:
                # the wrist's sideways joint and the fingers' spread joints are pushed by the keys
                # (a finger slides off a key's edge): command past the pose by the deviation
                for ai, ji in h.lateral_joints:
                    a[ai] = h.base[ai] - cfg.lateral_hold * (q_all[hi][ji] - h.base[ai])
            self.fingers_held[hi] = {k: f for f, k in pressing.items()}
            action[offset : offset + len(a)] = a
            offset += len(a)
        action[-1] = row0[N_KEYS]
        self.t += 1
        return np.clip(action, self.spec_lo, self.spec_hi)
