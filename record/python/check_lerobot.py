"""Opens an awm-recorded dataset with LeRobot's own LeRobotDataset (offline, from a local
folder) and checks it against what the Rust writer says it wrote.

    python record/python/check_lerobot.py DATASET_DIR EXPECTED_JSON

EXPECTED_JSON: {"fps", "total_frames", "total_episodes", "tasks": [...],
"frames": [{"index", "episode_index", "frame_index", "timestamp", "task", "state": [12],
"action": [6], "image_rgb_sum": int, "image_first_pixel": [r, g, b]}, ...]}
(a subset of the frames). Prints "lerobot check: N frames ok" and exits 0, or raises.
"""

import json
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

import numpy as np  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402


def main() -> None:
    root, expected_path = sys.argv[1], sys.argv[2]
    with open(expected_path) as f:
        exp = json.load(f)
    ds = LeRobotDataset("awm/recorded", root=root)
    assert ds.fps == exp["fps"], (ds.fps, exp["fps"])
    assert ds.num_frames == exp["total_frames"], (ds.num_frames, exp["total_frames"])
    assert ds.num_episodes == exp["total_episodes"], (ds.num_episodes, exp["total_episodes"])
    assert len(ds) == exp["total_frames"], len(ds)
    assert ds.meta.camera_keys == ["observation.images.camera"], ds.meta.camera_keys
    tasks = [ds.meta.tasks.iloc[i].name for i in range(len(ds.meta.tasks))]
    assert tasks == exp["tasks"], (tasks, exp["tasks"])
    for e in exp["frames"]:
        item = ds[e["index"]]
        where = f"frame index {e['index']}"
        for key in ("episode_index", "frame_index", "index"):
            assert int(item[key]) == e[key], (where, key, int(item[key]), e[key])
        assert abs(float(item["timestamp"]) - e["timestamp"]) < 1e-6, (where, float(item["timestamp"]))
        assert item["task"] == e["task"], (where, item["task"], e["task"])
        state = item["observation.state"].numpy()
        assert state.dtype == np.float32 and state.shape == (12,), (where, state.dtype, state.shape)
        np.testing.assert_array_equal(state, np.array(e["state"], dtype=np.float32), err_msg=where)
        action = item["action"].numpy()
        assert action.shape == (6,), (where, action.shape)
        np.testing.assert_array_equal(action, np.array(e["action"], dtype=np.float32), err_msg=where)
        img = item["observation.images.camera"]
        # LeRobot gives images as float32 (C, H, W) in [0, 1].
        assert tuple(img.shape) == (3, exp["height"], exp["width"]), (where, tuple(img.shape))
        u8 = (img.numpy() * 255.0).round().astype(np.int64)
        assert int(u8.sum()) == e["image_rgb_sum"], (where, int(u8.sum()), e["image_rgb_sum"])
        assert [int(u8[c, 0, 0]) for c in range(3)] == e["image_first_pixel"], where
        for key in ("awm.monotonic_ns", "awm.arm_mode"):
            assert int(item[key]) == e[key], (where, key, int(item[key]), e[key])
    # The episodes table as LeRobot loaded it.
    eps = ds.meta.episodes
    for i in range(exp["total_episodes"]):
        assert int(eps[i]["episode_index"]) == i
        assert int(eps[i]["length"]) == exp["lengths"][i], (i, eps[i]["length"])
    print(f"lerobot check: {len(exp['frames'])} frames ok")


if __name__ == "__main__":
    main()
