"""The command line of awm_view (`awm view` runs it with the project's .venv python)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .recorded import ViewError

DEFAULT_SAVE = "awm-view.rrd"
APP_ID = "awm"


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="awm view",
        description="A recorded episode (`awm record`), optionally with its replay (`awm replay --record`), "
                    "or a running daemon (--live), on one timeline in Rerun. Saves a .rrd by default; "
                    "--spawn opens the Rerun viewer.",
        epilog="`awm view` runs this with the project's .venv python; it also takes --python PATH (or $AWM_PYTHON) "
               "to choose another interpreter.")
    p.add_argument("dir", nargs="?", help="the dataset folder (`awm record --out DIR`)")
    p.add_argument("--episode", type=int, default=0, help="the episode to show (default 0)")
    p.add_argument("--replay", metavar="REPLAY_DIR",
                   help="an `awm replay --record` folder of this episode: the world model's predictions")
    p.add_argument("--live", action="store_true", help="subscribe to a running daemon instead of a dataset")
    p.add_argument("--seconds", type=float, default=None, help="with --live: stop after this long (default: Ctrl-C)")
    p.add_argument("--root", default=None, help="with --live: iceoryx2 root path (default $AWM_IPC_ROOT or /run/awm/iceoryx2/)")
    p.add_argument("--namespace", default=None, help="with --live: service namespace (default $AWM_IPC_NAMESPACE or awm)")
    p.add_argument("--ready-file", default=None, help=argparse.SUPPRESS)  # tests: written once subscribed
    p.add_argument("--save", metavar="FILE.rrd", default=None,
                   help=f"write the recording here (default {DEFAULT_SAVE} unless --spawn)")
    p.add_argument("--spawn", action="store_true", help="open the Rerun viewer (needs a display)")
    p.add_argument("--png", metavar="FILE.png", default=None,
                   help="also render a static PNG with matplotlib (recorded episodes only)")
    p.add_argument("--awm", default=None, help="the awm binary for `awm fbank` (default $AWM_BIN or target/*/awm)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        import rerun as rr
    except ImportError:
        print("awm view: the Python package rerun-sdk is missing: run scripts/setup-python and use .venv/bin/python",
              file=sys.stderr)
        return 3
    if args.live == bool(args.dir):
        print("awm view: give a dataset DIR or --live (one of them)", file=sys.stderr)
        return 2
    if args.live and (args.png or args.replay):
        print("awm view: --png and --replay are for a recorded episode, not --live", file=sys.stderr)
        return 2
    save = args.save or (None if args.spawn else DEFAULT_SAVE)
    rid = "live" if args.live else f"{Path(args.dir).resolve().name}-episode-{args.episode}"
    rec = rr.RecordingStream(APP_ID, recording_id=rid)
    if save:
        Path(save).parent.mkdir(parents=True, exist_ok=True)
    if args.spawn:
        rr.spawn(connect=False)  # the viewer process only; this stream's sinks follow
        if save:
            rec.set_sinks(rr.GrpcSink(), rr.FileSink(save))
        else:
            rec.connect_grpc()
    else:
        rec.save(save)
    try:
        if args.live:
            from .live import main_live

            counts = main_live(args, rec)
        else:
            from .recorded import main_recorded

            counts = main_recorded(args, rec)
    except ViewError as e:
        print(f"awm view: {e}", file=sys.stderr)
        return 1
    finally:
        rec.flush()
        rec.disconnect()
    print(json.dumps({"saved": save, "png": args.png, "rows": counts}))
    return 0
