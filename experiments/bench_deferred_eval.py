"""What Table 1's deferred evaluation saves on an MJX task: every evaluation point rolled out in one
call after training, against one rollout per point during training (the baseline), in the same run.

Both go through `stages._train_and_evaluate` with the runner's `RunEvaluator` and a training step that
leaves the actors as they are, so only the evaluation is timed: ``--points`` evaluation points of
``--runs`` runs x ``--episodes`` episodes. Each way runs twice and the second (warm) call is timed;
the first includes the rollout's compile (one shape per way).

    python experiments/bench_deferred_eval.py                         # GPU: antmaze-medium-play, 5 runs x 100 episodes, 3 points
    python experiments/bench_deferred_eval.py --task hopper-medium-replay --episodes 10 --points 10
    python experiments/bench_deferred_eval.py --quick                 # CPU smoke run: hopper, 2 x 2, 50 steps

``--curve_episodes N`` times instead the deferred evaluation with every point at ``--episodes`` (the
baseline) against the curve's points at N and the last at ``--episodes`` (Table 1's AntMaze schedule):

    python experiments/bench_deferred_eval.py --points 10 --curve_episodes 25     # GPU: IQL's AntMaze column

The last line printed is one JSON object with every number.
"""
from __future__ import annotations

import argparse
import json
import time
import types

import jax
import jax.numpy as jnp

from prefmmt_jax.envs import evaluation
from prefmmt_jax.rl import iql
from prefmmt_jax.table1 import stages
from prefmmt_jax.table1.config import EvalSchedule


def time_evaluation(task: str, runs: int, episodes: int, points: int, max_steps, deferred: bool,
                    curve_episodes=None):
    env = evaluation._cached_env(evaluation.canonical_task(task), {})
    iql_cfg = iql.IQLConfig(hidden_dims=(256, 256))
    actor = iql.actor_def(iql_cfg, env.action_size)
    params = jax.vmap(lambda k: actor.init(k, jnp.zeros((1, env.observation_size)))["params"])(
        jax.random.split(jax.random.PRNGKey(0), runs))
    states = types.SimpleNamespace(actor=types.SimpleNamespace(params=params))
    schedule = EvalSchedule(every=1, episodes=episodes, curve_episodes=curve_episodes)
    cfg = types.SimpleNamespace(eval_schedule=lambda name: schedule,
                                iql_chunk=1, eval_max_steps=max_steps)
    data = types.SimpleNamespace(spec=types.SimpleNamespace(name=task), reference_source="d4rl",
                                 reference_path=None)
    base = stages.RunEvaluator

    class Evaluator(base):
        def __init__(self, *args):
            super().__init__(*args)
            self.deferred = deferred

    stages.RunEvaluator = Evaluator
    try:
        out = []
        for _ in range(2):                    # the first call compiles the rollout
            t0 = time.perf_counter()
            histories, _, _, seconds = stages._train_and_evaluate(
                cfg, data, actor, lambda st, n: (st, {"actor_loss": jnp.zeros(runs)}), states, points,
                tuple(range(runs)), runs, f"eval {task}")
            out.append(time.perf_counter() - t0)
        return out, seconds, histories
    finally:
        stages.RunEvaluator = base


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--task", default="antmaze-medium-play")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--points", type=int, default=3)
    p.add_argument("--max_steps", type=int, default=None, help="None: the task's episode length")
    p.add_argument("--curve_episodes", type=int, default=None,
                   help="time the deferred evaluation with the curve's points at this many episodes against all at --episodes")
    args = p.parse_args(argv)
    if args.quick:
        args.task, args.runs, args.episodes, args.points, args.max_steps = "hopper-medium-replay", 2, 2, 3, 50
        args.curve_episodes = 1 if args.curve_episodes else None
    if args.curve_episodes:
        return compare_curve_episodes(args)
    inline, _, inline_h = time_evaluation(args.task, args.runs, args.episodes, args.points, args.max_steps, False)
    deferred, _, deferred_h = time_evaluation(args.task, args.runs, args.episodes, args.points, args.max_steps, True)
    same = inline_h == deferred_h
    device = jax.devices()[0].device_kind
    row = {"device": device, "task": args.task, "runs": args.runs, "episodes": args.episodes,
           "points": args.points, "max_steps": args.max_steps, "inline_s": inline[1], "deferred_s": deferred[1],
           "deferred_over_inline": deferred[1] / inline[1], "first_call_s": {"inline": inline[0], "deferred": deferred[0]},
           "same_scores": same}
    print(f"{args.task}: {args.points} points x {args.runs} runs x {args.episodes} episodes on {device}: "
          f"inline {inline[1]:.1f} s, deferred {deferred[1]:.1f} s (x{row['deferred_over_inline']:.2f}); "
          f"first calls {inline[0]:.1f} / {deferred[0]:.1f} s; same scores: {same}")
    print(json.dumps(row))
    return row


def compare_curve_episodes(args) -> dict:
    base, _, base_h = time_evaluation(args.task, args.runs, args.episodes, args.points, args.max_steps, True)
    curve, _, curve_h = time_evaluation(args.task, args.runs, args.episodes, args.points, args.max_steps, True,
                                        args.curve_episodes)
    device = jax.devices()[0].device_kind
    row = {"device": device, "task": args.task, "runs": args.runs, "episodes": args.episodes,
           "curve_episodes": args.curve_episodes, "points": args.points, "max_steps": args.max_steps,
           "all_points_s": base[1], "curve_s": curve[1], "curve_over_all": curve[1] / base[1],
           "first_call_s": {"all_points": base[0], "curve": curve[0]},
           "final_scores": {"all_points": [h[-1][1] for h in base_h], "curve": [h[-1][1] for h in curve_h]}}
    print(f"{args.task}: {args.points} points x {args.runs} runs, deferred, on {device}: every point at "
          f"{args.episodes} episodes {base[1]:.1f} s, the curve's at {args.curve_episodes} and the last at "
          f"{args.episodes} {curve[1]:.1f} s (x{row['curve_over_all']:.2f}); first calls {base[0]:.1f} / {curve[0]:.1f} s")
    print(json.dumps(row))
    return row


if __name__ == "__main__":
    main()
