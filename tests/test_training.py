"""Reward training: BT loss, scores, PT's schedule, one compilation, resume == uninterrupted, learning."""
import dataclasses
import json
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.models import MODEL_NAMES, get_config
from prefmmt_jax.training import checkpoint as ckpt
from prefmmt_jax.training import trainer
from prefmmt_jax.training.config import (RewardTrainConfig, canonical_model_name, default_hparams,
                                         default_train_config, lr_multiplier)
from prefmmt_jax.training.losses import bt_accuracy, bt_loss, segment_score
from prefmmt_jax.training.reward_model import RewardModel, load_reward_model


def flag_task(n, steps, seed, margin=0.5):
    """Pairs labelled by a NON-Markovian rule: a flag f = ±1 is shown only in the FIRST observation;
    the segment's return is f * sum_t a_t, so the sign of every later action's contribution depends
    on a state seen earlier. A per-step (s_t, a_t) model cannot know f for t > 1. Pairs whose returns
    differ by less than `margin` are left out (no near-ties)."""
    rng = np.random.default_rng(seed)

    def segments(m):
        obs = np.zeros((m, steps, 2), np.float32)
        obs[..., 1] = rng.normal(size=(m, steps))
        flag = rng.choice([-1.0, 1.0], size=m)
        obs[:, 0, 0] = flag
        act = rng.uniform(-1, 1, size=(m, steps, 1)).astype(np.float32)
        return obs, act, flag * act[..., 0].sum(1)

    o1, a1, r1 = segments(3 * n)
    o2, a2, r2 = segments(3 * n)
    keep = np.flatnonzero(np.abs(r1 - r2) > margin)[:n]
    assert keep.size == n
    labels = np.stack([r1 > r2, r1 <= r2], 1).astype(np.float32)[keep]
    ts = np.tile(np.arange(1, steps + 1, dtype=np.int32), (n, 1))
    return dict(observations=o1[keep], actions=a1[keep], observations_2=o2[keep], actions_2=a2[keep],
                timestep_1=ts, timestep_2=ts.copy(), labels=labels)


def random_pairs(n, steps, obs_dim=3, act_dim=2, seed=0):
    rng = np.random.default_rng(seed)
    ts = np.tile(np.arange(1, steps + 1, dtype=np.int32), (n, 1))
    labels = np.eye(2, dtype=np.float32)[rng.integers(0, 2, n)]
    labels[: max(1, n // 5)] = 0.5  # some ties
    return dict(observations=rng.normal(size=(n, steps, obs_dim)).astype(np.float32),
                actions=rng.uniform(-1, 1, size=(n, steps, act_dim)).astype(np.float32),
                observations_2=rng.normal(size=(n, steps, obs_dim)).astype(np.float32),
                actions_2=rng.uniform(-1, 1, size=(n, steps, act_dim)).astype(np.float32),
                timestep_1=ts, timestep_2=ts.copy(), labels=labels)


def leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


# --------------------------------------------------------------------------- losses

def test_bt_loss_hand_computed_including_tie_and_huge_scores():
    s1 = jnp.array([1.0, 2.0, 1e4, 1e4, -1e4])
    s2 = jnp.array([0.0, 0.0, -1e4, -1e4, 1e4])
    labels = jnp.array([[1.0, 0.0], [0.5, 0.5], [1.0, 0.0], [0.0, 1.0], [0.5, 0.5]])
    expected = [math.log1p(math.exp(-1.0)),                                     # -log sigmoid(1)
                0.5 * (math.log1p(math.exp(-2.0)) + math.log1p(math.exp(2.0))),  # tie at diff 2
                0.0, 2e4, 1e4]                                                   # stable at ±1e4
    for i, want in enumerate(expected):
        got = float(bt_loss(s1[i:i + 1], s2[i:i + 1], labels[i:i + 1]))
        assert got == pytest.approx(want, rel=1e-5, abs=1e-6), i
    assert float(bt_loss(s1, s2, labels)) == pytest.approx(np.mean(expected), rel=1e-5)
    # weights drop pairs from the mean
    w = jnp.array([1.0, 1.0, 0.0, 0.0, 0.0])
    assert float(bt_loss(s1, s2, labels, w)) == pytest.approx(np.mean(expected[:2]), rel=1e-5)
    grads = jax.grad(lambda a: bt_loss(a, s2, labels))(s1)
    assert np.all(np.isfinite(np.asarray(grads)))


def test_bt_accuracy_counts_ties_separately():
    s1 = jnp.array([1.0, 0.0, 3.0, 0.0])
    s2 = jnp.array([0.0, 1.0, 4.0, 0.0])
    labels = jnp.array([[1.0, 0.0], [1.0, 0.0], [0.5, 0.5], [0.0, 1.0]])
    acc = bt_accuracy(s1, s2, labels)
    # pair 0 right, pair 1 wrong, pair 2 tie (excluded), pair 3: equal scores -> segment 1 -> wrong
    assert float(acc["n_decisive"]) == 3 and float(acc["n_ties"]) == 1
    assert float(acc["n_correct"]) == 1
    assert float(acc["accuracy"]) == pytest.approx(1 / 3)


def test_segment_score_reductions_with_mask():
    values = jnp.array([[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0], [1.0, 1.0, 1.0, 1.0]])
    mask = jnp.array([[0.0, 1.0, 1.0, 0.0], [1.0, 1.0, 1.0, 1.0], [0.0, 0.0, 0.0, 0.0]])
    np.testing.assert_allclose(segment_score(values, mask, "sum"), [5.0, 26.0, 0.0])
    np.testing.assert_allclose(segment_score(values, mask, "mean"), [2.5, 6.5, 0.0])
    np.testing.assert_allclose(segment_score(values, mask, "last"), [3.0, 8.0, 0.0])
    np.testing.assert_allclose(segment_score(values, None, "mean"), [2.5, 6.5, 1.0])
    np.testing.assert_allclose(segment_score(values[..., None], mask, "sum"), [5.0, 26.0, 0.0])
    with pytest.raises(ValueError, match="unknown score reduction"):
        segment_score(values, mask, "max")


# --------------------------------------------------------------------------- config and schedule

@pytest.mark.parametrize("num_query,interval", [(100, 1), (500, 2), (1000, 4), (512, 3)])
def test_schedule_matches_pt_arithmetic(num_query, interval):
    cfg = default_train_config("PrefMMT", batch_size=256, n_epochs=10000, num_query=num_query)
    total = 10000 * interval
    warmup = int(0.1 * total)
    assert cfg.pt_interval == interval and cfg.total_steps == total
    hp = default_hparams("PrefMMT")
    lr = lambda step: float(hp.lr * lr_multiplier(step, cfg, hp))
    assert lr(0) == pytest.approx(1e-4, rel=1e-6)
    assert lr(warmup) == pytest.approx(1e-3, rel=1e-6)
    assert lr(total) == pytest.approx(1e-4, rel=1e-5)
    assert lr(total + 50) == pytest.approx(1e-4, rel=1e-5)
    pt = optax.warmup_cosine_decay_schedule(init_value=1e-4, peak_value=1e-3, warmup_steps=warmup,
                                            decay_steps=total, end_value=1e-4)
    for step in [0, 1, warmup // 2, warmup - 1, warmup, warmup + 1, total // 2, total - 1, total]:
        assert lr(step) == pytest.approx(float(pt(step)), rel=2e-5), step


def test_per_model_defaults_and_names():
    assert canonical_model_name("PrefTransformer") == "PT" and canonical_model_name("NMR") == "PrefLSTM"
    with pytest.raises(PrefMMTInputError, match="model_type"):
        canonical_model_name("GPT")
    for name in ("PT", "PrefMMT", "PrefIntra", "PrefInter"):
        cfg, hp = default_train_config(name), default_hparams(name)
        assert (cfg.optimizer, cfg.schedule, hp.lr, hp.weight_decay) == ("adamw", "warmup_cosine", 1e-4, 1e-4)
    assert (default_train_config("MR").optimizer, default_hparams("MR").lr) == ("adam", 3e-4)
    assert (default_train_config("PrefLSTM").schedule, default_hparams("PrefLSTM").lr) == ("constant", 1e-3)
    cfg = default_train_config("MR")
    assert float(lr_multiplier(123, cfg, default_hparams("MR"))) == 1.0
    with pytest.raises(PrefMMTInputError, match="batch_size"):
        RewardTrainConfig(batch_size=0)
    assert RewardTrainConfig.from_dict(cfg.to_dict()) == cfg


# --------------------------------------------------------------------------- the jitted loop

MR_CFG = get_config("MR", "tiny")


def _mr_setup(n=10, batch=4, epochs=6, **kw):
    cfg = default_train_config("MR", batch_size=batch, n_epochs=epochs, query_len=5, num_query=n, eval_every=2, **kw)
    return cfg, random_pairs(n, 5)


def test_train_epoch_compiles_once_and_counts_steps():
    cfg, pairs = _mr_setup()
    pairs = trainer.prepare_pairs(pairs)
    state = trainer.init_state_jit(MR_CFG, cfg, default_hparams("MR"), 3, 2, trainer.as_raw_key(0))
    before = dict(trainer.TRACE_COUNTS)
    keys = []
    for _ in range(3):
        keys.append(np.asarray(state.key))
        state, metrics = trainer.train_epoch(state, pairs)
    assert trainer.TRACE_COUNTS["train_epoch"] - before["train_epoch"] == 1
    assert int(state.step) == 3 * 3 and int(state.epoch) == 3  # ceil(10/4) = 3 minibatches per epoch
    assert len({k.tobytes() for k in keys}) == 3  # a fresh key every epoch
    for n_epochs in (1, 2, 5):
        state, _ = trainer.train_epochs(state, pairs, jnp.int32(n_epochs))
    assert trainer.TRACE_COUNTS["train_epochs"] - before["train_epochs"] == 1
    assert int(state.epoch) == 11


def test_epoch_visits_every_pair_once_with_partial_batch():
    # lr = 0 leaves params fixed; MR has no dropout, so the epoch's mean train loss must equal the
    # held-out loss on the same pairs: every pair counted exactly once, padding slots weight 0.
    # (default_hparams refuses lr 0, so the hparams are built directly for this probe.)
    cfg, pairs = _mr_setup(n=10, batch=4)
    pairs = trainer.prepare_pairs(pairs)
    frozen = dataclasses.replace(default_hparams("MR"), lr=0.0)
    state = trainer.init_state_jit(MR_CFG, cfg, frozen, 3, 2, trainer.as_raw_key(1))
    new_state, metrics = trainer.train_epoch(state, pairs)
    assert leaves_equal(new_state.params, state.params)
    held = trainer.evaluate(state, pairs)
    assert float(metrics["loss"]) == pytest.approx(float(held["loss"]), rel=1e-6)
    assert float(metrics["n_pairs"]) == 10 and float(held["n_pairs"]) == 10
    assert float(held["n_ties"]) == 2


def test_lr_used_by_the_optimizer_follows_the_schedule():
    cfg = default_train_config("MR", optimizer="adamw", schedule="warmup_cosine", batch_size=4, n_epochs=10,
                               query_len=5, num_query=10)
    hp = default_hparams("PrefMMT")
    pairs = trainer.prepare_pairs(random_pairs(10, 5))
    state = trainer.init_state_jit(MR_CFG, cfg, hp, 3, 2, trainer.as_raw_key(0))
    state, _ = trainer.train_epoch(state, pairs)
    used = float(state.opt_state.hyperparams["learning_rate"])  # the lr of the last update (step 2)
    assert used == pytest.approx(float(hp.lr * lr_multiplier(2, cfg, hp)), rel=1e-6)
    assert float(state.opt_state.hyperparams["weight_decay"]) == pytest.approx(1e-4)


def test_same_dropout_key_for_both_segments():
    model_cfg = get_config("PrefMMT", "tiny")
    cfg = default_train_config("PrefMMT", batch_size=4, n_epochs=1, query_len=6, num_query=4)
    pairs = trainer.prepare_pairs(random_pairs(4, 6))
    twin = dict(pairs, observations_2=pairs["observations"], actions_2=pairs["actions"])
    state = trainer.init_state_jit(model_cfg, cfg, default_hparams("PrefMMT"), 3, 2, trainer.as_raw_key(0))
    score = jax.jit(lambda p, b, k, train: trainer.pair_scores(p, model_cfg, cfg, 3, 2, b, train=train,
                                                               dropout_key=k), static_argnums=3)
    key = jax.random.PRNGKey(7)
    train_scores = np.asarray(score(state.params, twin, key, True))
    np.testing.assert_array_equal(train_scores[0], train_scores[1])  # identical masks
    eval_scores = np.asarray(score(state.params, twin, key, False))
    assert not np.allclose(train_scores[0], eval_scores[0])            # dropout is on in training
    other = np.asarray(score(state.params, twin, jax.random.PRNGKey(8), True))
    assert not np.allclose(train_scores[0], other[0])


def test_rbg_dropout_masks_are_deterministic_and_keep_the_pair_rule():
    """dropout_prng="rbg": masks come from XLA's RngBitGenerator, the same key gives the same scores,
    both segments of a pair still share a mask, and the masks differ from threefry's."""
    model_cfg = get_config("PrefMMT", "tiny")
    pairs = trainer.prepare_pairs(random_pairs(4, 6))
    twin = dict(pairs, observations_2=pairs["observations"], actions_2=pairs["actions"])
    scores = {}
    for impl in ("threefry", "rbg"):
        cfg = default_train_config("PrefMMT", batch_size=4, n_epochs=1, query_len=6, num_query=4, dropout_prng=impl)
        state = trainer.init_state_jit(model_cfg, cfg, default_hparams("PrefMMT"), 3, 2, trainer.as_raw_key(0))
        score = jax.jit(lambda p, b, k: trainer.pair_scores(p, model_cfg, cfg, 3, 2, b, train=True, dropout_key=k))
        key = jax.random.PRNGKey(7)
        hlo = score.lower(state.params, twin, key).as_text()
        assert ("rng_bit_generator" in hlo) == (impl == "rbg")
        scores[impl] = np.asarray(score(state.params, twin, key))
        np.testing.assert_array_equal(scores[impl], np.asarray(score(state.params, twin, key)))
        np.testing.assert_array_equal(scores[impl][0], scores[impl][1])
        assert not np.allclose(scores[impl][0], np.asarray(score(state.params, twin, jax.random.PRNGKey(8)))[0])
    assert not np.allclose(scores["threefry"], scores["rbg"])
    with pytest.raises(PrefMMTInputError, match="dropout_prng"):
        default_train_config("PrefMMT", dropout_prng="philox")


def test_bad_pairs_rejected_with_field_names():
    pairs = random_pairs(6, 5)
    with pytest.raises(PrefMMTInputError, match="timestep_2"):
        trainer.prepare_pairs({k: v for k, v in pairs.items() if k != "timestep_2"})
    bad = dict(pairs, labels=pairs["labels"][:5])
    with pytest.raises(PrefMMTInputError, match="labels"):
        trainer.prepare_pairs(bad)
    cfg, _ = _mr_setup(n=7)
    with pytest.raises(PrefMMTInputError, match="num_query"):
        trainer.fit(MR_CFG, cfg, default_hparams("MR"), pairs, progress=False)


# --------------------------------------------------------------------------- checkpoints and resume

def test_resume_equals_uninterrupted(tmp_path):
    cfg = default_train_config("MR", optimizer="adamw", schedule="warmup_cosine", batch_size=4, n_epochs=6,
                               query_len=5, num_query=10, eval_every=2, ckpt_every=2)
    hp = default_hparams("PrefMMT", lr=3e-3)
    train, held = random_pairs(10, 5, seed=1), random_pairs(6, 5, seed=2)
    whole = trainer.fit(MR_CFG, cfg, hp, train, held, seed=3, progress=False)
    ckpt_dir = str(tmp_path / "ckpts")
    part = trainer.fit(MR_CFG, cfg, hp, train, held, seed=3, ckpt_dir=ckpt_dir, stop_after=2, progress=False)
    assert int(part.state.epoch) == 2 and os.path.basename(ckpt.latest_checkpoint(ckpt_dir)) == "epoch_00000002"
    # the "killed" process is gone; a new call with the same arguments resumes from epoch 2
    resumed = trainer.fit(MR_CFG, cfg, hp, train, held, seed=3, ckpt_dir=ckpt_dir, progress=False)
    assert int(resumed.state.epoch) == 6 and int(resumed.state.step) == int(whole.state.step) == 18
    assert leaves_equal(resumed.state.params, whole.state.params)
    assert leaves_equal(resumed.state.opt_state, whole.state.opt_state)
    assert leaves_equal(resumed.best_params, whole.best_params)
    assert resumed.history == whole.history and resumed.best_epoch == whole.best_epoch
    assert not leaves_equal(whole.state.params, part.state.params)
    # a resume with another config is refused, naming the field
    other = cfg.replace(batch_size=5)
    with pytest.raises(PrefMMTInputError, match="train_config"):
        trainer.fit(MR_CFG, other, hp, train, held, seed=3, ckpt_dir=ckpt_dir, progress=False)


def test_checkpoint_round_trip_and_latest(tmp_path):
    cfg, pairs = _mr_setup()
    pairs = trainer.prepare_pairs(pairs)
    state = trainer.init_state_jit(MR_CFG, cfg, default_hparams("MR"), 3, 2, trainer.as_raw_key(5))
    assert ckpt.latest_checkpoint(str(tmp_path)) is None
    paths = []
    for _ in range(3):
        state, _ = trainer.train_epoch(state, pairs)
        paths.append(ckpt.save_checkpoint(str(tmp_path), state, history=[{"epoch": int(state.epoch)}],
                                          best_loss=0.5, best_epoch=1, keep=2))
    assert sorted(os.listdir(tmp_path)) == ["epoch_00000002", "epoch_00000003"]  # keep=2 pruned the first
    assert ckpt.latest_checkpoint(str(tmp_path)) == paths[-1]
    restored = ckpt.load_checkpoint(paths[-1])
    assert leaves_equal(restored.state, state) and restored.state.train_cfg == cfg
    assert restored.best_loss == 0.5 and restored.history == [{"epoch": 3}]
    # an incomplete directory (no meta.json) is not a checkpoint
    os.makedirs(tmp_path / "epoch_00000009" / "arrays")
    assert ckpt.latest_checkpoint(str(tmp_path)) == paths[-1]
    with pytest.raises(PrefMMTInputError, match="meta.json"):
        ckpt.load_checkpoint(str(tmp_path / "epoch_00000009"))


def test_reward_model_save_load_matches_apply(tmp_path):
    cfg, pairs = _mr_setup()
    state = trainer.init_state_jit(MR_CFG, cfg, default_hparams("MR"), 3, 2, trainer.as_raw_key(2))
    path = ckpt.save_reward_model(str(tmp_path / "rm"), MR_CFG, state.params, 3, 2, query_len=5)
    model = load_reward_model(path)
    assert isinstance(model, RewardModel) and model.config == MR_CFG
    obs, act = pairs["observations"][:3], pairs["actions"][:3]
    ts = pairs["timestep_1"][:3]
    from prefmmt_jax.models import build_model
    want, _ = build_model(MR_CFG, 3, 2).apply({"params": state.params}, obs, act, ts, np.ones((3, 5)), train=False)
    np.testing.assert_allclose(np.asarray(model.rewards(obs, act, ts, np.ones((3, 5)))), np.asarray(want), rtol=1e-6)
    with pytest.raises(PrefMMTInputError, match="observations"):
        model.rewards(obs[..., :2], act)
    with pytest.raises(PrefMMTInputError, match="no reward model"):
        load_reward_model(str(tmp_path / "nothing"))


def test_checkpoint_of_another_model_layout_is_rejected_by_leaf_path(tmp_path):
    """A checkpoint whose stored tree is not the one this version builds (an older PrefMMT layout had
    `intra_state` / `intra_action`) fails naming the leaf, and the Table 1 cache treats it as stale."""
    from prefmmt_jax.table1.stages import checkpoint_ready
    model_cfg = get_config("PrefMMT", "tiny")
    cfg = default_train_config("PrefMMT", batch_size=4, n_epochs=1, query_len=6, num_query=4)
    state = trainer.init_state_jit(model_cfg, cfg, default_hparams("PrefMMT"), 3, 2, trainer.as_raw_key(0))
    path = ckpt.save_reward_model(str(tmp_path / "rm"), model_cfg, state.params, 3, 2, query_len=6)
    assert ckpt.reward_model_layout_matches(path) and checkpoint_ready(path)
    meta_file = os.path.join(path, "meta.json")
    with open(meta_file) as handle:
        meta = json.load(handle)
    meta["param_paths"] = [p.replace("['intra']", "['intra_state']") for p in meta["param_paths"]]
    with open(meta_file, "w") as handle:
        json.dump(meta, handle)
    assert not ckpt.reward_model_layout_matches(path) and not checkpoint_ready(path)
    with pytest.raises(PrefMMTInputError, match="older model layout") as info:
        load_reward_model(path)
    assert "intra_state" in str(info.value) and "meta.json" in str(info.value)


def test_reward_model_saves_and_loads_through_relative_paths(tmp_path, monkeypatch):
    """The Table 1 runner's results dir is relative by default (`results/`); orbax wants absolute paths."""
    cfg, pairs = _mr_setup()
    state = trainer.init_state_jit(MR_CFG, cfg, default_hparams("MR"), 3, 2, trainer.as_raw_key(2))
    monkeypatch.chdir(tmp_path)
    ckpt.save_reward_model(os.path.join("results", "rm"), MR_CFG, state.params, 3, 2, query_len=5)
    model = load_reward_model(os.path.join("results", "rm"))
    assert leaves_equal(model.params, state.params)
    saved = ckpt.save_checkpoint("ckpts", state, history=[], best_loss=1.0, best_epoch=0)
    assert leaves_equal(ckpt.load_checkpoint(os.path.relpath(saved)).state, state)


def test_fit_many_seeds_matches_single_runs_and_sweeps_lr():
    cfg = default_train_config("MR", batch_size=4, n_epochs=4, query_len=5, num_query=10, eval_every=2)
    train, held = random_pairs(10, 5, seed=1), random_pairs(6, 5, seed=2)
    hp = default_hparams("MR")
    many = trainer.fit_many_seeds(MR_CFG, cfg, hp.replace(lr=np.array([3e-4, 3e-3], np.float32)), train, held,
                                  seeds=[0, 1], progress=False)
    for r, (seed, lr) in enumerate([(0, 3e-4), (1, 3e-3)]):
        single = trainer.fit(MR_CFG, cfg, hp.replace(lr=lr), train, held, seed=seed, progress=False)
        # The output bias is left out: a shared shift of all rewards cancels in score_1 - score_2, so its
        # exact gradient is 0 and Adam turns the rounding noise (~1e-9) into +-lr steps.
        flat_single = jax.tree_util.tree_flatten_with_path(single.state.params)[0]
        flat_many = jax.tree_util.tree_leaves(many.state.params)
        for (path, a), b in zip(flat_single, flat_many):
            if "out" in jax.tree_util.keystr(path) and "bias" in jax.tree_util.keystr(path):
                continue
            np.testing.assert_allclose(np.asarray(a), np.asarray(b)[r], rtol=1e-4, atol=1e-5)
        assert [h["epoch"] for h in many.history[r]] == [h["epoch"] for h in single.history]
        np.testing.assert_allclose([h["eval_loss"] for h in many.history[r]],
                                   [h["eval_loss"] for h in single.history], rtol=1e-4)
    # the two learning rates really gave different runs
    first = jax.tree_util.tree_leaves(many.state.params)[0]
    assert not np.allclose(np.asarray(first[0]), np.asarray(first[1]), atol=1e-4)


def test_fused_fit_keeps_the_same_epoch_and_params_as_the_host_loop():
    """The device-side loop (training, held-out evaluation, best-params keep in one scan, chunks
    padded with empty steps) gives the host loop's history, kept epoch, kept loss and params, with
    an uneven last interval (n_epochs 11, eval every 2) and more evaluations than calls."""
    cfg = default_train_config("MR", batch_size=4, n_epochs=11, query_len=5, num_query=10, eval_every=2)
    train, held = random_pairs(10, 5, seed=1), random_pairs(6, 5, seed=4)
    hp = default_hparams("MR").replace(lr=np.array([1e-3, 3e-3, 1e-2], np.float32))
    fits = {fused: trainer.fit_many_seeds(MR_CFG, cfg, hp, train, held, seeds=[0, 1, 2], progress=False, fused=fused)
            for fused in (False, True)}
    host, dev = fits[False], fits[True]
    assert [h["epoch"] for h in dev.history[0]] == [2, 4, 6, 8, 10, 11]
    assert dev.history == host.history or all(
        np.allclose([h[k] for h in a], [h[k] for h in b], rtol=1e-6)
        for a, b in zip(dev.history, host.history) for k in a[0])
    np.testing.assert_array_equal(dev.best_epoch, host.best_epoch)
    np.testing.assert_allclose(dev.best_loss, host.best_loss, rtol=1e-6)
    # the runs keep different epochs (here the last, the last, the first)
    np.testing.assert_array_equal(dev.best_epoch, [11, 11, 2])
    losses = np.array([[h["eval_loss"] for h in run] for run in dev.history])
    np.testing.assert_array_equal(dev.best_epoch, np.array([2, 4, 6, 8, 10, 11])[losses.argmin(axis=1)])
    for a, b in zip(jax.tree_util.tree_leaves(dev.best_params), jax.tree_util.tree_leaves(host.best_params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    # no held-out pairs: the train loss selects, the same way
    with pytest.warns(trainer.RewardTrainingWarning, match="no held-out pairs"):
        no_held = {fused: trainer.fit_many_seeds(MR_CFG, cfg, hp, train, None, seeds=[0, 1, 2], progress=False,
                                                 fused=fused) for fused in (False, True)}
    np.testing.assert_array_equal(no_held[True].best_epoch, no_held[False].best_epoch)


def test_init_many_compiles_once_per_configuration():
    """A second fit of the same model and settings reuses init_many's program (a new closure a call
    compiled it again: 2.4 s of each warm tiny fit on a CPU); another model gets its own, and the
    reused program gives the same initial state."""
    cfg = default_train_config("MR", batch_size=4, n_epochs=2, query_len=5, num_query=10, eval_every=1)
    hp = default_hparams("MR")
    first = trainer.init_many(MR_CFG, cfg, hp, 3, 2, seeds=[0, 1])
    before = trainer._init_program.cache_info()
    again = trainer.init_many(MR_CFG, cfg, hp, 3, 2, seeds=[0, 1])
    after = trainer._init_program.cache_info()
    assert after.hits == before.hits + 1 and after.misses == before.misses
    for a, b in zip(jax.tree_util.tree_leaves(first.params), jax.tree_util.tree_leaves(again.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    trainer.init_many(MR_CFG, cfg, hp, 4, 2, seeds=[0, 1])          # other dims: another program
    assert trainer._init_program.cache_info().misses == after.misses + 1


# --------------------------------------------------------------------------- learning

def test_models_learn_a_non_markovian_rule():
    """Every registry model trains (tiny preset, T=10); PrefMMT generalises to held-out pairs while
    MR, which sees one (s_t, a_t) at a time, stays near chance."""
    steps, n_train = 10, 384
    train, held = flag_task(n_train, steps, seed=0), flag_task(512, steps, seed=1)
    results, seconds = {}, {}
    for name in MODEL_NAMES:
        cfg = default_train_config(name, batch_size=64, n_epochs=20, query_len=steps, num_query=n_train,
                                   eval_every=10, schedule="constant")
        hp = default_hparams(name, lr=3e-3)
        start = time.time()
        fitted = trainer.fit(get_config(name, "tiny"), cfg, hp, train, held, seed=0, progress=False)
        seconds[name] = time.time() - start
        results[name] = fitted.history[-1]
        if name != "MR":
            assert fitted.history[-1]["train_loss"] < fitted.history[0]["train_loss"] < math.log(2), name
    summary = {n: (round(r["eval_acc"], 3), round(seconds[n], 1)) for n, r in results.items()}
    print("held-out accuracy, seconds:", summary)
    assert results["PrefMMT"]["eval_acc"] >= 0.85, summary
    # MR can use only the first step's term f * a_1 (1 of 10): its best is about 0.6 on this data
    assert results["MR"]["eval_acc"] <= 0.68, summary
    assert results["PrefMMT"]["eval_acc"] - results["MR"]["eval_acc"] >= 0.2, summary
    for name in ("PT", "PrefIntra", "PrefInter"):
        assert results[name]["eval_acc"] >= 0.7, summary
