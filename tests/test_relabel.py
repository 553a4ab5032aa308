"""Relabelling against a literal per-transition port of PT's loop; normalisation against hand values."""
import os
import pickle
import sys

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prefmmt_jax.data.d4rl import dones_float
from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.rl import relabel as rl

OBS, ACT = 3, 2


def make_qdata(lengths=(3, 7, 1, 12), seed=0):
    """Trajectories of the given lengths; next_observations continue inside a trajectory and jump
    between them, and the second one ends with a terminal, so `dones_float` finds the boundaries."""
    rng = np.random.default_rng(seed)
    obs, nxt, term = [], [], []
    for k, length in enumerate(lengths):
        states = rng.standard_normal((length + 1, OBS)).astype(np.float32)
        obs.append(states[:-1])
        nxt.append(states[1:])
        t = np.zeros(length, np.float32)
        t[-1] = float(k == 1)
        term.append(t)
    n = sum(lengths)
    return {"observations": np.concatenate(obs), "next_observations": np.concatenate(nxt),
            "actions": rng.uniform(-1, 1, (n, ACT)).astype(np.float32),
            "rewards": rng.standard_normal(n).astype(np.float32), "terminals": np.concatenate(term)}


def causal_reward_fn(obs, act, timestep, attn_mask):
    """Deterministic, causal, uses every input: cumulative masked features + a timestep term."""
    xp = jnp if isinstance(obs, jax.Array) else np
    feat = obs @ xp.asarray([0.3, -0.2, 0.5]) + act @ xp.asarray([1.0, -0.7]) + 1.0
    return xp.cumsum(feat * attn_mask, axis=1) + 0.1 * timestep + 0.05 * xp.sum(attn_mask, axis=1, keepdims=True)


def pt_reference(qdata, reward_fn, seq_len, label_mode="last", use_diff=False):
    """A literal port of PT's `reward_from_preference_transformer`, one transition at a time."""
    dones = dones_float(qdata)
    trajs, cur = [], []
    for i in range(len(dones)):
        cur.append(i)
        if dones[i] == 1.0:
            trajs.append(cur)
            cur = []
    mapper = [(t, s) for t, traj in enumerate(trajs) for s in range(len(traj))]
    out = np.zeros(len(dones), np.float32)
    for pt, (t, seg_idx) in enumerate(mapper):
        tobs = qdata["observations"][trajs[t]]
        tact = qdata["actions"][trajs[t]]
        if seg_idx < seq_len - 1:
            pad = seq_len - 1 - seg_idx
            o = np.concatenate([np.zeros((pad, OBS)), tobs[:seg_idx + 1]])
            a = np.concatenate([np.zeros((pad, ACT)), tact[:seg_idx + 1]])
            ts = np.concatenate([np.zeros(pad, np.int32), np.arange(1, seg_idx + 2, dtype=np.int32)])
            m = np.concatenate([np.zeros(pad), np.ones(seg_idx + 1)]).astype(np.float32)
        else:
            o, a = tobs[seg_idx - seq_len + 1:seg_idx + 1], tact[seg_idx - seq_len + 1:seg_idx + 1]
            ts, m = np.arange(1, seq_len + 1, dtype=np.int32), np.ones(seq_len, np.float32)
        o, a = o[None].astype(np.float32), a[None].astype(np.float32)
        r = np.asarray(reward_fn(o, a, ts[None], m[None])).reshape(1, seq_len) * m
        if use_diff:
            p = np.asarray(reward_fn(o[:, :-1], a[:, :-1], ts[None, :-1], m[None, :-1])).reshape(1, -1) * m[:-1]
            out[pt] = (r.sum() - p.sum()) if label_mode == "mean" else (r[0, -1] - p[0, -1])
        else:
            out[pt] = r.sum() / m.sum() if label_mode == "mean" else r[0, -1]
    return out


@pytest.mark.parametrize("label_mode", ["last", "mean"])
@pytest.mark.parametrize("use_diff", [False, True])
def test_windowed_relabel_matches_pt_loop(label_mode, use_diff):
    q = make_qdata()
    expected = pt_reference(q, causal_reward_fn, seq_len=5, label_mode=label_mode, use_diff=use_diff)
    # chunk 4 over 23 transitions: chunk boundaries inside trajectories and a padded last chunk
    got = rl.relabel(q, causal_reward_fn, seq_len=5, label_mode=label_mode, chunk_size=4, use_diff=use_diff)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    host = rl.relabel(q, rl.HostRewardFn(causal_reward_fn), seq_len=5, label_mode=label_mode, chunk_size=4,
                      use_diff=use_diff)
    np.testing.assert_allclose(host, expected, rtol=1e-5, atol=1e-5)


def test_window_longer_than_every_trajectory_and_one_chunk():
    q = make_qdata()
    expected = pt_reference(q, causal_reward_fn, seq_len=15)
    np.testing.assert_allclose(rl.relabel(q, causal_reward_fn, seq_len=15, chunk_size=64), expected,
                               rtol=1e-5, atol=1e-5)


class TinyCausalReward(nn.Module):
    @nn.compact
    def __call__(self, obs, act, timestep, mask):
        x = nn.Dense(8)(jnp.concatenate([obs, act], -1)) + nn.Embed(32, 8)(timestep)
        x = jnp.cumsum(nn.tanh(x) * mask[..., None], axis=1)  # causal aggregation
        return nn.Dense(1)(x)[..., 0]


def test_tiny_flax_model_through_partial_matches_pt_loop():
    q = make_qdata(seed=3)
    module = TinyCausalReward()
    params = module.init(jax.random.PRNGKey(0), jnp.zeros((1, 4, OBS)), jnp.zeros((1, 4, ACT)),
                         jnp.ones((1, 4), jnp.int32), jnp.ones((1, 4)))["params"]
    apply = lambda p, o, a, t, m: module.apply({"params": p}, o, a, t, m)
    reward_fn = jax.tree_util.Partial(apply, params)
    one_window = jax.jit(lambda o, a, t, m: reward_fn(o, a, t, m))  # the reference loop compiles once
    expected = pt_reference(q, lambda o, a, t, m: np.asarray(one_window(o, a, t, m)), seq_len=4)
    got = rl.relabel(q, reward_fn, seq_len=4, chunk_size=8)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


def test_our_reward_model_adapter_matches_pt_loop():
    """A tiny PT-architecture RewardModel (prefmmt_jax.training) through `from_reward_model`."""
    from prefmmt_jax.models import build_model, get_config, init_variables
    from prefmmt_jax.training.reward_model import RewardModel

    config = get_config("PT", preset="tiny")
    params = init_variables(build_model(config, OBS, ACT), jax.random.PRNGKey(1))["params"]
    model = RewardModel(config=config, params=params, obs_dim=OBS, act_dim=ACT)
    q = make_qdata(seed=4)
    expected = pt_reference(q, lambda o, a, t, m: np.asarray(model.rewards(o, a, t, m)), seq_len=4)
    np.testing.assert_allclose(rl.relabel(q, model, seq_len=4, chunk_size=8), expected, rtol=1e-4, atol=1e-5)


class FakePTWrapper:
    """PT's wrapper contract: get_reward(batch) -> (value [b, L, 1], aux); MR: flat [b]."""

    def get_reward(self, batch):
        obs = np.asarray(batch["observations"])
        if obs.ndim == 2:
            return np.asarray(causal_reward_fn(obs[:, None], np.asarray(batch["actions"])[:, None],
                                               np.ones((len(obs), 1), np.int32), np.ones((len(obs), 1))))[:, 0]
        r = causal_reward_fn(obs, np.asarray(batch["actions"]), batch["timestep"], batch["attn_mask"])
        return np.asarray(r)[..., None], None


def test_pt_wrapper_windowed_and_mr_paths():
    q = make_qdata(seed=1)
    np.testing.assert_allclose(rl.relabel(q, FakePTWrapper(), seq_len=5, chunk_size=6),
                               pt_reference(q, causal_reward_fn, seq_len=5), rtol=1e-5, atol=1e-5)
    mr = rl.relabel_transitions(q, FakePTWrapper())
    per_transition = np.asarray(causal_reward_fn(q["observations"][:, None], q["actions"][:, None],
                                                 np.ones((len(mr), 1), np.int32), np.ones((len(mr), 1))))[:, 0]
    np.testing.assert_allclose(mr, per_transition, rtol=1e-5)
    np.testing.assert_allclose(rl.relabel_transitions(q, causal_reward_fn, chunk_size=5), per_transition, rtol=1e-5)


def test_pickle_refused_without_trust_flag(tmp_path):
    path = tmp_path / "model.pkl"
    with open(path, "wb") as f:
        pickle.dump({"reward_model": FakePTWrapper(), "variant": {}, "epoch": 1}, f)
    with pytest.raises(PrefMMTInputError, match="trust_pickle"):
        rl.load_pt_reward_model(tmp_path)
    # trusted or not, only what our export writes is unpickled (exports: tests/test_reliability.py)
    with pytest.raises(PrefMMTInputError, match="FakePTWrapper"):
        rl.load_pt_reward_model(tmp_path, trust_pickle=True)  # dir -> model.pkl (no best_model.pkl)
    with pytest.raises(PrefMMTInputError, match="not found"):
        rl.load_pt_reward_model(tmp_path / "missing.pkl", trust_pickle=True)


def test_bad_relabel_arguments():
    q = make_qdata()
    with pytest.raises(PrefMMTInputError, match="label_mode"):
        rl.relabel(q, causal_reward_fn, label_mode="first")
    with pytest.raises(PrefMMTInputError, match="seq_len"):
        rl.relabel(q, causal_reward_fn, seq_len=1, use_diff=True)


# trajectories [1, 2 | 3 | 0, 0, 1]: returns 3, 3, 1 -> min 1, max 3, range 2
NORM_R = np.array([1.0, 2.0, 3.0, 0.0, 0.0, 1.0], np.float32)
NORM_DONES = np.array([0, 1, 1, 0, 0, 1], np.float32)


def test_normalize_rewards_hand_values():
    h = 10
    np.testing.assert_allclose(rl.normalize_rewards(NORM_R, NORM_DONES, "locomotion", h),
                               [5.5, 10.5, 15.5, 0.5, 0.5, 5.5], rtol=1e-6)
    np.testing.assert_allclose(rl.normalize_rewards(NORM_R, NORM_DONES, "antmaze", h),
                               [(1 - 0.5) * 5 - 1, (2 - 0.5) * 5 - 1, (3 - 1) * 5 - 1,
                                (0 - 1 / 3) * 5 - 1, (0 - 1 / 3) * 5 - 1, (1 - 1 / 3) * 5 - 1], rtol=1e-6)
    np.testing.assert_allclose(rl.normalize_rewards(NORM_R, NORM_DONES, "metaworld", 500), NORM_R * 250, rtol=1e-6)
    # after scaling, the spread of trajectory returns equals H (locomotion: before the +0.5 shift)
    _, ret, _ = rl.trajectory_returns(rl.normalize_rewards(NORM_R, NORM_DONES, "metaworld", 500), NORM_DONES)
    assert ret.max() - ret.min() == pytest.approx(500)
    with pytest.raises(PrefMMTInputError, match="domain"):
        rl.normalize_rewards(NORM_R, NORM_DONES, "kitchen", h)
    with pytest.raises(PrefMMTInputError, match="returns are equal"):
        rl.normalize_rewards(np.ones(4), np.array([0, 1, 0, 1.0]), "locomotion", h)


def test_no_reward_model_branch_and_task_settings():
    np.testing.assert_allclose(rl.normalize_task_rewards(NORM_R, NORM_DONES, "antmaze"), NORM_R - 1)
    np.testing.assert_allclose(rl.normalize_task_rewards(NORM_R, NORM_DONES, "locomotion"), NORM_R * 500, rtol=1e-6)
    np.testing.assert_allclose(rl.normalize_task_rewards(NORM_R, NORM_DONES, "metaworld"), NORM_R)
    assert rl.task_horizon("hopper-medium-replay-v2") == 1000
    assert rl.task_horizon("antmaze-large-play-v2") == 1000
    assert rl.task_horizon("antmaze-umaze-v2") == 700
    assert rl.task_horizon("metaworld_sweep-into-v2") == 500
    assert rl.task_horizon("metaworld_sweep-into-v2", pt_release=True) == 1000
    assert rl.task_domain("walker2d-medium-expert-v2") == "locomotion"
    assert rl.task_domain("drawer-open-v2") == "metaworld"
    with pytest.raises(PrefMMTInputError, match="horizon"):
        rl.task_horizon("pen-human-v1")


def test_relabel_and_normalize_end_to_end():
    q = make_qdata()
    dones = dones_float(q)
    got = rl.relabel_and_normalize(q, causal_reward_fn, "hopper-medium-replay-v2", seq_len=5)
    expected = rl.normalize_rewards(pt_reference(q, causal_reward_fn, 5), dones, "locomotion", 1000)
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(rl.relabel_and_normalize(q, None, "antmaze-medium-play-v2"), q["rewards"] - 1)


def _tiny_models(name, n, obs=OBS, act=ACT):
    from prefmmt_jax.models import build_model, get_config, init_variables
    from prefmmt_jax.training.reward_model import RewardModel

    config = get_config(name, preset="tiny")
    return [RewardModel(config=config, obs_dim=obs, act_dim=act,
                        params=init_variables(build_model(config, obs, act), jax.random.PRNGKey(10 + i))["params"])
            for i in range(n)]


@pytest.mark.parametrize("name,mr", [("PrefMMT", False), ("MR", True)])
def test_relabel_runs_equals_one_model_at_a_time(name, mr):
    """R models of one config in one vmapped program give each model's own relabel (and the PT loop)."""
    q = make_qdata(seed=6)
    models = _tiny_models(name, 3)
    got = rl.relabel_runs(q, models, seq_len=4, chunk_size=8, mr=mr)
    assert got.shape == (3, len(q["observations"]))
    for i, model in enumerate(models):
        single = rl.relabel_transitions(q, model, chunk_size=8) if mr else rl.relabel(q, model, seq_len=4, chunk_size=8)
        # vmapped matmuls reorder float sums: agree to ~1e-6 of the rewards' scale (~1e2 here)
        np.testing.assert_allclose(got[i], single, rtol=1e-5, atol=1e-6 * np.abs(single).max())
    assert not np.allclose(got[0], got[1])                    # different params, different rewards
    if not mr:
        expected = pt_reference(q, lambda o, a, t, m: np.asarray(models[2].rewards(o, a, t, m)), seq_len=4)
        np.testing.assert_allclose(got[2], expected, rtol=1e-4, atol=1e-5)
    normed = rl.relabel_and_normalize_runs(q, models, "hopper-medium-replay-v2", seq_len=4, chunk_size=8, mr=mr)
    for i, model in enumerate(models):
        np.testing.assert_allclose(normed[i], rl.relabel_and_normalize(q, model, "hopper-medium-replay-v2",
                                                                       seq_len=4, chunk_size=8, mr=mr),
                                   rtol=1e-5, atol=1e-5)


def test_relabel_runs_rejects_mixed_models():
    a = _tiny_models("PrefMMT", 1)[0]
    b = _tiny_models("PT", 1)[0]
    with pytest.raises(PrefMMTInputError, match="differs in config"):
        rl.relabel_runs(make_qdata(), [a, b], seq_len=4)
    with pytest.raises(PrefMMTInputError, match="no reward models"):
        rl.relabel_runs(make_qdata(), [], seq_len=4)


def test_chunk_halves_until_the_program_fits_and_the_rewards_do_not_change(monkeypatch):
    """A program over the memory budget is recompiled at half the chunk until it fits; the
    relabel over smaller chunks gives the same rewards (the PrefMMT program at 5 x 4096 windows
    of T = 100 needs ~35 GiB, more than an H100 has free beside a run's other buffers)."""
    q = make_qdata(seed=7)
    models = _tiny_models("PrefMMT", 2)
    args = (rl._reward_model_apply(models[0].config, OBS, ACT),
            jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[m.params for m in models]),
            jnp.asarray(q["observations"]), jnp.asarray(q["actions"]),
            jnp.zeros(len(q["observations"]), jnp.int32), jnp.int32(0))
    static = dict(seq_len=4, label_mode="last", use_diff=False)
    devices = jax.devices()[:1]
    need = {c: rl._program_bytes(rl._device_chunk_runs.lower(*args, chunk_size=c, **static).compile())
            for c in (16, 8, 4)}
    assert need[16] > need[8] > need[4]                        # the measure grows with the chunk
    chunk, _ = rl.planned_chunk(rl._device_chunk_runs, args, static, 16, devices, budget=need[16])
    assert chunk == 16                                         # fits: kept
    chunk, _ = rl.planned_chunk(rl._device_chunk_runs, args, static, 16, devices, budget=need[8])
    assert chunk == 8
    chunk, _ = rl.planned_chunk(rl._device_chunk_runs, args, static, 16, devices, budget=need[4] - 1)
    assert chunk == 2                                          # 4 is one byte over: one more halving
    chunk, _ = rl.planned_chunk(rl._device_chunk_runs, args, static, 16, devices, budget=1)
    assert chunk == 1                                          # nothing fits: a chunk of one window

    whole = rl.relabel_runs(q, models, seq_len=4, chunk_size=16)
    monkeypatch.setattr(rl, "free_memory_bytes", lambda devices: int(need[4] / rl.RELABEL_MEMORY_SHARE))
    rl._CHUNK_PLANS.clear()
    seen = []
    real = rl.planned_chunk
    monkeypatch.setattr(rl, "planned_chunk", lambda *a, **k: seen.append(real(*a, **k)[0]) or real(*a, **k))
    small = rl.relabel_runs(q, models, seq_len=4, chunk_size=16)
    single = rl.relabel(q, models[1], seq_len=4, chunk_size=16)
    assert seen[0] == 4 and seen[1] <= 8                       # both device paths planned below 16
    np.testing.assert_allclose(small, whole, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(single, whole[1], rtol=1e-5, atol=1e-6 * np.abs(whole).max())


def test_free_memory_is_known_on_this_host():
    free = rl.free_memory_bytes(jax.devices())
    if jax.devices()[0].platform == "cpu" and sys.platform == "linux":
        assert 0 < free <= os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    else:
        assert free is None or free > 0
