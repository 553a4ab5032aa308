"""The reward-training state and how it is made: `RewardTrainState`, the optimizer with traced
hyper-parameters, PRNG-key normalisation and `init_state`.

Its own module so that both the training loop (`trainer`) and the checkpoint format (`checkpoint`,
which rebuilds the state's tree structure from a config) can import it without importing each other.
"""
from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.training import model_api
from prefmmt_jax.training.config import RewardHparams, RewardTrainConfig, lr_multiplier


@flax.struct.dataclass
class RewardTrainState:
    params: Any
    opt_state: Any
    key: jax.Array          # raw uint32[2] PRNG key, split every epoch
    step: jax.Array         # optimizer updates done (drives the lr schedule)
    epoch: jax.Array        # epochs done
    hparams: RewardHparams  # traced lr / weight decay / schedule shape
    model_cfg: Any = flax.struct.field(pytree_node=False)
    train_cfg: RewardTrainConfig = flax.struct.field(pytree_node=False)
    obs_dim: int = flax.struct.field(pytree_node=False)
    act_dim: int = flax.struct.field(pytree_node=False)


def as_raw_key(key) -> jax.Array:
    """Accept an int seed, a raw uint32[2] key or a typed key; return a raw key."""
    if isinstance(key, (int, np.integer)):
        return jax.random.PRNGKey(int(key))
    if jnp.issubdtype(getattr(key, "dtype", np.uint32), jax.dtypes.prng_key):
        return jax.random.key_data(key)
    return jnp.asarray(key, jnp.uint32)


def make_optimizer(train_cfg: RewardTrainConfig) -> optax.GradientTransformation:
    """AdamW / Adam with the learning rate (and weight decay) injected as traced state."""
    if train_cfg.optimizer == "adamw":
        return optax.inject_hyperparams(optax.adamw)(learning_rate=jnp.float32(0.0),
                                                     weight_decay=jnp.float32(0.0))
    return optax.inject_hyperparams(optax.adam)(learning_rate=jnp.float32(0.0))


def set_hyperparams(opt_state, train_cfg: RewardTrainConfig, hparams: RewardHparams, step):
    """The optimizer state with this update's learning rate (schedule at `step`) and weight decay."""
    hyper = dict(opt_state.hyperparams)
    hyper["learning_rate"] = _lr_at(train_cfg, hparams, step)
    if "weight_decay" in hyper:
        hyper["weight_decay"] = jnp.asarray(hparams.weight_decay, jnp.float32)
    return opt_state._replace(hyperparams=hyper)


def learning_rate(state: RewardTrainState, step=None) -> jax.Array:
    """The learning rate the next update (or update `step`) uses."""
    return _lr_at(state.train_cfg, state.hparams, state.step if step is None else step)


def _lr_at(train_cfg: RewardTrainConfig, hparams: RewardHparams, step) -> jax.Array:
    """Base lr times the schedule's factor at optimizer step `step`, float32."""
    return (jnp.asarray(hparams.lr, jnp.float32) * lr_multiplier(step, train_cfg, hparams)).astype(jnp.float32)


def init_state(model_cfg, train_cfg: RewardTrainConfig, hparams: RewardHparams, obs_dim: int,
               act_dim: int, key) -> RewardTrainState:
    """Initialise params (dummy [1, query_len] segment) and optimizer state. vmap-able over key/hparams."""
    key = as_raw_key(key)
    init_key, dropout_key, state_key = jax.random.split(key, 3)
    module = model_api.build_module(model_cfg, obs_dim, act_dim)
    steps = train_cfg.query_len
    variables = module.init(
        {"params": init_key, "dropout": dropout_key},
        jnp.zeros((1, steps, obs_dim), jnp.float32), jnp.zeros((1, steps, act_dim), jnp.float32),
        jnp.arange(1, steps + 1, dtype=jnp.int32)[None], jnp.ones((1, steps), jnp.float32), train=False)
    extra = set(variables) - {"params"}
    if extra:
        raise PrefMMTInputError(f"reward models must keep only 'params'; got collections {sorted(extra)}",
                                field="model", expected="variables == {'params': ...}")
    params = variables["params"]
    hparams = hparams.as_arrays()
    opt_state = set_hyperparams(make_optimizer(train_cfg).init(params), train_cfg, hparams, 0)
    return RewardTrainState(params=params, opt_state=opt_state, key=state_key,
                            step=jnp.zeros((), jnp.int32), epoch=jnp.zeros((), jnp.int32),
                            hparams=hparams, model_cfg=model_cfg, train_cfg=train_cfg,
                            obs_dim=int(obs_dim), act_dim=int(act_dim))
