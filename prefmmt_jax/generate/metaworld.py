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
"""
from __future__ import annotations

import json
import os
from typing import Callable, Dict, List

import numpy as np

from prefmmt_jax import __version__
from prefmmt_jax.data.atomic import atomic_write_bytes
from prefmmt_jax.data.d4rl import write_d4rl_hdf5
from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.generate.presets import MetaWorldPreset

TASKS = ("sweep-into", "drawer-open", "button-press", "window-close")
# 2: rows carry the render state (infos/qpos, ...). Part of the dataset's recipe hash, so files
# written before it are rebuilt.
DATA_LAYOUT = 2
RANDOM_LEVEL = -1.0
CROSS_TASK_LEVEL = -2.0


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


def collect_task(task: str, preset: MetaWorldPreset, seed: int, progress: bool = True):
    """Rows of all levels for one task, and per-level stats."""
    from tqdm.auto import tqdm

    from prefmmt_jax.envs.metaworld import MetaWorldBatch, scripted_policy

    if preset.episode_length > 500:
        raise PrefMMTInputError(f"episode_length {preset.episode_length}", field="episode_length",
                                expected="<= 500 (MetaWorld's max_path_length)")
    levels = ([float(s) for s in preset.noise_levels] + ([RANDOM_LEVEL] if preset.include_random else [])
              + ([CROSS_TASK_LEVEL] if preset.include_cross_task else []))
    expert = scripted_policy(task)
    others = [t for t in TASKS if t != task]
    other_experts = {t: scripted_policy(t) for t in others} if preset.include_cross_task else {}
    cross_sigma = min((float(s) for s in preset.noise_levels), default=0.0)
    rng = np.random.default_rng(seed)
    parts: List[Dict] = []
    stats: Dict[str, Dict] = {}
    n_batches = -(-preset.episodes_per_level // preset.n_envs)
    episode = 0
    bar = tqdm(total=len(levels) * n_batches, desc=f"MetaWorld {task}", disable=not progress, leave=False)
    with MetaWorldBatch(task, preset.n_envs, seed=seed) as batch:
        for li, level in enumerate(levels):
            succ, rets, sources = [], [], {}
            for b in range(n_batches):
                if level == RANDOM_LEVEL:
                    policy = random_policy(preset.n_envs, rng)
                elif level == CROSS_TASK_LEVEL:   # the other tasks in turn, one per batch of lanes
                    source = others[b % len(others)]
                    policy = noisy_policy(other_experts[source], cross_sigma, rng)
                else:
                    policy = noisy_policy(expert, level, rng)
                roll = batch.rollout(policy, seed=seed * 1000 + li * 100 + b, record=True,
                                     max_steps=preset.episode_length)
                keep = min(preset.n_envs, preset.episodes_per_level - b * preset.n_envs)
                if level == CROSS_TASK_LEVEL:
                    sources[source] = sources.get(source, 0) + keep
                for name in ("observations", "actions", "rewards", "successes"):
                    setattr(roll, name, getattr(roll, name)[:keep])
                roll.render_states = {k: v[:keep] for k, v in roll.render_states.items()}
                parts.append(_episodes_to_rows(roll, level, episode))
                episode += keep
                succ += roll.success[:keep].tolist()
                rets += roll.returns[:keep].tolist()
                bar.update(1)
            name = {RANDOM_LEVEL: "random", CROSS_TASK_LEVEL: "cross_task"}.get(level, f"noise_{level:g}")
            stats[name] = {"success_rate": float(np.mean(succ)), "mean_return": float(np.mean(rets)),
                           "episodes": len(succ)}
            if level == CROSS_TASK_LEVEL:
                stats[name].update(policies=sources, noise=cross_sigma)
    bar.close()
    rows = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return rows, stats


def build_task(task: str, preset: MetaWorldPreset, preset_name: str, root: str, seed: int,
               progress: bool = True) -> Dict:
    """Writes ``<root>/metaworld/<task>.hdf5``; returns the per-level stats."""
    if task not in TASKS:
        raise PrefMMTInputError(f"unknown MetaWorld task {task!r}", field="task", expected=f"one of {TASKS}")
    rows, stats = collect_task(task, preset, seed, progress)
    attrs = {"env": task, "task": task,
             "policy": "metaworld scripted expert + Gaussian action noise; uniform random"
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
             "expert_policy": f"scripted, {lowest}", "levels": stats,
             "note": "MetaWorld is scored by success rate; returns are for reference only"}
    path = os.path.join(root, "references", f"{task}.json")
    atomic_write_bytes(path, json.dumps(entry, indent=1).encode())
    return path
