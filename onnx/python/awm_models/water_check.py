"""Offline check of trained water models on held-out demonstrations (issue 6, training part).

Every tick the daemon would run (window full) goes through the exported graphs in onnxruntime
(``runtime.ort_tick``, the daemon's order of operations and default step counts), with the
episode's recorded audio and camera (open loop: the expert's trajectory) and the frame condition
from the expert's previous chunk. Measured:

* **World model**: MSE of the predicted 256 frames against the recorded future, against three
  trivial predictors — repeat the last observed frame, the mean of the observed window, and
  (a ceiling, not a predictor) the decoder applied to the encoded true future; and the **pitch**
  (``pitch_hz``: the resonance's fundamental from its odd harmonics, median of 5 frames) at +0.5,
  +1.0 and +2.0 s where the water runs then, predicted vs recorded, against the last observed
  frames' pitch (the trivial predictor: no trend).
* **Autoencoder pitch** (``autoencoder_pitch``): at every other tick where the water runs, the
  pitch of the decoder's reconstruction of the window's last 5 frames against the features' own
  pitch, and a *linear probe*: ridge regression from the window's newest latent token to the
  resonance's log-pitch (``water.pitch_labels``, from the privileged level), fitted on the even
  episodes and measured on the odd ones — how much of the level the latents carry for the world
  model and the policy to read; and through the same probe, the world model's predicted tokens
  at +0.5, +1 and +2 s against the pitch there, next to repeating the newest token.
* **Policy**: the *release tick*: from the first tick of the expert's hold, the tool's depth in
  the button is integrated with the first step (50 ms) of each tick's chunk, and the button
  disengages below 3 mm (``release_tick``; with the expert's own chunks it gives the tick of the
  expert's release event); compared with the expert's own release tick, and turned into a proxy final level
  `expert final level + fill rate × (policy release − expert release)` (success if in [0.9, 1.0)).
  Open loop — after the first decision the recorded observations are the expert's, so only the
  first release tick is meaningful; the closed-loop evaluation is `awm eval water`.
* **The release click** (``click`` in ``summarise``): does the world model predict the button's
  release click before it is heard? The scene (water/src/audio.rs) clicks at every press (2.6 kHz)
  and release (1.9 kHz): a damped sinusoid (τ = 3 ms) plus a white-noise burst (τ = 0.8 ms), 25 ms
  long, amplitude 0.5 against flow noise of 0.05 RMS band-passed at 1.2 kHz; at the release the
  water still runs (the valve closes 0.35-0.45 s later). In the features the click is one frame
  (the one whose window centre is nearest the onset, ``click_frame``) that stands out over the
  frames on both sides above 12 kHz, where the water's noise has rolled off (``detect_clicks``:
  the mean excess over the context medians in those bins, peak-picked above
  ``CLICK_THRESHOLD``). On the ground-truth features of every episode the detector is checked
  against the release event (``ground_truth``: found within ±2 frames). At every tick where the
  release's frame lies in the predicted window at lead L = (click frame − first predicted frame) ×
  10 ms > 0, the click is looked for in the world model's 256 predicted frames (after the
  observed window's last frames, as context) and counts as predicted if a detection lies within
  ±``CLICK_TOLERANCE_FRAMES`` (5) frames of it; the same for repeat-last (the floor: it cannot
  predict a click that is not yet heard), the decoder on the encoded true future (the ceiling)
  and the true future itself (the detector's own check). ``before_heard``: the fraction of
  releases predicted at every tick of the last ``BEFORE_HEARD_S`` (0.25 s) before they are heard.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from . import water
from .runtime import euler, load_sessions, ort_tick

RETRACT_MPS = -0.01
RELEASE_STEPS = 3
RELEASE_M = 0.004
DISENGAGE_M = 0.003
PITCH_HORIZONS_S = (0.5, 1.0, 2.0)
PHASE_HOLD = 2


def mel_bin_hz(n_mels: int = 128, low: float = 20.0, high: float = 22050.0) -> np.ndarray:
    """Centre frequency of each Kaldi mel bin (mel = 1127 ln(1 + f/700))."""
    mel = lambda f: 1127.0 * np.log1p(f / 700.0)  # noqa: E731
    m = np.linspace(mel(low), mel(high), n_mels + 2)[1:-1]
    return 700.0 * (np.expm1(m / 1127.0))


HZ = mel_bin_hz()
_MEL = 1127.0 * np.log1p(HZ / 700.0)
PITCH_CANDIDATES_HZ = np.exp(np.linspace(np.log(250.0), np.log(5500.0), 400))


def _bin_of(f: np.ndarray) -> np.ndarray:
    return np.interp(1127.0 * np.log1p(f / 700.0), _MEL, np.arange(len(_MEL)))


def _at(v: np.ndarray, b: np.ndarray) -> np.ndarray:
    i0 = np.clip(np.floor(b).astype(int), 0, len(_MEL) - 2)
    a = b - i0
    return v[..., i0] * (1 - a) + v[..., i0 + 1] * a


_B1, _B3, _B5 = (_bin_of(k * PITCH_CANDIDATES_HZ) for k in (1, 3, 5))
_HAS5 = 5 * PITCH_CANDIDATES_HZ < 20000.0


def pitch_hz(frames: np.ndarray) -> np.ndarray:
    """[..., 128] normalised log-Mel -> the resonance's fundamental, Hz: the candidate f0 with the
    largest f0 + 3 f0 + 5 f0 (odd harmonics of a quarter-wave resonator) log-Mel sum. (The 3rd
    harmonic's bin is often the strongest, so a plain arg-max is off by 3x.) Against the physics'
    c / 4 L_air on held-out flowing frames: median error 1.6 %, 8 % of frames off by > 10 %."""
    s = _at(frames, _B1) + _at(frames, _B3) + np.where(_HAS5, _at(frames, _B5), -1.0)
    return PITCH_CANDIDATES_HZ[np.argmax(s, axis=-1)]


def releases_now(chunk: np.ndarray) -> bool:
    """The chunk backs off the button now: its first RELEASE_STEPS steps move the tool point more
    than RELEASE_M off the button (the expert's chunk does at its release tick, never a tick
    before: 6.6 mm vs 3.2 mm)."""
    return float(chunk[:RELEASE_STEPS, 2].sum()) * water.CHUNK_STEP_S < -RELEASE_M


def release_tick(ep, chunks: dict[int, np.ndarray]) -> int | None:
    """Open-loop release: from the first tick of the expert's hold phase, the tool point's depth
    past the button face (recorded there) is integrated with step 0 of each tick's chunk (its
    tool-z velocity, the button's axis) for 50 ms; the button disengages below 3 mm. Returns the
    tick at whose end it does (with the expert's own chunks: its release event's tick)."""
    phase = ep.column("expert_phase")
    hold = np.where(phase == PHASE_HOLD)[0]
    if not hold.size:
        return None
    d = float(ep.column("button_depth_m")[hold[0]])
    for i in range(int(hold[0]), ep.frames.shape[0]):
        if i not in chunks:
            continue
        d += float(chunks[i][0, 2]) * water.TICK_S
        if d < DISENGAGE_M:
            return i
    return None


def retract_step(chunk: np.ndarray) -> int | None:
    """First step whose tool-z velocity is below RETRACT_MPS (backing off the button)."""
    idx = np.where(chunk[:, 2] < RETRACT_MPS)[0]
    return int(idx[0]) if idx.size else None


def image_tensor(frame: np.ndarray, cfg) -> np.ndarray:
    return water.preprocess_images(frame[None], cfg).numpy().astype(np.float32)


# --------------------------------------------------------------------------------------------------
# The release click
# --------------------------------------------------------------------------------------------------
# Bins where the click's noise burst stands out while the water runs: above 12 kHz the flow noise
# (band-pass at 1.2 kHz) has rolled off. On 50 held-out default-scene episodes the click frame's
# mean excess there is 0.155-0.23 (normalised log-Mel units), the largest elsewhere 0.023.
CLICK_BINS = np.where(HZ >= 12000.0)[0]
CLICK_THRESHOLD = 0.08
CLICK_GAP = 2  # frames on each side of a candidate left out of its context (the click's spread)
CLICK_CONTEXT = 5  # frames of context on each side (their median, per bin)
CLICK_MIN_SEPARATION = 5  # frames between two detections (the larger one is kept)
CLICK_TOLERANCE_FRAMES = 5  # a predicted click within this many frames of the true one is a hit
GROUND_TRUTH_TOLERANCE_FRAMES = 2
CLICK_CONTEXT_FRAMES = CLICK_GAP + CLICK_CONTEXT  # observed frames put before a prediction
CLICK_LEAD_BINS_S = ((0.0, 0.25), (0.25, 0.5), (0.5, 1.0), (1.0, 2.56))
BEFORE_HEARD_S = 0.25
CLICK_PREDICTORS = ("world_model", "repeat_last", "decode_true_future", "true_future")


def click_frame(sample: int) -> int:
    """The feature frame of a click starting at audio ``sample``: the frame whose window centre
    (frame f covers samples [441 f, 441 f + 1102)) is nearest the onset. On the ground truth the
    detector's peak is at this frame in every episode checked."""
    return int(round((sample - water.wd.FBANK_FRAME_LENGTH / 2) / water.wd.FBANK_FRAME_SHIFT))


def click_score(frames: np.ndarray) -> np.ndarray:
    """[F, 128] normalised log-Mel -> [F]: how far each frame stands above the frames on both of
    its sides in CLICK_BINS: per bin the frame minus the larger of the medians of the
    CLICK_CONTEXT frames before and after it (CLICK_GAP frames left out on each side), averaged
    over the bins. A step (the water starting) stands above one side only and scores ~0; a
    transient scores its height. The array's ends repeat its first / last frame as context, so a
    click in the last CLICK_GAP + 1 frames has no "after" to stand above (give context there)."""
    x = np.asarray(frames, np.float32)
    if x.ndim != 2 or x.shape[1] != len(HZ):
        raise ValueError(f"click_score: frames of shape {x.shape}, expected [frames, {len(HZ)}]")
    f = x.shape[0]
    if f == 0:
        return np.zeros(0, np.float32)
    x = x[:, CLICK_BINS]
    pad = CLICK_GAP + CLICK_CONTEXT
    med = np.median(np.lib.stride_tricks.sliding_window_view(
        np.pad(x, ((pad, pad), (0, 0)), mode="edge"), CLICK_CONTEXT, axis=0), axis=-1)
    before, after = med[:f], med[CLICK_CONTEXT + 2 * CLICK_GAP + 1:][:f]
    return (x - np.maximum(before, after)).mean(axis=1)


def detect_clicks(frames: np.ndarray, threshold: float = CLICK_THRESHOLD) -> np.ndarray:
    """Frames of the button clicks in [F, 128] normalised log-Mel: the peaks of ``click_score``
    above ``threshold``, at least CLICK_MIN_SEPARATION frames apart (of two closer ones the
    higher is kept). Both clicks share the broadband burst, so a press (2.6 kHz) is found as well
    as a release (1.9 kHz); which one a detection is follows from its time (the press comes
    seconds before the release)."""
    s = click_score(frames)
    picked: list[int] = []
    for j in np.argsort(-s, kind="stable"):
        if s[j] <= threshold:
            break
        if all(abs(int(j) - k) >= CLICK_MIN_SEPARATION for k in picked):
            picked.append(int(j))
    return np.array(sorted(picked), np.int64)


def event_frames(ep, kind: str) -> list[int]:
    """``click_frame`` of every event of ``kind`` ("press" / "release") in the episode's meta."""
    return [click_frame(int(e["sample"])) for e in ep.meta["events"] if e["kind"] == kind]


def ground_truth_clicks(ep: water.EpisodeData, t_in: int) -> dict:
    """``detect_clicks`` on the episode's own features (``ep.padded`` less its T_in frames of
    front padding) against its press and release events: for each release the nearest
    detection's offset (frames; None without detections) and whether it is within
    ±GROUND_TRUTH_TOLERANCE_FRAMES, and the detections near neither event (spurious)."""
    det = detect_clicks(ep.padded[t_in: t_in + ep.n_frames])
    releases, presses = event_frames(ep, "release"), event_frames(ep, "press")
    rows = []
    for c in releases:
        off = int(det[np.argmin(np.abs(det - c))] - c) if det.size else None
        rows.append({"frame": c, "offset_frames": off,
                     "found": off is not None and abs(off) <= GROUND_TRUTH_TOLERANCE_FRAMES})
    spurious = [int(d) for d in det
                if all(abs(int(d) - c) > GROUND_TRUTH_TOLERANCE_FRAMES for c in releases + presses)]
    return {"releases": rows, "detections": [int(d) for d in det], "spurious": spurious}


def click_in_prediction(context: np.ndarray, pred: np.ndarray, true_index: int,
                        tolerance: int = CLICK_TOLERANCE_FRAMES) -> dict:
    """Whether ``pred`` ([T_out, 128], frame 0 the first predicted frame) has the click at
    ``true_index``: detections in ``pred`` (with the observed ``context`` frames before it, so
    that its first frames have a past) within ±tolerance frames. Returns hit, the nearest
    detection's error in frames (predicted − true, None without detections in ``pred``) and the
    score's peak within the tolerance (how much of a click there is, hit or not)."""
    k = len(context)
    x = np.concatenate([context, pred]) if k else pred
    det = detect_clicks(x)
    det = det[det >= k] - k
    err = int(det[np.argmin(np.abs(det - true_index))] - true_index) if det.size else None
    s = click_score(x)[k:]
    lo, hi = max(0, true_index - tolerance), min(len(pred), true_index + tolerance + 1)
    return {"hit": err is not None and abs(err) <= tolerance, "error_frames": err,
            "score": float(s[lo:hi].max()) if hi > lo else None}


def false_clicks(context: np.ndarray, pred: np.ndarray, true_indices: list[int],
                 tolerance: int = CLICK_TOLERANCE_FRAMES) -> int:
    """Detections in ``pred`` farther than ``tolerance`` frames from every true click (press or
    release) at ``true_indices`` (window frames, any range)."""
    k = len(context)
    det = detect_clicks(np.concatenate([context, pred]) if k else pred)
    det = det[det >= k] - k
    return int(sum(all(abs(int(d) - c) > tolerance for c in true_indices) for d in det))


def run_episode(sessions: dict, ep: water.EpisodeData, cfg, steps: tuple[int, int], seed: int,
                frame_cond: str = "expert", wm_metrics: bool = True, mode: str = "plan") -> dict:
    """All daemon ticks of one episode through the graphs; returns per-tick records.
    ``frame_cond``: "expert" (the expert's previous chunk, as in training) or "policy" (the
    policy's own previous chunk, as the daemon does; zeros at the first tick); ``mode`` the
    bundle's frame-condition mode (water.FRAME_COND_MODES)."""
    rng = np.random.default_rng(seed)
    fps = water.wd.FBANK_FRAME_SHIFT / 44100.0
    t_in, t_out = cfg.t_in, cfg.t_out
    token_s = cfg.t_out * water.FRAME_S / cfg.l_out
    recs = []
    prev = None
    releases = event_frames(ep, "release")
    clicks = sorted(releases + event_frames(ep, "press"))
    for i in range(ep.frames.shape[0]):
        n = int(ep.n_avail[i])
        if n < t_in:
            continue  # the daemon skips ticks while the window fills
        spec = ep.window(i, t_in)[None, None].astype(np.float32)
        fc = ep.frame_cond[i] if frame_cond == "expert" else water.fill_frame_cond(prev, water.TICK_S, cfg.l_out, token_s,
                                                                                              mode=mode)
        out = ort_tick(sessions, spec, image_tensor(ep.frames[i], cfg), fc[None],
                       rng.standard_normal((1, cfg.l_out, cfg.latent_channels)).astype(np.float32),
                       rng.standard_normal((1, cfg.horizon, cfg.action_dim)).astype(np.float32),
                       steps[0], steps[1], tool_position=ep.tool_pos[i][None])
        rec = {"tick": i, "actions": out["actions"][0]}
        prev = out["actions"][0]
        if wm_metrics and n + t_out <= ep.n_frames:  # a real future to compare with
            truth = ep.future(i, t_in, t_out)
            pred = out["predicted_spec"][0, 0]
            last = spec[0, 0, -1]
            rec["mse"] = {
                "world_model": float(np.mean((pred - truth) ** 2)),
                "repeat_last": float(np.mean((last[None] - truth) ** 2)),
                "window_mean": float(np.mean((spec[0, 0].mean(0)[None] - truth) ** 2)),
            }
            halves = [sessions["audio_encoder"].run(None, {"spec": np.ascontiguousarray(
                truth[None, None, k * t_in:(k + 1) * t_in])})[0] for k in range(t_out // t_in)]
            dec = sessions["audio_decoder"].run(None, {"latents": np.concatenate(halves, 1)})[0][0, 0]
            rec["mse"]["decode_true_future"] = float(np.mean((dec - truth) ** 2))
            # Pitch where the water runs at the horizon (and ran in the last observed frame).
            flowing = ep.column("flowing")
            t_now = n * fps
            pit = {}
            for h in PITCH_HORIZONS_S:
                k = int(round(h / 0.01))
                tick_h = int(round((t_now + h) / water.TICK_S))
                if k < t_out and tick_h < len(flowing) and flowing[tick_h] and flowing[i]:
                    pit[h] = (float(np.median(pitch_hz(pred[k - 2:k + 3]))),
                              float(np.median(pitch_hz(truth[k - 2:k + 3]))),
                              float(np.median(pitch_hz(spec[0, 0, -5:]))))
            rec["pitch"] = pit
            rec["click"] = _tick_clicks(spec[0, 0], {"world_model": pred, "repeat_last": np.repeat(last[None], t_out, 0),
                                                      "decode_true_future": dec, "true_future": truth},
                                        n, releases, clicks)
        recs.append(rec)
    out = {"ticks": recs}
    if wm_metrics:
        out["release_click"] = ground_truth_clicks(ep, t_in)
    return out


def _tick_clicks(window: np.ndarray, preds: dict[str, np.ndarray], n: int, releases: list[int],
                 clicks: list[int]) -> dict:
    """One tick's click records: for each release whose frame lies in the predicted window at
    lead > 0 and has the frames after it that ``click_score`` needs to tell it from a step
    (``releases[k] - n`` in [1, T_out - CLICK_GAP - 1), lead <= 2.52 s), each predictor's
    ``click_in_prediction``; and each predictor's false detections (``false_clicks``) against
    every click, press or release."""
    ctx = window[-CLICK_CONTEXT_FRAMES:]
    t_out = len(next(iter(preds.values())))
    ahead = []
    for k, c in enumerate(releases):
        j = c - n
        if 0 < j < t_out - CLICK_GAP - 1:
            ahead.append({"release": k, "index": j, "lead_s": j * water.FRAME_S,
                          **{name: click_in_prediction(ctx, p, j) for name, p in preds.items()}})
    return {"releases_ahead": ahead,
            "false": {name: false_clicks(ctx, p, [c - n for c in clicks]) for name, p in preds.items()}}


PROBE_TOKENS = {0.5: 6, 1.0: 12, 2.0: 25}  # future token k covers [80 k, 80 (k + 1)) ms from now


def _ridge(x: np.ndarray, y: np.ndarray, lam: float = 1e-2) -> np.ndarray:
    a = np.c_[x, np.ones(len(x))]
    return np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ y)


def _probe_err(coef: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.abs(np.exp(np.c_[x, np.ones(len(x))] @ coef - y) - 1)


def autoencoder_pitch(sessions: dict, episodes: list, cfg, steps: int, seed: int = 0) -> dict:
    """Reconstruction pitch, the latents' linear pitch probe and the world model's predicted
    pitch through that probe (module docstring)."""
    rng = np.random.default_rng(seed)
    rows = []
    for k, ep in enumerate(episodes):
        lab = water.pitch_labels(ep, cfg.t_in)
        for i in range(0, ep.frames.shape[0], 2):
            n = int(ep.n_avail[i])
            if n < cfg.t_in:
                continue
            y = water.token_pitch(lab, n, cfg.t_in, cfg.frames_per_latent)[-1]  # the newest token
            if not np.isfinite(y):
                continue
            w = ep.window(i, cfg.t_in)[None, None].astype(np.float32)
            z = sessions["audio_encoder"].run(None, {"spec": w})[0]
            rec = sessions["audio_decoder"].run(None, {"latents": np.concatenate([z] * (cfg.l_out // cfg.l_in), 1)})[0]
            wm = sessions["world_model_field"]
            fc = ep.frame_cond[i][None]
            fut = euler(lambda x, t: wm.run(None, {"x_t": x, "t": t, "context": z, "frame_cond": fc})[0],
                        rng.standard_normal((1, cfg.l_out, cfg.latent_channels)).astype(np.float32), steps)
            y_fut = water.token_pitch(lab, n + cfg.t_in, cfg.t_out, cfg.frames_per_latent)
            rows.append({"ep": k, "z": z[0, -1], "y": float(y), "fut": fut[0], "y_fut": y_fut,
                         "rec_hz": float(np.median(pitch_hz(rec[0, 0, cfg.t_in - 5: cfg.t_in]))),
                         "feat_hz": float(np.median(pitch_hz(w[0, 0, -5:])))})
    if not rows:
        return {}
    ep_k = np.array([r["ep"] for r in rows])
    x = np.stack([r["z"] for r in rows])
    y = np.array([r["y"] for r in rows])
    rec_hz, feat_hz = np.array([r["rec_hz"] for r in rows]), np.array([r["feat_hz"] for r in rows])
    true_hz = np.exp(y + water.LOG_PITCH_CENTRE)
    out = {"ticks": len(rows),
           "features_median_rel_err": float(np.median(np.abs(feat_hz - true_hz) / true_hz)),
           "reconstruction_median_rel_err": float(np.median(np.abs(rec_hz - feat_hz) / feat_hz)),
           "reconstruction_off_by_10pc": float(np.mean(np.abs(rec_hz - feat_hz) / feat_hz > 0.1))}
    fit, test = ep_k % 2 == 0, ep_k % 2 == 1
    if fit.sum() <= x.shape[1] or not test.any():
        return out
    coef = _ridge(x[fit], y[fit])
    err = _probe_err(coef, x[test], y[test])
    out.update(probe_ticks=int(test.sum()), probe_median_rel_err=float(np.median(err)),
               probe_off_by_10pc=float(np.mean(err > 0.1)), predicted={})
    for h, tok in PROBE_TOKENS.items():
        sel = [j for j in np.where(test)[0] if np.isfinite(rows[j]["y_fut"][tok])]
        if len(sel) < 3:
            continue
        yt = np.array([rows[j]["y_fut"][tok] for j in sel])
        e_wm = _probe_err(coef, np.stack([rows[j]["fut"][tok] for j in sel]), yt)
        e_last = _probe_err(coef, x[sel], yt)
        out["predicted"][f"+{h:g}s"] = {"n": len(sel), "world_model_median_rel_err": float(np.median(e_wm)),
                                        "repeat_last_median_rel_err": float(np.median(e_last))}
    return out


def release_analysis(ep: water.EpisodeData, recs: list[dict]) -> dict:
    pressed = ep.column("button_pressed")
    press_ticks = np.where(pressed > 0)[0]
    first_press = int(press_ticks[0]) if press_ticks.size else None
    expert_rel = release_tick(ep, {i: ep.actions[i] for i in range(ep.frames.shape[0])})
    pol_rel = release_tick(ep, {r["tick"]: r["actions"] for r in recs})
    rate = float(ep.meta["derived"]["fill_rate_per_s"])
    final = float(ep.meta["outcome"]["final_level"])
    out = {"seed": ep.seed, "first_press_tick": first_press, "expert_release_tick": expert_rel,
           "policy_release_tick": pol_rel, "fill_rate_per_s": rate, "expert_final_level": final}
    if expert_rel is not None and pol_rel is not None:
        dt = (pol_rel - expert_rel) * water.TICK_S
        out["release_error_s"] = dt
        out["proxy_final_level"] = min(1.0, final + rate * dt)
        out["proxy_success"] = bool(0.9 <= final + rate * dt < 1.0)
    else:
        out["release_error_s"] = None
        out["proxy_final_level"] = 1.0 if pol_rel is None else None
        out["proxy_success"] = False
    # Chunk error against the expert over every daemon tick.
    err = [np.mean((r["actions"] - ep.actions[r["tick"]]) ** 2) for r in recs]
    out["chunk_rmse_mps"] = float(math.sqrt(np.mean(err))) if err else None
    return out


def summarise(results: list[dict]) -> dict:
    recs = [r for res in results for r in res["ticks"] if "mse" in r]
    mse = {k: float(np.mean([r["mse"][k] for r in recs])) for k in recs[0]["mse"]} if recs else {}
    pitch = {}
    for h in PITCH_HORIZONS_S:
        rows = np.array([r["pitch"][h] for r in recs if h in r["pitch"]])
        if len(rows):
            pred, truth, last = rows.T
            trend_true = truth - last
            pitch[f"+{h:g}s"] = {
                "n": int(len(rows)),
                "mae_hz_world_model": float(np.mean(np.abs(pred - truth))),
                "mae_hz_repeat_last": float(np.mean(np.abs(last - truth))),
                "median_rel_err_world_model": float(np.median(np.abs(pred - truth) / truth)),
                "median_rel_err_repeat_last": float(np.median(np.abs(last - truth) / truth)),
                "mean_true_rise_hz": float(np.mean(trend_true)),
                "mean_predicted_rise_hz": float(np.mean(pred - last)),
                "trend_corr": float(np.corrcoef(pred - last, trend_true)[0, 1]) if len(rows) > 2 else None,
            }
    return {"ticks_compared": len(recs), "mse": mse, "pitch": pitch, "click": summarise_clicks(results)}


def _lead_bin(lead_s: float) -> str | None:
    for lo, hi in CLICK_LEAD_BINS_S:
        if lo < lead_s <= hi + 1e-9:
            return f"{lo:g}-{hi:g}s"
    return None


def summarise_clicks(results: list[dict]) -> dict:
    """The release click over the episodes' ``run_episode`` results: the detector on the ground
    truth; per lead bin ((lo, hi] s) each predictor's hit rate, n, mean |timing error| of its
    hits (frames) and mean ``click_score`` peak within the tolerance (how much click there is,
    against CLICK_THRESHOLD; the true features' release clicks score 0.155-0.23);
    ``before_heard``: per predictor the fraction of releases predicted at every tick with lead in
    (0, BEFORE_HEARD_S], and the mean over releases of ``predicted_from_s`` (the largest lead from
    which every tick on to the click predicts it, 0 if the last one misses); false detections per
    tick (away from every press and release)."""
    gt = [r for res in results if "release_click" in res for r in res["release_click"]["releases"]]
    spurious = sum(len(res["release_click"]["spurious"]) for res in results if "release_click" in res)
    out = {"tolerance_frames": CLICK_TOLERANCE_FRAMES, "threshold": CLICK_THRESHOLD,
           "ground_truth": {"episodes": sum("release_click" in res for res in results), "releases": len(gt),
                            "found_within_2_frames": sum(r["found"] for r in gt),
                            "offsets_frames": sorted(r["offset_frames"] for r in gt if r["offset_frames"] is not None),
                            "spurious_detections": spurious}}
    rows = []  # (episode, release, lead_s, {predictor: record})
    false = {name: [] for name in CLICK_PREDICTORS}
    for e, res in enumerate(results):
        for r in res["ticks"]:
            if "click" not in r:
                continue
            for name, v in r["click"]["false"].items():
                false[name].append(v)
            rows += [(e, a["release"], a["lead_s"], a) for a in r["click"]["releases_ahead"]]
    leads = {}
    for lo, hi in CLICK_LEAD_BINS_S:
        sel = [a for _, _, lead, a in rows if _lead_bin(lead) == f"{lo:g}-{hi:g}s"]
        b = {"n": len(sel)}
        for name in CLICK_PREDICTORS:
            hits = [a[name] for a in sel if a[name]["hit"]]
            b[name] = len(hits) / len(sel) if sel else None
            b[f"{name}_mean_abs_error_frames"] = float(np.mean([abs(h["error_frames"]) for h in hits])) if hits else None
            scores = [a[name]["score"] for a in sel if a[name]["score"] is not None]
            b[f"{name}_mean_score"] = float(np.mean(scores)) if scores else None
        leads[f"{lo:g}-{hi:g}s"] = b
    out["lead_bins"] = leads
    groups: dict[tuple[int, int], list] = {}
    for e, k, lead, a in rows:
        groups.setdefault((e, k), []).append((lead, a))
    before = {"window_s": BEFORE_HEARD_S, "releases": 0}
    for name in CLICK_PREDICTORS:
        every, from_s = [], []
        for ticks in groups.values():
            ticks = sorted(ticks, key=lambda t: t[0])
            last = [a[name]["hit"] for lead, a in ticks if lead <= BEFORE_HEARD_S + 1e-9]
            if not last:
                continue
            every.append(all(last))
            run = 0.0
            for lead, a in ticks:  # from the click backwards (shortest lead first)
                if not a[name]["hit"]:
                    break
                run = lead
            from_s.append(run)
        before["releases"] = len(every)
        before[name] = float(np.mean(every)) if every else None
        before[f"{name}_mean_predicted_from_s"] = float(np.mean(from_s)) if from_s else None
    out["before_heard"] = before
    out["false_detections_per_tick"] = {name: float(np.mean(v)) if v else None for name, v in false.items()}
    return out


def check(model_dir: Path, episodes: list[water.EpisodeData], seed: int = 0, log=print,
          wm_metrics: bool = True) -> dict:
    manifest = json.loads((Path(model_dir) / "manifest.json").read_text())
    cfg = water.MODEL_CONFIGS[manifest["model_config"]]
    steps = (manifest["default_steps"]["world_model_field"], manifest["default_steps"]["policy_field"])
    sessions = load_sessions(model_dir)
    results, releases = [], []
    own = []
    for k, ep in enumerate(episodes):
        mode = manifest.get("frame_cond", "plan")
        res = run_episode(sessions, ep, cfg, steps, seed * 100003 + ep.seed, "expert", wm_metrics, mode)
        results.append(res)
        rel = release_analysis(ep, res["ticks"])
        releases.append(rel)
        res2 = run_episode(sessions, ep, cfg, steps, seed * 100003 + ep.seed, "policy", False, mode)
        rel2 = release_analysis(ep, res2["ticks"])
        own.append(rel2)
        log(f"  {model_dir.name} seed {ep.seed}: expert release tick {rel['expert_release_tick']}, "
            f"policy {rel['policy_release_tick']} / {rel2['policy_release_tick']} (expert / own frame_cond), "
            f"proxy level {_fmt(rel['proxy_final_level'])} / {_fmt(rel2['proxy_final_level'])}, "
            f"chunk rmse {rel['chunk_rmse_mps']:.4f}")
    out = {"model_dir": str(model_dir), "variant": manifest.get("variant"), "episodes": len(episodes),
           "world_model": summarise(results) if wm_metrics else None,
           "autoencoder_pitch": autoencoder_pitch(sessions, episodes, cfg, steps[0], seed) if wm_metrics else None,
           "release_expert_frame_cond": _release_summary(releases),
           "release_own_frame_cond": _release_summary(own)}
    return out


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def _release_summary(releases: list[dict]) -> dict:
    errs = [r["release_error_s"] for r in releases if r["release_error_s"] is not None]
    return {
        "per_episode": releases,
        "released": len(errs),
        "mean_abs_error_s": float(np.mean(np.abs(errs))) if errs else None,
        "mean_error_s": float(np.mean(errs)) if errs else None,
        "max_abs_error_s": float(np.max(np.abs(errs))) if errs else None,
        "proxy_successes": int(sum(r["proxy_success"] for r in releases)),
        "chunk_rmse_mps": float(np.mean([r["chunk_rmse_mps"] for r in releases])),
    }
