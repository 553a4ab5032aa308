"""What one Table 1 row's reward-training stage costs, as the runner runs it, and what the fused loop saves.

For each model (paper presets, T 100, obs 11 / act 3 like hopper) this times `fit_many_seeds` with
the runner's settings (a warm call: the second of two, so compiles are left out): 100 training pairs (one step an epoch), PT's held-out pairs (the last 10 %
of them) evaluated every 5 epochs, best-on-held-out kept. Three programs, each called twice (the
first call compiles), `--epochs` epochs a call:
  * host:  5 seeds vmapped, one device call and one host round trip per evaluation (the baseline);
  * fused: 5 seeds vmapped, training + evaluations + the keep of the best params in one scan
           (`fused=True`, what the runner uses);
  * one:   1 seed, fused (for the vmapped / separate programs ratio).
It prints the warm seconds per epoch, fused/host, vmapped/separate per seed, and the projected stage
time of the protocol (10,000 epochs x 5 seeds, fused).

    python experiments/bench_row_cost.py --models PrefMMT,PT          # GPU, 2000 epochs a fit
    python experiments/bench_row_cost.py --models PrefMMT --fused_only --bfloat16   # bf16 against float32
    python experiments/bench_row_cost.py --models PrefMMT --fused_only --prng rbg   # dropout masks from XLA's RngBitGenerator
    python experiments/bench_row_cost.py --quick                      # CPU smoke run (tiny models, T 10)

``--prng rbg`` (or ``unsafe_rbg``) also times the fused loop with JAX's ``jax_default_prng_impl`` set to
it (the dropout masks and batch order then come from another generator, so the numbers differ;
threefry, JAX's default, is the baseline).

The last line printed is one JSON object with every number.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax

from prefmmt_jax.models import get_config
from prefmmt_jax.training import fit_many_seeds
from prefmmt_jax.training.config import default_hparams, default_train_config

from bench_reward_training import synthetic_pairs


def runner_pairs(query_len: int) -> tuple[dict, dict]:
    """100 training pairs (obs 11 / act 3, like hopper) and PT's held-out pairs: the last 10 % of them."""
    train_pairs = synthetic_pairs(100, query_len, 11, 3, seed=0)
    return train_pairs, {k: v[-10:] for k, v in train_pairs.items()}


def runner_train_config(name: str, epochs: int, query_len: int, num_query: int):
    """The Table 1 runner's reward-training settings at ``epochs`` epochs (evaluation every 5)."""
    return default_train_config(name, batch_size=256, n_epochs=epochs, query_len=query_len,
                                num_query=num_query, eval_every=5)


def time_fit(model_cfg, name, train_pairs, held_pairs, seeds, epochs, query_len, fused):
    train_cfg = runner_train_config(name, epochs, query_len, len(train_pairs["labels"]))
    hparams = default_hparams(name)
    out = []
    for _ in range(2):                                   # the first call includes the compiles
        t0 = time.perf_counter()
        result = fit_many_seeds(model_cfg, train_cfg, hparams, train_pairs, held_pairs, seeds=seeds,
                                progress=False, fused=fused)
        jax.block_until_ready(result.best_params)
        out.append(time.perf_counter() - t0)
    return out, result


def compare_keeps(host, fused) -> dict:
    """How far the fused loop's held-out losses and kept epochs are from the host loop's.

    On a GPU the two are different programs compiled without deterministic ops, so their losses
    drift apart in the last digits over the epochs; where a held-out loss curve is nearly flat that
    can move the kept epoch by an evaluation or two. The CPU test
    (`test_fused_fit_keeps_the_same_epoch_and_params_as_the_host_loop`) holds them equal exactly."""
    deltas, differ = [], []
    for seed, (h_rows, f_rows) in enumerate(zip(host.history, fused.history)):
        h_loss = {r["epoch"]: r["eval_loss"] for r in h_rows if "eval_loss" in r}
        f_loss = {r["epoch"]: r["eval_loss"] for r in f_rows if "eval_loss" in r}
        deltas += [abs(h_loss[e] - f_loss[e]) for e in h_loss if e in f_loss]
        h_best, f_best = int(host.best_epoch[seed]), int(fused.best_epoch[seed])
        if h_best != f_best:
            differ.append({"seed": seed, "host_epoch": h_best, "fused_epoch": f_best,
                           "host_loss_at": [h_loss.get(h_best), h_loss.get(f_best)]})
    return {"kept_epochs_host": [int(e) for e in host.best_epoch],
            "kept_epochs_fused": [int(e) for e in fused.best_epoch],
            "max_abs_held_out_loss_diff": max(deltas, default=0.0), "kept_epochs_differ": differ}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--models", default="PrefMMT,PT,PrefIntra,PrefInter,PrefLSTM,MR")
    # The fused loop makes CALLS_PER_FIT (20) device calls a fit, the host loop one per evaluation
    # (every 5 epochs): below 100 epochs the two make the same calls. 2000 epochs give the fused
    # loop 100 epochs a call (the protocol's 10,000 give it 500).
    p.add_argument("--epochs", type=int, default=2000)
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--protocol_epochs", type=int, default=10_000)
    p.add_argument("--bfloat16", action="store_true",
                   help="also time the fused loop with bfloat16 compute (--reward_compute_dtype bfloat16)")
    p.add_argument("--fused_only", action="store_true",
                   help="time the fused loop only (no host-loop or one-seed baselines): with --bfloat16, "
                        "the float32 fused loop is the baseline")
    p.add_argument("--prng", choices=("rbg", "unsafe_rbg"), default=None,
                   help="also time the fused loop with this jax_default_prng_impl (threefry: the baseline)")
    args = p.parse_args(argv)
    preset, query_len = ("tiny", 10) if args.quick else ("paper", 100)
    epochs = 20 if args.quick else args.epochs
    train_pairs, held_pairs = runner_pairs(query_len)
    device = jax.devices()[0].device_kind
    seeds = tuple(range(args.seeds))
    rows = []
    for name in [m.strip() for m in args.models.split(",") if m.strip()]:
        model_cfg = get_config(name, preset)
        fused, fused_result = time_fit(model_cfg, name, train_pairs, held_pairs, seeds, epochs, query_len, True)
        per_fused = fused[1] / epochs
        row = {"model": name, "seeds": args.seeds, "epochs_timed": epochs, "s_per_epoch_fused": per_fused,
               "compile_s_fused": fused[0] - fused[1], "projected_stage_s": per_fused * args.protocol_epochs}
        line = f"{name:10s} {args.seeds} seeds: fused {1e3 * per_fused:8.2f} ms/epoch"
        if not args.fused_only:
            host, host_result = time_fit(model_cfg, name, train_pairs, held_pairs, seeds, epochs, query_len, False)
            one, _ = time_fit(model_cfg, name, train_pairs, held_pairs, (0,), epochs, query_len, True)
            keeps = compare_keeps(host_result, fused_result)
            per_host, per_one = host[1] / epochs, one[1] / epochs
            row.update({"s_per_epoch_host_loop": per_host, "s_per_epoch_one_seed": per_one,
                        "fused_over_host": per_fused / per_host,
                        "vmapped_over_separate": per_fused / (args.seeds * per_one),
                        "compile_s_host": host[0] - host[1], **keeps})
            line += (f" (x{row['fused_over_host']:.2f} vs host loop {1e3 * per_host:.2f}); 1 seed {1e3 * per_one:7.2f} "
                     f"(vmapped/separate x{row['vmapped_over_separate']:.2f}); compile {row['compile_s_host']:.0f} / "
                     f"{row['compile_s_fused']:.0f} s")
        if args.bfloat16:
            bf16, _ = time_fit(dataclasses.replace(model_cfg, dtype="bfloat16"), name, train_pairs, held_pairs,
                               seeds, epochs, query_len, True)
            row.update({"s_per_epoch_fused_bf16": bf16[1] / epochs, "bf16_over_float32": bf16[1] / fused[1],
                        "projected_stage_s_bf16": bf16[1] / epochs * args.protocol_epochs})
            line += f"; bfloat16 fused {1e3 * bf16[1] / epochs:.2f} (x{row['bf16_over_float32']:.2f})"
        if args.prng:
            default_impl = jax.config.jax_default_prng_impl
            jax.config.update("jax_default_prng_impl", args.prng)
            try:
                other, _ = time_fit(model_cfg, name, train_pairs, held_pairs, seeds, epochs, query_len, True)
            finally:
                jax.config.update("jax_default_prng_impl", default_impl)
            row.update({f"s_per_epoch_fused_{args.prng}": other[1] / epochs, f"{args.prng}_over_threefry": other[1] / fused[1]})
            line += f"; {args.prng} fused {1e3 * other[1] / epochs:.2f} (x{other[1] / fused[1]:.2f})"
        rows.append(row)
        print(line + f"; {args.protocol_epochs} epochs: {row['projected_stage_s'] / 60:.1f} min", flush=True)
        if not args.fused_only:
            print(f"{'':10s} kept epochs host {keeps['kept_epochs_host']}, fused {keeps['kept_epochs_fused']}; "
                  f"max |held-out loss host - fused| {keeps['max_abs_held_out_loss_diff']:.2e}"
                  + "".join(f"; seed {d['seed']}: host losses at its epoch {d['host_epoch']} / the fused one's "
                            f"{d['fused_epoch']}: {d['host_loss_at'][0]:.6f} / {d['host_loss_at'][1]:.6f}"
                            for d in keeps["kept_epochs_differ"]), flush=True)
    total = sum(r["projected_stage_s"] for r in rows)
    print(f"reward-training stage of one row ({len(rows)} models x {args.seeds} seeds, {args.protocol_epochs} "
          f"epochs, fused): {total / 60:.1f} min on {device}")
    summary = {"device": device, "rows": rows, "stage_total_s": total}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
