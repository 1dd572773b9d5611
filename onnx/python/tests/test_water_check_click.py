"""The release-click measurement of the offline water check (water_check: detect_clicks and the
click records of run_episode / summarise): the detector on synthetic log-Mel arrays, on the
features of a real demonstration against its release event, and the metric on two fake
predictors (the true future: a hit at every lead; repeat-last: a miss at every lead)."""

import os
from pathlib import Path

import numpy as np
import pytest

from awm_models import water, water_check
from awm_models.water_check import CLICK_BINS, HZ, click_frame, detect_clicks, ground_truth_clicks

REPO = Path(__file__).resolve().parents[3]
DEMOS_BIN = Path(os.environ.get("AWM_WATER_DEMOS", REPO / "target" / "debug" / "awm-water-demos"))
AWM_BIN = Path(os.environ.get("AWM_BIN", REPO / "target" / "debug" / "awm"))
CFG = water.MODEL_CONFIGS["realtime"]


def _binaries():
    missing = [str(p) for p in (DEMOS_BIN, AWM_BIN) if not p.exists()]
    if missing:
        pytest.skip(f"not built: {', '.join(missing)} — run `cargo build -p awm-tasks --bin awm "
                    f"-p awm-water --bin awm-water-demos` (or set AWM_WATER_DEMOS / AWM_BIN)")


def _water(frames: int = 400, start: int = 60, seed: int = 0) -> np.ndarray:
    """A water-like normalised log-Mel background: a spectral tilt, the water starting at frame
    ``start`` (a 3-frame rise of 0.3, then steady), a 4 Hz wobble on a few resonance bins and
    independent frame-to-frame noise of 0.05."""
    rng = np.random.default_rng(seed)
    x = np.linspace(-0.6, 0.2, len(HZ))[None].repeat(frames, 0)
    rise = np.clip((np.arange(frames) - start + 1) / 3.0, 0.0, 1.0)
    x += 0.3 * rise[:, None]
    t = np.arange(frames) * water.FRAME_S
    x[:, 110:114] += 0.1 * np.sin(2 * np.pi * 4.0 * t)[:, None] * rise[:, None]
    x += rng.normal(0.0, 0.05, x.shape)
    return x.astype(np.float32)


def _add_click(x: np.ndarray, frame: int, height: float = 0.25) -> np.ndarray:
    """A click as the features show one: its frame up by ``height`` above 12 kHz (less below) and
    a third of that in the next frame (the 25 ms window's overlap)."""
    y = x.copy()
    prof = np.where(HZ >= 12000.0, 1.0, 0.3)
    y[frame] += height * prof
    y[frame + 1] += height / 3 * prof
    return y


def test_a_click_over_water_is_found_at_its_frame():
    bg = _water()
    assert detect_clicks(bg).tolist() == []  # the water starting is a step, not a click
    for frame in (20, 61, 137, 390):
        assert detect_clicks(_add_click(bg, frame)).tolist() == [frame], frame
    two = _add_click(_add_click(bg, 100), 300)
    assert detect_clicks(two).tolist() == [100, 300]
    # Below the threshold it is not a click; a frame up only below 12 kHz is not one either.
    assert detect_clicks(_add_click(bg, 137, height=0.05)).tolist() == []
    low = bg.copy()
    low[137, HZ < 12000.0] += 0.5
    assert detect_clicks(low).tolist() == []


def test_the_click_score_is_the_height_over_both_sides():
    flat = np.zeros((50, len(HZ)), np.float32)
    flat[25, CLICK_BINS] = 0.2
    s = water_check.click_score(flat)
    assert s[25] == pytest.approx(0.2) and np.all(np.abs(np.delete(s, 25)) < 1e-6)
    step = np.zeros((50, len(HZ)), np.float32)
    step[25:] = 0.3
    assert np.max(water_check.click_score(step)) <= 1e-6


def test_bad_input_is_refused_with_its_shape():
    with pytest.raises(ValueError, match=r"click_score: frames of shape \(10, 64\), expected \[frames, 128\]"):
        detect_clicks(np.zeros((10, 64)))
    assert detect_clicks(np.zeros((0, len(HZ)))).tolist() == []


def test_click_frame_is_the_frame_centred_nearest_the_onset():
    # frame f covers samples [441 f, 441 f + 1102), its centre at 441 f + 551
    assert click_frame(441 * 100 + 551) == 100
    assert click_frame(441 * 100 + 551 + 200) == 100 and click_frame(441 * 100 + 551 + 240) == 101


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    _binaries()
    root = tmp_path_factory.mktemp("click")
    demos = root / "demos"
    water.generate_demos(demos, episodes=1, seed=1003, image_size=32, tail_s=3.0, binary=DEMOS_BIN)
    calib = water.calibrate(demos, root / "calib.toml", AWM_BIN)
    (ep,) = water.load_demos(demos, calib, AWM_BIN, root / "features", CFG, log=lambda *_: None)
    return ep


def test_the_detector_finds_the_release_of_a_real_episode(episode):
    g = ground_truth_clicks(episode, CFG.t_in)
    (rel,) = g["releases"]
    sample = next(e["sample"] for e in episode.meta["events"] if e["kind"] == "release")
    assert rel["frame"] == click_frame(sample)
    assert rel["found"] and abs(rel["offset_frames"]) <= 2, g
    # The press is found too (its click has the same burst) and nothing else is.
    press = water_check.event_frames(episode, "press")
    assert len(g["detections"]) == 2 and g["spurious"] == [], g
    assert min(abs(d - press[0]) for d in g["detections"]) <= 2


class _Identity:
    """A fake audio encoder / decoder pair: the "latents" are the frames, so decoding the encoded
    true future gives it back."""

    def __init__(self, kind: str):
        self.kind = kind

    def run(self, _outputs, feeds):
        if self.kind == "encoder":
            return [feeds["spec"][:, 0]]  # [1, 128, 128]
        lat = feeds["latents"]  # [1, 256, 128] after the concatenation of two halves
        return [lat[:, None]]


def _fake_run(monkeypatch, ep, predictor: str) -> dict:
    """run_episode with ``ort_tick`` replaced by a world model that predicts the true future
    ("truth") or repeats the last observed frame ("last"); the rest of the tick is zeros."""
    ticks = iter(i for i in range(ep.frames.shape[0]) if ep.n_avail[i] >= CFG.t_in)

    def fake_tick(_s, spec, *_args, **_kw):
        i = next(ticks)
        if predictor == "truth":
            pred = ep.future(i, CFG.t_in, CFG.t_out)
        else:
            pred = np.repeat(spec[0, 0, -1:], CFG.t_out, 0)
        return {"predicted_spec": pred[None, None], "actions": np.zeros((1, CFG.horizon, CFG.action_dim), np.float32)}

    monkeypatch.setattr(water_check, "ort_tick", fake_tick)
    monkeypatch.setattr(water_check, "image_tensor", lambda *_: None)
    sessions = {"audio_encoder": _Identity("encoder"), "audio_decoder": _Identity("decoder")}
    return water_check.run_episode(sessions, ep, CFG, (1, 1), 0)


def test_the_metric_hits_at_every_lead_with_the_true_future_and_never_with_repeat_last(episode, monkeypatch):
    truth = _fake_run(monkeypatch, episode, "truth")
    last = _fake_run(monkeypatch, episode, "last")
    t = water_check.summarise([truth])["click"]
    r = water_check.summarise([last])["click"]
    assert t["ground_truth"]["found_within_2_frames"] == t["ground_truth"]["releases"] == 1
    assert set(t["lead_bins"]) == {"0-0.25s", "0.25-0.5s", "0.5-1s", "1-2.56s"}
    for b, v in t["lead_bins"].items():
        # every tick of each bin (a tick every 50 ms: 5, 5, 10 and ~30 of them)
        assert v["n"] >= 4, b
        assert v["world_model"] == 1.0 and v["world_model_mean_abs_error_frames"] == 0.0, b
        assert v["decode_true_future"] == 1.0 and v["true_future"] == 1.0, b
        assert v["repeat_last"] == 0.0 and v["repeat_last_mean_abs_error_frames"] is None, b
        assert r["lead_bins"][b]["world_model"] == 0.0 and r["lead_bins"][b]["n"] == v["n"], b
    bh = t["before_heard"]
    assert bh["releases"] == 1 and bh["world_model"] == 1.0 and bh["repeat_last"] == 0.0
    assert bh["world_model_mean_predicted_from_s"] > 2.4 and bh["repeat_last_mean_predicted_from_s"] == 0.0
    assert r["before_heard"]["world_model"] == 0.0
    assert t["false_detections_per_tick"]["world_model"] == 0.0
    # Leads are the click's frame less the first predicted one, 10 ms each, all > 0.
    leads = [a["lead_s"] for rec in truth["ticks"] if "click" in rec
             for a in rec["click"]["releases_ahead"]]
    assert min(leads) > 0 and max(leads) <= 2.52 + 1e-9
    assert np.allclose(np.diff(sorted(leads)), 0.05)
    # The existing keys stay.
    s = water_check.summarise([truth])
    assert {"ticks_compared", "mse", "pitch"} <= set(s) and s["mse"]["decode_true_future"] == 0.0
