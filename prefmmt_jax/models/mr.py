"""MR: Markovian reward MLP on concat(s_t, a_t) (PT `JaxPref/MR.py`, `model.py`).

Hidden layers Dense(256) -> ReLU -> Dense(256) -> ReLU with flax's default init, last layer
Dense(1) with variance_scaling(1e-2, fan_in, uniform) and zero bias (PT's non-orthogonal branch).
Timesteps are ignored. The score reduction defaults to "mean" (PT code); the paper defines a sum
(set `score_reduction="sum"` for that). Rewards and score_terms are 0 at padded steps.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from prefmmt_jax.models.config import MRConfig
from prefmmt_jax.models.layers import prepared_inputs


class MarkovianReward(nn.Module):
    config: MRConfig
    obs_dim: int
    act_dim: int

    @nn.compact
    def __call__(self, observations, actions, timesteps, mask, train: bool = False):
        cfg, dtype = self.config, self.config.compute_dtype
        observations, actions = prepared_inputs(self, observations, actions, timesteps, mask)
        x = jnp.concatenate([observations, actions], axis=-1)
        for layer, width in enumerate(cfg.hidden_dims):
            x = nn.relu(nn.Dense(width, dtype=dtype, name=f"hidden_{layer}")(x))
        small_init = jax.nn.initializers.variance_scaling(cfg.final_init_scale, "fan_in", "uniform")
        x = nn.Dense(1, dtype=dtype, kernel_init=small_init, bias_init=nn.initializers.zeros, name="out")(x)
        rewards = jnp.where(mask > 0, x[..., 0].astype(jnp.float32), 0.0)
        return rewards, {"score_terms": rewards, "attention": {}}
