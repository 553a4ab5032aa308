"""Shared transformer pieces: masks, einsum attention that returns its weights, GPT-2 style blocks.

Attention scores and the softmax are always float32 (also under bfloat16 compute).
Masks are boolean `allowed[B, 1, Tq, Tk]`; disallowed scores are replaced (not offset) by a large
negative number, so a masked key gets exactly zero weight whatever its content.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn

from prefmmt_jax.errors import PrefMMTInputError

_MASKED_SCORE = -1e9


def causal_allowed(mask: jax.Array) -> jax.Array:
    """[B,T] validity -> [B,1,T,T] boolean: query t may see key j iff j <= t and key j is valid.

    A query always sees its own position (the diagonal) even when that position is padding, so no row
    is empty: a padded query then attends only to itself and stays causal. Valid queries are unaffected,
    because the step mask is shared by both modalities (a valid query's own step is valid).
    """
    length = mask.shape[-1]
    causal = jnp.tril(jnp.ones((length, length), dtype=bool))
    key_valid = (mask > 0)[:, None, None, :]
    diagonal = jnp.eye(length, dtype=bool)
    return causal & (key_valid | diagonal)


def key_padding_allowed(mask: jax.Array) -> jax.Array:
    """[B,T] validity -> [B,1,1,T]: every query sees every valid key (bidirectional)."""
    return (mask > 0)[:, None, None, :]


def attention_weights(query: jax.Array, key: jax.Array, allowed: jax.Array, scale: float) -> jax.Array:
    """query [B,Tq,H,D], key [B,Tk,H,D] -> softmax weights [B,H,Tq,Tk] in float32."""
    scores = jnp.einsum("bqhd,bkhd->bhqk", query, key, preferred_element_type=jnp.float32) * scale
    scores = jnp.where(allowed, scores, _MASKED_SCORE)
    return jax.nn.softmax(scores, axis=-1)


def apply_attention(weights: jax.Array, value: jax.Array) -> jax.Array:
    """weights [B,H,Tq,Tk], value [B,Tk,H,D] -> [B,Tq,H,D] in value's dtype."""
    return jnp.einsum("bhqk,bkhd->bqhd", weights.astype(value.dtype), value)


class MultiHeadAttention(nn.Module):
    """Scaled dot-product attention, queries from one sequence and keys/values from another
    (the same one for self-attention). Own Q, K, V and output projections. Returns (out, weights)."""

    embed_dim: int
    n_head: int
    attn_dropout: float
    resid_dropout: float
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, queries_in, keys_in, allowed, train: bool):
        head_dim = self.embed_dim // self.n_head

        def project(x, name):
            y = nn.Dense(self.embed_dim, dtype=self.dtype, name=name)(x)
            return y.reshape(y.shape[:-1] + (self.n_head, head_dim))

        query = project(queries_in, "query")
        key = project(keys_in, "key")
        value = project(keys_in, "value")
        weights = attention_weights(query, key, allowed, scale=head_dim ** -0.5)
        dropped = nn.Dropout(self.attn_dropout)(weights, deterministic=not train)
        out = apply_attention(dropped, value)
        out = out.reshape(out.shape[:-2] + (self.embed_dim,))
        out = nn.Dense(self.embed_dim, dtype=self.dtype, name="out")(out)
        out = nn.Dropout(self.resid_dropout)(out, deterministic=not train)
        return out, weights


class FeedForward(nn.Module):
    """GPT-2 MLP with ReLU (PT overrides GPT-2's gelu with relu): Dense(ratio*d) -> ReLU -> Dense(d) -> dropout."""

    embed_dim: int
    mlp_ratio: int
    resid_dropout: float
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, train: bool):
        x = nn.Dense(self.mlp_ratio * self.embed_dim, dtype=self.dtype, name="fc")(x)
        x = nn.relu(x)
        x = nn.Dense(self.embed_dim, dtype=self.dtype, name="proj")(x)
        return nn.Dropout(self.resid_dropout)(x, deterministic=not train)


class SelfAttentionBlock(nn.Module):
    """Pre-LN GPT-2 block: x + Attn(LN(x)); x + MLP(LN(x))."""

    config: Any  # a transformer config (embed_dim, n_head, mlp_ratio, dropouts, layer_norm_eps)

    @nn.compact
    def __call__(self, x, allowed, train: bool):
        cfg, dtype = self.config, self.config.compute_dtype
        h = nn.LayerNorm(epsilon=cfg.layer_norm_eps, dtype=dtype, name="ln_attn")(x)
        attn, weights = MultiHeadAttention(cfg.embed_dim, cfg.n_head, cfg.attn_dropout, cfg.resid_dropout,
                                           dtype, name="attn")(h, h, allowed, train)
        x = x + attn
        h = nn.LayerNorm(epsilon=cfg.layer_norm_eps, dtype=dtype, name="ln_mlp")(x)
        x = x + FeedForward(cfg.embed_dim, cfg.mlp_ratio, cfg.resid_dropout, dtype, name="mlp")(h, train)
        return x, weights


class CausalTransformer(nn.Module):
    """`n_layer` pre-LN self-attention blocks plus a final LayerNorm (GPT-2's ln_f).
    Returns (x, weights [n_layer, B, H, T, T])."""

    config: Any
    n_layer: int

    @nn.compact
    def __call__(self, x, allowed, train: bool):
        cfg = self.config
        all_weights = []
        for layer in range(self.n_layer):
            x, weights = SelfAttentionBlock(cfg, name=f"block_{layer}")(x, allowed, train)
            all_weights.append(weights)
        x = nn.LayerNorm(epsilon=cfg.layer_norm_eps, dtype=cfg.compute_dtype, name="ln_final")(x)
        return x, jnp.stack(all_weights)


def masked_inputs(observations, actions, mask):
    """Zero the observation/action rows at padded steps (jnp.where, so even NaN garbage is removed)."""
    valid = (mask > 0)[..., None]
    return jnp.where(valid, observations, 0.0), jnp.where(valid, actions, 0.0)


def timestep_embedding(config, timesteps):
    """One learned table of max_timestep + 1 rows (row 0 = padding, PT convention). Out-of-range
    timesteps are clipped to [0, max_timestep] (JAX indexing would clamp them silently anyway)."""
    steps = jnp.clip(timesteps.astype(jnp.int32), 0, config.max_timestep)
    return nn.Embed(config.max_timestep + 1, config.embed_dim, dtype=config.compute_dtype,
                    name="timestep_embedding")(steps)


def per_step_head(hidden, hidden_dim: int, dtype, name_prefix: str = "head"):
    """PT's head: Dense(hidden_dim) -> ReLU -> Dense(1); returns float32 [B,T]. Call inside nn.compact."""
    x = nn.Dense(hidden_dim, dtype=dtype, name=f"{name_prefix}_hidden")(hidden)
    x = nn.relu(x)
    x = nn.Dense(1, dtype=dtype, name=f"{name_prefix}_out")(x)
    return x[..., 0].astype(jnp.float32)


def prepared_inputs(module, observations, actions, timesteps, mask):
    """The shared prologue of every reward model: check the call signature's shapes against the
    module's `config.name` / `obs_dim` / `act_dim`, then zero the padded steps. Returns (obs, act)."""
    check_inputs(module.config.name, module.obs_dim, module.act_dim, observations, actions, timesteps, mask)
    return masked_inputs(observations, actions, mask)


def check_inputs(model: str, obs_dim: int, act_dim: int, observations, actions, timesteps, mask) -> None:
    """Static shape checks (at trace time) for the shared call signature."""
    def fail(field, expected, got):
        raise PrefMMTInputError(f"{model}: bad input shape {tuple(got)}", field=field, expected=expected)

    if observations.ndim != 3 or observations.shape[-1] != obs_dim:
        fail("observations", f"[B, T, {obs_dim}]", observations.shape)
    batch, length = observations.shape[:2]
    if actions.shape != (batch, length, act_dim):
        fail("actions", f"[{batch}, {length}, {act_dim}]", actions.shape)
    if timesteps.shape != (batch, length):
        fail("timesteps", f"[{batch}, {length}] int32 (0 = padding, 1..T valid)", timesteps.shape)
    if mask.shape != (batch, length):
        fail("mask", f"[{batch}, {length}] float (1 valid, 0 padding)", mask.shape)
