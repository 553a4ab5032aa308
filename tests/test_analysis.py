"""Reward-model analyses: the Fig. 3 metrics on hand-made cases, the attention series of Fig. 4,
held-out pair selection, and prefmmt-analyze / prefmmt-train-reward end to end on a toy file."""
import json

import numpy as np
import pytest

from prefmmt_jax.analysis import agreement, attention, preferences as pm, report
from prefmmt_jax.data import PreferenceLabels, save_labels, write_d4rl_hdf5, write_pt_labels

FIRST, SECOND, TIE = [1.0, 0.0], [0.0, 1.0], [0.5, 0.5]
TARGETS = np.array([FIRST] * 4 + [SECOND] * 3 + [TIE] * 2, np.float32)
GAP = np.array([3.0] * 4 + [-3.0] * 3 + [0.0] * 2)       # score_1 - score_2 of a perfect model


def test_perfect_model():
    m = pm.preference_metrics(TARGETS, GAP, np.zeros_like(GAP))
    assert m["confusion"] == [[4, 0, 0], [0, 3, 0], [0, 0, 2]]
    assert m["accuracy"] == 1.0 and m["decisive_accuracy"] == 1.0 and m["n_decisive"] == 7
    assert m["cor"] == pytest.approx(1.0) and m["cor_probability"] > 0.95
    assert m["teacher_counts"] == [4, 3, 2] == m["predicted_counts"]


def test_inverted_model():
    m = pm.preference_metrics(TARGETS, -GAP, np.zeros_like(GAP))
    assert m["confusion"] == [[0, 4, 0], [3, 0, 0], [0, 0, 2]]   # rows: teacher; columns: predicted
    assert m["decisive_accuracy"] == 0.0 and m["accuracy"] == pytest.approx(2 / 9)
    assert m["cor"] == pytest.approx(-1.0) and m["cor_probability"] < -0.95
    # swapping the two segments' scores is the same inversion
    assert pm.preference_metrics(TARGETS, np.zeros_like(GAP), GAP)["confusion"] == m["confusion"]


def test_all_ties_teacher_has_no_correlation():
    targets = np.full((5, 2), 0.5, np.float32)
    gap = np.array([0.0, 0.0, 3.0, -3.0, 0.1])
    m = pm.preference_metrics(targets, gap, np.zeros(5))
    assert m["confusion"] == [[0, 0, 0], [0, 0, 0], [1, 1, 3]]
    assert m["accuracy"] == pytest.approx(3 / 5)
    assert np.isnan(m["cor"]) and np.isnan(m["decisive_accuracy"]) and m["n_decisive"] == 0
    assert report._json_safe(m)["cor"] is None                       # JSON null, not NaN


def test_axes_classes_and_indecision_band():
    targets = np.array([FIRST, FIRST, FIRST, SECOND], np.float32)
    gap = np.array([3.0, -3.0, 0.2, -0.2])          # sigmoid(0.2) = 0.55: inside a 0.1 band
    m = pm.preference_metrics(targets, gap, np.zeros(4))
    assert m["confusion"] == [[1, 1, 1], [0, 0, 1], [0, 0, 0]]
    narrow = pm.preference_metrics(targets, gap, np.zeros(4), band=0.01)
    assert narrow["confusion"] == [[2, 1, 0], [0, 1, 0], [0, 0, 0]] and narrow["indecision_band"] == 0.01
    assert list(pm.predicted_classes([0.9, 0.1, 0.5, 0.61, 0.39])) == [1, 0, -1, 1, 0]
    assert list(pm.teacher_classes([FIRST, SECOND, TIE, [0.7, 0.3]])) == [1, 0, -1, 1]
    assert pm.pearson([1, 2, 3], [2, 4, 7]) == pytest.approx(np.corrcoef([1, 2, 3], [2, 4, 7])[0, 1])
    with pytest.raises(ValueError, match="band"):
        pm.predicted_classes([0.5], band=0.5)


def test_decisive_accuracy_is_the_training_eval_accuracy():
    from prefmmt_jax.training.losses import bt_accuracy
    rng = np.random.default_rng(0)
    targets = np.asarray([FIRST, SECOND, TIE], np.float32)[rng.integers(0, 3, 50)]
    s1, s2 = rng.normal(size=50), rng.normal(size=50)
    m = pm.preference_metrics(targets, s1, s2)
    assert m["decisive_accuracy"] == pytest.approx(float(bt_accuracy(s1, s2, targets)["accuracy"]))
    both = pm.summarize_seeds([m, pm.preference_metrics(targets, -s1, -s2)])
    assert both["n_seeds"] == 2 and both["accuracy"] == pytest.approx(
        (m["accuracy"] + pm.preference_metrics(targets, -s1, -s2)["accuracy"]) / 2)
    assert np.sum(both["confusion"]) == 100


def test_received_attention_is_relative_to_uniform():
    t = 4
    uniform = np.tril(np.ones((t, t))) / np.arange(1, t + 1)[:, None]
    np.testing.assert_allclose(attention.received_attention(uniform, np.ones(t, bool), causal=True), np.ones(t))
    first = np.zeros((t, t))
    first[:, 0] = 1.0                                   # every query looks only at step 0
    np.testing.assert_allclose(attention.received_attention(first, np.ones(t, bool), True), [2.5, 0, 0, 0])
    valid = np.array([1, 1, 1, 0], bool)                # bidirectional over 3 valid steps
    both = np.where(valid[None, :], 1 / 3, 0.0) * np.ones((t, 1))
    np.testing.assert_allclose(attention.received_attention(both, valid, False), [1, 1, 1, 0])


def _toy_dataset(n_ep=4, ep_len=30):
    rewards = np.concatenate([np.full(ep_len, float(k)) for k in (2, 0, 3, 1)][:n_ep])
    dones = np.zeros(n_ep * ep_len, np.float32)
    dones[ep_len - 1::ep_len] = 1
    return {"rewards": rewards, "dones_float": dones}


def test_trajectories_best_worst_and_success():
    data = _toy_dataset()
    best, worst = attention.pick_trajectories(data, 10)
    assert (best["episode"], worst["episode"]) == (2, 1) and (best["start"], best["stop"]) == (60, 70)
    success = np.zeros(120)
    success[15:30] = 1                                  # episode 0 succeeds at its step 15
    good, bad = attention.pick_trajectories(data, 10, success)
    assert (good["label"], good["episode"], bad["episode"]) == ("successful", 0, 1)
    assert good["start"] <= 15 < good["stop"] and good["stop"] - good["start"] == 10
    assert good["episode_step"] == good["start"] and good["first_success_step"] == 15 and bad["first_success_step"] is None


def test_unseen_pairs_leave_out_training_pairs_in_either_order():
    pool = PreferenceLabels(np.arange(10), np.arange(10) + 100, np.tile(FIRST, (10, 1)), 5)
    train = PreferenceLabels(np.array([107, 3]), np.array([7, 103]), np.tile(FIRST, (2, 1)), 5)
    assert agreement.unseen_positions(pool, train).tolist() == [0, 1, 2, 4, 5, 6, 8, 9]
    assert agreement.unseen_positions(pool, train, limit=3).tolist() == [6, 8, 9]
    pairs, note = report.heldout_pairs({"a": pool}, pool)
    assert len(pairs["a"]) == 10 and "TRAINING" in note


# ----------------------------------------------------------------------------- end to end
ENV, Q, N_ROWS, N_PAIRS = "toy-medium-v2", 8, 400, 60


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("analysis")
    rng = np.random.default_rng(0)
    act = rng.uniform(-1, 1, size=(N_ROWS, 2)).astype(np.float32)
    timeouts = np.zeros(N_ROWS, bool)
    timeouts[99::100] = True
    data = {"observations": rng.normal(size=(N_ROWS, 3)).astype(np.float32), "actions": act,
            "rewards": act.sum(1).astype(np.float32), "terminals": np.zeros(N_ROWS, bool), "timeouts": timeouts}
    write_d4rl_hdf5(root / f"{ENV}.hdf5", data, {"env": ENV})
    s1, s2 = rng.integers(0, 90 - Q, N_PAIRS), rng.integers(200, 290 - Q, N_PAIRS)
    labels = PreferenceLabels.from_raw(s1, s2, rng.integers(-1, 2, N_PAIRS), query_len=Q,
                                       metadata={"teacher": "synthetic"})
    save_labels(root / f"{ENV}.npz", labels)
    write_pt_labels(root / "pt" / ENV, labels)
    return root


def test_train_reward_writes_its_analysis_and_prefmmt_analyze_redoes_it(toy, tmp_path, capsys):
    from prefmmt_jax.analysis.cli import main as analyze
    from prefmmt_jax.train_reward import main as train
    out = tmp_path / "logs"
    assert train(["--env", ENV, "--dataset", str(toy / f"{ENV}.hdf5"), "--data_dir", str(toy), "--preset", "tiny",
                  "--model_type", "MR", "--num_query", "30", "--batch_size", "16", "--n_epochs", "2",
                  "--eval_every", "1", "--seed", "3", "--output_dir", str(out), "--no_progress"]) == 0
    run_dir = out / ENV / "MR" / "s3"
    rep = json.loads((run_dir / "analysis" / "preferences.json").read_text())
    assert set(rep["teachers"]) == {"synthetic", "scripted"}
    # 60 pairs, 30 in the pool of which 27 trained: 33 never seen
    assert rep["teachers"]["synthetic"]["n_pairs"] == 33 and rep["pairs"].startswith("33 pairs not used")
    seed3 = rep["models"]["MR"]["seeds"]["3"]
    assert sum(map(sum, seed3["scripted"]["confusion"])) == 33 and rep["attention"] == {}
    assert (run_dir / "analysis" / "preferences.png").read_bytes()[:4] == b"\x89PNG"
    assert "provenance" in rep and rep["provenance"]["package_version"]
    # the standalone command rebuilds the same held-out split from metrics.json: the same numbers
    capsys.readouterr()
    assert analyze(["--model", str(run_dir), "--dataset", str(toy / f"{ENV}.hdf5"), "--labels",
                    str(toy / f"{ENV}.npz"), "--out", str(tmp_path / "again")]) == 0
    again = json.loads((tmp_path / "again" / "preferences.json").read_text())
    assert again["models"]["MR"]["seeds"]["3"] == seed3
    assert "synthetic: acc" in capsys.readouterr().out
    # every pair, PT's folder (pickles only behind --trust_pickle): one stderr line, exit code 2
    pt = ["--model", str(run_dir), "--dataset", str(toy / f"{ENV}.hdf5"), "--labels", str(toy / "pt" / ENV),
          "--query_len", str(Q), "--pairs", "all", "--out", str(tmp_path / "pt")]
    assert analyze(pt) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "trust_pickle" in err
    assert analyze(pt + ["--trust_pickle", "--no_scripted"]) == 0
    all_pairs = json.loads((tmp_path / "pt" / "preferences.json").read_text())
    assert list(all_pairs["teachers"]) == ["human"] and all_pairs["teachers"]["human"]["n_pairs"] == N_PAIRS


def test_fig4_figure_and_models_without_attention(tmp_path):
    """The series themselves are checked on real models in tests/test_models.py."""
    from prefmmt_jax.analysis import figures
    from prefmmt_jax.models import get_config
    from prefmmt_jax.training.reward_model import RewardModel
    series = {"rewards": np.linspace(-1, 1, Q),
              "attention": {"state intra-modal": np.ones(Q), "inter-modal": np.arange(Q, dtype=float)}}
    assert figures.plot_attention(series, tmp_path / "a.png", "toy", first_step=5).read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="no attention"):
        attention.attention_series(RewardModel(get_config("MR", "tiny"), None, 3, 2), np.zeros((Q, 3)),
                                   np.zeros((Q, 2)))
