"""plot_water.py on a real recording: `awm eval water --record` on the bundled models, then the
two pictures; plus the truth slicing and the errors on a folder that is not a recording."""

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

import plot_water

REPO = Path(__file__).resolve().parents[3]
AWM = Path(os.environ.get("AWM_BIN", REPO / "target" / "debug" / "awm"))


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    if not AWM.exists():
        pytest.skip(f"{AWM} is not built: run `cargo build -p awm-tasks --bin awm` (or set AWM_BIN)")
    out = tmp_path_factory.mktemp("rec")
    models = REPO / "onnx" / "models" / ("water" if (REPO / "onnx/models/water/manifest.json").exists()
                                         else "realtime")
    subprocess.run([str(AWM), "eval", "water", "--trials", "1", "--seed", "10000", "--time-limit", "4",
                    "--models", str(models), "--record", str(out), "--record-every", "4"],
                   check=True, capture_output=True, cwd=REPO)
    return out / "trial-000-seed-10000"


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_both_pictures_are_written(recording, tmp_path):
    assert plot_water.main([str(recording), "--out", str(tmp_path), "--columns", "4"]) == 0
    w, h = _png_size(tmp_path / "spectrogram.png")
    assert w > 600 and h > 400
    w, h = _png_size(tmp_path / "timeline.png")
    assert w > 600 and h > 400


def test_the_recording_reads_back_consistently(recording):
    t = plot_water.load_trial(recording)
    assert t["predictions"].shape[1:] == (256, 128)
    assert t["features"].shape[1] == 128
    assert len(t["rows"]) == t["predictions"].shape[0] > 0
    assert [int(r["tick"]) % 4 for r in t["rows"]] == [0] * len(t["rows"])
    # The timeline starts near zero and runs at the streamer's 40 Hz.
    dt = np.diff(t["timeline"]["t_s"])
    assert np.allclose(dt, 0.025, atol=1e-3)
    cols = plot_water.pick_columns(t, 4)
    assert 1 <= len(cols) <= 4 and cols == sorted(cols)


def test_truth_is_the_future_frames_and_nan_past_the_end():
    f = np.arange(10 * 3, dtype=np.float32).reshape(10, 3)
    got = plot_water.truth_at(f, 7, 5)
    assert np.array_equal(got[:3], f[7:10])
    assert np.isnan(got[3:]).all()
    assert np.array_equal(plot_water.truth_at(f, 0, 4), f[:4])


def test_a_folder_that_is_not_a_recording_is_a_clear_error(tmp_path, capsys):
    assert plot_water.main([str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "not a recorded trial" in err and "features.npy" in err


def test_status_text():
    assert plot_water.status_text({"status": "success"}) == "success"
    assert plot_water.status_text({"status": {"failed": "overflow"}}) == "failed (overflow)"
