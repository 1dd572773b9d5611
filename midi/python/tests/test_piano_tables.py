"""piano_tables.py: the README's piano tables come from measurement files, into marked blocks only."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import piano_tables as pt  # noqa: E402


def run(song, policy, g, w, n, gap="auto"):
    runs = {k: {"f1": f, "precision": 1.0, "recall": f, "steps": 451}
            for k, f in (("groundtruth", g), ("worldmodel", w), ("none", n))}
    closed = (w - n) / (g - n) if gap == "auto" else gap
    return {"song": song, "lookahead": "all", "horizon": 10, "policy": policy, "runs": runs,
            "gap_closed": closed}


def test_the_piano_table_has_a_row_per_run_with_the_gap():
    t = pt.piano_table([run("twinkle", "scripted", 0.95, 0.92, 0.90),
                        run("nocturne", "scripted", 0.60, 0.55, 0.55, gap=0.0),
                        run("nocturne", "actor x", 0.5, 0.5, 0.5, gap=None)])
    lines = t.splitlines()
    assert len(lines) == 2 + 3
    assert lines[2].startswith("| nocturne | actor x |") and "— (no gap)" in lines[2]
    assert "| 0 % |" in lines[3]
    assert lines[4].startswith("| twinkle | scripted | 10 | 0.950 (1.000 / 0.950) | 0.920")
    assert "| 40 % |" in lines[4]


def test_a_block_is_replaced_and_nothing_else(tmp_path):
    text = "intro\n<!-- bench-piano:piano begin -->\nold\n<!-- bench-piano:piano end -->\nafter\n"
    out = pt.replace_block(text, "piano", "new table")
    assert out == "intro\n<!-- bench-piano:piano begin -->\nnew table\n<!-- bench-piano:piano end -->\nafter\n"
    assert pt.replace_block(out, "piano", "new table") == out  # idempotent
    with pytest.raises(pt.TableError, match="no block 'wm'"):
        pt.replace_block(text, "wm", "x")
    with pytest.raises(pt.TableError, match="more than once"):
        pt.replace_block(text + text, "piano", "x")


def test_the_cli_writes_the_readme_from_the_files_and_refuses_bad_ones(tmp_path):
    d = tmp_path / "runs"
    d.mkdir()
    (d / "piano-twinkle.json").write_text(json.dumps(run("twinkle", "scripted", 0.9, 0.9, 0.8)))
    readme = tmp_path / "README.md"
    readme.write_text("a\n<!-- bench-piano:piano begin -->\n<!-- bench-piano:piano end -->\nb\n")
    assert pt.main(["piano", "--in", str(d), "--readme", str(readme)]) == 0
    text = readme.read_text()
    assert "| twinkle | scripted | 10 | 0.900" in text and "| 100 % |" in text
    assert text.startswith("a\n") and text.endswith("b\n")
    (d / "piano-bad.json").write_text(json.dumps({"lookahead": "groundtruth", "f1": 0.9}))
    assert pt.main(["piano", "--in", str(d), "--readme", str(readme)]) == 2
    assert readme.read_text() == text, "a bad file changes nothing"


def test_a_single_run_fills_its_own_column_only(tmp_path):
    one = {"song": "twinkle", "lookahead": "none", "horizon": 0, "policy": "actor a",
           "f1": 0.8, "precision": 1.0, "recall": 0.8, "steps": 451}
    p = tmp_path / "piano-one.json"
    p.write_text(json.dumps(one))
    t = pt.piano_table([pt.load_run(p)])
    row = t.splitlines()[2]
    assert row == "| twinkle | actor a | 0 | — | — | 0.800 (1.000 / 0.800) | — | 451 |", row


def test_a_duet_run_names_the_robots_part_in_its_row():
    duet = dict(run("twinkle", "scripted", 0.96, 0.91, 0.93), part="left")
    t = pt.piano_table([duet, run("twinkle", "scripted", 0.95, 0.92, 0.90)])
    rows = t.splitlines()[2:]
    assert rows[0].startswith("| twinkle | scripted | 10 |"), rows
    assert rows[1].startswith("| twinkle (duet: robot left hand) | scripted | 10 | 0.960"), rows
    assert "| -67 % |" in rows[1]
