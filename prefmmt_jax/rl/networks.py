"""Networks shared by the offline (IQL, CPL) and online (SAC) learners.

Layouts follow `ikostrikov/implicit_q_learning` (which PT vendors): orthogonal(sqrt 2) kernels,
ReLU, dropout after hidden activations. Policies expose distribution-free pure functions so a
learner never builds a distribution object inside `jit`:

    policy = NormalTanhPolicy(hidden_dims=(256, 256), action_dim=3)
    params = policy.init_params(key, obs_dim)
    policy.sample(params, obs, key)          # a ~ pi(.|s), clipped to [-1, 1]
    policy.log_prob(params, obs, act)        # log pi(a|s), summed over action dims
    policy.deterministic(params, obs)        # evaluation action
    policy.sample_and_log_prob(params, obs, key)

`params` is the module's 'params' collection (the inner dict), as in IQL's learner.
Pass `dropout_key=` to run the network in training mode (dropout on); without it dropout is off.
`dtype=jnp.bfloat16` computes the dense layers in bfloat16 (parameters and every output stay
float32): on Hopper GPUs that halves the activation traffic of vmapped learners.
"""
from __future__ import annotations

import math
from typing import Any, Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

LOG_2PI = math.log(2.0 * math.pi)


def default_init(scale: float = math.sqrt(2.0)):
    """IQL's kernel initialiser: orthogonal with gain sqrt(2)."""
    return nn.initializers.orthogonal(scale)


class MLP(nn.Module):
    """Dense stack; ReLU (+ dropout) after every layer but the last, unless `activate_final`."""

    hidden_dims: Sequence[int]
    activate_final: bool = False
    dropout: float = 0.0
    dtype: Optional[Any] = None       # compute dtype of the dense layers (None: float32)

    @nn.compact
    def __call__(self, x, training: bool = False):
        n_layers = len(self.hidden_dims)
        for i, size in enumerate(self.hidden_dims):
            x = nn.Dense(size, kernel_init=default_init(), dtype=self.dtype)(x)
            if i + 1 < n_layers or self.activate_final:
                x = nn.relu(x)
                if self.dropout > 0.0:
                    x = nn.Dropout(rate=self.dropout)(x, deterministic=not training)
        return x


class Critic(nn.Module):
    """Q(s, a): MLP on concat(s, a) with a scalar head."""

    hidden_dims: Sequence[int] = (256, 256)
    dtype: Optional[Any] = None

    @nn.compact
    def __call__(self, observations, actions):
        x = jnp.concatenate([observations, actions], axis=-1)
        return MLP((*self.hidden_dims, 1), dtype=self.dtype)(x).squeeze(-1).astype(jnp.float32)


class DoubleCritic(nn.Module):
    """`num_qs` independent Q heads, evaluated as one batched ensemble (`nn.vmap`).

    Returns an array `[num_qs, *batch]`; `q1, q2 = critic.apply(...)` unpacks it like IQL's tuple.
    """

    hidden_dims: Sequence[int] = (256, 256)
    num_qs: int = 2
    dtype: Optional[Any] = None

    @nn.compact
    def __call__(self, observations, actions):
        ensemble = nn.vmap(Critic, variable_axes={"params": 0}, split_rngs={"params": True},
                           in_axes=None, out_axes=0, axis_size=self.num_qs)
        return ensemble(self.hidden_dims, self.dtype)(observations, actions)

    @nn.nowrap
    def init_params(self, key, obs_dim: int, act_dim: int):
        return self.init(key, jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim)))["params"]


class ValueCritic(nn.Module):
    """V(s): MLP on s with a scalar head."""

    hidden_dims: Sequence[int] = (256, 256)
    dtype: Optional[Any] = None

    @nn.compact
    def __call__(self, observations):
        return MLP((*self.hidden_dims, 1), dtype=self.dtype)(observations).squeeze(-1).astype(jnp.float32)

    @nn.nowrap
    def init_params(self, key, obs_dim: int):
        return self.init(key, jnp.zeros((1, obs_dim)))["params"]


def _gaussian_log_prob(x, mean, log_std):
    """Diagonal Gaussian log-density summed over the last axis."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z * z - log_std - 0.5 * LOG_2PI, axis=-1)


def _apply_kwargs(dropout_key):
    if dropout_key is None:
        return dict(training=False)
    return dict(training=True, rngs={"dropout": dropout_key})


class _PolicyApply:
    """Pure-function entry points shared by the policies: init and (mean, log_std) of a batch."""

    @nn.nowrap
    def init_params(self, key, obs_dim: int):
        return self.init(key, jnp.zeros((1, obs_dim)))["params"]

    @nn.nowrap
    def dist_params(self, params, observations, dropout_key=None):
        return self.apply({"params": params}, observations, **_apply_kwargs(dropout_key))


class NormalTanhPolicy(_PolicyApply, nn.Module):
    """IQL's actor as PT configures it: N(tanh(mu(s)), exp(log_std)) with a state-independent
    log_std parameter. This is NOT a tanh-squashed distribution: tanh is applied to the mean only,
    so samples can leave [-1, 1] (`sample` clips them, like IQL's `sample_actions`).

    `log_std_scale` only matters with `state_dependent_std=True` (init gain of the log_std head);
    PT passes 1e-3 with a state-independent std, where the parameter starts at 0.
    """

    hidden_dims: Sequence[int] = (256, 256)
    action_dim: int = 1
    dropout: float = 0.0
    state_dependent_std: bool = False
    log_std_scale: float = 1e-3
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    dtype: Optional[Any] = None

    @nn.compact
    def __call__(self, observations, training: bool = False):
        """Returns (mean [.., A] already tanh'ed, log_std [.., A] clipped), float32."""
        h = MLP(self.hidden_dims, activate_final=True, dropout=self.dropout, dtype=self.dtype)(observations, training)
        mean = jnp.tanh(nn.Dense(self.action_dim, kernel_init=default_init(), dtype=self.dtype)(h).astype(jnp.float32))
        if self.state_dependent_std:
            log_std = nn.Dense(self.action_dim, kernel_init=default_init(self.log_std_scale),
                               dtype=self.dtype)(h).astype(jnp.float32)
        else:
            log_std = self.param("log_stds", nn.initializers.zeros, (self.action_dim,))
            log_std = jnp.broadcast_to(log_std, mean.shape)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)

    @nn.nowrap
    def log_prob(self, params, observations, actions, dropout_key=None):
        mean, log_std = self.dist_params(params, observations, dropout_key)
        return _gaussian_log_prob(actions, mean, log_std)

    @nn.nowrap
    def sample(self, params, observations, key, temperature: float = 1.0):
        mean, log_std = self.dist_params(params, observations)
        noise = jax.random.normal(key, mean.shape, mean.dtype)
        return jnp.clip(mean + temperature * jnp.exp(log_std) * noise, -1.0, 1.0)

    @nn.nowrap
    def sample_and_log_prob(self, params, observations, key, dropout_key=None):
        """Unclipped sample and its log-density (for learners that need both)."""
        mean, log_std = self.dist_params(params, observations, dropout_key)
        raw = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
        return raw, _gaussian_log_prob(raw, mean, log_std)

    @nn.nowrap
    def deterministic(self, params, observations):
        """tanh(mu(s)), clipped to [-1, 1] as in PT's evaluation."""
        mean, _ = self.dist_params(params, observations)
        return jnp.clip(mean, -1.0, 1.0)


def _log1m_tanh_sq(u):
    """log(1 - tanh(u)^2), stable for large |u|."""
    return 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))


class TanhGaussianPolicy(_PolicyApply, nn.Module):
    """SAC actor: a = tanh(u), u ~ N(mu(s), exp(log_std(s))); log-prob includes the tanh Jacobian."""

    hidden_dims: Sequence[int] = (256, 256)
    action_dim: int = 1
    dropout: float = 0.0
    log_std_min: float = -10.0
    log_std_max: float = 2.0
    dtype: Optional[Any] = None

    @nn.compact
    def __call__(self, observations, training: bool = False):
        """Returns (pre-tanh mean, log_std), both [.., A], float32."""
        h = MLP(self.hidden_dims, activate_final=True, dropout=self.dropout, dtype=self.dtype)(observations, training)
        mean = nn.Dense(self.action_dim, kernel_init=default_init(), dtype=self.dtype)(h).astype(jnp.float32)
        log_std = nn.Dense(self.action_dim, kernel_init=default_init(), dtype=self.dtype)(h).astype(jnp.float32)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)

    @nn.nowrap
    def sample_and_log_prob(self, params, observations, key, dropout_key=None):
        """Reparameterised sample a = tanh(u) and log pi(a|s) (gradients flow through both)."""
        mean, log_std = self.dist_params(params, observations, dropout_key)
        u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
        logp = _gaussian_log_prob(u, mean, log_std) - jnp.sum(_log1m_tanh_sq(u), axis=-1)
        return jnp.tanh(u), logp

    @nn.nowrap
    def sample(self, params, observations, key):
        return self.sample_and_log_prob(params, observations, key)[0]

    @nn.nowrap
    def log_prob(self, params, observations, actions, dropout_key=None, eps: float = 1e-6):
        """log pi(a|s) of given actions in (-1, 1) (clipped to +-(1-eps) before atanh)."""
        mean, log_std = self.dist_params(params, observations, dropout_key)
        u = jnp.arctanh(jnp.clip(actions, -1.0 + eps, 1.0 - eps))
        return _gaussian_log_prob(u, mean, log_std) - jnp.sum(_log1m_tanh_sq(u), axis=-1)

    @nn.nowrap
    def deterministic(self, params, observations):
        mean, _ = self.dist_params(params, observations)
        return jnp.tanh(mean)


COMPUTE_DTYPES = {"float32": None, "bfloat16": jnp.bfloat16}


def check_network_settings(dropout: float, compute_dtype: str) -> None:
    """The network fields every learner config shares, validated in one place."""
    from prefmmt_jax.errors import PrefMMTInputError

    if not 0.0 <= dropout < 1.0:
        raise PrefMMTInputError("dropout out of range", field="dropout", expected="0 <= dropout < 1")
    if compute_dtype not in COMPUTE_DTYPES:
        raise PrefMMTInputError(f"unknown compute dtype {compute_dtype!r}", field="compute_dtype",
                                expected=f"one of {sorted(COMPUTE_DTYPES)}")


def network_dtype(name: str):
    """Config string -> the `dtype=` the networks take (None = float32)."""
    return COMPUTE_DTYPES[name]


def polyak(target_params, online_params, tau):
    """target <- tau * online + (1 - tau) * target (tau may be traced)."""
    return jax.tree_util.tree_map(lambda t, o: tau * o + (1.0 - tau) * t, target_params, online_params)


__all__ = ["MLP", "Critic", "DoubleCritic", "ValueCritic", "NormalTanhPolicy", "TanhGaussianPolicy",
           "default_init", "polyak", "network_dtype", "check_network_settings", "COMPUTE_DTYPES"]
