"""Train a preference reward model: `python -m prefmmt_jax.train_reward` (`prefmmt-train-reward`).

PT-like flags (`JaxPref/new_preference_reward_main.py`):

    python -m prefmmt_jax.train_reward --env hopper-medium-replay-v2 --dataset hopper-mr.hdf5 \\
        --data_dir human_labels --model_type PrefMMT --num_query 100 --n_epochs 10000 --seed 0

Inputs
- `--dataset`: a D4RL-format HDF5 file (default `{data_dir}/{env}.hdf5`). Indices of the labels point
  into `qlearning_dataset` of it, as in PT.
- labels: `--labels FILE_OR_FOLDER`, or found under `--data_dir`: `{env}.npz`, `{env}.json`,
  `{env}/labels.npz|json` (our formats, no pickle) or PT's `{env}/` folder of three pickles, which is
  read only with `--trust_pickle`.
- `--selection split` (default, disjoint train / held-out) or `last_k` (PT: held-out ⊂ train).

Outputs in the run dir `{output_dir}/{env}/{model_type}/s{seed}` (PT's layout without `comment`):
`metrics.csv`, `metrics.json`, `learning_curves.png`, `analysis/` (held-out agreement with the
teachers and, for PrefMMT / PT, attention plots: `prefmmt_jax.analysis`), `best_reward_model/` and
`final_reward_model/` (orbax + JSON; `load_reward_model(run_dir)`), `checkpoints/` (resume: rerun
the same command), and with `--export_pt` PT's `best_model.pkl` / `model.pkl`.
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import os
import sys
import time
from typing import Sequence


from prefmmt_jax.errors import PrefMMTInputError

METRIC_COLUMNS = ("epoch", "step", "lr", "train_loss", "train_acc", "eval_loss", "eval_acc", "eval_ties")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="prefmmt-train-reward", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", required=True, help="task id, e.g. hopper-medium-replay-v2 (names the label folder)")
    p.add_argument("--model_type", default="PrefMMT",
                   help="MR, PrefLSTM, PT, PrefMMT, PrefIntra, PrefInter (PT names PrefTransformer, NMR accepted)")
    p.add_argument("--dataset", default=None, help="D4RL-format HDF5 file (default {data_dir}/{env}.hdf5)")
    p.add_argument("--data_dir", default="./human_label", help="label folder root (PT: ./human_label)")
    p.add_argument("--labels", default=None, help="a label file (.npz/.json) or a PT label folder")
    p.add_argument("--trust_pickle", action="store_true", help="allow reading PT's pickled label files")
    p.add_argument("--num_query", type=int, default=100, help="use the last K labels (PT's pool)")
    p.add_argument("--query_len", type=int, default=None, help="segment length (default: the labels')")
    p.add_argument("--batch_size", type=int, default=256)
    p.add_argument("--n_epochs", type=int, default=10000)
    p.add_argument("--eval_every", type=int, default=5, help="epochs between held-out evaluations (PT eval_period)")
    p.add_argument("--ckpt_every", type=int, default=0, help="epochs between resume checkpoints (0: at each eval)")
    p.add_argument("--seed", type=int, default=42)
    p.add_argument("--data_seed", type=int, default=42, help="seed of the train / held-out split")
    p.add_argument("--preset", default="paper", choices=("paper", "tiny"))
    p.add_argument("--selection", default="split", choices=("split", "last_k"))
    p.add_argument("--heldout_fraction", type=float, default=0.1)
    p.add_argument("--lr", type=float, default=None, help="base learning rate (default: per model)")
    p.add_argument("--weight_decay", type=float, default=None)
    p.add_argument("--max_episode_steps", type=int, default=None,
                   help="for files without timeouts (default: the file's attribute, else 1000)")
    p.add_argument("--output_dir", default="./logs/pref_reward")
    p.add_argument("--export_pt", action="store_true", help="also write PT's best_model.pkl / model.pkl")
    p.add_argument("--early_stop", action="store_true")
    p.add_argument("--dropout_prng", default="threefry", choices=("threefry", "rbg"),
                   help="generator of the dropout masks (rbg: XLA's RngBitGenerator, faster on GPU)")
    p.add_argument("--no_progress", action="store_true", help="no progress bar")
    return p


def _find_labels(args) -> str:
    if args.labels:
        return args.labels
    root, env = args.data_dir, args.env
    for candidate in (os.path.join(root, f"{env}.npz"), os.path.join(root, f"{env}.json"),
                      os.path.join(root, env, "labels.npz"), os.path.join(root, env, "labels.json"),
                      os.path.join(root, env)):
        if os.path.exists(candidate):
            return candidate
    raise PrefMMTInputError("no label file found", file=root, field="data_dir",
                            expected=f"{env}.npz, {env}.json, {env}/labels.npz|json or PT's {env}/ folder")


def load_label_source(path: str, trust_pickle: bool, query_len: int | None = None):
    from prefmmt_jax.data import load_labels, load_pt_labels
    if os.path.isdir(path):
        ours = [n for n in ("labels.npz", "labels.json") if os.path.isfile(os.path.join(path, n))]
        if ours:
            return load_labels(os.path.join(path, ours[0]))
        # PT's D4RL files do not record T (100 for every D4RL task); --query_len sets it, as in PT
        return load_pt_labels(path, trust_pickle=trust_pickle, query_len=query_len)
    return load_labels(path)


def _atomic_text(path: str, text: str) -> None:
    from prefmmt_jax.data.atomic import atomic_write_bytes
    atomic_write_bytes(path, text.encode("utf-8"))


def write_metrics(run_dir: str, history: list[dict], summary: dict) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=METRIC_COLUMNS, extrasaction="ignore")
    writer.writeheader()
    for row in history:
        writer.writerow({k: row.get(k, "") for k in METRIC_COLUMNS})
    _atomic_text(os.path.join(run_dir, "metrics.csv"), buffer.getvalue())
    from prefmmt_jax.training.checkpoint import _json_safe
    _atomic_text(os.path.join(run_dir, "metrics.json"),
                 json.dumps(_json_safe(dict(summary, history=history)), indent=1, sort_keys=True) + "\n")


def plot_curves(path: str, history: list[dict], title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from prefmmt_jax.data.atomic import atomic_path
    epochs = [r["epoch"] for r in history]
    fig, (ax_loss, ax_acc) = plt.subplots(1, 2, figsize=(9, 3.5))
    ax_loss.plot(epochs, [r["train_loss"] for r in history], label="train")
    ax_acc.plot(epochs, [r["train_acc"] for r in history], label="train")
    if history and "eval_loss" in history[0]:
        ax_loss.plot(epochs, [r["eval_loss"] for r in history], label="held-out")
        ax_acc.plot(epochs, [r["eval_acc"] for r in history], label="held-out")
    ax_loss.set(xlabel="epoch", ylabel="BT cross-entropy", title=title)
    ax_acc.set(xlabel="epoch", ylabel="accuracy (non-tie)", ylim=(0, 1))
    for ax in (ax_loss, ax_acc):
        ax.legend()
        ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def run(args) -> dict:
    from prefmmt_jax.data import load_d4rl_hdf5, make_pair_batch, qlearning_dataset, select_queries
    from prefmmt_jax.models import get_config
    from prefmmt_jax.training import checkpoint as ckpt
    from prefmmt_jax.training.config import canonical_model_name, default_hparams, default_train_config
    from prefmmt_jax.training.reward_model import BEST_MODEL_DIR, CHECKPOINTS_DIR, FINAL_MODEL_DIR
    from prefmmt_jax.training.trainer import fit

    model_type = canonical_model_name(args.model_type)
    dataset_path = args.dataset or os.path.join(args.data_dir, f"{args.env}.hdf5")
    raw = load_d4rl_hdf5(dataset_path)
    max_steps = args.max_episode_steps or int(raw.get("attrs", {}).get("max_episode_steps", 1000) or 1000)
    qdata = qlearning_dataset(raw, max_episode_steps=max_steps)
    label_path = _find_labels(args)
    labels = load_label_source(label_path, args.trust_pickle, args.query_len)
    query_len = labels.query_len if args.query_len is None else args.query_len
    train_labels, held_labels = select_queries(labels, args.num_query, rule=args.selection,
                                               heldout_fraction=args.heldout_fraction, seed=args.data_seed)
    train_pairs = make_pair_batch(qdata, train_labels, query_len, file=label_path)
    held_pairs = make_pair_batch(qdata, held_labels, query_len, file=label_path) if len(held_labels) else None

    model_cfg = get_config(model_type, args.preset)
    train_cfg = default_train_config(model_type, batch_size=args.batch_size, n_epochs=args.n_epochs,
                                     query_len=query_len, num_query=len(train_labels), eval_every=args.eval_every,
                                     ckpt_every=args.ckpt_every, early_stop=args.early_stop,
                                     dropout_prng=args.dropout_prng)
    overrides = {k: v for k, v in (("lr", args.lr), ("weight_decay", args.weight_decay)) if v is not None}
    hparams = default_hparams(model_type, **overrides)

    run_dir = os.path.join(args.output_dir, args.env, model_type, f"s{args.seed}")
    os.makedirs(run_dir, exist_ok=True)
    obs_dim, act_dim = int(train_pairs["observations"].shape[-1]), int(train_pairs["actions"].shape[-1])
    print(f"[train_reward] {model_type} ({args.preset}) on {args.env}: {len(train_labels)} train / "
          f"{len(held_labels)} held-out pairs, T={query_len}, obs {obs_dim}, act {act_dim}, "
          f"{train_cfg.steps_per_epoch} steps/epoch, {args.n_epochs} epochs -> {run_dir}", flush=True)
    start = time.time()
    result = fit(model_cfg, train_cfg, hparams, train_pairs, held_pairs, seed=args.seed,
                 ckpt_dir=os.path.join(run_dir, CHECKPOINTS_DIR), progress=not args.no_progress)
    seconds = time.time() - start
    ckpt.save_reward_model(os.path.join(run_dir, BEST_MODEL_DIR), model_cfg, result.best_params, obs_dim, act_dim,
                           query_len=query_len, info={"epoch": int(result.best_epoch), "selection_loss": result.best_loss})
    ckpt.save_reward_model(os.path.join(run_dir, FINAL_MODEL_DIR), model_cfg, result.state.params, obs_dim,
                           act_dim, query_len=query_len, info={"epoch": int(result.state.epoch)})
    variant = {k: v for k, v in vars(args).items()}
    summary = {"env": args.env, "model_type": model_type, "preset": args.preset, "seed": args.seed,
               "dataset": dataset_path, "labels": label_path, "selection": args.selection,
               "num_query": args.num_query, "heldout_fraction": args.heldout_fraction, "data_seed": args.data_seed,
               "n_train": len(train_labels), "n_heldout": len(held_labels), "query_len": query_len,
               "model_config": model_cfg.to_dict(), "train_config": train_cfg.to_dict(),
               "hparams": hparams.to_dict(), "best_epoch": int(result.best_epoch),
               "best_selection_loss": result.best_loss, "epochs_done": int(result.state.epoch),
               "stopped_early": result.stopped_early, "seconds_this_call": seconds,
               "selection_metric": "eval_loss" if held_pairs is not None else "train_loss"}
    write_metrics(run_dir, result.history, summary)
    if result.history:
        plot_curves(os.path.join(run_dir, "learning_curves.png"), result.history, f"{model_type} {args.env}")
    from prefmmt_jax.analysis.report import analyze_training_run   # held-out agreement, Fig. 3 / 4
    analyze_training_run(run_dir, qdata, labels, train_labels, seed=args.seed, raw=raw, log=print,
                         title=f"{model_type} on {args.env}, seed {args.seed} ({args.preset} preset)")
    if args.export_pt:
        from prefmmt_jax.compat.export import export_pt_checkpoint
        export_pt_checkpoint(run_dir, result.state, best_params=result.best_params, variant=variant,
                             best_epoch=int(result.best_epoch))
    last = result.history[-1] if result.history else {}
    print(f"[train_reward] done in {seconds:.1f}s: best epoch {result.best_epoch}, "
          f"held-out loss {last.get('eval_loss', float('nan')):.4f}, acc {last.get('eval_acc', float('nan')):.3f}",
          flush=True)
    return dict(summary, run_dir=run_dir, history=result.history)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        run(args)
    except PrefMMTInputError as exc:
        print(f"prefmmt-train-reward: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
