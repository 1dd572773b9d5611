#!/usr/bin/env python3
"""Python side of awm-ipc: ctypes mirrors of the Rust messages and a subscriber CLI.

The structures below mirror ``ipc/src/msg.rs`` field by field; their ``type_name()`` equals the
Rust ``#[type_name("...")]``, which is what iceoryx2 compares (with size and alignment) when a
Python port opens a service the Rust side created, or the other way round. The service limits
mirror ``ipc/src/services.rs``: an opener must not ask for more than the creator granted, so both
sides use the same numbers. ``cargo test -p awm-ipc`` checks sizes, offsets, type names and
limits against the Rust definitions.

    python ipc/python/awm_ipc.py listen twist              # print TwistCommands as JSON lines
    python ipc/python/awm_ipc.py listen heartbeat --count 3
    python ipc/python/awm_ipc.py listen piano_obs          # the RoboPianist simulator's answers
    python ipc/python/awm_ipc.py layout                    # sizes/offsets/type names as JSON

Root path and namespace follow the Rust defaults: ``$AWM_IPC_ROOT`` or ``/run/awm/iceoryx2/``,
``$AWM_IPC_NAMESPACE`` or ``awm``; ``--root`` / ``--namespace`` override.

Requires the ``iceoryx2`` PyPI package (0.10.0, same as the Rust crate): run
``scripts/setup-python`` and use ``.venv/bin/python``.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import math
import os
import struct
import sys
import time
from ctypes import c_double, c_float, c_int64, c_uint8, c_uint32, c_uint64

SCHEMA_VERSION = 3
DEFAULT_ROOT_PATH = "/run/awm/iceoryx2/"
ROOT_PATH_ENV = "AWM_IPC_ROOT"
DEFAULT_NAMESPACE = "awm"
NAMESPACE_ENV = "AWM_IPC_NAMESPACE"

AUDIO_MAX_SAMPLES = 1024
CAMERA_MAX_BYTES = 640 * 480 * 3
TELEMETRY_STAGES = 8
TELEMETRY_STAGE_NAMES = ["sense", "audio", "vision", "infer", "plan", "smooth", "publish", "other"]
TELEMETRY_SKIPS = 6
TELEMETRY_SKIP_NAMES = ["filling", "stale_audio", "bad_audio", "stale_camera", "stale_arm", "failed"]

# MessageKind
KIND_TWIST_COMMAND = 1
KIND_ARM_STATE = 2
KIND_AUDIO_CHUNK = 3
KIND_CAMERA_FRAME = 4
KIND_HEARTBEAT = 5
KIND_TELEMETRY = 6
KIND_PIANO_STEP = 7
KIND_PIANO_OBS = 8
KIND_TELEOP_STATE = 9

# The piano duet (issue 7): PianoStep / PianoObs capacities (msg.rs PIANO_*)
PIANO_ACTION_MAX = 48
PIANO_LOOKAHEAD_MAX = 128
PIANO_ROW = 89
PIANO_OBS_MAX = 1536
PIANO_ERROR_BYTES = 128

# PianoCommand
PIANO_CMD_RESET = 1
PIANO_CMD_STEP = 2
PIANO_CMD_STOP = 3
# PianoPolicy
PIANO_POLICY_DAEMON = 1
PIANO_POLICY_SCRIPTED = 2
# PianoStatus
PIANO_STATUS_RUNNING = 1
PIANO_STATUS_LAST = 2
PIANO_STATUS_STOPPED = 3
PIANO_STATUS_ERROR = 4
PIANO_COMMANDS = {1: "reset", 2: "step", 3: "stop"}
PIANO_POLICIES = {1: "daemon", 2: "scripted"}
PIANO_STATUSES = {1: "running", 2: "last", 3: "stopped", 4: "error"}

FRAMES = {1: "tool", 2: "base"}
ARM_MODES = {
    1: "idle",
    2: "velocity",
    3: "holding",
    4: "fault",
    5: "disconnected",
    6: "guided",
}
PIXEL_FORMATS = {1: "rgb8", 2: "bgr8", 3: "gray8"}
# TeleopState (msg.rs): device kinds, flag bits, event slots (bit 1 << slot, count per slot)
TELEOP_DEVICES = {1: "spacenav", 2: "gamepad", 3: "keyboard"}
TELEOP_FLAGS = {1 << 0: "deadman", 1 << 1: "stale", 1 << 2: "failed"}
TELEOP_EVENTS = 5
TELEOP_EVENT_NAMES = ["start", "stop", "success", "failure", "quit"]
DAEMON_STATES = {1: "starting", 2: "running", 3: "degraded", 4: "stopping", 5: "faulted"}
FAULT_FLAGS = {
    1 << 0: "estop",
    1 << 1: "limit",
    1 << 2: "command_timeout",
    1 << 3: "invalid_command",
    1 << 4: "controller",
    1 << 5: "communication",
}


class MsgHeader(ctypes.Structure):
    """24-byte header at offset 0 of every message."""

    _fields_ = [
        ("schema_version", c_uint32),
        ("kind", c_uint32),
        ("timestamp_ns", c_uint64),
        ("sequence", c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "awm.MsgHeader.v1"


class TwistCommand(ctypes.Structure):
    """6-DoF velocity command: linear m/s, angular rad/s, frame 1=tool 2=base."""

    KIND = KIND_TWIST_COMMAND
    _fields_ = [
        ("header", MsgHeader),
        ("linear", c_double * 3),
        ("angular", c_double * 3),
        ("frame", c_uint32),
        ("reserved", c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "awm.TwistCommand.v1"


class ArmState(ctypes.Structure):
    """Measured tool pose (orientation = unit quaternion [x, y, z, w]), twist, mode, faults."""

    KIND = KIND_ARM_STATE
    _fields_ = [
        ("header", MsgHeader),
        ("position", c_double * 3),
        ("orientation", c_double * 4),
        ("twist_linear", c_double * 3),
        ("twist_angular", c_double * 3),
        ("mode", c_uint32),
        ("fault_flags", c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "awm.ArmState.v2"


class AudioChunk(ctypes.Structure):
    """Up to 1024 f32 samples of one channel; header timestamp = first sample."""

    KIND = KIND_AUDIO_CHUNK
    _fields_ = [
        ("header", MsgHeader),
        ("sample_rate_hz", c_uint32),
        ("channel", c_uint32),
        ("count", c_uint32),
        ("reserved", c_uint32),
        ("samples", c_float * AUDIO_MAX_SAMPLES),
    ]

    @staticmethod
    def type_name() -> str:
        return "awm.AudioChunk.v1"


class CameraFrameHeader(ctypes.Structure):
    """User header of a camera sample; the pixels are the sample's u8 slice payload."""

    KIND = KIND_CAMERA_FRAME
    _fields_ = [
        ("header", MsgHeader),
        ("width", c_uint32),
        ("height", c_uint32),
        ("stride", c_uint32),
        ("format", c_uint32),
        ("byte_len", c_uint32),
        ("reserved", c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "awm.CameraFrameHeader.v1"


class Heartbeat(ctypes.Structure):
    """Daemon liveness: pid, state, tick."""

    KIND = KIND_HEARTBEAT
    _fields_ = [
        ("header", MsgHeader),
        ("pid", c_uint32),
        ("state", c_uint32),
        ("tick", c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "awm.Heartbeat.v1"


class Telemetry(ctypes.Structure):
    """Control-loop timing of one tick."""

    KIND = KIND_TELEMETRY
    _fields_ = [
        ("header", MsgHeader),
        ("tick", c_uint64),
        ("period_ns", c_uint64),
        ("lateness_ns", c_int64),
        ("max_lateness_ns", c_int64),
        ("stage_ns", c_uint64 * TELEMETRY_STAGES),
        ("overruns", c_uint64),
        ("stage_overruns", c_uint32 * TELEMETRY_STAGES),
        ("outcome", c_uint32),
        ("stalls", c_uint32),
        ("skips", c_uint32 * TELEMETRY_SKIPS),
    ]

    @staticmethod
    def type_name() -> str:
        return "awm.Telemetry.v2"


class TeleopState(ctypes.Structure):
    """One teleop device poll of awmd (128 bytes): the device's twist before the streamer's
    limits, flags, this poll's label events, the lag injected into the executed command (ms, 0:
    none) and the events' running counts."""

    KIND = KIND_TELEOP_STATE
    _fields_ = [
        ("header", MsgHeader),
        ("linear", c_double * 3),
        ("angular", c_double * 3),
        ("device", c_uint32),
        ("flags", c_uint32),
        ("events", c_uint32),
        ("lag_ms", c_uint32),
        ("event_counts", c_uint64 * TELEOP_EVENTS),
    ]

    @staticmethod
    def type_name() -> str:
        return "awm.TeleopState.v2"


class PianoStep(ctypes.Structure):
    """Daemon -> RoboPianist simulator, one per control step (45816 bytes)."""

    KIND = KIND_PIANO_STEP
    _fields_ = [
        ("header", MsgHeader),
        ("command", c_uint32),
        ("policy", c_uint32),
        ("episode_seed", c_uint64),
        ("step", c_uint64),
        ("action_len", c_uint32),
        ("lookahead_rows", c_uint32),
        ("action", c_float * PIANO_ACTION_MAX),
        ("future", c_float * (PIANO_LOOKAHEAD_MAX * PIANO_ROW)),
    ]

    @staticmethod
    def type_name() -> str:
        return "awm.PianoStep.v2"


class PianoObs(ctypes.Structure):
    """Simulator -> daemon, the answer to each PianoStep (6352 bytes)."""

    KIND = KIND_PIANO_OBS
    _fields_ = [
        ("header", MsgHeader),
        ("step", c_uint64),
        ("status", c_uint32),
        ("obs_len", c_uint32),
        ("reward", c_double),
        ("f1", c_double),
        ("precision", c_double),
        ("recall", c_double),
        ("song_steps", c_uint64),
        ("observation", c_float * PIANO_OBS_MAX),
        ("error", c_uint8 * PIANO_ERROR_BYTES),
    ]

    @staticmethod
    def type_name() -> str:
        return "awm.PianoObs.v1"

    def error_text(self) -> str:
        """The error text up to the first zero byte (lossy UTF-8), as Rust's error_text()."""
        raw = bytes(self.error)
        n = raw.find(b"\0")
        return raw[: n if n >= 0 else len(raw)].decode("utf-8", errors="replace")

    def set_error(self, text: str) -> None:
        """Writes `text` as zero-padded UTF-8, cut to 127 bytes on a character boundary."""
        b = text.encode("utf-8")[: PIANO_ERROR_BYTES - 1].decode("utf-8", errors="ignore").encode()
        ctypes.memset(ctypes.addressof(self.error), 0, PIANO_ERROR_BYTES)
        ctypes.memmove(ctypes.addressof(self.error), b, len(b))


STRUCTS = [MsgHeader, TwistCommand, ArmState, AudioChunk, CameraFrameHeader, Heartbeat, Telemetry,
           PianoStep, PianoObs, TeleopState]

# Mirror of ipc/src/services.rs: suffix, payload struct, limits.
SERVICES = {
    "twist": dict(suffix="twist_cmd", struct=TwistCommand, max_publishers=2, max_subscribers=4,
                  subscriber_buffer=4, subscriber_max_borrowed=2, history=0, max_nodes=16),
    "arm_state": dict(suffix="arm_state", struct=ArmState, max_publishers=2, max_subscribers=4,
                      subscriber_buffer=4, subscriber_max_borrowed=2, history=1, max_nodes=16),
    "audio": dict(suffix="audio", struct=AudioChunk, max_publishers=2, max_subscribers=4,
                  subscriber_buffer=64, subscriber_max_borrowed=4, history=0, max_nodes=16),
    "camera": dict(suffix="camera", struct=CameraFrameHeader, max_publishers=2, max_subscribers=4,
                   subscriber_buffer=2, subscriber_max_borrowed=1, history=0, max_nodes=16),
    "heartbeat": dict(suffix="heartbeat", struct=Heartbeat, max_publishers=2, max_subscribers=8,
                      subscriber_buffer=2, subscriber_max_borrowed=2, history=1, max_nodes=16),
    "telemetry": dict(suffix="telemetry", struct=Telemetry, max_publishers=2, max_subscribers=4,
                      subscriber_buffer=16, subscriber_max_borrowed=4, history=0, max_nodes=16),
    "piano_step": dict(suffix="piano_step", struct=PianoStep, max_publishers=2, max_subscribers=2,
                       subscriber_buffer=4, subscriber_max_borrowed=2, history=0, max_nodes=8),
    "piano_obs": dict(suffix="piano_obs", struct=PianoObs, max_publishers=2, max_subscribers=2,
                      subscriber_buffer=4, subscriber_max_borrowed=2, history=0, max_nodes=8),
    "teleop": dict(suffix="teleop", struct=TeleopState, max_publishers=2, max_subscribers=4,
                   subscriber_buffer=64, subscriber_max_borrowed=4, history=0, max_nodes=16),
}


def _first_non_finite(values) -> int | None:
    for i, v in enumerate(values):
        if not math.isfinite(v):
            return i
    return None


def _check_piano(msg: ctypes.Structure) -> str | None:
    """PianoStep::check / PianoObs::check of msg.rs, with the same messages."""
    m = type(msg).__name__
    if isinstance(msg, PianoStep):
        if msg.command not in PIANO_COMMANDS:
            return f"{m}.command = {msg.command} is not a known value"
        if msg.policy not in PIANO_POLICIES:
            return f"{m}.policy = {msg.policy} is not a known value"
        if msg.action_len > PIANO_ACTION_MAX:
            return f"{m}.action_len = {msg.action_len} exceeds the maximum {PIANO_ACTION_MAX}"
        if msg.lookahead_rows > PIANO_LOOKAHEAD_MAX:
            return (f"{m}.lookahead_rows = {msg.lookahead_rows} exceeds the maximum "
                    f"{PIANO_LOOKAHEAD_MAX}")
        used = (("action", msg.action[: msg.action_len]),
                ("future", msg.future[: msg.lookahead_rows * PIANO_ROW]))
    else:
        if msg.status not in PIANO_STATUSES:
            return f"{m}.status = {msg.status} is not a known value"
        if msg.obs_len > PIANO_OBS_MAX:
            return f"{m}.obs_len = {msg.obs_len} exceeds the maximum {PIANO_OBS_MAX}"
        used = (("metrics", [msg.reward, msg.f1, msg.precision, msg.recall]),
                ("observation", msg.observation[: msg.obs_len]))
    for field, values in used:
        i = _first_non_finite(values)
        if i is not None:
            return f"{m}.{field}[{i}] is NaN or infinite"
    return None


def check(msg: ctypes.Structure) -> str | None:
    """The first problem of a received message (schema, kind, non-finite floats), or None.

    For PianoStep / PianoObs the text is the Rust check's (``PianoStep.action[3] is NaN or
    infinite``); only the used parts of their arrays are looked at."""
    h = msg.header
    if h.schema_version != SCHEMA_VERSION:
        return f"schema version {h.schema_version}, this script speaks {SCHEMA_VERSION}"
    if h.kind != type(msg).KIND:
        return f"header kind {h.kind} is not {type(msg).KIND}"
    if isinstance(msg, (PianoStep, PianoObs)):
        return _check_piano(msg)
    for name, ctype in msg._fields_:
        if getattr(ctype, "_type_", None) in (c_double, c_float):
            values = list(getattr(msg, name))
            if name == "samples":
                values = values[: min(msg.count, AUDIO_MAX_SAMPLES)]
            if not all(math.isfinite(v) for v in values):
                return f"{name} has NaN/Inf"
    return None


def _bits(values, ctype) -> list[int]:
    """IEEE-754 bit patterns of floats (exact, unlike a decimal round trip through JSON)."""
    fmt, n = ("<d", "<Q") if ctype is c_double else ("<f", "<I")
    return [struct.unpack(n, struct.pack(fmt, v))[0] for v in values]


def to_dict(msg: ctypes.Structure, float_bits: bool = False) -> dict:
    """The message's fields as plain Python values (arrays as lists, enums by value). With
    ``float_bits``, every float array ``x`` also appears as ``x_bits`` (IEEE-754 integers)."""
    out: dict = {}
    for name, ctype in msg._fields_:
        v = getattr(msg, name)
        if isinstance(v, ctypes.Structure):
            out[name] = to_dict(v, float_bits)
        elif isinstance(v, ctypes.Array):
            out[name] = list(v)
            if float_bits and ctype._type_ in (c_double, c_float):
                out[name + "_bits"] = _bits(out[name], ctype._type_)
        else:
            out[name] = v
    if isinstance(msg, AudioChunk):
        n = min(msg.count, AUDIO_MAX_SAMPLES)
        out["samples"] = out["samples"][:n]
        if float_bits:
            out["samples_bits"] = out["samples_bits"][:n]
    if isinstance(msg, (PianoStep, PianoObs)):
        used = ({"action": msg.action_len, "future": msg.lookahead_rows * PIANO_ROW}
                if isinstance(msg, PianoStep) else {"observation": msg.obs_len})
        for name, n in used.items():
            n = min(n, len(out[name]))
            out[name] = out[name][:n]
            if float_bits:
                out[name + "_bits"] = out[name + "_bits"][:n]
        if isinstance(msg, PianoObs):
            out["error"] = msg.error_text()
    return out


def iceoryx_config(root: str):
    """The iceoryx2 config of awm: built-in defaults with global.root-path = root."""
    import iceoryx2 as iox2

    if not root.endswith("/"):
        root += "/"
    cfg = iox2.config.default()
    cfg.global_cfg.root_path = iox2.Path.new(root)  # global_cfg is a view into cfg
    if str(cfg.global_cfg.root_path.to_string()) != root:
        raise RuntimeError(f"iceoryx2 did not take root path {root!r}")
    return cfg


def open_node(root: str, name: str = "awm-py"):
    import iceoryx2 as iox2

    # Owner only when it creates the root, like awm-ipc (never world-writable: issue 22).
    os.makedirs(root, mode=0o700, exist_ok=True)
    return (
        iox2.NodeBuilder.new()
        .name(iox2.NodeName.new(name))
        .config(iceoryx_config(root))
        .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
        .create(iox2.ServiceType.Ipc)
    )


def open_service(node, namespace: str, key: str):
    import iceoryx2 as iox2

    spec = SERVICES[key]
    name = iox2.ServiceName.new(f"{namespace}/{spec['suffix']}")
    b = node.service_builder(name)
    if key == "camera":
        b = b.publish_subscribe(iox2.Slice[c_uint8]).user_header(CameraFrameHeader)
    else:
        b = b.publish_subscribe(spec["struct"])
    b = (
        b.max_publishers(spec["max_publishers"])
        .max_subscribers(spec["max_subscribers"])
        .subscriber_max_buffer_size(spec["subscriber_buffer"])
        .subscriber_max_borrowed_samples(spec["subscriber_max_borrowed"])
        .history_size(spec["history"])
        .max_nodes(spec["max_nodes"])
        .enable_safe_overflow(True)
    )
    return b.open_or_create()


def layout() -> dict:
    structs = {}
    for s in STRUCTS:
        structs[s.__name__] = {
            "size": ctypes.sizeof(s),
            "align": ctypes.alignment(s),
            "type_name": s.type_name(),
            "offsets": {name: getattr(s, name).offset for name, _ in s._fields_},
        }
    services = {
        k: {kk: vv for kk, vv in v.items() if kk != "struct"} | {"struct": v["struct"].__name__}
        for k, v in SERVICES.items()
    }
    enums = {"ArmMode": {str(k): v for k, v in ARM_MODES.items()}}
    return {
        "schema_version": SCHEMA_VERSION,
        "structs": structs,
        "services": services,
        "enums": enums,
    }


def listen(args) -> int:
    try:
        import iceoryx2  # noqa: F401
    except ImportError:
        print(
            "awm_ipc.py: the Python package iceoryx2 is missing; run scripts/setup-python and use "
            ".venv/bin/python",
            file=sys.stderr,
        )
        return 3
    key = args.service
    node = open_node(args.root)
    service = open_service(node, args.namespace, key)
    subscriber = (
        service.subscriber_builder().buffer_size(SERVICES[key]["subscriber_buffer"]).create()
    )
    print(json.dumps({"ready": True, "service": f"{args.namespace}/{SERVICES[key]['suffix']}",
                      "root": args.root}), flush=True)
    received = 0
    deadline = None if args.timeout is None else time.monotonic() + args.timeout
    try:
        while args.count is None or received < args.count:
            sample = subscriber.receive()
            if sample is None:
                if deadline is not None and time.monotonic() > deadline:
                    print(json.dumps({"timeout": True, "received": received}), flush=True)
                    return 1
                time.sleep(0.0005)
                continue
            if key == "camera":
                msg = CameraFrameHeader.from_buffer_copy(sample.user_header().contents)
                d = to_dict(msg, args.float_bits)
                payload = sample.payload()
                d["payload_len"] = payload.len()
                d["payload_head"] = [payload[i] for i in range(min(8, payload.len()))]
            else:
                msg = SERVICES[key]["struct"].from_buffer_copy(sample.payload().contents)
                d = to_dict(msg, args.float_bits)
            d["check"] = check(msg) or "ok"
            del sample
            print(json.dumps(d), flush=True)
            received += 1
    except KeyboardInterrupt:
        pass
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    lp = sub.add_parser("listen", help="subscribe to a service and print each message as a JSON line")
    lp.add_argument("service", choices=sorted(SERVICES))
    lp.add_argument("--count", type=int, default=None, help="exit after this many messages")
    lp.add_argument("--timeout", type=float, default=None,
                    help="give up (exit 1) after this many seconds")
    lp.add_argument("--float-bits", action="store_true",
                    help="also print float arrays as IEEE-754 bit patterns (<field>_bits)")
    lp.add_argument("--root", default=os.environ.get(ROOT_PATH_ENV) or DEFAULT_ROOT_PATH)
    lp.add_argument("--namespace", default=os.environ.get(NAMESPACE_ENV) or DEFAULT_NAMESPACE)
    sub.add_parser("layout", help="print struct sizes, offsets, type names and service limits")
    args = p.parse_args(argv)
    if args.cmd == "layout":
        print(json.dumps(layout()))
        return 0
    return listen(args)


if __name__ == "__main__":
    sys.exit(main())
