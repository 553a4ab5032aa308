"""Soft actor-critic in pure JAX, training on vmapped pure-functional envs (our own; brax's agents
do not run on jax >= 0.10).

One jitted function runs a whole chunk of training: ``lax.scan`` over ``steps_per_chunk`` env
steps; each step collects ``n_envs`` transitions into a fixed-size device replay buffer and then
runs ``updates_per_step`` SAC updates (twin critic, target network, automatic entropy tuning).

    env = make_env("hopper")
    config = SACConfig(n_envs=16, buffer_rows=60_000, steps_per_chunk=100)
    state = init_sac(env, config, SACHparams(), key)
    chunk = make_chunk_fn(env, config)
    state, metrics = chunk(state, hparams)           # compiled once, reused for every chunk

The buffer is laid out [rows, n_envs] (one row per env step, one column per env lane), so each lane
is a time-ordered stream of consecutive episodes; ``export_buffer`` turns it into D4RL rows
(lane after lane) with per-transition terminals/timeouts, qpos/qvel and the behaviour log-probs.
The buffer is a ring; ``export_buffer`` refuses rows that have been overwritten.

Static settings (shapes, counts) are in the frozen ``SACConfig``; learning rates, discount, tau and
the entropy target live in the ``SACHparams`` pytree (traced), so a sweep can be a ``vmap``.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
import zipfile
from typing import Any, Callable, Dict, List, Optional, Tuple

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from prefmmt_jax.data.atomic import atomic_path, atomic_write_bytes
from prefmmt_jax.envs.base import Env, EnvState
from prefmmt_jax.envs.wrappers import AutoReset, EpisodeLimit, VmapWrapper
from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.finite import check_finite_metrics, check_finite_scores
from prefmmt_jax.rl.networks import DoubleCritic, TanhGaussianPolicy, polyak

# Policy modes of `make_rollout_fn` (traced, so one compiled rollout serves all three).
MODE_SAMPLE, MODE_DETERMINISTIC, MODE_UNIFORM = 0, 1, 2


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Static SAC settings (they change shapes or loop counts, so they are jit-static)."""

    n_envs: int = 16
    buffer_rows: int = 62_500             # env steps kept per lane: capacity = rows * n_envs
    batch_size: int = 256
    hidden_dims: Tuple[int, ...] = (256, 256)
    steps_per_chunk: int = 100            # env steps (each n_envs transitions) per jitted call
    updates_per_step: int = 16            # gradient updates after each env step (UTD = this / n_envs)
    random_steps: int = 625               # env steps of uniform random actions before the policy acts
    learning_starts: int = 5_000          # transitions in the buffer before updates start
    episode_length: Optional[int] = None  # None: the env's own time limit (1000 for locomotion)

    def __post_init__(self):
        for name in ("n_envs", "buffer_rows", "batch_size", "steps_per_chunk"):
            if int(getattr(self, name)) < 1:
                raise PrefMMTInputError(f"must be >= 1, got {getattr(self, name)}", field=name)
        if self.updates_per_step < 0:
            raise PrefMMTInputError(f"must be >= 0, got {self.updates_per_step}", field="updates_per_step")

    def to_dict(self) -> Dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden_dims"] = list(self.hidden_dims)
        return d


@struct.dataclass
class SACHparams:
    """Traced hyper-parameters (floats; vmap-able). ``target_entropy_scale`` s gives H* = -s * act_dim."""

    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    discount: float = 0.99
    tau: float = 0.005
    target_entropy_scale: float = 1.0
    reward_scale: float = 1.0


@struct.dataclass
class ReplayBuffer:
    """Fixed-size device arrays [rows, n_envs, ...]; ``pointer`` is the next row to write."""

    observations: jax.Array
    actions: jax.Array
    rewards: jax.Array
    next_observations: jax.Array
    terminals: jax.Array       # bool: true termination (a fall)
    timeouts: jax.Array        # bool: the episode limit was hit on this transition
    log_probs: jax.Array       # log pi(a|s) of the behaviour action (0 for uniform random ones: log 2^-A)
    qpos: jax.Array
    qvel: jax.Array
    pointer: jax.Array         # int32
    rows_written: jax.Array    # int32, total rows ever written (may exceed capacity: ring)


@struct.dataclass
class SACState:
    actor_params: Any
    critic_params: Any
    target_critic_params: Any
    log_alpha: jax.Array
    actor_opt: Any
    critic_opt: Any
    alpha_opt: Any
    buffer: ReplayBuffer
    env_state: EnvState
    episode_return: jax.Array  # [n_envs] running return of the current episodes
    rng: jax.Array
    env_steps: jax.Array       # int32, env steps taken (per lane)
    updates: jax.Array         # int32, gradient updates done


def _networks(config: SACConfig, act_dim: int):
    actor = TanhGaussianPolicy(hidden_dims=tuple(config.hidden_dims), action_dim=act_dim)
    critic = DoubleCritic(hidden_dims=tuple(config.hidden_dims))
    return actor, critic


# Adam without the learning rate; the (traced) lr is applied by hand so it can live in SACHparams.
_ADAM = optax.scale_by_adam()


def _adam_step(params, grads, opt_state, lr):
    updates, opt_state = _ADAM.update(grads, opt_state, params)
    params = jax.tree_util.tree_map(lambda p, u: p - lr * u, params, updates)
    return params, opt_state


def batched_env(env: Env, config: SACConfig) -> Env:
    """The env SAC trains on: time limit, auto-reset (with ``info['final_obs']``), vmap."""
    return VmapWrapper(AutoReset(EpisodeLimit(env, config.episode_length)), batch_size=config.n_envs)


def _physics(env_state: EnvState):
    ps = env_state.pipeline_state
    return ps.qpos, ps.qvel


def init_sac(env: Env, config: SACConfig, hparams: SACHparams, key: jax.Array,
             init_alpha: float = 1.0, env_state: Optional[EnvState] = None) -> SACState:
    """Fresh networks, optimisers, empty buffer and ``n_envs`` reset envs.

    ``env_state`` (optional) is a batched auto-reset state to start from (e.g. from a rollout
    function's ``reset`` with ``n_envs`` lanes), which saves compiling another reset."""
    del hparams  # the initial state does not depend on traced hyper-parameters
    obs_dim, act_dim = env.observation_size, env.action_size
    actor, critic = _networks(config, act_dim)
    actor_key, critic_key, env_key, run_key = jax.random.split(key, 4)
    actor_params = actor.init_params(actor_key, obs_dim)
    critic_params = critic.init_params(critic_key, obs_dim, act_dim)
    log_alpha = jnp.asarray(np.log(init_alpha), jnp.float32)
    benv = batched_env(env, config)
    if env_state is None:
        env_state = jax.jit(benv.reset)(env_key)  # eager MJX reset runs op by op: slower than compiling
    qpos, qvel = _physics(env_state)
    rows, n = config.buffer_rows, config.n_envs
    buffer = ReplayBuffer(
        observations=jnp.zeros((rows, n, obs_dim), jnp.float32),
        actions=jnp.zeros((rows, n, act_dim), jnp.float32),
        rewards=jnp.zeros((rows, n), jnp.float32),
        next_observations=jnp.zeros((rows, n, obs_dim), jnp.float32),
        terminals=jnp.zeros((rows, n), bool),
        timeouts=jnp.zeros((rows, n), bool),
        log_probs=jnp.zeros((rows, n), jnp.float32),
        qpos=jnp.zeros((rows, n, qpos.shape[-1]), jnp.float32),
        qvel=jnp.zeros((rows, n, qvel.shape[-1]), jnp.float32),
        pointer=jnp.zeros((), jnp.int32),
        rows_written=jnp.zeros((), jnp.int32),
    )
    return unaliased(SACState(
        actor_params=actor_params, critic_params=critic_params, target_critic_params=critic_params,
        log_alpha=log_alpha, actor_opt=_ADAM.init(actor_params), critic_opt=_ADAM.init(critic_params),
        alpha_opt=_ADAM.init(log_alpha), buffer=buffer, env_state=env_state,
        episode_return=jnp.zeros((n,), jnp.float32), rng=run_key,
        env_steps=jnp.zeros((), jnp.int32), updates=jnp.zeros((), jnp.int32)))


def _buffer_id(leaf) -> Any:
    try:
        return leaf.unsafe_buffer_pointer()
    except Exception:  # not a single-device jax.Array (numpy, sharded): identity is the best we have
        return id(leaf)


def unaliased(tree):
    """``tree`` with every leaf that shares a device buffer with an earlier leaf copied.

    The train step donates its state; XLA refuses to donate one buffer twice ("Attempt to donate the
    same buffer twice"), which is what the target critic starting as the critic's own arrays would
    be."""
    seen = set()

    def fresh(leaf):
        if not isinstance(leaf, jax.Array):
            return leaf
        key = _buffer_id(leaf)
        if key in seen:
            return jnp.copy(leaf)
        seen.add(key)
        return leaf

    return jax.tree.map(fresh, tree)


def _sample_batch(buffer: ReplayBuffer, key: jax.Array, batch_size: int):
    rows, n_envs = buffer.rewards.shape
    filled = jnp.minimum(buffer.rows_written, rows)
    row_key, lane_key = jax.random.split(key)
    r = jax.random.randint(row_key, (batch_size,), 0, jnp.maximum(filled, 1))
    c = jax.random.randint(lane_key, (batch_size,), 0, n_envs)
    return (buffer.observations[r, c], buffer.actions[r, c], buffer.rewards[r, c],
            buffer.next_observations[r, c], buffer.terminals[r, c].astype(jnp.float32))


def sac_update(state: SACState, hparams: SACHparams, key: jax.Array, config: SACConfig,
               act_dim: int) -> Tuple[SACState, Dict[str, jax.Array]]:
    """One SAC gradient step on a minibatch drawn from the buffer."""
    actor, critic = _networks(config, act_dim)
    batch_key, next_key, pi_key = jax.random.split(key, 3)
    obs, act, rew, next_obs, term = _sample_batch(state.buffer, batch_key, config.batch_size)
    alpha = jnp.exp(state.log_alpha)

    next_act, next_logp = actor.sample_and_log_prob(state.actor_params, next_obs, next_key)
    next_q = jnp.min(critic.apply({"params": state.target_critic_params}, next_obs, next_act), axis=0)
    target = hparams.reward_scale * rew + hparams.discount * (1.0 - term) * (next_q - alpha * next_logp)
    target = jax.lax.stop_gradient(target)

    def critic_loss_fn(params):
        q = critic.apply({"params": params}, obs, act)
        return jnp.mean(jnp.sum((q - target[None]) ** 2, axis=0)), jnp.mean(q)

    (critic_loss, q_mean), critic_grads = jax.value_and_grad(critic_loss_fn, has_aux=True)(state.critic_params)
    critic_params, critic_opt = _adam_step(state.critic_params, critic_grads, state.critic_opt, hparams.critic_lr)

    def actor_loss_fn(params):
        pi_act, logp = actor.sample_and_log_prob(params, obs, pi_key)
        q = jnp.min(critic.apply({"params": critic_params}, obs, pi_act), axis=0)
        return jnp.mean(alpha * logp - q), logp

    (actor_loss, logp), actor_grads = jax.value_and_grad(actor_loss_fn, has_aux=True)(state.actor_params)
    actor_params, actor_opt = _adam_step(state.actor_params, actor_grads, state.actor_opt, hparams.actor_lr)

    target_entropy = -hparams.target_entropy_scale * act_dim
    entropy_gap = jax.lax.stop_gradient(logp + target_entropy)
    alpha_loss_fn = lambda la: -jnp.mean(la * entropy_gap)
    alpha_loss, alpha_grad = jax.value_and_grad(alpha_loss_fn)(state.log_alpha)
    log_alpha, alpha_opt = _adam_step(state.log_alpha, alpha_grad, state.alpha_opt, hparams.alpha_lr)

    target_critic_params = polyak(state.target_critic_params, critic_params, hparams.tau)
    new_state = state.replace(actor_params=actor_params, critic_params=critic_params,
                              target_critic_params=target_critic_params, log_alpha=log_alpha,
                              actor_opt=actor_opt, critic_opt=critic_opt, alpha_opt=alpha_opt,
                              updates=state.updates + 1)
    metrics = {"critic_loss": critic_loss, "actor_loss": actor_loss, "alpha_loss": alpha_loss,
               "alpha": alpha, "q_mean": q_mean, "entropy": -jnp.mean(logp)}
    return new_state, metrics


def _behaviour_action(actor, params, obs, key, uniform):
    """SAC's sampled action and its log-prob, or a uniform random one (log-prob of U[-1,1]^A)."""
    pi_key, uni_key = jax.random.split(key)
    act, logp = actor.sample_and_log_prob(params, obs, pi_key)
    uni = jax.random.uniform(uni_key, act.shape, minval=-1.0, maxval=1.0)
    uni_logp = jnp.full(logp.shape, -act.shape[-1] * np.log(2.0), jnp.float32)
    return jnp.where(uniform, uni, act), jnp.where(uniform, uni_logp, logp)


def env_step(state: SACState, benv: Env, config: SACConfig) -> Tuple[SACState, Dict[str, jax.Array]]:
    """Act in all lanes, store the n_envs transitions as one buffer row."""
    actor, _ = _networks(config, benv.action_size)
    rng, act_key = jax.random.split(state.rng)
    es = state.env_state
    uniform = state.env_steps < config.random_steps
    action, logp = _behaviour_action(actor, state.actor_params, es.obs, act_key, uniform)
    nxt = benv.step(es, action)
    qpos, qvel = _physics(es)
    buf = state.buffer
    i = buf.pointer
    buf = buf.replace(
        observations=buf.observations.at[i].set(es.obs),
        actions=buf.actions.at[i].set(action),
        rewards=buf.rewards.at[i].set(nxt.reward),
        next_observations=buf.next_observations.at[i].set(nxt.info["final_obs"]),
        terminals=buf.terminals.at[i].set(nxt.done > 0),
        timeouts=buf.timeouts.at[i].set(nxt.truncated > 0),
        log_probs=buf.log_probs.at[i].set(logp),
        qpos=buf.qpos.at[i].set(qpos), qvel=buf.qvel.at[i].set(qvel),
        pointer=(i + 1) % config.buffer_rows, rows_written=buf.rows_written + 1)
    ended = jnp.logical_or(nxt.done > 0, nxt.truncated > 0)
    ep_ret = state.episode_return + nxt.reward
    metrics = {"ended": jnp.sum(ended.astype(jnp.float32)),
               "ended_return": jnp.sum(jnp.where(ended, ep_ret, 0.0))}
    new_state = state.replace(buffer=buf, env_state=nxt, episode_return=jnp.where(ended, 0.0, ep_ret),
                              rng=rng, env_steps=state.env_steps + 1)
    return new_state, metrics


def _train_step(state: SACState, hparams: SACHparams, benv: Env, config: SACConfig):
    """One env step then ``updates_per_step`` updates (once the buffer holds learning_starts)."""
    state, env_metrics = env_step(state, benv, config)
    act_dim = benv.action_size

    def do_updates(s):
        rng, upd_key = jax.random.split(s.rng)
        keys = jax.random.split(upd_key, config.updates_per_step)
        s, ms = jax.lax.scan(lambda c, k: sac_update(c, hparams, k, config, act_dim), s.replace(rng=rng), keys)
        return s, jax.tree_util.tree_map(jnp.mean, ms)

    zero_metrics = {k: jnp.zeros((), jnp.float32) for k in
                    ("critic_loss", "actor_loss", "alpha_loss", "alpha", "q_mean", "entropy")}
    if config.updates_per_step == 0:
        return state, {**env_metrics, **zero_metrics, "learning": jnp.zeros(())}
    learn = state.buffer.rows_written * config.n_envs >= config.learning_starts
    state, upd_metrics = jax.lax.cond(learn, do_updates, lambda s: (s, zero_metrics), state)
    return state, {**env_metrics, **upd_metrics, "learning": learn.astype(jnp.float32)}


def _donate():
    # Donating the state lets XLA update the buffer in place. Every backend honours it (the CPU one
    # too, since jax 0.4.x), so the tests run the same donation the GPU does.
    return (0,)


def make_chunk_fn(env: Env, config: SACConfig) -> Callable[[SACState, SACHparams], Tuple[SACState, Dict]]:
    """``chunk(state, hparams) -> (state, metrics)``: ``steps_per_chunk`` fused train steps, one jit.

    ``metrics`` are chunk means of the update metrics, plus the number of episodes that ended in
    the chunk and their mean return (``episode_return``; NaN when none ended)."""
    benv = batched_env(env, config)

    def chunk(state: SACState, hparams: SACHparams):
        state, ms = jax.lax.scan(lambda s, _: _train_step(s, hparams, benv, config), state,
                                 None, length=config.steps_per_chunk)
        ended = jnp.sum(ms["ended"])
        learning = jnp.maximum(jnp.sum(ms["learning"]), 1.0)
        out = {k: jnp.sum(v * ms["learning"]) / learning for k, v in ms.items()
               if k not in ("ended", "ended_return", "learning")}
        out["episodes_ended"] = ended
        out["episode_return"] = jnp.where(ended > 0, jnp.sum(ms["ended_return"]) / jnp.maximum(ended, 1.0), jnp.nan)
        return state, out

    return jax.jit(chunk, donate_argnums=_donate())


def make_step_fn(env: Env, config: SACConfig):
    """The per-step baseline for benchmarks: one jitted env step + updates, driven from Python."""
    benv = batched_env(env, config)
    return jax.jit(lambda s, h: _train_step(s, h, benv, config), donate_argnums=_donate())


# --------------------------------------------------------------------------------------------
# Rollouts (datasets, evaluation, random/expert references) -- one compiled function for all
# --------------------------------------------------------------------------------------------

@struct.dataclass
class RolloutCarry:
    env_state: EnvState
    episode_return: jax.Array   # [n_envs]
    rng: jax.Array


def make_rollout_fn(env: Env, hidden_dims: Tuple[int, ...], n_envs: int, n_steps: int,
                    episode_length: Optional[int] = None):
    """Returns ``(reset, rollout)``.

    ``reset(key) -> RolloutCarry``; ``rollout(actor_params, carry, mode) -> (carry, traj)`` runs
    ``n_steps`` steps in ``n_envs`` auto-reset lanes; ``mode`` (traced int) picks the behaviour:
    ``MODE_SAMPLE`` (SAC's sampled action, as D4RL's collectors), ``MODE_DETERMINISTIC``
    (tanh(mean), evaluation) or ``MODE_UNIFORM`` (uniform random actions). ``traj`` holds
    [n_steps, n_envs] arrays: observations, actions, rewards, next_observations, terminals,
    timeouts, log_probs, qpos, qvel, and ``episode_returns`` (the return of an episode at the row
    where it ended, else NaN)."""
    actor = TanhGaussianPolicy(hidden_dims=tuple(hidden_dims), action_dim=env.action_size)
    benv = VmapWrapper(AutoReset(EpisodeLimit(env, episode_length)), batch_size=n_envs)

    def reset(key):
        return RolloutCarry(benv.reset(key), jnp.zeros((n_envs,), jnp.float32), jax.random.fold_in(key, 1))

    def one_step(params, mode, carry: RolloutCarry, _):
        rng, act_key = jax.random.split(carry.rng)
        es = carry.env_state
        act, logp = _behaviour_action(actor, params, es.obs, act_key, mode == MODE_UNIFORM)
        det = actor.deterministic(params, es.obs)
        is_det = mode == MODE_DETERMINISTIC
        act = jnp.where(is_det, det, act)
        logp = jnp.where(is_det, actor.log_prob(params, es.obs, det), logp)
        nxt = benv.step(es, act)
        qpos, qvel = _physics(es)
        ended = jnp.logical_or(nxt.done > 0, nxt.truncated > 0)
        ep_ret = carry.episode_return + nxt.reward
        row = {"observations": es.obs, "actions": act, "rewards": nxt.reward,
               "next_observations": nxt.info["final_obs"], "terminals": nxt.done > 0,
               "timeouts": nxt.truncated > 0, "log_probs": logp, "qpos": qpos, "qvel": qvel,
               "episode_returns": jnp.where(ended, ep_ret, jnp.nan)}
        return RolloutCarry(nxt, jnp.where(ended, 0.0, ep_ret), rng), row

    def rollout(params, carry, mode):
        return jax.lax.scan(lambda c, x: one_step(params, mode, c, x), carry, None, length=n_steps)

    return jax.jit(reset), jax.jit(rollout)


def lanes_to_rows(traj: Dict[str, np.ndarray], mark_last_timeout: bool = True) -> Dict[str, np.ndarray]:
    """[T, n_envs, ...] lane streams -> D4RL rows [n_envs*T, ...], lane after lane.

    With ``mark_last_timeout`` each lane's last row gets ``timeouts = True`` unless it is already
    an episode end: the episode was cut by the end of collection, and the flag keeps the next
    lane's first row from being read as its continuation (qlearning_dataset drops that row)."""
    out = {}
    for k, v in traj.items():
        v = np.asarray(v)
        out[k] = np.array(np.swapaxes(v, 0, 1).reshape((-1,) + v.shape[2:]))  # a writable copy
    if mark_last_timeout and "timeouts" in out:
        t = traj["timeouts"].shape[0]
        last = np.arange(1, traj["timeouts"].shape[1] + 1) * t - 1
        out["timeouts"][last] |= ~out["terminals"][last]
    return out


def export_buffer(buffer: ReplayBuffer, rows: Optional[int] = None) -> Dict[str, np.ndarray]:
    """The first ``rows`` buffer rows (default: all written) as D4RL rows, lane after lane.

    Raises if any of those rows has been overwritten by the ring."""
    written = int(buffer.rows_written)
    capacity = int(buffer.rewards.shape[0])
    rows = written if rows is None else int(rows)
    if rows < 1 or rows > written:
        raise PrefMMTInputError(f"cannot export {rows} rows: {written} were written", field="rows",
                                expected=f"1..{written}")
    if written > capacity:
        raise PrefMMTInputError(
            f"the replay buffer wrapped ({written} rows written into {capacity}); the oldest rows are lost",
            field="buffer_rows", expected=f">= {written} rows to export the whole history")
    names = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts",
             "log_probs", "qpos", "qvel")
    traj = {k: np.asarray(getattr(buffer, k)[:rows]) for k in names}
    return lanes_to_rows(traj)


# --------------------------------------------------------------------------------------------
# Checkpoints: flax msgpack of the agent's arrays + a JSON record, both written atomically
# --------------------------------------------------------------------------------------------

def agent_arrays(state: SACState) -> Dict[str, Any]:
    return {"actor_params": state.actor_params, "critic_params": state.critic_params,
            "target_critic_params": state.target_critic_params, "log_alpha": state.log_alpha}


def save_agent(path: str, state: SACState, record: Dict[str, Any]) -> None:
    """``path`` (msgpack arrays) and ``path + '.json'`` (the record: eval return, steps, config)."""
    payload = flax.serialization.to_bytes(jax.device_get(agent_arrays(state)))
    atomic_write_bytes(path, payload)
    atomic_write_bytes(path + ".json", json.dumps(record, indent=1, sort_keys=True).encode())


def load_actor_params(path: str, obs_dim: int, act_dim: int, hidden_dims: Tuple[int, ...]):
    """The actor parameters of a checkpoint written by ``save_agent`` (no pickle involved)."""
    if not os.path.isfile(path):
        raise PrefMMTInputError("checkpoint not found", file=path)
    actor = TanhGaussianPolicy(hidden_dims=tuple(hidden_dims), action_dim=act_dim)
    critic = DoubleCritic(hidden_dims=tuple(hidden_dims))
    key = jax.random.PRNGKey(0)
    template = {"actor_params": actor.init_params(key, obs_dim),
                "critic_params": critic.init_params(key, obs_dim, act_dim),
                "target_critic_params": critic.init_params(key, obs_dim, act_dim),
                "log_alpha": jnp.zeros((), jnp.float32)}
    with open(path, "rb") as handle:
        raw = handle.read()
    expected = f"obs_dim {obs_dim}, act_dim {act_dim}, hidden {tuple(hidden_dims)}"
    try:
        arrays = flax.serialization.from_bytes(template, raw)
    except Exception as err:
        raise PrefMMTInputError(f"not a SAC checkpoint of this shape: {err}", file=path,
                                expected=expected) from err
    # from_bytes restores whatever shapes the file holds: compare them with the template's
    want = jax.tree_util.tree_map(np.shape, template)
    got = jax.tree_util.tree_map(np.shape, arrays)
    if want != got:
        raise PrefMMTInputError("checkpoint arrays have other shapes than this network", file=path,
                                expected=expected)
    return arrays["actor_params"]


# --------------------------------------------------------------------------------------------
# Resume files: the whole training state (networks, optimisers, buffer, env lanes, RNG) as npz
# --------------------------------------------------------------------------------------------

def save_resume(path: str, state: SACState, meta: Dict[str, Any]) -> None:
    """Every leaf of ``state`` as ``leaf_<i>`` plus ``meta`` (JSON bytes) in one npz, atomically.

    npz, not pickle: loading it runs no code. The tree's structure comes from a template at load
    time (``load_resume``), so the file holds only arrays."""
    leaves = [np.asarray(leaf) for leaf in jax.device_get(jax.tree_util.tree_leaves(state))]
    arrays = {f"leaf_{i:05d}": leaf for i, leaf in enumerate(leaves)}
    arrays["meta"] = np.frombuffer(json.dumps(meta, sort_keys=True).encode(), dtype=np.uint8)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:   # a handle: np.savez would append ".npz" to a name
            np.savez(handle, **arrays)


def load_resume(path: str, template: SACState) -> Tuple[SACState, Dict[str, Any]]:
    """The state and meta saved by ``save_resume``; ``template`` (a fresh ``init_sac`` state of the
    same env and config) gives the tree and every leaf's shape and dtype, which the file must match."""
    leaves, treedef = jax.tree_util.tree_flatten(template)
    try:
        with np.load(path, allow_pickle=False) as npz:
            meta = json.loads(bytes(npz["meta"]).decode())
            stored = [npz[f"leaf_{i:05d}"] for i in range(len(leaves))]
            extra = len(npz.files) - 1 - len(leaves)
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise PrefMMTInputError(f"not a readable SAC resume file ({err})", file=path,
                                expected=f"an npz with 'meta' and {len(leaves)} leaves") from err
    if extra:
        raise PrefMMTInputError(f"holds {len(leaves) + extra} leaves, this run's state has {len(leaves)}",
                                file=path, field="leaves", expected=str(len(leaves)))
    for i, (want, got) in enumerate(zip(leaves, stored)):
        if np.shape(want) != got.shape or np.asarray(want).dtype != got.dtype:
            raise PrefMMTInputError(
                f"leaf {i} is {got.dtype}{list(got.shape)}, this run's state has "
                f"{np.asarray(want).dtype}{list(np.shape(want))}", file=path, field=f"leaf_{i:05d}",
                expected="a resume file of the same env and SACConfig")
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in stored]), meta


# --------------------------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass
class CheckpointRecord:
    index: int
    env_steps: int            # per lane
    transitions: int          # env_steps * n_envs
    updates: int
    eval_return: float
    eval_returns: List[float]
    path: Optional[str]
    train_seconds: Optional[float] = None   # wall-clock of training so far, summed over resumed runs


def make_evaluator(env: Env, config: SACConfig, n_episodes: int, key: jax.Array, rollout_fns=None,
                   chunk_steps: int = 100):
    """``evaluate(actor_params) -> np.ndarray`` of ``n_episodes`` deterministic episode returns.

    One lane per episode; each lane's first finished episode is its evaluation episode. Uses the
    rollout function (compiled once; pass ``rollout_fns`` from ``make_rollout_fn`` with
    ``n_episodes`` lanes to share it), called chunk by chunk until every lane has ended
    (``run_first_episodes``), so a policy that falls early is evaluated in a few chunks."""
    length = config.episode_length or env.episode_length
    if rollout_fns is None:
        rollout_fns = make_rollout_fn(env, config.hidden_dims, n_episodes, min(chunk_steps, length),
                                      config.episode_length)
    reset, rollout = rollout_fns

    def evaluate(actor_params):
        return run_first_episodes(rollout, actor_params, reset(key), MODE_DETERMINISTIC, length)

    return evaluate


def run_first_episodes(rollout, actor_params, carry, mode: int, max_steps: int) -> np.ndarray:
    """Per lane, the return of its first finished episode: calls the compiled ``rollout`` chunk
    until every lane has ended one, at most ``max_steps`` steps. Same numbers as one rollout of
    ``max_steps`` steps (the carry threads the RNG), without simulating past the last end."""
    first = None
    steps = 0
    while steps < max_steps:
        carry, traj = rollout(actor_params, carry, jnp.int32(mode))
        rets = np.asarray(traj["episode_returns"])[:max_steps - steps]
        steps += rets.shape[0]
        ended = ~np.isnan(rets)
        chunk_first = np.where(ended.any(axis=0), rets[ended.argmax(axis=0), np.arange(rets.shape[1])], np.nan)
        first = chunk_first if first is None else np.where(np.isnan(first), chunk_first, first)
        if not np.isnan(first).any():
            return first
    raise PrefMMTInputError(f"an evaluation lane finished no episode in {max_steps} steps", field="n_steps",
                            expected=">= the episode length")


def train_sac(env: Env, config: SACConfig, hparams: SACHparams, key: jax.Array, n_chunks: int,
              checkpoint_every: int, checkpoint_dir: Optional[str] = None,
              evaluate: Optional[Callable[[Any], np.ndarray]] = None,
              on_checkpoint: Optional[Callable[[SACState, CheckpointRecord], None]] = None,
              progress: bool = True, desc: str = "SAC", env_state: Optional[EnvState] = None,
              resume_path: Optional[str] = None,
              stop_when: Optional[Callable[[CheckpointRecord], bool]] = None,
              ) -> Tuple[SACState, List[CheckpointRecord], List[Dict]]:
    """Runs ``n_chunks`` jitted chunks; every ``checkpoint_every`` chunks (and at the end) evaluates
    the actor, saves a checkpoint (when ``checkpoint_dir`` is set) and calls ``on_checkpoint``.

    With ``resume_path``, the whole training state is saved there at every checkpoint, and a call
    that finds the file continues after its last checkpoint: a killed run loses at most
    ``checkpoint_every`` chunks, and gives the same numbers as one never interrupted (the RNG is part
    of the state). The file is kept after the last chunk; the caller removes it once it has stored
    what it needs. A file of another run (config, hparams, key, chunk counts) is refused.
    ``stop_when(record)`` returning True ends the run after that checkpoint (a target return, a
    time budget); a resumed call goes on from there.

    Returns (final state, checkpoint records, per-chunk metrics)."""
    from tqdm.auto import tqdm

    init_key, eval_key = jax.random.split(key)
    state = init_sac(env, config, hparams, init_key, env_state=env_state)
    chunk = make_chunk_fn(env, config)
    if evaluate is None:
        evaluate = make_evaluator(env, config, n_episodes=5, key=eval_key)
    records: List[CheckpointRecord] = []
    history: List[Dict] = []
    first, seconds_before = 0, 0.0
    run = {"config": config.to_dict(), "hparams": {k: float(v) for k, v in dataclasses.asdict(hparams).items()},
           "key": np.asarray(key).tolist(), "n_chunks": int(n_chunks), "checkpoint_every": int(checkpoint_every)}
    if resume_path is not None and os.path.exists(resume_path):
        state, meta = load_resume(resume_path, state)
        for field in run:
            if meta["run"].get(field) != run[field]:
                raise PrefMMTInputError("the resume file belongs to another SAC run", file=resume_path,
                                        field=field, expected=json.dumps(run[field]))
        first, seconds_before = int(meta["chunks_done"]), float(meta["train_seconds"])
        records = [CheckpointRecord(**r) for r in meta["records"]]
        history = list(meta["history"])
    started = time.perf_counter()
    bar = tqdm(range(first, n_chunks), desc=desc, disable=not progress, leave=False,
               initial=first, total=n_chunks)
    for i in bar:
        state, metrics = chunk(state, hparams)
        metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
        # never checkpoint a diverged agent (episode_return is NaN by design when no episode ended)
        check_finite_metrics({k: v for k, v in metrics.items() if k != "episode_return"}, desc, int(state.updates))
        history.append(metrics)
        if (i + 1) % checkpoint_every == 0 or i + 1 == n_chunks:
            returns = np.asarray(evaluate(state.actor_params), dtype=np.float64)
            check_finite_scores(returns.mean(), desc, int(state.updates))
            path = None
            rec = CheckpointRecord(index=len(records), env_steps=int(state.env_steps),
                                   transitions=int(state.env_steps) * config.n_envs,
                                   updates=int(state.updates), eval_return=float(returns.mean()),
                                   eval_returns=[float(r) for r in returns], path=None,
                                   train_seconds=round(seconds_before + time.perf_counter() - started, 2))
            if checkpoint_dir is not None:
                path = os.path.join(checkpoint_dir, f"ckpt_{rec.index:04d}.msgpack")
                rec.path = path
                save_agent(path, state, {**dataclasses.asdict(rec), "config": config.to_dict(),
                                         "hparams": {k: float(v) for k, v in
                                                     dataclasses.asdict(hparams).items()}})
            records.append(rec)
            if resume_path is not None:   # first: a kill from here on loses no chunk
                save_resume(resume_path, state, {
                    "run": run, "chunks_done": i + 1, "train_seconds": rec.train_seconds,
                    "records": [dataclasses.asdict(r) for r in records], "history": history})
            if on_checkpoint is not None:
                on_checkpoint(state, rec)
            bar.set_postfix(eval=f"{rec.eval_return:.1f}", steps=rec.transitions)
            if stop_when is not None and stop_when(rec):
                break
    return state, records, history


__all__ = ["SACConfig", "SACHparams", "SACState", "ReplayBuffer", "init_sac", "sac_update",
           "make_chunk_fn", "make_step_fn", "make_rollout_fn", "make_evaluator", "train_sac",
           "save_resume", "load_resume",
           "export_buffer", "lanes_to_rows", "run_first_episodes", "save_agent", "load_actor_params",
           "batched_env", "unaliased", "CheckpointRecord", "MODE_SAMPLE", "MODE_DETERMINISTIC", "MODE_UNIFORM"]
