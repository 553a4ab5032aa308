"""SAC's files: agent checkpoints (flax msgpack + a JSON record) and resume files (the whole
training state as npz). Neither is a pickle: loading runs no code."""
from __future__ import annotations

import json
import os
import zipfile
from typing import Any, Dict, Tuple

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from prefmmt_jax.data.atomic import atomic_path, atomic_write_bytes
from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.rl.networks import DoubleCritic, TanhGaussianPolicy
from prefmmt_jax.rl.sac_learner import SACState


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
