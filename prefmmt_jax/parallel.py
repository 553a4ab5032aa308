"""Shard the vmapped run axis (seeds x reward models x tasks of one shape) over devices.

Every learner in this package is written for a leading *run* axis: a stacked state
``tree[R, ...]`` updated by one ``vmap``-ed, jitted program.  This module spreads that axis over
the available devices with ``jax.sharding``:

* ``run_mesh(devices=None)`` builds a 1-D ``Mesh`` whose only axis is ``'runs'``;
* ``pad_runs(tree, n_devices)`` repeats the last run until R is a multiple of the device count
  (the copies compute something valid, never NaN, and are dropped afterwards);
* ``shard_runs(tree, mesh)`` places stacked states / per-run batches with
  ``NamedSharding(mesh, P('runs'))``; ``replicate(tree, mesh)`` places shared data (the
  dataset) on every device with ``P()``;
* ``unpad(tree, n_real)`` drops the padding (and gathers across hosts when there are several);
* ``run_sharded(fn, runs_tree, shared_tree)`` does all four around one jitted call.

XLA's partitioner (GSPMD) splits a vmapped program whose inputs are sharded along the run axis
without any change to the program, so the same code runs on one device unchanged: with a single
device the mesh has one entry and padding is a no-op.

Multi-host (several machines, one process per host or per GPU)
-----------------------------------------------------------------
Call ``maybe_initialize_distributed()`` once, before anything touches a device (the Table 1 CLI
does).  It calls ``jax.distributed.initialize()`` when the environment says this is a multi-process
job:

* ``JAX_COORDINATOR_ADDRESS`` (``host:port`` of process 0) together with ``JAX_NUM_PROCESSES``
  and ``JAX_PROCESS_ID`` -- the generic launch; or
* SLURM (``SLURM_NTASKS`` > 1 inside ``srun``), Open MPI (``OMPI_COMM_WORLD_SIZE`` > 1), or a
  TPU pod slice, all of which jax auto-detects; or
* ``PREFMMT_DISTRIBUTED=1`` to force the call (jax then auto-detects the cluster).

Every process runs the same command with the same config.  ``run_mesh()`` then spans all global
devices; ``shard_runs`` builds the global arrays from each process's (identical) host copy, and
``unpad`` all-gathers results so every process sees every run (only process 0 writes result files:
see ``is_main_process``).  Example with two hosts of 8 GPUs::

    JAX_COORDINATOR_ADDRESS=host0:1234 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=0 \\
        python -m prefmmt_jax.table1.cli            # on host0
    JAX_COORDINATOR_ADDRESS=host0:1234 JAX_NUM_PROCESSES=2 JAX_PROCESS_ID=1 \\
        python -m prefmmt_jax.table1.cli            # on host1
"""
from __future__ import annotations

import os
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

RUNS_AXIS = "runs"

_DISTRIBUTED_STARTED = False


# --------------------------------------------------------------------------- multi-host
def distributed_requested(environ=None) -> bool:
    """True when the environment describes a multi-process job (see the module docstring)."""
    env = os.environ if environ is None else environ
    if env.get("PREFMMT_DISTRIBUTED", "") == "1":
        return True
    if env.get("JAX_COORDINATOR_ADDRESS"):
        return True
    for var in ("SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE"):
        try:
            if int(env.get(var, "1")) > 1:
                return True
        except ValueError:
            pass
    return False


def maybe_initialize_distributed(environ=None) -> bool:
    """Call ``jax.distributed.initialize()`` once if this is a multi-process job; return whether it is."""
    global _DISTRIBUTED_STARTED
    if _DISTRIBUTED_STARTED:
        return True
    env = os.environ if environ is None else environ
    if not distributed_requested(env):
        return False
    kwargs = {}
    if env.get("JAX_COORDINATOR_ADDRESS"):
        kwargs["coordinator_address"] = env["JAX_COORDINATOR_ADDRESS"]
        if env.get("JAX_NUM_PROCESSES"):
            kwargs["num_processes"] = int(env["JAX_NUM_PROCESSES"])
        if env.get("JAX_PROCESS_ID"):
            kwargs["process_id"] = int(env["JAX_PROCESS_ID"])
    jax.distributed.initialize(**kwargs)
    _DISTRIBUTED_STARTED = True
    return True


def is_main_process() -> bool:
    """Process 0 writes files; the others only compute."""
    return jax.process_index() == 0


# --------------------------------------------------------------------------- mesh and placement
def run_mesh(devices: Sequence[Any] | None = None) -> Mesh:
    """A 1-D mesh over ``devices`` (default: every global device) with the axis ``'runs'``."""
    devs = list(jax.devices() if devices is None else devices)
    if not devs:
        raise ValueError("run_mesh needs at least one device")
    return Mesh(np.asarray(devs, dtype=object), (RUNS_AXIS,))


def mesh_size(mesh: Mesh) -> int:
    return int(mesh.devices.size)


def _leading_dim(tree) -> int:
    leaves = jax.tree_util.tree_leaves(tree)
    if not leaves:
        raise ValueError("pad_runs: the tree has no array leaves")
    dims = {int(np.shape(leaf)[0]) if np.ndim(leaf) else -1 for leaf in leaves}
    if len(dims) != 1 or -1 in dims:
        raise ValueError(f"pad_runs: every leaf needs the same leading run axis, got sizes {sorted(dims)}")
    return dims.pop()


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def pad_runs(tree, n_devices: int):
    """Pad the leading run axis to a multiple of ``n_devices`` by repeating the last run.

    Returns ``(padded_tree, n_real)``.  Repeating a real run (instead of zeros) keeps the padded
    lanes numerically valid: a zero PRNG key or zero std could produce NaN and slow XLA down.
    """
    if n_devices < 1:
        raise ValueError(f"pad_runs: n_devices must be >= 1, got {n_devices}")
    n_real = _leading_dim(tree)
    n_pad = (-n_real) % n_devices
    if n_pad == 0:
        return tree, n_real

    def pad(x):
        if isinstance(x, np.ndarray):
            return np.concatenate([x, np.repeat(x[-1:], n_pad, axis=0)], axis=0)
        tail = jnp.repeat(x[-1:], n_pad, axis=0)
        return jnp.concatenate([x, tail], axis=0)

    return jax.tree_util.tree_map(pad, tree), n_real


def runs_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(RUNS_AXIS))


def replicated_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def _place(x, sharding: NamedSharding):
    if jax.process_count() == 1:
        return jax.device_put(x, sharding)
    # Multi-host: every process holds the full (identical) host copy; build the global array
    # from the slices this process's devices own.
    if _is_key(x):
        data = _place(jax.random.key_data(x), sharding)
        return jax.jit(jax.random.wrap_key_data, out_shardings=sharding)(data)
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])


def shard_runs(tree, mesh: Mesh):
    """Place every leaf with its leading (run) axis split over the mesh.  R must divide evenly."""
    n = mesh_size(mesh)
    r = _leading_dim(tree)
    if r % n:
        raise ValueError(f"shard_runs: {r} runs do not split over {n} devices; call pad_runs first")
    sharding = runs_sharding(mesh)
    return jax.tree_util.tree_map(lambda x: _place(x, sharding), tree)


def replicate(tree, mesh: Mesh):
    """Place every leaf whole on every device of the mesh (shared data: the dataset)."""
    sharding = replicated_sharding(mesh)
    return jax.tree_util.tree_map(lambda x: _place(x, sharding), tree)


def _gather(x):
    if jax.process_count() == 1 or not isinstance(x, jax.Array) or x.is_fully_addressable:
        return x
    from jax.experimental import multihost_utils
    return multihost_utils.process_allgather(x, tiled=True)


def unpad(tree, n_real: int):
    """Drop the padded runs (and, on several hosts, gather the run axis to every process)."""
    return jax.tree_util.tree_map(lambda x: _gather(x)[:n_real], tree)


# --------------------------------------------------------------------------- one-call helper
def run_sharded(fn: Callable, runs_tree, shared_tree=None, *, mesh: Mesh | None = None,
                jitted: Callable | None = None):
    """``fn(runs_tree, shared_tree)`` with the run axis sharded, padded and unpadded.

    ``fn`` must be vmapped over the leading axis of ``runs_tree`` (and of every output leaf).
    ``jitted`` lets a caller pass an already-jitted ``fn`` so repeated calls reuse the compile.
    """
    mesh = run_mesh() if mesh is None else mesh
    padded, n_real = pad_runs(runs_tree, mesh_size(mesh))
    runs_on_devices = shard_runs(padded, mesh)
    shared_on_devices = None if shared_tree is None else replicate(shared_tree, mesh)
    call = jax.jit(fn) if jitted is None else jitted
    out = call(runs_on_devices, shared_on_devices)
    return unpad(out, n_real)
