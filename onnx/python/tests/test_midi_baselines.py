"""The MIDI world model's yardstick (issue 25): the three baselines on hand-made rolls, the onset
matcher and the F1 counts on hand-made cases, the n-gram's training split, and the CLI on a small
slice with the bundled model."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from awm_models import midi_baselines as mb

K = mb.K_KEYS
MODEL = Path(__file__).resolve().parents[2] / "models" / "midi" / "midi_world_model.onnx"


def roll_of(n: int, on: dict[int, list[int]]) -> np.ndarray:
    r = np.zeros((n, K), bool)
    for t, keys in on.items():
        r[t, keys] = True
    return r


def periodic_roll(n: int, period: int, seed: int = 1) -> np.ndarray:
    """A roll that repeats every ``period`` steps: a random pattern of short notes and gaps."""
    rng = np.random.default_rng(seed)
    pat = np.zeros((period, K), bool)
    s = 0
    while s < period - 1:
        d = int(rng.integers(1, 4))
        pat[s : min(s + d, period - 1), rng.choice(np.arange(30, 60), 2, replace=False)] = True
        s += d + 1  # a gap after each note, so every note starts with an onset
    return np.concatenate([pat] * (n // period + 1))[:n]


# -- hold ----------------------------------------------------------------------------------------


def test_hold_repeats_the_last_heard_row_and_is_exact_on_a_held_chord():
    r = roll_of(200, {t: [39, 43, 46] for t in range(50, 200)})
    past, fut = r[:160], r[160:200]
    pred = mb.Hold().predict(past, 40)
    assert pred.shape == (40, K) and pred.dtype == bool
    np.testing.assert_array_equal(pred, fut)
    sc = mb.Scores()
    sc.add(past[-1], pred, fut)
    res = sc.result()
    assert res["40"]["frame"]["f1"] == 1.0 and res["40"]["frame"]["tp"] == 40 * 3
    assert res["40"]["onset"] == {"f1": 1.0, "precision": 1.0, "recall": 1.0, "tp": 0, "fp": 0, "fn": 0}
    # a roll that changes: hold gets the new chord wrong
    r[180:, 43] = False
    sc = mb.Scores()
    sc.add(r[159], mb.Hold().predict(r[:160], 40), r[160:200])
    assert sc.result()["40"]["frame"]["fp"] == 20


# -- repeat the bar ------------------------------------------------------------------------------


@pytest.mark.parametrize("period", [9, 13, 24, 61])
def test_repeat_bar_finds_the_period_of_a_periodic_roll_and_continues_it_exactly(period):
    r = periodic_roll(260, period, seed=period)
    rb = mb.RepeatBar()
    for t in (159, 170, 219):
        past = mb.control_past(r, t)
        assert rb.period(past) == period
        np.testing.assert_array_equal(rb.predict(past, 40), r[t + 1 : t + 41])
    # hold is not exact there (the test discriminates)
    assert not np.array_equal(mb.Hold().predict(mb.control_past(r, 170), 40), r[171:211])


def test_repeat_bar_holds_without_onsets_and_hears_silence_before_the_start():
    rb = mb.RepeatBar()
    held = roll_of(300, {t: [40] for t in range(300)})  # one note from before the window on
    past = held[:160]
    past[0, 40] = False  # its onset is in the window, once: nothing recurs
    assert rb.period(past) is None
    np.testing.assert_array_equal(rb.predict(past, 40), mb.Hold().predict(past, 40))
    # before t = 20 the roll's start is silence: past rows 0..139 are off
    p = mb.control_past(periodic_roll(100, 10), 19)
    assert not p[:140].any() and p[140:].any()
    assert rb.period(p) == 10


def test_repeat_bar_rejects_an_unknown_signal():
    with pytest.raises(ValueError, match="signal"):
        mb.RepeatBar(signal="pitch")


# -- onsets and F1 -------------------------------------------------------------------------------


def test_onsets_count_the_first_step_against_the_last_heard_row():
    rows = roll_of(4, {0: [10, 11], 1: [10], 3: [10, 12]})
    last = np.zeros(K, bool)
    last[10] = True
    on = mb.onsets(rows, last)
    # key 10 at step 0 continues the heard note; at step 3 it starts again after a gap
    assert {(int(s), int(k)) for s, k in np.argwhere(on)} == {(0, 11), (3, 10), (3, 12)}
    on = mb.onsets(rows, np.zeros(K, bool))
    assert {(int(s), int(k)) for s, k in np.argwhere(on)} == {(0, 10), (0, 11), (3, 10), (3, 12)}


def test_match_onsets_within_one_step_one_to_one_per_key():
    def m(pred: dict, true: dict, n: int = 12) -> int:
        return mb.match_onsets(roll_of(n, pred), roll_of(n, true))

    assert m({5: [40]}, {6: [40]}) == 1  # 50 ms late
    assert m({5: [40]}, {4: [40]}) == 1  # 50 ms early
    assert m({5: [40]}, {7: [40]}) == 0  # 100 ms: out of tolerance
    assert m({5: [40]}, {5: [41]}) == 0  # another key
    assert m({5: [40]}, {4: [40], 6: [40]}) == 1  # one prediction matches one truth
    assert m({4: [40], 6: [40]}, {5: [40]}) == 1  # and the other way round
    # the maximum matching, not the first pair in reach: pred 3 -> true 2, pred 5 -> true 4 (or 6)
    assert m({3: [40], 5: [40]}, {2: [40], 4: [40]}) == 2
    assert m({1: [40], 3: [40], 5: [40]}, {2: [40], 4: [40], 6: [40]}) == 3
    assert m({1: [40, 50], 9: [50]}, {0: [40], 2: [50], 10: [50]}) == 3
    with pytest.raises(ValueError):
        mb.match_onsets(np.zeros((3, K)), np.zeros((4, K)))


def test_scores_pool_counts_per_horizon_with_onset_tolerance():
    last = np.zeros(K, bool)
    truth = roll_of(10, {1: [40], 2: [40], 5: [41], 6: [41], 7: [41]})  # onsets: 40 @ 1, 41 @ 5
    pred = roll_of(10, {2: [40], 3: [40], 8: [41], 9: [41]})  # onsets: 40 @ 2 (ok), 41 @ 8 (late)
    sc = mb.Scores(horizons=(4, 10))
    sc.add(last, pred, truth)
    r = sc.result()
    assert r["10"]["onset"] == mb.prf(1, 1, 1)
    assert r["4"]["onset"] == mb.prf(1, 0, 0)  # the onsets of steps 1..4 only
    assert r["10"]["frame"] == mb.prf(1, 3, 4)  # only (step 2, key 40) is right
    assert r["4"]["frame"] == mb.prf(1, 1, 1)
    assert r["10"]["frame"]["f1"] == pytest.approx(2 / 9)
    assert r["10"]["onset"]["precision"] == 0.5 and r["10"]["onset"]["recall"] == 0.5
    # a second window pools (micro): a perfect one
    sc.add(last, truth, truth)
    assert sc.result()["10"]["onset"] == mb.prf(3, 1, 1) and sc.windows == 2
    with pytest.raises(ValueError, match="needs 10 rows"):
        sc.add(last, pred[:5], truth)


# -- the n-gram ----------------------------------------------------------------------------------

# Three chord shapes (relative to their lowest key, all different), each sounding 8 control steps,
# then 2 silent steps (an inter-onset interval of 10).
PROGRESSION = ((0, 4, 7), (0, 5, 9), (-1, 2, 5, 7))


def progression_roll(base: int, n: int = 400, offset: int = 0) -> np.ndarray:
    r = np.zeros((n, K), bool)
    for c, s in enumerate(range(offset, n, 10)):
        keys = [base + k for k in PROGRESSION[c % 3]]
        r[s : s + 8, keys] = True
    return r


def test_ngram_learns_a_progression_in_one_key_and_predicts_it_in_another():
    train = [progression_roll(39), progression_roll(39, offset=3)]
    rel = mb.NGram.fit(train, ["a", "b"], mb.NGramConfig())
    absolute = mb.NGram.fit(train, ["a", "b"], mb.NGramConfig(relative=False))
    test = progression_roll(44, offset=1)  # a fourth higher: no absolute context was seen
    for t in (170, 175, 183):
        past, fut = mb.control_past(test, t), test[t + 1 : t + 41]
        np.testing.assert_array_equal(rel.predict(past, 40), fut)
        pa = absolute.predict(past, 40)
        assert not np.array_equal(pa, fut)
        if test[t].any():  # inside a chord never seen: no length known, it backs off to hold
            np.testing.assert_array_equal(pa, mb.Hold().predict(past, 40))
        else:  # after a silence, a context it has seen: it plays the training key's chords
            assert pa.any() and not pa[: 8, 44].any() and pa[: 8, 39].all()
    # in the training key the absolute model knows it too
    past = mb.control_past(train[0], 200)
    np.testing.assert_array_equal(absolute.predict(past, 40), train[0][201:241])


def test_ngram_backs_off_to_hold_on_silence_and_unseen_contexts():
    ng = mb.NGram.fit([progression_roll(39)], ["a"], mb.NGramConfig())
    silent = np.zeros((160, K), bool)
    assert not ng.predict(silent, 40).any()
    odd = roll_of(160, {t: [10, 20, 30] for t in range(100, 160)})
    odd[50:60, 12] = True  # two onsets: a tempo unit, but a chord never seen
    np.testing.assert_array_equal(ng.predict(odd, 40), mb.Hold().predict(odd, 40))


def test_ngram_is_deterministic_and_survives_its_cache(tmp_path):
    rng = np.random.default_rng(0)
    rolls = [periodic_roll(500, int(p), seed=int(s)) | (rng.random((500, K)) < 0.002)
             for p, s in ((17, 1), (23, 2), (31, 3))]
    a = mb.NGram.fit(rolls, ["x", "y", "z"], mb.NGramConfig())
    b = mb.NGram.fit(rolls, ["x", "y", "z"], mb.NGramConfig())
    a.save(tmp_path / "ng.pkl.gz")
    c = mb.NGram.load(tmp_path / "ng.pkl.gz")
    assert c.trained_on == ["x", "y", "z"] and c.cfg == a.cfg
    test = periodic_roll(400, 23, seed=9)
    for t in (160, 250, 330):
        p = mb.control_past(test, t)
        pa = a.predict(p, 40)
        np.testing.assert_array_equal(pa, b.predict(p, 40))
        np.testing.assert_array_equal(pa, c.predict(p, 40))


def fake_piece(name: str, val: bool, chord: list[int], group: str = "chorales") -> dict:
    pitch, on, off = [], [], []
    for beat in range(32):
        for p in chord:
            pitch.append(p + (beat % 4))
            on.append(float(beat))
            off.append(beat + 1.0)
    return {"group": group, "name": name, "val": val, "pitch": pitch, "on": on, "off": off}


def test_the_ngram_is_counted_on_the_training_split_only():
    import eval_midi_wm as ev

    # the held-out piece plays a chord shape (a cluster) no training piece has
    pieces = [fake_piece("bach/a", False, [60, 64, 67]), fake_piece("bach/b", True, [60, 61, 62, 63]),
              fake_piece("bach/c", False, [55, 59, 62, 65])]
    rolls, names = ev.training_rolls(pieces, renderings=2)
    assert names == ["bach/a#0", "bach/a#1", "bach/c#0", "bach/c#1"]
    assert [r.shape[1] for r in rolls] == [K] * 4
    ng = mb.NGram.fit(rolls, names, mb.NGramConfig())
    assert ng.trained_on == names
    tokens = {tok for (_, ctx) in ng.rows for tok in ctx} | {v[1] for v in ng.rows.values()}
    assert (0, 1, 2, 3) not in tokens and (0, 4, 7) in tokens
    held = ev.heldout_pieces(pieces)
    assert [p["name"] for p in held] == ["bach/b"]
    hr, hn = ev.piece_rolls(held, 2)
    assert hn == ["bach/b#0", "bach/b#1"] and all(r[:, [i - 21 for i in range(60, 67)]].any() for r in hr)
    # the held-out renderings depend on the piece alone, not on what else is in the corpus
    hr2, _ = ev.piece_rolls(held, 2)
    assert all(np.array_equal(x, y) for x, y in zip(hr, hr2))


def test_windows_have_the_full_future_and_the_sample_is_seeded():
    import eval_midi_wm as ev

    rolls = [np.zeros((50, K), bool), np.zeros((45, K), bool), np.zeros((30, K), bool)]
    w = ev.all_windows(rolls, 40)
    assert w == [(0, t) for t in range(10)] + [(1, t) for t in range(5)]
    s1, of = ev.sample_windows(rolls, 40, 6)
    s2, _ = ev.sample_windows(rolls, 40, 6)
    assert of == 15 and len(s1) == 6 and s1 == s2 and s1 == sorted(s1) and set(s1) <= set(w)
    assert ev.sample_windows(rolls, 40, None)[0] == w


# -- the CLI -------------------------------------------------------------------------------------


@pytest.mark.skipif(importlib.util.find_spec("music21") is None, reason="music21 is not installed")
@pytest.mark.skipif(importlib.util.find_spec("robopianist") is None, reason="robopianist is not installed")
@pytest.mark.skipif(importlib.util.find_spec("onnxruntime") is None, reason="onnxruntime is not installed")
def test_the_cli_scores_the_bundled_model_and_the_baselines_on_a_slice(tmp_path, capsys):
    import eval_midi_wm as ev

    out = tmp_path / "eval.json"
    rc = ev.main(["--model", str(MODEL), "--cache", str(tmp_path / "cache"), "--json", str(out),
                  "--markdown", "--heldout-windows", "12", "--song-windows", "8",
                  "--corpus-groups", "chorales", "--corpus-limit", "3"])
    assert rc == 0
    d = json.loads(out.read_text())
    names = ["hold", "repeat_bar", "ngram", "model:midi_world_model"]
    assert list(d["results"]) == names
    assert d["sets"]["heldout"]["windows"] == 12 and d["sets"]["twinkle"]["windows"] == 8
    assert len(d["sets"]["heldout"]["pieces"]) == 1  # the first chorale: every 20th is held out
    assert d["predictors"]["model:midi_world_model"]["k"] == 2
    assert d["predictors"]["ngram"]["trained_on_rolls"] == 2 * 3  # 2 training chorales x 3 renderings
    assert d["predictors"]["ngram"]["trained_on_pieces"] == 2
    for n in names:
        for s in ("heldout", "twinkle", "nocturne"):
            for h in ("10", "20", "40"):
                for m in ("onset", "frame"):
                    cell = d["results"][n][s][h][m]
                    assert set(cell) == {"f1", "precision", "recall", "tp", "fp", "fn"}
                    assert 0.0 <= cell["f1"] <= 1.0
    # hold never predicts an onset; its frame counts grow with the horizon
    assert all(d["results"]["hold"][s][h]["onset"]["tp"] + d["results"]["hold"][s][h]["onset"]["fp"] == 0
               for s in ("heldout", "twinkle", "nocturne") for h in ("10", "20", "40"))
    fr = d["results"]["hold"]["nocturne"]
    assert fr["10"]["frame"]["tp"] + fr["10"]["frame"]["fn"] < fr["40"]["frame"]["tp"] + fr["40"]["frame"]["fn"]
    table = capsys.readouterr().out.strip().splitlines()
    assert len(table) == 2 + len(names) and table[0].count("|") == 2 + 18
    assert table[-1].startswith("| model:midi_world_model |")
    assert d["wall_s"] > 0
