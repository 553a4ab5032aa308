"""PrefLSTM with the shapes of PT's NMR (`flaxmodels/lstm/lstm.py`, pt_contract.md §10).

concat(s, a) -> [Dense -> ReLU -> Dropout] x (256, 128, 128) -> unidirectional LSTM(128)
-> concat(x, h_t) -> [Dense -> ReLU -> Dropout] x (128, 64, 64) -> Dense(1). Score = sum.
Causal by construction (a forward scan).

Padding (PT ignores the mask; we do not): observation/action rows at padded steps are zeroed, and the
LSTM carry is held (not updated) at padded steps. With left-padded relabel windows the carry at the
first valid step is then the zero initial carry, so a padded window gives exactly the rewards of the
unpadded one; on unpadded training segments this is identical to PT. Rewards are 0 at padded steps.
Timesteps are ignored (as in PT). The carry is kept in float32 under bfloat16 compute.
"""
from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import flax.linen as nn

from prefmmt_jax.models.config import LSTMConfig
from prefmmt_jax.models.layers import prepared_inputs


class _MaskedLSTMStep(nn.Module):
    """One time step: OptimizedLSTMCell, then keep the old carry where the step is padding."""

    features: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, carry, inputs):
        x, valid = inputs
        new_carry, _ = nn.OptimizedLSTMCell(self.features, dtype=self.dtype, name="cell")(carry, x)
        keep = valid[:, None]
        carry = tuple(jnp.where(keep, new.astype(jnp.float32), old) for new, old in zip(new_carry, carry))
        return carry, carry[1]  # carry = (c, h); output h_t


_ScannedLSTM = nn.scan(_MaskedLSTMStep, variable_broadcast="params", split_rngs={"params": False},
                       in_axes=1, out_axes=1)


class LSTMReward(nn.Module):
    config: LSTMConfig
    obs_dim: int
    act_dim: int

    @nn.compact
    def __call__(self, observations, actions, timesteps, mask, train: bool = False):
        cfg, dtype = self.config, self.config.compute_dtype
        observations, actions = prepared_inputs(self, observations, actions, timesteps, mask)
        x = jnp.concatenate([observations, actions], axis=-1)
        for layer, width in enumerate(cfg.embed_dims):
            x = nn.relu(nn.Dense(width, dtype=dtype, name=f"embed_{layer}")(x))
            x = nn.Dropout(cfg.dropout)(x, deterministic=not train)
        batch = x.shape[0]
        zeros = jnp.zeros((batch, cfg.lstm_hidden), jnp.float32)
        _, hidden = _ScannedLSTM(cfg.lstm_hidden, dtype, name="lstm")((zeros, zeros), (x, mask > 0))
        x = jnp.concatenate([x, hidden.astype(x.dtype)], axis=-1)
        for layer, width in enumerate(cfg.head_dims):
            x = nn.relu(nn.Dense(width, dtype=dtype, name=f"head_{layer}")(x))
            x = nn.Dropout(cfg.dropout)(x, deterministic=not train)
        x = nn.Dense(1, dtype=dtype, name="out")(x)
        rewards = jnp.where(mask > 0, x[..., 0].astype(jnp.float32), 0.0)
        return rewards, {"score_terms": rewards, "attention": {}}
