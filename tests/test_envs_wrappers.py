"""Wrappers on a tiny pure-JAX env: their shapes under vmap; AutoReset's lane select (MJX's Warp
backend) equals its cond."""
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from prefmmt_jax.envs import AutoReset, EpisodeLimit, VmapWrapper
from prefmmt_jax.envs.base import Env, EnvState


@struct.dataclass
class Physics:
    """Stands in for ``mjx.Data``: ``impl`` as MJX spells it, and a lane select like ``Data.where``."""

    position: jax.Array
    impl: Any = struct.field(pytree_node=False, default="jax")

    def where(self, done, other):
        Physics.where_calls += 1
        return self.replace(position=jnp.where(done, other.position, self.position))


Physics.where_calls = 0


class Drift(Env):
    """x starts in U(0, 1) and moves by the action; the episode terminates once x > 2."""

    def __init__(self, impl: str):
        self.impl = impl

    @property
    def observation_size(self):
        return 1

    @property
    def action_size(self):
        return 1

    @property
    def episode_length(self):
        return 1000

    def reset(self, key):
        start_key, carry = jax.random.split(key)
        physics = Physics(position=jax.random.uniform(start_key, (1,)), impl=self.impl)
        zero = jnp.zeros((), jnp.float32)
        return EnvState(pipeline_state=physics, obs=physics.position, reward=zero, done=zero, truncated=zero,
                        info={"steps": jnp.zeros((), jnp.int32), "rng": carry})

    def step(self, state, action):
        physics = state.pipeline_state.replace(position=state.pipeline_state.position + action)
        done = (physics.position[0] > 2.0).astype(jnp.float32)
        _, carry = jax.random.split(state.info["rng"])
        info = {"steps": state.info["steps"] + 1, "rng": carry}
        return state.replace(pipeline_state=physics, obs=physics.position, reward=physics.position[0], done=done,
                             info=info)


def test_vmap_wrapper_shapes():
    env = VmapWrapper(AutoReset(EpisodeLimit(Drift("jax"), 5)), batch_size=4)
    s = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    assert s.obs.shape == (4, 1) and s.reward.shape == s.done.shape == s.truncated.shape == (4,)
    assert s.info["steps"].shape == (4,) and s.info["final_obs"].shape == (4, 1)
    assert s.pipeline_state.position.shape == (4, 1)
    s1 = jax.eval_shape(env.step, s, jax.ShapeDtypeStruct((4, 1), jnp.float32))
    assert s1.obs.shape == (4, 1) and s1.reward.shape == (4,) and s1.info["final_obs"].shape == (4, 1)
    assert env.observation_size == 1 and env.action_size == 1 and env.episode_length == 5
    # without batch_size: vmapped over the keys it is given
    batched_keys = VmapWrapper(Drift("jax")).reset
    assert jax.eval_shape(batched_keys, jax.random.split(jax.random.PRNGKey(0), 3)).obs.shape == (3, 1)


def test_warp_lane_select_equals_the_cond():
    """MJX's Warp backend cannot run in a cond branch under vmap, so AutoReset selects lanes with
    ``Data.where`` there. Terminations (x > 2) and time limits (5 steps) both reset lanes."""
    actions = jax.random.uniform(jax.random.PRNGKey(1), (12, 6, 1), minval=0.0, maxval=0.8)

    def rollout(impl):
        env = VmapWrapper(AutoReset(EpisodeLimit(Drift(impl), 5)), batch_size=6)
        state = env.reset(jax.random.PRNGKey(0))
        states = []
        for action in actions:
            state = jax.jit(env.step)(state, action)
            states.append(state)
        return jax.tree.map(lambda *xs: np.stack(xs), *states)

    Physics.where_calls = 0
    by_cond = rollout("jax")
    assert Physics.where_calls == 0
    by_select = rollout("warp")
    assert Physics.where_calls > 0
    assert by_cond.done.any() and by_cond.truncated.any()   # both kinds of episode end happened
    for name in ("obs", "done", "truncated", "reward"):
        np.testing.assert_array_equal(getattr(by_select, name), getattr(by_cond, name), err_msg=name)
    for name in ("steps", "final_obs"):
        np.testing.assert_array_equal(by_select.info[name], by_cond.info[name], err_msg=name)
    np.testing.assert_array_equal(by_select.pipeline_state.position, by_cond.pipeline_state.position)
    # a lane that ended starts afresh: its step count goes back to 0 and final_obs keeps the end state
    ended = by_cond.done.astype(bool) | by_cond.truncated.astype(bool)
    assert (by_cond.info["steps"][ended] == 0).all()
