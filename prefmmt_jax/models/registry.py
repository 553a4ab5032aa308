"""Config -> flax module, parameter counting and a one-line init."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.models.config import RewardModelConfig
from prefmmt_jax.models.lstm import LSTMReward
from prefmmt_jax.models.mmt import MultimodalRewardTransformer
from prefmmt_jax.models.mr import MarkovianReward
from prefmmt_jax.models.pt import PreferenceTransformer

MODULE_CLASSES = {"MR": MarkovianReward, "PrefLSTM": LSTMReward, "PT": PreferenceTransformer,
                  "PrefMMT": MultimodalRewardTransformer, "PrefIntra": MultimodalRewardTransformer,
                  "PrefInter": MultimodalRewardTransformer}


def build_model(config: RewardModelConfig, obs_dim: int, act_dim: int) -> nn.Module:
    """The flax module for `config`; inputs must have `obs_dim` / `act_dim` features."""
    if not isinstance(config, RewardModelConfig):
        raise PrefMMTInputError(f"expected a RewardModelConfig, got {type(config).__name__}", field="config",
                                expected="get_config(...) or config_from_dict(...)")
    for field, value in (("obs_dim", obs_dim), ("act_dim", act_dim)):
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise PrefMMTInputError(f"bad {field} {value!r}", field=field, expected="a positive int")
    return MODULE_CLASSES[config.name](config=config, obs_dim=obs_dim, act_dim=act_dim)


def dummy_inputs(obs_dim: int, act_dim: int, batch: int = 1, seq_len: int = 2) -> tuple:
    """(observations, actions, timesteps, mask) of zeros / 1..T / ones, for `init`."""
    timesteps = jnp.broadcast_to(jnp.arange(1, seq_len + 1, dtype=jnp.int32), (batch, seq_len))
    return (jnp.zeros((batch, seq_len, obs_dim), jnp.float32), jnp.zeros((batch, seq_len, act_dim), jnp.float32),
            timesteps, jnp.ones((batch, seq_len), jnp.float32))


def init_variables(model: nn.Module, key: jax.Array, seq_len: int = 2) -> dict:
    """Initialise `model` (from `build_model`); parameters do not depend on `seq_len`."""
    return model.init({"params": key}, *dummy_inputs(model.obs_dim, model.act_dim, 1, seq_len), train=False)


def count_params(variables) -> int:
    """Number of scalars in `variables["params"]` (or in the whole tree when there is no "params" key)."""
    tree = variables["params"] if hasattr(variables, "keys") and "params" in variables else variables
    return int(sum(leaf.size for leaf in jax.tree_util.tree_leaves(tree)))
