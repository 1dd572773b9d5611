"""Generates two episodes with the Rust binary and checks them through the Python reader."""

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

import awm_water_data as wd

REPO = Path(__file__).resolve().parents[3]
BINARY = Path(os.environ.get("AWM_WATER_DEMOS", REPO / "target" / "debug" / "awm-water-demos"))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    if not BINARY.exists():
        pytest.skip(
            f"{BINARY} is not built: run `cargo build -p awm-water` (or set AWM_WATER_DEMOS)"
        )
    out = tmp_path_factory.mktemp("demos")
    subprocess.run(
        [str(BINARY), "--episodes", "2", "--seed", "3", "--image-size", "32", "--out", str(out)],
        check=True,
        capture_output=True,
    )
    return wd.load_dataset(out)


def test_shapes_and_dtypes(dataset):
    assert len(dataset) == 2
    assert dataset.meta["successes"] == 2
    for i, ep in enumerate(dataset):
        t = ep.n_ticks
        assert ep.meta["seed"] == 3 + i
        assert ep.audio.dtype == np.float32 and ep.audio.shape == (t * 2205,)
        assert ep.frames.dtype == np.uint8 and ep.frames.shape == (t, 32, 32, 3)
        assert ep.actions.dtype == np.float32 and ep.actions.shape == (t, 16, 6)
        assert ep.twists.shape == (2 * t, 6) and ep.cycle_pose.shape == (2 * t, 7)
        assert ep.ticks.shape == (t, 14)
        assert np.all(np.isfinite(ep.audio)) and np.abs(ep.audio).max() <= 1.0
        assert ep.meta["action_frame"] == "tool" and ep.meta["twist_frame"] == "base"


def test_state_is_consistent(dataset):
    for ep in dataset:
        t = ep.n_ticks
        assert np.allclose(ep.column("time_s"), np.arange(t) * 0.05, atol=1e-5)
        level = ep.column("level")
        assert np.all(np.diff(level) >= 0)
        o = ep.meta["outcome"]
        assert o["status"] == "success" and 0.9 <= o["final_level"] <= 1.0
        assert abs(level[-1] - o["final_level"]) < 1e-6
        # Pressed between the press and the release events, flowing between flow start and stop.
        (press,), (release,) = ep.event_times("press"), ep.event_times("release")
        (start,), (stop,) = ep.event_times("flow_start"), ep.event_times("flow_stop")
        times = ep.column("time_s")
        pressed = ep.column("button_pressed") == 1
        flowing = ep.column("flowing") == 1
        assert np.array_equal(pressed, (times >= press) & (times < release))
        assert np.array_equal(flowing, (times >= start) & (times < stop))
        # The expert ends at rest, back home.
        assert ep.column("expert_phase")[-1] == ep.meta["phases"].index("done")
        assert np.all(ep.twists[-2:] == 0)
        # The tick's pose is the pose of its first control period.
        pose_cols = [ep.tick_columns.index(c) for c in ("tool_x", "tool_y", "tool_z", "tool_qx", "tool_qy", "tool_qz", "tool_qw")]
        assert np.array_equal(ep.ticks[:, pose_cols], ep.cycle_pose[0::2])


def _rotate_inv(q, v):
    """R(q)^T v for unit quaternions q = [x, y, z, w] (rows)."""
    u, w = -q[:, :3], q[:, 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def test_actions_are_the_executed_twists_in_the_tool_frame(dataset):
    for ep in dataset:
        q = ep.cycle_pose[:, 3:].astype(np.float64)
        lin = _rotate_inv(q, ep.twists[:, :3].astype(np.float64))
        ang = _rotate_inv(q, ep.twists[:, 3:].astype(np.float64))
        tool = np.concatenate([lin, ang], axis=1)
        mean = 0.5 * (tool[0::2] + tool[1::2])
        assert np.allclose(ep.actions[:, 0, :], mean, atol=1e-5)
        # Step k of the chunk at tick i is what was executed during tick i + k.
        t = ep.n_ticks
        for k in range(1, 16):
            assert np.allclose(ep.actions[: t - k, k, :], mean[k:], atol=1e-5)
        # Within the Gen3 twist limit and the streamer's per-axis limit.
        assert np.linalg.norm(ep.twists[:, :3], axis=1).max() <= 0.5
        assert np.abs(ep.twists[:, :3]).max() <= 0.25


def test_audio_follows_the_events(dataset):
    for ep in dataset:
        (start,) = ep.event_times("flow_start")
        (stop,) = ep.event_times("flow_stop")
        a = ep.audio.astype(np.float64)
        quiet = a[: int(0.5 * wd.SAMPLE_RATE)]
        s0, s1 = int(start * wd.SAMPLE_RATE), int(stop * wd.SAMPLE_RATE)
        loud = a[s0 + 4410 : s1 - 4410]
        assert np.sqrt((loud**2).mean()) > 10 * np.sqrt((quiet**2).mean())
        assert wd.fbank_frames_available(0) == 0
        assert wd.fbank_frames_available(1) == 1 + (2205 - 1102) // 441
        assert len(ep.audio_until(ep.n_ticks)) == len(ep.audio)


def test_frames_show_the_button_state_not_the_level(dataset):
    for ep in dataset:
        f = ep.frames.astype(np.int16)
        # Consecutive frames while holding still (pressed, flowing, tool at rest) are identical
        # even though the level rises.
        pressed = ep.column("button_pressed") == 1
        level = ep.column("level")
        hold = np.where(pressed[:-1] & pressed[1:] & (np.abs(np.diff(ep.column("tool_x"))) < 1e-7))[0]
        assert len(hold) > 5
        for i in hold[:20]:
            assert level[i + 1] > level[i]
            assert np.array_equal(f[i], f[i + 1])
        # The frame changes when the tool has moved (start vs first pressed tick) and when the
        # button lights up (last unpressed vs first pressed tick).
        first = int(np.argmax(pressed))
        assert not np.array_equal(f[0], f[first])
        assert not np.array_equal(f[first - 1], f[first])


def test_reader_rejects_other_formats(tmp_path):
    (tmp_path / "dataset.json").write_text(json.dumps({"format": "something", "version": 1}))
    with pytest.raises(wd.FormatError, match="dataset.json"):
        wd.load_dataset(tmp_path)
    bad = tmp_path / "x.wav"
    bad.write_bytes(b"RIFF\x00\x00\x00\x00WAVEjunk")
    with pytest.raises(wd.FormatError, match="x.wav"):
        wd.read_wav_f32(bad)
