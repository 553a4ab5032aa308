"""SAC on MJX: env-steps/s and updates/s of the fused chunk vs a per-step jitted baseline, and the
wall-clock to an "expert-ish" eval return per task.

    python experiments/bench_sac.py            # GPU: hopper + walker2d, full-preset SAC config
    python experiments/bench_sac.py --quick    # CPU smoke run (tiny nets, few steps)
    python experiments/bench_sac.py --tasks hopper --impl warp   # on MJX's Warp backend (warp-lang)

With ``--impl warp`` every rollout (collection, evaluation) steps the Warp backend, with the XML's
line search (Warp stops it early) and a contact buffer for the widest batch the run uses.

Prints one JSON line at the end: per task {seconds_to_target, best_eval_return, curve, finished,
fused_env_steps_per_s, baseline_env_steps_per_s, speedup, updates_per_s, ...}.

SAC to expert can be run in parts: ``--resume-dir D --max-seconds S`` stops cleanly after
S seconds and a later call with the same D goes on from the last checkpoint (same numbers).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run from a checkout

import jax
import numpy as np

from prefmmt_jax.generate.locomotion import MJX_IMPLS, build_solver, make_task_env
from prefmmt_jax.generate.presets import get_preset
from prefmmt_jax.rl import sac

# "expert-ish" in OUR MJX envs (undiscounted 1000-step returns); D4RL's experts score ~3200 / ~4600.
TARGETS = {"hopper": 2500.0, "walker2d": 3000.0}


def _block(state):
    jax.block_until_ready(state.env_steps)


def throughput(env, config, hparams, n_steps_measure: int, key):
    """(fused env-steps/s, per-step env-steps/s, fused updates/s, compile seconds)."""
    chunk = sac.make_chunk_fn(env, config)
    step = sac.make_step_fn(env, config)
    # warm the buffer past learning_starts so both paths time real updates
    state = sac.init_sac(env, config, hparams, key)
    t0 = time.perf_counter()
    state, _ = chunk(state, hparams)
    _block(state)
    compile_s = time.perf_counter() - t0
    while int(state.buffer.rows_written) * config.n_envs < config.learning_starts:
        state, _ = chunk(state, hparams)
    n_chunks = max(1, n_steps_measure // config.steps_per_chunk)
    t0 = time.perf_counter()
    for _ in range(n_chunks):
        state, _ = chunk(state, hparams)
    _block(state)
    fused_s = time.perf_counter() - t0
    fused_steps = n_chunks * config.steps_per_chunk
    state, _ = step(state, hparams)   # compile the baseline
    _block(state)
    t0 = time.perf_counter()
    for _ in range(fused_steps):
        state, _ = step(state, hparams)
    _block(state)
    base_s = time.perf_counter() - t0
    fused = fused_steps * config.n_envs / fused_s
    base = fused_steps * config.n_envs / base_s
    return fused, base, fused_steps * config.updates_per_step / fused_s, compile_s


def time_to_target(env, task, preset, key, max_chunks, target, resume_path=None, deadline=None):
    """SAC with the preset's config until the eval return reaches ``target`` (or ``max_chunks``).

    With ``resume_path`` the run continues a killed or time-limited one (``train_sac``'s resume
    file), so a run can be measured over several calls; ``train_seconds`` then
    adds up the calls (each call's compile included). ``deadline`` (perf_counter seconds) stops
    after the first checkpoint past it."""
    cfg = dataclasses.replace(preset.sac, episode_length=preset.episode_length)
    evaluate = sac.make_evaluator(env, cfg, preset.eval_episodes, jax.random.fold_in(key, 1))

    def report(state, rec):
        print(f"  {task}: {rec.transitions} transitions, eval {rec.eval_return:.1f}, "
              f"{rec.train_seconds:.0f}s of training", flush=True)

    def stop(rec):
        return rec.eval_return >= target or (deadline is not None and time.perf_counter() > deadline)

    _, records, _ = sac.train_sac(env, cfg, preset.sac_hparams, key, max_chunks, preset.checkpoint_every,
                                  evaluate=evaluate, on_checkpoint=report, progress=False,
                                  resume_path=resume_path, stop_when=stop)
    reached = next((r for r in records if r.eval_return >= target), None)
    return {"seconds_to_target": reached.train_seconds if reached else None,
            "transitions_to_target": reached.transitions if reached else None,
            "target_return": target, "best_eval_return": max(r.eval_return for r in records),
            # False: stopped by the deadline; run again with the same --resume-dir to go on
            "finished": reached is not None or records[-1].env_steps >= max_chunks * cfg.steps_per_chunk,
            "curve": [(r.transitions, round(r.eval_return, 1), r.train_seconds) for r in records]}


def main(argv=None):
    started = time.perf_counter()
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true", help="tiny CPU smoke run")
    p.add_argument("--tasks", nargs="+", default=["hopper", "walker2d"])
    p.add_argument("--measure-steps", type=int, default=None, help="env steps timed for the throughput ratio")
    p.add_argument("--max-chunks", type=int, default=None, help="chunks for the time-to-target run")
    p.add_argument("--impl", choices=MJX_IMPLS, default="jax", help="MJX backend of every rollout")
    p.add_argument("--resume-dir", default=None,
                   help="keep the time-to-target run's state here; a later call goes on from it")
    p.add_argument("--max-seconds", type=float, default=None,
                   help="stop the time-to-target run at the first checkpoint after this many seconds")
    p.add_argument("--skip-throughput", action="store_true", help="only the time-to-target run")
    args = p.parse_args(argv)
    preset = get_preset("test" if args.quick else "full").locomotion
    tasks = args.tasks[:1] if args.quick else args.tasks
    measure = args.measure_steps or (100 if args.quick else 2000)
    max_chunks = args.max_chunks or (2 if args.quick else preset.n_chunks)
    deadline = None if args.max_seconds is None else started + args.max_seconds
    results = {"backend": jax.default_backend(), "device": str(jax.devices()[0]), "quick": args.quick,
               "impl": args.impl, "sac_config": preset.sac.to_dict(), "tasks": {}}
    for task in tasks:
        env = make_task_env(task, preset.episode_length, solver=build_solver(preset, args.impl))
        resume = None
        if args.resume_dir:
            os.makedirs(args.resume_dir, exist_ok=True)
            resume = os.path.join(args.resume_dir, f"sac_{task}_{args.impl}_{max_chunks}.npz")
        # the time to the target first: it is the figure a cut-off call must not lose
        entry = time_to_target(env, task, preset, jax.random.PRNGKey(1), max_chunks,
                               TARGETS.get(task, np.inf), resume, deadline)
        past = deadline is not None and time.perf_counter() > deadline
        if not args.skip_throughput and not past:
            cfg = dataclasses.replace(preset.sac, episode_length=preset.episode_length)
            fused, base, ups, compile_s = throughput(env, cfg, preset.sac_hparams, measure, jax.random.PRNGKey(0))
            print(f"{task} ({args.impl}): fused {fused:.0f} env-steps/s ({ups:.0f} updates/s) vs per-step "
                  f"{base:.0f} env-steps/s -> x{fused / base:.2f}; first chunk (compile) {compile_s:.1f}s",
                  flush=True)
            entry.update({"fused_env_steps_per_s": round(fused, 1), "baseline_env_steps_per_s": round(base, 1),
                          "speedup": round(fused / base, 3), "updates_per_s": round(ups, 1),
                          "compile_seconds": round(compile_s, 1)})
        results["tasks"][task] = entry
        print(json.dumps({task: entry}), flush=True)   # per task: a later task may be cut off
    print(json.dumps(results))


if __name__ == "__main__":
    main()
