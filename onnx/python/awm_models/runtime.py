"""The bundled graphs through Python ONNX Runtime: sessions configured as the Rust runtime runs
them (1 intra-op thread, sequential execution, no spinning) and the same control tick."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort

from .contract import load_contract, profile_graphs

GRAPHS = profile_graphs("water")


def session_options(threads: int = 1) -> ort.SessionOptions:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.log_severity_level = 3
    return so


def load_sessions(model_dir: Path | str, threads: int = 1) -> dict[str, ort.InferenceSession]:
    so = session_options(threads)
    return {g: ort.InferenceSession(str(Path(model_dir) / f"{g}.onnx"), so,
                                    providers=["CPUExecutionProvider"]) for g in GRAPHS}


def wants_tool_position(policy_obs: ort.InferenceSession) -> bool:
    """Whether a policy_obs graph declares the optional ``tool_position`` input."""
    return any(i.name == "tool_position" for i in policy_obs.get_inputs())


def euler(field, x0: np.ndarray, steps: int) -> np.ndarray:
    """x <- x + dt * v(x, t), t = i/steps as float32 [1], dt = 1/steps (float32 arithmetic)."""
    x = x0.astype(np.float32)
    dt = np.float32(1.0 / steps)
    for i in range(steps):
        t = np.array([i / steps], dtype=np.float32)
        x = (x + dt * field(x, t)).astype(np.float32)
    return x


def ort_tick(s: dict[str, ort.InferenceSession], spec: np.ndarray, image: np.ndarray,
             frame_cond: np.ndarray, noise_wm: np.ndarray, noise_policy: np.ndarray,
             wm_steps: int, policy_steps: int,
             tool_position: np.ndarray | None = None, decode: bool = True) -> dict[str, np.ndarray]:
    """One control tick (onnx/CONTRACT.md). ``tool_position`` [1, 3] is required by, and only
    given to, a policy_obs graph that declares the optional input. ``decode=False`` skips the
    audio decoder (``predicted_spec`` is then None), as ``decode_prediction = false`` does."""
    cur = s["audio_encoder"].run(None, {"spec": spec})[0]
    wm = s["world_model_field"]
    fut = euler(lambda x, t: wm.run(None, {"x_t": x, "t": t, "context": cur, "frame_cond": frame_cond})[0],
                noise_wm, wm_steps)
    spec_out = s["audio_decoder"].run(None, {"latents": fut})[0] if decode else None
    feats = s["image_encoder"].run(None, {"image": image})[0]
    feeds = {"current_latents": cur, "future_latents": fut, "image_features": feats}
    if wants_tool_position(s["policy_obs"]):
        if tool_position is None:
            raise ValueError("policy_obs declares tool_position: give the tool position [1, 3]")
        feeds["tool_position"] = np.asarray(tool_position, dtype=np.float32).reshape(1, 3)
    obs = s["policy_obs"].run(None, feeds)[0]
    pf = s["policy_field"]
    actions = euler(lambda x, t: pf.run(None, {"obs_cond": obs, "x_t": x, "t": t})[0],
                    noise_policy, policy_steps)
    return {"current_latents": cur, "future_latents": fut, "predicted_spec": spec_out,
            "image_features": feats, "obs_cond": obs, "actions": actions}
