"""Wrappers: time limit, auto-reset, vmap. All pure and jit/vmap-able.

Usual stacking (per-env logic inside, batching outside)::

    env = VmapWrapper(AutoReset(EpisodeLimit(base_env)), batch_size=4096)

After an ``AutoReset`` step that ended an episode:
  * ``state.reward``, ``state.done``, ``state.truncated`` and ``state.metrics`` describe the
    transition that just ended the episode;
  * ``state.obs`` / ``state.pipeline_state`` / ``info["steps"]`` are the fresh episode's;
  * ``info["final_obs"]`` is the true next observation of the transition (the last obs of the
    finished episode). It equals ``state.obs`` on steps that did not end an episode, so a data
    collector can always store ``next_obs = info["final_obs"]``.
"""
from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp

from prefmmt_jax.envs.base import Env, EnvState, Wrapper
from prefmmt_jax.errors import PrefMMTInputError


class EpisodeLimit(Wrapper):
    """Sets ``truncated = 1`` once ``info["steps"]`` reaches ``episode_length``.

    Truncation is reported independently of termination (as gymnasium's ``TimeLimit`` and D4RL's
    ``timeouts`` do): a fall on the last step gives done = truncated = 1.
    """

    def __init__(self, env: Env, episode_length: Optional[int] = None):
        super().__init__(env)
        limit = env.episode_length if episode_length is None else int(episode_length)
        if limit < 1:
            raise PrefMMTInputError(f"episode_length must be >= 1, got {limit}", field="episode_length")
        self._limit = limit

    @property
    def episode_length(self) -> int:
        return self._limit

    def reset(self, key: jax.Array) -> EnvState:
        state = self.env.reset(key)
        return state.replace(truncated=jnp.zeros_like(state.truncated))

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        nxt = self.env.step(state, action)
        truncated = (nxt.info["steps"] >= self._limit).astype(nxt.truncated.dtype)
        return nxt.replace(truncated=truncated)


class AutoReset(Wrapper):
    """On ``done | truncated`` start a fresh episode from ``info["rng"]``; keep ``info["final_obs"]``.

    The reset key is the one carried in the state, so an auto-reset run is as deterministic as the
    key given to ``reset``. Under ``vmap`` both branches are computed (``lax.cond`` becomes a select).
    """

    def reset(self, key: jax.Array) -> EnvState:
        state = self.env.reset(key)
        return state.replace(info={**state.info, "final_obs": state.obs})

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        inner_info = {k: v for k, v in state.info.items() if k != "final_obs"}
        nxt = self.env.step(state.replace(info=inner_info), action)
        finished = jnp.logical_or(nxt.done > 0, nxt.truncated > 0)

        if _is_warp(nxt.pipeline_state):
            # MJX's Warp backend batches its physics with custom_vmap, which cannot run inside a
            # cond branch under vmap; it selects lanes with Data.where (its contact buffers are shared
            # by all lanes). Under vmap the cond computes both branches anyway, so the cost is the same.
            new = self.env.reset(nxt.info["rng"])
            pipeline_state = nxt.pipeline_state.where(finished, new.pipeline_state)
            obs, info = jax.tree.map(lambda fresh, kept: jnp.where(finished, fresh, kept),
                                     (new.obs, new.info), (nxt.obs, nxt.info))
        else:
            def fresh(_):
                new = self.env.reset(nxt.info["rng"])
                return new.pipeline_state, new.obs, new.info

            def keep(_):
                return nxt.pipeline_state, nxt.obs, nxt.info

            pipeline_state, obs, info = jax.lax.cond(finished, fresh, keep, None)
        return nxt.replace(pipeline_state=pipeline_state, obs=obs,
                           info={**info, "final_obs": nxt.obs})


def _is_warp(pipeline_state) -> bool:
    """True for MJX physics state of the Warp backend (``mjx.Data.impl``)."""
    impl = getattr(pipeline_state, "impl", None)
    return getattr(impl, "value", impl) == "warp"


class VmapWrapper(Wrapper):
    """Batches an env: ``reset(key)`` splits ``key`` into ``batch_size`` keys (or takes a batch of
    keys when ``batch_size`` is None); ``step`` maps over the leading axis of state and action."""

    def __init__(self, env: Env, batch_size: Optional[int] = None):
        super().__init__(env)
        if batch_size is not None and batch_size < 1:
            raise PrefMMTInputError(f"batch_size must be >= 1, got {batch_size}", field="batch_size")
        self.batch_size = batch_size

    def reset(self, key: jax.Array) -> EnvState:
        keys = jax.random.split(key, self.batch_size) if self.batch_size is not None else key
        return jax.vmap(self.env.reset)(keys)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        return jax.vmap(self.env.step)(state, action)


def wrap_env(env: Env, episode_length: Optional[int] = None, auto_reset: bool = False,
             batch_size: Optional[int] = None, vmap: bool = False) -> Env:
    """EpisodeLimit, then optionally AutoReset, then optionally VmapWrapper (vmap or batch_size)."""
    env = EpisodeLimit(env, episode_length)
    if auto_reset:
        env = AutoReset(env)
    if vmap or batch_size is not None:
        env = VmapWrapper(env, batch_size=batch_size)
    return env
