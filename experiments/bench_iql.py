"""Benchmark: IQL and CPL update throughput.

Measures, in one run on whatever device JAX picks:
  IQL one seed   - per-update jitted Python loop (baseline) vs fused `lax.scan` chunk (update_chunk),
                   for each scan unroll in --unrolls;
  IQL vmapped    - agent-updates/s of `update_runs` for each R in --runs (ratio vs the one-seed chunk);
                   with --adam_moments bfloat16 also with IQLConfig(adam_moments_dtype="bfloat16")
                   (ratio vs the float32-moment row of the same R); with --roofline also XLA's cost
                   analysis of the chunk: bytes and FLOPs per agent-update, and the rate that
                   --bandwidth bytes/s would bound (measured / bound = the fraction of the roofline);
  CPL            - the same three measurements for CPL steps.
Compile time is measured separately and excluded from the rates. The dataset is synthetic (only
shapes matter): D4RL walker2d shapes (obs 17, act 6, 1M transitions) for IQL, MetaWorld shapes
(obs 39, act 4, 100 pairs x 100 steps) for CPL.

    python experiments/bench_iql.py            # GPU numbers
    python experiments/bench_iql.py --quick    # tiny CPU smoke run
    python experiments/bench_iql.py --dtypes bfloat16 --unrolls 4 --runs 256 --skip_cpl \
        --adam_moments bfloat16 --roofline     # moments in bf16 vs float32, against the roofline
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


def iql_cost_per_agent_update(states, data, config, n_runs):
    """XLA's cost analysis of the vmapped IQL chunk: (bytes accessed, FLOPs) per agent-update, and
    the compile time of the analysed program.

    Two conventions of XLA's cost analysis shape the program analysed. It counts a while loop's body
    once, not times its trip count, so the program runs exactly `scan_unroll` updates: one trip of the
    benchmarked chunk's loop body (a chunk of n updates costs the same, whatever n). And it counts a
    gather's whole operand while the kernels read only the sampled rows, so the program samples from
    the dataset's first `batch_size` rows (all other shapes as benchmarked). On the CPU, threefry's
    rounds are small rolled loops too, so its few integer ops are undercounted there."""
    rows = {k: v[:config.batch_size] for k, v in data.items()}
    chunk = jax.jit(iql.update_runs, static_argnames=("n_updates", "per_run_keys"))
    start = time.perf_counter()
    compiled = chunk.lower(states, rows, n_updates=config.scan_unroll, per_run_keys=()).compile()
    compile_s = time.perf_counter() - start
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):  # older jax: one dict per program (one here)
        cost = cost[0]
    per = n_runs * config.scan_unroll
    return cost["bytes accessed"] / per, cost["flops"] / per, compile_s


def bench_learner(name, module, make_config, hparams, data, obs_dim, act_dim, n_steps, n_loop, unrolls, runs,
                  baseline=None, vmap_variants=(), roofline=None):
    """Returns a dict of rates for one learner (module = iql or cpl).

    `baseline`: the per-step loop rate measured earlier in this run (then it is not re-measured).
    `vmap_variants`: (label, config overrides) of vmapped rows measured after the default (float32
    moments) one of each R, with a ratio against it: ("_moments_bfloat16", {"adam_moments_dtype": ...}).
    `roofline`: None, or bandwidth in B/s: print the cost analysis of each vmapped row against it."""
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
        default_rate = None
        for label, overrides in (("", {}), *vmap_variants):
            tag = f"vmap{n_runs}{label}"
            cfg = make_config(1, **overrides)  # scan unroll 1, as before: --unrolls is for the one-seed rows
            try:
                keys = jax.random.split(jax.random.PRNGKey(1), n_runs)
                fresh = module.init_runs(keys, hparams, cfg, obs_dim, act_dim)
                (warm, _), compile_s = timed(lambda: module.update_runs(fresh, data, n_vm))
                (_, _), run_s = timed(lambda: module.update_runs(warm, data, n_vm))
            except Exception as err:  # e.g. out of device memory at 256 runs: report and go on
                res[f"{tag}_error"] = f"{type(err).__name__}: {str(err)[:200]}"
                print(f"[{name}] vmapped x{n_runs}{label} failed: {res[f'{tag}_error']}", flush=True)
                continue
            rate = n_runs * n_vm / run_s
            res[f"{tag}_agent_updates_per_s"] = rate
            res[f"{tag}_vs_one_seed"] = rate / best
            vs_default = ""
            if not label:
                default_rate = rate
            elif default_rate:
                res[f"{tag}_vs_float32_moments"] = rate / default_rate
                vs_default = f", x{rate / default_rate:.3f} vs float32 moments"
            print(f"[{name}] vmapped x{n_runs}{label} ({n_vm} updates): {rate:.0f} agent-updates/s, "
                  f"x{rate / best:.1f} vs one fused seed{vs_default} (compile {compile_s:.1f}s)", flush=True)
            if roofline:
                nbytes, flops, cost_compile_s = iql_cost_per_agent_update(fresh, data, cfg, n_runs)
                bound = roofline / nbytes
                res.update({f"{tag}_bytes_per_agent_update": nbytes, f"{tag}_flops_per_agent_update": flops,
                            f"{tag}_roofline_bound": bound, f"{tag}_vs_roofline": rate / bound})
                print(f"[{name}] roofline x{n_runs}{label}: {nbytes / 1e6:.2f} MB and {flops / 1e6:.1f} MFLOP "
                      f"per agent-update ({flops / nbytes:.1f} FLOP/B); at {roofline:.3g} B/s memory bounds "
                      f"it to {bound:.0f} agent-updates/s; measured {rate:.0f} = x{rate / bound:.3g} of that "
                      f"(XLA cost analysis, compile {cost_compile_s:.1f}s)", flush=True)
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
    parser.add_argument("--adam_moments", default="float32",
                        help="comma-separated Adam moment dtypes of the IQL vmapped rows (float32, bfloat16): "
                             "IQLConfig(adam_moments_dtype=...); float32 always runs first, as their baseline")
    parser.add_argument("--roofline", action="store_true",
                        help="print XLA's cost analysis of each IQL vmapped row: bytes and FLOPs per "
                             "agent-update, and measured rate / (--bandwidth / bytes)")
    parser.add_argument("--bandwidth", type=float, default=3.35e12,
                        help="memory bandwidth in B/s of the roofline (default: H100 SXM HBM3)")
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
    moments = ["float32"] + [m for m in args.adam_moments.split(",") if m != "float32"]
    for m in moments:
        iql.IQLConfig(adam_moments_dtype=m)  # a bad value fails here, before any measurement
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}, "
          f"PRNG {jax.config.jax_default_prng_impl}, flat_adam {args.flat_adam}, adam moments {moments}, "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}", flush=True)

    dtypes = args.dtypes.split(",")
    results = {"device": jax.devices()[0].device_kind, "backend": jax.default_backend(), "quick": args.quick}
    data = iql_dataset(iql_n, 17, 6)
    baseline = None
    for dtype in dtypes:
        tag = "iql" if dtype == "float32" else f"iql_{dtype}"
        results[tag] = bench_learner(
            f"IQL {dtype}", iql,
            lambda u, **kw: iql.IQLConfig(hidden_dims=hidden, batch_size=256, scan_unroll=u, compute_dtype=dtype,
                                          flat_adam=args.flat_adam, **kw),
            iql.IQLHparams.locomotion(), data, 17, 6, n_steps, n_loop, unrolls, runs, baseline,
            vmap_variants=[(f"_moments_{m}", {"adam_moments_dtype": m}) for m in moments[1:]],
            roofline=args.bandwidth if args.roofline else None)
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
                lambda u, **kw: cpl.CPLConfig(hidden_dims=cpl_hidden, scan_unroll=u, compute_dtype=dtype, **kw),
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
