"""Benchmark: a row's reward-model trainings one after another, or as concurrent processes on one GPU.

At 100 training pairs a step a paper-size reward model leaves most of a GPU idle (the Table 1 row's
stage is latency-bound), so several trainings at once (`prefmmt-table1 --jobs N` runs a task's reward
models in a helper process beside the task's slice) may finish sooner than one after another. Each
child process trains one model (`fit_many_seeds`, 5 seeds vmapped, the runner's settings: 100 pairs,
PT's held-out pairs every 5 epochs, fused loop): it compiles with a short fit, waits at a barrier
until every child of its group has compiled, then times a warm fit of ``--epochs`` epochs.
  alone    - the models' children one at a time (the baseline);
  together - all children at once, timed from the barrier.
Printed: each model's warm seconds alone and together, the sum of the alone times against the
together makespan (the ratio > 1 is the gain), and the device.

    python experiments/bench_concurrent_rewards.py --models PrefMMT,PT       # GPU
    python experiments/bench_concurrent_rewards.py --quick                    # CPU smoke run
Prints one JSON line at the end.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve().parent


def child(args) -> None:
    import jax

    from bench_row_cost import runner_pairs, runner_train_config
    from prefmmt_jax.models import get_config
    from prefmmt_jax.training import fit_many_seeds
    from prefmmt_jax.training.config import default_hparams

    preset, query_len = ("tiny", 10) if args.quick else ("paper", 100)
    train, held = runner_pairs(query_len)
    model_cfg = get_config(args.child, preset)

    def fit(epochs):
        cfg = runner_train_config(args.child, epochs, query_len, len(train["labels"]))
        out = fit_many_seeds(model_cfg, cfg, default_hparams(args.child), train, held,
                             seeds=tuple(range(args.seeds)), progress=False)
        jax.block_until_ready(out.best_params)

    fit(args.epochs)                       # compiles (the chunk size depends on the epoch count)
    barrier = pathlib.Path(args.barrier)
    (barrier / f"ready.{args.child}").touch()
    while len(list(barrier.glob("ready.*"))) < args.group:
        time.sleep(0.05)
    t0 = time.perf_counter()
    fit(args.epochs)
    t1 = time.perf_counter()
    print(json.dumps({"model": args.child, "start": t0, "end": t1, "seconds": t1 - t0}), flush=True)


def run_group(models, args, extra) -> list[dict]:
    with tempfile.TemporaryDirectory() as barrier:
        procs = [subprocess.Popen([sys.executable, __file__, "--child", m, "--barrier", barrier,
                                   "--group", str(len(models)), "--epochs", str(args.epochs),
                                   "--seeds", str(args.seeds)] + extra,
                                  stdout=subprocess.PIPE, text=True, cwd=HERE,
                                  env=dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false"))
                 for m in models]
        outs = []
        for m, p in zip(models, procs):
            text, _ = p.communicate()
            if p.returncode:
                raise SystemExit(f"child {m} exited {p.returncode}")
            outs.append(json.loads(text.strip().splitlines()[-1]))
    return outs


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--models", default="PrefMMT,PT")
    p.add_argument("--epochs", type=int, default=500)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    p.add_argument("--barrier", default=None, help=argparse.SUPPRESS)
    p.add_argument("--group", type=int, default=1, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.quick:
        args.epochs = min(args.epochs, 20)
    if args.child:
        return child(args)
    extra = ["--quick"] if args.quick else []
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    alone = {m: run_group([m], args, extra)[0]["seconds"] for m in models}
    together = run_group(models, args, extra)
    makespan = max(o["end"] for o in together) - min(o["start"] for o in together)
    serial = sum(alone.values())
    import jax
    device = jax.devices()[0].device_kind
    for o in together:
        print(f"{o['model']:10s} {args.seeds} seeds x {args.epochs} epochs: alone {alone[o['model']]:7.2f} s, "
              f"together {o['seconds']:7.2f} s")
    print(f"one after another {serial:.2f} s, together {makespan:.2f} s: x{serial / makespan:.2f} on {device}")
    summary = {"device": device, "models": models, "epochs": args.epochs, "seeds": args.seeds, "alone_s": alone,
               "together_s": {o["model"]: o["seconds"] for o in together}, "serial_s": serial,
               "makespan_s": makespan, "serial_over_together": serial / makespan}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
