"""Pair batches (PT's keys), their validation, episode-crossing reports, new queries, scripted teacher."""
import numpy as np
import pytest

from prefmmt_jax.data.d4rl import dones_float
from prefmmt_jax.data.labels import PreferenceLabels
from prefmmt_jax.data.queries import (EpisodeCrossingWarning, crossing_report, make_pair_batch,
                                      sample_query_pairs)
from prefmmt_jax.data.teacher import scripted_labels, segment_returns
from prefmmt_jax.errors import PrefMMTInputError


def make_qdata(lengths=(30, 8, 25), obs_dim=3, act_dim=2, seed=0, goals_per_episode=None):
    """qlearning_dataset-like arrays: next_obs[i] == obs[i+1] inside an episode, a jump between."""
    rng = np.random.default_rng(seed)
    obs, nxt, goals = [], [], []
    for e, n in enumerate(lengths):
        traj = rng.normal(size=(n + 1, obs_dim)).cumsum(0) + 100.0 * e
        obs.append(traj[:-1]), nxt.append(traj[1:])
        goals.append(np.tile([float(e), 0.0], (n, 1)))
    n = sum(lengths)
    q = {"observations": np.concatenate(obs).astype(np.float32),
         "next_observations": np.concatenate(nxt).astype(np.float32),
         "actions": rng.uniform(-1.2, 1.2, size=(n, act_dim)).astype(np.float32),
         "rewards": rng.normal(size=n).astype(np.float32),
         "terminals": np.zeros(n, bool)}
    if goals_per_episode is not None:
        q["goals"] = np.concatenate(goals).astype(np.float32)
    return q


def pairs(idx1, idx2, raw, query_len=5, **meta):
    return PreferenceLabels.from_raw(idx1, idx2, raw, query_len, meta)


def test_pair_batch_keys_shapes_values():
    q = make_qdata()
    labels = pairs([0, 10, 40], [31, 55, 20], [0, 1, -1], query_len=5)
    batch = make_pair_batch(q, labels)
    assert set(batch) == {"observations", "actions", "observations_2", "actions_2", "timestep_1",
                          "timestep_2", "labels", "script_labels", "start_indices", "start_indices_2"}
    assert batch["observations"].shape == (3, 5, 3) and batch["actions_2"].shape == (3, 5, 2)
    assert batch["observations"].dtype == np.float32 and batch["timestep_1"].dtype == np.int32
    np.testing.assert_array_equal(batch["timestep_1"], np.tile(np.arange(1, 6), (3, 1)))
    np.testing.assert_array_equal(batch["timestep_2"], batch["timestep_1"])
    np.testing.assert_array_equal(batch["observations"][1], q["observations"][10:15])
    np.testing.assert_array_equal(batch["observations_2"][2], q["observations"][20:25])
    np.testing.assert_array_equal(batch["actions"][0], np.clip(q["actions"][0:5], -0.999, 0.999))
    assert np.abs(q["actions"]).max() > 1 and np.abs(batch["actions"]).max() == np.float32(0.999)
    np.testing.assert_array_equal(batch["labels"], [[1, 0], [0, 1], [0.5, 0.5]])
    np.testing.assert_array_equal(batch["script_labels"],
                                  scripted_labels(q["rewards"], [0, 10, 40], [31, 55, 20], 5))
    np.testing.assert_array_equal(batch["start_indices"], [0, 10, 40])
    np.testing.assert_array_equal(batch["start_indices_2"], [31, 55, 20])
    unclipped = make_pair_batch(q, labels, clip_action=None, include_next_observations=True)
    np.testing.assert_array_equal(unclipped["actions"][0], q["actions"][0:5])
    np.testing.assert_array_equal(unclipped["next_observations_2"][0], q["next_observations"][31:36])


def test_pair_batch_rejects_bad_input():
    q = make_qdata()  # 63 transitions
    with pytest.raises(PrefMMTInputError, match="lab.npz.*field 'indices_2'.*1 segments run past.*pair 1, "
                                                "start 60 \\+ query_len 5 = 65.*<= 63"):
        make_pair_batch(q, pairs([0, 3], [5, 60], [0, 1]), file="lab.npz")
    with pytest.raises(PrefMMTInputError, match="field 'indices_1'.*label/index length mismatch: 3 labels "
                                                "but only 2"):
        make_pair_batch(q, {"indices_1": np.array([0, 1]), "indices_2": np.array([5, 6, 7]),
                            "labels": [0, 1, -1], "query_len": 5})
    longer = make_pair_batch(q, {"indices_1": np.array([0, 1, 2, 3]), "indices_2": np.array([40, 41, 42, 43]),
                                 "labels": [0, 1], "query_len": 5})  # PT: first len(labels) entries
    np.testing.assert_array_equal(longer["start_indices"], [0, 1])
    with pytest.raises(PrefMMTInputError, match="field 'observations'.*size 3 but the labels were made "
                                                "for obs_dim 11"):
        make_pair_batch(q, pairs([0], [40], [0], obs_dim=11))
    with pytest.raises(PrefMMTInputError, match="field 'actions'.*act_dim 6"):
        make_pair_batch(q, pairs([0], [40], [0], act_dim=6))
    bad = dict(q, observations=q["observations"].copy())
    bad["observations"][43, 1] = np.nan
    with pytest.raises(PrefMMTInputError, match="field 'observations_2'.*NaN/inf in segment of pair 1 at step 3"):
        make_pair_batch(bad, pairs([0, 1], [30, 40], [0, 1]))
    bad = dict(q, rewards=q["rewards"].copy())
    bad["rewards"][2] = np.inf
    with pytest.raises(PrefMMTInputError, match="rewards \\(segment 1\\)"):
        make_pair_batch(bad, pairs([0], [40], [0]))
    with pytest.raises(PrefMMTInputError, match="query_len 6 differs from the labels' query_len 5"):
        make_pair_batch(q, pairs([0], [40], [0]), 6)
    with pytest.raises(PrefMMTInputError, match="labels.*label 5 at position 0"):
        make_pair_batch(q, {"indices_1": [0], "indices_2": [9], "labels": [5]})
    with pytest.raises(PrefMMTInputError, match="on_cross"):
        make_pair_batch(q, pairs([0], [40], [0]), on_cross="drop")


def test_episode_crossing_reported_not_dropped():
    q = make_qdata()  # episodes [0,30) [30,38) [38,63)
    labels = pairs([26, 0, 33, 44], [40, 36, 50, 10], [0, 1, 0, -1])
    # pair 0: seg1 [26,31) crosses the end at 29; pair 1: seg2 [36,41) crosses 37;
    # pair 2: [33,38) ends exactly at its episode's end (no crossing); pair 3: inside both
    report = {}
    with pytest.warns(EpisodeCrossingWarning, match="2 of 4 pairs.*segment 1: 1, segment 2: 1"):
        batch = make_pair_batch(q, labels, report=report)
    assert batch["labels"].shape == (4, 2)  # nothing dropped
    assert report["positions"] == [0, 1] and report["n_pairs_crossing"] == 2
    assert report["indices_1"] == [26, 0] and report["indices_2"] == [40, 36]
    with pytest.raises(PrefMMTInputError, match="2 of 4 pairs"):
        make_pair_batch(q, labels, on_cross="error")
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_pair_batch(q, labels, on_cross="ignore")
        make_pair_batch(q, pairs([0, 40], [10, 50], [0, 1]))  # no crossing: no warning
    term = dict(q, terminals=q["terminals"].copy())
    term["terminals"][12] = True  # a terminal inside [10,15) is an episode end too
    assert crossing_report(dones_float(term), np.array([10]), np.array([40]), 5)["n_crossing_1"] == 1


def test_sample_query_pairs_inside_episodes():
    q = make_qdata(lengths=(30, 8, 25, 12))
    idx1, idx2 = sample_query_pairs(q, 400, 10, np.random.default_rng(0))
    assert idx1.dtype == np.int64 and idx1.shape == (400,)
    rep = crossing_report(dones_float(q), idx1, idx2, 10)
    assert rep["n_pairs_crossing"] == 0
    both = np.concatenate([idx1, idx2])
    in_ep = lambda s, a, b: (s >= a) & (s + 10 <= b)
    # the 8-step episode [30,38) is too short; the 12-step one [63,75) has 3 starts
    assert np.all(in_ep(both, 0, 30) | in_ep(both, 38, 63) | in_ep(both, 63, 75))
    assert set(both[in_ep(both, 63, 75)].tolist()) == {63, 64, 65}
    assert np.all(idx1 != idx2)
    again = sample_query_pairs(q, 400, 10, np.random.default_rng(0))
    np.testing.assert_array_equal(again[0], idx1)
    anywhere = sample_query_pairs(q, 400, 10, np.random.default_rng(1), within_episode=False)
    assert anywhere[0].max() <= 75 - 10 and crossing_report(dones_float(q), *anywhere, 10)["n_pairs_crossing"] > 0
    with pytest.raises(PrefMMTInputError, match="no episode is longer than query_len 30"):
        sample_query_pairs(q, 5, 30, np.random.default_rng(0))


def test_sample_query_pairs_split_on_goal_change():
    q = make_qdata(lengths=(40,), goals_per_episode=True)
    q["goals"][25:] = [7.0, 7.0]  # a new goal mid-episode: PT treats it as a new maze episode
    idx1, idx2 = sample_query_pairs(q, 300, 10, np.random.default_rng(0))
    both = np.concatenate([idx1, idx2])
    assert np.all((both + 10 <= 25) | (both >= 25))
    assert both.max() == 30 and both.min() == 0


def test_scripted_teacher_tie_rules_hand_computed():
    rewards = np.array([1, 2, 3, 4, 0, 0, 0, 10, 0.5, 0.25], np.float32)
    idx1, idx2 = np.array([0, 2, 4, 5, 8]), np.array([2, 0, 5, 4, 7])
    # T=2 sums: seg1 = [3, 7, 0, 0, 0.75], seg2 = [7, 3, 0, 0, 10.5]
    np.testing.assert_array_equal(segment_returns(rewards, idx1, 2), [3, 7, 0, 0, 0.75])
    np.testing.assert_array_equal(segment_returns(rewards, idx2, 2), [7, 3, 0, 0, 10.5])
    np.testing.assert_array_equal(segment_returns(rewards, [0, 6], 4), [10, 10.75])
    np.testing.assert_array_equal(scripted_labels(rewards, idx1, idx2, 2, tie="segment1"),
                                  [[0, 1], [1, 0], [1, 0], [1, 0], [0, 1]])
    np.testing.assert_array_equal(scripted_labels(rewards, idx1, idx2, 2, tie="half"),
                                  [[0, 1], [1, 0], [0.5, 0.5], [0.5, 0.5], [0, 1]])
    # T=3: seg1 = [6, 7, 0, 10, 0.75+?] -> start 8 + 3 > 10 is out of range
    with pytest.raises(PrefMMTInputError, match="segment \\[8, 11\\) is outside"):
        scripted_labels(rewards, idx1, idx2, 3)
    with pytest.raises(PrefMMTInputError, match="unknown tie rule"):
        scripted_labels(rewards, idx1, idx2, 2, tie="random")
    sparse = np.zeros(20, np.float32)
    sparse[[3, 15]] = 1.0  # antmaze-like 0/1: both segments reach the goal once -> tie
    np.testing.assert_array_equal(scripted_labels(sparse, [0, 0], [12, 5], 5, tie="half"),
                                  [[0.5, 0.5], [1, 0]])
