"""Read an awm calibration file and normalise log-Mel features exactly as the daemon does.

Standard library only (Python >= 3.11 for tomllib). Usage:

    import awm_calib
    cal = awm_calib.load("calib.toml")
    y = cal.normalise(x)          # x: log-Mel values (floats or a NumPy array)

Run as a script to normalise the numbers given on stdin (one per line), which the Rust test
suite uses to check that both sides agree:

    python3 awm_calib.py calib.toml < values.txt
"""

from __future__ import annotations

import sys
import tomllib
from dataclasses import dataclass

FORMAT = "awm-calibration"
VERSION = 1


@dataclass(frozen=True)
class AudioCalibration:
    fbank: dict
    min: float
    max: float
    mean: float
    std: float
    clip: bool

    def normalise(self, x):
        """y = 2 (x - min) / (max - min) - 1, clamped to [-1, 1] when clip is set."""
        scale = 2.0 / (self.max - self.min)
        try:
            import numpy as np  # optional

            if isinstance(x, np.ndarray):
                y = (x - self.min) * scale - 1.0
                return np.clip(y, -1.0, 1.0) if self.clip else y
        except ImportError:
            pass
        if isinstance(x, (int, float)):
            y = (x - self.min) * scale - 1.0
            return min(1.0, max(-1.0, y)) if self.clip else y
        return [self.normalise(v) for v in x]


def load(path: str) -> AudioCalibration:
    with open(path, "rb") as f:
        doc = tomllib.load(f)
    if doc.get("format") != FORMAT:
        raise ValueError(f"{path}: format is {doc.get('format')!r}, expected {FORMAT!r}")
    if doc.get("version") != VERSION:
        raise ValueError(f"{path}: version {doc.get('version')} not supported (need {VERSION})")
    audio = doc.get("audio")
    if audio is None:
        raise ValueError(f"{path}: no [audio] section")
    s = audio["stats"]
    return AudioCalibration(
        fbank=audio["fbank"],
        min=s["min"],
        max=s["max"],
        mean=s["mean"],
        std=s["std"],
        clip=audio["clip"],
    )


if __name__ == "__main__":
    cal = load(sys.argv[1])
    for line in sys.stdin:
        line = line.strip()
        if line:
            print(repr(cal.normalise(float(line))))
