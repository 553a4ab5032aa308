"""D4RL HDF5 reader/writer, qlearning_dataset against D4RL's loop, dones_float, trajectories."""
import os

import h5py
import numpy as np
import pytest

from prefmmt_jax.data import d4rl
from prefmmt_jax.data.d4rl import (dones_float, load_d4rl_hdf5, qlearning_dataset,
                                   split_into_trajectories, trajectory_ids, validate_episodes,
                                   write_d4rl_hdf5)
from prefmmt_jax.errors import PrefMMTInputError


def d4rl_loop_reference(dataset, terminate_on_end=False, max_episode_steps=1000):
    """D4RL 1.1's qlearning_dataset loop, written out plainly (the oracle)."""
    n = dataset["rewards"].shape[0]
    obs_, next_obs_, act_, rew_, done_ = [], [], [], [], []
    use_timeouts = "timeouts" in dataset
    episode_step = 0
    for i in range(n - 1):
        obs = dataset["observations"][i].astype(np.float32)
        new_obs = dataset["observations"][i + 1].astype(np.float32)
        action = dataset["actions"][i].astype(np.float32)
        reward = dataset["rewards"][i].astype(np.float32)
        done_bool = bool(dataset["terminals"][i])
        if use_timeouts:
            final_timestep = dataset["timeouts"][i]
        else:
            final_timestep = episode_step == max_episode_steps - 1
        if (not terminate_on_end) and final_timestep:
            episode_step = 0
            continue
        if done_bool or final_timestep:
            episode_step = 0
        obs_.append(obs)
        next_obs_.append(new_obs)
        act_.append(action)
        rew_.append(reward)
        done_.append(done_bool)
        episode_step += 1
    return {"observations": np.array(obs_), "actions": np.array(act_),
            "next_observations": np.array(next_obs_), "rewards": np.array(rew_),
            "terminals": np.array(done_)}


def make_raw(episode_lengths, terminal_episodes, obs_dim=3, act_dim=2, seed=0,
             with_timeouts=True, last_row_end=True, maze=False):
    """A raw D4RL dict: episodes of given lengths; each ends with a terminal or a timeout.

    Observations continue within an episode (next_obs[i] == obs[i+1]) and jump at resets.
    """
    rng = np.random.default_rng(seed)
    obs, nxt, act, rew, term, tout, goal = [], [], [], [], [], [], []
    for e, length in enumerate(episode_lengths):
        traj = rng.normal(size=(length + 1, obs_dim)).cumsum(0) + 10.0 * e
        obs.append(traj[:-1]), nxt.append(traj[1:])
        act.append(rng.uniform(-1, 1, size=(length, act_dim)))
        rew.append(rng.normal(size=length))
        t = np.zeros(length, bool)
        o = np.zeros(length, bool)
        if e in terminal_episodes:
            t[-1] = True
        else:
            o[-1] = True
        if e == len(episode_lengths) - 1 and not last_row_end:
            t[-1] = o[-1] = False
        term.append(t), tout.append(o)
        goal.append(np.tile(rng.uniform(0, 20, size=2), (length, 1)))
    data = {"observations": np.concatenate(obs), "next_observations": np.concatenate(nxt),
            "actions": np.concatenate(act), "rewards": np.concatenate(rew),
            "terminals": np.concatenate(term)}
    if with_timeouts:
        data["timeouts"] = np.concatenate(tout)
    n = data["rewards"].shape[0]
    data["infos/qpos"] = rng.normal(size=(n, 4))
    data["infos/qvel"] = rng.normal(size=(n, 3))
    data["infos/action_log_probs"] = rng.normal(size=n)
    if maze:
        data["infos/goal"] = np.concatenate(goal)
    return data


def write_raw_h5(path, data):
    """Write in D4RL's exact on-disk layout with plain h5py (not our writer)."""
    with h5py.File(path, "w") as f:
        for k, v in data.items():
            f.create_dataset(k, data=v)


def assert_same_qdata(a, b):
    assert sorted(k for k in a if k in b) == sorted(b)
    for k in b:
        if b[k].size == 0:  # D4RL's np.array([]) is float64 and 1-D; ours keeps dtype and width
            assert a[k].shape[0] == 0, k
            continue
        assert a[k].dtype == b[k].dtype, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.parametrize("terminate_on_end", [False, True])
@pytest.mark.parametrize("case", ["timeouts", "last_row_terminal", "no_timeouts", "open_end"])
def test_qlearning_dataset_equals_d4rl_loop(tmp_path, case, terminate_on_end):
    lengths, terminals = [7, 5, 9, 4, 6], {1, 3}
    kwargs = {}
    if case == "last_row_terminal":
        terminals = {1, 3, 4}
    if case == "open_end":
        kwargs["last_row_end"] = False
    with_timeouts = case != "no_timeouts"
    raw = make_raw(lengths, terminals, with_timeouts=with_timeouts, **kwargs)
    path = tmp_path / f"{case}.hdf5"
    write_raw_h5(path, raw)
    loaded = load_d4rl_hdf5(path)
    assert ("timeouts" in loaded) == with_timeouts
    max_steps = 6  # without timeouts D4RL counts steps; 6 makes the counter fire mid-episode
    got = qlearning_dataset(loaded, terminate_on_end=terminate_on_end, max_episode_steps=max_steps)
    want = d4rl_loop_reference(loaded, terminate_on_end=terminate_on_end, max_episode_steps=max_steps)
    assert_same_qdata(got, want)
    assert "timeouts" not in got
    n = len(raw["rewards"])
    if case == "timeouts" and not terminate_on_end:
        # N' = N - 1 - (#timeouts among the first N-1 rows)
        assert len(got["rewards"]) == n - 1 - int(raw["timeouts"][:-1].sum())


def test_qlearning_no_timeouts_counter_many_seeds():
    for seed in range(20):
        rng = np.random.default_rng(seed)
        n = int(rng.integers(2, 60))
        raw = {"observations": rng.normal(size=(n, 2)), "actions": rng.normal(size=(n, 1)),
               "rewards": rng.normal(size=n), "terminals": rng.random(n) < 0.15}
        for m in (1, 2, 3, 7):
            for toe in (False, True):
                assert_same_qdata(qlearning_dataset(raw, toe, max_episode_steps=m),
                                  d4rl_loop_reference(raw, toe, max_episode_steps=m))


def test_qlearning_maze_extras_match_pt_ant_loop():
    raw = make_raw([5, 4, 6], {1}, maze=True)
    q = qlearning_dataset(raw)
    keep = ~raw["timeouts"][:-1]
    np.testing.assert_array_equal(q["goals"], raw["infos/goal"][:-1][keep].astype(np.float32))
    np.testing.assert_array_equal(q["xys"], raw["infos/qpos"][:-1, :2][keep].astype(np.float32))
    np.testing.assert_array_equal(q["dones_bef"], raw["timeouts"][1:][keep])
    assert "goals" not in qlearning_dataset(make_raw([5, 4], set()))


def test_dones_float_and_trajectories_match_pt():
    raw = make_raw([7, 5, 9, 4], {1})
    q = qlearning_dataset(raw)
    d = dones_float(q)
    ref = np.zeros_like(q["rewards"])
    for i in range(len(ref) - 1):  # PT D4RLDataset loop
        if np.linalg.norm(q["observations"][i + 1] - q["next_observations"][i]) > 1e-5 \
                or q["terminals"][i] == 1.0:
            ref[i] = 1
    ref[-1] = 1
    np.testing.assert_array_equal(d, ref)
    # timeouts dropped the last row of episodes 0 and 2; the terminal keeps episode 1's last row
    lengths = [len(t["rewards"]) for t in split_into_trajectories(q)]
    assert lengths == [6, 5, 8, 3]
    ep, pos = trajectory_ids(d)
    assert ep.tolist() == sum([[i] * n for i, n in enumerate(lengths)], [])
    assert pos.tolist() == sum([list(range(n)) for n in lengths], [])
    trajs = split_into_trajectories(q)
    np.testing.assert_array_equal(trajs[2]["observations"], q["observations"][11:19])


def test_hdf5_round_trip_keys_dtypes_attrs(tmp_path):
    raw = make_raw([5, 6], {0}, maze=True)
    raw["metadata/algorithm"] = "SAC"
    raw["metadata/policy/fc0/weight"] = np.ones((4, 3))
    attrs = {"env": "hopper-medium-v2", "policy": "sac_step_100000", "how_made": "medium recipe",
             "version": "0.1.0", "seed": 3, "sizes": [1, 2]}
    path = tmp_path / "d.hdf5"
    write_d4rl_hdf5(path, raw, attrs)
    with h5py.File(path, "r") as f:
        assert f["observations"].dtype == np.float32 and f["terminals"].dtype == bool
        assert f["timeouts"].dtype == bool and f["infos/goal"].dtype == np.float32
        assert f["infos/qpos"].dtype == np.float32 and f["infos/action_log_probs"].dtype == np.float32
    back = load_d4rl_hdf5(path, obs_dim=3, act_dim=2)
    expected_keys = set(raw) | {"attrs"}
    assert set(back) == expected_keys
    for k, v in raw.items():
        if isinstance(v, str):
            assert back[k] == v
        else:
            np.testing.assert_allclose(back[k], np.asarray(v).astype(back[k].dtype), err_msg=k)
    assert back["attrs"]["env"] == "hopper-medium-v2" and back["attrs"]["seed"] == 3
    assert back["attrs"]["sizes"] == "[1, 2]"  # JSON string
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_write_rewards_n1_squeezed(tmp_path):
    raw = make_raw([4], set())
    raw["rewards"] = raw["rewards"][:, None]
    write_d4rl_hdf5(tmp_path / "a.hdf5", raw)
    assert load_d4rl_hdf5(tmp_path / "a.hdf5")["rewards"].shape == (4,)


def test_corrupt_truncated_empty_files(tmp_path):
    good = tmp_path / "good.hdf5"
    write_d4rl_hdf5(good, make_raw([20, 20], {0}))
    payload = good.read_bytes()
    truncated = tmp_path / "truncated.hdf5"
    truncated.write_bytes(payload[: len(payload) // 3])
    with pytest.raises(PrefMMTInputError, match="truncated.hdf5.*corrupt or truncated"):
        load_d4rl_hdf5(truncated)
    garbage = tmp_path / "garbage.hdf5"
    garbage.write_bytes(b"not an hdf5 file at all" * 10)
    with pytest.raises(PrefMMTInputError, match="garbage.hdf5"):
        load_d4rl_hdf5(garbage)
    empty = tmp_path / "empty.hdf5"
    empty.write_bytes(b"")
    with pytest.raises(PrefMMTInputError, match="empty.hdf5.*empty"):
        load_d4rl_hdf5(empty)
    with pytest.raises(PrefMMTInputError, match="no such file"):
        load_d4rl_hdf5(tmp_path / "missing.hdf5")
    no_rows = tmp_path / "no_rows.hdf5"
    write_raw_h5(no_rows, {"observations": np.zeros((0, 3)), "actions": np.zeros((0, 2)),
                           "rewards": np.zeros(0), "terminals": np.zeros(0, bool)})
    with pytest.raises(PrefMMTInputError, match="no transitions"):
        load_d4rl_hdf5(no_rows)


@pytest.mark.parametrize("mutate, pattern", [
    (lambda d: d.pop("terminals"), "field 'terminals'.*missing key 'terminals'"),
    (lambda d: d.update(rewards=d["rewards"][:-1]), "field 'rewards'"),
    (lambda d: d.update(terminals=np.zeros((len(d["rewards"]), 2), bool)), "field 'terminals'"),
    (lambda d: d.update(actions=d["actions"][:-2]), "field 'actions'.*length"),
    (lambda d: d["observations"].__setitem__((3, 1), np.nan), "field 'observations'.*NaN/inf.*\\[3, 1\\]"),
    (lambda d: d["rewards"].__setitem__(2, np.inf), "field 'rewards'.*NaN/inf"),
    (lambda d: d["infos/qpos"].__setitem__((0, 0), np.nan), "field 'infos/qpos'"),
])
def test_bad_datasets_rejected_naming_file_and_field(tmp_path, mutate, pattern):
    raw = make_raw([5, 6], {0})
    mutate(raw)
    path = tmp_path / "bad.hdf5"
    write_raw_h5(path, raw)
    with pytest.raises(PrefMMTInputError, match="bad.hdf5.*" + pattern):
        load_d4rl_hdf5(path)
    with pytest.raises(PrefMMTInputError, match=pattern):  # the writer validates too
        write_d4rl_hdf5(tmp_path / "out.hdf5", raw)
    assert not (tmp_path / "out.hdf5").exists()


def test_obs_and_action_size_checked(tmp_path):
    path = tmp_path / "d.hdf5"
    write_d4rl_hdf5(path, make_raw([5], set()))
    with pytest.raises(PrefMMTInputError, match="field 'observations'.*obs_dim 11"):
        load_d4rl_hdf5(path, obs_dim=11)
    with pytest.raises(PrefMMTInputError, match="field 'actions'.*act_dim 3"):
        load_d4rl_hdf5(path, act_dim=3)


def test_atomic_write_leaves_no_file_on_failure(tmp_path, monkeypatch):
    path = tmp_path / "d.hdf5"
    calls = {"n": 0}
    original = h5py.Group.create_dataset

    def failing(self, name, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("simulated crash mid-write")
        return original(self, name, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", failing)
    with pytest.raises(RuntimeError, match="simulated crash"):
        write_d4rl_hdf5(path, make_raw([5, 6], {0}))
    assert calls["n"] == 3
    assert os.listdir(tmp_path) == []  # neither the final file nor a tmp file
    monkeypatch.setattr(h5py.Group, "create_dataset", original)
    # an existing good file survives a failed overwrite untouched
    write_d4rl_hdf5(path, make_raw([5, 6], {0}))
    before = path.read_bytes()
    monkeypatch.setattr(d4rl, "_attr_for_hdf5", lambda k, v: (_ for _ in ()).throw(OSError("disk")))
    with pytest.raises(OSError):
        write_d4rl_hdf5(path, make_raw([3, 3], {0}), {"env": "x"})
    assert path.read_bytes() == before


def test_validate_episodes_finds_unmarked_reset():
    raw = make_raw([5, 6, 4], {0})
    report = validate_episodes(raw, max_episode_steps=6)
    assert report["ok"] and report["episode_lengths"] == [5, 6, 4] and report["last_row_is_end"]
    broken = dict(raw, timeouts=raw["timeouts"].copy())
    broken["timeouts"][10] = False  # episode 1 ends at row 10 but is no longer marked
    report = validate_episodes(broken)
    assert report["hidden_ends"] == [10] and not report["ok"]
    with pytest.raises(PrefMMTInputError, match="unmarked episode ends at rows \\[10\\]"):
        validate_episodes(broken, strict=True)
    assert validate_episodes(raw, max_episode_steps=5)["too_long"] == [1]
