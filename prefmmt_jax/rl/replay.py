"""Device-resident offline datasets and on-device minibatch sampling.

A dataset is a plain dict of equally long arrays (first axis N) held on the device, so a jitted
`lax.scan` of updates samples its own batches with `jax.random.randint` and never returns to the host.
"""
from __future__ import annotations

from typing import Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np

from prefmmt_jax.errors import PrefMMTInputError

IQL_ACTION_CLIP = 1.0 - 1e-5  # PT/IQL's `D4RLDataset` clips actions to +-(1 - 1e-5)
IQL_KEYS = ("observations", "actions", "rewards", "masks", "next_observations")


def dataset_size(dataset: Mapping[str, jax.Array]) -> int:
    sizes = {k: int(v.shape[0]) for k, v in dataset.items()}
    if len(set(sizes.values())) != 1:
        raise PrefMMTInputError("dataset arrays have different lengths", field="dataset",
                                expected=f"one length for all keys, got {sizes}")
    return next(iter(sizes.values()))


def iql_dataset(qdata: Mapping[str, np.ndarray], rewards: Optional[np.ndarray] = None,
                action_clip: float = IQL_ACTION_CLIP) -> dict[str, jax.Array]:
    """IQL's training arrays from a `qlearning_dataset` dict, as float32 device arrays.

    actions are clipped to +-action_clip, masks = 1 - terminals; `rewards` (e.g. relabelled and
    normalised) replaces qdata['rewards'] when given.
    """
    for key in ("observations", "actions", "next_observations", "terminals"):
        if key not in qdata:
            raise PrefMMTInputError("missing key in the qlearning dataset", field=key,
                                    expected=f"keys {sorted(IQL_KEYS[:2]) + ['next_observations', 'rewards', 'terminals']}")
    rew = qdata["rewards"] if rewards is None else rewards
    n = len(qdata["observations"])
    if np.shape(rew) != (n,):
        raise PrefMMTInputError("rewards have the wrong shape", field="rewards",
                                expected=f"shape ({n},), got {np.shape(rew)}")
    out = {
        "observations": np.asarray(qdata["observations"], np.float32),
        "actions": np.clip(np.asarray(qdata["actions"], np.float32), -action_clip, action_clip),
        "rewards": np.asarray(rew, np.float32),
        "masks": 1.0 - np.asarray(qdata["terminals"], np.float32),
        "next_observations": np.asarray(qdata["next_observations"], np.float32),
    }
    return {k: jnp.asarray(v) for k, v in out.items()}


def sample_indices(key: jax.Array, size: int, batch_size: int) -> jax.Array:
    """Uniform indices with replacement (IQL's `Dataset.sample` uses np.random.randint)."""
    return jax.random.randint(key, (batch_size,), 0, size)


def gather(dataset: Mapping[str, jax.Array], indices: jax.Array) -> dict[str, jax.Array]:
    return {k: jnp.take(v, indices, axis=0) for k, v in dataset.items()}


def sample_batch(dataset: Mapping[str, jax.Array], key: jax.Array, batch_size: int) -> dict[str, jax.Array]:
    """A uniform minibatch drawn on the device (jit- and vmap-friendly)."""
    n = next(iter(dataset.values())).shape[0]
    return gather(dataset, sample_indices(key, n, batch_size))
