"""Reward-model training speed: fused `lax.scan`/`fori_loop` epochs vs a per-step jitted Python loop.

For each model (PrefMMT, PT by default, paper presets: d 256, T 100) and each batch (256 pairs = PT
README's batch; 100 pairs = "100 queries", one step per epoch) this times, in the same run:
- fused: `train_epochs(state, pairs, E)` -- all E epochs (shuffle + minibatches + AdamW) in one call;
- baseline: PT's loop -- host-side permutation, numpy slicing, one jitted `train_step` per minibatch.
It prints ms/step, steps/s, the fused/baseline ratio, compile times and the projected wall time of
10k PrefMMT steps with 100 queries (the paper's setting: 10 000 epochs x 1 step; target <= 30 s on
an H100). `--dtypes float32,bfloat16` also times bfloat16 compute (float32 params); the per-step
baseline is measured with the first dtype only. `--quick`: tiny models on CPU. Dropout masks are
drawn with threefry (JAX's default, PT's); `--dropout_prng rbg` times XLA's RngBitGenerator
(`RewardTrainConfig.dropout_prng`: other masks, same determinism). `--set attn_dropout=0,...`
overrides model-config fields for diagnostic rows. `--floor` also times the PrefMMT step's matmuls
alone (the same shapes, forward and backward, with no softmax, layer norm, dropout, GELU or AdamW):
the fastest a step of this model could run on the card with XLA's matmuls, and the real step's
ratio to it.

    python experiments/bench_reward_training.py            # GPU, published sizes
    python experiments/bench_reward_training.py --quick    # CPU smoke run

The last line printed is one JSON object with every number.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from prefmmt_jax.models import get_config
from prefmmt_jax.training import trainer
from prefmmt_jax.training.config import default_hparams, default_train_config


def synthetic_pairs(n: int, steps: int, obs_dim: int, act_dim: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    ts = np.tile(np.arange(1, steps + 1, dtype=np.int32), (n, 1))
    return {"observations": rng.normal(size=(n, steps, obs_dim)).astype(np.float32),
            "actions": rng.uniform(-1, 1, size=(n, steps, act_dim)).astype(np.float32),
            "observations_2": rng.normal(size=(n, steps, obs_dim)).astype(np.float32),
            "actions_2": rng.uniform(-1, 1, size=(n, steps, act_dim)).astype(np.float32),
            "timestep_1": ts, "timestep_2": ts.copy(),
            "labels": np.eye(2, dtype=np.float32)[rng.integers(0, 2, n)]}


def _block(tree):
    return jax.block_until_ready(tree)


def bench_one(name: str, n_pairs: int, dtype: str, with_baseline: bool, args) -> dict:
    preset = "tiny" if args.quick else "paper"
    model_cfg = get_config(name, preset, dtype=dtype, **args.overrides)
    host_pairs = synthetic_pairs(n_pairs, args.query_len, args.obs_dim, args.act_dim)
    pairs = trainer.prepare_pairs(host_pairs)
    train_cfg = default_train_config(name, batch_size=args.batch_size, n_epochs=10000, query_len=args.query_len,
                                     num_query=n_pairs, dropout_prng=args.dropout_prng)
    per_epoch = train_cfg.steps_per_epoch
    state = trainer.init_state_jit(model_cfg, train_cfg, default_hparams(name), args.obs_dim, args.act_dim,
                                   trainer.as_raw_key(0))
    _block(state.params)

    # fused: compile once (1 epoch), then time E epochs in one call
    start = time.perf_counter()
    state, _ = _block(trainer.train_epochs(state, pairs, jnp.int32(1)))
    fused_compile = time.perf_counter() - start
    epochs = max(1, args.steps // per_epoch)
    start = time.perf_counter()
    state, metrics = _block(trainer.train_epochs(state, pairs, jnp.int32(epochs)))
    fused_seconds = time.perf_counter() - start
    fused_steps = epochs * per_epoch

    fused_rate = fused_steps / fused_seconds
    batch_size = train_cfg.effective_batch_size
    row = {"model": name, "preset": preset, "dtype": model_cfg.dtype, "pairs": n_pairs, "batch": batch_size,
           "T": args.query_len, "steps_per_epoch": per_epoch,
           "fused_steps": fused_steps, "fused_ms_per_step": 1e3 / fused_rate, "fused_steps_per_s": fused_rate,
           "fused_compile_s": fused_compile, "final_train_loss": float(metrics["loss"])}
    if not with_baseline:
        return row

    # baseline: PT's loop, one jitted update per minibatch, batches sliced on the host
    rng = np.random.default_rng(0)
    keys = trainer.PAIR_KEYS

    def host_batch(index):
        return {k: host_pairs[k][index] for k in keys}

    start = time.perf_counter()
    state, _ = _block(trainer.train_step(state, host_batch(np.arange(batch_size))))
    step_compile = time.perf_counter() - start
    base_steps = max(per_epoch, min(fused_steps, args.baseline_steps))
    done = 0
    start = time.perf_counter()
    while done < base_steps:
        order = rng.permutation(n_pairs)
        for i in range(per_epoch):
            index = order[i * batch_size:(i + 1) * batch_size]
            if len(index) < batch_size:  # keep one compiled shape (PT would recompile here)
                index = np.concatenate([index, order[:batch_size - len(index)]])
            state, step_metrics = trainer.train_step(state, host_batch(index))
            done += 1
    _block(step_metrics)
    base_seconds = time.perf_counter() - start

    base_rate = done / base_seconds
    row.update({"baseline_steps": done, "baseline_ms_per_step": 1e3 / base_rate, "baseline_steps_per_s": base_rate,
                "ratio_fused_over_baseline": fused_rate / base_rate, "step_compile_s": step_compile})
    return row


def matmul_floor(name: str, n_pairs: int, dtype: str, args) -> dict:
    """Time the matmuls of one PrefMMT training step by themselves: a lower bound on the step.

    The skeleton keeps every matmul of the model with its shape (embeddings, per-stream Q/K/V/O and
    MLP of each intra layer, the cross-attention layers reading keys/values from the other stream,
    attention scores and mixing, the reward head) and the residual adds that chain them, and drops
    every other op. `jax.grad` then adds the two backward matmuls of each forward one.
    """
    cfg = get_config(name, "tiny" if args.quick else "paper")
    d, heads, hidden = cfg.embed_dim, cfg.n_head, cfg.embed_dim * cfg.mlp_ratio
    n_layers = cfg.n_intra_layer + cfg.n_inter_layer
    segs, steps = 2 * n_pairs, args.query_len
    compute = jnp.dtype(dtype)
    key_obs, key_act, key_weights = jax.random.split(jax.random.PRNGKey(0), 3)
    obs = jax.random.normal(key_obs, (segs, steps, args.obs_dim), compute)
    act = jax.random.normal(key_act, (segs, steps, args.act_dim), compute)
    shapes = {"obs_embed": (args.obs_dim, d), "act_embed": (args.act_dim, d), "head_1": (d, cfg.head_hidden),
              "head_2": (cfg.head_hidden, 1)}
    for layer in range(n_layers):
        shapes.update({f"{layer}_qkv": (2, d, 3 * d), f"{layer}_out": (2, d, d), f"{layer}_mlp_in": (2, d, hidden),
                       f"{layer}_mlp_out": (2, hidden, d)})
    weight_keys = jax.random.split(key_weights, len(shapes))
    weights = {k: 0.02 * jax.random.normal(wk, shape, compute) for wk, (k, shape) in zip(weight_keys, shapes.items())}

    def skeleton(weights):
        x = jnp.stack([obs @ weights["obs_embed"], act @ weights["act_embed"]])  # [2, segs, T, d]
        for layer in range(n_layers):
            qkv = jnp.einsum("nstd,nde->nste", x, weights[f"{layer}_qkv"]).reshape(2, segs, steps, 3, heads, -1)
            q, k, v = qkv[:, :, :, 0], qkv[:, :, :, 1], qkv[:, :, :, 2]
            if layer >= cfg.n_intra_layer:  # cross-modal: keys and values from the other stream
                k, v = k[::-1], v[::-1]
            scores = jnp.einsum("nsqhc,nskhc->nshqk", q, k)
            mixed = jnp.einsum("nshqk,nskhc->nsqhc", scores, v).reshape(2, segs, steps, d)
            x = x + jnp.einsum("nstd,nde->nste", mixed, weights[f"{layer}_out"])
            inner = jnp.einsum("nstd,ndh->nsth", x, weights[f"{layer}_mlp_in"])
            x = x + jnp.einsum("nsth,nhd->nstd", inner, weights[f"{layer}_mlp_out"])
        rewards = (x.mean(0) @ weights["head_1"]) @ weights["head_2"]
        return rewards.astype(jnp.float32).sum()

    grad = jax.jit(jax.grad(skeleton))
    start = time.perf_counter()
    _block(grad(weights))
    compile_s = time.perf_counter() - start
    repeats = max(10, args.steps)
    start = time.perf_counter()
    for _ in range(repeats):
        out = grad(weights)
    _block(out)
    seconds = (time.perf_counter() - start) / repeats
    tokens = 2 * segs * steps
    per_token = (2 * d * 3 * d + 2 * d * d + 2 * 2 * d * hidden) * n_layers + 4 * steps * d * n_layers
    flops = 3 * (tokens * per_token + segs * steps * 2 * (args.obs_dim * d + args.act_dim * d + d * cfg.head_hidden))
    return {"model": name, "pairs": n_pairs, "dtype": dtype, "floor_ms_per_step": 1e3 * seconds,
            "floor_compile_s": compile_s, "step_tflop": flops / 1e12, "floor_tflop_per_s": flops / seconds / 1e12}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny models, T=10, few steps (CPU smoke run)")
    parser.add_argument("--models", default="PrefMMT,PT")
    parser.add_argument("--pairs", default="256,100", help="number of training pairs (256: PT batch; 100 queries)")
    parser.add_argument("--batch_size", type=int, default=256)
    parser.add_argument("--query_len", type=int, default=100)
    parser.add_argument("--obs_dim", type=int, default=17)
    parser.add_argument("--act_dim", type=int, default=6)
    parser.add_argument("--steps", type=int, default=300, help="timed fused steps")
    parser.add_argument("--baseline_steps", type=int, default=100, help="timed per-step-loop steps")
    parser.add_argument("--skip_baseline", action="store_true", help="time the fused path only")
    parser.add_argument("--dtypes", default="float32",
                        help="comma-separated compute dtypes (float32, bfloat16; params stay float32)")
    parser.add_argument("--dropout_prng", default="threefry", choices=("threefry", "rbg"),
                        help="RewardTrainConfig.dropout_prng: generator of the dropout masks")
    parser.add_argument("--set", default="", metavar="FIELD=VALUE,...",
                        help="model-config overrides for a diagnostic row, e.g. attn_dropout=0,resid_dropout=0")
    parser.add_argument("--floor", action="store_true",
                        help="also time PrefMMT's matmuls alone (a lower bound on its step) and print the ratio")
    args = parser.parse_args(argv)
    args.overrides = {k: float(v) for k, v in (item.split("=", 1) for item in args.set.split(",") if item)}
    if args.quick:
        args.query_len, args.steps, args.baseline_steps = 10, 20, 10
        args.pairs = "16" if args.pairs == "256,100" else args.pairs
        args.batch_size = 16 if args.batch_size == 256 else args.batch_size

    device = jax.devices()[0]
    prng = jax.config.jax_default_prng_impl
    print(f"device: {device.platform} {device.device_kind}; jax {jax.__version__}; PRNG {prng}, "
          f"dropout masks {args.dropout_prng}; "
          f"overrides {args.overrides or 'none'}; XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}", flush=True)
    rows = []
    dtypes = args.dtypes.split(",")
    for name in args.models.split(","):
        for n_pairs in (int(p) for p in args.pairs.split(",")):
            for dtype in dtypes:
                row = bench_one(name, n_pairs, dtype, dtype == dtypes[0] and not args.skip_baseline, args)
                rows.append(row)
                line = (f"{name:8s} {row['dtype']:8s} pairs {n_pairs:4d} (batch {row['batch']}, T {row['T']}): "
                        f"fused {row['fused_ms_per_step']:8.2f} ms/step ({row['fused_steps_per_s']:7.1f} steps/s)"
                        f" | compile {row['fused_compile_s']:.1f}s")
                if "baseline_ms_per_step" in row:
                    line += (f" | per-step loop {row['baseline_ms_per_step']:8.2f} ms/step (compile "
                             f"{row['step_compile_s']:.1f}s) | ratio {row['ratio_fused_over_baseline']:.2f}x")
                print(line, flush=True)
    floors = []
    if args.floor:
        for row in [r for r in rows if r["model"] == "PrefMMT"]:
            floor = matmul_floor("PrefMMT", row["pairs"], row["dtype"], args)
            floor["ratio_step_over_floor"] = row["fused_ms_per_step"] / floor["floor_ms_per_step"]
            floors.append(floor)
            print(f"PrefMMT  {row['dtype']:8s} pairs {row['pairs']:4d}: matmuls alone {floor['floor_ms_per_step']:.2f} "
                  f"ms/step ({floor['step_tflop']:.3f} TFLOP, {floor['floor_tflop_per_s']:.0f} TFLOP/s) | the real "
                  f"step is {floor['ratio_step_over_floor']:.2f}x that | 10k steps at the floor: "
                  f"{10 * floor['floor_ms_per_step']:.1f} s", flush=True)
    result = {"bench": "reward_training", "device": f"{device.platform}:{device.device_kind}",
              "jax": jax.__version__, "prng": prng, "dropout_prng": args.dropout_prng, "overrides": args.overrides,
              "quick": args.quick, "dtypes": dtypes, "rows": rows, "floors": floors}
    fewest = min(int(p) for p in args.pairs.split(","))
    target = [r for r in rows if r["model"] == "PrefMMT" and r["pairs"] == fewest]
    if target:
        best = max(target, key=lambda r: r["fused_steps_per_s"])
        projected = 10000 / best["fused_steps_per_s"]
        result["projected_10k_prefmmt_steps_s"] = projected
        result["target_10k_steps_s"] = 30.0
        print(f"projected 10k PrefMMT steps with {best['pairs']} queries ({best['dtype']}): {projected:.1f} s "
              f"(target <= 30 s on H100, excluding {best['fused_compile_s']:.1f} s compile)", flush=True)
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
