"""AntMaze MJX throughput: merged walls + restricted contacts vs the naive one-box-per-cell,
every-pair baseline, measured in the same run; plus the time to build a dataset.

    python experiments/bench_antmaze.py            # GPU: 1024 and 4096 envs, medium and large
    python experiments/bench_antmaze.py --quick    # CPU smoke run: 8 envs, medium, few steps

Prints env-steps/s and compile seconds per configuration, the ratio optimised / naive, and one JSON
line of results at the end.
"""
from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp

from prefmmt_jax.envs.antmaze import make_antmaze

VARIANTS = {
    "optimised": {"walls": "merged", "contacts": "restricted"},
    "naive": {"walls": "naive", "contacts": "all"},
}
# Extra levers, measured on the GPU run only (not the defaults): cap the contacts kept per step, and
# wall contacts for the torso and feet only.
EXTRA_VARIANTS = {
    "optimised+cap32": {"walls": "merged", "contacts": "restricted", "max_contact_points": 32},
    "feet_and_torso": {"walls": "merged", "contacts": "feet_and_torso"},
}


def bench_env(maze: str, n_envs: int, n_steps: int, variant: str, seed: int = 0):
    env = make_antmaze(maze, eval_mode=False, **{**VARIANTS, **EXTRA_VARIANTS}[variant])

    def rollout(key):
        reset_key, act_key = jax.random.split(key)
        states = jax.vmap(env.reset)(jax.random.split(reset_key, n_envs))

        def body(s, k):
            actions = jax.random.uniform(k, (n_envs, env.action_size), minval=-1.0, maxval=1.0)
            s = jax.vmap(env.step)(s, actions)
            return s, s.obs[:, 0].mean()

        states, xs = jax.lax.scan(body, states, jax.random.split(act_key, n_steps))
        return xs

    fn = jax.jit(rollout)
    t0 = time.time()
    jax.block_until_ready(fn(jax.random.PRNGKey(seed)))
    compile_s = time.time() - t0
    t0 = time.time()
    out = jax.block_until_ready(fn(jax.random.PRNGKey(seed + 1)))
    run_s = time.time() - t0
    if not bool(jnp.all(jnp.isfinite(out))):
        raise RuntimeError(f"non-finite states in {maze}/{variant}")
    return {"maze": maze, "variant": variant, "n_envs": n_envs, "n_steps": n_steps,
            "compile_s": round(compile_s, 2), "steps_per_s": round(n_envs * n_steps / run_s, 1)}


def bench_dataset(preset_name: str):
    from prefmmt_jax.generate.antmaze import collect_dataset, get_preset

    preset = get_preset(preset_name)
    t0 = time.time()
    data, attrs = collect_dataset("antmaze-medium-diverse", preset, jax.random.PRNGKey(0), None, progress=False)
    return {"preset": preset_name, "transitions": int(data["rewards"].shape[0]),
            "seconds": round(time.time() - t0, 2)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny CPU smoke run")
    args = parser.parse_args(argv)
    if args.quick:
        mazes, batches, n_steps = ["medium"], [8], 5
    else:
        mazes, batches, n_steps = ["medium", "large"], [1024, 4096], 100
    results = []
    ratios = {}
    for maze in mazes:
        for n_envs in batches:
            row = {}
            for variant in list(VARIANTS) + ([] if args.quick else list(EXTRA_VARIANTS)):
                r = bench_env(maze, n_envs, n_steps, variant)
                print(f"{maze:6s} {variant:9s} envs={n_envs:5d} compile={r['compile_s']:7.1f}s "
                      f"env-steps/s={r['steps_per_s']:10.1f}", flush=True)
                results.append(r)
                row[variant] = r["steps_per_s"]
            ratio = row["optimised"] / row["naive"]
            ratios[f"{maze}@{n_envs}"] = round(ratio, 2)
            print(f"{maze:6s} envs={n_envs:5d} ratio optimised/naive = {ratio:.2f}x", flush=True)
    dataset = bench_dataset("test")  # random-action collection: 2 lanes x 1000 steps (Euler)
    print(f"dataset build (test preset, {dataset['transitions']} transitions): {dataset['seconds']:.1f}s", flush=True)
    print(json.dumps({"bench": "antmaze", "device": jax.devices()[0].platform, "quick": bool(args.quick),
                      "results": results, "ratio_optimised_over_naive": ratios, "dataset": dataset}))


if __name__ == "__main__":
    main()
