"""The AntMaze behaviour policy: a low-level goal-reaching ant (SAC on ``GoalReachingAnt``)
steered by the BFS waypoint planner, and the jitted collection loop that runs it on all lanes.
``prefmmt_jax.generate.antmaze`` (presets, dataset build) re-exports every name here."""
from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable, Dict, Optional

import jax
import jax.numpy as jnp

from prefmmt_jax.envs.antmaze import AntMazeConfig, AntMazeEnv, GOAL_THRESHOLD, TORQUE_LIMIT
from prefmmt_jax.envs.base import Env, EnvState, as_float
from prefmmt_jax.envs.maze import MazeArrays
from prefmmt_jax.rl.networks import TanhGaussianPolicy

if TYPE_CHECKING:
    from prefmmt_jax.generate.antmaze import AntMazePreset

POLICY_OBS_SIZE = 29          # ant obs without xy (27) + clipped goal vector (2)
GOAL_CLIP = 5.0


# --------------------------------------------------------------------------------------------
# Low-level goal-reaching policy
# --------------------------------------------------------------------------------------------

def policy_obs(obs: jax.Array, target_xy: jax.Array) -> jax.Array:
    """What the goal reacher sees: ant obs without xy + the target vector clipped to norm 5."""
    vec = target_xy - obs[..., :2]
    norm = jnp.linalg.norm(vec, axis=-1, keepdims=True)
    vec = vec * jnp.minimum(1.0, GOAL_CLIP / jnp.maximum(norm, 1e-6))
    return jnp.concatenate([obs[..., 2:], vec], axis=-1)


class GoalReachingAnt(Env):
    """The AntMaze ant on an open floor with goals in a disk of radius 10 around it (D4RL's
    low-level training task). Reward = progress toward the goal / dt + 1 on reaching it, after
    which a new goal is drawn; episodes end if the torso drops below 0.3 m (flipped)."""

    def __init__(self, physics: Optional[Dict[str, Any]] = None, goal_radius: float = 10.0,
                 episode_length: int = 200):
        self.inner = AntMazeEnv(AntMazeConfig(maze="medium", walls="none", eval_mode=False, **(physics or {})))
        self.goal_radius = float(goal_radius)
        self._episode_length = int(episode_length)

    @property
    def observation_size(self) -> int:
        return POLICY_OBS_SIZE

    @property
    def action_size(self) -> int:
        return 8

    @property
    def episode_length(self) -> int:
        return self._episode_length

    def _disk_goal(self, key, centre):
        angle_key, radius_key = jax.random.split(key)
        theta = 2 * jnp.pi * jax.random.uniform(angle_key)
        radius = self.goal_radius * jax.random.uniform(radius_key)
        return centre + radius * jnp.stack([jnp.cos(theta), jnp.sin(theta)])

    def reset(self, key):
        inner_key, goal_key = jax.random.split(key)
        s = self.inner.reset(inner_key)
        goal = self._disk_goal(goal_key, s.obs[:2])
        info = {**s.info, "goal": goal}
        dist = jnp.linalg.norm(s.obs[:2] - goal)
        metrics = {"goal_distance": dist, "reached": (dist <= GOAL_THRESHOLD).astype(jnp.float32)}
        return s.replace(obs=policy_obs(s.obs, goal), info=info, metrics=metrics)

    def step(self, state, action):
        data0 = state.pipeline_state
        goal = state.info["goal"]
        dist0 = jnp.linalg.norm(data0.qpos[:2] - goal)
        data = self.inner.pipeline_step(data0, TORQUE_LIMIT * jnp.clip(as_float(action), -1, 1))
        dist1 = jnp.linalg.norm(data.qpos[:2] - goal)
        reached = dist1 <= GOAL_THRESHOLD
        rng, goal_key = jax.random.split(state.info["rng"])
        new_goal = jnp.where(reached, self._disk_goal(goal_key, data.qpos[:2]), goal)
        reward = (dist0 - dist1) / self.inner.dt + reached.astype(jnp.float32)
        done = (data.qpos[2] < 0.3).astype(jnp.float32)
        raw_obs = jnp.concatenate([data.qpos[:15], data.qvel[:14]])
        info = {**self.inner.next_info(state.info), "goal": new_goal, "rng": rng}
        metrics = {"goal_distance": dist1, "reached": reached.astype(jnp.float32)}
        return state.replace(pipeline_state=data, obs=policy_obs(raw_obs, new_goal), reward=reward,
                             done=done, metrics=metrics, info=info)


def train_low_level(preset: AntMazePreset, key: jax.Array, out_dir: Optional[str] = None,
                    progress: bool = True):
    """SAC on ``GoalReachingAnt``; returns (actor params, record dict)."""
    from prefmmt_jax.rl import sac as sac_lib

    env = GoalReachingAnt(physics=preset.physics(), episode_length=preset.goal_episode_length)
    checkpoint_every = max(1, preset.sac_chunks // 4)
    state, records, _ = sac_lib.train_sac(env, preset.sac, preset.sac_hparams, key, n_chunks=preset.sac_chunks,
                                          checkpoint_every=checkpoint_every, checkpoint_dir=out_dir,
                                          progress=progress, desc="antmaze goal reacher")
    best = max(records, key=lambda r: r.eval_return)
    params = state.actor_params
    if out_dir is not None and best.path is not None:
        params = sac_lib.load_actor_params(best.path, POLICY_OBS_SIZE, 8, preset.sac.hidden_dims)
    return params, {"eval_return": best.eval_return, "transitions": records[-1].transitions,
                    "checkpoint": best.path}


def make_controller(preset: AntMazePreset, actor_params=None) -> Callable[[Any, jax.Array, jax.Array, jax.Array], jax.Array]:
    """``act(params, obs29, waypoint_xy, key) -> action``: the deterministic goal reacher, or uniform
    random actions for ``controller='random'`` (params ignored)."""
    if preset.controller == "random":
        return lambda params, obs, wp, key: jax.random.uniform(key, (8,), minval=-1.0, maxval=1.0)
    actor = TanhGaussianPolicy(hidden_dims=tuple(preset.sac.hidden_dims), action_dim=8)

    def act(params, obs, wp, key):
        mean, _ = actor.dist_params(params, policy_obs(obs, wp)[None])
        return jnp.tanh(mean[0])

    return act


# --------------------------------------------------------------------------------------------
# Collection
# --------------------------------------------------------------------------------------------

def collection_env(maze: str, kind: str, preset: AntMazePreset) -> AntMazeEnv:
    return AntMazeEnv(AntMazeConfig(
        maze=maze, eval_mode=False, reward_type="sparse",
        start="free_not_goal" if kind == "play" else "free",
        goal_cells="generation" if kind == "play" else "free",
        episode_length=preset.episode_length, **preset.physics()))


def make_collect_fn(env: AntMazeEnv, act: Callable, preset: AntMazePreset):
    """A jitted ``collect(params, states, keys) -> (states, rows)`` of ``chunk_steps`` steps on all lanes.

    Lanes auto-reset (new start and goal) every ``episode_length`` steps; rows hold obs, action,
    commanded goal, qpos/qvel (before the step), next xy and the timeout flag."""
    planner = MazeArrays(env.gen_maze, cell_rule="d4rl")
    limit = preset.episode_length
    noise_std = preset.action_noise

    def lane_step(params, state: EnvState, key):
        wp_key, act_key, noise_key, reset_key = jax.random.split(key, 4)
        # A lane whose episode is over (or the placeholder of `initial_states`) starts a new one here,
        # so the first collect call needs no separately compiled reset.
        fresh = env.reset(reset_key)
        over = state.info["steps"] >= limit
        state = jax.tree_util.tree_map(lambda a, b: jnp.where(over, a, b), fresh, state)
        xy = state.pipeline_state.qpos[:2]
        goal = state.info["goal"]
        waypoint = planner.waypoint(xy, goal, jax.random.uniform(wp_key, (2,), maxval=0.25 * planner.scaling))
        action = act(params, state.obs, waypoint, act_key)
        action = jnp.clip(action + noise_std * jax.random.normal(noise_key, (8,)), -1.0, 1.0)
        nxt = env.step(state, action)
        row = {"observations": state.obs, "actions": action, "infos/goal": goal,
               "infos/qpos": state.pipeline_state.qpos, "infos/qvel": state.pipeline_state.qvel,
               "next_observations": nxt.obs, "timeouts": nxt.info["steps"] >= limit}
        return nxt, row

    def collect(params, states, key):
        def body(carry, step_key):
            lane_keys = jax.random.split(step_key, preset.n_lanes)
            return jax.vmap(lane_step, in_axes=(None, 0, 0))(params, carry, lane_keys)

        return jax.lax.scan(body, states, jax.random.split(key, preset.chunk_steps))

    return jax.jit(collect)


def initial_states(env: AntMazeEnv, n_lanes: int, episode_length: int) -> EnvState:
    """Placeholder lane states (zeros, step counter at the limit): the first collect step resets them."""
    shapes = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    zeros = jax.tree_util.tree_map(lambda x: jnp.zeros((n_lanes,) + x.shape, x.dtype), shapes)
    return zeros.replace(info={**zeros.info, "steps": jnp.full((n_lanes,), episode_length, jnp.int32)})
