"""Minari datasets: our reader and writer on hand-built episodes, and a round trip through the
real `minari` package (the `[minari]` extra; skipped only where it is not installed)."""
import json

import numpy as np
import pytest

from prefmmt_jax.data import qlearning_dataset, write_d4rl_hdf5
from prefmmt_jax.data.minari import load_minari, write_minari
from prefmmt_jax.data.sources import load_offline_dataset
from prefmmt_jax.errors import PrefMMTInputError

DATASET_ID = "prefmmt/test/toy-medium-v2"


def hand_built(n_obs=3, n_act=2, seed=0):
    """Three episodes: a fall (terminal at step 4), a time-limit cut (timeout at step 6), and an
    unfinished one of 3 steps at the end of the file."""
    rng = np.random.default_rng(seed)
    lengths, ends = (4, 6, 3), ("terminal", "timeout", None)
    obs, nxt, terminals, timeouts = [], [], [], []
    for length, end in zip(lengths, ends):
        states = rng.normal(size=(length + 1, n_obs)).astype(np.float32)
        obs.append(states[:-1])
        nxt.append(states[1:])
        term, tout = np.zeros(length, bool), np.zeros(length, bool)
        if end == "terminal":
            term[-1] = True
        elif end == "timeout":
            tout[-1] = True
        terminals.append(term)
        timeouts.append(tout)
    n = sum(lengths)
    data = {"observations": np.concatenate(obs), "next_observations": np.concatenate(nxt),
            "actions": rng.uniform(-1, 1, size=(n, n_act)).astype(np.float32),
            "rewards": rng.normal(size=n).astype(np.float32),
            "terminals": np.concatenate(terminals), "timeouts": np.concatenate(timeouts),
            "infos/qpos": rng.normal(size=(n, 4)).astype(np.float32),
            "attrs": {"env": "toy-medium-v2", "max_episode_steps": 6, "synthetic": True}}
    return data, lengths


def test_episodes_map_to_d4rl_rows(tmp_path):
    data, lengths = hand_built()
    folder = write_minari(tmp_path, DATASET_ID, data, ref_min_score=-1.5, ref_max_score=7.0)
    assert folder == tmp_path / "prefmmt" / "test" / "toy-medium-v2" / "data"
    meta = json.loads((folder / "metadata.json").read_text())
    assert meta["total_episodes"] == 3 and meta["total_steps"] == sum(lengths)
    assert (meta["ref_min_score"], meta["ref_max_score"]) == (-1.5, 7.0)
    import h5py
    with h5py.File(folder / "main_data.hdf5") as handle:
        ep0, ep1, ep2 = handle["episode_0"], handle["episode_1"], handle["episode_2"]
        assert ep0["observations"].shape == (5, 3) and ep0["actions"].shape == (4, 2)   # T+1 observations
        np.testing.assert_array_equal(ep0["observations"][-1], data["next_observations"][3])
        assert ep0["terminations"][()].tolist() == [False, False, False, True] and not ep0["truncations"][()].any()
        assert ep1["truncations"][()].tolist() == [False] * 5 + [True] and not ep1["terminations"][()].any()
        assert not ep2["terminations"][()].any() and not ep2["truncations"][()].any()
        np.testing.assert_array_equal(ep1["infos/qpos"][()], data["infos/qpos"][4:10])
    back = load_minari(folder)
    for key in ("observations", "next_observations", "actions", "rewards", "terminals", "timeouts", "infos/qpos"):
        np.testing.assert_array_equal(back[key], data[key], err_msg=key)
    assert back["attrs"]["ref_max_score"] == 7.0 and back["attrs"]["max_episode_steps"] == 6
    # the dataset id, the dataset folder and its data/ folder name the same data
    for name in (DATASET_ID, tmp_path / DATASET_ID):
        again = load_minari(name, root=tmp_path) if name == DATASET_ID else load_minari(name)
        np.testing.assert_array_equal(again["rewards"], data["rewards"])


def test_qlearning_dataset_is_the_same_as_from_the_hdf5(tmp_path):
    data, _ = hand_built(seed=1)
    hdf5 = tmp_path / "toy.hdf5"
    write_d4rl_hdf5(hdf5, data)
    folder = write_minari(tmp_path / "minari", DATASET_ID, data)
    from_hdf5 = qlearning_dataset(load_offline_dataset(hdf5), max_episode_steps=6)
    from_minari = qlearning_dataset(load_offline_dataset(folder.parent), max_episode_steps=6)
    assert sorted(from_hdf5) == sorted(from_minari)
    for key in from_hdf5:
        np.testing.assert_array_equal(from_minari[key], from_hdf5[key], err_msg=key)
    # D4RL's rule: the timeout row and the file's last row are gone, the terminal row is kept
    assert from_minari["rewards"].shape[0] == 13 - 1 - 1
    assert from_minari["terminals"].sum() == 1


def test_files_without_timeouts_get_d4rl_step_counter(tmp_path):
    data, _ = hand_built(seed=2)
    old = {k: v for k, v in data.items() if k != "timeouts"}
    old["attrs"] = {"max_episode_steps": 5}
    back = load_minari(write_minari(tmp_path, DATASET_ID, old))
    expected = qlearning_dataset(old, max_episode_steps=5)
    got = qlearning_dataset(back, max_episode_steps=5)
    for key in expected:
        np.testing.assert_array_equal(got[key], expected[key], err_msg=key)
    assert back["timeouts"].any()


def test_bad_minari_input_is_named(tmp_path):
    data, _ = hand_built()
    with pytest.raises(PrefMMTInputError, match="next_observations"):
        write_minari(tmp_path, DATASET_ID, {k: v for k, v in data.items() if k != "next_observations"})
    with pytest.raises(PrefMMTInputError, match="dataset id"):
        write_minari(tmp_path, "no version", data)
    folder = write_minari(tmp_path, DATASET_ID, data)
    meta = json.loads((folder / "metadata.json").read_text())
    meta["observation_space"] = json.dumps({"type": "Dict", "subspaces": {}})
    (folder / "metadata.json").write_text(json.dumps(meta))
    with pytest.raises(PrefMMTInputError, match="observation_space.*Dict"):
        load_minari(folder)
    with pytest.raises(PrefMMTInputError, match="not a Minari dataset"):
        load_minari(tmp_path / "nothing")
    with pytest.raises(PrefMMTInputError, match="no such file"):
        load_offline_dataset(tmp_path / "missing.hdf5")


@pytest.mark.filterwarnings("ignore::UserWarning")   # minari asks for authors, permalinks, ...
def test_round_trip_through_the_minari_package(tmp_path, monkeypatch):
    minari = pytest.importorskip("minari", reason="the [minari] extra is not installed")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    data, lengths = hand_built(seed=3)
    write_minari(tmp_path, DATASET_ID, data, ref_min_score=-2.0, ref_max_score=8.0)
    dataset = minari.load_dataset(DATASET_ID)
    assert dataset.total_episodes == 3 and dataset.total_steps == sum(lengths)
    ours = load_minari(DATASET_ID)          # found under $MINARI_DATASETS_PATH by id
    start = 0
    for episode, length in zip(dataset.iterate_episodes(), lengths):
        rows = slice(start, start + length)
        np.testing.assert_array_equal(episode.observations[:-1], ours["observations"][rows])
        np.testing.assert_array_equal(episode.observations[1:], ours["next_observations"][rows])
        np.testing.assert_array_equal(episode.actions, ours["actions"][rows])
        np.testing.assert_array_equal(episode.rewards, ours["rewards"][rows])
        np.testing.assert_array_equal(episode.terminations, ours["terminals"][rows])
        np.testing.assert_array_equal(episode.truncations, ours["timeouts"][rows])
        start += length
    np.testing.assert_allclose(minari.get_normalized_score(dataset, np.array([3.0])), [0.5])

    # and the other way: a dataset written by minari itself reads into the same rows
    from minari.data_collector import EpisodeBuffer
    import gymnasium as gym
    rng = np.random.default_rng(4)
    buffers = []
    for i, length in enumerate((5, 3)):
        buffers.append(EpisodeBuffer(id=i, observations=rng.normal(size=(length + 1, 3)).astype(np.float32),
                                     actions=rng.uniform(-1, 1, size=(length, 2)).astype(np.float32),
                                     rewards=rng.normal(size=length), terminations=np.arange(length) == length - 1,
                                     truncations=np.zeros(length, bool), infos={}))
    minari.create_dataset_from_buffers(
        "theirs/toy-v0", buffers, observation_space=gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
        action_space=gym.spaces.Box(-1, 1, (2,), np.float32), ref_min_score=0.0, ref_max_score=1.0)
    theirs = load_minari("theirs/toy-v0")
    np.testing.assert_array_equal(theirs["observations"][5:], buffers[1].observations[:-1])
    np.testing.assert_array_equal(theirs["next_observations"][:5], buffers[0].observations[1:])
    assert theirs["terminals"].tolist() == [False] * 4 + [True] + [False, False, True]
    np.testing.assert_allclose(theirs["rewards"][:5], buffers[0].rewards.astype(np.float32))


def test_generated_datasets_export_with_their_reference_scores(tmp_path):
    from prefmmt_jax.envs.reference_scores import write_our_references
    from prefmmt_jax.generate.export import export_minari, minari_id
    data, _ = hand_built(seed=5)
    hdf5 = tmp_path / "hopper-medium-replay-v2.hdf5"
    write_d4rl_hdf5(hdf5, data)
    refs = write_our_references({"hopper": {"random": -12.5, "expert": 2500.0}}, tmp_path / "reference_scores.json")
    entry = {"hdf5": str(hdf5), "env_id": "hopper-medium-replay-v2", "task": "hopper-medium-replay",
             "domain": "locomotion", "references": str(refs)}
    dataset_id = export_minari(entry, "tiny", tmp_path / "minari")
    assert dataset_id == "prefmmt/tiny/hopper-medium-replay-v2"
    back = load_minari(dataset_id, root=tmp_path / "minari")
    assert (back["attrs"]["ref_min_score"], back["attrs"]["ref_max_score"]) == (-12.5, 2500.0)
    np.testing.assert_array_equal(back["actions"], data["actions"])
    mw = dict(entry, env_id="drawer-open", task="drawer-open", domain="metaworld", references=None)
    assert export_minari(mw, "tiny", tmp_path / "minari") == minari_id("drawer-open", "tiny") == "prefmmt/tiny/drawer-open-v0"
    assert "ref_min_score" not in load_minari("prefmmt/tiny/drawer-open-v0", root=tmp_path / "minari")["attrs"]
