"""IQL with the task reward on a MetaWorld row: the raw reward against the same reward on the scale of
the row's preference columns.

Table 1's IQL (task reward) column follows IQL's and PT's rule: MetaWorld's reward is used unchanged
(0 to 10 a step, so returns up to about 5,000 over 500 steps), while every preference column trains
IQL, with the same expectile and temperature, on relabelled rewards scaled so that the spread of
episode returns equals the horizon (`rl.relabel.normalize_rewards`, about 1 a step). This runs both in
one vmapped IQL program on the task's generated data, as the runner runs a row (`stages.train_iql`):
  raw     - the column's rewards (`stages.oracle_rewards`);
  scaled  - the task reward through the preference columns' normalisation.
Prints each run's success-rate curve and one JSON line.

    python experiments/iql_task_reward_scale.py --task button-press --updates 300000 --every 100000
"""
from __future__ import annotations

import argparse
import json

import numpy as np


def main(argv=None) -> dict:
    from prefmmt_jax.rl.relabel import compute_dones_float, normalize_rewards, task_horizon
    from prefmmt_jax.table1 import config as tcfg
    from prefmmt_jax.table1 import stages

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="button-press")
    p.add_argument("--updates", type=int, default=300_000)
    p.add_argument("--every", type=int, default=100_000)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seeds", default="0")
    p.add_argument("--data_preset", default="paper")
    p.add_argument("--out", default=None, help="also write the summary JSON here")
    args = p.parse_args(argv)
    spec = tcfg.task_spec(args.task)
    if spec.domain != "metaworld":
        raise SystemExit(f"--task: a MetaWorld task, got {args.task!r} ({spec.domain})")
    seeds = tuple(int(s) for s in args.seeds.split(","))
    cfg = tcfg.preset_config("paper", tasks=(spec.name,), methods=("IQL",), seeds=seeds, iql_updates=args.updates,
                             data_source="generated", data_preset=args.data_preset, results_dir="/tmp/unused",
                             eval_metaworld=tcfg.EvalSchedule(args.every, args.episodes))
    data = stages.load_task(cfg, spec)
    raw = np.asarray(stages.oracle_rewards(cfg, data), np.float32)
    scaled = normalize_rewards(data.dataset["rewards"], compute_dones_float(data.dataset), "metaworld",
                               task_horizon(spec.name))
    names = ("raw",) * len(seeds) + ("scaled",) * len(seeds)
    results = stages.train_iql(cfg, data, np.stack([raw] * len(seeds) + [scaled] * len(seeds)), seeds + seeds, names)
    rows = []
    for name, seed, res in zip(names, seeds + seeds, results):
        curve = [(int(step), float(score)) for step, score in res.history]
        rows.append({"rewards": name, "seed": seed, "curve": curve, "final": res.score,
                     "mean_return": res.extra["final_eval"]["mean_return"]})
        print(f"{spec.name} {name:6s} seed {seed}: success % by updates "
              + ", ".join(f"{s // 1000}k {v:.0f}" for s, v in curve), flush=True)
    summary = {"task": spec.name, "updates": args.updates, "episodes": args.episodes,
               "reward_scale": {"raw_max_step": float(raw.max()), "scaled_max_step": float(scaled.max())},
               "rows": rows}
    line = json.dumps(summary)
    print(line)
    if args.out:
        from prefmmt_jax.data.atomic import atomic_write_bytes
        atomic_write_bytes(args.out, line.encode())
    return summary


if __name__ == "__main__":
    main()
