"""Agent-updates/s of vmapped IQL with the run axis sharded over 1, 2, 4, 8 devices.

    python experiments/bench_sharding.py            # GPU(s): 64 runs, paper-sized IQL (2x256, batch 256)
    python experiments/bench_sharding.py --quick    # CPU smoke run on 4 fake devices, tiny sizes

The total number of runs is fixed (strong scaling) and must divide by the largest device count;
the ratio is against 1 device measured in the same process.  A run = one IQL learner on its own
reward vector (as in Table 1: seeds x reward models); the dataset is replicated on every device.
The last line is one JSON object with the results.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="tiny CPU smoke run (4 fake devices)")
    p.add_argument("--runs", type=int, default=None, help="total runs (default 64; quick 8)")
    p.add_argument("--updates", type=int, default=None, help="updates per timed call (default 1000; quick 20)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--dataset_size", type=int, default=None)
    args = p.parse_args(argv)

    if args.quick and "XLA_FLAGS" not in os.environ:
        os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"   # before jax loads
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

    import jax
    import jax.numpy as jnp
    import numpy as np

    from prefmmt_jax import parallel as par
    from prefmmt_jax.rl import iql

    runs = args.runs or (8 if args.quick else 64)
    updates = args.updates or (20 if args.quick else 1000)
    n_data = args.dataset_size or (2_000 if args.quick else 200_000)
    hidden = (32, 32) if args.quick else (256, 256)
    batch = 32 if args.quick else 256
    obs_dim, act_dim = 11, 3                      # hopper

    rng = np.random.default_rng(0)
    shared = {"observations": rng.normal(size=(n_data, obs_dim)).astype(np.float32),
              "actions": np.clip(rng.normal(size=(n_data, act_dim)), -1, 1).astype(np.float32),
              "masks": np.ones(n_data, np.float32),
              "next_observations": rng.normal(size=(n_data, obs_dim)).astype(np.float32)}
    rewards = rng.normal(size=(runs, n_data)).astype(np.float32)
    config = iql.IQLConfig(hidden_dims=hidden, batch_size=batch, max_steps=1_000_000)
    hparams = iql.IQLHparams()

    counts = [n for n in (1, 2, 4, 8) if n <= len(jax.devices())]
    results = {}
    for n_dev in counts:
        mesh = par.run_mesh(jax.devices()[:n_dev])
        keys = jax.random.split(jax.random.PRNGKey(0), runs)
        states = iql.init_runs(keys, hparams, config, obs_dim, act_dim)
        (states, rew), n_real = par.pad_runs((states, jnp.asarray(rewards)), n_dev)
        states, rew = par.shard_runs((states, rew), mesh)
        data = dict(par.replicate(shared, mesh), rewards=rew)
        t0 = time.perf_counter()
        states, metrics = iql.update_runs(states, data, updates, per_run_keys=("rewards",))
        jax.block_until_ready(metrics)
        compile_s = time.perf_counter() - t0
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            states, metrics = iql.update_runs(states, data, updates, per_run_keys=("rewards",))
            jax.block_until_ready(metrics)
            times.append(time.perf_counter() - t0)
        best = min(times)
        rate = n_real * updates / best
        results[n_dev] = {"agent_updates_per_s": rate, "first_call_s": compile_s, "best_s": best,
                          "padded_runs": int(jax.tree_util.tree_leaves(rew)[0].shape[0])}
        print(f"{n_dev} device(s): {rate:,.0f} agent-updates/s ({runs} runs x {updates} updates in "
              f"{best:.3f} s; first call {compile_s:.1f} s)", flush=True)
    base = results[1]["agent_updates_per_s"]
    for n_dev, r in results.items():
        r["ratio_vs_1_device"] = r["agent_updates_per_s"] / base
        print(f"  {n_dev} device(s) / 1 device: {r['ratio_vs_1_device']:.2f}x")
    out = {"bench": "sharding", "device": str(jax.devices()[0].device_kind), "platform": jax.default_backend(),
           "runs": runs, "updates_per_call": updates, "hidden": list(hidden), "batch": batch,
           "dataset_size": n_data, "quick": bool(args.quick),
           "results": {str(k): v for k, v in results.items()}}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
