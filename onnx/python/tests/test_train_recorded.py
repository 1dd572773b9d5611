"""Training from a recorded dataset (issue 23, `python -m awm_models.train`): a tiny dataset in the
awm-record layout (record/README.md) written here with pyarrow and a hand-made WAV, trained at
the tiny size for a few steps on the CPU, exported and checked (manifest, contract, ONNX Runtime);
the same run under `torchrun --nproc_per_node 2` (gloo) against one process on the same global
batch; episodes recorded with a teleop lag (awm/teleop/lag_ms: the frame condition from the
lagged command, the policy episodes they add); and bad datasets refused naming the file and field."""

import dataclasses
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from PIL import Image

from awm_models.contract import load_contract, profile_graphs, validate_file
from awm_models.onnx_export import sha256_bytes
from awm_models.runtime import load_sessions, ort_tick, wants_tool_position
from awm_models.train import DatasetError
from awm_models.train import dataset as rds
from awm_models.train.cli import config as train_config
from awm_models.train.cli import main as train_main
from awm_models.train.cli import parse as train_parse
from awm_models.train.cli import run as train_run
from awm_models.train.episodes import chunk_actions, episode_data, lagged_actions
from awm_models.train.stages import change_weights, drop_futures, policy_episode_indices, policy_keys

REPO = Path(__file__).resolve().parents[3]
PYDIR = REPO / "onnx" / "python"
AWM_BIN = Path(os.environ.get("AWM_BIN", REPO / "target" / "debug" / "awm"))
FPS = 20
W, H = 32, 24
STATE_NAMES = ["x", "y", "z", "theta_x", "theta_y", "theta_z", "vx", "vy", "vz", "wx", "wy", "wz"]
TWIST_NAMES = ["vx", "vy", "vz", "wx", "wy", "wz"]
# Two episodes of 48 kHz f32 audio (awmd's format; the front end resamples to 44.1 kHz), one
# with a recorded gap.
RATE = 48_000
# Episode 1 is labelled a failure: the audio models learn from it, the policy does not.
EPISODES = [dict(frames=36, gaps=[]), dict(frames=30, gaps=[{"at": 24_000, "missing": 2_400}], label="failure")]
LEAD_S = 0.05  # audio from 50 ms before frame 0 to 50 ms after the last
STEPS = ["--ae-steps", "2", "--wm-steps", "2", "--policy-steps", "2", "--batch", "4"]


def _awm():
    if not AWM_BIN.exists():
        pytest.skip(f"not built: {AWM_BIN} — run `cargo build -p awm-tasks --bin awm` (or set AWM_BIN)")
    return AWM_BIN


# --------------------------------------------------------------------------------------------------
# A dataset in the awm-record layout
# --------------------------------------------------------------------------------------------------
def _wav(path: Path, samples: np.ndarray, rate: int, fmt: str) -> None:
    if fmt == "i16":
        data, tag, bits = (np.clip(samples, -1, 1) * 32767).astype("<i2").tobytes(), 1, 16
    else:
        data, tag, bits = samples.astype("<f4").tobytes(), 3, 32
    block = bits // 8
    fmt_chunk = (tag.to_bytes(2, "little") + (1).to_bytes(2, "little") + rate.to_bytes(4, "little")
                 + (rate * block).to_bytes(4, "little") + block.to_bytes(2, "little") + bits.to_bytes(2, "little"))
    body = b"WAVE" + b"fmt " + len(fmt_chunk).to_bytes(4, "little") + fmt_chunk + b"data" + \
        len(data).to_bytes(4, "little") + data
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"RIFF" + len(body).to_bytes(4, "little") + body)


def _png(rgb: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    return buf.getvalue()


def _list(values: np.ndarray, n: int) -> pa.Array:
    return pa.array([list(map(float, v)) for v in values], pa.list_(pa.float32()))


def write_dataset(root: Path, episodes=EPISODES, seed: int = 3) -> Path:
    """The layout of record/README.md: meta/info.json, stats.json, tasks and episodes tables,
    data/chunk-000/file-EEE.parquet (images as PNG structs), audio/chunk-000/file-EEE.wav.
    An episode's ``lag_ms`` is written as the episodes table's `awm/teleop/lag_ms` (0 for the
    episodes that set none); with no episode setting it the column is absent, the layout of
    datasets recorded before it."""
    with_lag = any("lag_ms" in s for s in episodes)
    rng = np.random.default_rng(seed)
    index0, ep_rows = 0, []
    for e, spec in enumerate(episodes):
        n = spec["frames"]
        start_ns = 1_000_000_000 * (10 + 10 * e)
        mono = start_ns + np.arange(n, dtype=np.int64) * (1_000_000_000 // FPS)
        t = np.arange(n) / FPS
        # The operator moves down (vz < 0) for a second, then holds, then up.
        action = np.zeros((n, 6), np.float32)
        action[:, 2] = np.where(t < 1.0, -0.05, np.where(t < 1.4, 0.0, 0.04))
        action[:, 0] = 0.01 * np.sin(t)
        state = np.zeros((n, 12), np.float32)
        state[:, :3] = [0.45, 0.0, 0.3] + np.cumsum(action[:, :3], axis=0) / FPS
        state[:, 6:] = action
        imgs = [_png(np.clip(rng.integers(0, 255, (H, W, 3)) // 4 + 40 * (i % 5), 0, 255).astype(np.uint8))
                for i in range(n)]
        table = pa.table({
            "observation.state": _list(state, 12),
            "action": _list(action, 6),
            "observation.images.camera": pa.array([{"bytes": b, "path": None} for b in imgs],
                                                  pa.struct([("bytes", pa.binary()), ("path", pa.string())])),
            "timestamp": pa.array((np.arange(n) / FPS).astype(np.float32)),
            "frame_index": pa.array(np.arange(n, dtype=np.int64)),
            "episode_index": pa.array(np.full(n, e, np.int64)),
            "index": pa.array(index0 + np.arange(n, dtype=np.int64)),
            "task_index": pa.array(np.zeros(n, np.int64)),
            "awm.executed_twist": _list(action, 6),
            "awm.arm_mode": pa.array(np.zeros(n, np.int64)),
            "awm.monotonic_ns": pa.array(mono),
        })
        if spec.get("drop_action"):
            table = table.drop_columns(["action"])
        data = root / "data" / "chunk-000" / f"file-{e:03d}.parquet"
        data.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, data, compression="none")
        # A rising tone over noise; the WAV holds only the received samples (gaps not filled).
        rate = RATE
        total = int((n / FPS + 2 * LEAD_S) * rate)
        missing = sum(g["missing"] for g in spec["gaps"])
        ts = np.arange(total) / rate
        tone = 0.3 * np.sin(2 * np.pi * (400 + 300 * ts) * ts)
        audio = (tone + 0.02 * rng.standard_normal(total)).astype(np.float32)
        keep = np.ones(total, bool)
        for g in spec["gaps"]:
            keep[g["at"]: g["at"] + g["missing"]] = False
        audio = audio[keep]
        wav_rel = f"audio/chunk-000/file-{e:03d}.wav"
        if not spec.get("no_wav"):
            _wav(root / wav_rel, audio, rate, "f32")
        first_ns = int(start_ns - LEAD_S * 1e9)
        ep_rows.append({
            "episode_index": e, "tasks": ["fill the bottle"], "length": 0 if spec.get("empty") else n,
            "data/chunk_index": 0, "data/file_index": e, "dataset_from_index": index0,
            "dataset_to_index": index0 + n, "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
            "awm/label": spec.get("label", "success"), "awm/start_monotonic_ns": int(mono[0]), "awm/audio/path": wav_rel,
            "awm/audio/sample_rate": rate, "awm/audio/first_sample_ns": first_ns,
            "awm/audio/frames": int(total - missing), "awm/audio/dropped_samples": missing,
            "awm/audio/gaps": json.dumps(spec["gaps"]), "awm/dropped/frames": 0, "awm/dropped/camera": 0,
            "awm/dropped/arm_state": 0, "awm/dropped/teleop": 0, "awm/dropped/executed": 0})
        if with_lag:
            ep_rows[-1][rds.LAG_MS] = spec.get("lag_ms", 0)
        index0 += n
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(ep_rows), root / rds.EPISODES, compression="none")
    pq.write_table(pa.table({"task_index": pa.array([0], pa.int64()),
                             "__index_level_0__": pa.array(["fill the bottle"])}), root / rds.TASKS,
                   compression="none")
    feat = lambda dtype, shape, names=None: {"dtype": dtype, "shape": shape, "names": names}  # noqa: E731
    features = {"observation.state": feat("float32", [12], STATE_NAMES),
                "action": feat("float32", [6], TWIST_NAMES),
                "observation.images.camera": feat("image", [H, W, 3], ["height", "width", "channels"]),
                "timestamp": feat("float32", [1]), "frame_index": feat("int64", [1]),
                "episode_index": feat("int64", [1]), "index": feat("int64", [1]),
                "task_index": feat("int64", [1]), "awm.executed_twist": feat("float32", [6], TWIST_NAMES),
                "awm.arm_mode": feat("int64", [1]), "awm.monotonic_ns": feat("int64", [1])}
    if any(s.get("drop_action") for s in episodes):
        del features["action"]
    info = {"codebase_version": "v3.0", "robot_type": "kinova_gen3", "total_episodes": len(episodes),
            "total_frames": index0, "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200, "fps": FPS, "splits": {"train": f"0:{len(episodes)}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "video_path": None,
            "features": features,
            "awm": {"version": 1, "image_width": W, "image_height": H,
                    "audio": {"path": "audio/chunk-{chunk_index:03d}/file-{file_index:03d}.wav",
                              "sample_rate": RATE, "channels": 1, "format": "f32"},
                    "interrupted_episodes": 0, "description": "test"}}
    (root / rds.INFO).write_text(json.dumps(info, indent=2))
    (root / "meta" / "stats.json").write_text("{}")
    return root


# --------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    awm = _awm()
    root = tmp_path_factory.mktemp("train-recorded")
    ds = write_dataset(root / "dataset")
    out = root / "bundle"
    # Two micro-batches of 2: the reference of the two-process run below.
    rc = train_main(["--dataset", str(ds), "--out", str(out), "--size", "tiny", *STEPS, "--micro-batches", "2",
                     "--awm", str(awm), "--work", str(root / "work"), "--save-state", str(root / "state.pt")])
    assert rc == 0
    return {"root": root, "dataset": ds, "out": out, "state": root / "state.pt", "awm": awm}


def test_bundle_is_the_contract_and_runs_in_onnxruntime(trained):
    out = trained["out"]
    m = json.loads((out / "manifest.json").read_text())
    contract = load_contract()
    assert m["trained"] is True and m["variant"] == "lookahead" and m["model_config"] == "tiny"
    assert m["contract_version"] == contract["contract_version"]
    assert m["frame_cond"] == "hold"
    assert m["dataset"]["episodes"] == 2 and m["dataset"]["frames"] == 66 and m["dataset"]["fps"] == FPS
    assert m["dataset"]["camera"] == {"width": W, "height": H} and m["dataset"]["tasks"] == ["fill the bottle"]
    assert m["camera"]["frame_size"] is None  # not square: no single side to declare
    assert "python -m awm_models.train" in m["command"] and "--size tiny" in m["command"]
    for stage in ("autoencoder", "world_model", "policy"):
        assert m["training"][stage]["steps"] == 2 and m["training"][stage]["batch"] == 4
    for graph in profile_graphs("water"):
        g = m["graphs"][graph]
        data = (out / g["file"]).read_bytes()
        assert sha256_bytes(data) == g["sha256"] and g["trained"] is True
        validate_file(out / g["file"], graph)
        meta = {p.key: p.value for p in onnx.load(str(out / g["file"])).metadata_props}
        assert meta["awm.trained"] == "true"
    # The calibration is the recordings' own (awm calib audio over the dataset's WAVs).
    calib = (out / "calib.toml").read_text()
    assert 'format = "awm-calibration"' in calib and "file-000.wav" in calib and "file-001.wav" in calib
    assert m["calib"]["sha256"] == sha256_bytes((out / "calib.toml").read_bytes())
    training = json.loads((out / "training.json").read_text())
    assert training["train_config"]["ae_pitch_weight"] == 0.0  # no privileged labels
    # The bundled recipe's future dropout, also at the tiny size (so the two-process test below
    # checks that every rank drops the same samples).
    assert training["train_config"]["policy_future_dropout"] == 0.25
    assert training["world_size"] == 1 and training["micro_batches"] == 2
    assert training["policy_episodes"] == [0] and training["stages"]["latents"]["ticks"] == 66
    # One tick through ONNX Runtime: finite chunk of the contract's shape.
    d = m["dims"]
    rng = np.random.default_rng(0)
    s = load_sessions(out)
    res = ort_tick(s, rng.uniform(-1, 1, (1, 1, d["T_in"], d["M"])).astype(np.float32),
                   rng.standard_normal((1, 3, 224, 224)).astype(np.float32),
                   np.zeros((1, d["L_out"], d["C_f"]), np.float32),
                   rng.standard_normal((1, d["L_out"], d["C"])).astype(np.float32),
                   rng.standard_normal((1, d["H"], d["A"])).astype(np.float32),
                   m["default_steps"]["world_model_field"], m["default_steps"]["policy_field"],
                   tool_position=np.array([[0.45, 0.0, 0.28]], np.float32))
    # The policy reads the recorded state's tool position (the contract's optional input),
    # standardised around the recordings' median.
    assert wants_tool_position(s["policy_obs"])
    centre = training["tool_position"]["centre_m"]
    pos = np.concatenate([e.state[:, :3] for e in rds.load(trained["dataset"]).episodes])
    np.testing.assert_allclose(centre, np.median(pos, axis=0), atol=1e-3)  # torch's median: the lower middle
    chunk = np.asarray(res["actions"])
    assert chunk.shape == (1, d["H"], d["A"]) and np.isfinite(chunk).all()


def test_torchrun_two_processes_equal_one(trained):
    """`torchrun --nproc_per_node 2` (gloo, CPU), one micro-batch each, against the fixture's one
    process with two micro-batches of the same global batch: the same samples and the same noise
    per micro-batch, the gradient the mean over the same four samples. What differs is only the
    float32 summation order (gloo's all-reduce and a mean of two rank means, against one
    process's mean of two micro-batch means).

    Tolerance, max |weight difference| <= 1e-5: the rounding differences of ~1e-7 relative pass
    through AdamW, whose early steps move a weight by ~lr (1e-3) times m / sqrt(v), a ratio that
    magnifies rounding where a gradient component is near zero; the largest seen is 1.5e-6 (the
    autoencoder, which has no noise: the same as one process with one micro-batch against two).
    A run that got anything else wrong — other samples, or other noise for a sample (one process
    with one micro-batch, whose noise comes from one generator: 4e-3 in the world model and the
    policy field) — is off by a good part of lr, 100x the tolerance. The logged losses agree to
    1e-4 relative."""
    root = trained["root"]
    if shutil.which("torchrun") is None and not (Path(sys.executable).parent / "torchrun").exists():
        pytest.skip("torchrun is not installed")
    torchrun = shutil.which("torchrun") or str(Path(sys.executable).parent / "torchrun")
    out = root / "ddp-bundle"
    env = {**os.environ, "PYTHONPATH": str(PYDIR), "OMP_NUM_THREADS": "1"}
    r = subprocess.run([torchrun, "--standalone", "--nproc_per_node", "2", "-m", "awm_models.train",
                        "--dataset", str(trained["dataset"]), "--out", str(out), "--size", "tiny", *STEPS,
                        "--micro-batches", "1", "--awm", str(trained["awm"]), "--work", str(root / "ddp-work"),
                        "--save-state", str(root / "ddp-state.pt")],
                       cwd=PYDIR, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    one, two = torch.load(trained["state"]), torch.load(root / "ddp-state.pt")
    assert one.keys() == two.keys()
    worst = 0.0
    for mod in one:
        for k, v in one[mod].items():
            diff = float((v.float() - two[mod][k].float()).abs().max()) if v.numel() else 0.0
            worst = max(worst, diff)
            assert diff <= 1e-5, (mod, k, diff)
    a = json.loads((trained["out"] / "training.json").read_text())
    b = json.loads((out / "training.json").read_text())
    assert b["world_size"] == 2 and b["micro_batches"] == 1
    for stage in ("autoencoder", "world_model", "policy"):
        la = [p["loss"] for p in a["stages"][stage]["curve"]]
        lb = [p["loss"] for p in b["stages"][stage]["curve"]]
        assert len(la) == len(lb) == 2
        np.testing.assert_allclose(lb, la, rtol=1e-4, err_msg=stage)
    print(f"largest weight difference, 2 processes against 1: {worst:.2e}")


def test_daemon_replays_the_recording_through_the_bundle(trained):
    # `awm replay`: the daemon's own front end, tick and model loading on the recorded episode
    # with the trained bundle (and its calib.toml) — what a lab runs before deploying it.
    r = subprocess.run([str(trained["awm"]), "replay", str(trained["dataset"]), "--episode", "0", "--models",
                        str(trained["out"]), "--json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["frames"] == 36 and rep["model_ticks"] > 0 and rep["missed"] == 0, rep


@pytest.mark.parametrize("mode", ["train", "labels"])
def test_lagged_failure_is_imitated_unless_lagged_episodes_labels(tmp_path, mode):
    # Episode 1 is a failure recorded with a 300 ms teleop lag: by default the policy imitates it
    # (the labels are the operator's corrections), with `--lagged-episodes labels` it does not
    # (not in --policy-labels); the bundle's records say which and how many.
    awm = _awm()
    ds = write_dataset(tmp_path / "ds", [EPISODES[0], dict(EPISODES[1], lag_ms=300)])
    out = tmp_path / "bundle"
    rc = train_main(["--dataset", str(ds), "--out", str(out), "--size", "tiny", "--ae-steps", "1", "--wm-steps", "1",
                     "--policy-steps", "1", "--batch", "2", "--awm", str(awm), "--work", str(tmp_path / "work"),
                     "--lagged-episodes", mode])
    assert rc == 0
    training = json.loads((out / "training.json").read_text())
    m = json.loads((out / "manifest.json").read_text())
    assert m["dataset"]["lagged_episodes"] == 1 and training["dataset"]["lagged_episodes"] == 1
    lagged = training["policy_lagged_episodes"]
    assert lagged["mode"] == mode and lagged["lagged_in_dataset"] == 1
    if mode == "train":
        assert training["policy_episodes"] == [0, 1] and lagged["episodes"] == [1]
    else:
        assert training["policy_episodes"] == [0] and lagged["episodes"] == []


def test_written_dataset_passes_awm_dataset_check(tmp_path):
    # The test's writer follows the layout the Rust reader checks (so the trainer is tested on
    # what awm record writes, not on a private variant of it).
    awm = _awm()
    ds = write_dataset(tmp_path / "ds")
    r = subprocess.run([str(awm), "dataset", "check", str(ds)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_realtime_size_takes_the_bundled_recipes_policy_settings():
    tc = train_config("realtime", None, None, None, None, None, 0, None)
    assert (tc.policy_obs_depth, tc.policy_future_dropout, tc.ae_pitch_weight, tc.release_weight) == (2, 0.25, 1.0, 1.0)
    assert train_config("tiny", None, None, None, None, None, 0, None).ae_pitch_weight == 0.0
    assert train_config("realtime", None, None, None, None, None, 0, None, ae_pitch_weight=0.0).ae_pitch_weight == 0.0
    assert tc.policy_cfg.policy_obs.depth == 2
    tc = train_config("realtime", None, None, None, None, None, 0, None, policy_obs_depth=0, policy_future_dropout=0.0)
    assert (tc.policy_obs_depth, tc.policy_future_dropout) == (0, 0.0)
    assert tc.policy_cfg.policy_obs.depth == tc.cfg.policy_obs.depth
    with pytest.raises(ValueError, match="policy-obs-depth -1"):
        train_config("tiny", None, None, None, None, None, 0, None, policy_obs_depth=-1)
    with pytest.raises(ValueError, match="policy_future_dropout 1"):
        train_config("tiny", None, None, None, None, None, 0, None, policy_future_dropout=1.0)


def test_policy_keys_drop_whole_samples_at_the_given_rate():
    ticks = np.array([3, 7, 11, 40])
    keys = policy_keys(np.random.default_rng(0), ticks, 4000, 0.25)
    assert keys.shape == (4000, 2) and set(np.unique(keys[:, 0])) == set(ticks.tolist())
    assert set(np.unique(keys[:, 1])) == {0, 1}
    assert abs(keys[:, 1].mean() - 0.25) < 0.03
    # The same generator state gives the same keys (what every rank relies on).
    np.testing.assert_array_equal(keys, policy_keys(np.random.default_rng(0), ticks, 4000, 0.25))
    assert not policy_keys(np.random.default_rng(0), ticks, 100, 0.0)[:, 1].any()
    fut = torch.randn(4, 3, 5)
    out = drop_futures(fut, np.array([0, 1, 0, 1]))
    assert torch.equal(out[[0, 2]], fut[[0, 2]]) and not out[[1, 3]].any()


def test_change_weights_mark_the_chunks_that_hold_a_press_or_a_release():
    # Four ticks' chunks of 4 steps, vz only: holding, a release inside the chunk, retracting,
    # a press inside the chunk; a small wobble is not a change.
    vz = [[0.05, 0.05, 0.05, 0.05], [0.05, 0.05, -0.05, -0.05], [-0.05, -0.05, -0.05, -0.05],
          [0.0, 0.0, 0.05, 0.05], [0.05, 0.049, 0.051, 0.05]]
    acts = torch.zeros(len(vz), 4, 6)
    acts[:, :, 2] = torch.tensor(vz)
    scale = [0.03] * 6
    np.testing.assert_array_equal(change_weights(acts, scale, 4.0), [1, 4, 1, 4, 1])
    np.testing.assert_array_equal(change_weights(acts, scale, 1.0), [1, 1, 1, 1, 1])
    # The weighted draw follows the weights: ticks 1 and 3 carry 8 of 11 parts.
    w = change_weights(acts, scale, 4.0)
    keys = policy_keys(np.random.default_rng(1), np.arange(5), 20000, 0.0, w / w.sum())
    assert abs(np.isin(keys[:, 0], [1, 3]).mean() - 8 / 11) < 0.02


def test_change_weight_below_one_is_refused(tmp_path, capsys):
    rc = train_run(["--dataset", str(tmp_path), "--out", str(tmp_path / "b"), "--change-weight", "0.5"])
    assert rc == 2 and "--change-weight 0.5" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------------
# The data path and bad input
# --------------------------------------------------------------------------------------------------
def test_chunks_are_the_recorded_actions_at_the_chunk_step():
    a = np.arange(5 * 6, dtype=np.float32).reshape(5, 6)
    c = chunk_actions(a, 20, 4)  # 20 fps: the 50 ms step is one frame
    np.testing.assert_array_equal(c[1, :4], np.concatenate([a[1:5], np.zeros((0, 6))]))
    np.testing.assert_array_equal(c[3, 2:], 0.0)  # past the last frame: stopped
    c = chunk_actions(a, 40, 2)  # 40 fps: two frames a step
    np.testing.assert_array_equal(c[0, 1], a[2])
    c = chunk_actions(a, 10, 2)  # 10 fps: half a frame a step, interpolated
    np.testing.assert_allclose(c[0, 1], (a[0] + a[1]) / 2)


def test_audio_position_skips_recorded_gaps(tmp_path):
    ds = rds.load(write_dataset(tmp_path / "ds"))
    e0, e1 = ds.episodes
    # Episode 0: no gap; frame 0 is LEAD_S after the first sample.
    assert rds.audio_position(e0, e0.monotonic_ns[:1])[0] == pytest.approx(LEAD_S * RATE)
    # Episode 1: 2400 samples missing at WAV sample 24000 (0.5 s): later frames are 2400 earlier
    # in the WAV, earlier ones where the clock says.
    pos = rds.audio_position(e1, e1.monotonic_ns)
    assert pos[0] == pytest.approx(LEAD_S * RATE)
    assert pos[-1] == pytest.approx((LEAD_S + 29 / FPS) * RATE - 2_400)
    mid = rds.audio_position(e1, np.array([e1.first_sample_ns + 510_000_000]))[0]  # inside the gap
    assert mid == pytest.approx(24_000)
    assert e1.images[0].shape == (H, W, 3) and e1.images[0].dtype == np.uint8


def _bad(tmp_path, **change):
    eps = [dict(EPISODES[0]), dict(EPISODES[1], **change)]
    return write_dataset(tmp_path / "ds", eps)


def test_missing_wav_names_the_file(tmp_path):
    root = _bad(tmp_path, no_wav=True)
    with pytest.raises(DatasetError, match=r"file-001\.wav: awm/audio/path: missing \(episode 1"):
        rds.load(root)


def test_no_action_column_names_the_field(tmp_path):
    root = _bad(tmp_path, drop_action=True)
    with pytest.raises(DatasetError, match=r"meta/info\.json: features\.action: missing"):
        rds.load(root)
    # A data file without the column, with info.json still listing it.
    info = json.loads((root / rds.INFO).read_text())
    info["features"]["action"] = {"dtype": "float32", "shape": [6], "names": TWIST_NAMES}
    (root / rds.INFO).write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"data/chunk-000/file-001\.parquet: action: no such column"):
        rds.load(root)


def test_episode_without_frames_names_the_episode(tmp_path, capsys):
    root = _bad(tmp_path, empty=True)
    with pytest.raises(DatasetError, match=r"meta/episodes/chunk-000/file-000\.parquet: length: episode 1 has no frames"):
        rds.load(root)
    # The command line (`python -m awm_models.train` runs `run`) says the same and exits 2
    # before any training.
    rc = train_run(["--dataset", str(root), "--out", str(tmp_path / "b"), "--size", "tiny", "--awm", "/nonexistent"])
    err = capsys.readouterr().err
    assert rc == 2 and "length: episode 1 has no frames" in err, err
    assert not (tmp_path / "b").exists()


def test_truncated_wav_names_the_file(tmp_path):
    root = write_dataset(tmp_path / "ds")
    wav = root / "audio" / "chunk-000" / "file-001.wav"
    wav.write_bytes(wav.read_bytes()[:-4000])
    with pytest.raises(DatasetError, match=r"file-001\.wav: frames: .*truncated"):
        rds.load(root)


# --------------------------------------------------------------------------------------------------
# Episodes recorded with a teleop lag (awm/teleop/lag_ms)
# --------------------------------------------------------------------------------------------------
def test_lag_column_is_read_and_absent_means_no_lag(tmp_path):
    # Recorded before the column: no such column, no lag.
    old = write_dataset(tmp_path / "old")
    assert rds.LAG_MS not in pq.read_table(old / rds.EPISODES).column_names
    ds = rds.load(old)
    assert [e.lag_ms for e in ds.episodes] == [0, 0] and ds.summary()["lagged_episodes"] == 0
    new = write_dataset(tmp_path / "new", [EPISODES[0], dict(EPISODES[1], lag_ms=450)])
    assert pq.read_table(new / rds.EPISODES).schema.field(rds.LAG_MS).type == pa.int64()
    ds = rds.load(new)
    assert [e.lag_ms for e in ds.episodes] == [0, 450] and ds.summary()["lagged_episodes"] == 1
    # The largest lag accepted.
    assert rds.load(write_dataset(tmp_path / "max", [EPISODES[0], dict(EPISODES[1], lag_ms=2_000)])
                    ).episodes[1].lag_ms == 2_000


@pytest.mark.parametrize("value, what", [
    (None, "episode 1: null"), (-1, "episode 1: -1 ms: outside 0..2000"),
    (2_001, "episode 1: 2001 ms: outside 0..2000"),
    # A fraction makes the column float (the recorder writes int64): refused, the value named.
    (250.5, r"double column, not an integer number of milliseconds \(int64\) \(episode 1: 250\.5\)")])
def test_bad_lag_names_the_field(tmp_path, value, what):
    root = _bad(tmp_path, lag_ms=value)
    with pytest.raises(DatasetError, match=r"meta/episodes/chunk-000/file-000\.parquet: awm/teleop/lag_ms: " + what):
        rds.load(root)


def test_lagged_actions_are_the_command_of_lag_ago():
    # Irregular frame times (ms after t_0, a CLOCK_MONOTONIC-sized start) and a distinct command
    # per frame and axis.
    t_ms = np.array([0, 50, 100, 160, 200, 250, 330, 350, 400, 450])
    mono = 987_654_321_000 + t_ms * 1_000_000
    a = (np.arange(10)[:, None] ** 2 * np.arange(1, 7)[None, :]).astype(np.float32)
    assert lagged_actions(a, mono, 0) is a  # no lag: the recorded command itself
    # 150 ms: frame 7 (350 ms) executes frame 4's command (200 ms); frame 8 (400 ms) frame 5's
    # (250 ms); frames before t_0 + 150 ms hold the first command.
    lag = lagged_actions(a, mono, 150)
    assert lag.shape == a.shape and lag.dtype == np.float32
    np.testing.assert_array_equal(lag[:3], np.broadcast_to(a[0], (3, 6)))
    np.testing.assert_array_equal(lag[7], a[4])
    np.testing.assert_array_equal(lag[8], a[5])
    # Between frames, linear on the time axis: frame 3 (160 ms) at 10 ms, a fifth of the way to
    # frame 1; frame 9 (450 ms) at 300 ms, 5/8 of the way from frame 5 (250) to 6 (330).
    np.testing.assert_allclose(lag[3], a[0] + (a[1] - a[0]) * 0.2, rtol=1e-6)
    np.testing.assert_allclose(lag[9], a[5] + (a[6] - a[5]) * 50 / 80, rtol=1e-6)
    # Longer than the episode: every frame holds the first command (nothing from before t_0).
    np.testing.assert_array_equal(lagged_actions(a, mono, 2_000), np.broadcast_to(a[0], a.shape))
    with pytest.raises(ValueError, match="lag_ms -1"):
        lagged_actions(a, mono, -1)


def test_frame_condition_of_a_lagged_episode_is_the_lagged_command(tmp_path):
    cfg = train_config("tiny", None, None, None, None, None, 0, None).cfg
    ds = rds.load(write_dataset(tmp_path / "ds", [dict(EPISODES[0], lag_ms=200), EPISODES[1]]))
    ep = ds.episodes[0]
    feats = np.zeros((200, cfg.n_mels), np.float32)
    d = episode_data(ep, feats, FPS, cfg)
    plain = episode_data(dataclasses.replace(ep, lag_ms=0), feats, FPS, cfg)
    lagged = lagged_actions(ep.action, ep.monotonic_ns, 200)
    # 200 ms at 20 fps is 4 frames: the command executed at frame i is the operator's of frame
    # i - 4, the first one before.
    np.testing.assert_array_equal(lagged[4:], ep.action[:-4])
    np.testing.assert_array_equal(lagged[:4], np.broadcast_to(ep.action[0], (4, 6)))
    # The policy's chunks stay the recorded, unlagged command, lagged or not.
    np.testing.assert_array_equal(d.actions, chunk_actions(ep.action, FPS, cfg.horizon))
    np.testing.assert_array_equal(plain.actions, d.actions)
    # "hold": every token of frame i's condition is the command executed at frame i (the previous
    # frame's chunk one frame on), zero at frame 0 (no previous chunk).
    assert d.frame_cond.shape == (ep.n_frames, cfg.l_out, 6)
    assert not d.frame_cond[0].any()
    np.testing.assert_array_equal(d.frame_cond[1:], np.broadcast_to(lagged[1:, None], d.frame_cond[1:].shape))
    np.testing.assert_array_equal(plain.frame_cond[1:],
                                  np.broadcast_to(ep.action[1:, None], plain.frame_cond[1:].shape))
    assert not np.array_equal(d.frame_cond, plain.frame_cond)  # the lag moves the press and the release
    assert d.meta["lag_ms"] == 200 and plain.meta["lag_ms"] == 0


def test_policy_episode_selection_of_lagged_episodes(tmp_path):
    cfg = train_config("tiny", None, None, None, None, None, 0, None).cfg
    specs = [dict(label="success"), dict(label="failure"), dict(label="failure", lag_ms=300),
             dict(label="device_lost", lag_ms=300), dict(label="success", lag_ms=300), dict(label="unlabelled")]
    ds = rds.load(write_dataset(tmp_path / "ds", [dict(frames=6, gaps=[], **s) for s in specs]))
    eps = [episode_data(e, np.zeros((80, cfg.n_mels), np.float32), FPS, cfg) for e in ds.episodes]
    labels = ("success", "unlabelled")
    # train (the default): the lagged failure too; the unlagged failure and the lagged
    # device_lost not.
    assert policy_episode_indices(eps, labels) == [0, 2, 4, 5]
    assert policy_episode_indices(eps, labels, "train") == [0, 2, 4, 5]
    # labels: lagged episodes selected by --policy-labels like the others.
    assert policy_episode_indices(eps, labels, "labels") == [0, 4, 5]
    assert policy_episode_indices(eps, ("success", "failure"), "labels") == [0, 1, 2, 4]
    # A lagged device_lost is never imitated under train, even when its label is asked for.
    assert policy_episode_indices(eps, ("device_lost",), "train") == [2]
    # Episodes without a lag in their meta (the simulator's) are selected by label alone.
    sim = [dataclasses.replace(eps[1], meta={"label": "failure"}), dataclasses.replace(eps[0], meta={"label": "success"})]
    assert policy_episode_indices(sim, labels) == [1]
    with pytest.raises(ValueError, match="--lagged-episodes 'all'"):
        policy_episode_indices(eps, labels, "all")


def test_lagged_episodes_flag(tmp_path, capsys):
    base = ["--dataset", str(tmp_path), "--out", str(tmp_path / "b")]
    assert train_parse(base).lagged_episodes == "train"
    assert train_parse(base + ["--lagged-episodes", "labels"]).lagged_episodes == "labels"
    with pytest.raises(SystemExit):
        train_parse(base + ["--lagged-episodes", "all"])
    assert "invalid choice: 'all'" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------------
# The label-free pitch auxiliary (--ae-pitch-weight)
# --------------------------------------------------------------------------------------------------
def test_feature_pitch_labels_are_the_features_own_resonance():
    from types import SimpleNamespace

    from awm_models import water_check as wc
    from awm_models.train.stages import feature_pitch_labels
    from awm_models.water.data import LOG_PITCH_CENTRE

    t_in, n, t_out = 4, 6, 3
    rng = np.random.default_rng(0)
    padded = rng.uniform(-1, -0.5, (t_in + n + t_out, 128)).astype(np.float32)
    # Frame 2 holds a resonance at candidate 40: its 1st, 3rd and 5th harmonics' bins are loud.
    k = 40
    f0 = float(wc.PITCH_CANDIDATES_HZ[k])
    for b in (wc._B1[k], wc._B3[k], wc._B5[k] if wc._HAS5[k] else None):
        if b is not None:
            padded[t_in + 2, int(np.floor(b)): int(np.floor(b)) + 2] = 1.0
    lab = feature_pitch_labels(SimpleNamespace(padded=padded, n_frames=n), t_in)
    assert lab.shape == (t_in + n + t_out,)
    assert np.isnan(lab[:t_in]).all() and np.isnan(lab[t_in + n:]).all()
    assert np.isfinite(lab[t_in: t_in + n]).all()
    np.testing.assert_allclose(lab[t_in: t_in + n], np.log(wc.pitch_hz(padded[t_in: t_in + n])) - LOG_PITCH_CENTRE,
                               rtol=0, atol=1e-6)
    # Candidates a few Hz apart share mel bins: the label is that resonance within a few percent.
    assert abs(np.exp(lab[t_in + 2] + LOG_PITCH_CENTRE) / f0 - 1) < 0.05, np.exp(lab[t_in + 2] + LOG_PITCH_CENTRE)


def test_ae_pitch_weight_adds_the_regression_and_trains_its_head():
    from awm_models.train.stages import AutoencoderObjective
    from awm_models.water.models import MODEL_CONFIGS, build_models

    cfg = MODEL_CONFIGS["tiny"]
    m = build_models(cfg, 0, 10.0, "residual")
    spec = torch.randn(2, 1, cfg.t_out, cfg.n_mels)
    pitch = torch.full((2, cfg.l_out), 0.5)
    pitch[1, 0] = float("nan")  # a token without a label is ignored
    gen = torch.Generator().manual_seed(0)
    plain = AutoencoderObjective(m["audio_encoder"], m["audio_decoder"])
    with_pitch = AutoencoderObjective(m["audio_encoder"], m["audio_decoder"], 1.0, head_seed=3)
    rec = plain([(spec, gen)])
    total = with_pitch([((spec, pitch), gen)])
    assert torch.isfinite(total) and float(total.detach()) > float(rec.detach())
    total.backward()
    assert with_pitch.head.weight.grad is not None and float(with_pitch.head.weight.grad.abs().sum()) > 0
    assert not hasattr(plain, "head")
    # The CLI: recorded in training.json; a negative weight refused.
    tc = train_config("tiny", None, None, None, None, None, 0, None, ae_pitch_weight=0.5)
    assert tc.ae_pitch_weight == 0.5
    with pytest.raises(ValueError, match="ae-pitch-weight -1"):
        train_config("tiny", None, None, None, None, None, 0, None, ae_pitch_weight=-1.0)


def test_training_with_the_pitch_auxiliary_records_it(tmp_path):
    awm = _awm()
    ds = write_dataset(tmp_path / "ds")
    out = tmp_path / "bundle"
    rc = train_main(["--dataset", str(ds), "--out", str(out), "--size", "tiny", "--ae-steps", "2", "--wm-steps", "1",
                     "--policy-steps", "1", "--batch", "2", "--awm", str(awm), "--work", str(tmp_path / "work"),
                     "--ae-pitch-weight", "1"])
    assert rc == 0
    training = json.loads((out / "training.json").read_text())
    assert training["autoencoder_pitch"]["weight"] == 1.0
    assert training["train_config"]["ae_pitch_weight"] == 1.0
