"""PrefMMT (paper "Methodology"), and its ablations PrefIntra / PrefInter, as one module.

    x^S = LN(f_e^S(s) + E_t),  x^A = LN(f_e^A(a) + E_t)          (one shared timestep table E)
    s̄ = f_intra^S(x^S),  ā = f_intra^A(x^A)                        (causal self-attention stacks)
    per inter layer l:  s ← s + CCA(Q = W_q^S LN(s), K,V = W_{k,v}^A LN(a));  s ← s + FF(LN(s))
                        a ← a + CCA(Q = W_q^A LN(a), K,V = W_{k,v}^S LN(s));  a ← a + FF(LN(a))
    r̂_t = head(½ (ż^S_t + ż^A_t)),  head = Dense(128) → ReLU → Dense(1)

Both directions of a layer read the same layer input (simultaneous update). Causal cross mask:
query step t sees key steps <= t of the other modality; padded keys are hidden.
Choices where the paper is silent (prefmmt_model.md §3): pre-LN GPT-2 blocks with ReLU MLP 4·d and
dropout 0.1, an input LayerNorm + embedding dropout per stream (DT/PT preprocessing), a final LayerNorm
after each stack (GPT-2's ln_f), PT's per-step head after the elementwise mean pooling.

Layout (for speed): after the two input embeddings, the streams travel as one array [2, B, T, d]
(index 0 = state, 1 = action). Every per-stream part (layer norms, intra stacks, cross-attention
directions, feed-forwards) is `nn.vmap`ped over that stream axis with its own parameters per stream
(leading axis 2 in the parameter tree), so each matmul runs once for both streams instead of twice.
Cross-attention reads its keys/values from the stream axis reversed: state queries over action keys
and action queries over state keys, each direction with its own Q/K/V/out projections.

PrefIntra (`n_inter_layer == 0`) has no `inter_modal` parameters and pools the intra outputs;
PrefInter (`n_intra_layer == 0`) has no `intra` parameters and feeds the embedded sequences straight
into the inter-modal encoder.
"""
from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import flax.linen as nn

from prefmmt_jax.models.config import MMTConfig
from prefmmt_jax.models.layers import (CausalTransformer, FeedForward, MultiHeadAttention, causal_allowed,
                                       per_step_head, prepared_inputs, timestep_embedding)

STREAMS = ("state", "action")  # order of the leading stream axis


def per_stream(module_cls, in_axes):
    """`module_cls` with one set of parameters per stream, applied to a leading stream axis of size 2
    as one batched computation (fresh dropout masks per stream)."""
    return nn.vmap(module_cls, variable_axes={"params": 0}, split_rngs={"params": True, "dropout": True},
                   in_axes=in_axes, out_axes=0, axis_size=len(STREAMS))


StreamLayerNorm = per_stream(nn.LayerNorm, 0)
StreamCausalTransformer = per_stream(CausalTransformer, (0, None, None))          # (x, allowed, train)
StreamAttention = per_stream(MultiHeadAttention, (0, 0, None, None))              # (q_in, kv_in, allowed, train)
StreamFeedForward = per_stream(FeedForward, (0, None))                            # (x, train)


class CrossModalLayer(nn.Module):
    """One inter-modal layer over streams [2,B,T,d]: causal cross-attention both ways (each direction
    with its own Q/K/V/out projections), then LN + feed-forward per stream, all pre-LN with residuals.
    Returns (streams, weights [2,B,H,T,T]: state queries over action keys, then the reverse)."""

    config: Any

    @nn.compact
    def __call__(self, streams, allowed, train: bool):
        cfg, dtype = self.config, self.config.compute_dtype
        normed = StreamLayerNorm(epsilon=cfg.layer_norm_eps, dtype=dtype, name="ln")(streams)
        # keys/values from the other stream: reversing the stream axis pairs S queries with A keys
        z, weights = StreamAttention(cfg.embed_dim, cfg.n_head, cfg.attn_dropout, cfg.resid_dropout, dtype,
                                     name="cross")(normed, normed[::-1], allowed, train)
        streams = streams + z
        h = StreamLayerNorm(epsilon=cfg.layer_norm_eps, dtype=dtype, name="ln_mlp")(streams)
        streams = streams + StreamFeedForward(cfg.embed_dim, cfg.mlp_ratio, cfg.resid_dropout, dtype,
                                              name="mlp")(h, train)
        return streams, weights


class InterModalEncoder(nn.Module):
    """`n_layer` cross-modal layers plus a final LayerNorm per stream. Weights: [L,2,B,H,T,T]."""

    config: Any
    n_layer: int

    @nn.compact
    def __call__(self, streams, allowed, train: bool):
        cfg = self.config
        weights = []
        for layer in range(self.n_layer):
            streams, w = CrossModalLayer(cfg, name=f"layer_{layer}")(streams, allowed, train)
            weights.append(w)
        streams = StreamLayerNorm(epsilon=cfg.layer_norm_eps, dtype=cfg.compute_dtype, name="ln_final")(streams)
        return streams, jnp.stack(weights)


class MultimodalRewardTransformer(nn.Module):
    """PrefMMT / PrefIntra / PrefInter. Shared call signature, see `prefmmt_jax.models`.

    aux["attention"]: "intra_state", "intra_action" (self-attention, [L_intra,B,H,T,T]) where present;
    "inter_state" (state queries over action keys) and "inter_action" ([L_inter,B,H,T,T]) where present.
    aux["score_terms"] = rewards. Rewards are 0 at padded steps.
    """

    config: MMTConfig
    obs_dim: int
    act_dim: int

    @nn.compact
    def __call__(self, observations, actions, timesteps, mask, train: bool = False):
        cfg, dtype = self.config, self.config.compute_dtype
        observations, actions = prepared_inputs(self, observations, actions, timesteps, mask)
        allowed = causal_allowed(mask)
        time = timestep_embedding(cfg, timesteps)
        streams = jnp.stack([nn.Dense(cfg.embed_dim, dtype=dtype, name="state_embedding")(observations) + time,
                             nn.Dense(cfg.embed_dim, dtype=dtype, name="action_embedding")(actions) + time])
        streams = StreamLayerNorm(epsilon=cfg.layer_norm_eps, dtype=dtype, name="input_ln")(streams)
        streams = nn.Dropout(cfg.embd_dropout)(streams, deterministic=not train)

        attention = {}
        if cfg.use_intra_encoder:
            streams, weights = StreamCausalTransformer(cfg, cfg.n_intra_layer, name="intra")(streams, allowed, train)
            attention["intra_state"], attention["intra_action"] = weights[0], weights[1]
        if cfg.use_inter_encoder:
            streams, weights = InterModalEncoder(cfg, cfg.n_inter_layer, name="inter_modal")(streams, allowed, train)
            attention["inter_state"], attention["inter_action"] = weights[:, 0], weights[:, 1]
        pooled = jnp.mean(streams, axis=0)  # elementwise mean pooling of the two time-aligned streams
        rewards = jnp.where(mask > 0, per_step_head(pooled, cfg.head_hidden, dtype), 0.0)
        return rewards, {"score_terms": rewards, "attention": attention}
