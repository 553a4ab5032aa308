"""Benchmark: MJX hopper / walker2d env-steps/s and compile time vs batch size and solver settings.

Every measurement steps ``VmapWrapper(AutoReset(EpisodeLimit(env)))`` with uniform random actions
(auto-reset included, as in data collection). Two ways to drive it:
  * ``naive``: the baseline -- a Python loop calling a jitted batched ``step`` once per control
    step, the XML's solver settings (``xml``);
  * ``scan``: one jitted ``lax.scan`` over ``--steps`` control steps (actions drawn inside).
Ratios are against the naive baseline measured in the same run, same env and batch size.

Solver presets (``MjxSolverConfig``): ``xml`` keeps the XML (Newton, 100 iterations, 50
line-search, RK4: the naive baseline); ``default`` is the library's default, the XML with 8
line-search steps (the same trajectories, see ``MjxSolverConfig``), and is what the parity test
checks; ``it4`` (Newton 4 / ls 8), ``cg4``
(CG 4 / ls 8), ``it4_floor`` (+ robot-floor contacts only) keep RK4; ``it4_floor_euler`` also
switches RK4 -> Euler (4x fewer force evaluations, but CHANGES the physics: not for data).

Usage (GPU): ``python experiments/bench_mjx_envs.py`` (lean plan, both envs, ~10 compiles);
``--plan full`` sweeps every preset at every batch size; ``--quick`` is a tiny CPU smoke run;
``--metaworld`` measures SyncVectorEnv vs AsyncVectorEnv for the CPU MetaWorld batch.
``--impl jax warp`` adds scan rows on MJX's Warp backend (needs the ``warp-lang`` package: the
``warp`` extra); the naive baseline always runs on the JAX backend.
Prints one JSON line at the end.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

PRESETS = {
    "xml": dict(ls_iterations=None),
    "default": {},
    "it4": dict(solver="newton", iterations=4, ls_iterations=8),
    "cg4": dict(solver="cg", iterations=4, ls_iterations=8),
    "it4_floor": dict(solver="newton", iterations=4, ls_iterations=8, contacts="floor_only"),
    "it4_floor_euler": dict(solver="newton", iterations=4, ls_iterations=8, contacts="floor_only",
                            integrator="euler"),
}


def build(env_name, preset, impl, batch):
    from prefmmt_jax.envs import AutoReset, EpisodeLimit, MjxSolverConfig, VmapWrapper
    from prefmmt_jax.envs.locomotion import make_locomotion

    lanes = dict(warp_lanes=batch) if impl == "warp" else {}
    base = make_locomotion(env_name, solver=MjxSolverConfig(impl=impl, **PRESETS[preset], **lanes))
    return base, VmapWrapper(AutoReset(EpisodeLimit(base)), batch_size=batch)


def measure(env_name, preset, batch, mode, steps, reps, impl):
    import jax
    import jax.numpy as jnp

    base, env = build(env_name, preset, impl, batch)
    act = base.action_size
    reset = jax.jit(env.reset)
    t0 = time.perf_counter()
    state = jax.block_until_ready(reset(jax.random.PRNGKey(0)))
    reset_compile = time.perf_counter() - t0

    if mode == "naive":
        step = jax.jit(env.step)
        actions_key = jax.random.PRNGKey(1)

        def run(state, key):
            for _ in range(steps):
                key, k = jax.random.split(key)
                state = step(state, jax.random.uniform(k, (batch, act), minval=-1.0, maxval=1.0))
            return state, key
    else:
        @jax.jit
        def run(state, key):
            def body(carry, _):
                s, k = carry
                k, ka = jax.random.split(k)
                s = env.step(s, jax.random.uniform(ka, (batch, act), minval=-1.0, maxval=1.0))
                return (s, k), None

            return jax.lax.scan(body, (state, key), None, length=steps)[0]
        actions_key = jax.random.PRNGKey(1)

    t0 = time.perf_counter()
    state, key = run(state, actions_key)
    jax.block_until_ready(state.obs)
    first = time.perf_counter() - t0
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        state, key = run(state, key)
        jax.block_until_ready(state.obs)
        times.append(time.perf_counter() - t0)
    best = min(times)
    finite = bool(jnp.all(jnp.isfinite(state.obs)))
    return {"env": env_name, "preset": preset, "batch": batch, "mode": mode, "impl": impl,
            "steps_per_call": steps, "env_steps_per_s": batch * steps / best,
            "physics_steps_per_s": batch * steps * base.n_frames / best,
            "compile_s": max(first - best, 0.0), "reset_compile_s": reset_compile,
            "call_s": best, "finite": finite}


def plan(args):
    """(env, preset, batch, mode, impl) rows: the naive baseline on the JAX backend, scan rows on each
    of ``--impl``."""
    return [(env_name, preset, batch, mode, "jax" if mode == "naive" else impl)
            for env_name, preset, batch, mode in _rows(args)
            for impl in (["jax"] if mode == "naive" else args.impl)]


def _rows(args):
    if args.quick:
        return [("hopper", "xml", args.batch_sizes[0], "naive"),
                ("hopper", "it4_floor", args.batch_sizes[0], "scan")]
    runs = []
    big = max(args.batch_sizes)
    for env_name in args.envs:
        mid = sorted(args.batch_sizes)[len(args.batch_sizes) // 2]
        runs.append((env_name, "xml", mid, "naive"))
        if args.plan == "full":
            for b in args.batch_sizes:
                for p in args.presets:
                    runs.append((env_name, p, b, "scan"))
        else:
            for b in sorted(args.batch_sizes):
                runs.append((env_name, "default", b, "scan"))
            for p in args.presets:
                if p != "default":
                    runs.append((env_name, p, big, "scan"))
            if env_name != args.envs[0]:   # walker2d: fewer cheap presets in the lean plan
                runs = [r for r in runs if not (r[0] == env_name and r[1] in ("cg4", "it4_floor_euler"))]
    return runs


def bench_metaworld(n_envs_list, steps):
    import numpy as np
    from prefmmt_jax.envs.metaworld import MetaWorldBatch

    out = []
    for n in n_envs_list:
        row = {"n_envs": n}
        for vec in ("sync", "async"):
            batch = MetaWorldBatch("drawer-open", n_envs=n, seed=0, vectorization=vec)
            batch.reset(seed=0)
            rng = np.random.default_rng(0)
            t0 = time.perf_counter()
            for _ in range(steps):
                batch.step(rng.uniform(-1, 1, (n, 4)))
            dt = time.perf_counter() - t0
            batch.close()
            row[f"{vec}_env_steps_per_s"] = n * steps / dt
        row["async_over_sync"] = row["async_env_steps_per_s"] / row["sync_env_steps_per_s"]
        print(json.dumps({"metaworld": row}), flush=True)
        out.append(row)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--envs", nargs="+", default=["hopper", "walker2d"])
    p.add_argument("--batch-sizes", nargs="+", type=int, default=[1024, 4096, 16384])
    p.add_argument("--presets", nargs="+", default=list(PRESETS), choices=list(PRESETS))
    p.add_argument("--plan", choices=["lean", "full"], default="lean")
    p.add_argument("--steps", type=int, default=100, help="control steps per timed call")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--impl", nargs="+", choices=["jax", "warp"], default=["jax"],
                   help="MJX backends of the scan rows")
    p.add_argument("--max-seconds", type=float, default=540.0,
                   help="stop starting new measurements after this (the JSON line still prints)")
    p.add_argument("--compile-cache", default=None, help="jax persistent compilation cache folder")
    p.add_argument("--metaworld", action="store_true", help="also time MetaWorld sync vs async (CPU)")
    p.add_argument("--quick", action="store_true", help="tiny CPU smoke run")
    args = p.parse_args(argv)
    if args.quick:
        args.batch_sizes, args.steps, args.reps = [4], 5, 1

    import jax

    if args.compile_cache:
        jax.config.update("jax_compilation_cache_dir", args.compile_cache)
    if "warp" in args.impl:
        import importlib.util
        if importlib.util.find_spec("warp") is None:
            print(json.dumps({"error": "--impl warp needs the warp-lang package (not installed)"}))
            return 2
    device = str(jax.devices()[0])
    print(f"device: {device}", flush=True)
    start = time.perf_counter()
    results, skipped = [], []
    try:
        from tqdm import tqdm
        runs = tqdm(plan(args), desc="bench", file=sys.stderr)
    except ImportError:
        runs = plan(args)
    for env_name, preset, batch, mode, impl in runs:
        if time.perf_counter() - start > args.max_seconds:
            skipped.append([env_name, preset, batch, mode, impl])
            continue
        steps = min(args.steps, 20) if mode == "naive" else args.steps
        row = measure(env_name, preset, batch, mode, steps, args.reps, impl)
        results.append(row)
        print(json.dumps(row), flush=True)

    naive = {(r["env"], r["batch"]): r["env_steps_per_s"] for r in results if r["mode"] == "naive"}
    naive_by_env = {r["env"]: r["env_steps_per_s"] for r in results if r["mode"] == "naive"}
    for r in results:
        base = naive.get((r["env"], r["batch"]), naive_by_env.get(r["env"]))
        r["ratio_vs_naive"] = r["env_steps_per_s"] / base if base else None
        print(f"{r['env']:9s} {r['preset']:16s} {r['mode']:5s} {r['impl']:4s} B={r['batch']:6d} "
              f"{r['env_steps_per_s']:12.0f} env-steps/s  compile {r['compile_s']:6.1f}s  "
              f"x{r['ratio_vs_naive']:.2f} vs naive", flush=True)
    best = {}
    for r in results:
        if r["mode"] == "scan" and r["env_steps_per_s"] > best.get(r["env"], {}).get("env_steps_per_s", 0):
            best[r["env"]] = r
    summary = {"bench": "mjx_envs", "device": device, "impl": args.impl, "quick": args.quick,
               "results": results, "skipped": skipped,
               "best": {k: {"preset": v["preset"], "impl": v["impl"], "batch": v["batch"],
                            "env_steps_per_s": v["env_steps_per_s"], "ratio_vs_naive": v["ratio_vs_naive"]}
                        for k, v in best.items()},
               "hopper_goal_1M_met": bool(best.get("hopper", {}).get("env_steps_per_s", 0) >= 1e6)}
    if args.metaworld:
        summary["metaworld"] = bench_metaworld([2, 8] if not args.quick else [2], 100 if not args.quick else 10)
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
