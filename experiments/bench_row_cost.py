"""What one Table 1 row's reward-training stage costs, as the runner runs it.

For each model (paper presets, T 100, obs 11 / act 3 like hopper) this times `fit_many_seeds` with
the runner's settings: 100 training pairs (one step an epoch), 900 held-out pairs evaluated every
5 epochs (PT's eval period), best-on-held-out kept. It runs `--epochs` epochs twice (the first call
compiles) for 5 seeds in one vmapped program and, as the baseline measured in the same run, for one
seed; it prints the warm seconds per epoch, the vmapped/single ratio per seed, and the projected
stage time of the protocol (10,000 epochs x 5 seeds).

    python experiments/bench_row_cost.py                        # GPU
    python experiments/bench_row_cost.py --quick                # CPU smoke run (tiny models, T 10)

The last line printed is one JSON object with every number.
"""
from __future__ import annotations

import argparse
import json
import time

import jax

from prefmmt_jax.models import get_config
from prefmmt_jax.training import fit_many_seeds
from prefmmt_jax.training.config import default_hparams, default_train_config

from bench_reward_training import synthetic_pairs


def time_fit(model_cfg, name, train_pairs, held_pairs, seeds, epochs, query_len):
    train_cfg = default_train_config(name, batch_size=256, n_epochs=epochs, query_len=query_len,
                                     num_query=len(train_pairs["labels"]), eval_every=5)
    hparams = default_hparams(name)
    out = []
    for _ in range(2):                                   # the first call includes the compiles
        t0 = time.perf_counter()
        result = fit_many_seeds(model_cfg, train_cfg, hparams, train_pairs, held_pairs, seeds=seeds,
                                progress=False)
        jax.block_until_ready(result.best_params)
        out.append(time.perf_counter() - t0)
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--models", default="PrefMMT,PT,PrefIntra,PrefInter,PrefLSTM,MR")
    p.add_argument("--epochs", type=int, default=100)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--protocol_epochs", type=int, default=10_000)
    args = p.parse_args(argv)
    preset, query_len = ("tiny", 10) if args.quick else ("paper", 100)
    epochs = 10 if args.quick else args.epochs
    train_pairs = synthetic_pairs(100, query_len, 11, 3, seed=0)
    held_pairs = synthetic_pairs(900, query_len, 11, 3, seed=1)
    device = jax.devices()[0].device_kind
    rows = []
    for name in [m.strip() for m in args.models.split(",") if m.strip()]:
        model_cfg = get_config(name, preset)
        many = time_fit(model_cfg, name, train_pairs, held_pairs, tuple(range(args.seeds)), epochs, query_len)
        one = time_fit(model_cfg, name, train_pairs, held_pairs, (0,), epochs, query_len)
        per_epoch_many, per_epoch_one = many[1] / epochs, one[1] / epochs
        row = {"model": name, "seeds": args.seeds, "epochs_timed": epochs,
               "s_per_epoch_vmapped": per_epoch_many, "s_per_epoch_one_seed": per_epoch_one,
               "compile_s_vmapped": many[0] - many[1], "vmapped_over_separate": per_epoch_many / (args.seeds * per_epoch_one),
               "projected_stage_s": per_epoch_many * args.protocol_epochs}
        rows.append(row)
        print(f"{name:10s} {args.seeds} seeds: {1e3 * per_epoch_many:8.2f} ms/epoch (1 seed {1e3 * per_epoch_one:7.2f}; "
              f"vmapped/separate x{row['vmapped_over_separate']:.2f}); compile {row['compile_s_vmapped']:.0f} s; "
              f"{args.protocol_epochs} epochs: {row['projected_stage_s'] / 60:.1f} min", flush=True)
    total = sum(r["projected_stage_s"] for r in rows)
    print(f"reward-training stage of one row ({len(rows)} models x {args.seeds} seeds, {args.protocol_epochs} "
          f"epochs): {total / 60:.1f} min on {device}")
    summary = {"device": device, "rows": rows, "stage_total_s": total}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
