"""Dataset build wall-clock (full preset on the GPU) and rollout throughput: the fused
``lax.scan`` collector vs a per-step jitted loop, measured in the same run.

    python experiments/bench_datasets.py                  # GPU: full preset, hopper + walker2d + MetaWorld
    python experiments/bench_datasets.py --quick          # CPU smoke: `test` preset, hopper + drawer-open
    python experiments/bench_datasets.py --out DIR        # keep the data (default: a temp dir)

Prints per-piece seconds (from the build manifest) and one JSON line at the end.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run from a checkout

import jax
import jax.numpy as jnp

from prefmmt_jax.envs.wrappers import AutoReset, EpisodeLimit, VmapWrapper
from prefmmt_jax.generate import api
from prefmmt_jax.generate.locomotion import make_task_env
from prefmmt_jax.generate.manifest import Manifest
from prefmmt_jax.generate.presets import get_preset
from prefmmt_jax.rl import sac
from prefmmt_jax.rl.networks import TanhGaussianPolicy


def rollout_throughput(task: str, preset, n_steps: int):
    """(fused env-steps/s, per-step env-steps/s) for the dataset collector's lane count."""
    loco = preset.locomotion
    env = make_task_env(task, loco.episode_length)
    lanes = loco.rollout_envs
    actor = TanhGaussianPolicy(hidden_dims=loco.sac.hidden_dims, action_dim=env.action_size)
    params = actor.init_params(jax.random.PRNGKey(0), env.observation_size)
    reset, rollout = sac.make_rollout_fn(env, loco.sac.hidden_dims, lanes, n_steps, loco.episode_length)
    carry = reset(jax.random.PRNGKey(1))
    carry, traj = rollout(params, carry, jnp.int32(sac.MODE_SAMPLE))
    jax.block_until_ready(traj["rewards"])
    t0 = time.perf_counter()
    carry, traj = rollout(params, carry, jnp.int32(sac.MODE_SAMPLE))
    jax.block_until_ready(traj["rewards"])
    fused = n_steps * lanes / (time.perf_counter() - t0)

    benv = VmapWrapper(AutoReset(EpisodeLimit(env, loco.episode_length)), batch_size=lanes)

    @jax.jit
    def one(state, key):
        act = actor.sample(params, state.obs, key)
        return benv.step(state, act)

    state = carry.env_state
    keys = jax.random.split(jax.random.PRNGKey(2), n_steps + 1)
    state = one(state, keys[0])
    jax.block_until_ready(state.obs)
    t0 = time.perf_counter()
    for k in keys[1:]:
        state = one(state, k)
    jax.block_until_ready(state.obs)
    base = n_steps * lanes / (time.perf_counter() - t0)
    return fused, base


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default=None)
    p.add_argument("--tasks", nargs="+", default=None)
    args = p.parse_args(argv)
    preset_name = "test" if args.quick else "full"
    preset = get_preset(preset_name)
    tasks = args.tasks or (["hopper-medium-replay", "drawer-open"] if args.quick else list(api.TABLE1_TASKS))
    fused, base = rollout_throughput("hopper", preset, 100 if args.quick else 1000)
    print(f"rollout hopper x{preset.locomotion.rollout_envs} lanes: fused {fused:.0f} env-steps/s vs "
          f"per-step {base:.0f} -> x{fused / base:.2f}", flush=True)
    out = args.out or tempfile.mkdtemp(prefix="prefmmt_bench_datasets_")
    start = time.perf_counter()
    api.build(preset_name, tasks, out, progress=True)
    total = time.perf_counter() - start
    manifest = Manifest(os.path.join(out, preset_name))
    pieces = {k: v.get("info", {}).get("seconds") for k, v in manifest.pieces.items()}
    for name, secs in pieces.items():
        print(f"  {name}: {secs}s")
    sizes = {}
    for name, entry in manifest.pieces.items():
        for rel in entry["outputs"]:
            if rel.endswith(".hdf5"):
                sizes[rel] = os.path.getsize(os.path.join(out, preset_name, rel))
    print(json.dumps({"backend": jax.default_backend(), "device": str(jax.devices()[0]), "preset": preset_name,
                      "tasks": tasks, "build_seconds": round(total, 1), "piece_seconds": pieces,
                      "hdf5_bytes": sizes, "rollout_fused_env_steps_per_s": round(fused, 1),
                      "rollout_baseline_env_steps_per_s": round(base, 1), "rollout_speedup": round(fused / base, 3),
                      "out": out}))


if __name__ == "__main__":
    main()
