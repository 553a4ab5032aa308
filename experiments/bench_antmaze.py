"""AntMaze MJX throughput: merged walls + restricted contacts vs the naive one-box-per-cell,
every-pair baseline, measured in the same run; plus the time to build a dataset.

    python experiments/bench_antmaze.py            # GPU: 1024 and 4096 envs, medium and large
    python experiments/bench_antmaze.py --quick    # CPU smoke run: 8 envs, medium, few steps
    python experiments/bench_antmaze.py --batches 4096 --variants optimised naive --dataset-preset full

`--dataset-preset full` times the collection of D4RL's 1M transitions (1000 lanes x 1000 steps, RK4,
planner + goal-reacher network + noise) with a freshly initialised goal reacher: the same compute as
a trained one; the low-level SAC training that precedes it is timed by bench_sac.py, not here.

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
    print(f"{maze:6s} {variant:9s} envs={n_envs:5d} compiling + first call ...", flush=True)
    t0 = time.time()
    jax.block_until_ready(fn(jax.random.PRNGKey(seed)))
    compile_s = time.time() - t0
    print(f"{maze:6s} {variant:9s} envs={n_envs:5d} first call (compile) {compile_s:.1f}s", flush=True)
    t0 = time.time()
    out = jax.block_until_ready(fn(jax.random.PRNGKey(seed + 1)))
    run_s = time.time() - t0
    if not bool(jnp.all(jnp.isfinite(out))):
        raise RuntimeError(f"non-finite states in {maze}/{variant}")
    return {"maze": maze, "variant": variant, "n_envs": n_envs, "n_steps": n_steps,
            "compile_s": round(compile_s, 2), "steps_per_s": round(n_envs * n_steps / run_s, 1)}


def bench_dataset(preset_name: str):
    from prefmmt_jax.generate.antmaze import POLICY_OBS_SIZE, collect_dataset, get_preset
    from prefmmt_jax.rl.networks import TanhGaussianPolicy

    preset = get_preset(preset_name)
    params = None
    if preset.controller == "sac":
        params = TanhGaussianPolicy(hidden_dims=tuple(preset.sac.hidden_dims), action_dim=8).init_params(
            jax.random.PRNGKey(7), POLICY_OBS_SIZE)
    t0 = time.time()
    data, attrs = collect_dataset("antmaze-medium-diverse", preset, jax.random.PRNGKey(0), params, progress=False)
    return {"preset": preset_name, "transitions": int(data["rewards"].shape[0]),
            "seconds": round(time.time() - t0, 2), "collect_seconds": attrs["collect_seconds"]}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny CPU smoke run")
    parser.add_argument("--mazes", nargs="+", default=None, choices=["medium", "large"])
    parser.add_argument("--batches", nargs="+", type=int, default=None)
    parser.add_argument("--variants", nargs="+", default=None, choices=list(VARIANTS) + list(EXTRA_VARIANTS),
                        help="must include 'optimised' and 'naive' for the ratio")
    parser.add_argument("--dataset-preset", default=None, choices=["test", "tiny", "full"])
    args = parser.parse_args(argv)
    if args.quick:
        mazes, batches, n_steps, variants = ["medium"], [8], 5, list(VARIANTS)
    else:
        mazes, batches, n_steps = ["medium", "large"], [1024, 4096], 100
        variants = list(VARIANTS) + list(EXTRA_VARIANTS)
    mazes, batches, variants = args.mazes or mazes, args.batches or batches, args.variants or variants
    if not {"optimised", "naive"} <= set(variants):
        parser.error("--variants must include optimised and naive (the ratio's two sides)")
    dataset_preset = args.dataset_preset or "test"
    print(f"device: {jax.devices()[0].device_kind}; jax {jax.__version__}", flush=True)
    results = []
    ratios = {}
    for maze in mazes:
        for n_envs in batches:
            row = {}
            for variant in variants:
                r = bench_env(maze, n_envs, n_steps, variant)
                print(f"{maze:6s} {variant:9s} envs={n_envs:5d} compile={r['compile_s']:7.1f}s "
                      f"env-steps/s={r['steps_per_s']:10.1f}", flush=True)
                results.append(r)
                row[variant] = r["steps_per_s"]
            ratio = row["optimised"] / row["naive"]
            ratios[f"{maze}@{n_envs}"] = round(ratio, 2)
            print(f"{maze:6s} envs={n_envs:5d} ratio optimised/naive = {ratio:.2f}x", flush=True)
    dataset = bench_dataset(dataset_preset)
    print(f"dataset collection ({dataset_preset} preset, {dataset['transitions']} transitions): "
          f"{dataset['seconds']:.1f}s", flush=True)
    print(json.dumps({"bench": "antmaze", "device": jax.devices()[0].platform, "quick": bool(args.quick),
                      "results": results, "ratio_optimised_over_naive": ratios, "dataset": dataset}))


if __name__ == "__main__":
    main()
