"""The MIDI world model (issue 7): the grid rule on hand-made rolls, the model's shapes and its
unrolled decode, the committed graph (contract, PyTorch vs onnxruntime, its parity fixture), a
smoke train + export, the F1 function, and the note renderer against RoboPianist's."""

from __future__ import annotations

import hashlib
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from awm_models import midi_wm as mw
from awm_models.contract import validate_file

torch.set_num_threads(1)

MODELS = Path(__file__).resolve().parents[2] / "models" / "midi"
MODEL = MODELS / "midi_world_model.onnx"
K = mw.K_KEYS


def roll_of(n: int, on: dict[int, list[int]]) -> np.ndarray:
    r = np.zeros((n, K + 1), np.uint8)  # with a sustain column, which the rule ignores
    for t, keys in on.items():
        r[t, keys] = 1
    r[:, K] = 1
    return r


# -- the grid rule -------------------------------------------------------------------------------


def test_past_blocks_k1_is_the_last_rows_with_zeros_before_the_start():
    r = roll_of(5, {0: [0], 2: [3, 4], 4: [87]})
    p = mw.past_blocks(r, 4, 8, 1)
    assert p.shape == (8, K) and p.dtype == np.float32
    assert not p[:3].any()  # control steps -3..-1
    np.testing.assert_array_equal(p[3:], r[0:5, :K])


def test_past_blocks_or_over_each_block_newest_last():
    r = roll_of(10, {0: [1], 3: [2], 4: [2, 5], 8: [7], 9: [9]})
    p = mw.past_blocks(r, 9, 4, 3)  # blocks: -2..0, 1..3, 4..6, 7..9
    want = np.zeros((4, K), np.float32)
    want[0, 1] = 1
    want[1, 2] = 1
    want[2, [2, 5]] = 1
    want[3, [7, 9]] = 1
    np.testing.assert_array_equal(p, want)
    # one step later the blocks shift by one control step: -1..1, 2..4, 5..7, 8..10
    r2 = np.concatenate([r, roll_of(1, {0: [11]})])
    p2 = mw.past_blocks(r2, 10, 4, 3)
    assert p2[0, 1] and p2[1, 2] and p2[1, 5] and not p2[2].any() and p2[3, 7] and p2[3, 9] and p2[3, 11]
    with pytest.raises(ValueError):
        mw.past_blocks(r, 10, 4, 3)


def test_future_blocks_and_expand_future_follow_the_same_rule():
    r = roll_of(12, {1: [0], 2: [1], 3: [2], 6: [3], 11: [4]})
    f = mw.future_blocks(r, 0, 5, 2)  # blocks 1..2, 3..4, 5..6, 7..8, 9..10
    assert f[0, 0] and f[0, 1] and f[1, 2] and f[2, 3] and not f[3].any() and not f[4].any()
    f = mw.future_blocks(r, 5, 4, 2)  # 6..7, 8..9, 10..11, 12..13 (past the end: off)
    assert f[0, 3] and f[2, 4] and f.sum() == 2
    prob = np.arange(3 * K, dtype=np.float32).reshape(3, K)
    e = mw.expand_future(prob, 2, 6)
    np.testing.assert_array_equal(e, prob[[0, 0, 1, 1, 2, 2]])  # control step t+j -> block (j-1)//k
    np.testing.assert_array_equal(mw.expand_future(prob[None], 3, 4), prob[[0, 0, 0, 1]])
    with pytest.raises(ValueError):
        mw.expand_future(prob, 2, 7)


def test_the_windows_gather_equals_the_grid_functions():
    rng = np.random.default_rng(3)
    rolls = [(rng.random((n, K)) < 0.05).astype(np.uint8) for n in (150, 230)]
    w = mw.Windows(rolls, 8, 16, 3)
    assert len(w) == sum(n - 16 * 3 for n in (150, 230))
    idx = np.array([0, 5, 101, len(w) - 1])
    past, fut = w.gather(w.anchor[idx])
    cf = w.control_future(w.anchor[idx], 10)
    ts = [(0, 0), (0, 5), (0, 101), (1, 230 - 16 * 3 - 1)]
    for i, (ri, t) in enumerate(ts):
        np.testing.assert_array_equal(past[i].numpy(), mw.past_blocks(rolls[ri], t, 8, 3))
        np.testing.assert_array_equal(fut[i].numpy(), mw.future_blocks(rolls[ri], t, 16, 3))
        np.testing.assert_array_equal(cf[i], rolls[ri][t + 1 : t + 11] > 0)


def test_midi_step_s_text():
    assert [mw.midi_step_s(k) for k in (1, 2, 3)] == ["0.05", "0.1", "0.15"]
    assert [mw.k_from_midi_step_s(s) for s in ("0.05", "0.1", "0.15", "0.2")] == [1, 2, 3, 4]
    for bad in ("0.07", "0", "-0.1"):
        with pytest.raises(ValueError):
            mw.k_from_midi_step_s(bad)


# -- the model -----------------------------------------------------------------------------------


def small_cfg(**kw) -> mw.MidiWMConfig:
    return mw.MidiWMConfig(**{"P": 16, "F": 32, "enc_hidden": 16, "z": 8, "cond_hidden": 16,
                              "dec_hidden": 24, **kw})


def test_shapes_and_the_unrolled_decode_equals_the_training_pass():
    torch.manual_seed(0)
    m = mw.MidiWorldModel(small_cfg()).eval()
    past = (torch.rand(3, 16, K) < 0.1).float()
    fut = (torch.rand(3, 32, K) < 0.1).float()
    logits, mu, logvar = m.teacher_forced(past, fut)
    assert logits.shape == (3, 32, K) and mu.shape == (3, 8) and logvar.shape == (3, 8)
    with torch.no_grad():
        p = m(past)
        assert p.shape == (3, 32, K)
        # the unrolled encoder is the fused LSTM's posterior mean
        torch.testing.assert_close(m.encode_mean(past), m.posterior(past)[0], atol=1e-6, rtol=0)
        # the greedy decode = the training pass fed its own thresholded rows, z = mean
        prev = torch.cat([past[:, -1:], (p[:, :-1] >= 0.5).float()], dim=1)
        tf, _, _ = m.teacher_forced(past, fut, sample=False, prev=prev)
        torch.testing.assert_close(torch.sigmoid(tf), p, atol=1e-6, rtol=0)
        torch.testing.assert_close(m(past[1:2]), p[1:2], atol=1e-6, rtol=0)  # batch 1 path
    loss, rec, kl = mw.vae_loss(logits, fut, mu, logvar, 0.2, 4.0)
    loss.backward()
    assert all(q.grad is not None for q in m.parameters())


def test_export_of_a_small_model_round_trips():
    torch.manual_seed(1)
    m = mw.MidiWorldModel(small_cfg(k=3))
    onx = mw.export_onnx(m, trained=False, seed=1)
    meta = {p.key: p.value for p in onx.metadata_props}
    assert meta["awm.trained"] == "false" and meta["awm.midi_step_s"] == "0.15"
    assert json.loads(meta["awm.dims"]) == {"P": 16, "F": 32, "K": K}
    ops = {n.op_type for n in onx.graph.node}
    assert not ops & {"LSTM", "Loop", "If", "Scan", "Shape", "Expand", "Where"}, ops
    back = mw.load_from_onnx(onx)
    for (n, a), (_, b) in zip(m.named_parameters(), back.named_parameters()):
        torch.testing.assert_close(a.detach(), b, atol=0, rtol=0, msg=n)


# -- the committed model -------------------------------------------------------------------------


def committed_fixture() -> dict:
    return json.loads((MODELS / "parity.json").read_text())


def test_committed_model_passes_the_contract_and_is_small():
    dims = validate_file(MODEL, mw.GRAPH)
    assert dims == {"P": 64, "F": 64, "K": K}
    assert MODEL.stat().st_size < 3 * 1024 * 1024
    man = json.loads((MODELS / "manifest.json").read_text())
    assert man["sha256"] == hashlib.sha256(MODEL.read_bytes()).hexdigest()
    assert man["trained"] is True and man["in_sample"] is False


def test_committed_model_torch_greedy_decode_equals_onnxruntime():
    fx = committed_fixture()
    assert fx["sha256"] == hashlib.sha256(MODEL.read_bytes()).hexdigest(), "parity.json is stale"
    model = mw.load_from_onnx(MODEL)
    sess = mw.ort_session(MODEL)
    assert model.cfg.k == fx["k"] == mw.k_from_midi_step_s(fx["midi_step_s"])
    for case in fx["cases"]:
        past = np.array(case["past_roll"], np.float32).reshape(1, fx["P"], K)
        ort_out = sess.run(None, {"past_roll": past})[0]
        with torch.no_grad():
            torch_out = model(torch.from_numpy(past)).numpy()
        assert np.abs(torch_out - ort_out).max() <= 1e-4, case["song"]
        want = np.array(case["future_prob"], np.float32).reshape(ort_out.shape)
        assert np.abs(ort_out - want).max() <= 1e-6, case["song"]  # the fixture is current


def test_parity_fixture_inputs_follow_the_grid_rule():
    fx = committed_fixture()
    for case in fx["cases"]:
        t, start = case["t"], case["control_rows_start"]
        rows = np.zeros((t + 1, K), np.uint8)
        for i, keys in enumerate(case["control_rows_keys_on"]):
            rows[start + i, keys] = 1
        past = mw.past_blocks(rows, t, fx["P"], fx["k"])
        np.testing.assert_array_equal(past.ravel(), np.array(case["past_roll"], np.float32))


# -- training --------------------------------------------------------------------------------------


@pytest.mark.skipif(importlib.util.find_spec("music21") is None, reason="music21 is not installed")
def test_smoke_train_and_export(tmp_path):
    import train_midi

    assert train_midi.main(["train", "--smoke", "--out", str(tmp_path)]) == 0
    dims = validate_file(tmp_path / "midi_world_model.onnx", mw.GRAPH)
    assert dims == {"P": 64, "F": 64, "K": K}
    man = json.loads((tmp_path / "manifest.json").read_text())
    assert man["model_config"] == "smoke" and man["training"]["curve"]


# -- F1 and the trivial predictors -----------------------------------------------------------------


def test_f1_on_hand_made_cases():
    truth = np.zeros((4, K), bool)
    truth[0, 1] = truth[1, 1] = truth[2, 5] = True
    pred = np.zeros((4, K), bool)
    pred[0, 1] = pred[1, 2] = True
    tp, fp, fn = mw.f1_counts(pred, truth)
    assert (tp, fp, fn) == (1, 1, 2)
    s = mw.f1_from_counts(tp, fp, fn)
    assert s["precision"] == 0.5 and s["recall"] == pytest.approx(1 / 3) and s["f1"] == pytest.approx(0.4)
    assert mw.f1_from_counts(*mw.f1_counts(truth, truth))["f1"] == 1.0
    assert mw.f1_from_counts(0, 0, 0)["f1"] == 1.0  # nothing sounds, nothing predicted
    assert mw.f1_from_counts(0, 3, 0)["f1"] == 0.0
    prob = np.where(truth, 0.5, 0.49).astype(np.float32)  # on at >= 0.5
    assert mw.f1_counts(prob >= 0.5, truth) == (3, 0, 0)
    with pytest.raises(ValueError):
        mw.f1_counts(pred[:3], truth)


def test_trivial_predictors():
    past = np.zeros((32, K), np.float32)
    past[np.arange(32), np.arange(32)] = 1
    h = mw.hold_prediction(past, 40)
    assert h.shape == (40, K) and (h == past[-1]).all()
    r = mw.repeat_bar_prediction(past, 40)
    np.testing.assert_array_equal(r[:16], past[16:])
    np.testing.assert_array_equal(r[16:32], past[16:])
    np.testing.assert_array_equal(r[32:], past[16:24])


# -- the renderer against RoboPianist's ----------------------------------------------------------


@pytest.mark.skipif(importlib.util.find_spec("robopianist") is None, reason="robopianist is not installed")
def test_render_notes_equals_robopianist():
    from note_seq.protobuf import music_pb2

    _, midi_file = mw._quiet_robopianist()

    def theirs(pitch, start, end):
        seq = music_pb2.NoteSequence()
        for p, s, e in zip(pitch, start, end):
            seq.notes.add(pitch=int(p), start_time=float(s), end_time=float(e), velocity=80)
        seq.total_time = float(max(end))
        notes, _ = midi_file.NoteTrajectory.seq_to_trajectory(seq, mw.CONTROL_DT)
        r = np.zeros((len(notes), K), np.uint8)
        for t, step in enumerate(notes):
            for n in step:
                r[t, n.key] = 1
        return r

    for song in mw.SONGS:
        np.testing.assert_array_equal(mw.render_notes(*mw.song_notes(song)), mw.song_roll(song)[:, :K])
    rng = np.random.default_rng(0)
    for _ in range(20):
        n = int(rng.integers(1, 40))
        pitch = rng.integers(40, 50, n)  # few pitches: many repeats and overlaps
        start = np.round(rng.uniform(0, 3, n), int(rng.integers(1, 4)))
        end = start + rng.choice([0.01, 0.05, 0.1, 0.237, 0.5], n)
        np.testing.assert_array_equal(mw.render_notes(pitch, start, end), theirs(pitch, start, end))


def test_transition_weight_singles_out_onsets_and_releases():
    # One key, past ends "on"; future: on, off, off, on.
    past = torch.tensor([[[0.0], [1.0]]])
    fut = torch.tensor([[[1.0], [0.0], [0.0], [1.0]]])
    assert mw.transition_weight(past, fut) is None  # the defaults: the plain loss
    w = mw.transition_weight(past, fut, onset=3.0, offset=0.5)
    # held, released, still off, struck again
    assert w.flatten().tolist() == [1.0, 0.5, 1.0, 3.0]
    logits = torch.zeros(1, 4, 1)
    mu = logvar = torch.zeros(1, 2)
    plain = mw.vae_loss(logits, fut, mu, logvar, 0.0, 0.0)[1]
    weighted = mw.vae_loss(logits, fut, mu, logvar, 0.0, 0.0, weight=w)[1]
    assert weighted.item() == pytest.approx(plain.item() * (1 + 0.5 + 1 + 3) / 4)


# -- the copy input (issue 25) -------------------------------------------------------------------


def copy_model(seed: int = 0, lags: int = 8) -> mw.MidiWorldModel:
    torch.manual_seed(seed)
    m = mw.MidiWorldModel(small_cfg(copy_lags=lags))
    with torch.no_grad():  # away from the zero initial gains, so every path matters
        for p in m.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return m.eval()


def test_copy_lag_weights_find_the_period_of_a_periodic_past():
    m = copy_model()
    with torch.no_grad():
        m.copy_bias.zero_()
        m.copy_sim_frames.fill_(20.0)
        m.copy_sim_onsets.fill_(20.0)
    past = torch.zeros(1, 16, K)
    for i in range(16):  # a 5-step figure: keys 40, 44, 47, 44, 52
        past[0, i, (40, 44, 47, 44, 52)[i % 5]] = 1
    w = m.lag_weights(past)[0]  # index l = lag L - l
    lag = 8 - int(w.argmax())
    assert lag == 5, w
    # the copy row at the first future step is the row 5 steps back, i.e. the figure goes on
    fut = torch.zeros(1, 32, K)
    for j in range(32):
        fut[0, j, (40, 44, 47, 44, 52)[(16 + j) % 5]] = 1
    cp = m.copy_rows(past, fut, m.lag_weights(past))
    torch.testing.assert_close(cp[0].argmax(-1), fut[0].argmax(-1))


def test_copy_model_decodes_equal_the_training_pass_and_onnxruntime():
    m = copy_model(1)
    past = (torch.rand(3, 16, K) < 0.1).float()
    fut = (torch.rand(3, 32, K) < 0.1).float()
    with torch.no_grad():
        tf, _, _ = m.teacher_forced(past, fut, sample=False)
        fr, _, _ = m.free_running(past, fut, teacher=1.0, sample=False)
        torch.testing.assert_close(fr, tf, atol=1e-5, rtol=0)  # fed the truth, the same logits
        p = m(past)
        # the greedy decode = the training pass fed its own rows (copy rows from them too)
        own = (p >= 0.5).float()
        prev = torch.cat([past[:, -1:], own[:, :-1]], dim=1)
        cp = m.copy_rows(past, own, m.lag_weights(past))
        assert cp.shape == (3, 32, K)
        tf_own, _, _ = m.teacher_forced(past, own, sample=False, prev=prev)
        torch.testing.assert_close(torch.sigmoid(tf_own), p, atol=1e-5, rtol=0)
        torch.testing.assert_close(m(past[1:2]), p[1:2], atol=1e-6, rtol=0)  # batch 1 path
    onx = mw.export_onnx(m, trained=False, seed=1)
    ops = {n.op_type for n in onx.graph.node}
    assert not ops & {"LSTM", "Loop", "If", "Scan", "Shape", "Expand", "Where"}, ops
    import onnxruntime as ort

    sess = ort.InferenceSession(onx.SerializeToString(), providers=["CPUExecutionProvider"])
    got = sess.run(None, {"past_roll": past[1:2].numpy()})[0]
    np.testing.assert_allclose(got, p[1:2].numpy(), atol=1e-5, rtol=0)
    back = mw.load_from_onnx(onx)
    for (n, a), (_, b) in zip(m.named_parameters(), back.named_parameters()):
        torch.testing.assert_close(a.detach(), b, atol=0, rtol=0, msg=n)
    m.train()
    logits, mu, logvar = m.teacher_forced(past, fut)
    mw.vae_loss(logits, fut, mu, logvar, 0.2, 4.0)[0].backward()
    assert all(q.grad is not None for q in m.parameters())


def test_a_bad_copy_lag_count_is_refused():
    with pytest.raises(ValueError, match="copy_lags"):
        mw.MidiWorldModel(small_cfg(copy_lags=17))  # P = 16


def test_the_twinkle_filter_finds_the_tune_in_any_key_and_nothing_else():
    tw = {"pitch": [65, 65, 72, 72, 74, 74, 72], "on": [0, 1, 2, 3, 4, 5, 6]}  # in F
    assert mw.has_twinkle(tw)
    chord = {"pitch": [50, 65, 65, 72, 72, 74, 74, 72], "on": [0, 0, 1, 2, 3, 4, 5, 6]}
    assert mw.has_twinkle(chord), "a bass under the melody does not hide it"
    assert not mw.has_twinkle({"pitch": [60, 60, 67, 67, 69, 69, 65], "on": list(range(7))})
    assert not mw.has_twinkle({"pitch": [60, 62, 64, 65, 67], "on": list(range(5))})


def test_corpus_v2_adds_groups_and_keeps_v1_apart():
    v1 = mw.corpus_paths(mw.CORPORA["v1"])
    v2 = mw.corpus_paths(mw.CORPORA["v2"])
    n1 = {n for _, n, _ in v1}
    assert n1 <= {n for _, n, _ in v2}
    groups = {g for g, _, _ in v2}
    assert groups == set(mw.CORPORA["v2"])
    extra = [n for g, n, _ in v2 if g not in mw.CORPORA["v1"]]
    assert len(extra) == len(set(extra)) and not set(extra) & n1, "no piece twice"
    assert not any("chopin" in n for n in extra), "the Nocturne's composer stays out"
    assert mw.is_validation("essenFolksong/kinder0", 40, "folk")
    assert not mw.is_validation("essenFolksong/kinder0", 41, "folk")
    with pytest.raises(ValueError, match="unknown corpus"):
        mw.load_corpus(corpus="v9")


def test_the_onset_bias_lowers_the_bar_for_new_notes_only():
    torch.manual_seed(3)
    m = mw.MidiWorldModel(small_cfg()).eval()
    past = torch.zeros(1, 16, K)
    past[0, -1, 40] = 1  # one key sounding
    big = mw.MidiWorldModel(small_cfg(onset_bias=50.0)).eval()
    big.load_state_dict(m.state_dict())
    with torch.no_grad():
        p0, p1 = m(past), big(past)
    # every key off in the previous row comes on at the first step; a sounding key's logit is
    # untouched there, so its probability is the plain model's
    assert (p1[0, 0] >= 0.5).sum() >= K - 1
    torch.testing.assert_close(p1[0, 0, 40], p0[0, 0, 40])
    # training is unchanged by the bias
    fut = torch.zeros(1, 32, K)
    torch.testing.assert_close(m.teacher_forced(past, fut, sample=False)[0],
                               big.teacher_forced(past, fut, sample=False)[0])
