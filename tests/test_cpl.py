"""CPL: loss and scores against hand-computed values, learning towards preferred actions,
BC pre-training, vmapped runs equal single runs."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.rl import cpl


def softplus(x):
    return math.log1p(math.exp(x))


def test_cpl_loss_hand_values_with_bias_and_tie():
    s1 = jnp.array([1.0, 0.5, 2.0])
    s2 = jnp.array([0.0, 1.5, 2.0])
    labels = jnp.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]])
    lam = 0.5
    expected = (softplus(-(1.0 - lam * 0.0))           # seg 1 preferred
                + softplus(-(1.5 - lam * 0.5))          # seg 2 preferred
                + 0.5 * softplus(-(2.0 - lam * 2.0)) + 0.5 * softplus(-(2.0 - lam * 2.0))) / 3  # tie
    np.testing.assert_allclose(cpl.cpl_loss(s1, s2, labels, lam), expected, rtol=1e-6)
    # lambda = 1 is the plain (symmetric) logistic loss
    np.testing.assert_allclose(cpl.cpl_loss(s1[:1], s2[:1], labels[:1], 1.0), softplus(-1.0), rtol=1e-6)


def test_segment_scores_alpha_and_discount():
    logp = jnp.array([[-1.0, -2.0, -3.0]])
    np.testing.assert_allclose(cpl.segment_scores(logp, 0.1), [-0.6], rtol=1e-6)
    np.testing.assert_allclose(cpl.segment_scores(logp, 0.1, 0.5), [0.1 * (-1 - 1.0 - 0.75)], rtol=1e-6)


def preference_pairs(n=64, t=8, seed=0):
    """Segments of a 1-D task: 'good' segments act a = 0.5 + noise, 'bad' ones a = -0.5 + noise.
    Pairs put the good segment first or second at random; the label prefers it. A few ties
    (good vs good) are mixed in."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (2, n, t, 1)).astype(np.float32)
    good = (0.5 + 0.1 * rng.standard_normal((n, t, 1))).astype(np.float32)
    bad = (-0.5 + 0.1 * rng.standard_normal((n, t, 1))).astype(np.float32)
    good_first = rng.uniform(size=n) < 0.5
    tie = np.arange(n) % 8 == 0
    a1 = np.where(good_first[:, None, None] | tie[:, None, None], good, bad)
    a2 = np.where(good_first[:, None, None] & ~tie[:, None, None], bad, good)
    labels = np.where(good_first[:, None], [1.0, 0.0], [0.0, 1.0]).astype(np.float32)
    labels[tie] = 0.5
    return {"observations": obs[0], "actions": a1, "observations_2": obs[1], "actions_2": a2,
            "labels": labels}


CFG = cpl.CPLConfig(hidden_dims=(32, 32), dropout=0.1, batch_size=16, warmup_steps=0, max_steps=300)
HP = cpl.CPLHparams.cpl(lr=1e-3)


def test_cpl_moves_policy_towards_preferred_actions():
    """From init (mean action ~0) the deterministic action must end above 0.3 on average
    (preferred actions sit at +0.5, dispreferred ones at -0.5)."""
    pairs = cpl.pair_dataset(preference_pairs())
    eval_obs = jnp.linspace(-1, 1, 11)[:, None]
    actor = cpl.actor_def(CFG, 1)
    means = []
    state, history = cpl.train_cpl(CFG, HP, pairs, jax.random.PRNGKey(0), eval_every=150,
                                   eval_fn=lambda p: means.append(float(jnp.mean(actor.deterministic(p, eval_obs)))) or means[-1],
                                   progress=False)
    start = cpl.init_state(CFG, HP, jax.random.PRNGKey(0), 1, 1)
    before = float(jnp.mean(cpl.policy_fn(start)(eval_obs)))
    after = float(jnp.mean(cpl.policy_fn(state)(eval_obs)))
    assert abs(before) < 0.3 and after > 0.3, (before, after, means)
    assert [s for s, _ in history] == [150, 300]
    # the fitted scores rank the decisive training pairs
    _, metrics = cpl.update_chunk(state, pairs, 1)
    assert float(metrics["accuracy"]) > 0.9


def test_bc_pretraining_then_cpl_and_deterministic_option():
    pairs = cpl.pair_dataset(preference_pairs())
    cfg = cpl.CPLConfig(hidden_dims=(32, 32), dropout=0.0, batch_size=16, warmup_steps=0, bc_steps=50,
                        deterministic_policy=True)
    state, _ = cpl.train_cpl(cfg, HP, pairs, jax.random.PRNGKey(1), n_steps=20, eval_every=0, progress=False)
    assert int(state.step) == 20  # the schedule restarted after the 50 BC steps
    # pure BC on both segments (good and bad alike) keeps the mean action near 0
    bc_only = cpl.init_state(cfg, HP, jax.random.PRNGKey(1), 1, 1)
    bc_only, m = cpl.update_chunk(bc_only, pairs, 50, phase="bc")
    assert abs(float(jnp.mean(cpl.policy_fn(bc_only)(jnp.zeros((4, 1)))))) < 0.25
    with pytest.raises(PrefMMTInputError, match="phase"):
        cpl.update_chunk(bc_only, pairs, 1, phase="pretrain")


def test_vmapped_runs_equal_single_runs():
    pairs = cpl.pair_dataset(preference_pairs())
    keys = jax.random.split(jax.random.PRNGKey(2), 2)
    hps = cpl.CPLHparams(alpha=jnp.array([0.1, 0.2]), contrastive_bias=jnp.array([0.5, 1.0]),
                         lr=jnp.array([1e-3, 1e-3]), bc_coeff=jnp.array([0.0, 1.0]),
                         discount=jnp.array([1.0, 1.0]))
    runs, metrics = cpl.update_runs(cpl.init_runs(keys, hps, CFG, 1, 1), pairs, 5)
    for i in range(2):
        hp_i = jax.tree_util.tree_map(lambda x: x[i], hps)
        single, m = cpl.update_chunk(cpl.init_state(CFG, hp_i, keys[i], 1, 1), pairs, 5)
        for x, y in zip(jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda v: v[i], runs)),
                        jax.tree_util.tree_leaves(single)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-5, rtol=1e-4)
        np.testing.assert_allclose(metrics["loss"][i], m["loss"], rtol=1e-4)


def test_pair_dataset_rejects_bad_batches():
    batch = preference_pairs(n=4)
    with pytest.raises(PrefMMTInputError, match="labels"):
        cpl.pair_dataset({k: v for k, v in batch.items() if k != "labels"})
    with pytest.raises(PrefMMTInputError, match="actions_2"):
        cpl.pair_dataset(dict(batch, actions_2=batch["actions_2"][:, :3]))


def test_defaults_follow_cpl_code_deterministic_actor_and_96_comparisons():
    cfg = cpl.CPLConfig()
    assert cfg.deterministic_policy is True and cfg.batch_size == 96
    # the deterministic score is -||mu(s) - a||^2 at unit scale; the Gaussian option differs
    actor = cpl.actor_def(cfg, 2)
    params = actor.init_params(jax.random.PRNGKey(0), 3)
    obs = jnp.ones((4, 3))
    act = jnp.full((4, 2), 0.5)
    mean, _ = actor.dist_params(params, obs, None)
    det = cpl._log_probs(cfg, actor, params, obs, act, None)
    np.testing.assert_allclose(det, -jnp.sum((mean - act) ** 2, -1), rtol=1e-6)
    gauss = cpl._log_probs(cpl.CPLConfig(deterministic_policy=False), actor, params, obs, act, None)
    assert not np.allclose(det, gauss)
