"""`--live`: a running daemon's services logged as they come (issue 23, "A live view").

A read-only subscriber of awm/telemetry, awm/twist_cmd, awm/arm_state, awm/audio, awm/camera and
awm/teleop through ipc/python/awm_ipc.py. Every one of these services is created by awmd with
safe overflow (ipc/src/services.rs), so a slow or stopped viewer loses its oldest samples and
never makes the daemon wait; the viewer publishes nothing.

Timeline ``monotonic``: each message's header timestamp (CLOCK_MONOTONIC ns of the daemon's
clock). ``frame``: the daemon's tick for telemetry. Entities (`LIVE_ENTITIES`):

* ``telemetry/lateness_ms``, ``telemetry/stage_ms`` (the eight stages), ``telemetry/overruns``;
* ``commands/executed`` — the published TwistCommand (six scalars);
* ``commands/teleop`` — the teleop device's twist; ``commands/teleop_flags``;
* ``arm/position``, ``arm/orientation`` (quaternion x, y, z, w), ``arm/twist``, ``arm/mode``;
* ``audio/level_dbfs`` — per AudioChunk, its RMS level;
* ``audio/spectrogram_numpy`` — at most `SPEC_HZ` times a second, the last 2 s of audio as a log
  power spectrogram computed here with NumPy (a plain STFT, *not* the daemon's fbank);
* ``camera`` — each CameraFrame's pixels.
"""

from __future__ import annotations

import ctypes
import math
import os
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np

from .recorded import REPO, TWIST_NAMES, ViewError, _colour

SPEC_HZ = 4.0
SPEC_SECONDS = 2.0
SPEC_FFT = 512
SPEC_BINS = 128
SERVICES = ["telemetry", "twist", "arm_state", "audio", "camera", "teleop"]
LIVE_ENTITIES = ["telemetry/lateness_ms", "telemetry/stage_ms", "telemetry/overruns", "commands/executed",
                 "commands/teleop", "commands/teleop_flags", "arm/position", "arm/orientation",
                 "arm/twist", "arm/mode", "audio/level_dbfs", "audio/spectrogram_numpy", "camera"]


def awm_ipc():
    sys.path.insert(0, str(REPO / "ipc" / "python"))
    import awm_ipc as ipc  # noqa: E402

    return ipc


def _stft_image(samples: np.ndarray, rate: int) -> np.ndarray:
    """[SPEC_BINS, columns] RGB of a log power STFT (hann, 10 ms hop) of `samples`."""
    hop = max(1, rate // 100)
    n = 1 + max(0, (len(samples) - SPEC_FFT) // hop)
    if len(samples) < SPEC_FFT:
        samples = np.pad(samples, (0, SPEC_FFT - len(samples)))
    idx = np.arange(SPEC_FFT)[None, :] + hop * np.arange(n)[:, None]
    frames = samples[idx] * np.hanning(SPEC_FFT)[None, :]
    power = np.abs(np.fft.rfft(frames, axis=1)) ** 2
    bands = power[:, 1:].reshape(n, SPEC_BINS, -1).mean(axis=2)  # 256 bins → 128 bands
    db = 10 * np.log10(bands + 1e-12)
    return _colour(db.T, -100.0, 0.0)


class _Live:
    def __init__(self, rec, ipc, root: str, namespace: str) -> None:
        self.rec, self.ipc = rec, ipc
        self.counts = {k: 0 for k in LIVE_ENTITIES}
        self.received = {k: 0 for k in SERVICES}
        self.node = ipc.open_node(root, "awm-view")
        self.subs = {}
        for key in SERVICES:
            svc = ipc.open_service(self.node, namespace, key)
            self.subs[key] = (svc.subscriber_builder()
                              .buffer_size(ipc.SERVICES[key]["subscriber_buffer"]).create())
        self.audio = deque()
        self.audio_len = 0
        self.audio_rate = 0
        self.last_spec_ns = None

    def _log(self, entity: str, value) -> None:
        self.rec.log(entity, value)
        self.counts[entity] += 1

    def _time(self, ns: int) -> None:
        self.rec.set_time("monotonic", duration=np.timedelta64(int(ns), "ns"))

    def poll(self) -> int:
        """Drains every subscriber once; returns the messages handled."""
        import rerun as rr

        ipc = self.ipc
        handled = 0
        for key, sub in self.subs.items():
            while True:
                sample = sub.receive()
                if sample is None:
                    break
                handled += 1
                self.received[key] += 1
                try:
                    if key == "camera":
                        h = ipc.CameraFrameHeader.from_buffer_copy(
                            ctypes.string_at(sample.user_header_ptr, ctypes.sizeof(ipc.CameraFrameHeader)))
                        n = min(int(h.byte_len), int(sample.payload().len()))
                        raw = np.frombuffer(ctypes.string_at(sample.payload_ptr, n), np.uint8)
                    else:
                        struct = ipc.SERVICES[key]["struct"]
                        msg = struct.from_buffer_copy(ctypes.string_at(sample.payload_ptr, ctypes.sizeof(struct)))
                finally:
                    sample.delete()  # back to the publisher now: the borrow limit is small
                if key == "camera":
                    if ipc.check(h) is not None:
                        continue
                    self._time(h.header.timestamp_ns)
                    self._camera(rr, h, raw)
                    continue
                if ipc.check(msg) is not None:
                    continue  # a message this viewer cannot trust is not shown
                self._time(msg.header.timestamp_ns)
                getattr(self, "_" + key)(rr, msg)
        return handled

    def _camera(self, rr, h, raw: np.ndarray) -> None:
        fmt = self.ipc.PIXEL_FORMATS.get(h.format)
        ch = {"rgb8": 3, "bgr8": 3, "gray8": 1}.get(fmt)
        if ch is None or h.stride < h.width * ch or raw.size < h.stride * h.height:
            return
        img = raw[: h.stride * h.height].reshape(h.height, h.stride)[:, : h.width * ch]
        img = img.reshape(h.height, h.width, ch) if ch == 3 else img
        if fmt == "bgr8":
            img = img[..., ::-1]
        self._log("camera", rr.Image(np.ascontiguousarray(img)))

    def _telemetry(self, rr, m) -> None:
        self.rec.set_time("frame", sequence=int(m.tick))
        self._log("telemetry/lateness_ms", rr.Scalars([m.lateness_ns * 1e-6]))
        self._log("telemetry/stage_ms", rr.Scalars([v * 1e-6 for v in m.stage_ns]))
        self._log("telemetry/overruns", rr.Scalars([float(m.overruns)]))
        self.rec.reset_time()

    def _twist(self, rr, m) -> None:
        self._log("commands/executed", rr.Scalars(list(m.linear) + list(m.angular)))

    def _teleop(self, rr, m) -> None:
        self._log("commands/teleop", rr.Scalars(list(m.linear) + list(m.angular)))
        self._log("commands/teleop_flags", rr.Scalars([float(m.flags)]))

    def _arm_state(self, rr, m) -> None:
        self._log("arm/position", rr.Scalars(list(m.position)))
        self._log("arm/orientation", rr.Scalars(list(m.orientation)))
        self._log("arm/twist", rr.Scalars(list(m.twist_linear) + list(m.twist_angular)))
        self._log("arm/mode", rr.Scalars([float(m.mode)]))

    def _audio(self, rr, m) -> None:
        n = min(m.count, self.ipc.AUDIO_MAX_SAMPLES)
        x = np.ctypeslib.as_array(m.samples)[:n].astype(np.float64)
        if n:
            rms = math.sqrt(float(np.mean(x * x)))
            self._log("audio/level_dbfs", rr.Scalars([20 * math.log10(max(rms, 1e-10))]))
        if m.sample_rate_hz != self.audio_rate:
            self.audio.clear()
            self.audio_len, self.audio_rate = 0, int(m.sample_rate_hz)
        self.audio.append(x)
        self.audio_len += n
        keep = int(SPEC_SECONDS * max(self.audio_rate, 1))
        while self.audio and self.audio_len - len(self.audio[0]) >= keep:
            self.audio_len -= len(self.audio.popleft())
        t = m.header.timestamp_ns
        if self.audio_rate and (self.last_spec_ns is None or t - self.last_spec_ns >= 1e9 / SPEC_HZ):
            self.last_spec_ns = t
            self._log("audio/spectrogram_numpy", rr.Image(_stft_image(np.concatenate(self.audio), self.audio_rate)))


def main_live(args, rec) -> dict:
    try:
        import iceoryx2  # noqa: F401
    except ImportError as e:
        raise ViewError("iceoryx2: the Python package is missing (--live subscribes through it): run "
                        "scripts/setup-python and use .venv/bin/python") from e
    ipc = awm_ipc()
    root = args.root or os.environ.get(ipc.ROOT_PATH_ENV) or ipc.DEFAULT_ROOT_PATH
    namespace = args.namespace or os.environ.get(ipc.NAMESPACE_ENV) or ipc.DEFAULT_NAMESPACE
    import rerun as rr

    rec.log("episode", rr.TextDocument(
        f"# live: {namespace} at {root}\n\nspectrogram: NumPy STFT log power (not the daemon's fbank)",
        media_type=rr.MediaType.MARKDOWN), static=True)
    for ent, names in (("commands/executed", TWIST_NAMES), ("commands/teleop", TWIST_NAMES),
                       ("arm/position", ["x", "y", "z"]), ("arm/orientation", ["qx", "qy", "qz", "qw"]),
                       ("arm/twist", TWIST_NAMES), ("telemetry/stage_ms", ipc.TELEMETRY_STAGE_NAMES)):
        rec.log(ent, rr.SeriesLines(names=names), static=True)
    live = _Live(rec, ipc, root, namespace)
    print(f"awm view: subscribed to {namespace}/{{telemetry,twist_cmd,arm_state,audio,camera,teleop}} at {root}",
          file=sys.stderr, flush=True)
    if args.ready_file:
        Path(args.ready_file).write_text("ready\n")
    deadline = None if args.seconds is None else time.monotonic() + args.seconds
    try:
        while deadline is None or time.monotonic() < deadline:
            if live.poll() == 0:
                time.sleep(0.002)
        live.poll()  # what is queued at the deadline is shown too (a viewer starved of CPU)
    except KeyboardInterrupt:
        pass
    out = dict(live.counts)
    out["received"] = live.received
    return out
