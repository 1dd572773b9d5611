"""awm_view (issue 23, "A live view"): a small dataset in the awm-record layout (record/README.md)
and a replay folder written here, viewed with --save and --png; the saved .rrd read back with
rerun-sdk's own reader (rerun.chunk.RrdReader): the entities and their row counts; the PNG's size;
--live against publishers of this test on the daemon's services: the .rrd holds audio, camera
and twist rows; and bad input named."""

import ctypes
import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
rr = pytest.importorskip("rerun", reason="rerun-sdk missing: run scripts/setup-python")
from PIL import Image  # noqa: E402

REPO = Path(__file__).resolve().parents[3]
PYDIR = REPO / "view" / "python"
AWM_BIN = Path(os.environ.get("AWM_BIN", REPO / "target" / "debug" / "awm"))
FPS, W, H, RATE = 20, 112, 112, 48_000  # 112 x 112: the bundled water models' camera (awm replay)
FRAMES = [30, 80]
TASK = "fill the bottle"
TWIST = ["vx", "vy", "vz", "wx", "wy", "wz"]
STATE = ["x", "y", "z", "theta_x", "theta_y", "theta_z"] + TWIST


def _awm() -> Path:
    if not AWM_BIN.exists():
        pytest.skip(f"not built: {AWM_BIN} — run `cargo build -p awm-tasks --bin awm` (or set AWM_BIN)")
    return AWM_BIN


def _floats(a: np.ndarray):
    return pa.array([[float(x) for x in row] for row in a], pa.list_(pa.float32()))


def _f32_wav(path: Path, x: np.ndarray) -> None:
    data = x.astype("<f4").tobytes()
    fmt = (3).to_bytes(2, "little") + (1).to_bytes(2, "little") + RATE.to_bytes(4, "little") + \
        (RATE * 4).to_bytes(4, "little") + (4).to_bytes(2, "little") + (32).to_bytes(2, "little")
    body = b"WAVE" + b"fmt " + len(fmt).to_bytes(4, "little") + fmt + b"data" + len(data).to_bytes(4, "little") + data
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"RIFF" + len(body).to_bytes(4, "little") + body)


def make_dataset(root: Path, frames=FRAMES) -> Path:
    """Two episodes: frames at 20 Hz on CLOCK_MONOTONIC, a chirp in the WAV from 0.1 s before frame
    0, images whose brightness follows the frame index, a distinct action and executed twist."""
    rows, index0 = [], 0
    for e, n in enumerate(frames):
        start = 5_000_000_000 + 20_000_000_000 * e
        mono = start + np.arange(n, dtype=np.int64) * (1_000_000_000 // FPS)
        t = np.arange(n) / FPS
        action = np.zeros((n, 6), np.float32)
        action[:, 2] = -0.05 + 0.1 * (t > 0.7)
        executed = 0.5 * action
        state = np.zeros((n, 12), np.float32)
        state[:, :3] = [0.4, 0.0, 0.3]
        state[:, 2] += np.cumsum(executed[:, 2]) / FPS
        state[:, 6:] = executed
        pngs = []
        for i in range(n):
            buf = io.BytesIO()
            Image.fromarray(np.full((H, W, 3), 8 * i % 256, np.uint8)).save(buf, format="PNG")
            pngs.append({"bytes": buf.getvalue(), "path": None})
        table = pa.table({
            "observation.state": _floats(state), "action": _floats(action),
            "observation.images.camera": pa.array(pngs, pa.struct([("bytes", pa.binary()), ("path", pa.string())])),
            "timestamp": pa.array(t.astype(np.float32)), "frame_index": pa.array(np.arange(n, dtype=np.int64)),
            "episode_index": pa.array(np.full(n, e, np.int64)), "index": pa.array(index0 + np.arange(n, dtype=np.int64)),
            "task_index": pa.array(np.zeros(n, np.int64)), "awm.executed_twist": _floats(executed),
            "awm.arm_mode": pa.array(np.full(n, 2, np.int64)), "awm.monotonic_ns": pa.array(mono)})
        data = root / "data" / "chunk-000" / f"file-{e:03d}.parquet"
        data.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, data, compression="none")
        total = int((n / FPS + 0.2) * RATE)
        ts = np.arange(total) / RATE
        _f32_wav(root / f"audio/chunk-000/file-{e:03d}.wav", 0.3 * np.sin(2 * np.pi * (300 + 800 * ts) * ts))
        rows.append({"episode_index": e, "tasks": [TASK], "length": n, "data/chunk_index": 0, "data/file_index": e,
                     "dataset_from_index": index0, "dataset_to_index": index0 + n,
                     "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                     "awm/label": ["success", "failure"][e], "awm/start_monotonic_ns": int(mono[0]),
                     "awm/audio/path": f"audio/chunk-000/file-{e:03d}.wav", "awm/audio/sample_rate": RATE,
                     "awm/audio/first_sample_ns": int(start - 100_000_000), "awm/audio/frames": total,
                     "awm/audio/dropped_samples": 0, "awm/audio/gaps": "[]", "awm/dropped/frames": 0,
                     "awm/dropped/camera": 0, "awm/dropped/arm_state": 0, "awm/dropped/teleop": 0,
                     "awm/dropped/executed": 0})
        index0 += n
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), root / "meta/episodes/chunk-000/file-000.parquet", compression="none")
    pq.write_table(pa.table({"task_index": pa.array([0], pa.int64()), "__index_level_0__": pa.array([TASK])}),
                   root / "meta/tasks.parquet", compression="none")
    f = lambda dtype, shape, names=None: {"dtype": dtype, "shape": shape, "names": names}  # noqa: E731
    info = {"codebase_version": "v3.0", "robot_type": "kinova_gen3", "total_episodes": len(frames),
            "total_frames": index0, "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200, "fps": FPS, "splits": {"train": f"0:{len(frames)}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "video_path": None,
            "features": {"observation.state": f("float32", [12], STATE), "action": f("float32", [6], TWIST),
                         "observation.images.camera": f("image", [H, W, 3], ["height", "width", "channels"]),
                         "timestamp": f("float32", [1]), "frame_index": f("int64", [1]),
                         "episode_index": f("int64", [1]), "index": f("int64", [1]), "task_index": f("int64", [1]),
                         "awm.executed_twist": f("float32", [6], TWIST), "awm.arm_mode": f("int64", [1]),
                         "awm.monotonic_ns": f("int64", [1])},
            "awm": {"version": 1, "image_width": W, "image_height": H,
                    "audio": {"path": "audio/chunk-{chunk_index:03d}/file-{file_index:03d}.wav",
                              "sample_rate": RATE, "channels": 1, "format": "f32"},
                    "interrupted_episodes": 0, "description": "awm_view test"}}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    return root


def make_replay(root: Path, ticks=(0, 4, 8, 12), t_out=16) -> Path:
    """What `awm replay --record` writes: features.npy, predictions.npy, predictions.csv."""
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    np.save(root / "features.npy", rng.uniform(-1, 1, (200, 128)).astype(np.float32))
    np.save(root / "predictions.npy", rng.uniform(-1, 1, (len(ticks), t_out, 128)).astype(np.float32))
    lines = ["row,tick,deadline_s,frames_written"] + [f"{i},{k},{k / FPS:.6},{5 * k + 10}" for i, k in enumerate(ticks)]
    (root / "predictions.csv").write_text("\n".join(lines) + "\n")
    return root


def run_view(*args, check=True, timeout=60):
    env = dict(os.environ, PYTHONPATH=str(PYDIR))
    r = subprocess.run([sys.executable, "-m", "awm_view", *map(str, args)], capture_output=True, text=True,
                       env=env, timeout=timeout)
    if check:
        assert r.returncode == 0, f"exit {r.returncode}\nstdout:\n{r.stdout}\nstderr:\n{r.stderr}"
    return r


def read_rrd(path: Path) -> tuple[dict, dict]:
    """Rows per entity and the timelines seen per entity, through rerun-sdk's own reader."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    assert len(reader.recordings()) == 1
    rows, timelines = {}, {}
    for chunk in reader.stream():
        e = chunk.entity_path.lstrip("/")
        if chunk.is_static:
            rows.setdefault(e, 0)
            timelines.setdefault(e, set())
            if e in ("episode",):
                rows[e] += chunk.num_rows
            continue
        rows[e] = rows.get(e, 0) + chunk.num_rows
        timelines.setdefault(e, set()).update(chunk.timeline_names)
    return rows, timelines


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("view") / "dataset")


def _ort_env() -> dict:
    env = dict(os.environ)
    if not env.get("ORT_DYLIB_PATH"):
        r = subprocess.run([str(REPO / "scripts" / "setup-python"), "--print-ort-dylib"], capture_output=True,
                           text=True, timeout=600)
        assert r.returncode == 0, r.stderr
        env["ORT_DYLIB_PATH"] = r.stdout.strip().splitlines()[-1]
    return env


def test_recorded_episode_with_its_replay(dataset, tmp_path):
    """Episode 1 through the real `awm replay --record` with the bundled water models, then viewed."""
    awm = _awm()
    rep = tmp_path / "replay"
    r = subprocess.run([str(awm), "replay", str(dataset), "--episode", "1", "--record", str(rep),
                        "--record-every", "4"], capture_output=True, text=True, env=_ort_env(), timeout=300)
    assert r.returncode == 0, r.stderr
    ticks = [int(line.split(",")[1]) for line in (rep / "predictions.csv").read_text().splitlines()[1:]]
    assert len(ticks) >= 5, f"too few model ticks recorded: {ticks}"
    rrd, png = tmp_path / "ep1.rrd", tmp_path / "ep1.png"
    r = run_view(dataset, "--episode", 1, "--replay", rep, "--save", rrd, "--png", png, "--awm", awm)
    out = json.loads(r.stdout.strip().splitlines()[-1])
    n = FRAMES[1]
    rows, timelines = read_rrd(rrd)
    for e in ("audio/spectrogram", "camera", "commands/action", "commands/executed", "arm/pose", "arm/twist",
              "arm/mode"):
        assert rows.get(e) == n, (e, rows)
        assert {"monotonic", "frame"} <= timelines[e], (e, timelines[e])
    assert rows["world_model/predicted"] == rows["world_model/heard"] == len(ticks)
    assert rows["episode"] == 1
    assert out["rows"]["camera"] == n and out["saved"] == str(rrd)
    # The predictions sit at their ticks on the frame timeline.
    from rerun.chunk import RrdReader

    frames = []
    for chunk in RrdReader(rrd).stream():
        if chunk.entity_path.lstrip("/") == "world_model/predicted" and not chunk.is_static:
            b = chunk.to_record_batch()
            frames += b.column(b.schema.names.index("frame")).to_pylist()
    assert sorted(frames) == ticks
    # The viewer's own loader accepts the file (`rerun rrd verify`, the CLI in the wheel).
    cli = Path(sys.executable).with_name("rerun")
    if not cli.exists():
        pytest.skip(f"{cli}: rerun-sdk's CLI missing")
    v = subprocess.run([str(cli), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert v.returncode == 0 and "verified without error" in v.stdout + v.stderr, v.stdout + v.stderr
    with Image.open(png) as im:
        assert im.size == (1200, 900)
        a = np.asarray(im.convert("RGB"))
    assert a.std() > 10  # not a blank canvas


def test_rrd_holds_the_recorded_values(dataset, tmp_path):
    """The commands, the times and the camera bytes are the episode's, not just the right count."""
    awm = _awm()
    rrd = tmp_path / "ep0.rrd"
    run_view(dataset, "--save", rrd, "--awm", awm)
    from rerun.chunk import RrdReader

    t = pq.read_table(dataset / "data/chunk-000/file-000.parquet")
    want_action = np.array(t.column("action").to_pylist(), np.float64)
    want_ns = np.array(t.column("awm.monotonic_ns").to_pylist(), np.int64)
    got_vals, got_ns, cam = [], [], 0
    for chunk in RrdReader(rrd).stream():
        if chunk.entity_path.lstrip("/") == "commands/action" and not chunk.is_static:
            b = chunk.to_record_batch()
            names = b.schema.names
            col = next(c for c in names if c.endswith("Scalars:scalars"))
            got_vals += [list(v) for v in b.column(names.index(col)).to_pylist()]
            got_ns += [int(x) for x in b.column(names.index("monotonic")).cast(pa.int64()).to_pylist()]
        if chunk.entity_path.lstrip("/") == "camera" and not chunk.is_static:
            cam += chunk.num_rows
    order = np.argsort(got_ns)
    np.testing.assert_array_equal(np.array(got_ns)[order], want_ns)
    np.testing.assert_allclose(np.array(got_vals)[order], want_action, rtol=0, atol=0)
    assert cam == FRAMES[0]


def test_bad_input_is_named(dataset, tmp_path, capsys):
    awm = _awm()
    from awm_view.cli import main

    def view(*args):
        rc = main([str(a) for a in args])
        return rc, capsys.readouterr().err

    x = tmp_path / "x.rrd"
    rc, err = view(dataset, "--episode", 7, "--save", x, "--awm", awm)
    assert rc == 1 and "episode_index" in err and "no episode 7" in err, err
    rc, err = view(tmp_path / "nothing", "--save", x, "--awm", awm)
    assert rc == 1 and "meta/info.json" in err, err
    rc, err = view(dataset, "--replay", tmp_path / "noreplay", "--save", x, "--awm", awm)
    assert rc == 1 and "noreplay/features.npy: missing" in err, err
    rep = make_replay(tmp_path / "short")
    (rep / "predictions.csv").write_text("row,tick,deadline_s,frames_written\n0,0,0.0,0\n")
    rc, err = view(dataset, "--replay", rep, "--save", x, "--awm", awm)
    assert rc == 1 and "predictions.csv: rows: 1, predictions.npy has 4" in err, err
    rc, err = view(dataset, "--save", x, "--awm", tmp_path / "no-awm")
    assert rc == 1 and "no awm binary" in err, err
    rc, err = view()
    assert rc == 2 and "DIR or --live" in err, err
    rc, err = view("--live", "--png", tmp_path / "x.png")
    assert rc == 2 and "--png" in err, err


# --------------------------------------------------------------------------------------------------
# --live
# --------------------------------------------------------------------------------------------------
def test_live_logs_audio_camera_and_twist(tmp_path):
    pytest.importorskip("iceoryx2", reason="iceoryx2 missing: run scripts/setup-python")
    sys.path.insert(0, str(REPO / "ipc" / "python"))
    import awm_ipc as ipc

    root, ns = str(tmp_path / "iox2"), "viewtest"
    node = ipc.open_node(root, "view-test-daemon")
    pubs = {k: ipc.open_service(node, ns, k).publisher_builder() for k in ("twist", "audio")}
    pubs = {k: b.create() for k, b in pubs.items()}
    cam = ipc.open_service(node, ns, "camera").publisher_builder().initial_max_slice_len(W * H * 3).create()
    ready = tmp_path / "ready"
    rrd = tmp_path / "live.rrd"
    env = dict(os.environ, PYTHONPATH=str(PYDIR))
    proc = subprocess.Popen([sys.executable, "-m", "awm_view", "--live", "--seconds", "3", "--root", root,
                             "--namespace", ns, "--save", str(rrd), "--ready-file", str(ready)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 120  # generous: CI runs this suite at nice 19 beside cargo test
        while not ready.exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the viewer did not subscribe in 120 s"
            time.sleep(0.02)
        sent = {"twist": 0, "audio": 0, "camera": 0}
        seq = 0

        def header(msg, kind):
            nonlocal seq
            msg.header.schema_version, msg.header.kind = ipc.SCHEMA_VERSION, kind
            msg.header.timestamp_ns, msg.header.sequence = time.monotonic_ns(), seq
            seq += 1

        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            tw = ipc.TwistCommand()
            header(tw, ipc.KIND_TWIST_COMMAND)
            tw.linear[2], tw.frame = -0.02, 1
            pubs["twist"].send_copy(tw)
            sent["twist"] += 1
            for _ in range(2):
                a = ipc.AudioChunk()
                header(a, ipc.KIND_AUDIO_CHUNK)
                a.sample_rate_hz, a.count = RATE, 1024
                np.ctypeslib.as_array(a.samples)[:] = 0.1 * np.sin(np.arange(1024) * 0.05)
                pubs["audio"].send_copy(a)
                sent["audio"] += 1
            h = ipc.CameraFrameHeader()
            header(h, ipc.KIND_CAMERA_FRAME)
            h.width, h.height, h.stride, h.format, h.byte_len = W, H, W * 3, 1, W * H * 3
            px = np.full(W * H * 3, sent["camera"] % 256, np.uint8).tobytes()
            s = cam.loan_slice_uninit(W * H * 3)
            ctypes.memmove(s.payload_ptr, px, len(px))
            ctypes.memmove(s.user_header_ptr, ctypes.byref(h), ctypes.sizeof(h))
            s.assume_init().send()
            sent["camera"] += 1
            time.sleep(0.05)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    rows, timelines = read_rrd(rrd)
    # What the viewer received it logged, one row a message. Safe overflow lets a viewer that falls
    # behind (a busy machine) lose the oldest samples instead of slowing the publisher, so the
    # counts are bounded by what was sent, not equal to it.
    got = summary["rows"]["received"]
    for svc, entity in (("twist", "commands/executed"), ("audio", "audio/level_dbfs"), ("camera", "camera")):
        assert 1 <= got[svc] <= sent[svc], (svc, got, sent)
        assert rows.get(entity) == got[svc] == summary["rows"][entity], (entity, rows, got)
        assert "monotonic" in timelines[entity]
    assert rows.get("audio/spectrogram_numpy", 0) >= 1, rows
    assert rows.get("telemetry/lateness_ms", 0) == 0  # nothing published there


# --------------------------------------------------------------------------------------------------
# `awm view` (tasks/src/bin/awm/view.rs)
# --------------------------------------------------------------------------------------------------
def _awm_with_view() -> Path:
    awm = _awm()
    r = subprocess.run([str(awm), "view", "--help"], capture_output=True, text=True, timeout=60)
    if "unrecognized subcommand" in r.stderr:
        pytest.skip(f"{awm} predates `awm view`: run `cargo build -p awm-tasks --bin awm`")
    return awm


def test_awm_view_runs_the_package_with_the_venv(dataset, tmp_path):
    awm = _awm_with_view()
    rrd = tmp_path / "awm.rrd"
    env = {k: v for k, v in os.environ.items() if k not in ("AWM_BIN", "AWM_PYTHON", "PYTHONPATH")}
    r = subprocess.run([str(awm), "view", str(dataset), "--save", str(rrd), "--python", sys.executable],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    rows, _ = read_rrd(rrd)
    assert rows["camera"] == FRAMES[0] and rows["audio/spectrogram"] == FRAMES[0]
    # awm_view's own errors come through with its exit status.
    r = subprocess.run([str(awm), "view", str(dataset), "--episode", "9", "--save", str(rrd),
                        "--python", sys.executable], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode != 0 and "no episode 9" in r.stderr, r.stderr


def test_awm_view_names_a_missing_interpreter_or_rerun(tmp_path):
    awm = _awm_with_view()
    env = {k: v for k, v in os.environ.items() if k != "AWM_PYTHON"}
    r = subprocess.run([str(awm), "view", "--live", "--python", str(tmp_path / "nopython")],
                       capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode != 0 and "nopython: no Python interpreter" in r.stderr and "scripts/setup-python" in r.stderr, \
        r.stderr
    # An interpreter without rerun-sdk: one whose module search finds nothing.
    fake = tmp_path / "python-without-rerun"
    fake.write_text("#!/bin/sh\nexit 1\n")
    fake.chmod(0o755)
    r = subprocess.run([str(awm), "view", "--live"], capture_output=True, text=True,
                       env=dict(env, AWM_PYTHON=str(fake)), timeout=60)
    assert r.returncode != 0 and "rerun-sdk is not installed" in r.stderr and "AWM_PYTHON" in r.stderr, r.stderr
