"""What Table 1's MetaWorld evaluation gains from worker processes: one evaluation point of
``--runs`` x ``--episodes`` episodes through the runner's `RunEvaluator`, its batch in one process
(the baseline) against worker processes of consecutive lanes (what the runner picks with more than
two cores: one per core, ``--cores`` of them), in the same run, with untrained IQL actors of the runner's size. Each way is timed
warm (its batch made and one rollout done first); the scores must be the same both ways.

    python experiments/bench_metaworld_eval.py                          # IQL's column: 5 runs x 10 episodes, 500 steps
    python experiments/bench_metaworld_eval.py --runs 40                # a row's IQL and CPL runs
    python experiments/bench_metaworld_eval.py --quick                  # 2 runs x 2 episodes, 50 steps

The last line printed is one JSON object with every number.
"""
from __future__ import annotations

import argparse
import json
import time
import types

import jax
import jax.numpy as jnp
import numpy as np

from prefmmt_jax.envs import metaworld
from prefmmt_jax.rl import iql
from prefmmt_jax.table1 import stages


def time_rollout(task: str, runs: int, episodes: int, max_steps, cores: int):
    actor = iql.actor_def(iql.IQLConfig(hidden_dims=(256, 256)), metaworld.ACT_DIM)
    params = jax.vmap(lambda k: actor.init(k, jnp.zeros((1, metaworld.OBS_DIM)))["params"])(
        jax.random.split(jax.random.PRNGKey(0), runs))
    keys = jax.random.split(jax.random.PRNGKey(1), runs)
    cfg = types.SimpleNamespace(eval_max_steps=max_steps)
    data = types.SimpleNamespace(spec=types.SimpleNamespace(name=task), reference_source="d4rl", reference_path=None)
    real = metaworld.available_cores
    metaworld.available_cores = lambda: cores        # how many cores the runner believes it has
    evaluator = stages.RunEvaluator(cfg, data, stages.evaluation_policy(actor), episodes)
    try:
        t0 = time.perf_counter()
        evaluator.rollout(params, keys)              # makes the batch (and its workers), compiles the policy
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = evaluator.rollout(params, keys)
        warm = time.perf_counter() - t0
        how = evaluator._batch.vectorization
        workers = len(getattr(evaluator._batch.vec, "chunks", [None]))
    finally:
        evaluator.close()
        metaworld.available_cores = real
    return {"first_s": first, "warm_s": warm, "vectorization": how, "workers": workers,
            "env_steps": int(np.sum(out["lengths"])), "returns": out["returns"]}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--task", default="drawer-open")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--max_steps", type=int, default=None, help="None: the full 500 steps")
    p.add_argument("--cores", type=int, default=None,
                   help="the cores the runner counts (default: this machine's; at least 3, else it keeps one process)")
    args = p.parse_args(argv)
    if args.quick:
        args.runs, args.episodes, args.max_steps = 2, 2, 50
    cores = max(args.cores or metaworld.available_cores(), 3)
    one = time_rollout(args.task, args.runs, args.episodes, args.max_steps, cores=1)
    spread = time_rollout(args.task, args.runs, args.episodes, args.max_steps, cores=cores)
    same = one["returns"].tobytes() == spread["returns"].tobytes()
    row = {"task": args.task, "runs": args.runs, "episodes": args.episodes, "max_steps": args.max_steps,
           "machine_cores": metaworld.available_cores(), "workers": spread["workers"],
           "one_process_s": one["warm_s"], "workers_s": spread["warm_s"],
           "workers_over_one": spread["warm_s"] / one["warm_s"],
           "first_s": {"one_process": one["first_s"], "workers": spread["first_s"]},
           "env_steps": one["env_steps"], "same_returns": same}
    print(f"{args.task}: {args.runs} runs x {args.episodes} episodes ({one['env_steps']} env steps): one process "
          f"{one['warm_s']:.1f} s, {spread['workers']} workers {spread['warm_s']:.1f} s (x{row['workers_over_one']:.2f}) "
          f"on {row['machine_cores']} cores; same returns: {same}")
    print(json.dumps(row))
    if not same:
        raise SystemExit("the worker processes gave other returns than one process")
    return row


if __name__ == "__main__":
    main()
