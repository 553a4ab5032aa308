"""AntMaze MJX throughput: the default physics (one box per wall cell + MJX's exact broad phase,
ant-only contacts) vs the naive one-box-per-cell, every-pair baseline, measured in the same run;
plus the time to build a dataset.

    python experiments/bench_antmaze.py            # GPU: 1024 and 4096 envs, medium and large
    python experiments/bench_antmaze.py --quick    # CPU smoke run: 8 envs, medium, few steps
    python experiments/bench_antmaze.py --batches 4096 --variants optimised naive --dataset-preset full
    python experiments/bench_antmaze.py --isolate 150 --steps 20 ...   # each row in its own process
    python experiments/bench_antmaze.py --goal-reacher full --max-chunks 4     # low-level SAC time

Each row reports trace + lower, XLA compile and the first call separately (AOT), then times a
second call. ``--isolate S`` runs every row in a child process killed after S seconds, so a row
whose compile or run does not finish still leaves the others (and says that it timed out).

`--dataset-preset full` times the collection of D4RL's 1M transitions (1000 lanes x 1000 steps, RK4,
planner + goal-reacher network + noise) with a freshly initialised goal reacher: the same compute as
a trained one; the low-level SAC training that precedes it is timed by bench_sac.py, not here.

Prints env-steps/s and compile seconds per configuration, the ratio optimised / naive, and one JSON
line of results at the end.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from prefmmt_jax.envs.antmaze import make_antmaze
from prefmmt_jax.generate.antmaze import get_preset

VARIANTS = {
    "optimised": {"walls": "cells", "contacts": "restricted"},      # the defaults (line search 8)
    "naive": {"walls": "naive", "contacts": "all", "solver": {"ls_iterations": None}},  # + the XML's 50
}
# Other levers (not the defaults): long merged boxes without a broad phase (the default before 6b4e8bf),
# fewer solver iterations (changes the physics a little), Euler at 4x the frames, contact caps.
EXTRA_VARIANTS = {
    "merged": {"walls": "merged", "contacts": "restricted"},
    "cells+ls50": {"walls": "cells", "contacts": "restricted", "solver": {"ls_iterations": None}},  # the default before 7c3ddd9
    "cells+it4": {"walls": "cells", "contacts": "restricted", "solver": {"iterations": 4, "ls_iterations": 8}},
    "cells+euler": {"walls": "cells", "contacts": "restricted", "integrator": "euler"},
    "optimised+cap32": {"walls": "cells", "contacts": "restricted", "max_contact_points": 32},
    "feet_and_torso": {"walls": "cells", "contacts": "feet_and_torso"},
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

    tag = f"{maze:6s} {variant:15s} envs={n_envs:5d}"
    t0 = time.time()
    lowered = jax.jit(rollout).lower(jax.random.PRNGKey(seed))
    lower_s = time.time() - t0
    print(f"{tag} lowered in {lower_s:.1f}s; compiling ...", flush=True)
    t0 = time.time()
    compiled = lowered.compile()
    compile_s = time.time() - t0
    print(f"{tag} compiled in {compile_s:.1f}s; first call ...", flush=True)
    t0 = time.time()
    jax.block_until_ready(compiled(jax.random.PRNGKey(seed)))
    first_s = time.time() - t0
    print(f"{tag} first call {first_s:.1f}s; timed call ...", flush=True)
    t0 = time.time()
    out = jax.block_until_ready(compiled(jax.random.PRNGKey(seed + 1)))
    run_s = time.time() - t0
    if not bool(jnp.all(jnp.isfinite(out))):
        raise RuntimeError(f"non-finite states in {maze}/{variant}")
    return {"maze": maze, "variant": variant, "n_envs": n_envs, "n_steps": n_steps,
            "lower_s": round(lower_s, 2), "compile_s": round(compile_s, 2), "first_call_s": round(first_s, 2),
            "steps_per_s": round(n_envs * n_steps / run_s, 1)}


def bench_env_isolated(maze: str, n_envs: int, n_steps: int, variant: str, timeout_s: float):
    """``bench_env`` in a child process, killed after ``timeout_s`` (its progress lines pass through)."""
    cmd = [sys.executable, os.path.abspath(__file__), "--one", maze, str(n_envs), str(n_steps), variant]
    t0 = time.time()
    try:
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, timeout=timeout_s)
        lines = proc.stdout.splitlines()
    except subprocess.TimeoutExpired as err:
        out = err.stdout.decode() if isinstance(err.stdout, bytes) else (err.stdout or "")
        print(out, end="", flush=True)
        return {"maze": maze, "variant": variant, "n_envs": n_envs, "n_steps": n_steps, "steps_per_s": None,
                "timed_out_after_s": round(time.time() - t0, 1), "last_progress": (out.strip().splitlines() or [""])[-1]}
    for line in lines[:-1]:
        print(line, flush=True)
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"{maze}/{variant} child failed (rc {proc.returncode})")
    return json.loads(lines[-1])


def bench_dataset(preset_name: str):
    from prefmmt_jax.generate.antmaze import POLICY_OBS_SIZE, collect_dataset
    from prefmmt_jax.rl.networks import TanhGaussianPolicy

    preset = get_preset(preset_name)
    params = None
    if preset.controller == "sac":
        params = TanhGaussianPolicy(hidden_dims=tuple(preset.sac.hidden_dims), action_dim=8).init_params(
            jax.random.PRNGKey(7), POLICY_OBS_SIZE)
    t0 = time.time()
    data, attrs = collect_dataset("antmaze-medium-diverse", preset, jax.random.PRNGKey(0), params, progress=True)
    return {"preset": preset_name, "transitions": int(data["rewards"].shape[0]),
            "seconds": round(time.time() - t0, 2), "collect_seconds": attrs["collect_seconds"]}


def bench_goal_reacher(preset_name: str, max_chunks: int = None):
    """Wall-clock of the low-level SAC (``GoalReachingAnt``, open floor) and its eval return, against
    the freshly initialised actor's return measured in the same run (the ratio's baseline)."""
    from prefmmt_jax.generate.antmaze import GoalReachingAnt
    from prefmmt_jax.rl import sac as sac_lib

    preset = get_preset(preset_name)
    if preset.controller != "sac":
        raise SystemExit(f"--goal-reacher {preset_name}: that preset has no low-level SAC "
                         f"(controller {preset.controller!r}); use tiny or full")
    n_chunks = min(preset.sac_chunks, max_chunks or preset.sac_chunks)
    env = GoalReachingAnt(physics=preset.physics(), episode_length=preset.goal_episode_length)
    evaluate = sac_lib.make_evaluator(env, preset.sac, n_episodes=16, key=jax.random.PRNGKey(11))
    init = sac_lib.init_sac(env, preset.sac, preset.sac_hparams, jax.random.PRNGKey(12))
    untrained = float(np.mean(evaluate(init.actor_params)))
    print(f"goal reacher ({preset_name}): untrained actor eval return {untrained:.1f}; training "
          f"{n_chunks} chunks ...", flush=True)
    t0 = time.time()

    def report(state, rec):
        chunk = rec.env_steps // preset.sac.steps_per_chunk  # rec.index counts checkpoints, not chunks
        print(f"  chunk {chunk}/{n_chunks}: {time.time() - t0:7.1f}s, {rec.transitions} transitions, "
              f"{rec.updates} updates, eval return {rec.eval_return:.1f}", flush=True)

    _, records, _ = sac_lib.train_sac(env, preset.sac, preset.sac_hparams, jax.random.PRNGKey(13), n_chunks=n_chunks,
                                      checkpoint_every=max(1, n_chunks // 4), evaluate=evaluate,
                                      on_checkpoint=report, progress=True, desc="goal reacher SAC")
    seconds = time.time() - t0
    best = max(r.eval_return for r in records)
    print(f"goal reacher: {seconds:.1f}s for {records[-1].transitions} transitions; best eval return {best:.1f} "
          f"vs {untrained:.1f} untrained", flush=True)
    return {"preset": preset_name, "chunks": n_chunks, "seconds": round(seconds, 1),
            "transitions": records[-1].transitions, "updates": records[-1].updates,
            "untrained_eval_return": round(untrained, 2), "best_eval_return": round(best, 2),
            "eval_returns": [round(r.eval_return, 2) for r in records]}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny CPU smoke run")
    parser.add_argument("--mazes", nargs="+", default=None, choices=["medium", "large"])
    parser.add_argument("--batches", nargs="+", type=int, default=None)
    parser.add_argument("--variants", nargs="+", default=None, choices=list(VARIANTS) + list(EXTRA_VARIANTS),
                        help="must include 'optimised' and 'naive' for the ratio")
    parser.add_argument("--dataset-preset", default=None, choices=["test", "tiny", "full"])
    parser.add_argument("--steps", type=int, default=None, help="env steps per timed rollout (default 100)")
    parser.add_argument("--isolate", type=float, default=None, metavar="SECONDS",
                        help="run each row in a child process killed after SECONDS")
    parser.add_argument("--skip-dataset", action="store_true", help="env rows only")
    parser.add_argument("--dataset-only", action="store_true", help="the dataset collection only")
    parser.add_argument("--goal-reacher", default=None, choices=["tiny", "full"],
                        help="instead: train that preset's low-level SAC goal reacher and time it")
    parser.add_argument("--max-chunks", type=int, default=None, help="cap the goal reacher's SAC chunks")
    parser.add_argument("--one", nargs=4, metavar=("MAZE", "ENVS", "STEPS", "VARIANT"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.one:  # child of --isolate: one row, its JSON on the last line
        maze, n_envs, n_steps, variant = args.one
        print(json.dumps(bench_env(maze, int(n_envs), int(n_steps), variant)), flush=True)
        return
    if args.goal_reacher:
        print(f"device: {jax.devices()[0].device_kind}; jax {jax.__version__}", flush=True)
        print(json.dumps({"bench": "antmaze_goal_reacher", "device": jax.devices()[0].platform,
                          **bench_goal_reacher(args.goal_reacher, args.max_chunks)}))
        return
    if args.quick:
        mazes, batches, n_steps, variants = ["medium"], [8], 5, list(VARIANTS)
    else:
        mazes, batches, n_steps = ["medium", "large"], [1024, 4096], 100
        variants = list(VARIANTS) + list(EXTRA_VARIANTS)
    mazes, batches, variants = args.mazes or mazes, args.batches or batches, args.variants or variants
    n_steps = args.steps or n_steps
    if not args.dataset_only and not {"optimised", "naive"} <= set(variants):
        parser.error("--variants must include optimised and naive (the ratio's two sides)")
    dataset_preset = args.dataset_preset or "test"
    print(f"device: {jax.devices()[0].device_kind}; jax {jax.__version__}", flush=True)
    results = []
    ratios = {}
    for maze in ([] if args.dataset_only else mazes):
        for n_envs in batches:
            row = {}
            for variant in variants:
                if args.isolate:
                    r = bench_env_isolated(maze, n_envs, n_steps, variant, args.isolate)
                else:
                    r = bench_env(maze, n_envs, n_steps, variant)
                if r["steps_per_s"] is None:
                    print(f"{maze:6s} {variant:15s} envs={n_envs:5d} TIMED OUT after {r['timed_out_after_s']}s "
                          f"(last: {r['last_progress']!r})", flush=True)
                else:
                    print(f"{maze:6s} {variant:15s} envs={n_envs:5d} lower={r['lower_s']:6.1f}s "
                          f"compile={r['compile_s']:7.1f}s first={r['first_call_s']:6.1f}s "
                          f"env-steps/s={r['steps_per_s']:10.1f}", flush=True)
                results.append(r)
                row[variant] = r["steps_per_s"]
            if row["optimised"] and row["naive"]:
                ratio = row["optimised"] / row["naive"]
                ratios[f"{maze}@{n_envs}"] = round(ratio, 2)
                print(f"{maze:6s} envs={n_envs:5d} ratio optimised/naive = {ratio:.2f}x", flush=True)
            else:
                ratios[f"{maze}@{n_envs}"] = None
                print(f"{maze:6s} envs={n_envs:5d} ratio optimised/naive: n/a (a side timed out)", flush=True)
            if row.get("optimised") and row.get("cells+ls50"):  # the line-search lever alone
                print(f"{maze:6s} envs={n_envs:5d} ratio optimised/cells+ls50 = "
                      f"{row['optimised'] / row['cells+ls50']:.2f}x", flush=True)
    dataset = None
    if not args.skip_dataset:
        dataset = bench_dataset(dataset_preset)
        print(f"dataset collection ({dataset_preset} preset, {dataset['transitions']} transitions): "
              f"{dataset['seconds']:.1f}s", flush=True)
    print(json.dumps({"bench": "antmaze", "device": jax.devices()[0].platform, "quick": bool(args.quick),
                      "results": results, "ratio_optimised_over_naive": ratios, "dataset": dataset}))


if __name__ == "__main__":
    main()
