"""Reading a dataset recorded by `awm record` (record/README.md: LeRobot v3.0 parquet frames plus
one WAV per episode) for training, every file and field checked before any work is done.

Only what a recording holds is read: the frames' `observation.state`, `action`,
`observation.images.camera` (PNG in the table, decoded lazily), `awm.monotonic_ns`, and per
episode its WAV, the audio columns of the episodes table (`awm/audio/*`), its label and the
teleop lag in force (`awm/teleop/lag_ms`, 0 in datasets recorded before the column). No
privileged simulator state exists here, and none is needed.

A bad dataset is a `DatasetError` whose message starts with the file and names the field.
"""

from __future__ import annotations

import io
import json
import math
import wave
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

INFO = "meta/info.json"
EPISODES = "meta/episodes/chunk-000/file-000.parquet"
TASKS = "meta/tasks.parquet"
STATE, ACTION, IMAGE = "observation.state", "action", "observation.images.camera"
MONOTONIC, FRAME_INDEX = "awm.monotonic_ns", "frame_index"
DATA_COLUMNS = (STATE, ACTION, IMAGE, FRAME_INDEX, MONOTONIC)
EPISODE_COLUMNS = ("episode_index", "length", "data/chunk_index", "data/file_index", "awm/audio/path",
                   "awm/audio/sample_rate", "awm/audio/first_sample_ns", "awm/audio/frames",
                   "awm/audio/gaps")
# Per episode, the lag (ms) by which the command the arm executed followed the operator's
# (DART-style lag injection; the `action` column stays the operator's own command). Optional: a
# dataset recorded before it has no such column, and its episodes have no lag.
LAG_MS = "awm/teleop/lag_ms"
MAX_LAG_MS = 2_000  # awm_ipc::TELEOP_LAG_MAX_MS: awmd injects no longer lag, awm-record refuses one
STATE_DIM, ACTION_DIM = 12, 6


class DatasetError(ValueError):
    """A recorded dataset that cannot be trained on: the message names the file and the field."""


def _err(path: Path, field: str, what: str) -> DatasetError:
    return DatasetError(f"{path}: {field}: {what}")


class PngFrames:
    """An episode's camera frames, decoded from the table's PNG bytes when indexed: uint8
    [h, w, 3] (a whole recording's frames would not fit in memory decoded)."""

    def __init__(self, pngs: list[bytes], shape: tuple[int, int], source: Path) -> None:
        self.pngs, self.shape, self.source = pngs, shape, source

    def __len__(self) -> int:
        return len(self.pngs)

    def __getitem__(self, i: int) -> np.ndarray:
        from PIL import Image

        with Image.open(io.BytesIO(self.pngs[i])) as im:
            a = np.asarray(im.convert("RGB"))
        if a.shape[:2] != self.shape:
            raise _err(self.source, f"{IMAGE} (frame {i})", f"image is {a.shape[1]}x{a.shape[0]}, "
                       f"info.json says {self.shape[1]}x{self.shape[0]}")
        return a


@dataclass
class RecordedEpisode:
    index: int
    task: str
    label: str
    data_path: Path
    wav_path: Path
    state: np.ndarray  # [T, 12] float32
    action: np.ndarray  # [T, 6] float32
    monotonic_ns: np.ndarray  # [T] int64
    images: PngFrames
    sample_rate: int
    first_sample_ns: int
    gaps: list  # [{"at": WAV sample frame, "missing": n}]
    lag_ms: int = 0  # the teleop lag in force during the episode (`awm/teleop/lag_ms`), 0: none

    @property
    def n_frames(self) -> int:
        return len(self.action)


@dataclass
class RecordedDataset:
    root: Path
    fps: int
    image_size: tuple[int, int]  # (height, width)
    audio: dict
    tasks: list[str]
    episodes: list[RecordedEpisode]

    def summary(self) -> dict:
        return {"format": "awm-record (LeRobot v3.0 + WAV)", "path": str(self.root), "fps": self.fps,
                "episodes": len(self.episodes), "frames": int(sum(e.n_frames for e in self.episodes)),
                "tasks": self.tasks,
                # `image_size` is the manifest's camera.frame_size: the side of square frames (what
                # awm eval and awm replay compare), null for others; `camera` has both sides.
                "image_size": self.image_size[1] if self.image_size[0] == self.image_size[1] else None,
                "camera": {"width": self.image_size[1], "height": self.image_size[0]},
                "audio": self.audio, "seed": None,
                "labels": {k: sum(e.label == k for e in self.episodes)
                           for k in sorted({e.label for e in self.episodes})},
                # Episodes recorded with a teleop lag in force (`awm/teleop/lag_ms` > 0).
                "lagged_episodes": sum(e.lag_ms > 0 for e in self.episodes)}


def _read_table(path: Path, what: str):
    if not path.is_file():
        raise _err(path, what, "missing")
    try:
        return pq.read_table(path)
    except Exception as e:  # pyarrow raises several types for a damaged file
        raise _err(path, what, f"not a readable parquet file ({e})") from e


def _floats(table, path: Path, column: str, dim: int) -> np.ndarray:
    if column not in table.column_names:
        raise _err(path, column, f"no such column (columns: {', '.join(table.column_names)})")
    col = table.column(column).combine_chunks()
    try:
        flat = np.asarray(col.flatten().to_numpy(zero_copy_only=False), np.float32)
    except Exception as e:
        raise _err(path, column, f"not a list of {dim} floats ({col.type})") from e
    if flat.size != table.num_rows * dim:
        raise _err(path, column, f"{flat.size} values for {table.num_rows} rows, expected {dim} a row")
    out = flat.reshape(table.num_rows, dim)
    if not np.isfinite(out).all():
        row = int(np.nonzero(~np.isfinite(out).all(axis=1))[0][0])
        raise _err(path, column, f"non-finite value in row {row}")
    return out


def _check_lag_column(table, path: Path) -> None:
    """`awm/teleop/lag_ms`, where present, is a column of integers (the recorder writes int64):
    a float column is refused, naming its first value that is not a whole number if any."""
    if LAG_MS not in table.column_names:
        return
    typ = table.schema.field(LAG_MS).type
    if pa.types.is_integer(typ):
        return
    first = ""
    for e, v in zip(table.column("episode_index").to_pylist(), table.column(LAG_MS).to_pylist()):
        if v is not None and not (isinstance(v, (int, float)) and math.isfinite(v) and v == int(v)):
            first = f" (episode {e}: {v!r})"
            break
    raise _err(path, LAG_MS, f"{typ} column, not an integer number of milliseconds (int64){first}")


def _lag_ms(row: dict, path: Path, where: str) -> int:
    """The episode's `awm/teleop/lag_ms`: 0 where the column is absent (recorded before it), else
    a whole number of milliseconds in [0, MAX_LAG_MS] (`_check_lag_column` checked the type)."""
    if LAG_MS not in row:
        return 0
    v = row[LAG_MS]
    if v is None:
        raise _err(path, LAG_MS, f"{where}: null (0 is no lag)")
    if v < 0 or v > MAX_LAG_MS:
        raise _err(path, LAG_MS, f"{where}: {v} ms: outside 0..{MAX_LAG_MS}")
    return int(v)


def load(root: Path | str) -> RecordedDataset:
    """Reads and checks the dataset at ``root``; raises `DatasetError` naming file and field."""
    root = Path(root)
    info_path = root / INFO
    if not info_path.is_file():
        raise _err(info_path, "info", "missing (not an awm-record / LeRobot v3.0 dataset folder)")
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as e:
        raise _err(info_path, "info", f"not JSON ({e})") from e
    feats = info.get("features", {})
    for key in (STATE, ACTION, IMAGE):
        if key not in feats:
            raise _err(info_path, f"features.{key}", "missing: training needs the state, the action "
                       "and the camera image of every frame")
    if list(feats[ACTION].get("shape", [])) != [ACTION_DIM]:
        raise _err(info_path, f"features.{ACTION}.shape", f"{feats[ACTION].get('shape')}, expected [6]")
    fps = info.get("fps")
    if not isinstance(fps, int) or fps <= 0:
        raise _err(info_path, "fps", f"{fps!r}: a positive integer")
    h, w = int(feats[IMAGE]["shape"][0]), int(feats[IMAGE]["shape"][1])
    audio = (info.get("awm") or {}).get("audio")
    if not audio:
        raise _err(info_path, "awm.audio", "missing: the dataset has no audio (recorded without a microphone)")
    if int(audio.get("channels", 0)) != 1:
        raise _err(info_path, "awm.audio.channels", f"{audio.get('channels')}: training reads mono audio")

    tasks_t = _read_table(root / TASKS, "tasks")
    task_col = "__index_level_0__" if "__index_level_0__" in tasks_t.column_names else "task"
    if task_col not in tasks_t.column_names or "task_index" not in tasks_t.column_names:
        raise _err(root / TASKS, task_col, "missing")
    tasks = dict(zip(tasks_t.column("task_index").to_pylist(), tasks_t.column(task_col).to_pylist()))

    ep_path = root / EPISODES
    ep_t = _read_table(ep_path, "episodes")
    for c in EPISODE_COLUMNS:
        if c not in ep_t.column_names:
            raise _err(ep_path, c, "no such column")
    _check_lag_column(ep_t, ep_path)
    rows = ep_t.to_pylist()
    if not rows:
        raise _err(ep_path, "episode_index", "the dataset has no finished episode")
    episodes = []
    for r in rows:
        e = int(r["episode_index"])
        where = f"episode {e}"
        lag_ms = _lag_ms(r, ep_path, where)
        data_path = root / "data" / f"chunk-{int(r['data/chunk_index']):03d}" / f"file-{int(r['data/file_index']):03d}.parquet"
        if int(r["length"]) == 0:
            raise _err(ep_path, "length", f"{where} has no frames")
        t = _read_table(data_path, f"{where}'s frames")
        if t.num_rows == 0:
            raise _err(data_path, "rows", f"{where} has no frames")
        if t.num_rows != int(r["length"]):
            raise _err(data_path, "rows", f"{t.num_rows} frames, the episodes table's length says {r['length']}")
        for c in DATA_COLUMNS:
            if c not in t.column_names:
                raise _err(data_path, c, f"no such column in {where}'s frames")
        state = _floats(t, data_path, STATE, STATE_DIM)
        action = _floats(t, data_path, ACTION, ACTION_DIM)
        mono = np.asarray(t.column(MONOTONIC).to_numpy(), np.int64)
        if len(mono) > 1 and not (np.diff(mono) > 0).all():
            raise _err(data_path, MONOTONIC, f"not increasing at frame {int(np.argmin(np.diff(mono) > 0)) + 1}")
        imgs = t.column(IMAGE).to_pylist()
        pngs = []
        for i, im in enumerate(imgs):
            b = im.get("bytes") if isinstance(im, dict) else None
            if not b:
                raise _err(data_path, f"{IMAGE} (frame {i})", "no PNG bytes")
            pngs.append(b)
        rel = r["awm/audio/path"]
        if not rel:
            raise _err(ep_path, "awm/audio/path", f"{where} has no audio")
        wav_path = root / rel
        if not wav_path.is_file():
            raise _err(wav_path, "awm/audio/path", f"missing ({where}'s audio, named in {ep_path})")
        rate = int(r["awm/audio/sample_rate"])
        if rate != int(audio.get("sample_rate", 0)):
            raise _err(ep_path, "awm/audio/sample_rate", f"{where}: {rate} Hz, info.json's awm.audio "
                       f"says {audio.get('sample_rate')} Hz")
        try:
            with wave.open(str(wav_path), "rb") as wf:
                wav_rate, wav_ch, wav_frames = wf.getframerate(), wf.getnchannels(), wf.getnframes()
        except (wave.Error, EOFError) as ex:
            # The stdlib reads PCM only; f32 WAVs (format 3) are checked from the header by hand.
            wav_rate, wav_ch, wav_frames = _wav_header(wav_path, ex)
        if wav_rate != rate:
            raise _err(wav_path, "sample_rate", f"{wav_rate} Hz, the episodes table's awm/audio/sample_rate says {rate}")
        if wav_ch != 1:
            raise _err(wav_path, "channels", f"{wav_ch}: training reads mono audio")
        if wav_frames != int(r["awm/audio/frames"]):
            raise _err(wav_path, "frames", f"{wav_frames} sample frames, the episodes table's "
                       f"awm/audio/frames says {r['awm/audio/frames']} (truncated?)")
        gaps = json.loads(r["awm/audio/gaps"] or "[]")
        episodes.append(RecordedEpisode(
            index=e, task=tasks.get(int(t.column("task_index")[0].as_py()), "") if "task_index" in t.column_names else "",
            label=str(r.get("awm/label", "unlabelled")), data_path=data_path, wav_path=wav_path,
            state=state, action=action, monotonic_ns=mono, images=PngFrames(pngs, (h, w), data_path),
            sample_rate=rate, first_sample_ns=int(r["awm/audio/first_sample_ns"]), gaps=gaps, lag_ms=lag_ms))
    return RecordedDataset(root=root, fps=fps, image_size=(h, w), audio=dict(audio),
                           tasks=[tasks[k] for k in sorted(tasks)], episodes=episodes)


def _wav_header(path: Path, cause: Exception) -> tuple[int, int, int]:
    """(rate, channels, sample frames) of a RIFF WAV's fmt and data chunks (any format tag)."""
    b = path.read_bytes()
    if b[:4] != b"RIFF" or b[8:12] != b"WAVE":
        raise _err(path, "header", f"not a RIFF WAVE file ({cause})")
    pos, rate, ch, block, frames = 12, None, None, None, None
    while pos + 8 <= len(b):
        cid, size = b[pos: pos + 4], int.from_bytes(b[pos + 4: pos + 8], "little")
        body = b[pos + 8: pos + 8 + size]
        if cid == b"fmt ":
            ch = int.from_bytes(body[2:4], "little")
            rate = int.from_bytes(body[4:8], "little")
            block = int.from_bytes(body[12:14], "little")
        elif cid == b"data":
            if block is None or block == 0:
                raise _err(path, "fmt", "no format chunk before the data")
            frames = min(size, len(body)) // block
        pos += 8 + size + (size & 1)
    if rate is None or frames is None:
        raise _err(path, "data", "no fmt or data chunk (truncated?)")
    return rate, ch, frames


def audio_position(ep: RecordedEpisode, t_ns: np.ndarray) -> np.ndarray:
    """The WAV sample frame (float) heard at CLOCK_MONOTONIC times ``t_ns``: the sample clock from
    ``first_sample_ns``, less the samples of every gap before (record/README.md: sample k is at
    first_sample_ns + (k + missing before k) / rate)."""
    clock = (t_ns.astype(np.float64) - ep.first_sample_ns) * ep.sample_rate / 1e9
    pos = clock.copy()
    for g in sorted(ep.gaps, key=lambda g: g["at"]):
        # Clock position of the gap: its WAV position plus the samples missing before it.
        start = g["at"] + sum(x["missing"] for x in ep.gaps if x["at"] < g["at"])
        pos -= np.clip(clock - start, 0, g["missing"])
    return pos


def fbank_frames_at(samples_44k: np.ndarray, frame_length: int, frame_shift: int) -> np.ndarray:
    """Complete fbank frames at each 44.1 kHz sample position (frame f covers
    [shift·f, shift·f + length), snip_edges)."""
    s = np.floor(samples_44k).astype(np.int64)
    return np.where(s < frame_length, 0, 1 + (s - frame_length) // frame_shift)
