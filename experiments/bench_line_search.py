"""Benchmark: MJX's line-search length (``MjxSolverConfig.ls_iterations``): speed and fidelity.

MJX runs the Newton solver's line search as a fixed-length scan. Under ``vmap`` each of its steps
is computed for every lane, converged or not, so the XML's 50 steps cost 50 even though the search
converges in a few (MuJoCo's C solver stops there). The library's default is 8. For each env and
lane count this prints, against the XML's 50 measured in the same run:
  * env-steps/s of one jitted ``lax.scan`` of ``--steps`` random-action steps, and the ratio;
  * fidelity: whether the whole rollout is bit-identical, and the largest one-step difference in
    (qpos, qvel) from every state of the 50-step rollout, each setting stepping all of them in one
    batch (no chaotic growth in that number).

    python experiments/bench_line_search.py                           # GPU: 64 and 1024 lanes
    python experiments/bench_line_search.py --envs hopper --lanes 8 --steps 50   # CPU smoke

Envs: ``hopper``, ``walker2d``, ``antmaze`` (medium maze, D4RL's free starts), ``ant_floor`` (the
goal reacher's open floor). One JSON line at the end.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax
import jax.numpy as jnp
import numpy as np

from prefmmt_jax.envs.base import MjxSolverConfig

ENVS = ("hopper", "walker2d", "antmaze", "ant_floor")


def make(env_name: str, ls_iterations):
    solver = MjxSolverConfig(ls_iterations=ls_iterations)
    if env_name in ("hopper", "walker2d"):
        from prefmmt_jax.envs.locomotion import make_locomotion
        return make_locomotion(env_name, solver=solver)
    from prefmmt_jax.envs.antmaze import make_antmaze
    if env_name == "antmaze":
        return make_antmaze("medium", eval_mode=False, start="free", solver=solver)
    return make_antmaze("medium", eval_mode=False, walls="none", solver=solver)


def physics_state(state) -> jax.Array:
    return jnp.concatenate([state.pipeline_state.qpos, state.pipeline_state.qvel], axis=-1)


def measure(env_name: str, ls_iterations, lanes: int, steps: int, reps: int = 2):
    """(env, env-steps/s, compile seconds, the states before each step [steps, lanes, ...], the
    (qpos, qvel) after each step [steps, lanes, nq + nv], the actions)."""
    env = make(env_name, ls_iterations)
    actions = jax.random.uniform(jax.random.PRNGKey(1), (steps, lanes, env.action_size), minval=-1.0, maxval=1.0)
    start = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), lanes))

    def body(state, action):
        nxt = jax.vmap(env.step)(state, action)   # no auto-reset: the physics goes on after a fall
        return nxt, (state, physics_state(nxt))

    run = jax.jit(lambda s, a: jax.lax.scan(body, s, a)[1])
    t0 = time.perf_counter()
    jax.block_until_ready(run(start, actions))
    compile_s = time.perf_counter() - t0
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        before, path = jax.block_until_ready(run(start, actions))
        best = min(best, time.perf_counter() - t0)
    return env, lanes * steps / best, compile_s, before, np.asarray(path), actions


def one_step(env, before, actions, steps: int, lanes: int) -> np.ndarray:
    """(qpos, qvel) after one step from each state of a rollout, all states as one batch (the same
    program for every setting, so a difference is the setting's, not the compiler's)."""
    flat = jax.tree_util.tree_map(lambda x: x.reshape((steps * lanes,) + x.shape[2:]), before)
    return np.asarray(physics_state(jax.jit(jax.vmap(env.step))(flat, actions.reshape(steps * lanes, -1))))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=["ant_floor", "antmaze", "hopper"], choices=ENVS)
    parser.add_argument("--lanes", nargs="+", type=int, default=[64, 1024])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--ls", nargs="+", type=int, default=[8, 4], help="line-search lengths against 50")
    args = parser.parse_args(argv)
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}); jax {jax.__version__}", flush=True)
    rows = []
    for env_name in args.envs:
        for lanes in args.lanes:
            base_env, base_rate, base_compile, before, base_path, actions = measure(env_name, None, lanes, args.steps)
            base_next = one_step(base_env, before, actions, args.steps, lanes)
            print(f"{env_name:9s} lanes={lanes:5d} ls=50 (XML): {base_rate:10.1f} env-steps/s, "
                  f"compile {base_compile:5.1f}s", flush=True)
            rows.append({"env": env_name, "lanes": lanes, "ls": 50, "env_steps_per_s": base_rate,
                         "compile_s": base_compile})
            for ls in args.ls:
                env, rate, compile_s, _, path, _ = measure(env_name, ls, lanes, args.steps)
                diff = float(np.abs(one_step(env, before, actions, args.steps, lanes) - base_next).max())
                same = bool(np.array_equal(path, base_path))
                print(f"{env_name:9s} lanes={lanes:5d} ls={ls:2d}:       {rate:10.1f} env-steps/s "
                      f"(x{rate / base_rate:.2f} vs ls 50), compile {compile_s:5.1f}s; rollout "
                      f"{'bit-identical' if same else 'differs'}, one-step max diff {diff:.2e}", flush=True)
                rows.append({"env": env_name, "lanes": lanes, "ls": ls, "env_steps_per_s": rate,
                             "ratio_vs_ls50": rate / base_rate, "compile_s": compile_s,
                             "rollout_bit_identical": same, "one_step_max_diff": diff})
    print(json.dumps({"bench": "line_search", "device": jax.devices()[0].device_kind,
                      "backend": jax.default_backend(), "steps": args.steps, "rows": rows}))


if __name__ == "__main__":
    main()
