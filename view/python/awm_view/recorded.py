"""A recorded episode (`awm record`, record/README.md) and, optionally, its replay
(`awm replay --record OUT` / `awm eval water --record`: features.npy, predictions.npy,
predictions.csv) as a Rerun recording on one timeline.

Timelines: ``monotonic`` (a duration: the episode's CLOCK_MONOTONIC ns, as recorded in
``awm.monotonic_ns`` and the audio columns) and ``frame`` (the frame index; a replay's tick index,
which is the same at the dataset's rate). Entities (all in `ENTITIES`):

* ``episode`` — static text: task, label, episode index, frames, sources;
* ``audio/spectrogram`` — per frame, the last `WINDOW_FRAMES` fbank frames heard by then (the
  episode's WAV through `awm fbank`, the daemon's own front end: raw log-Mel energies, 128 bins,
  low frequencies at the bottom), as a colour image;
* ``world_model/predicted`` and ``world_model/heard`` — per recorded model tick of a replay, the
  predicted future spectrogram and the frames of features.npy it predicts;
* ``camera`` — the frames' PNGs as recorded (not decoded);
* ``commands/action`` (the teleop command) and ``commands/executed`` (what awmd published): six
  scalars each; ``arm/pose`` (x, y, z m, theta_x..z rad), ``arm/twist`` (measured) and
  ``arm/mode`` (awm_ipc ArmMode value).
"""

from __future__ import annotations

import csv
import importlib.util
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[3]
FBANK_FRAME_LENGTH = 1102  # 25 ms at 44.1 kHz (awm-audio FbankConfig::default)
FBANK_FRAME_SHIFT = 441  # 10 ms
FBANK_RATE = 44_100
WINDOW_FRAMES = 200  # 2 s of spectrogram per frame's image
TWIST_NAMES = ["vx", "vy", "vz", "wx", "wy", "wz"]
POSE_NAMES = ["x", "y", "z", "theta_x", "theta_y", "theta_z"]
ENTITIES = ["episode", "audio/spectrogram", "camera", "commands/action", "commands/executed",
            "arm/pose", "arm/twist", "arm/mode"]
REPLAY_ENTITIES = ["world_model/predicted", "world_model/heard"]


class ViewError(ValueError):
    """Input the view cannot show: the message names the file and the field."""


def _dataset_module():
    """The project's reader and checks of a recorded dataset (onnx/python/awm_models/train/
    dataset.py), loaded by path: it needs only NumPy and pyarrow, while importing the package
    `awm_models` would import PyTorch."""
    path = REPO / "onnx" / "python" / "awm_models" / "train" / "dataset.py"
    spec = importlib.util.spec_from_file_location("awm_view._recorded_dataset", path)
    if spec is None or not path.is_file():
        raise ViewError(f"{path}: missing (the dataset reader of awm_models)")
    if spec.name in sys.modules:
        return sys.modules[spec.name]
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def find_awm(explicit: str | None) -> Path:
    """The `awm` binary: --awm, $AWM_BIN, or the workspace's target/{debug,release}/awm."""
    if explicit:
        cands = [Path(explicit)]
    elif os.environ.get("AWM_BIN"):
        cands = [Path(os.environ["AWM_BIN"])]
    else:
        cands = [REPO / "target" / "debug" / "awm", REPO / "target" / "release" / "awm"]
    for c in cands:
        if c.is_file() and os.access(c, os.X_OK):
            return c
    raise ViewError(f"{', '.join(map(str, cands))}: no awm binary (the spectrogram is computed by "
                    "`awm fbank`): run `cargo build -p awm-tasks --bin awm`, or pass --awm / set AWM_BIN")


@dataclass
class Replay:
    folder: Path
    features: np.ndarray  # [F, 128] f32, frame k at 10 k ms after the episode's frame 0
    predictions: np.ndarray  # [K, T_out, 128]
    ticks: np.ndarray  # [K] tick index
    deadline_s: np.ndarray  # [K] s after frame 0
    frames_written: np.ndarray  # [K]


@dataclass
class EpisodeView:
    """What the recording holds, kept for the PNG too."""

    dataset: Path
    episode: int
    task: str
    label: str
    fps: int
    monotonic_ns: np.ndarray  # [T]
    action: np.ndarray  # [T, 6]
    executed: np.ndarray  # [T, 6]
    state: np.ndarray  # [T, 12]
    arm_mode: np.ndarray  # [T]
    pngs: list  # [T] PNG bytes
    spectrogram: np.ndarray  # [F, 128] raw log-Mel energies
    spec_ns: np.ndarray  # [F] CLOCK_MONOTONIC at which fbank frame f was complete
    replay: Replay | None = None
    notes: list = field(default_factory=list)

    @property
    def start_ns(self) -> int:
        return int(self.monotonic_ns[0])

    def frame_image(self, i: int) -> np.ndarray:
        import io

        from PIL import Image

        with Image.open(io.BytesIO(self.pngs[i])) as im:
            return np.asarray(im.convert("RGB"))


def _wav_to_clock_ns(ep, wav_pos: np.ndarray) -> np.ndarray:
    """CLOCK_MONOTONIC ns of WAV sample positions (native rate): the sample clock from
    first_sample_ns plus the samples missing in every gap before (record/README.md, "Audio")."""
    pos = wav_pos.astype(np.float64)
    missing = np.zeros_like(pos)
    for g in ep.gaps:
        missing += np.where(pos >= g["at"], g["missing"], 0)
    return (ep.first_sample_ns + (pos + missing) * 1e9 / ep.sample_rate).astype(np.int64)


def _fbank(awm: Path, wav: Path) -> np.ndarray:
    with tempfile.TemporaryDirectory(prefix="awm-view-") as tmp:
        out = Path(tmp) / "fbank.npy"
        r = subprocess.run([str(awm), "fbank", str(wav), "--out", str(out)], capture_output=True, text=True)
        if r.returncode != 0:
            raise ViewError(f"{wav}: audio: `{awm} fbank` failed (exit {r.returncode}): {r.stderr.strip()}")
        return np.load(out)


def _read_replay(folder: Path) -> Replay:
    def need(name):
        p = folder / name
        if not p.is_file():
            raise ViewError(f"{p}: missing (not an `awm replay --record` / `awm eval water --record` folder)")
        return p

    feats = np.load(need("features.npy"))
    preds = np.load(need("predictions.npy"))
    if feats.ndim != 2:
        raise ViewError(f"{folder / 'features.npy'}: shape {feats.shape}, expected [frames, bins]")
    if preds.ndim != 3 or (preds.size and preds.shape[2] != feats.shape[1]):
        raise ViewError(f"{folder / 'predictions.npy'}: shape {preds.shape}, expected [K, T_out, {feats.shape[1]}]")
    rows = list(csv.DictReader(need("predictions.csv").open()))
    if len(rows) != preds.shape[0]:
        raise ViewError(f"{folder / 'predictions.csv'}: rows: {len(rows)}, predictions.npy has {preds.shape[0]}")
    try:
        ticks = np.array([int(r["tick"]) for r in rows], np.int64)
        deadline = np.array([float(r["deadline_s"]) for r in rows], np.float64)
        written = np.array([int(r["frames_written"]) for r in rows], np.int64)
    except (KeyError, ValueError) as e:
        raise ViewError(f"{folder / 'predictions.csv'}: columns tick, deadline_s, frames_written: {e}") from e
    return Replay(folder, feats, preds, ticks, deadline, written)


def load_episode(dataset: Path, episode: int, replay: Path | None, awm: Path) -> EpisodeView:
    """Reads (and checks, with the training reader's checks) episode `episode` of `dataset`."""
    rds = _dataset_module()
    try:
        ds = rds.load(dataset)
    except rds.DatasetError as e:
        raise ViewError(str(e)) from e
    by_index = {e.index: e for e in ds.episodes}
    if episode not in by_index:
        raise ViewError(f"{dataset / rds.EPISODES}: episode_index: no episode {episode} "
                        f"(the dataset has {sorted(by_index)})")
    ep = by_index[episode]
    rep = _read_replay(Path(replay)) if replay is not None else None
    import pyarrow.parquet as pq

    # The two columns the training reader does not keep (the images are not read again).
    extra = [c for c in ("awm.executed_twist", "awm.arm_mode") if c in pq.read_schema(ep.data_path).names]
    t = pq.read_table(ep.data_path, columns=extra)
    executed = rds._floats(t, ep.data_path, "awm.executed_twist", 6) if "awm.executed_twist" in t.column_names \
        else np.full_like(ep.action, np.nan)
    mode = np.asarray(t.column("awm.arm_mode").to_numpy(), np.int64) if "awm.arm_mode" in t.column_names \
        else np.zeros(ep.n_frames, np.int64)
    spec = _fbank(awm, ep.wav_path)
    # Frame f is complete at 44.1 kHz sample shift*f + length: back to the WAV's native rate, then
    # to the clock.
    end_44k = np.arange(spec.shape[0]) * FBANK_FRAME_SHIFT + FBANK_FRAME_LENGTH
    spec_ns = _wav_to_clock_ns(ep, end_44k * ep.sample_rate / FBANK_RATE)
    view = EpisodeView(dataset=Path(dataset), episode=episode, task=ep.task, label=ep.label, fps=ds.fps,
                       monotonic_ns=ep.monotonic_ns, action=ep.action, executed=executed, state=ep.state,
                       arm_mode=mode, pngs=ep.images.pngs, spectrogram=spec, spec_ns=spec_ns, replay=rep)
    return view


def _colour(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """[bins, cols] values → [bins, cols, 3] uint8 (viridis), bin 0 at the bottom."""
    from matplotlib import colormaps

    x = np.clip((values - lo) / max(hi - lo, 1e-9), 0, 1)
    rgb = colormaps["viridis"](x[::-1])[..., :3]
    return (rgb * 255).astype(np.uint8)


def spectrogram_window(view: EpisodeView, t_ns: int) -> np.ndarray:
    """[128, WINDOW_FRAMES] of the spectrogram complete by t_ns (left-padded with its minimum)."""
    n = int(np.searchsorted(view.spec_ns, t_ns, side="right"))
    lo = float(view.spectrogram.min()) if view.spectrogram.size else 0.0
    win = np.full((WINDOW_FRAMES, view.spectrogram.shape[1]), lo, np.float32)
    part = view.spectrogram[max(0, n - WINDOW_FRAMES):n]
    if len(part):
        win[-len(part):] = part
    return win.T


def log_episode(rec, view: EpisodeView) -> dict:
    """Logs `view` into the Rerun recording stream `rec`; returns the rows logged per entity."""
    import rerun as rr

    counts = {k: 0 for k in ENTITIES + (REPLAY_ENTITIES if view.replay else [])}
    src = [f"dataset {view.dataset}, episode {view.episode}",
           "spectrogram: the WAV through `awm fbank` (the daemon's front end), raw log-Mel energies"]
    if view.replay:
        src.append(f"predictions: {view.replay.folder} (`awm replay --record`)")
    text = (f"# {view.task or '(no task)'}\n\n* label: **{view.label}**\n* episode: {view.episode}\n"
            f"* frames: {len(view.monotonic_ns)} at {view.fps} Hz\n" + "".join(f"* {s}\n" for s in src))
    rec.log("episode", rr.TextDocument(text, media_type=rr.MediaType.MARKDOWN), static=True)
    counts["episode"] += 1
    for ent, names in (("commands/action", TWIST_NAMES), ("commands/executed", TWIST_NAMES),
                       ("arm/pose", POSE_NAMES), ("arm/twist", TWIST_NAMES), ("arm/mode", ["mode"])):
        rec.log(ent, rr.SeriesLines(names=names), static=True)
    spec = view.spectrogram
    lo, hi = (float(spec.min()), float(spec.max())) if spec.size else (0.0, 1.0)
    for i, t_ns in enumerate(view.monotonic_ns):
        rec.set_time("monotonic", duration=np.timedelta64(int(t_ns), "ns"))
        rec.set_time("frame", sequence=i)
        rec.log("audio/spectrogram", rr.Image(_colour(spectrogram_window(view, int(t_ns)), lo, hi)))
        rec.log("camera", rr.EncodedImage(contents=view.pngs[i], media_type="image/png"))
        rec.log("commands/action", rr.Scalars(view.action[i].astype(np.float64)))
        rec.log("commands/executed", rr.Scalars(view.executed[i].astype(np.float64)))
        rec.log("arm/pose", rr.Scalars(view.state[i, :6].astype(np.float64)))
        rec.log("arm/twist", rr.Scalars(view.state[i, 6:12].astype(np.float64)))
        rec.log("arm/mode", rr.Scalars([float(view.arm_mode[i])]))
        for k in ("audio/spectrogram", "camera", "commands/action", "commands/executed", "arm/pose",
                  "arm/twist", "arm/mode"):
            counts[k] += 1
    if view.replay:
        r = view.replay
        for k in range(len(r.ticks)):
            t_ns = view.start_ns + int(round(r.deadline_s[k] * 1e9))
            rec.set_time("monotonic", duration=np.timedelta64(t_ns, "ns"))
            rec.set_time("frame", sequence=int(r.ticks[k]))
            pred = r.predictions[k]  # [T_out, bins], normalised to [-1, 1]
            heard = np.full_like(pred, -1.0)
            got = r.features[r.frames_written[k]: r.frames_written[k] + len(pred)]
            heard[: len(got)] = got
            rec.log("world_model/predicted", rr.Image(_colour(pred.T, -1.0, 1.0)))
            rec.log("world_model/heard", rr.Image(_colour(heard.T, -1.0, 1.0)))
            counts["world_model/predicted"] += 1
            counts["world_model/heard"] += 1
    return counts


def render_png(view: EpisodeView, path: Path, width_px: int = 1200, height_px: int = 900) -> None:
    """A static picture of the data the recording holds: the spectrogram heard, the commands, the
    arm's position and a camera frame (and, with a replay, one predicted future beside the frames
    it predicts). Exactly width_px x height_px."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dpi = 100
    t0 = view.start_ns
    t = (view.monotonic_ns - t0) * 1e-9
    fig = plt.figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi)
    gs = fig.add_gridspec(3, 3, width_ratios=[2.2, 2.2, 1.3], hspace=0.45, wspace=0.3)
    ax = fig.add_subplot(gs[0, :2])
    ts = (view.spec_ns - t0) * 1e-9
    if view.spectrogram.size:
        ax.imshow(view.spectrogram.T, origin="lower", aspect="auto", cmap="viridis",
                  extent=[ts[0], ts[-1], 0, view.spectrogram.shape[1]])
    ax.set_title("heard: awm fbank log-Mel (raw)")
    ax.set_ylabel("mel bin")
    ax.set_xlim(min(t[0], ts[0] if len(ts) else 0), max(t[-1], ts[-1] if len(ts) else 0))
    ax2 = fig.add_subplot(gs[1, :2], sharex=ax)
    for j, n in enumerate(TWIST_NAMES[:3]):
        ax2.plot(t, view.action[:, j], label=f"action {n}")
        ax2.plot(t, view.executed[:, j], "--", label=f"executed {n}")
    ax2.set_title("commands (m/s)")
    ax2.legend(fontsize=7, ncol=3, loc="upper right")
    ax3 = fig.add_subplot(gs[2, :2], sharex=ax)
    for j, n in enumerate(POSE_NAMES[:3]):
        ax3.plot(t, view.state[:, j], label=n)
    ax3.set_title("arm: tool position (m)")
    ax3.set_xlabel("s since frame 0 (CLOCK_MONOTONIC)")
    ax3.legend(fontsize=7, loc="upper right")
    mid = len(view.pngs) // 2
    axc = fig.add_subplot(gs[0, 2])
    axc.imshow(view.frame_image(mid))
    axc.set_title(f"camera, frame {mid}", fontsize=9)
    axc.axis("off")
    axt = fig.add_subplot(gs[1, 2])
    axt.axis("off")
    axt.text(0, 1, f"{view.task}\nlabel: {view.label}\nepisode {view.episode}\n{len(t)} frames, {view.fps} Hz",
             va="top", fontsize=9)
    if view.replay and len(view.replay.ticks):
        r = view.replay
        k = len(r.ticks) // 2
        pred = r.predictions[k]
        heard = np.full_like(pred, -1.0)
        got = r.features[r.frames_written[k]: r.frames_written[k] + len(pred)]
        heard[: len(got)] = got
        axp = fig.add_subplot(gs[2, 2])
        axp.imshow(np.concatenate([heard.T, pred.T], axis=0), origin="lower", aspect="auto",
                   cmap="viridis", vmin=-1, vmax=1)
        axp.set_title(f"tick {r.ticks[k]}: heard (low) / predicted (high)", fontsize=8)
        axp.axis("off")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def main_recorded(args, rec) -> dict:
    awm = find_awm(args.awm)
    view = load_episode(Path(args.dir), args.episode, Path(args.replay) if args.replay else None, awm)
    counts = log_episode(rec, view)
    if args.png:
        render_png(view, Path(args.png))
    return counts


if __name__ == "__main__":  # pragma: no cover
    sys.exit("run `python -m awm_view`")
