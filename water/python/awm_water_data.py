"""Read the water-filling demonstrations written by `awm-water-demos` (format: water/README.md).

Standard library + NumPy only. Usage:

    import awm_water_data as wd
    ds = wd.load_dataset("demos/")
    for ep in ds:                       # Episode objects, in order
        ep.audio                        # float32 [T * 2205], 44.1 kHz mono
        ep.frames                       # uint8 [T, S, S, 3] (memory-mapped)
        ep.actions                      # float32 [T, 16, 6], tool frame, m/s and rad/s (labels)
        ep.plans                        # float32 [T, 16, 6], the chunks as executed
        ep.twists                       # float32 [2T, 6], base frame, executed at 40 Hz
        ep.cycle_pose                   # float32 [2T, 7], tool pose at each 25 ms period
        ep.ticks                        # float32 [T, 14], columns ep.tick_columns
        ep.column("level")              # one column of ticks
        ep.audio_until(i)               # the audio heard before tick i
        ep.meta                         # episode.json as a dict

Run as a script to print a summary of a dataset:

    python3 awm_water_data.py demos/
"""

from __future__ import annotations

import json
import struct
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

DATASET_FORMAT = "awm-water-demos"
EPISODE_FORMAT = "awm-water-episode"
VERSION = 1
SAMPLE_RATE = 44100
SAMPLES_PER_TICK = 2205
# The awm fbank front end (awm_audio::FbankConfig::default(), snip_edges = true).
FBANK_FRAME_LENGTH = 1102
FBANK_FRAME_SHIFT = 441

_WAVE_FORMAT_IEEE_FLOAT = 3
_WAVE_FORMAT_EXTENSIBLE = 0xFFFE


class FormatError(ValueError):
    """A file does not follow the dataset format; the message names the file."""


def read_wav_f32(path) -> tuple[np.ndarray, int]:
    """Reads a mono 32-bit IEEE-float WAV (plain or WAVE_FORMAT_EXTENSIBLE) → (samples, rate)."""
    path = Path(path)
    b = path.read_bytes()
    if len(b) < 12 or b[:4] != b"RIFF" or b[8:12] != b"WAVE":
        raise FormatError(f"{path}: not a RIFF/WAVE file")
    fmt = None
    data = None
    i = 12
    while i + 8 <= len(b):
        cid = b[i : i + 4]
        (n,) = struct.unpack("<I", b[i + 4 : i + 8])
        body = b[i + 8 : i + 8 + n]
        if cid == b"fmt ":
            fmt = body
        elif cid == b"data":
            data = body
        i += 8 + n + (n & 1)
    if fmt is None or data is None:
        raise FormatError(f"{path}: missing fmt or data chunk")
    tag, channels, rate, _, _, bits = struct.unpack("<HHIIHH", fmt[:16])
    if tag == _WAVE_FORMAT_EXTENSIBLE and len(fmt) >= 26:
        (tag,) = struct.unpack("<H", fmt[24:26])  # first two bytes of the sub-format GUID
    if tag != _WAVE_FORMAT_IEEE_FLOAT or bits != 32 or channels != 1:
        raise FormatError(
            f"{path}: expected mono 32-bit float, got format {tag}, {bits} bits, {channels} channels"
        )
    return np.frombuffer(data[: len(data) // 4 * 4], dtype="<f4").astype(np.float32), rate


def fbank_frames_available(tick: int) -> int:
    """log-Mel frames (`awm fbank`, 10 ms hop) complete at tick `tick`, i.e. from the audio
    `[0, tick * 2205)`: frame f covers samples [441 f, 441 f + 1102)."""
    n = tick * SAMPLES_PER_TICK
    return 0 if n < FBANK_FRAME_LENGTH else 1 + (n - FBANK_FRAME_LENGTH) // FBANK_FRAME_SHIFT


@dataclass
class Episode:
    path: Path
    meta: dict
    audio: np.ndarray
    frames: np.ndarray
    actions: np.ndarray
    twists: np.ndarray
    cycle_pose: np.ndarray
    ticks: np.ndarray
    tick_columns: list = field(default_factory=list)
    # The chunks as executed ([T, 16, 6]); equal to `actions` unless the episode has a late
    # release (meta["late_release_s"]), where `actions` are the expert's decision (the labels).
    plans: np.ndarray | None = None

    @property
    def n_ticks(self) -> int:
        return int(self.meta["ticks"])

    @property
    def success(self) -> bool:
        return bool(self.meta["outcome"]["success"])

    def column(self, name: str) -> np.ndarray:
        """One column of `ticks` by name (see `tick_columns`)."""
        return self.ticks[:, self.tick_columns.index(name)]

    def audio_until(self, tick: int) -> np.ndarray:
        """The samples heard before tick `tick` (time tick * 50 ms)."""
        return self.audio[: tick * SAMPLES_PER_TICK]

    def event_times(self, kind: str) -> list[float]:
        """Times (s) of the events of one kind: press, release, flow_start, flow_stop, overflow."""
        return [e["time_s"] for e in self.meta["events"] if e["kind"] == kind]


def load_episode(path, mmap: bool = True) -> Episode:
    """Loads one episode folder and checks its shapes against episode.json."""
    path = Path(path)
    meta = json.loads((path / "episode.json").read_text())
    if meta.get("format") != EPISODE_FORMAT or meta.get("version") != VERSION:
        raise FormatError(f"{path}/episode.json: not {EPISODE_FORMAT} version {VERSION}")
    files = meta["files"]
    mode = "r" if mmap else None
    audio, rate = read_wav_f32(path / files["audio"])
    if rate != meta["sample_rate"]:
        raise FormatError(f"{path}: audio at {rate} Hz, episode.json says {meta['sample_rate']}")
    ep = Episode(
        path=path,
        meta=meta,
        audio=audio,
        frames=np.load(path / files["frames"], mmap_mode=mode),
        actions=np.load(path / files["actions"]),
        twists=np.load(path / files["twists"]),
        cycle_pose=np.load(path / files["cycle_pose"]),
        ticks=np.load(path / files["ticks"]),
        tick_columns=list(meta["tick_columns"]),
    )
    # Older datasets have no plans.npy: there the executed chunks are the labels.
    ep.plans = np.load(path / files["plans"]) if "plans" in files else ep.actions
    t, c = meta["ticks"], meta["cycles"]
    img = meta["image"]
    chunk = meta["chunk"]
    want = {
        "audio": (ep.audio.shape, (t * meta["samples_per_tick"],)),
        "frames": (ep.frames.shape, (t, img["height"], img["width"], img["channels"])),
        "actions": (ep.actions.shape, (t, chunk["steps"], 6)),
        "plans": (ep.plans.shape, (t, chunk["steps"], 6)),
        "twists": (ep.twists.shape, (c, 6)),
        "cycle_pose": (ep.cycle_pose.shape, (c, 7)),
        "ticks": (ep.ticks.shape, (t, len(ep.tick_columns))),
    }
    for name, (got, expected) in want.items():
        if tuple(got) != tuple(expected):
            raise FormatError(f"{path}: {name} has shape {tuple(got)}, expected {tuple(expected)}")
    if ep.frames.dtype != np.uint8:
        raise FormatError(f"{path}: frames are {ep.frames.dtype}, expected uint8")
    return ep


@dataclass
class Dataset:
    path: Path
    meta: dict

    @property
    def names(self) -> list[str]:
        return [e["dir"] for e in self.meta["episodes"]]

    def __len__(self) -> int:
        return len(self.meta["episodes"])

    def __getitem__(self, i: int) -> Episode:
        return load_episode(self.path / self.meta["episodes"][i]["dir"])

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]


def load_dataset(path) -> Dataset:
    """Opens a dataset folder (reads dataset.json; episodes load on access)."""
    path = Path(path)
    meta = json.loads((path / "dataset.json").read_text())
    if meta.get("format") != DATASET_FORMAT or meta.get("version") != VERSION:
        raise FormatError(f"{path}/dataset.json: not {DATASET_FORMAT} version {VERSION}")
    return Dataset(path=path, meta=meta)


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print("usage: awm_water_data.py DATASET_DIR", file=sys.stderr)
        return 2
    ds = load_dataset(argv[1])
    for ep in ds:
        o = ep.meta["outcome"]
        print(
            f"{ep.path.name}: seed {ep.meta['seed']} {o['status']} ticks {ep.n_ticks} "
            f"final level {o['final_level']:.3f} release at {o['level_at_release']}"
        )
    print(f"{ds.meta['successes']}/{len(ds)} successes")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
