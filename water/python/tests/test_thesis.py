"""thesis.py: the Wilson interval, the grouping by variant and seed, the refusals, and a short
guard of the real pipeline (awm eval water on the committed hard bundles, 2 trials each)."""

import json
import os
import shutil
from pathlib import Path

import pytest

import thesis

REPO = Path(__file__).resolve().parents[3]
AWM = Path(os.environ.get("AWM_BIN", REPO / "target" / "debug" / "awm"))
HARD = [REPO / "onnx" / "models" / n for n in ("water-hard", "water-hard-baseline", "water-hard-present")]


def test_wilson_at_known_points():
    # Wilson (1927) at z = 1.96: 0/10 -> [0, 0.2775], 5/10 -> [0.2366, 0.7634], 29/30 -> [0.8333, 0.9941].
    assert thesis.wilson(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert thesis.wilson(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert thesis.wilson(29, 30) == pytest.approx((0.8333, 0.9941), abs=1e-4)
    with pytest.raises(ValueError):
        thesis.wilson(0, 0)


def _bundle(tmp: Path, name: str, variant: str, policy_seed) -> Path:
    d = tmp / name
    d.mkdir()
    # As train_water.py writes them: the settings in training.json, the stages in the manifest.
    (d / "manifest.json").write_text(json.dumps({"variant": variant, "seed": 0, "command": "x",
                                                 "training": {"autoencoder": {}}}))
    (d / "training.json").write_text(json.dumps({"train_config": {"seed": 0, "policy_train_seed": policy_seed}}))
    return d


def _report(models: Path, statuses: list[str], seed=100, scene="hard") -> dict:
    per = [{"seed": seed + i, "status": s, "success": s == "success"} for i, s in enumerate(statuses)]
    return {"format": "awm-eval-water", "scene": scene, "seed": seed, "trials": len(per), "models": str(models),
            "successes": sum(t["success"] for t in per), "per_trial": per}


def test_summary_groups_by_variant_and_seed(tmp_path):
    ok, ov, out = "success", "overflow", "outside-window"
    reps = []
    for name, variant, ps, st in (("a0", "lookahead", None, [ok, ok, ok, ov]), ("a1", "lookahead", 1, [ok, ok, ov, ov]),
                                  ("b0", "no_lookahead", None, [ok, ov, out, ov]), ("b1", "no_lookahead", 1, [ov, ov, ov, ov]),
                                  ("p0", "present", None, [ok, ok, out, out])):
        r = _report(_bundle(tmp_path, name, variant, ps), st)
        r["_file"] = f"{name}.json"
        reps.append(r)
    s = thesis.summarise(reps)
    la, nl = s["variants"]["lookahead"], s["variants"]["no_lookahead"]
    assert [x["policy_seed"] for x in la["seeds"]] == [0, 1]  # None: the world model's seed
    assert la["mean_rate"] == pytest.approx((3 / 4 + 2 / 4) / 2) and la["pooled"] == [5, 8]
    assert nl["seeds"][0]["failures"] == {"outside-window": 1, "overflow": 2}
    assert nl["pooled_wilson95"] == pytest.approx(list(thesis.wilson(1, 8)))
    g = s["gaps"]["lookahead - no_lookahead"]
    assert g["per_seed_pp"] == pytest.approx([50.0, 50.0]) and g["mean_pp"] == pytest.approx(50.0)
    assert g["pooled_intervals_separated"] is False  # 8 trials each: the intervals overlap
    assert list(s["variants"]) == ["lookahead", "present", "no_lookahead"]
    md = thesis.markdown(s)
    assert "| lookahead | 1 | 2 / 4 |" in md and "| lookahead - no_lookahead | +50.0 pp |" in md

    # Reports over other trials are not compared.
    odd = _report(Path(reps[0]["models"]), [ok, ok, ok, ok], seed=999)
    odd["_file"] = "odd.json"
    with pytest.raises(ValueError, match="odd.json: .*not the same trials"):
        thesis.summarise(reps + [odd])
    # A folder that is not a water bundle is named.
    (tmp_path / "nope").mkdir()
    with pytest.raises(ValueError, match="nope/manifest.json"):
        thesis.bundle_info(tmp_path / "nope")
    bad = _bundle(tmp_path, "bad", "sideways", None)
    with pytest.raises(ValueError, match="variant 'sideways'"):
        thesis.bundle_info(bad)
    (tmp_path / "a1" / "training.json").unlink()
    with pytest.raises(ValueError, match="a1/training.json"):
        thesis.bundle_info(tmp_path / "a1")


def test_guard_runs_the_committed_hard_bundles(tmp_path):
    """The real thing, short: awm eval water --scene hard on each committed hard bundle (2 trials),
    the reports read back, the table made; the rates are whatever they are (benchmarks measure,
    scripts/bench-thesis), the bookkeeping must match the reports."""
    if not AWM.exists():
        pytest.skip(f"not built: {AWM} (cargo build -p awm-tasks --bin awm, or set AWM_BIN)")
    missing = [str(b) for b in HARD if not (b / "manifest.json").exists()]
    assert not missing, f"the hard bundles are committed: {missing}"
    out = tmp_path / "results"
    done = thesis.run(HARD, out, trials=2, seed=20000, jobs=2, scene="hard", awm=AWM, extra=[], log=lambda *_: None)
    assert [p.name for p in done] == [b.name + ".json" for b in HARD]
    # Resumable: a second run keeps the reports.
    before = [p.stat().st_mtime_ns for p in done]
    thesis.run(HARD, out, trials=2, seed=20000, jobs=2, scene="hard", awm=AWM, extra=[], log=lambda *_: None)
    assert [p.stat().st_mtime_ns for p in done] == before
    reps = thesis.load_reports(out)
    s = thesis.summarise(reps)
    assert set(s["variants"]) == {"lookahead", "no_lookahead", "present"}
    for r in reps:
        v = thesis.bundle_info(Path(r["models"]))["variant"]
        (row,) = s["variants"][v]["seeds"]
        assert row["successes"] == sum(t["success"] for t in r["per_trial"]) == r["successes"]
        assert row["wilson95"] == pytest.approx(r["success_rate_wilson95"], abs=1e-9)
        assert r["scene"] == "hard" and r["trials"] == 2 and r["command"].startswith("awm eval water --scene hard")
    assert thesis.main(["table", str(out), "--json", str(tmp_path / "s.json")]) == 0
    assert json.loads((tmp_path / "s.json").read_text())["trials"] == 2
    # A folder without reports, and an eval that fails, are errors naming what.
    empty = tmp_path / "empty"
    empty.mkdir()
    assert thesis.main(["table", str(empty)]) == 1
    fake = tmp_path / "fake"
    shutil.copytree(HARD[0], fake)
    (fake / "policy_obs.onnx").write_bytes(b"not onnx")
    with pytest.raises(RuntimeError, match="exit"):
        thesis.run([fake], tmp_path / "r2", trials=1, seed=1, jobs=1, scene="hard", awm=AWM, extra=[],
                   log=lambda *_: None)
