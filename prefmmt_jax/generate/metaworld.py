"""MetaWorld datasets (sweep-into, drawer-open, button-press, window-close) in D4RL format.

Behaviour (IPL's idea, metaworld_facts §4): metaworld's scripted expert policies
(``metaworld.policies``) with Gaussian action noise of std sigma for each sigma in
``noise_levels`` (default 0.1, 0.3, 0.5, 1.0), plus a uniform-random policy, each for
``episodes_per_level`` episodes; with ``include_cross_task`` also IPL's cross-env episodes (the
scripted policy of one of the other three tasks, at the lowest noise level, in this task's env);
actions clipped to [-1, 1] and stored as executed. The env is
``prefmmt_jax.envs.metaworld`` (v3, goal visible, random object/goal per reset, 500 steps), the
same one evaluation uses. Episodes never terminate (``terminals`` all False); the 500th step is a
``timeout``. Kept per step: ``infos/success`` (0/1), ``infos/noise`` (sigma; -1 = random policy,
-2 = cross-task), ``infos/episode`` (episode id), and the simulator state a frame needs to be drawn
again (``prefmmt_jax.labeling``): ``infos/qpos``, ``infos/qvel``, ``infos/mocap_pos``,
``infos/mocap_quat``, ``infos/body_pos``, ``infos/site_pos`` (``envs.metaworld.render_state``,
the state BEFORE the row's action, like ``observations``). ``DATA_LAYOUT`` enters the recipe hash. Attrs record the per-level success rates (and,
for cross-task, which task's policy ran how many episodes).

The episodes run on ``resolve_workers`` processes (one per core by default). Env stepping and
resets are about 85 % of a build, the scripted policies about 8 % and the render-state copies about
5 %; all three run in the workers. The main process draws every batch's noise from the one
generator in the single-process order and hands each lane its share, so the arrays do not depend
on the worker count. A script that calls ``build_task`` needs the usual
``if __name__ == "__main__":`` guard (spawned workers import the main module).
"""
from __future__ import annotations

import json
import os
from typing import Callable, Dict, List, NamedTuple, Optional

import numpy as np

from prefmmt_jax import __version__
from prefmmt_jax import tasks as catalogue
from prefmmt_jax.data.atomic import atomic_write_bytes
from prefmmt_jax.data.d4rl import write_d4rl_hdf5
from prefmmt_jax.envs.metaworld import available_cores
from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.generate.metaworld_experts import expert_description, policy_in
from prefmmt_jax.generate.presets import MetaWorldPreset

TASKS = catalogue.METAWORLD_TASKS    # the task catalogue (prefmmt_jax.tasks)
# 2: rows carry the render state (infos/qpos, ...). Part of the dataset's recipe hash, so files
# written before it are rebuilt.
DATA_LAYOUT = 2
RANDOM_LEVEL = -1.0
CROSS_TASK_LEVEL = -2.0
# Worker processes of the build (``resolve_workers``): a positive integer or "auto".
WORKERS_ENV = "PREFMMT_METAWORLD_WORKERS"
# "auto" gives a worker at least this many env steps (5-10 s of CPU), about what one takes to start.
MIN_STEPS_PER_WORKER = 10_000


def dataset_path(root: str, task: str) -> str:
    return os.path.join(root, "metaworld", f"{task}.hdf5")


def noisy_policy(expert: Callable, sigma: float, rng: np.random.Generator) -> Callable:
    def policy(obs):
        act = np.asarray(expert(obs), dtype=np.float64)
        return np.clip(act + sigma * rng.standard_normal(act.shape), -1.0, 1.0)
    return policy


def random_policy(n: int, rng: np.random.Generator) -> Callable:
    return lambda obs: rng.uniform(-1.0, 1.0, size=(n, 4))


def _episodes_to_rows(rollout, level: float, first_episode: int) -> Dict[str, np.ndarray]:
    n, t = rollout.actions.shape[:2]
    obs = rollout.observations                                   # [n, T+1, 39]
    timeouts = np.zeros((n, t), bool)
    timeouts[:, -1] = True
    states = {f"infos/{name}": value[:, :-1].reshape(n * t, -1).astype(np.float32)
              for name, value in (rollout.render_states or {}).items()}
    return {**states, "observations": obs[:, :-1].reshape(n * t, -1),
            "next_observations": obs[:, 1:].reshape(n * t, -1),
            "actions": np.clip(rollout.actions, -1.0, 1.0).reshape(n * t, -1),
            "rewards": rollout.rewards.reshape(-1), "terminals": np.zeros(n * t, bool),
            "timeouts": timeouts.reshape(-1), "infos/success": rollout.successes.reshape(-1).astype(np.float32),
            "infos/noise": np.full(n * t, level, np.float32),
            "infos/episode": np.repeat(np.arange(first_episode, first_episode + n), t).astype(np.int32)}


def _level_name(level: float) -> str:
    return {RANDOM_LEVEL: "random", CROSS_TASK_LEVEL: "cross_task"}.get(level, f"noise_{level:g}")


def resolve_workers(workers: Optional[int], n_steps: int) -> int:
    """Worker processes for a build of ``n_steps`` env steps.

    ``workers`` (else ``$PREFMMT_METAWORLD_WORKERS``, a positive integer or ``auto``) fixes the
    count; 1 is the in-process build. ``auto``: one per core, but at least ``MIN_STEPS_PER_WORKER``
    steps each, because a worker takes seconds to start (spawn, imports).
    """
    source = "workers"
    if workers is None:
        raw = os.environ.get(WORKERS_ENV, "").strip()
        source = WORKERS_ENV
        if raw and raw.lower() != "auto":
            try:
                workers = int(raw)
            except ValueError:
                workers = raw
    if workers is not None:
        if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
            raise PrefMMTInputError(f"got {workers!r}", field=source, expected="a positive integer"
                                    + (" or 'auto'" if source == WORKERS_ENV else " or None (auto)"))
        return int(workers)
    return max(1, min(available_cores(), int(n_steps) // MIN_STEPS_PER_WORKER))


class _Batch(NamedTuple):
    """One batch of ``n_envs`` lanes, in the order the single-process build runs them."""

    level_index: int
    level: float
    index: int              # batch within the level
    source: Optional[str]   # cross-task: whose scripted policy runs
    keep: int               # lanes kept (the last batch of a level may keep fewer)
    first_episode: int


class _Lanes(NamedTuple):
    """What a worker needs to replay lanes ``first_lane ..`` of one batch exactly."""

    task: str
    first_lane: int
    seed: int               # the batch's rollout seed
    steps: int
    policy_task: Optional[str]   # None: uniform random (``noise`` holds the actions)
    sigma: float
    noise: np.ndarray       # [steps, lanes, 4]: these lanes' share of the batch's draws
    level: float
    first_episode: int


def _rollout_seed(seed: int, level_index: int, batch: int) -> int:
    return seed * 1000 + level_index * 100 + batch


def _sync_batches(task, preset, seed, plan, rng, cross_sigma):
    """Every batch in one process: ``n_envs`` lanes stepped together, the policy drawing noise as it acts."""
    from prefmmt_jax.envs.metaworld import MetaWorldBatch

    expert = policy_in(task, task)
    experts = {t: policy_in(task, t) for t in {p.source for p in plan if p.source is not None}}
    with MetaWorldBatch(task, preset.n_envs, seed=seed) as batch:
        for p in plan:
            if p.level == RANDOM_LEVEL:
                policy = random_policy(preset.n_envs, rng)
            elif p.level == CROSS_TASK_LEVEL:
                policy = noisy_policy(experts[p.source], cross_sigma, rng)
            else:
                policy = noisy_policy(expert, p.level, rng)
            roll = batch.rollout(policy, seed=_rollout_seed(seed, p.level_index, p.index), record=True,
                                 max_steps=preset.episode_length)
            keep = p.keep
            for name in ("observations", "actions", "rewards", "successes"):
                setattr(roll, name, getattr(roll, name)[:keep])
            roll.render_states = {k: v[:keep] for k, v in roll.render_states.items()}
            yield ([_episodes_to_rows(roll, p.level, p.first_episode)], roll.success[:keep].tolist(),
                   roll.returns[:keep].tolist())


# Per worker process: one env batch per (task, width), re-laned for each unit (a reset does not
# depend on earlier episodes, see envs.metaworld).
_WORKER_ENVS: Dict[tuple, object] = {}
_WORKER_EXPERTS: Dict[tuple, Callable] = {}


def _worker_init() -> None:
    # Workers run CPU MuJoCo only. Should anything there touch JAX (imported with prefmmt_jax.envs),
    # it stays on the CPU instead of claiming accelerator memory once per worker.
    import jax

    jax.config.update("jax_platforms", "cpu")


def _run_lanes(unit: _Lanes):
    """Some lanes of one batch in a worker: the env steps and actions those lanes have in the batch."""
    from prefmmt_jax.envs.metaworld import MetaWorldBatch

    width = unit.noise.shape[1]
    if (unit.task, width) not in _WORKER_ENVS:
        _WORKER_ENVS[unit.task, width] = MetaWorldBatch(unit.task, width)
    batch = _WORKER_ENVS[unit.task, width]
    batch.set_first_lane(unit.first_lane)
    which = (unit.task, unit.policy_task)          # the env's own expert differs from MetaWorld's
    if unit.policy_task is not None and which not in _WORKER_EXPERTS:
        _WORKER_EXPERTS[which] = policy_in(*which)
    expert = _WORKER_EXPERTS.get(which)
    step = iter(range(unit.steps))

    def policy(obs):       # noisy_policy / random_policy with the draws made in advance
        noise = unit.noise[next(step)]
        if expert is None:
            return noise
        act = np.asarray(expert(obs), dtype=np.float64)
        return np.clip(act + unit.sigma * noise, -1.0, 1.0)

    roll = batch.rollout(policy, seed=unit.seed, record=True, max_steps=unit.steps)
    if roll.actions.shape[1] != unit.steps:     # the noise of later steps would belong to nothing
        raise RuntimeError(f"{unit.task} lanes from {unit.first_lane} ended after {roll.actions.shape[1]} "
                           f"of {unit.steps} steps")
    return _episodes_to_rows(roll, unit.level, unit.first_episode), roll.success.tolist(), roll.returns.tolist()


def _unit_lanes(plan, n_envs: int, workers: int) -> Dict[int, List[tuple]]:
    """Lane ranges [a, b) each batch (by its kept lanes) is cut into: about a quarter of a
    worker's share of the episodes (so the pool balances), at most a batch (a step of fewer lanes
    costs more per lane: 0.67 ms a lane-step alone, 0.54 ms with 8, on 2 cores)."""
    width = max(1, min(n_envs, sum(p.keep for p in plan) // (4 * workers)))
    return {p.keep: [(int(c[0]), int(c[-1]) + 1) for c in np.array_split(np.arange(p.keep), -(-p.keep // width))]
            for p in plan}


def _parallel_batches(task, preset, seed, plan, rng, cross_sigma, workers: int):
    """The batches as units of a few lanes on a spawn process pool, results in the plan's order.

    The single-process build draws a batch's noise step by step as [n_envs, 4] arrays from one
    generator; drawing the batch's [steps, n_envs, 4] at once in the same order gives the same
    numbers (numpy fills arrays in C order from the same stream), so each lane gets its exact share.
    Lanes past ``keep`` are drawn for but not run; units as ``_unit_lanes`` cuts them.
    """
    import concurrent.futures
    import multiprocessing

    from prefmmt_jax.envs.metaworld import ACT_DIM

    steps, n = preset.episode_length, preset.n_envs
    chunks = _unit_lanes(plan, n, workers)

    def units():
        for p in plan:
            if p.level == RANDOM_LEVEL:
                noise, policy_task, sigma = rng.uniform(-1.0, 1.0, size=(steps, n, ACT_DIM)), None, 0.0
            else:
                noise = rng.standard_normal((steps, n, ACT_DIM))
                policy_task = p.source if p.level == CROSS_TASK_LEVEL else task
                sigma = cross_sigma if p.level == CROSS_TASK_LEVEL else p.level
            for a, b in chunks[p.keep]:
                yield _Lanes(task, a, _rollout_seed(seed, p.level_index, p.index), steps, policy_task,
                             float(sigma), np.ascontiguousarray(noise[:, a:b]), p.level, p.first_episode + a)

    # spawn: forking a process that already runs JAX threads can deadlock.
    pool = concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                                  initializer=_worker_init)
    try:
        results = pool.map(_run_lanes, units())
        for p in plan:
            got = [next(results) for _ in chunks[p.keep]]
            yield [r[0] for r in got], [x for r in got for x in r[1]], [x for r in got for x in r[2]]
    finally:    # on an error or interrupt, do not run the units still queued
        pool.shutdown(wait=True, cancel_futures=True)


def collect_task(task: str, preset: MetaWorldPreset, seed: int, progress: bool = True,
                 workers: Optional[int] = None):
    """Rows of all levels for one task, and per-level stats.

    ``workers`` > 1 runs the episodes on that many processes (``resolve_workers``); the arrays are
    the same bit for bit whatever the count.
    """
    from prefmmt_jax.progress import progress_bar

    if preset.episode_length > 500:
        raise PrefMMTInputError(f"episode_length {preset.episode_length}", field="episode_length",
                                expected="<= 500 (MetaWorld's max_path_length)")
    levels = ([float(s) for s in preset.noise_levels] + ([RANDOM_LEVEL] if preset.include_random else [])
              + ([CROSS_TASK_LEVEL] if preset.include_cross_task else []))
    others = [t for t in TASKS if t != task]
    cross_sigma = min((float(s) for s in preset.noise_levels), default=0.0)
    n_batches = -(-preset.episodes_per_level // preset.n_envs)
    plan: List[_Batch] = []
    n_episodes = 0
    for li, level in enumerate(levels):
        for b in range(n_batches):
            keep = min(preset.n_envs, preset.episodes_per_level - b * preset.n_envs)
            # cross-task: the other tasks in turn, one per batch of lanes
            source = others[b % len(others)] if level == CROSS_TASK_LEVEL else None
            plan.append(_Batch(li, level, b, source, keep, n_episodes))
            n_episodes += keep
    workers = min(resolve_workers(workers, n_episodes * preset.episode_length), max(1, n_episodes))
    rng = np.random.default_rng(seed)
    batches = (_sync_batches(task, preset, seed, plan, rng, cross_sigma) if workers == 1 else
               _parallel_batches(task, preset, seed, plan, rng, cross_sigma, workers))
    parts: List[Dict] = []
    succ: List[list] = [[] for _ in levels]
    rets: List[list] = [[] for _ in levels]
    sources: Dict[str, int] = {}
    bar = progress_bar(total=len(plan), progress=progress, desc=f"MetaWorld {task}", leave=False)
    try:
        for p, (rows, batch_succ, batch_rets) in zip(plan, batches):
            parts += rows
            succ[p.level_index] += batch_succ
            rets[p.level_index] += batch_rets
            if p.source is not None:
                sources[p.source] = sources.get(p.source, 0) + p.keep
            bar.update(1)
    finally:    # closes the env batch or the worker pool now, not when collected
        batches.close()
        bar.close()
    stats: Dict[str, Dict] = {}
    for li, level in enumerate(levels):
        name = _level_name(level)
        stats[name] = {"success_rate": float(np.mean(succ[li])), "mean_return": float(np.mean(rets[li])),
                       "episodes": len(succ[li])}
        if level == CROSS_TASK_LEVEL:
            stats[name].update(policies=sources, noise=cross_sigma)
    rows = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return rows, stats


def build_task(task: str, preset: MetaWorldPreset, preset_name: str, root: str, seed: int,
               progress: bool = True) -> Dict:
    """Writes ``<root>/metaworld/<task>.hdf5``; returns the per-level stats."""
    if task not in TASKS:
        raise PrefMMTInputError(f"unknown MetaWorld task {task!r}", field="task", expected=f"one of {TASKS}")
    rows, stats = collect_task(task, preset, seed, progress)
    attrs = {"env": task, "task": task,
             "policy": f"{expert_description(task)} + Gaussian action noise; uniform random"
                       + ("; other tasks' scripted policies (cross-task)" if preset.include_cross_task else ""),
             "recipe": "IPL-style noisy scripted rollouts (noise levels x episodes) + random episodes"
                       + (" + cross-task episodes" if preset.include_cross_task else ""),
             "noise_levels": [float(s) for s in preset.noise_levels], "include_random": preset.include_random,
             "include_cross_task": preset.include_cross_task,
             "episodes_per_level": preset.episodes_per_level, "max_episode_steps": preset.episode_length,
             "preset": preset_name, "version": __version__, "seed": int(seed), "synthetic": True,
             "goal_visible": True, "metaworld_version": "v3", "level_stats": stats}
    write_d4rl_hdf5(dataset_path(root, task), rows, attrs)
    return stats


def reference_returns(task: str, stats: Dict, root: str) -> str:
    """Random and expert (least-noise level) returns / success rates measured in our env."""
    lowest = min((k for k in stats if k.startswith("noise_")), key=lambda k: float(k[6:]), default=None)
    entry = {"task": task, "random": stats.get("random", {}).get("mean_return"),
             "random_success": stats.get("random", {}).get("success_rate"),
             "expert": stats[lowest]["mean_return"] if lowest else None,
             "expert_success": stats[lowest]["success_rate"] if lowest else None,
             "expert_policy": f"{expert_description(task)}, {lowest}", "levels": stats,
             "note": "MetaWorld is scored by success rate; returns are for reference only"}
    path = os.path.join(root, "references", f"{task}.json")
    atomic_write_bytes(path, json.dumps(entry, indent=1).encode())
    return path
