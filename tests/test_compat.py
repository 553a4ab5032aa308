"""PT drop-in: wrapper methods, PT's pickle layout loaded by plain `pickle.load` in a subprocess."""
import os
import pathlib
import pickle
import pickletools
import subprocess
import sys

import jax
import numpy as np
import pytest

from prefmmt_jax.compat import PTRewardWrapper, export_pt_checkpoint, load_pt_checkpoint
from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.models import get_config
from prefmmt_jax.training import checkpoint as ckpt
from prefmmt_jax.training import trainer
from prefmmt_jax.training.config import default_hparams, default_train_config
from prefmmt_jax.training.reward_model import load_reward_model

REPO = pathlib.Path(__file__).resolve().parents[1]
OBS, ACT, T = 3, 2, 6


def pairs(n, seed=0):
    rng = np.random.default_rng(seed)
    ts = np.tile(np.arange(1, T + 1, dtype=np.int32), (n, 1))
    return dict(observations=rng.normal(size=(n, T, OBS)).astype(np.float32),
                actions=rng.uniform(-1, 1, size=(n, T, ACT)).astype(np.float32),
                observations_2=rng.normal(size=(n, T, OBS)).astype(np.float32),
                actions_2=rng.uniform(-1, 1, size=(n, T, ACT)).astype(np.float32),
                timestep_1=ts, timestep_2=ts.copy(),
                labels=np.eye(2, dtype=np.float32)[rng.integers(0, 2, n)],
                script_labels=np.eye(2, dtype=np.float32)[rng.integers(0, 2, n)],
                start_indices=np.arange(n), start_indices_2=np.arange(n))


def left_padded_windows(n_windows, length, seed=3):
    """PT's relabel batch: window i holds the first i+1 steps of a trajectory, left-padded."""
    rng = np.random.default_rng(seed)
    traj_obs = rng.normal(size=(n_windows, OBS)).astype(np.float32)
    traj_act = rng.uniform(-1, 1, size=(n_windows, ACT)).astype(np.float32)
    obs = np.zeros((n_windows, length, OBS), np.float32)
    act = np.zeros((n_windows, length, ACT), np.float32)
    timestep = np.zeros((n_windows, length), np.int32)
    mask = np.zeros((n_windows, length), np.float32)
    for i in range(n_windows):
        valid = min(i + 1, length)
        obs[i, length - valid:] = traj_obs[i + 1 - valid:i + 1]
        act[i, length - valid:] = traj_act[i + 1 - valid:i + 1]
        timestep[i, length - valid:] = np.arange(1, valid + 1)
        mask[i, length - valid:] = 1.0
    return {"observations": obs, "actions": act, "timestep": timestep, "attn_mask": mask}


@pytest.fixture(scope="module")
def trained():
    """A tiny PrefMMT trained for a few steps through the wrapper's PT-style `train(batch)`."""
    model_cfg = get_config("PrefMMT", "tiny")
    train_cfg = default_train_config("PrefMMT", batch_size=8, n_epochs=2, query_len=T, num_query=8, eval_every=1)
    wrapper = PTRewardWrapper.create(model_cfg, train_cfg, default_hparams("PrefMMT", lr=1e-3), OBS, ACT, seed=0)
    initial = wrapper.state
    batch = pairs(8, seed=4)
    losses = [float(wrapper.train(batch)["cse_loss"]) for _ in range(12)]
    result = trainer.FitResult(state=wrapper.state, best_params=initial.params, best_epoch=0, best_loss=0.0,
                               history=[])
    return model_cfg, train_cfg, result, initial, batch, losses


def test_wrapper_methods_follow_pt(trained):
    model_cfg, train_cfg, result, initial, batch, losses = trained
    wrapper = PTRewardWrapper(result.state)
    assert wrapper.model_keys == ("trans",) and wrapper.total_steps == train_cfg.total_steps == 4
    assert wrapper.observation_dim == OBS and wrapper.action_dim == ACT
    assert set(wrapper.train_params) == {"trans"} and wrapper.train_states["trans"].params is result.state.params
    assert int(wrapper.train_states["trans"].step) == 12 == int(result.state.step)
    ev = wrapper.evaluation(batch)
    assert set(ev) == {"eval_cse_loss", "eval_trans_loss"} and float(ev["eval_cse_loss"]) == float(ev["eval_trans_loss"])
    assert float(wrapper.evaluation(batch)["eval_cse_loss"]) == float(ev["eval_cse_loss"])  # deterministic
    assert wrapper.state is result.state  # evaluation does not train
    before = float(PTRewardWrapper(initial).evaluation(batch)["eval_cse_loss"])
    assert float(ev["eval_cse_loss"]) < before - 0.05  # twelve train(batch) calls fitted the batch
    assert losses[-1] < losses[0]
    windows = left_padded_windows(5, T)
    rewards, aux = wrapper.get_reward(windows)
    assert rewards.shape == (5, T) and aux is None
    assert np.all(np.asarray(rewards)[windows["attn_mask"] == 0] == 0.0)
    with pytest.raises(PrefMMTInputError, match="labels"):
        wrapper.train({k: v for k, v in batch.items() if k != "labels"})


def test_mr_flat_get_reward_like_pt():
    model_cfg = get_config("MR", "tiny")
    cfg = default_train_config("MR", batch_size=4, n_epochs=1, query_len=T, num_query=4)
    wrapper = PTRewardWrapper.create(model_cfg, cfg, default_hparams("MR"), OBS, ACT, seed=1)
    rng = np.random.default_rng(0)
    obs, act = rng.normal(size=(7, OBS)).astype(np.float32), rng.uniform(-1, 1, (7, ACT)).astype(np.float32)
    flat = wrapper.get_reward({"observations": obs, "actions": act, "next_observations": obs})
    assert flat.shape == (7,)
    seq, _ = wrapper.get_reward({"observations": obs[None], "actions": act[None],
                                 "timestep": np.arange(1, 8)[None], "attn_mask": np.ones((1, 7))})
    np.testing.assert_allclose(np.asarray(flat), np.asarray(seq)[0], rtol=1e-6)  # MR is per step


def test_pickle_holds_plain_data_only(trained):
    result = trained[2]
    payload = pickle.dumps(PTRewardWrapper(result.state), protocol=4)
    globals_used = set()
    ops = list(pickletools.genops(payload))
    for i, (op, arg, _) in enumerate(ops):
        if op.name == "STACK_GLOBAL":  # module and name are the two preceding string pushes
            strings = [a for o, a, _ in ops[max(0, i - 4):i] if o.name in ("SHORT_BINUNICODE", "BINUNICODE")]
            globals_used.add(tuple(strings[-2:]))
        elif op.name == "GLOBAL":
            globals_used.add(tuple(arg.split(" ")))
    assert globals_used == {("prefmmt_jax.compat.pt_wrapper", "PTRewardWrapper")}, globals_used
    clone = pickle.loads(payload)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(clone.state),
                                                      jax.tree_util.tree_leaves(result.state)))


def test_export_then_plain_pickle_load_in_subprocess(trained, tmp_path):
    model_cfg, train_cfg, result = trained[:3]
    run_dir = tmp_path / "run"
    paths = export_pt_checkpoint(str(run_dir), result.state, best_params=result.best_params,
                                 variant={"env": "toy", "seq_len": T}, best_epoch=result.best_epoch)
    assert sorted(os.listdir(run_dir)) == ["best_model.pkl", "model.pkl"] and set(paths) == {"model", "best_model"}
    ckpt.save_reward_model(str(tmp_path / "rm"), model_cfg, result.best_params, OBS, ACT, query_len=T)
    windows = left_padded_windows(9, T)
    np.savez(tmp_path / "batch.npz", **windows)
    # PT's train_offline.py: ckpt = pickle.load(open(best_model.pkl)); ckpt['reward_model'].get_reward(batch)
    script = (
        "import pickle, sys, numpy as np\n"
        "with open(sys.argv[1], 'rb') as f:\n"
        "    ckpt = pickle.load(f)\n"
        "batch = dict(np.load(sys.argv[2]))\n"
        "rewards, aux = ckpt['reward_model'].get_reward(batch)\n"
        "np.save(sys.argv[3], np.asarray(rewards).reshape(len(batch['observations']), -1))\n"
        "print(ckpt['epoch'], sorted(ckpt['variant']))\n")
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", script, str(run_dir / "best_model.pkl"), str(tmp_path / "batch.npz"),
                          str(tmp_path / "rewards.npy")], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[0] == str(result.best_epoch)
    from_pickle = np.load(tmp_path / "rewards.npy")
    ours = np.asarray(load_reward_model(str(tmp_path / "rm")).rewards(
        windows["observations"], windows["actions"], windows["timestep"], windows["attn_mask"]))
    np.testing.assert_allclose(from_pickle, ours, rtol=1e-5, atol=1e-6)
    assert np.all(np.isfinite(from_pickle)) and from_pickle.shape == (9, T)
    # a left-padded window's newest reward equals that of the same steps without padding
    short = ours[2, -1]
    unpadded = np.asarray(load_reward_model(str(tmp_path / "rm")).rewards(
        windows["observations"][2:3, -3:], windows["actions"][2:3, -3:], windows["timestep"][2:3, -3:]))
    np.testing.assert_allclose(unpadded[0, -1], short, rtol=1e-5, atol=1e-6)


def test_load_pt_checkpoint_needs_trust(trained, tmp_path):
    result = trained[2]
    with pytest.raises(PrefMMTInputError, match="no PT checkpoint"):
        load_pt_checkpoint(str(tmp_path), trust_pickle=True)
    export_pt_checkpoint(str(tmp_path), result.state, variant={"a": 1})
    with pytest.raises(PrefMMTInputError, match="trust_pickle"):
        load_pt_checkpoint(str(tmp_path))
    loaded = load_pt_checkpoint(str(tmp_path), trust_pickle=True)  # only model.pkl: PT falls back to it
    assert loaded["variant"] == {"a": 1} and loaded["epoch"] == int(result.state.epoch)
    assert isinstance(loaded["reward_model"], PTRewardWrapper)
    with pytest.raises(PrefMMTInputError, match="format"):
        PTRewardWrapper.__new__(PTRewardWrapper).__setstate__({"format": "something else"})
