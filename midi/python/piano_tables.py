#!/usr/bin/env python3
"""The piano duet's README tables, regenerated from measurements (issue 25), never copied by hand.

    piano_tables.py piano --in DIR --readme midi/README.md   # DIR/piano-*.json -> block "piano"
    piano_tables.py block --name NAME --from FILE.md --readme midi/README.md

``piano``: every ``DIR/piano-*.json`` is one ``awm eval piano --lookahead all --json`` object (one
song, one policy), or a single-lookahead one (an actor whose observation has no future rows
plays ``none`` only); the table has a row per (song, policy) with the F1 (precision / recall) of the
ground-truth, world-model and no-lookahead runs and the share of the none -> ground-truth gap the
world model closes. ``block``: a markdown file (e.g. ``eval_midi_wm.py --markdown``'s table) goes
into the block as it is.

A block is the text between ``<!-- bench-piano:NAME begin -->`` and
``<!-- bench-piano:NAME end -->`` in the README; everything outside is left byte for byte. A README
without the block's markers is an error naming them (a table never lands in the wrong place).
``scripts/bench-piano`` runs the measurements and then this.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

LOOKAHEADS = ("groundtruth", "worldmodel", "none")


class TableError(ValueError):
    """A measurement file or README that cannot make a table (names the file and what)."""


def markers(name: str) -> tuple[str, str]:
    return f"<!-- bench-piano:{name} begin -->", f"<!-- bench-piano:{name} end -->"


def replace_block(text: str, name: str, body: str, where: str = "README") -> str:
    """``text`` with the block ``name`` replaced by ``body`` (one newline on each side)."""
    begin, end = markers(name)
    i, j = text.find(begin), text.find(end)
    if i < 0 or j < 0 or j < i:
        raise TableError(f"{where}: no block {name!r}: expected the lines {begin} and {end}, in that order")
    if text.find(begin, i + 1) >= 0 or text.find(end, j + 1) >= 0:
        raise TableError(f"{where}: block {name!r} appears more than once")
    return text[: i + len(begin)] + "\n" + body.strip("\n") + "\n" + text[j:]


def _f(x) -> str:
    return "—" if x is None else f"{x:.3f}"


def load_run(path: Path) -> dict:
    try:
        v = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise TableError(f"{path}: not a JSON object from awm eval piano --json: {e}") from e
    la = v.get("lookahead")
    if la in LOOKAHEADS:  # one run (an actor without future rows plays none only)
        lack = [k for k in ("song", "f1", "precision", "recall", "steps") if k not in v]
        if lack:
            raise TableError(f"{path}: a single run lacks {lack}")
        return {"song": v["song"], "lookahead": la, "horizon": v.get("horizon", 0),
                "policy": v.get("policy"), "part": v.get("part", "both"), "runs": {la: v},
                "gap_closed": None}
    if la != "all" or not isinstance(v.get("runs"), dict):
        raise TableError(f"{path}: not an `awm eval piano --json` object (lookahead = {la!r})")
    missing = [k for k in LOOKAHEADS if k not in v["runs"]]
    if missing:
        raise TableError(f"{path}: runs lack {missing}")
    return v


def _part(v: dict) -> str:
    """The robot's part: ``both`` (the whole song) or the duet's hand (``--duet``)."""
    return v.get("part") or next(iter(v["runs"].values())).get("part") or "both"


def piano_table(runs: list[dict]) -> str:
    """Markdown: one row per (song, policy), sorted by song then policy."""
    head = ("| song | policy | horizon | ground-truth lookahead | world-model lookahead | "
            "no lookahead | gap closed by the world model | steps |\n|---|---|---|---|---|---|---|---|")
    rows = []
    for v in sorted(runs, key=lambda v: (v["song"], _part(v), str(v["policy"]))):
        cells = []
        for k in LOOKAHEADS:
            r = v["runs"].get(k)
            cells.append("—" if r is None else
                         f"{_f(r['f1'])} ({_f(r['precision'])} / {_f(r['recall'])})")
        g = v.get("gap_closed")
        gap = ("—" if len(v["runs"]) == 1 else "— (no gap)") if g is None else f"{100 * g:.0f} %"
        steps = next(iter(v["runs"].values()))["steps"]
        song = v["song"] if _part(v) == "both" else f"{v['song']} (duet: robot {_part(v)} hand)"
        rows.append(f"| {song} | {v['policy']} | {v['horizon']} | " + " | ".join(cells)
                    + f" | {gap} | {steps} |")
    return head + "\n" + "\n".join(rows)


def cmd_piano(a) -> int:
    files = sorted(Path(a.input).glob("piano-*.json"))
    if not files:
        raise TableError(f"{a.input}: no piano-*.json (awm eval piano --lookahead all --json outputs)")
    table = piano_table([load_run(f) for f in files])
    note = (f"\n\nF1 (precision / recall), RoboPianist's key-press metrics, whole songs unless "
            f"steps says otherwise; `scripts/bench-piano` wrote this from {len(files)} runs.")
    readme = Path(a.readme)
    readme.write_text(replace_block(readme.read_text(), "piano", table + note, str(readme)))
    print(table)
    return 0


def cmd_block(a) -> int:
    readme = Path(a.readme)
    body = Path(getattr(a, "from")).read_text()
    readme.write_text(replace_block(readme.read_text(), a.name, body, str(readme)))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("piano")
    p.add_argument("--in", dest="input", required=True)
    p.add_argument("--readme", required=True)
    b = sub.add_parser("block")
    b.add_argument("--name", required=True)
    b.add_argument("--from", required=True)
    b.add_argument("--readme", required=True)
    a = ap.parse_args(argv)
    try:
        return {"piano": cmd_piano, "block": cmd_block}[a.cmd](a)
    except TableError as e:
        print(f"piano_tables.py: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
