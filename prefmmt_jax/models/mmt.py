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

PrefIntra (`n_inter_layer == 0`) has no `inter_modal` parameters and pools the intra outputs;
PrefInter (`n_intra_layer == 0`) has no `intra_state` / `intra_action` parameters and feeds the
embedded sequences straight into the inter-modal encoder.
"""
from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import flax.linen as nn

from prefmmt_jax.models.config import MMTConfig
from prefmmt_jax.models.layers import (CausalTransformer, FeedForward, MultiHeadAttention, causal_allowed,
                                       per_step_head, prepared_inputs, timestep_embedding)


class CrossModalLayer(nn.Module):
    """One inter-modal layer: causal cross-attention both ways (each with its own Q/K/V/out
    projections), then LN + feed-forward per stream, all pre-LN with residuals."""

    config: Any

    @nn.compact
    def __call__(self, states, actions, allowed, train: bool):
        cfg, dtype = self.config, self.config.compute_dtype

        def ln(name):
            return nn.LayerNorm(epsilon=cfg.layer_norm_eps, dtype=dtype, name=name)

        def cross(name):
            return MultiHeadAttention(cfg.embed_dim, cfg.n_head, cfg.attn_dropout, cfg.resid_dropout, dtype,
                                      name=name)

        states_in, actions_in = ln("ln_state")(states), ln("ln_action")(actions)
        # A -> S: state queries attend to action keys/values; S -> A: the reverse.
        z_state, w_state = cross("cross_state_queries")(states_in, actions_in, allowed, train)
        z_action, w_action = cross("cross_action_queries")(actions_in, states_in, allowed, train)
        states = states + z_state
        actions = actions + z_action
        states = states + FeedForward(cfg.embed_dim, cfg.mlp_ratio, cfg.resid_dropout, dtype,
                                      name="mlp_state")(ln("ln_mlp_state")(states), train)
        actions = actions + FeedForward(cfg.embed_dim, cfg.mlp_ratio, cfg.resid_dropout, dtype,
                                        name="mlp_action")(ln("ln_mlp_action")(actions), train)
        return states, actions, w_state, w_action


class InterModalEncoder(nn.Module):
    """`n_layer` cross-modal layers plus a final LayerNorm per stream."""

    config: Any
    n_layer: int

    @nn.compact
    def __call__(self, states, actions, allowed, train: bool):
        cfg = self.config
        state_weights, action_weights = [], []
        for layer in range(self.n_layer):
            states, actions, w_s, w_a = CrossModalLayer(cfg, name=f"layer_{layer}")(states, actions, allowed,
                                                                                     train)
            state_weights.append(w_s)
            action_weights.append(w_a)
        states = nn.LayerNorm(epsilon=cfg.layer_norm_eps, dtype=cfg.compute_dtype, name="ln_final_state")(states)
        actions = nn.LayerNorm(epsilon=cfg.layer_norm_eps, dtype=cfg.compute_dtype,
                               name="ln_final_action")(actions)
        return states, actions, jnp.stack(state_weights), jnp.stack(action_weights)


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

        def embed(x, modality):
            x = nn.Dense(cfg.embed_dim, dtype=dtype, name=f"{modality}_embedding")(x) + time
            x = nn.LayerNorm(epsilon=cfg.layer_norm_eps, dtype=dtype, name=f"{modality}_input_ln")(x)
            return nn.Dropout(cfg.embd_dropout)(x, deterministic=not train)

        states, acts = embed(observations, "state"), embed(actions, "action")
        attention = {}
        if cfg.use_intra_encoder:
            states, attention["intra_state"] = CausalTransformer(cfg, cfg.n_intra_layer, name="intra_state")(
                states, allowed, train)
            acts, attention["intra_action"] = CausalTransformer(cfg, cfg.n_intra_layer, name="intra_action")(
                acts, allowed, train)
        if cfg.use_inter_encoder:
            states, acts, attention["inter_state"], attention["inter_action"] = InterModalEncoder(
                cfg, cfg.n_inter_layer, name="inter_modal")(states, acts, allowed, train)
        pooled = 0.5 * (states + acts)  # elementwise mean pooling of the two time-aligned streams
        rewards = jnp.where(mask > 0, per_step_head(pooled, cfg.head_hidden, dtype), 0.0)
        return rewards, {"score_terms": rewards, "attention": attention}
