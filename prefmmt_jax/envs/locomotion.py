"""Hopper and Walker2d in MJX with gym v3 semantics (the envs D4RL recorded its datasets in).

What is the same as gym's mujoco-py ``Hopper-v3`` / ``Walker2d-v3``:
  * frame_skip 4 on a 0.002 s RK4 timestep (dt = 0.008 s);
  * obs = concat(qpos[1:], clip(qvel, -10, 10)) (hopper 11, walker2d 17);
  * reward = (x_after - x_before) / dt + healthy_reward - 1e-3 * ||a||^2, where -- as in v3 and
    unlike gymnasium v5 -- the healthy bonus of 1 is paid on every step while
    ``terminate_when_unhealthy`` is on, including the step that terminates;
  * termination when unhealthy: hopper needs state_vector[2:] in (-100, 100), z > 0.7,
    |angle| < 0.2; walker2d needs 0.8 < z < 2.0 and -1 < angle < 1 (strict inequalities);
  * reset: qpos0 + U(-5e-3, 5e-3) on qpos, U(-5e-3, 5e-3) on qvel; 1000-step episodes.

Differences from what D4RL recorded (documented, not fixable here):
  * Models: gymnasium's ``hopper.xml`` and ``walker2d.xml`` (NOT ``walker2d_v5.xml``) are gym's v3
    models rewritten without ``coordinate="global"`` (which MuJoCo >= 2.x no longer parses); same
    bodies, joints, gears, frictions (walker2d keeps v3's 0.9 right / 1.9 left foot friction),
    RK4 and timestep. The numeric rewrite (e.g. 0.19999999999999996) is float-exact up to ~1e-16.
  * Simulator: MJX (float32, its own collision and Newton solver code) instead of MuJoCo 1.50 via
    mujoco-py, so trajectories diverge from D4RL's over long horizons: returns in our envs are not
    D4RL's returns -- use ``reference_scores`` with ``source="ours"`` for like-for-like scores.
  * Actions are clipped to [-1, 1] before use and before the control cost (D4RL's
    ``NormalizedBoxEnv`` clipped them; gym computed the cost on the raw action).
"""
from __future__ import annotations

import dataclasses
import os
from typing import Optional, Tuple

import jax
import jax.numpy as jnp

from prefmmt_jax.envs.base import EnvState, MjxEnv, MjxSolverConfig, as_float, load_mj_model
from prefmmt_jax.errors import PrefMMTInputError


def gymnasium_asset(name: str) -> str:
    """Path of an MJCF shipped with gymnasium (``gymnasium/envs/mujoco/assets/<name>``)."""
    import importlib.util

    # Locate the file without importing gymnasium.envs.mujoco: that imports its renderer (glfw),
    # which headless GPU images lack.
    spec = importlib.util.find_spec("gymnasium")
    if spec is None or not spec.submodule_search_locations:
        raise PrefMMTInputError("gymnasium is not installed", field="xml_file", expected="gymnasium[mujoco] >= 1.0")
    root = list(spec.submodule_search_locations)[0]
    path = os.path.join(root, "envs", "mujoco", "assets", name)
    if not os.path.exists(path):
        raise PrefMMTInputError("gymnasium does not ship this model", file=path,
                                expected="gymnasium[mujoco] >= 1.0")
    return path


@dataclasses.dataclass(frozen=True)
class LocomotionConfig:
    """Static description of a gym-v3 locomotion task (hashable; part of the compiled program)."""

    name: str
    xml_file: str
    n_frames: int = 4
    forward_reward_weight: float = 1.0
    ctrl_cost_weight: float = 1e-3
    healthy_reward: float = 1.0
    terminate_when_unhealthy: bool = True
    healthy_state_range: Optional[Tuple[float, float]] = None   # on state_vector()[2:]
    healthy_z_range: Tuple[float, float] = (0.7, float("inf"))
    healthy_angle_range: Tuple[float, float] = (-0.2, 0.2)
    reset_noise_scale: float = 5e-3
    episode_length: int = 1000
    solver: MjxSolverConfig = MjxSolverConfig()

    def replace(self, **changes) -> "LocomotionConfig":
        return dataclasses.replace(self, **changes)


HOPPER = LocomotionConfig(
    name="hopper", xml_file="hopper.xml", healthy_state_range=(-100.0, 100.0),
    healthy_z_range=(0.7, float("inf")), healthy_angle_range=(-0.2, 0.2))

WALKER2D = LocomotionConfig(
    name="walker2d", xml_file="walker2d.xml", healthy_state_range=None,
    healthy_z_range=(0.8, 2.0), healthy_angle_range=(-1.0, 1.0))

CONFIGS = {"hopper": HOPPER, "walker2d": WALKER2D}


class LocomotionEnv(MjxEnv):
    """A planar gym-v3 locomotion task in MJX (hopper or walker2d)."""

    def __init__(self, config: LocomotionConfig):
        self.config = config
        super().__init__(load_mj_model(gymnasium_asset(config.xml_file)), n_frames=config.n_frames,
                         solver=config.solver, floor_geom="floor")

    # -- sizes ------------------------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return self.nq - 1 + self.nv

    @property
    def episode_length(self) -> int:
        return self.config.episode_length

    # -- task pieces (pure functions of arrays) ---------------------------------------------
    def observe(self, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
        return jnp.concatenate([qpos[1:], jnp.clip(qvel, -10.0, 10.0)])

    def is_healthy(self, qpos: jax.Array, qvel: jax.Array) -> jax.Array:
        cfg = self.config
        z, angle = qpos[1], qpos[2]
        ok = (cfg.healthy_z_range[0] < z) & (z < cfg.healthy_z_range[1])
        ok &= (cfg.healthy_angle_range[0] < angle) & (angle < cfg.healthy_angle_range[1])
        if cfg.healthy_state_range is not None:
            state = jnp.concatenate([qpos, qvel])[2:]
            lo, hi = cfg.healthy_state_range
            ok &= jnp.all((lo < state) & (state < hi))
        return ok

    # -- API ---------------------------------------------------------------------------------
    def reset(self, key: jax.Array) -> EnvState:
        key_qpos, key_qvel, key_carry = jax.random.split(key, 3)
        s = self.config.reset_noise_scale
        qpos = self.init_qpos + jax.random.uniform(key_qpos, (self.nq,), minval=-s, maxval=s)
        qvel = jax.random.uniform(key_qvel, (self.nv,), minval=-s, maxval=s)
        return self.reset_to(qpos, qvel, key_carry)

    def reset_to(self, qpos: jax.Array, qvel: jax.Array, key: jax.Array) -> EnvState:
        """A state at exactly (qpos, qvel) (parity tests, scripted starts); ``key`` is carried."""
        data = self.pipeline_init(as_float(qpos), as_float(qvel))
        zero = jnp.zeros((), jnp.float32)
        metrics = {"x_position": data.qpos[0], "x_velocity": zero, "reward_forward": zero,
                   "reward_ctrl": zero, "reward_survive": zero}
        return EnvState(pipeline_state=data, obs=self.observe(data.qpos, data.qvel), reward=zero,
                        done=zero, truncated=zero, metrics=metrics, info=self.new_info(key))

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        cfg = self.config
        action = jnp.clip(as_float(action), -1.0, 1.0)
        before = state.pipeline_state
        data = self.pipeline_step(before, action)
        x_velocity = (data.qpos[0] - before.qpos[0]) / self.dt
        healthy = self.is_healthy(data.qpos, data.qvel)
        forward = cfg.forward_reward_weight * x_velocity
        ctrl_cost = cfg.ctrl_cost_weight * jnp.sum(jnp.square(action))
        if cfg.terminate_when_unhealthy:
            survive = jnp.asarray(cfg.healthy_reward, jnp.float32)   # v3: paid even when falling
            done = 1.0 - healthy.astype(jnp.float32)
        else:
            survive = cfg.healthy_reward * healthy.astype(jnp.float32)
            done = jnp.zeros((), jnp.float32)
        reward = forward + survive - ctrl_cost
        metrics = {"x_position": data.qpos[0], "x_velocity": x_velocity, "reward_forward": forward,
                   "reward_ctrl": -ctrl_cost, "reward_survive": survive}
        return state.replace(pipeline_state=data, obs=self.observe(data.qpos, data.qvel),
                             reward=reward.astype(jnp.float32), done=done, metrics=metrics,
                             info=self.next_info(state.info))


def make_locomotion(name: str, solver: Optional[MjxSolverConfig] = None, **overrides) -> LocomotionEnv:
    """``make_locomotion("hopper")``; ``solver`` / config fields (e.g. ``episode_length``) override."""
    if name not in CONFIGS:
        raise PrefMMTInputError(f"unknown locomotion task {name!r}", field="task",
                                expected=f"one of {sorted(CONFIGS)}")
    config = CONFIGS[name]
    if solver is not None:
        overrides["solver"] = solver
    if overrides:
        bad = set(overrides) - {f.name for f in dataclasses.fields(LocomotionConfig)}
        if bad:
            raise PrefMMTInputError(f"unknown config fields {sorted(bad)}", field="overrides",
                                    expected="LocomotionConfig fields")
        config = config.replace(**overrides)
    return LocomotionEnv(config)
