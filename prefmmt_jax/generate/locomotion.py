"""D4RL-style locomotion datasets (hopper, walker2d) made with our SAC in our MJX envs.

Recipe (D4RL ``scripts/generation/mujoco``, see d4rl_facts §4):
  * train SAC, checkpointing and evaluating (deterministic, ``eval_episodes``) along the way;
  * ``expert``        = the final SAC policy (``expert_checkpoint="final"``) or the best-evaluated
                        one (``"best"``, the full preset: long SAC runs on hopper oscillate),
                        ``expert_transitions`` steps of SAMPLED actions;
  * ``medium``        = the checkpoint before the expert whose eval return is closest to 1/3 of
                        the expert's (``medium_rule="fraction"``), or whose sampled-action return
                        is closest to D4RL's medium level (``"d4rl_level"``), ``medium_transitions``
                        sampled steps;
  * ``medium-replay`` = SAC's replay buffer up to the medium checkpoint;
  * ``medium-expert`` = medium (cut at its last terminal/timeout) + expert, capped at
                        ``medium_expert_max`` rows (D4RL's ``stitch_dataset.py``).
Rollouts run ``rollout_envs`` auto-reset lanes; rows are stored lane after lane, ``timeouts`` at
the time limit (1000) and ``terminals`` on falls, plus ``next_observations``, ``infos/qpos``,
``infos/qvel`` and ``infos/action_log_probs``. A lane's last row is marked as a timeout (the
end of collection truncates that episode), so episodes never run into each other.
Files are named like D4RL's (``hopper-medium-replay-v2.hdf5``) so PT's ``--env`` ids map onto
them, but they are OUR data (attrs ``synthetic = True``, ``source = prefmmt_jax``).
"""
from __future__ import annotations

import dataclasses
import json
import os
from typing import Callable, Dict, Iterable, List, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from prefmmt_jax import __version__
from prefmmt_jax.data.atomic import atomic_write_bytes
from prefmmt_jax.data.d4rl import load_d4rl_hdf5, write_d4rl_hdf5
from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.generate import d4rl_reference
from prefmmt_jax.generate.presets import EXPERT_CHECKPOINTS, MEDIUM_RULES, LocomotionPreset, recipe_hash
from prefmmt_jax.rl import sac

TASKS = ("hopper", "walker2d")
DATASETS = ("medium-replay", "medium", "expert", "medium-expert")


def needed_datasets(kinds: Optional[Iterable[str]] = None) -> Tuple[str, ...]:
    """The datasets to build for ``kinds`` (None: all four), in build order: ``medium-expert`` is
    stitched from ``medium`` and ``expert``."""
    if kinds is None:
        return DATASETS
    want = set(kinds)
    unknown = sorted(want - set(DATASETS))
    if unknown:
        raise PrefMMTInputError(f"unknown dataset {unknown[0]!r}", field="dataset", expected=f"one of {DATASETS}")
    if "medium-expert" in want:
        want |= {"medium", "expert"}
    return tuple(k for k in DATASETS if k in want)

_COMPILED: Dict = {}   # (task, static settings) -> compiled functions, so reruns in one process reuse them


def dataset_id(task: str, kind: str) -> str:
    return f"{task}-{kind}-v2"


def dataset_path(root: str, task: str, kind: str) -> str:
    return os.path.join(root, "d4rl", dataset_id(task, kind) + ".hdf5")


def sac_dir(root: str, task: str) -> str:
    return os.path.join(root, "sac", task)


def make_task_env(task: str, episode_length: int, solver=None):
    """The task's MJX env; ``solver`` (an ``MjxSolverConfig``) overrides the library's default."""
    if task not in TASKS:
        raise PrefMMTInputError(f"unknown locomotion task {task!r}", field="task", expected=f"one of {TASKS}")
    from prefmmt_jax.envs.locomotion import make_locomotion
    return make_locomotion(task, solver=solver, episode_length=episode_length)


MJX_IMPLS = ("jax", "warp")


def build_solver(preset: LocomotionPreset, mjx_impl: str):
    """The build's MJX solver: None (the library's JAX default) or MJX's Warp backend, with the
    XML's line search (Warp stops it early) and a contact buffer for the widest rollout."""
    if mjx_impl not in MJX_IMPLS:
        raise PrefMMTInputError(f"unknown MJX backend {mjx_impl!r}", field="mjx_impl", expected=f"one of {MJX_IMPLS}")
    if mjx_impl == "jax":
        return None
    from prefmmt_jax.envs import MjxSolverConfig
    lanes = max(preset.sac.n_envs, preset.eval_episodes, preset.rollout_envs, preset.reference_episodes)
    return MjxSolverConfig(impl="warp", warp_lanes=lanes, ls_iterations=None)


def _env(task: str, preset: LocomotionPreset, env_factory: Optional[Callable] = None, solver=None):
    key = ("env", task, preset.episode_length, env_factory, solver)
    if key not in _COMPILED:
        if env_factory is not None:   # the tests' stand-in envs have no physics backend
            _COMPILED[key] = env_factory(task, preset.episode_length)
        else:
            _COMPILED[key] = make_task_env(task, preset.episode_length, solver=solver)
    return _COMPILED[key]


def _rollout_fns(task: str, preset: LocomotionPreset, env, n_envs: int):
    steps = preset.rollout_call_steps
    key = ("rollout", task, preset.episode_length, steps, tuple(preset.sac.hidden_dims), n_envs, id(env))
    if key not in _COMPILED:
        _COMPILED[key] = sac.make_rollout_fn(env, preset.sac.hidden_dims, n_envs, steps, preset.episode_length,
                                             reproducible=True)
    return _COMPILED[key]


def base_attrs(task: str, kind: str, preset_name: str, seed: int, policy: str, recipe: str,
               mjx_impl: str = "jax") -> Dict:
    return {"env": dataset_id(task, kind), "task": task, "dataset": kind, "policy": policy,
            "recipe": recipe, "preset": preset_name, "version": __version__, "seed": int(seed),
            "synthetic": True, "source": "prefmmt_jax (MJX re-creation of D4RL's recipe; not D4RL data)",
            "max_episode_steps": 1000, "mjx_impl": mjx_impl}


def to_d4rl(rows: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
    """Rollout / buffer rows -> D4RL keys."""
    return {"observations": rows["observations"], "actions": rows["actions"], "rewards": rows["rewards"],
            "next_observations": rows["next_observations"], "terminals": rows["terminals"],
            "timeouts": rows["timeouts"], "infos/qpos": rows["qpos"], "infos/qvel": rows["qvel"],
            "infos/action_log_probs": rows["log_probs"]}


def collect(task: str, preset: LocomotionPreset, env, actor_params, n_transitions: int, key: jax.Array,
            mode: int = sac.MODE_SAMPLE) -> Dict[str, np.ndarray]:
    """``n_transitions`` rows (rounded down to a multiple of ``rollout_envs``) of the policy."""
    lanes = preset.rollout_envs
    steps = n_transitions // lanes
    if steps < 1:
        raise PrefMMTInputError(f"{n_transitions} transitions < {lanes} lanes", field="transitions",
                                expected=f">= {lanes}")
    reset, rollout = _rollout_fns(task, preset, env, lanes)
    carry = reset(key)
    parts: List[Dict] = []
    for _ in range(-(-steps // preset.rollout_call_steps)):
        carry, traj = rollout(actor_params, carry, jnp.int32(mode))
        parts.append(jax.device_get(traj))
    traj = {k: np.concatenate([p[k] for p in parts], axis=0)[:steps] for k in parts[0]}
    traj.pop("episode_returns")
    return sac.lanes_to_rows(traj)


def episode_returns(rows: Dict[str, np.ndarray]) -> np.ndarray:
    ends = np.flatnonzero(rows["terminals"] | rows["timeouts"])
    sums = np.add.reduceat(rows["rewards"].astype(np.float64), np.concatenate([[0], ends[:-1] + 1]))
    return sums


def stitch(first: Dict[str, np.ndarray], second: Dict[str, np.ndarray], max_rows: int) -> Dict[str, np.ndarray]:
    """D4RL's ``stitch_dataset.py``: file 1 cut after its last terminal/timeout, then file 2; cap."""
    ends = np.flatnonzero(np.asarray(first["terminals"], bool) | np.asarray(first["timeouts"], bool))
    if ends.size == 0:
        raise PrefMMTInputError("the first dataset has no terminal or timeout to cut at",
                                field="terminals/timeouts")
    cut = int(ends[-1]) + 1
    keys = [k for k in first if isinstance(first[k], np.ndarray) and first[k].ndim > 0
            and k in second]
    out = {k: np.concatenate([np.asarray(first[k])[:cut], np.asarray(second[k])])[:max_rows] for k in keys}
    # a cap inside an episode truncates it: mark the new last row as a timeout (D4RL's cap does not)
    if not (out["terminals"][-1] or out["timeouts"][-1]):
        out["timeouts"] = out["timeouts"].copy()
        out["timeouts"][-1] = True
    return out


def choose_expert(records: List[sac.CheckpointRecord], rule: str) -> sac.CheckpointRecord:
    """The expert checkpoint: the final one, or the best-evaluated one (the latest of equals)."""
    if not records:
        raise PrefMMTInputError("SAC left no checkpoints", field="checkpoints", expected=">= 2")
    if rule == "final":
        return records[-1]
    if rule == "best":
        return max(reversed(records), key=lambda r: r.eval_return)
    raise PrefMMTInputError(f"unknown expert checkpoint rule {rule!r}", field="expert_checkpoint",
                            expected=f"one of {EXPERT_CHECKPOINTS}")


def choose_medium(records: List[sac.CheckpointRecord], fraction: float,
                  expert: sac.CheckpointRecord, rule: str = "fraction",
                  level_return: Optional[float] = None) -> sac.CheckpointRecord:
    """The medium checkpoint among those before ``expert``.

    ``rule="fraction"``: the one whose deterministic eval return is closest to ``fraction`` x the
    expert's. ``rule="d4rl_level"``: the one whose sampled-action return (``sampled_return``, the
    behaviour its dataset shows) is closest to ``level_return`` (D4RL's medium level, raw return)."""
    earlier = [r for r in records if r.index < expert.index]
    if not earlier:
        raise PrefMMTInputError(
            f"no checkpoint before the expert one (index {expert.index}) to pick a medium policy from",
            field="checkpoints", expected=">= 2 checkpoints, the expert not the first (did SAC learn? "
                                          f"eval returns: {[round(r.eval_return, 1) for r in records]})")
    if rule == "fraction":
        target = fraction * expert.eval_return
        return min(earlier, key=lambda r: abs(r.eval_return - target))
    if rule == "d4rl_level":
        if level_return is None:
            raise PrefMMTInputError("the d4rl_level medium rule needs the level's return", field="level_return",
                                    expected="a number")
        missing = [r.index for r in earlier if r.sampled_return is None]
        if missing:
            raise PrefMMTInputError(f"checkpoints {missing} have no sampled-action return", field="sampled_return",
                                    expected="SAC trained with a sampled evaluation (medium_rule='d4rl_level')")
        return min(earlier, key=lambda r: abs(r.sampled_return - level_return))
    raise PrefMMTInputError(f"unknown medium checkpoint rule {rule!r}", field="medium_rule",
                            expected=f"one of {MEDIUM_RULES}")


def refine_medium(records: List[sac.CheckpointRecord], expert: sac.CheckpointRecord, level_return: float,
                  sampled_means: Callable[[sac.CheckpointRecord], float], candidates: int) -> Dict:
    """The ``d4rl_level`` medium pick made again on longer evaluations.

    A checkpoint's ``sampled_return`` is the mean of a few episodes (the preset's ``eval_episodes``),
    and a policy that sometimes falls has a return spread of about its mean: the checkpoint nearest
    the level by that figure is often a lucky one, whose dataset then sits well below the level.
    So the ``candidates`` checkpoints before ``expert`` nearest the level by ``sampled_return`` are
    evaluated again (``sampled_means(record)``: the mean sampled-action return of many episodes)
    and the one nearest the level by that is the medium checkpoint.
    Returns ``{"medium_index", "candidates", "sampled_means"}`` (means keyed by checkpoint index)."""
    if candidates < 1:
        raise PrefMMTInputError("the medium refinement needs at least one candidate", field="candidates",
                                expected=">= 1")
    first = choose_medium(records, 0.0, expert, "d4rl_level", level_return)      # checks the records
    earlier = [r for r in records if r.index < expert.index]
    near = sorted(earlier, key=lambda r: (abs(r.sampled_return - level_return), r.index))[:candidates]
    means = {r.index: float(sampled_means(r)) for r in sorted(near, key=lambda r: r.index)}
    best = min(means, key=lambda i: (abs(means[i] - level_return), i))
    return {"medium_index": int(best), "first_pick": int(first.index), "candidates": sorted(means),
            "sampled_means": {str(i): m for i, m in means.items()}}


def medium_level_return(task: str, preset: LocomotionPreset) -> Optional[float]:
    """The raw return the medium pick aims at under ``preset.medium_rule`` (None for "fraction")."""
    if preset.medium_rule != "d4rl_level":
        return None
    return d4rl_reference.unnormalise(task, d4rl_reference.medium_level(task))


def task_keys(task: str, seed: int):
    """The build's purpose keys of one task: (sac, medium, expert, references)."""
    key = jax.random.PRNGKey(seed)
    return jax.random.split(jax.random.fold_in(key, TASKS.index(task)), 4)


def sac_recipe_hash(task: str, preset: LocomotionPreset, preset_name: str, seed: int, mjx_impl: str) -> str:
    return recipe_hash("sac", task, preset_name, preset, seed,
                       *(() if mjx_impl == "jax" else ({"mjx_impl": mjx_impl},)))


def train_behaviour_sac(task: str, preset: LocomotionPreset, root: str, seed: int, env,
                        progress: bool = True, resume_path: Optional[str] = None,
                        stop_when: Optional[Callable] = None):
    """SAC of one task, checkpointed and evaluated into ``sac_dir(root, task)``; writes
    ``checkpoints.json`` (every checkpoint's eval return, the medium and expert picks among the
    checkpoints made; ``stop_when(record)`` may end the run early, see ``sac.train_sac``).
    Returns ``(final state, summary dict)``."""
    cfg = dataclasses.replace(preset.sac, episode_length=preset.episode_length)
    if cfg.buffer_rows < preset.n_chunks * cfg.steps_per_chunk:
        raise PrefMMTInputError("the replay buffer would wrap before training ends", field="buffer_rows",
                                expected=f">= {preset.n_chunks * cfg.steps_per_chunk} (medium-replay needs it)")
    sac_key = task_keys(task, seed)[0]
    ckdir = sac_dir(root, task)
    eval_key, init_key = jax.random.split(jax.random.fold_in(sac_key, 7))
    # Share one compiled rollout between evaluation, SAC's first reset and data collection
    # when the lane counts agree (each MJX function costs 20-60 s to compile on CPU).
    eval_fns = _rollout_fns(task, preset, env, preset.eval_episodes)
    evaluate_sampled = None
    if preset.medium_rule == "d4rl_level":
        # each checkpoint's sampled-action return too: both evaluations in one grouped rollout, one
        # sequence of env steps instead of two (a dense checkpoint schedule evaluates 50 times)
        evaluate, evaluate_sampled = sac.make_paired_evaluator(env, cfg, preset.eval_episodes, eval_key)
    else:
        evaluate = sac.make_evaluator(env, cfg, preset.eval_episodes, eval_key, rollout_fns=eval_fns)
    start = None
    if cfg.n_envs == preset.eval_episodes:
        start = eval_fns[0](init_key).env_state
    state, records, history = sac.train_sac(
        env, cfg, preset.sac_hparams, sac_key, preset.n_chunks, preset.checkpoint_every,
        checkpoint_dir=ckdir, evaluate=evaluate, progress=progress, desc=f"SAC {task}",
        env_state=start, resume_path=resume_path, stop_when=stop_when,
        dense_until=preset.dense_checkpoints_until, evaluate_sampled=evaluate_sampled)
    expert = choose_expert(records, preset.expert_checkpoint)
    level = medium_level_return(task, preset)
    medium = choose_medium(records, preset.medium_fraction, expert, preset.medium_rule, level)
    summary = {"task": task, "checkpoints": [dataclasses.asdict(r) for r in records],
               "medium_index": medium.index, "expert_index": expert.index,
               "expert_rule": preset.expert_checkpoint, "medium_rule": preset.medium_rule,
               "medium_level_return": level,
               "sac_config": cfg.to_dict(), "final_metrics": history[-1],
               "planned_transitions": preset.n_chunks * cfg.steps_per_chunk * cfg.n_envs}
    for r in summary["checkpoints"]:
        r["path"] = os.path.relpath(r["path"], root) if r["path"] else None
    atomic_write_bytes(os.path.join(ckdir, "checkpoints.json"), json.dumps(summary, indent=1).encode())
    return state, summary


def build_task(task: str, preset: LocomotionPreset, preset_name: str, root: str, manifest, seed: int,
               env_factory: Optional[Callable] = None, progress: bool = True,
               after_piece: Optional[Callable[[str], None]] = None, mjx_impl: str = "jax",
               kinds: Optional[Iterable[str]] = None) -> Dict[str, str]:
    """The datasets ``kinds`` (None: all four; ``medium-replay`` comes with SAC in any case) +
    references of one task, piece by piece through ``manifest``.

    ``mjx_impl="warp"`` simulates on MJX's Warp backend (warp-lang needed; faster on a GPU). The
    backend is part of the recipe (a rebuild under the other one replaces the files) and of every
    file's attrs; the default JAX backend keeps the hashes it always had."""
    solver = build_solver(preset, mjx_impl)
    cfg = preset.sac
    _, med_key, exp_key, ref_key = task_keys(task, seed)
    h_sac = sac_recipe_hash(task, preset, preset_name, seed, mjx_impl)
    ckdir = sac_dir(root, task)
    summary_path = os.path.join(ckdir, "checkpoints.json")
    mr_path = dataset_path(root, task, "medium-replay")
    done = lambda name: after_piece(name) if after_piece is not None else None
    env = None

    def get_env():
        nonlocal env
        if env is None:
            env = _env(task, preset, env_factory, solver)
        return env

    def build_sac():
        state, summary = train_behaviour_sac(task, preset, root, seed, get_env(), progress, resume_path)
        ckpts = summary["checkpoints"]
        medium, expert = ckpts[summary["medium_index"]], ckpts[summary["expert_index"]]
        rows = sac.export_buffer(state.buffer, rows=medium["env_steps"])
        attrs = base_attrs(task, "medium-replay", preset_name, seed,
                           f"SAC replay buffer up to checkpoint {medium['index']}",
                           "replay buffer up to the medium checkpoint", mjx_impl)
        attrs.update(medium_checkpoint=medium["index"], medium_eval_return=medium["eval_return"],
                     expert_checkpoint=expert["index"], expert_eval_return=expert["eval_return"],
                     quality_note=preset.policy_quality_note)
        write_d4rl_hdf5(mr_path, to_d4rl(rows), attrs)
        return {"medium_index": medium["index"], "medium_eval_return": medium["eval_return"],
                "expert_index": expert["index"], "expert_eval_return": expert["eval_return"],
                "sac_train_seconds": ckpts[-1]["train_seconds"]}

    # A killed build resumes SAC after its last checkpoint (the recipe hash names the file, so a
    # changed recipe starts afresh); the file goes once the piece is recorded as done.
    resume_path = os.path.join(ckdir, f"resume_{h_sac[:16]}.npz")
    manifest.run(f"{task}/sac+medium-replay", h_sac, [summary_path, mr_path], build_sac)
    for name in os.listdir(ckdir) if os.path.isdir(ckdir) else ():
        if name.startswith("resume_") and name.endswith(".npz"):
            os.remove(os.path.join(ckdir, name))
    done(f"{task}/sac+medium-replay")
    with open(summary_path, "r", encoding="utf-8") as handle:
        summary = json.load(handle)
    ckpts = summary["checkpoints"]

    def actor_of(index: int):
        e = get_env()
        return sac.load_actor_params(os.path.join(root, ckpts[index]["path"]), e.observation_size,
                                     e.action_size, cfg.hidden_dims)

    def build_rollout(kind: str, index: int, n: int, rkey):
        def build():
            rows = collect(task, preset, get_env(), actor_of(index), n, rkey, sac.MODE_SAMPLE)
            attrs = base_attrs(task, kind, preset_name, seed, f"SAC checkpoint {index} (sampled actions)",
                               f"{kind}: rollouts of the {kind} policy",
                               mjx_impl)
            rets = episode_returns(rows)
            attrs.update(checkpoint=index, checkpoint_eval_return=ckpts[index]["eval_return"],
                         mean_episode_return=float(rets.mean()), n_episodes=int(len(rets)),
                         quality_note=preset.policy_quality_note)
            write_d4rl_hdf5(dataset_path(root, task, kind), to_d4rl(rows), attrs)
            return {"mean_episode_return": float(rets.mean()), "n_episodes": int(len(rets))}
        return build

    need = set(needed_datasets(kinds)) | {"medium-replay"}
    for kind, index, n, rkey in (("medium", summary["medium_index"], preset.medium_transitions, med_key),
                                 ("expert", summary["expert_index"], preset.expert_transitions, exp_key)):
        if kind not in need:
            continue
        manifest.run(f"{task}/{kind}", recipe_hash(kind, h_sac, n, preset.rollout_envs),
                     [dataset_path(root, task, kind)], build_rollout(kind, index, n, rkey))
        done(f"{task}/{kind}")

    me_path = dataset_path(root, task, "medium-expert")

    def build_me():
        med = load_d4rl_hdf5(dataset_path(root, task, "medium"))
        exp = load_d4rl_hdf5(dataset_path(root, task, "expert"))
        rows = stitch(med, exp, preset.medium_expert_max)
        attrs = base_attrs(task, "medium-expert", preset_name, seed, "medium + expert",
                           "D4RL stitch: medium cut at its last terminal/timeout, then expert, capped", mjx_impl)
        attrs.update(cap=preset.medium_expert_max, quality_note=preset.policy_quality_note)
        write_d4rl_hdf5(me_path, rows, attrs)

    if "medium-expert" in need:
        manifest.run(f"{task}/medium-expert", recipe_hash("medium-expert", h_sac, preset.medium_transitions,
                                                          preset.expert_transitions, preset.medium_expert_max),
                     [me_path], build_me)
        done(f"{task}/medium-expert")

    ref_path = os.path.join(root, "references", f"{task}.json")

    def build_refs():
        e = get_env()
        n_ep = preset.reference_episodes
        reset, rollout = _rollout_fns(task, preset, e, n_ep)
        params = actor_of(summary["expert_index"])
        out = {}
        for name, mode in (("random", sac.MODE_UNIFORM), ("expert", sac.MODE_DETERMINISTIC)):
            rets = sac.run_first_episodes(rollout, params, reset(ref_key), mode, preset.episode_length)
            out[name] = float(np.mean(rets))
        entry = {"random": out["random"], "expert": out["expert"], "n_episodes": n_ep,
                 "preset": preset_name, "episode_length": preset.episode_length,
                 "mjx_impl": mjx_impl,
                 "expert_checkpoint": summary["expert_index"],
                 "note": (f"random = uniform actions; expert = the {preset.expert_checkpoint} SAC checkpoint, "
                          f"deterministic; measured in our MJX env. {preset.policy_quality_note}")}
        if entry["expert"] <= entry["random"]:
            entry["note"] += " WARNING: expert did not beat random in this preset"
        atomic_write_bytes(ref_path, json.dumps(entry, indent=1).encode())
        return entry

    manifest.run(f"{task}/references", recipe_hash("references", h_sac, preset.reference_episodes),
                 [ref_path], build_refs)
    done(f"{task}/references")
    built = [kind for kind in DATASETS if kind in need]
    pieces = {kind: f"{task}/{kind}" for kind in built} | {"medium-replay": f"{task}/sac+medium-replay"}
    return {kind: dataset_path(root, task, kind) for kind in built} | {"references": ref_path, "pieces": pieces}
