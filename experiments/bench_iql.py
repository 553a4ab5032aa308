"""Benchmark: IQL and CPL update throughput.

Measures, in one run on whatever device JAX picks:
  IQL one seed   - per-update jitted Python loop (baseline) vs fused `lax.scan` chunk (update_chunk),
                   for each scan unroll in --unrolls;
  IQL vmapped    - agent-updates/s of `update_runs` for each R in --runs (ratio vs the one-seed chunk);
  CPL            - the same three measurements for CPL steps.
Compile time is measured separately and excluded from the rates. The dataset is synthetic (only
shapes matter): D4RL walker2d shapes (obs 17, act 6, 1M transitions) for IQL, MetaWorld shapes
(obs 39, act 4, 100 pairs x 100 steps) for CPL.

    python experiments/bench_iql.py            # GPU numbers
    python experiments/bench_iql.py --quick    # tiny CPU smoke run
Prints one JSON line of results at the end.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from prefmmt_jax.rl import cpl, iql  # noqa: E402


def timed(fn):
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - start


def iql_dataset(n, obs_dim, act_dim, seed=0):
    rng = np.random.default_rng(seed)
    return {"observations": jnp.asarray(rng.standard_normal((n, obs_dim), np.float32)),
            "actions": jnp.asarray(rng.uniform(-1, 1, (n, act_dim)).astype(np.float32)),
            "rewards": jnp.asarray(rng.standard_normal(n).astype(np.float32)),
            "masks": jnp.asarray((rng.uniform(size=n) > 0.01).astype(np.float32)),
            "next_observations": jnp.asarray(rng.standard_normal((n, obs_dim), np.float32))}


def cpl_pairs(n, t, obs_dim, act_dim, seed=0):
    rng = np.random.default_rng(seed)
    labels = np.eye(2, dtype=np.float32)[rng.integers(0, 2, n)]
    return {"observations": jnp.asarray(rng.standard_normal((n, t, obs_dim), np.float32)),
            "actions": jnp.asarray(rng.uniform(-1, 1, (n, t, act_dim)).astype(np.float32)),
            "observations_2": jnp.asarray(rng.standard_normal((n, t, obs_dim), np.float32)),
            "actions_2": jnp.asarray(rng.uniform(-1, 1, (n, t, act_dim)).astype(np.float32)),
            "labels": jnp.asarray(labels)}


def bench_learner(name, module, make_config, hparams, data, obs_dim, act_dim, n_steps, n_loop, unrolls, runs,
                  baseline=None):
    """Returns a dict of rates for one learner (module = iql or cpl).

    `baseline`: the per-step loop rate measured earlier in this run (then it is not re-measured)."""
    res = {}
    key = jax.random.PRNGKey(0)
    config = make_config(1)
    state = module.init_state(config, hparams, key, obs_dim, act_dim)

    if baseline is not None:
        res["per_step_updates_per_s"] = baseline
    else:  # baseline: one jitted update per Python call
        step = module.update_step
        _, compile_s = timed(lambda: step(state, data))
        s = state

        def loop():
            nonlocal s
            for _ in range(n_loop):
                s, m = step(s, data)
            return s

        _, loop_s = timed(loop)
        res["per_step_updates_per_s"] = n_loop / loop_s
        print(f"[{name}] per-update jit loop: {res['per_step_updates_per_s']:.0f} updates/s "
              f"(compile {compile_s:.1f}s)", flush=True)

    best = 0.0
    for unroll in unrolls:
        cfg = make_config(unroll)
        st = module.init_state(cfg, hparams, key, obs_dim, act_dim)
        (st, _), compile_s = timed(lambda: module.update_chunk(st, data, n_steps))
        (st, _), run_s = timed(lambda: module.update_chunk(st, data, n_steps))
        rate = n_steps / run_s
        res[f"fused_unroll{unroll}_updates_per_s"] = rate
        best = max(best, rate)
        print(f"[{name}] fused scan chunk (unroll {unroll}, {n_steps} updates): {rate:.0f} updates/s, "
              f"x{rate / res['per_step_updates_per_s']:.1f} vs per-step loop (compile {compile_s:.1f}s)",
              flush=True)
    res["fused_updates_per_s"] = best
    res["fused_vs_per_step"] = best / res["per_step_updates_per_s"]

    for n_runs in runs:
        n_vm = max(1, n_steps // 4)
        try:
            keys = jax.random.split(jax.random.PRNGKey(1), n_runs)
            fresh = module.init_runs(keys, hparams, config, obs_dim, act_dim)
            (warm, _), compile_s = timed(lambda: module.update_runs(fresh, data, n_vm))
            (_, _), run_s = timed(lambda: module.update_runs(warm, data, n_vm))
        except Exception as err:  # e.g. out of device memory at 256 runs: report and go on
            res[f"vmap{n_runs}_error"] = f"{type(err).__name__}: {str(err)[:200]}"
            print(f"[{name}] vmapped x{n_runs} failed: {res[f'vmap{n_runs}_error']}", flush=True)
            continue
        rate = n_runs * n_vm / run_s
        res[f"vmap{n_runs}_agent_updates_per_s"] = rate
        res[f"vmap{n_runs}_vs_one_seed"] = rate / best
        print(f"[{name}] vmapped x{n_runs} ({n_vm} updates): {rate:.0f} agent-updates/s, "
              f"x{rate / best:.1f} vs one fused seed (compile {compile_s:.1f}s)", flush=True)
    return res


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="tiny CPU smoke run")
    parser.add_argument("--steps", type=int, default=None, help="updates per fused chunk")
    parser.add_argument("--runs", default=None, help="comma-separated vmapped run counts ('none': skip)")
    parser.add_argument("--unrolls", default=None, help="comma-separated lax.scan unrolls to try")
    parser.add_argument("--skip_cpl", action="store_true")
    parser.add_argument("--flat_adam", action="store_true", help="IQLConfig(flat_adam=True): Adam on one "
                        "flat vector per network")
    parser.add_argument("--dtypes", default="float32",
                        help="comma-separated compute dtypes (float32, bfloat16); the per-step baseline is "
                             "measured once, with the first")
    args = parser.parse_args(argv)

    if args.quick:
        n_steps, n_loop, runs, unrolls = 50, 20, [2], [1]
        iql_n, hidden, cpl_hidden, cpl_n, cpl_t = 2000, (32, 32), (32, 32), 16, 10
    else:
        n_steps, n_loop, runs, unrolls = 5000, 1000, [8, 64, 256], [1, 4]
        iql_n, hidden, cpl_hidden, cpl_n, cpl_t = 1_000_000, (256, 256), (512, 512), 100, 100
    n_steps = args.steps or n_steps
    if args.runs == "none":
        runs = []
    elif args.runs:
        runs = [int(r) for r in args.runs.split(",")]
    unrolls = [int(u) for u in args.unrolls.split(",")] if args.unrolls else unrolls
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}, "
          f"PRNG {jax.config.jax_default_prng_impl}, flat_adam {args.flat_adam}, "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}", flush=True)

    dtypes = args.dtypes.split(",")
    results = {"device": jax.devices()[0].device_kind, "backend": jax.default_backend(), "quick": args.quick}
    data = iql_dataset(iql_n, 17, 6)
    baseline = None
    for dtype in dtypes:
        tag = "iql" if dtype == "float32" else f"iql_{dtype}"
        results[tag] = bench_learner(
            f"IQL {dtype}", iql,
            lambda u: iql.IQLConfig(hidden_dims=hidden, batch_size=256, scan_unroll=u, compute_dtype=dtype,
                                    flat_adam=args.flat_adam),
            iql.IQLHparams.locomotion(), data, 17, 6, n_steps, n_loop, unrolls, runs, baseline)
        baseline = results[tag]["per_step_updates_per_s"]
    del data
    if not args.skip_cpl:
        pairs = cpl_pairs(cpl_n, cpl_t, 39, 4)
        cpl_steps = max(10, n_steps // 5)
        baseline = None
        for dtype in dtypes:
            tag = "cpl" if dtype == "float32" else f"cpl_{dtype}"
            results[tag] = bench_learner(
                f"CPL {dtype}", cpl,
                lambda u: cpl.CPLConfig(hidden_dims=cpl_hidden, scan_unroll=u, compute_dtype=dtype),
                cpl.CPLHparams.cpl(), pairs, 39, 4, cpl_steps, max(10, n_loop // 5), unrolls, runs, baseline)
            baseline = results[tag]["per_step_updates_per_s"]
    iql_rows = [v for k, v in results.items() if k.startswith("iql")]
    best_one = max(r["fused_updates_per_s"] for r in iql_rows)
    best_vm = max([v for r in iql_rows for k, v in r.items() if k.endswith("agent_updates_per_s")] or [0])
    results["goals"] = {"iql_one_seed_10k": best_one >= 10_000, "iql_vmapped_200k": best_vm >= 200_000,
                        "best_one_seed_updates_per_s": best_one, "best_vmapped_agent_updates_per_s": best_vm}
    print(json.dumps({"bench": "iql", **results}))


if __name__ == "__main__":
    main()
