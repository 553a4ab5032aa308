"""A trained reward model, ready to apply: config + params + dims, loaded without pickle.

    model = load_reward_model(run_dir)          # or a reward-model dir, or a training checkpoint
    rewards = model.rewards(obs[B,T,O], act[B,T,A], timesteps[B,T], mask[B,T])   # [B,T], train=False

`rewards` is jitted once per input shape and deterministic (no dropout). It follows the models'
contract: timesteps 0 = padding, 1..T valid; mask 1 valid / 0 pad; left-padded relabel windows are
fine; rewards[:, -1] is the newest transition's reward (PT's label_mode='last').
"""
from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any

import jax
import jax.numpy as jnp

from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.training import checkpoint as ckpt
from prefmmt_jax.training import model_api

BEST_MODEL_DIR = "best_reward_model"
FINAL_MODEL_DIR = "final_reward_model"
CHECKPOINTS_DIR = "checkpoints"


@functools.lru_cache(maxsize=32)
def _rewards_fn(model_cfg, obs_dim: int, act_dim: int):
    module = model_api.build_module(model_cfg, obs_dim, act_dim)

    def rewards(params, observations, actions, timesteps, mask):
        out, _ = module.apply({"params": params}, observations, actions, timesteps, mask, train=False,
                              rngs={"dropout": jax.random.PRNGKey(0)})
        return jnp.reshape(out, timesteps.shape).astype(jnp.float32)

    def rewards_and_aux(params, observations, actions, timesteps, mask):
        out, aux = module.apply({"params": params}, observations, actions, timesteps, mask, train=False,
                                rngs={"dropout": jax.random.PRNGKey(0)})
        return jnp.reshape(out, timesteps.shape).astype(jnp.float32), aux

    return jax.jit(rewards), jax.jit(rewards_and_aux)


@dataclasses.dataclass(frozen=True)
class RewardModel:
    config: Any
    params: Any
    obs_dim: int
    act_dim: int

    @property
    def name(self) -> str:
        return model_api.model_name(self.config)

    def _check(self, observations, actions, timesteps, mask):
        observations = jnp.asarray(observations, jnp.float32)
        actions = jnp.asarray(actions, jnp.float32)
        if observations.ndim != 3 or observations.shape[-1] != self.obs_dim:
            raise PrefMMTInputError(f"observations have shape {observations.shape}", field="observations",
                                    expected=f"[B, T, {self.obs_dim}]")
        if actions.shape != observations.shape[:2] + (self.act_dim,):
            raise PrefMMTInputError(f"actions have shape {actions.shape}", field="actions",
                                    expected=f"{observations.shape[:2] + (self.act_dim,)}")
        batch_steps = observations.shape[:2]
        if timesteps is None:
            timesteps = jnp.broadcast_to(jnp.arange(1, batch_steps[1] + 1, dtype=jnp.int32), batch_steps)
        if mask is None:
            mask = (jnp.asarray(timesteps) > 0).astype(jnp.float32)
        timesteps = jnp.asarray(timesteps, jnp.int32)
        mask = jnp.asarray(mask, jnp.float32)
        for field, value in (("timesteps", timesteps), ("mask", mask)):
            if value.shape != batch_steps:
                raise PrefMMTInputError(f"{field} have shape {value.shape}", field=field, expected=str(batch_steps))
        return observations, actions, timesteps, mask

    def rewards(self, observations, actions, timesteps=None, mask=None) -> jax.Array:
        """Per-step rewards [B,T] (deterministic). timesteps default 1..T, mask default timesteps > 0."""
        fn, _ = _rewards_fn(self.config, self.obs_dim, self.act_dim)
        return fn(self.params, *self._check(observations, actions, timesteps, mask))

    def rewards_and_aux(self, observations, actions, timesteps=None, mask=None):
        """(rewards [B,T], aux) — aux holds the model's attention maps etc."""
        _, fn = _rewards_fn(self.config, self.obs_dim, self.act_dim)
        return fn(self.params, *self._check(observations, actions, timesteps, mask))

    def save(self, path: str, *, query_len: int = 25, info: dict | None = None) -> str:
        return ckpt.save_reward_model(path, self.config, self.params, self.obs_dim, self.act_dim,
                                      query_len=query_len, info=info)


def _resolve(path: str) -> str:
    """A reward-model dir, a training checkpoint, a checkpoints folder or a run dir -> one checkpoint."""
    path = os.fspath(path)
    if os.path.isfile(os.path.join(path, ckpt.META_FILE)):
        return path
    for sub in (BEST_MODEL_DIR, FINAL_MODEL_DIR):
        if os.path.isfile(os.path.join(path, sub, ckpt.META_FILE)):
            return os.path.join(path, sub)
    for folder in (os.path.join(path, CHECKPOINTS_DIR), path):
        latest = ckpt.latest_checkpoint(folder)
        if latest is not None:
            return latest
    raise PrefMMTInputError("no reward model found", file=path, field="path",
                            expected=f"a run dir with {BEST_MODEL_DIR}/, a reward-model dir or a training checkpoint")


def load_reward_model(path: str) -> RewardModel:
    """Load a `RewardModel` from arrays + JSON (never pickle). A run dir gives its best model."""
    model_cfg, params, obs_dim, act_dim, _ = ckpt.read_reward_model(_resolve(path))
    return RewardModel(config=model_cfg, params=params, obs_dim=obs_dim, act_dim=act_dim)
