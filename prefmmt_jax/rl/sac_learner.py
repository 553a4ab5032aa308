"""SAC's learner: configs, state, the update and the fused train chunk (``lax.scan`` of env step +
updates). ``prefmmt_jax.rl.sac`` is the public face and re-exports every name here."""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from prefmmt_jax.envs.base import Env, EnvState
from prefmmt_jax.envs.wrappers import AutoReset, EpisodeLimit, VmapWrapper
from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.rl.networks import DoubleCritic, TanhGaussianPolicy, polyak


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


def lane_physics(env_state: EnvState):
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
    qpos, qvel = lane_physics(env_state)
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


def behaviour_action(actor, params, obs, key, uniform):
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
    action, logp = behaviour_action(actor, state.actor_params, es.obs, act_key, uniform)
    nxt = benv.step(es, action)
    qpos, qvel = lane_physics(es)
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
