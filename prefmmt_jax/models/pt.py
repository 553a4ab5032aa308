"""Preference Transformer (Kim et al. 2023) as in PT's `TransRewardModel` (pt_contract.md §9).

Tokens [a_1, s_1, a_2, s_2, ...] (2T), each = Dense(obs or act) + timestep embedding (no positional
embedding); input LayerNorm (eps 1e-5) + embedding dropout; `n_layer` causal pre-LN GPT-2 blocks with
ReLU MLP; final LayerNorm; read at the state tokens (s_t has seen a_<=t, s_<=t).

`use_weighted_sum=True` (default here; PT's README leaves it False): preference attention.
One Dense(2·p + 1) gives q [B,T,p], k [B,T,p], v [B,T,1]; a single head, bidirectional (only padded
keys hidden), scores q·kᵀ NOT scaled by sqrt(p) (PT scales by sqrt(value dim) = 1), no dropout;
z = softmax(q kᵀ) v.
  rewards             = v   (r̂_t: causal, what relabelling reads)
  aux["weighted_sum"] = z   (not causal: the last layer is bidirectional)
  aux["score_terms"]  = z   (training reduces it with score_reduction="mean", PT's train_type)
  aux["preference_attention"] = the softmax weights [B,T,T]
`use_weighted_sum=False`: per-step head Dense(128) -> ReLU -> Dense(1); score_terms = rewards.
aux["attention"]["gpt"]: GPT self-attention weights [n_layer, B, H, 2T, 2T].
"""
from __future__ import annotations

import jax.numpy as jnp
import flax.linen as nn

from prefmmt_jax.models.config import PTConfig
from prefmmt_jax.models.layers import (CausalTransformer, attention_weights, causal_allowed, key_padding_allowed,
                                       per_step_head, prepared_inputs, timestep_embedding)


class PreferenceTransformer(nn.Module):
    config: PTConfig
    obs_dim: int
    act_dim: int

    @nn.compact
    def __call__(self, observations, actions, timesteps, mask, train: bool = False):
        cfg, dtype = self.config, self.config.compute_dtype
        observations, actions = prepared_inputs(self, observations, actions, timesteps, mask)
        batch, length = mask.shape
        time = timestep_embedding(cfg, timesteps)
        embd_state = nn.Dense(cfg.embed_dim, dtype=dtype, name="state_embedding")(observations) + time
        embd_action = nn.Dense(cfg.embed_dim, dtype=dtype, name="action_embedding")(actions) + time
        # Interleave to [a_1, s_1, a_2, s_2, ...]; the step mask is duplicated per token.
        tokens = jnp.stack([embd_action, embd_state], axis=2).reshape(batch, 2 * length, cfg.embed_dim)
        token_mask = jnp.repeat(mask, 2, axis=1)
        tokens = nn.LayerNorm(epsilon=cfg.layer_norm_eps, dtype=dtype, name="input_ln")(tokens)
        tokens = nn.Dropout(cfg.embd_dropout)(tokens, deterministic=not train)
        hidden, gpt_weights = CausalTransformer(cfg, cfg.n_layer, name="gpt")(tokens, causal_allowed(token_mask),
                                                                              train)
        state_hidden = hidden.reshape(batch, length, 2, cfg.embed_dim)[:, :, 1]
        valid = mask > 0
        aux = {"attention": {"gpt": gpt_weights}}

        if cfg.use_weighted_sum:
            p = cfg.pref_attn_embd_dim
            qkv = nn.Dense(2 * p + 1, dtype=dtype, name="preference_attention")(state_hidden)
            query, key, value = qkv[..., :p], qkv[..., p:2 * p], qkv[..., 2 * p:]
            weights = attention_weights(query[:, :, None, :], key[:, :, None, :], key_padding_allowed(mask),
                                        scale=1.0)[:, 0]  # [B,T,T], one head
            value = value[..., 0].astype(jnp.float32)
            weighted_sum = jnp.einsum("bqk,bk->bq", weights, value)
            rewards = jnp.where(valid, value, 0.0)
            weighted_sum = jnp.where(valid, weighted_sum, 0.0)
            aux.update(score_terms=weighted_sum, weighted_sum=weighted_sum, preference_attention=weights)
        else:
            rewards = jnp.where(valid, per_step_head(state_hidden, cfg.head_hidden, dtype), 0.0)
            aux["score_terms"] = rewards
        return rewards, aux
