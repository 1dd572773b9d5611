"""The click bundle of the hear -> act benchmark (bench/README.md, "Hear -> act"): a copy of a
model folder whose action chunk answers a loud sound at once.

Every graph and the manifest of MODEL_DIR go to OUT; three graphs are then rewritten, each still
satisfying the contract (same inputs, outputs, shapes, dtypes, metadata):

  audio_encoder  latents = loud (every value), where loud = clamp(8 * mean_f(ind_f), 0, 1) over
                 the newest 8 frames f of the window (the last latent token's frames), and
                 ind_f = clamp(gain * (mean_mel(spec[f]) - threshold), 0, 1): exactly 0 while
                 every newest frame is quiet, 1 as soon as one of them is loud.
  policy_obs     obs_cond = mean(current_latents) (every value): the loud flag.
  policy_field   velocity = (target - x_t) / (1 - t), target = loud * speed on axis vx for the
                 first `--steps` chunk steps and 0 elsewhere: the straight path to the target
                 from wherever the integration starts (any noise), so `steps` Euler steps from
                 t = 0 land on it (exactly, from zero noise: `policy_noise = "zero"`). A quiet
                 window gives an exactly zero chunk.

The original computation of each rewritten graph is kept and adds exactly 0 to the new output
(relu(-1 - r^2) of its mean r, the trick of fault_models.py), so a tick costs what the bundled
graphs cost: the benchmark's inference time is the real one. The world model, the decoder and
the image encoder are the bundled ones, unchanged.

    .venv/bin/python onnx/python/click_models.py onnx/models/realtime /tmp/click
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import helper, numpy_helper

NEWEST = 8  # frames: one latent token (frames_per_latent)


def _const(g: onnx.GraphProto, name: str, value) -> str:
    g.initializer.append(numpy_helper.from_array(np.asarray(value), name))
    return name


def _reroute_output(g: onnx.GraphProto, name: str) -> str:
    inner = f"{name}__bundled"
    for node in g.node:
        for i, o in enumerate(node.output):
            if o == name:
                node.output[i] = inner
    return inner


def _zero_of(g: onnx.GraphProto, inner: str, p: str) -> str:
    """A scalar that is exactly 0 for every finite `inner` but depends on it at run time."""
    m1 = _const(g, f"{p}__minus_one", np.float32(-1.0))
    g.node.extend([
        helper.make_node("ReduceMean", [inner], [f"{p}__r"], keepdims=0, name=f"{p}__mean_bundled"),
        helper.make_node("Mul", [f"{p}__r", f"{p}__r"], [f"{p}__r2"], name=f"{p}__square"),
        helper.make_node("Mul", [f"{p}__r2", m1], [f"{p}__neg_r2"], name=f"{p}__negate"),
        helper.make_node("Add", [f"{p}__neg_r2", m1], [f"{p}__below0"], name=f"{p}__below0"),
        helper.make_node("Relu", [f"{p}__below0"], [f"{p}__z"], name=f"{p}__zero"),
    ])
    return f"{p}__z"


def _clamp01(g: onnx.GraphProto, x: str, p: str) -> str:
    """clamp(x, 0, 1) = relu(x) - relu(x - 1), in the contract's ops (no Sub, no Clip)."""
    m1 = _const(g, f"{p}__m1", np.float32(-1.0))
    g.node.extend([
        helper.make_node("Relu", [x], [f"{p}__pos"], name=f"{p}__relu"),
        helper.make_node("Add", [x, m1], [f"{p}__xm1"], name=f"{p}__minus1"),
        helper.make_node("Relu", [f"{p}__xm1"], [f"{p}__over"], name=f"{p}__relu_over"),
        helper.make_node("Mul", [f"{p}__over", m1], [f"{p}__neg_over"], name=f"{p}__neg_over"),
        helper.make_node("Add", [f"{p}__pos", f"{p}__neg_over"], [f"{p}__clamped"], name=f"{p}__clamp"),
    ])
    return f"{p}__clamped"


def _shape(model: onnx.ModelProto, name: str) -> list[int]:
    for v in list(model.graph.output) + list(model.graph.input):
        if v.name == name:
            return [d.dim_value for d in v.type.tensor_type.shape.dim]
    raise KeyError(name)


def rewrite_encoder(model: onnx.ModelProto, threshold: float, gain: float) -> onnx.ModelProto:
    g = model.graph
    spec = g.input[0].name
    t_in = _shape(model, spec)[2]
    out = g.output[0].name
    out_shape = _shape(model, out)
    z = _zero_of(g, _reroute_output(g, out), "enc")
    g.node.extend([
        helper.make_node(
            "Slice",
            [spec, _const(g, "enc__starts", np.array([t_in - NEWEST], np.int64)),
             _const(g, "enc__ends", np.array([t_in], np.int64)),
             _const(g, "enc__axes", np.array([2], np.int64))],
            ["enc__newest"], name="enc__newest_frames"),
        helper.make_node("ReduceMean", ["enc__newest"], ["enc__frame_mean"], axes=[3], keepdims=1,
                         name="enc__mel_mean"),
        helper.make_node("Mul", ["enc__frame_mean", _const(g, "enc__gain", np.float32(gain))],
                         ["enc__scaled"], name="enc__scale"),
        helper.make_node("Add", ["enc__scaled", _const(g, "enc__offset", np.float32(-gain * threshold))],
                         ["enc__above"], name="enc__threshold"),
    ])
    ind = _clamp01(g, "enc__above", "enc_ind")
    g.node.extend([
        helper.make_node("ReduceMean", [ind], ["enc__share"], keepdims=0, name="enc__share_loud"),
        helper.make_node("Mul", ["enc__share", _const(g, "enc__n", np.float32(NEWEST))], ["enc__count"],
                         name="enc__count"),
    ])
    loud = _clamp01(g, "enc__count", "enc_loud")
    g.node.extend([
        helper.make_node("Add", [loud, z], ["enc__loud_z"], name="enc__plus0"),
        helper.make_node("Mul", [_const(g, "enc__ones", np.ones(out_shape, np.float32)), "enc__loud_z"], [out],
                         name="enc__broadcast"),
    ])
    return model


def rewrite_policy_obs(model: onnx.ModelProto) -> onnx.ModelProto:
    g = model.graph
    out = g.output[0].name
    out_shape = _shape(model, out)
    z = _zero_of(g, _reroute_output(g, out), "obs")
    g.node.extend([
        helper.make_node("ReduceMean", ["current_latents"], ["obs__loud"], keepdims=0, name="obs__loud"),
        helper.make_node("Add", ["obs__loud", z], ["obs__loud_z"], name="obs__plus0"),
        helper.make_node("Mul", [_const(g, "obs__ones", np.ones(out_shape, np.float32)), "obs__loud_z"], [out],
                         name="obs__broadcast"),
    ])
    return model


def rewrite_policy_field(model: onnx.ModelProto, speed: float, steps: int) -> onnx.ModelProto:
    g = model.graph
    out = g.output[0].name
    shape = _shape(model, out)  # [1, H, A]
    if steps < 1 or steps > shape[1]:
        raise ValueError(f"--steps {steps}: must be in 1..={shape[1]} (the chunk's horizon H)")
    z = _zero_of(g, _reroute_output(g, out), "fld")
    profile = np.zeros(shape, np.float32)
    profile[0, :steps, 0] = speed  # vx, m/s
    m1 = _const(g, "fld__m1", np.float32(-1.0))
    g.node.extend([
        helper.make_node("ReduceMean", ["obs_cond"], ["fld__loud"], keepdims=0, name="fld__loud"),
        helper.make_node("Mul", [_const(g, "fld__profile", profile), "fld__loud"], ["fld__target"],
                         name="fld__target"),
        helper.make_node("Mul", ["x_t", m1], ["fld__neg_x"], name="fld__neg_x"),
        helper.make_node("Add", ["fld__target", "fld__neg_x"], ["fld__to_go"], name="fld__to_go"),
        helper.make_node("Mul", ["t", m1], ["fld__neg_t"], name="fld__neg_t"),
        helper.make_node("Add", ["fld__neg_t", _const(g, "fld__one", np.float32(1.0))], ["fld__left"],
                         name="fld__time_left"),
        helper.make_node("Div", ["fld__to_go", "fld__left"], ["fld__v"], name="fld__straight"),
        helper.make_node("Add", ["fld__v", z], [out], name="fld__plus0"),
    ])
    return model


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model_dir", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--threshold", type=float, default=-0.4,
                   help="mel-mean of a loud frame in the normalised [-1, 1] scale (default -0.4: "
                        "a frame of 1e-4 noise is about -0.79, one whose last 1 ms holds a 0.5 "
                        "noise burst about -0.47, 2 ms -0.20, 25 ms +0.47)")
    p.add_argument("--gain", type=float, default=20.0, help="indicator slope (default 20)")
    p.add_argument("--speed", type=float, default=0.05, help="vx of a loud chunk, m/s (default 0.05)")
    p.add_argument("--steps", type=int, default=8, help="loud chunk steps from step 0 (default 8)")
    a = p.parse_args(argv)

    manifest_path = a.model_dir / "manifest.json"
    try:
        manifest = json.loads(manifest_path.read_text())
    except (OSError, ValueError) as e:
        print(f"click_models: {manifest_path}: {e}", file=sys.stderr)
        return 1
    graphs = manifest.get("graphs", {})
    for name in ("audio_encoder", "policy_obs", "policy_field"):
        if name not in graphs:
            print(f"click_models: {manifest_path} has no graph {name!r} (has {sorted(graphs)})", file=sys.stderr)
            return 1
    a.out.mkdir(parents=True, exist_ok=True)
    for f in a.model_dir.iterdir():
        if f.is_file():
            shutil.copy2(f, a.out / f.name)
    rewrites = {
        "audio_encoder": lambda m: rewrite_encoder(m, a.threshold, a.gain),
        "policy_obs": rewrite_policy_obs,
        "policy_field": lambda m: rewrite_policy_field(m, a.speed, a.steps),
    }
    for name, rewrite in rewrites.items():
        file = graphs[name]["file"]
        try:
            model = rewrite(onnx.load(a.model_dir / file))
        except ValueError as e:
            print(f"click_models: {name}: {e}", file=sys.stderr)
            return 1
        onnx.checker.check_model(model)
        onnx.save(model, a.out / file)
        # A bundle of its own: its manifest describes the rewritten graphs (the daemon refuses a
        # graph whose SHA-256 or size differs from its manifest's).
        data = (a.out / file).read_bytes()
        graphs[name]["sha256"] = hashlib.sha256(data).hexdigest()
        graphs[name]["bytes"] = len(data)
        graphs[name]["ops"] = sorted({n.op_type for n in model.graph.node})
    manifest["click_model"] = {"threshold": a.threshold, "gain": a.gain, "speed": a.speed,
                               "steps": a.steps, "newest_frames": NEWEST,
                               "rewritten": sorted(rewrites)}
    (a.out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    print(f"click_models: {a.out}: {manifest['click_model']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
