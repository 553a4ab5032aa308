"""Reward models: shapes, causality, padding, parameter trees, dropout, registry, parameter count."""
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.models import (MODEL_NAMES, build_model, config_from_dict, count_params, dummy_inputs, get_config,
                                init_variables)

OBS, ACT, T = 5, 3, 8
B = 2  # every test uses inputs of shape [B, T, .] so each model compiles once per mode
SEQUENCE_MODELS = ("PrefLSTM", "PT", "PrefMMT", "PrefIntra", "PrefInter")
DROPOUT_MODELS = SEQUENCE_MODELS  # MR has no dropout


def _captures_preference_qkv(module, method):
    return module.name == "preference_attention"


class _Compiled:
    """A tiny model, its variables and jitted eval / train applies (compiled once per test session)."""

    def __init__(self, name, overrides):
        self.model = build_model(get_config(name, "tiny", **overrides), OBS, ACT)
        if set(overrides) == {"dtype"}:  # parameters are float32 whatever the compute dtype: reuse them
            self.variables = _model(name).variables
        else:
            self.variables = jax.jit(self.model.init, static_argnames="train")(
                {"params": jax.random.PRNGKey(0)}, *dummy_inputs(OBS, ACT, B, T), train=False)

        def evaluate(variables, obs, act, timesteps, mask):
            (rewards, aux), state = self.model.apply(variables, obs, act, timesteps, mask, train=False,
                                                     capture_intermediates=_captures_preference_qkv)
            return rewards, aux, state.get("intermediates", {})

        def train(variables, obs, act, timesteps, mask, key):
            return self.model.apply(variables, obs, act, timesteps, mask, train=True, rngs={"dropout": key})[0]

        self.evaluate, self.train = jax.jit(evaluate), jax.jit(train)


@functools.lru_cache(maxsize=None)
def _compiled(name, overrides=()):
    return _Compiled(name, dict(overrides))


def _model(name, **overrides):
    return _compiled(name, tuple(sorted(overrides.items())))


def _batch(seed=0):
    rng = np.random.default_rng(seed)
    obs = jnp.asarray(rng.normal(size=(B, T, OBS)), jnp.float32)
    act = jnp.asarray(rng.uniform(-1, 1, size=(B, T, ACT)), jnp.float32)
    timesteps = jnp.broadcast_to(jnp.arange(1, T + 1, dtype=jnp.int32), (B, T))
    return obs, act, timesteps, jnp.ones((B, T), jnp.float32)


def _rewards(name, obs, act, timesteps, mask, overrides=None, which="rewards"):
    compiled = _model(name, **(overrides or {}))
    rewards, aux, _ = compiled.evaluate(compiled.variables, obs, act, timesteps, mask)
    return np.asarray(rewards if which == "rewards" else aux[which])


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_shapes_and_aux(name):
    compiled = _model(name)
    rewards, aux, _ = compiled.evaluate(compiled.variables, *_batch())
    assert rewards.shape == (B, T) and rewards.dtype == jnp.float32
    assert aux["score_terms"].shape == (B, T)
    assert isinstance(aux["attention"], dict) and (len(aux["attention"]) > 0) == (name not in ("MR", "PrefLSTM"))
    assert np.all(np.isfinite(np.asarray(rewards)))
    heads = compiled.model.config.n_head if hasattr(compiled.model.config, "n_head") else None
    for weights in aux["attention"].values():
        assert weights.shape[1:] in ((B, heads, T, T), (B, heads, 2 * T, 2 * T))
        np.testing.assert_allclose(np.asarray(weights).sum(-1), 1.0, atol=1e-5)
    if name != "PT":  # PT's score_terms is the preference-attention output z
        np.testing.assert_array_equal(np.asarray(aux["score_terms"]), np.asarray(rewards))


@pytest.mark.parametrize("name", ("PrefMMT", "PrefInter", "PT"))
def test_attention_weights_are_normalised_causal_and_give_fig4_series(name):
    """Every map's rows sum to 1, padded keys get 0, causal maps see no future step; PT's preference
    attention is bidirectional. The Fig. 4 series (prefmmt_jax.analysis) come from these maps."""
    from prefmmt_jax.analysis.attention import ATTENTION_SERIES, series_from_aux
    compiled = _model(name)
    obs, act, timesteps, mask = _batch(seed=4)
    mask, timesteps = mask.at[1, :2].set(0.0), timesteps.at[1, :2].set(0)   # row 1 starts with padding
    rewards, aux, _ = compiled.evaluate(compiled.variables, obs, act, timesteps, mask)
    maps = {k: np.asarray(v) for k, v in aux["attention"].items()}
    future = np.triu(np.ones((T, T), bool), k=1)
    for key, w in maps.items():
        np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-5)
        steps = w.shape[-1]
        fut = np.triu(np.ones((steps, steps), bool), k=1)
        assert np.all(w[..., fut] == 0.0), key                               # causal: no future key
        pad = np.repeat(np.asarray(mask[1]) == 0, steps // T)
        assert np.all(w[:, 1][..., ~pad, :][..., pad] == 0.0), key           # valid queries skip padding
    if name == "PT":
        pref = np.asarray(aux["preference_attention"])
        np.testing.assert_allclose(pref.sum(-1), 1.0, atol=1e-5)
        assert np.all(pref[1][:, :2] == 0.0) and np.min(pref[0][future]) > 0   # bidirectional, padding hidden
    for index, valid in ((0, None), (1, np.asarray(mask[1]) > 0)):
        series = series_from_aux(name, rewards, aux, index, valid)
        expected = {s for s, (keys, _) in ATTENTION_SERIES[name].items()
                    if any(k in maps or k in aux for k in keys)}
        assert set(series["attention"]) == expected and len(expected) >= 1
        for w in series["attention"].values():
            assert w.shape == (T,) and np.all(w >= 0) and np.all(np.isfinite(w))
            if valid is not None:
                assert np.all(w[:2] == 0) and np.all(w[2:] > 0)


def test_bad_input_shapes_are_rejected():
    compiled = _model("PrefMMT")
    obs, act, timesteps, mask = _batch()
    with pytest.raises(PrefMMTInputError, match="observations"):
        compiled.model.apply(compiled.variables, obs[..., :-1], act, timesteps, mask)
    with pytest.raises(PrefMMTInputError, match="mask"):
        compiled.model.apply(compiled.variables, obs, act, timesteps, mask[:, :-1])
    with pytest.raises(PrefMMTInputError, match="obs_dim"):
        build_model(get_config("MR"), 0, 3)


@pytest.mark.parametrize("name", SEQUENCE_MODELS)
def test_causality(name):
    obs, act, timesteps, mask = _batch(seed=1)
    t = 3
    base = _rewards(name, obs, act, timesteps, mask)
    after = _rewards(name, obs.at[:, t + 1:].add(3.0), act.at[:, t + 1:].multiply(-1.0), timesteps, mask)
    np.testing.assert_allclose(after[:, :t + 1], base[:, :t + 1], rtol=0, atol=1e-6)
    assert np.max(np.abs(after[:, t + 1:] - base[:, t + 1:])) > 1e-4  # the change is visible later
    # The past matters: the state at step 0 and the action at step 0 each change the reward at t.
    past_obs = _rewards(name, obs.at[:, 0].add(3.0), act, timesteps, mask)
    past_act = _rewards(name, obs, act.at[:, 0].multiply(-1.0), timesteps, mask)
    assert np.min(np.abs(past_obs[:, t] - base[:, t])) > 1e-5
    assert np.min(np.abs(past_act[:, t] - base[:, t])) > 1e-5
    # So does the present: r̂_t reads s_t and a_t (PT: at the state token, which follows a_t).
    now_obs = _rewards(name, obs.at[:, t].add(3.0), act, timesteps, mask)
    now_act = _rewards(name, obs, act.at[:, t].multiply(-1.0), timesteps, mask)
    assert np.min(np.abs(now_obs[:, t] - base[:, t])) > 1e-5
    assert np.min(np.abs(now_act[:, t] - base[:, t])) > 1e-5


def test_pt_weighted_sum_is_bidirectional_but_rewards_are_causal():
    obs, act, timesteps, mask = _batch(seed=2)
    t = 3
    changed = obs.at[:, t + 1:].add(3.0)
    z_before = _rewards("PT", obs, act, timesteps, mask, which="score_terms")
    z_after = _rewards("PT", changed, act, timesteps, mask, which="score_terms")
    v_before = _rewards("PT", obs, act, timesteps, mask)
    v_after = _rewards("PT", changed, act, timesteps, mask)
    np.testing.assert_allclose(v_after[:, :t + 1], v_before[:, :t + 1], rtol=0, atol=1e-6)
    assert np.min(np.abs(z_after[:, :t + 1] - z_before[:, :t + 1])) > 1e-7  # z sees the future


def test_pt_preference_attention_by_hand():
    """z = softmax(q kᵀ) v with q, k, v from one Dense(2p+1), no 1/sqrt(p) scale, padded keys hidden."""
    compiled = _model("PT")
    p = compiled.model.config.pref_attn_embd_dim
    obs, act, timesteps, mask = _batch(seed=3)
    mask, timesteps = mask.at[0, :2].set(0.0), timesteps.at[0, :2].set(0)
    rewards, aux, intermediates = compiled.evaluate(compiled.variables, obs, act, timesteps, mask)
    qkv = np.asarray(intermediates["preference_attention"]["__call__"][0], np.float64)
    q, k, v = qkv[..., :p], qkv[..., p:2 * p], qkv[..., 2 * p]
    valid = np.asarray(mask) > 0
    scores = np.where(valid[:, None, :], np.einsum("bqd,bkd->bqk", q, k), -np.inf)
    weights = np.exp(scores - scores.max(-1, keepdims=True))
    weights /= weights.sum(-1, keepdims=True)
    np.testing.assert_allclose(np.asarray(aux["preference_attention"]), weights, atol=1e-5)
    z = np.einsum("bqk,bk->bq", weights, v)
    np.testing.assert_allclose(np.asarray(aux["weighted_sum"]), np.where(valid, z, 0.0), atol=1e-5)
    np.testing.assert_allclose(np.asarray(rewards), np.where(valid, v, 0.0), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(aux["score_terms"]), np.asarray(aux["weighted_sum"]))


N_PAD = 3


def _pad(obs, act, pad_obs, pad_act, left: bool):
    """The first T - N_PAD steps of (obs, act), padded to length T on the left or on the right."""
    n_valid = T - N_PAD
    pieces = [(pad_obs, pad_act, jnp.zeros((B, N_PAD), jnp.int32), jnp.zeros((B, N_PAD))),
              (obs[:, :n_valid], act[:, :n_valid],
               jnp.broadcast_to(jnp.arange(1, n_valid + 1, dtype=jnp.int32), (B, n_valid)), jnp.ones((B, n_valid)))]
    if not left:
        pieces = pieces[::-1]
    return tuple(jnp.concatenate(parts, axis=1) for parts in zip(*pieces))


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_padding_is_hidden(name):
    """A left-padded window (as relabelling builds it) gives, at its valid steps, the rewards of the
    same steps without left padding (right-padded: causal models never see the right pad), whatever the
    pad rows hold (zeros, large garbage, NaN). Rewards are 0 at padded steps."""
    obs, act, _, _ = _batch(seed=4)
    rng = np.random.default_rng(5)
    garbage_obs = jnp.asarray(100 * rng.normal(size=(B, N_PAD, OBS)), jnp.float32).at[0, 0, 0].set(jnp.nan)
    garbage_act = jnp.asarray(100 * rng.normal(size=(B, N_PAD, ACT)), jnp.float32)
    zeros_obs, zeros_act = jnp.zeros_like(garbage_obs), jnp.zeros_like(garbage_act)
    reference = _rewards(name, *_pad(obs, act, zeros_obs, zeros_act, left=False))[:, :T - N_PAD]
    for fill, (pad_obs, pad_act) in {"zeros": (zeros_obs, zeros_act), "garbage": (garbage_obs, garbage_act)}.items():
        padded = _rewards(name, *_pad(obs, act, pad_obs, pad_act, left=True))
        np.testing.assert_allclose(padded[:, N_PAD:], reference, rtol=1e-5, atol=1e-5, err_msg=fill)
        np.testing.assert_array_equal(padded[:, :N_PAD], 0.0)


@pytest.mark.parametrize("name", ["PrefMMT", "PT", "PrefLSTM"])
def test_padding_test_can_fail_without_the_mask(name):
    """Treating the pad rows as valid (mask all ones) changes the valid rewards: the test above has teeth."""
    obs, act, _, _ = _batch(seed=4)
    rng = np.random.default_rng(6)
    garbage = (jnp.asarray(rng.normal(size=(B, N_PAD, OBS)), jnp.float32),
               jnp.asarray(rng.normal(size=(B, N_PAD, ACT)), jnp.float32))
    reference = _rewards(name, *_pad(obs, act, *garbage, left=False))[:, :T - N_PAD]
    obs_p, act_p, ts_p, _ = _pad(obs, act, *garbage, left=True)
    unmasked = _rewards(name, obs_p, act_p, ts_p, jnp.ones((B, T)))
    assert np.max(np.abs(unmasked[:, N_PAD:] - reference)) > 1e-4


def _param_keys(name, **overrides):
    return set(_model(name, **overrides).variables["params"].keys())


def test_ablations_lack_their_parameters():
    full, intra, inter = _param_keys("PrefMMT"), _param_keys("PrefIntra"), _param_keys("PrefInter")
    assert {"intra", "inter_modal"} <= full
    assert "intra" in intra and not any(k.startswith("inter") for k in intra)
    assert "inter_modal" in inter and not any(k.startswith("intra") for k in inter)
    params = _model("PrefMMT").variables["params"]
    # Per-stream parts carry a leading stream axis of 2 (state, action), one parameter set each: the two
    # intra stacks and the two cross-attention directions have their own projections.
    cross = params["inter_modal"]["layer_0"]["cross"]
    assert set(cross) == {"query", "key", "value", "out"}
    for proj in cross.values():
        assert proj["kernel"].shape == (2, 32, 32)
        assert not np.allclose(proj["kernel"][0], proj["kernel"][1])
    intra_qkv = params["intra"]["block_0"]["attn"]["query"]["kernel"]
    assert intra_qkv.shape == (2, 32, 32) and not np.allclose(intra_qkv[0], intra_qkv[1])
    assert params["state_embedding"]["kernel"].shape == (OBS, 32)
    assert params["action_embedding"]["kernel"].shape == (ACT, 32)
    assert params["timestep_embedding"]["embedding"].shape == (1001, 32)  # one table, shared by both streams


def test_streams_are_not_interchangeable():
    """Swapping the two streams' parameter slices changes the rewards: state and action really go
    through different weights, and the cross-attention reads the other stream."""
    compiled = _model("PrefMMT")
    batch = _batch(seed=9)
    reference = np.asarray(compiled.evaluate(compiled.variables, *batch)[0])
    params = jax.tree_util.tree_map(lambda x: x, compiled.variables["params"])
    params["inter_modal"] = jax.tree_util.tree_map(lambda x: x[::-1], params["inter_modal"])
    swapped = np.asarray(compiled.evaluate({"params": params}, *batch)[0])
    assert np.max(np.abs(swapped - reference)) > 1e-4


def _layer_norm(x, p, eps):
    mean, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
    return (x - mean) / np.sqrt(var + eps) * p["scale"] + p["bias"]


def _dense(x, p):
    return x @ p["kernel"] + p["bias"]


def _stream(tree, m):
    """Stream m's slice of per-stream (nn.vmap-ed) parameters."""
    return jax.tree_util.tree_map(lambda leaf: leaf[m], tree)


@pytest.mark.parametrize("name", ["PT", "PrefMMT"])
def test_input_tokens_by_hand(name):
    """The tokens after the input LayerNorm, against numpy: state and action embeddings, each plus
    the learned timestep embedding, normalised. PT interleaves them as [a_1, s_1, a_2, s_2, ...] (PT's
    token order); PrefMMT stacks them as two streams [2, B, T, d], state first, one LayerNorm each."""
    import flax.linen as nn

    compiled = _model(name)
    obs, act, timesteps, mask = _batch(seed=12)
    timesteps = timesteps.at[1].set(jnp.arange(T, 0, -1, dtype=jnp.int32))  # rows differ in time

    def tokens_in(variables, *batch):
        seen = []

        def record(next_fun, args, kwargs, context):
            if isinstance(context.module, nn.Dropout) and not seen:
                seen.append(args[0])  # the embedding dropout's input: the input LayerNorm's output
            return next_fun(*args, **kwargs)

        with nn.intercept_methods(record):
            compiled.model.apply(variables, *batch, train=False)
        return seen[0]

    got = np.asarray(jax.jit(tokens_in)(compiled.variables, obs, act, timesteps, mask))
    p = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), compiled.variables["params"])
    time = p["timestep_embedding"]["embedding"][np.asarray(timesteps)]
    state_tokens = _dense(np.asarray(obs, np.float64), p["state_embedding"]) + time
    action_tokens = _dense(np.asarray(act, np.float64), p["action_embedding"]) + time
    eps = compiled.model.config.layer_norm_eps
    if name == "PT":
        want = _layer_norm(np.stack([action_tokens, state_tokens], axis=2).reshape(B, 2 * T, -1), p["input_ln"], eps)
    else:
        want = np.stack([_layer_norm(x, _stream(p["input_ln"], m), eps)
                         for m, x in enumerate((state_tokens, action_tokens))])
    np.testing.assert_allclose(got, want, atol=1e-4)


def test_cross_modal_layer_by_hand():
    """One inter-modal layer against numpy: stream 0 (state) queries attend causally to stream 1 (action)
    keys/values with the first slice of each projection, stream 1 to stream 0 with the second; then
    pre-LN ReLU feed-forward per stream. Padded keys are hidden."""
    from prefmmt_jax.models.layers import causal_allowed
    from prefmmt_jax.models.mmt import CrossModalLayer

    cfg = get_config("PrefMMT", "tiny")
    d, heads, eps = cfg.embed_dim, cfg.n_head, cfg.layer_norm_eps
    rng = np.random.default_rng(11)
    streams = jnp.asarray(rng.normal(size=(2, B, T, d)), jnp.float32)
    mask = jnp.ones((B, T)).at[1, :2].set(0.0)
    allowed = causal_allowed(mask)
    layer = CrossModalLayer(cfg)
    variables = layer.init({"params": jax.random.PRNGKey(5)}, streams, allowed, False)
    out, weights = layer.apply(variables, streams, allowed, False)
    p = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), variables["params"])
    x = np.asarray(streams, np.float64)
    ok = np.asarray(allowed)[:, 0]  # [B, Tq, Tk]

    normed = [_layer_norm(x[m], _stream(p["ln"], m), eps) for m in range(2)]
    for m in range(2):  # m: the query stream; keys/values come from the other one
        attn = _stream(p["cross"], m)
        split = lambda y: y.reshape(B, T, heads, d // heads)
        q, k, v = (split(_dense(normed[src], attn[name])) for src, name in
                   ((m, "query"), (1 - m, "key"), (1 - m, "value")))
        scores = np.einsum("bqhd,bkhd->bhqk", q, k) / np.sqrt(d // heads)
        scores = np.where(ok[:, None], scores, -np.inf)
        w = np.exp(scores - scores.max(-1, keepdims=True))
        w /= w.sum(-1, keepdims=True)
        np.testing.assert_allclose(np.asarray(weights[m]), w, atol=1e-5)
        z = _dense(np.einsum("bhqk,bkhd->bqhd", w, v).reshape(B, T, d), attn["out"])
        y = x[m] + z
        mlp = _stream(p["mlp"], m)
        h = _layer_norm(y, _stream(p["ln_mlp"], m), eps)
        y = y + _dense(np.maximum(_dense(h, mlp["fc"]), 0.0), mlp["proj"])
        np.testing.assert_allclose(np.asarray(out[m]), y, atol=1e-4)


def test_pt_weighted_sum_switch_changes_tree_and_output():
    with_pa, without = _param_keys("PT"), _param_keys("PT", use_weighted_sum=False)
    assert "preference_attention" in with_pa and "head_hidden" not in with_pa
    assert "preference_attention" not in without and "head_hidden" in without
    obs, act, timesteps, mask = _batch(seed=6)
    z = _rewards("PT", obs, act, timesteps, mask, which="score_terms")
    v = _rewards("PT", obs, act, timesteps, mask)
    assert np.max(np.abs(z - v)) > 1e-5
    off = {"use_weighted_sum": False}
    plain = _rewards("PT", obs, act, timesteps, mask, overrides=off)
    np.testing.assert_array_equal(plain, _rewards("PT", obs, act, timesteps, mask, overrides=off, which="score_terms"))
    assert "weighted_sum" not in _model("PT", **off).evaluate(_model("PT", **off).variables, *_batch())[1]


@pytest.mark.parametrize("name", DROPOUT_MODELS)
def test_dropout(name):
    compiled = _model(name)
    batch = _batch(seed=7)
    train_a = np.asarray(compiled.train(compiled.variables, *batch, jax.random.PRNGKey(1)))
    train_b = np.asarray(compiled.train(compiled.variables, *batch, jax.random.PRNGKey(2)))
    train_a2 = np.asarray(compiled.train(compiled.variables, *batch, jax.random.PRNGKey(1)))
    eval_a = np.asarray(compiled.evaluate(compiled.variables, *batch)[0])
    eval_b = np.asarray(compiled.evaluate(compiled.variables, *batch)[0])
    assert np.max(np.abs(train_a - train_b)) > 1e-6
    assert np.max(np.abs(train_a - eval_a)) > 1e-6
    np.testing.assert_array_equal(train_a, train_a2)
    np.testing.assert_array_equal(eval_a, eval_b)


def test_init_is_deterministic():
    model = build_model(get_config("MR", "tiny"), OBS, ACT)
    a, b = init_variables(model, jax.random.PRNGKey(3)), init_variables(model, jax.random.PRNGKey(3))
    jax.tree_util.tree_map(np.testing.assert_array_equal, a, b)
    c = init_variables(model, jax.random.PRNGKey(4))
    assert not np.array_equal(a["params"]["hidden_0"]["kernel"], c["params"]["hidden_0"]["kernel"])
    # The compute dtype does not change the parameter tree (float32 parameters).
    f32 = jax.eval_shape(lambda key: init_variables(build_model(get_config("PrefMMT", "tiny"), OBS, ACT), key),
                         jax.random.PRNGKey(0))
    bf16 = jax.eval_shape(lambda key: init_variables(
        build_model(get_config("PrefMMT", "tiny", dtype="bfloat16"), OBS, ACT), key), jax.random.PRNGKey(0))
    assert jax.tree_util.tree_structure(f32) == jax.tree_util.tree_structure(bf16)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree_util.tree_leaves(bf16))


def test_bfloat16_compute_keeps_float32_params():
    compiled = _model("PrefMMT", dtype="bfloat16")
    batch = _batch(seed=8)
    rewards, aux, _ = compiled.evaluate(compiled.variables, *batch)
    assert rewards.dtype == jnp.float32 and aux["attention"]["inter_state"].dtype == jnp.float32
    reference = _rewards("PrefMMT", *batch)
    rewards = np.asarray(rewards)
    assert not np.array_equal(rewards, reference)  # it really computed in bfloat16
    np.testing.assert_allclose(rewards, reference, atol=0.05 * np.abs(reference).max() + 1e-3)


# ---------------------------------------------------------------- registry

def test_unknown_name_lists_valid_names():
    with pytest.raises(PrefMMTInputError) as info:
        get_config("PrefMMTX")
    for name in MODEL_NAMES:
        assert name in str(info.value)
    with pytest.raises(PrefMMTInputError, match="preset"):
        get_config("PT", preset="huge")


@pytest.mark.parametrize("preset", ["paper", "tiny"])
def test_config_round_trip(preset):
    for name in MODEL_NAMES:
        config = get_config(name, preset, dtype="bfloat16")
        text = json.dumps(config.to_dict())
        back = config_from_dict(json.loads(text))
        assert back == config and hash(back) == hash(config) and type(back) is type(config)
        assert json.loads(text)["name"] == name


def test_overrides_and_validation():
    config = get_config("PT", "paper", use_weighted_sum=False, n_layer=3, score_reduction="sum")
    assert (config.use_weighted_sum, config.n_layer, config.score_reduction) == (False, 3, "sum")
    assert get_config("PrefLSTM", embed_dims=[64, 32]).embed_dims == (64, 32)  # lists become tuples
    with pytest.raises(PrefMMTInputError, match="n_layers"):
        get_config("PT", n_layers=2)
    with pytest.raises(PrefMMTInputError, match="n_head"):
        get_config("PrefMMT", embed_dim=30, n_head=4)
    with pytest.raises(PrefMMTInputError, match="n_inter_layer"):
        get_config("PrefIntra", n_inter_layer=2)
    with pytest.raises(PrefMMTInputError, match="n_intra_layer"):
        get_config("PrefInter", n_intra_layer=1)
    with pytest.raises(PrefMMTInputError, match="dtype"):
        get_config("MR", dtype="float16")
    with pytest.raises(PrefMMTInputError, match="score_reduction"):
        get_config("MR", score_reduction="max")
    with pytest.raises(PrefMMTInputError, match="name"):
        config_from_dict({**get_config("MR").to_dict(), "name": "MRX"})
    with pytest.raises(PrefMMTInputError, match="n_layer"):  # a PT field is not an MR field
        config_from_dict({**get_config("MR").to_dict(), "n_layer": 1})
    with pytest.raises(PrefMMTInputError, match="hidden_dims"):
        get_config("MR", hidden_dims=(0, 4))
    with pytest.raises(PrefMMTInputError, match="bogus"):
        config_from_dict({**get_config("MR").to_dict(), "bogus": 1})


def test_paper_defaults_and_static_configs():
    mmt, pt = get_config("PrefMMT"), get_config("PT")
    assert (mmt.embed_dim, mmt.n_head, mmt.n_intra_layer, mmt.n_inter_layer, mmt.score_reduction) == \
        (256, 4, 3, 3, "sum")
    assert (mmt.embd_dropout, mmt.attn_dropout, mmt.resid_dropout, mmt.max_timestep) == (0.1, 0.1, 0.1, 1000)
    assert (pt.n_layer, pt.n_head, pt.embed_dim, pt.use_weighted_sum, pt.score_reduction) == (1, 4, 256, True, "mean")
    assert get_config("MR").score_reduction == "mean" and get_config("PrefLSTM").score_reduction == "sum"
    tiny = get_config("PrefMMT", "tiny")

    @functools.partial(jax.jit, static_argnums=0)
    def depth(config, x):
        return x * config.n_intra_layer

    assert float(depth(tiny, jnp.float32(2.0))) == 2.0  # a config is a valid static argument


def test_paper_prefmmt_parameter_count():
    """prefmmt_model.md §3 estimates 12 blocks x 12 d^2 ~ 9.4M plus ~0.3M embeddings and head. The exact
    count of our layout: 12 pre-LN blocks of 12d^2 + 13d (each cross layer = two blocks' worth), 4 final
    LNs, the two input LNs, Dense embeddings, the 1001 x d timestep table and the 128-unit head."""
    model = build_model(get_config("PrefMMT"), 17, 6)
    shapes = jax.eval_shape(lambda key: init_variables(model, key), jax.random.PRNGKey(0))
    n = count_params(shapes)
    d = 256
    expected = (12 * (12 * d * d + 13 * d) + 4 * 2 * d + 2 * 2 * d + (17 + 1) * d + (6 + 1) * d + 1001 * d
                + (d * 128 + 128) + (128 + 1))
    assert n == expected == 9_775_873
    assert 9.4e6 <= n <= 10.0e6
    pt = count_params(jax.eval_shape(lambda key: init_variables(build_model(get_config("PT"), 17, 6), key),
                                     jax.random.PRNGKey(0)))
    assert 1.0e6 < pt < 1.3e6  # one GPT block (0.79M) + timestep table (0.26M) + preference attention
