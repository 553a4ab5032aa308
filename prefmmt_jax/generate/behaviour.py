"""Behaviour policies as committed files, and the locomotion datasets rebuilt from them.

Training SAC to expert takes minutes of GPU time per task and is not bit-reproducible across
machines; its result is small. So the rebuilding data presets (``paper``, and ``tiny`` of the CPU
main job) do not train SAC: they roll out the SAC actors stored in
``behaviour_policies/<preset>/<task>.npz`` (+ ``.json``), kilobytes that live in the repository.
On one device and jax version every rebuild gives the same arrays (their content hash is in every
Table 1 record).

A bundle holds the actors of the SAC checkpoints ``0 .. medium`` and the expert checkpoint of one
SAC run at the preset's SAC settings (``export_bundle``), with every checkpoint's evaluation.
The rebuild:
  * ``medium-replay`` (D4RL: SAC's replay buffer until the medium checkpoint): one block of rows
    per checkpoint interval (as many as SAC collected in it), the first block of uniform random
    actions (SAC's own start), block ``i >= 1`` of sampled actions of checkpoint ``i - 1``: the
    policy that was collecting during that interval, frozen at the interval's start;
  * ``medium`` / ``expert``: ``medium_transitions`` / ``expert_transitions`` sampled rows of the
    medium / expert actor; ``medium-expert``: both stitched (D4RL's rule, as ``locomotion``);
  * references: first-episode returns of uniform random actions and of the deterministic expert.
Every rollout is one compiled function: ``groups`` x ``lanes`` auto-reset lanes in one vmap of the
env, one policy per group, ``steps`` steps per lane (one time limit), so a pass makes
``groups * lanes * steps`` rows. A task builds only the datasets it reads (``kinds``).
"""
from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from typing import Callable, Dict, Iterable, List, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from prefmmt_jax.data.atomic import atomic_write_bytes
from prefmmt_jax.data.content_hash import file_sha256
from prefmmt_jax.data.d4rl import load_d4rl_hdf5, write_d4rl_hdf5
from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.generate import d4rl_reference, locomotion
from prefmmt_jax.generate.presets import LocomotionPreset, RebuildPreset, recipe_hash
from prefmmt_jax.rl import sac
from prefmmt_jax.rl.networks import TanhGaussianPolicy

BUNDLE_DIR = pathlib.Path(__file__).parent / "behaviour_policies"
BUNDLE_VERSION = 1


@dataclasses.dataclass(frozen=True)
class Bundle:
    task: str
    meta: Dict                    # checkpoints (index, transitions, eval_return), picks, SAC config
    actors: Dict[int, Dict]       # checkpoint index -> actor params
    digest: str                   # sha256 of the npz file: the data recipe depends on it

    @property
    def medium_index(self) -> int:
        return int(self.meta["medium_index"])

    @property
    def expert_index(self) -> int:
        return int(self.meta["expert_index"])


def preset_bundle_folder(preset_name: str) -> pathlib.Path:
    """Where a rebuilding data preset's committed bundles live: ``behaviour_policies/<preset>/``."""
    return BUNDLE_DIR / preset_name


def bundle_paths(task: str, folder) -> tuple[pathlib.Path, pathlib.Path]:
    folder = pathlib.Path(folder)
    return folder / f"{task}.npz", folder / f"{task}.json"



def export_bundle(task: str, root: str, out_folder, obs_dim: int, act_dim: int) -> tuple[str, str]:
    """The actors of checkpoints ``0..medium`` and the expert of the SAC run under ``root``
    (``locomotion.train_behaviour_sac``'s ``checkpoints.json``) into ``<out>/<task>.npz/.json``."""
    summary_path = os.path.join(locomotion.sac_dir(root, task), "checkpoints.json")
    with open(summary_path, "r", encoding="utf-8") as handle:
        summary = json.load(handle)
    hidden = tuple(summary["sac_config"]["hidden_dims"])
    keep = sorted(set(range(summary["medium_index"] + 1)) | {summary["expert_index"]})
    actors = {i: sac.load_actor_params(os.path.join(root, summary["checkpoints"][i]["path"]), obs_dim,
                                       act_dim, hidden) for i in keep}
    meta = {"obs_dim": int(obs_dim), "act_dim": int(act_dim), "hidden_dims": list(hidden),
            "medium_index": summary["medium_index"], "expert_index": summary["expert_index"],
            "expert_rule": summary["expert_rule"], "sac_config": summary["sac_config"],
            "planned_transitions": summary.get("planned_transitions"),
            "checkpoints": [{k: c[k] for k in ("index", "env_steps", "transitions", "updates",
                                                "eval_return", "train_seconds")}
                            | ({"sampled_return": c["sampled_return"]} if c.get("sampled_return") is not None else {})
                            for c in summary["checkpoints"]]}
    if summary.get("medium_rule", "fraction") != "fraction":
        meta.update(medium_rule=summary["medium_rule"], medium_level_return=summary["medium_level_return"])
    if "medium_refinement" in summary:
        meta["medium_refinement"] = summary["medium_refinement"]
    return write_bundle(task, actors, meta, out_folder)


def refine_medium_pick(task: str, root: str, env, preset: LocomotionPreset, seed: int, candidates: int,
                       episodes: int) -> Dict:
    """``locomotion.refine_medium`` on the SAC run under ``root``: each candidate's mean return over
    ``episodes`` sampled-action episodes (one lane each, a fixed key), written into the run's
    ``checkpoints.json`` (``medium_index``, ``medium_refinement``) for ``export_bundle``."""
    summary_path = os.path.join(locomotion.sac_dir(root, task), "checkpoints.json")
    with open(summary_path, "r", encoding="utf-8") as handle:
        summary = json.load(handle)
    if summary.get("medium_rule") != "d4rl_level":
        raise PrefMMTInputError("only the d4rl_level medium pick is refined", file=summary_path,
                                field="medium_rule", expected="d4rl_level")
    records = [sac.CheckpointRecord(**c) for c in summary["checkpoints"]]   # written by dataclasses.asdict
    hidden = tuple(summary["sac_config"]["hidden_dims"])
    cfg = dataclasses.replace(preset.sac, episode_length=preset.episode_length)
    key = jax.random.fold_in(locomotion.task_keys(task, seed)[0], 11)
    evaluate = sac.make_evaluator(env, cfg, episodes, key, mode=sac.MODE_SAMPLE)

    def sampled_mean(record) -> float:
        actor = sac.load_actor_params(os.path.join(root, record.path), env.observation_size, env.action_size,
                                      hidden)
        return float(np.mean(evaluate(actor)))

    refined = locomotion.refine_medium(records, records[summary["expert_index"]], summary["medium_level_return"],
                                       sampled_mean, candidates)
    refined["episodes"] = int(episodes)
    summary.update(medium_index=refined["medium_index"], medium_refinement=refined)
    atomic_write_bytes(summary_path, json.dumps(summary, indent=1).encode())
    return refined


def write_bundle(task: str, actors: Dict[int, Dict], meta: Dict, out_folder) -> tuple[str, str]:
    """``<out>/<task>.npz`` (``ckpt_<i>/<param path>`` float32 arrays) and ``<task>.json`` (``meta``
    plus version, task and the stored checkpoint indices), both atomically."""
    import io
    arrays = {}
    for i, params in sorted(actors.items()):
        for path, leaf in traverse_util.flatten_dict(jax.device_get(params), sep="/").items():
            arrays[f"ckpt_{int(i):04d}/{path}"] = np.asarray(leaf, np.float32)
    meta = dict(meta, version=BUNDLE_VERSION, task=task, stored_checkpoints=sorted(int(i) for i in actors))
    npz_path, json_path = bundle_paths(task, out_folder)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(npz_path, buf.getvalue())
    atomic_write_bytes(json_path, json.dumps(meta, indent=1).encode())
    return str(npz_path), str(json_path)


def load_bundle(task: str, folder) -> Bundle:
    """The committed bundle of ``task`` (no pickle: npz arrays checked against the actor's shapes)."""
    npz_path, json_path = bundle_paths(task, folder)
    for p in (npz_path, json_path):
        if not p.is_file():
            raise PrefMMTInputError("behaviour-policy bundle not found", file=str(p), field="task",
                                    expected=f"a bundle made by `python -m prefmmt_jax.generate.behaviour "
                                             f"train --task {task}`")
    try:
        meta = json.loads(json_path.read_text())
    except ValueError as err:
        raise PrefMMTInputError(f"not JSON ({err})", file=str(json_path)) from err
    if meta.get("version") != BUNDLE_VERSION or meta.get("task") != task:
        raise PrefMMTInputError("bundle of another version or task", file=str(json_path), field="version/task",
                                expected=f"version {BUNDLE_VERSION}, task {task}")
    actor = TanhGaussianPolicy(hidden_dims=tuple(meta["hidden_dims"]), action_dim=int(meta["act_dim"]))
    # shapes only: an eager init of the network costs seconds on a CPU
    template = traverse_util.flatten_dict(
        jax.eval_shape(lambda k: actor.init_params(k, int(meta["obs_dim"])), jax.random.PRNGKey(0)), sep="/")
    actors = {}
    with np.load(npz_path, allow_pickle=False) as z:
        for i in meta["stored_checkpoints"]:
            flat = {}
            for path, leaf in template.items():
                key = f"ckpt_{i:04d}/{path}"
                if key not in z.files or z[key].shape != np.shape(leaf):
                    raise PrefMMTInputError("bundle arrays do not match the actor", file=str(npz_path),
                                            field=key, expected=f"shape {np.shape(leaf)}")
                flat[path] = jnp.asarray(z[key])
            actors[int(i)] = traverse_util.unflatten_dict(flat, sep="/")
    return Bundle(task, meta, actors, file_sha256(npz_path))


# ----------------------------------------------------------------------------- rollouts
class GroupRollout:
    """``groups`` x ``lanes`` auto-reset lanes, one actor per group, in one compiled function."""

    def __init__(self, env, hidden_dims, rebuild: RebuildPreset, episode_length: int):
        self.groups, self.lanes, self.steps = rebuild.groups, rebuild.lanes, rebuild.steps
        self.call_steps = min(rebuild.call_steps, rebuild.steps)
        self._reset, self._rollout = sac.make_rollout_fn(env, tuple(hidden_dims), rebuild.groups * rebuild.lanes,
                                                         self.call_steps, episode_length, groups=rebuild.groups,
                                                         reproducible=True)

    def _stack(self, actors: List[Dict]):
        return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *actors)

    def collect(self, actors: List[Dict], modes: List[int], key) -> List[Dict[str, np.ndarray]]:
        """Rows per group (lane after lane), ``lanes * steps`` each."""
        params, mode = self._stack(actors), jnp.asarray(modes, jnp.int32)
        carry, parts = self._reset(key), []
        for _ in range(-(-self.steps // self.call_steps)):
            carry, traj = self._rollout(params, carry, mode)
            parts.append(jax.device_get(traj))
        out = []
        for g in range(self.groups):
            lanes = slice(g * self.lanes, (g + 1) * self.lanes)
            traj = {k: np.concatenate([p[k][:, lanes] for p in parts], axis=0)[:self.steps] for k in parts[0]
                    if k != "episode_returns"}
            out.append(sac.lanes_to_rows(traj))
        return out

    def first_episode_returns(self, actors, modes, key, max_steps) -> np.ndarray:
        """[groups, lanes] returns of each lane's first episode."""
        params, mode = self._stack(actors), jnp.asarray(modes, jnp.int32)
        rets = sac.run_first_episodes(self._rollout, params, self._reset(key), mode, max_steps)
        return np.asarray(rets).reshape(self.groups, self.lanes)


def _concat(parts: List[Dict[str, np.ndarray]]) -> Dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def replay_target_rows(task: str, rebuild: RebuildPreset) -> Optional[int]:
    """medium-replay's row count under ``rebuild.medium_replay_rows`` (None: SAC's own)."""
    if rebuild.medium_replay_rows == "sac":
        return None
    return d4rl_reference.transitions(locomotion.dataset_id(task, "medium-replay"))


def replay_blocks(transitions: List[int], block: int, target_rows: Optional[int] = None,
                  warmup: int = 0) -> List[int]:
    """Blocks of ``block`` rows per replay interval: interval 0 = rows before checkpoint 0 (random),
    interval j = rows between checkpoints j-1 and j (``transitions`` = each checkpoint's running
    count). Without a target each interval keeps its own size (whole blocks). With one, the first
    ``warmup`` intervals (SAC's warm-up, before its first update: a fixed count of steps, not a stage
    of learning that a slower learner would stretch) keep their own size, and the blocks left to
    reach ``target_rows`` are shared out over the others in proportion to their sizes (largest
    remainder), so the learning stages keep a replay buffer's proportions at another length."""
    sizes = np.diff(np.concatenate([[0], np.asarray(transitions, np.int64)]))
    if sizes.size == 0 or (sizes <= 0).any():
        raise PrefMMTInputError("checkpoint transitions must increase", field="checkpoints.transitions",
                                expected=f"increasing counts, got {list(transitions)}")
    own = sizes // block
    if target_rows is None or warmup:
        if ((sizes if target_rows is None else sizes[:warmup]) % block).any():
            raise PrefMMTInputError(f"SAC's intervals {sizes.tolist()} are not whole blocks of lanes x steps = "
                                    f"{block}", field="rebuild.lanes/steps", expected=f"lanes * steps dividing each")
        if target_rows is None:
            return own.tolist()
    out = np.zeros_like(sizes)
    out[:warmup] = own[:warmup]
    rest = sizes[warmup:]
    total = max(len(rest), int(round(target_rows / block)) - int(out.sum()))
    quota = total * rest / rest.sum()
    share = np.floor(quota).astype(np.int64)
    for j in np.argsort(-(quota - share), kind="stable")[:total - int(share.sum())]:
        share[j] += 1
    out[warmup:] = share
    return out.tolist()


def replay_plan(blocks: List[int], warmup: int = 1, both_ends: bool = False) -> List[tuple]:
    """(checkpoint index or None for uniform actions, mode) per block of medium-replay.

    Interval 0 is uniform random; interval j >= 1 was collected while SAC's actor moved from
    checkpoint j - 1 to checkpoint j. ``both_ends=False``: all its blocks from checkpoint j - 1 (the
    policy at the interval's start); ``True``: the first half (rounded up) from checkpoint j - 1, the
    rest from checkpoint j, a two-point stand-in for the actor's drift within the interval. The
    first ``warmup`` intervals (no update yet) keep their start policy either way."""
    plan = []
    for j, n in enumerate(blocks):
        if j == 0:
            plan += [(None, sac.MODE_UNIFORM)] * n
        elif both_ends and j >= warmup:
            first = -(-n // 2)
            plan += [(j - 1, sac.MODE_SAMPLE)] * first + [(j, sac.MODE_SAMPLE)] * (n - first)
        else:
            plan += [(j - 1, sac.MODE_SAMPLE)] * n
    return plan


def rebuild_task(task: str, preset: LocomotionPreset, preset_name: str, root: str, manifest, seed: int,
                 env_factory: Optional[Callable] = None, progress: bool = True,
                 after_piece: Optional[Callable[[str], None]] = None, bundle_folder=None,
                 kinds: Optional[Iterable[str]] = None) -> Dict[str, str]:
    """The datasets ``kinds`` (None: all four) + references of ``task`` from its bundle (no SAC);
    same layout and keys as ``locomotion.build_task``. Pieces are hashed on the bundle's file digest
    and the preset."""
    rb = preset.rebuild
    folder = bundle_folder if bundle_folder is not None else preset_bundle_folder(preset_name)
    bundle = load_bundle(task, folder)
    meta = bundle.meta
    if meta.get("medium_rule", "fraction") != preset.medium_rule:
        raise PrefMMTInputError(
            f"the {task} bundle's medium policy was picked by rule {meta.get('medium_rule', 'fraction')!r}, "
            f"the {preset_name} preset picks it by {preset.medium_rule!r}",
            file=str(bundle_paths(task, folder)[1]), field="medium_rule",
            expected=f"a bundle trained for this preset: `{BUNDLE_PROG} train --task {task} --preset {preset_name} "
                     f"--root DIR`")
    _, med_key, exp_key, ref_key = locomotion.task_keys(task, seed)
    mr_key = jax.random.fold_in(med_key, 1)
    h_src = recipe_hash("bundle", task, preset_name, preset, seed, bundle.digest)
    done = lambda name: after_piece(name) if after_piece is not None else None
    state = {}

    def roll() -> GroupRollout:
        if "roll" not in state:
            env = locomotion._env(task, preset, env_factory, None)
            if (env.observation_size, env.action_size) != (meta["obs_dim"], meta["act_dim"]):
                raise PrefMMTInputError("bundle dims differ from the env's", field="obs_dim/act_dim",
                                        expected=f"{(env.observation_size, env.action_size)}")
            state["roll"] = GroupRollout(env, meta["hidden_dims"], rb, preset.episode_length)
        return state["roll"]

    def note(kind, extra=""):
        return (f"rebuilt from the committed SAC actors (bundle sha256 {bundle.digest[:16]}); {kind}"
                + (f"; {extra}" if extra else ""))

    def passes(actor_modes: List[tuple], key, rows: int) -> Dict[str, np.ndarray]:
        """Rows of a list of (actor index or None, mode) per block of ``lanes * steps`` rows."""
        r = roll()
        block = r.lanes * r.steps
        blocks = -(-rows // block)
        if len(actor_modes) == 1:
            actor_modes = actor_modes * blocks
        out = []
        for start in range(0, len(actor_modes), r.groups):
            chunk = actor_modes[start:start + r.groups]
            chunk = chunk + [chunk[-1]] * (r.groups - len(chunk))      # pad the last pass
            actors = [bundle.actors[i if i is not None else bundle.medium_index] for i, _ in chunk]
            got = r.collect(actors, [m for _, m in chunk], jax.random.fold_in(key, start))
            out += got[:min(r.groups, len(actor_modes) - start)]
        rows_out = _concat(out)
        return {k: v[:rows] for k, v in rows_out.items()}

    paths = {kind: locomotion.dataset_path(root, task, kind) for kind in locomotion.DATASETS}
    m, e = bundle.medium_index, bundle.expert_index
    ck = {c["index"]: c for c in meta["checkpoints"]}

    mr_rows = replay_target_rows(task, rb)

    def build_mr():
        # one share per checkpoint interval up to the medium checkpoint: random, then ckpt 0..m-1
        per = rb.lanes * rb.steps
        # SAC's warm-up: the random interval and those of checkpoints taken before any update
        warmup = 1 + sum(1 for i in range(m) if ck[i].get("updates", 1) == 0)
        blocks = replay_blocks([ck[i]["transitions"] for i in range(m + 1)], per, mr_rows,
                               warmup if mr_rows else 0)
        plan = replay_plan(blocks, warmup, both_ends=rb.replay_policy == "both_ends")
        rows = passes(plan, mr_key, len(plan) * per)
        size = "SAC's own rows" if mr_rows is None else f"scaled to {mr_rows} rows (D4RL's size)"
        attrs = locomotion.base_attrs(task, "medium-replay", preset_name, seed,
                                      f"random, then SAC checkpoints 0..{m - 1 if rb.replay_policy == 'start' else m} "
                                      f"(sampled actions)",
                                      note(f"replay-like: each checkpoint interval's share, {size}"))
        attrs.update(medium_checkpoint=m, medium_eval_return=ck[m]["eval_return"], expert_checkpoint=e,
                     expert_eval_return=ck[e]["eval_return"], bundle_sha256=bundle.digest,
                     blocks_per_interval=json.dumps(blocks))
        write_d4rl_hdf5(paths["medium-replay"], locomotion.to_d4rl(rows), attrs)
        return {"rows": int(rows["rewards"].shape[0]), "blocks_per_interval": blocks}

    need = locomotion.needed_datasets(kinds)
    if "medium-replay" in need:
        manifest.run(f"{task}/medium-replay", recipe_hash("medium-replay", h_src,
                                                          *([{"rows": mr_rows, "warmup": "own size"}] if mr_rows else [])),
                     [paths["medium-replay"]], build_mr)
        done(f"{task}/medium-replay")

    for kind, index, n, key in (("medium", m, preset.medium_transitions, med_key),
                                ("expert", e, preset.expert_transitions, exp_key)):
        if kind not in need:
            continue
        def build(kind=kind, index=index, n=n, key=key):
            rows = passes([(index, sac.MODE_SAMPLE)], key, n)
            rets = locomotion.episode_returns(rows)
            attrs = locomotion.base_attrs(task, kind, preset_name, seed, f"SAC checkpoint {index} (sampled actions)",
                                          note(f"{kind}: rollouts of the {kind} policy"))
            attrs.update(checkpoint=index, checkpoint_eval_return=ck[index]["eval_return"],
                         mean_episode_return=float(rets.mean()), n_episodes=int(len(rets)),
                         bundle_sha256=bundle.digest)
            write_d4rl_hdf5(paths[kind], locomotion.to_d4rl(rows), attrs)
            return {"mean_episode_return": float(rets.mean()), "n_episodes": int(len(rets))}
        manifest.run(f"{task}/{kind}", recipe_hash(kind, h_src, n), [paths[kind]], build)
        done(f"{task}/{kind}")

    def build_me():
        rows = locomotion.stitch(load_d4rl_hdf5(paths["medium"]), load_d4rl_hdf5(paths["expert"]),
                                 preset.medium_expert_max)
        attrs = locomotion.base_attrs(task, "medium-expert", preset_name, seed, "medium + expert",
                                      note("D4RL stitch: medium cut at its last terminal/timeout, then expert, capped"))
        attrs.update(cap=preset.medium_expert_max, bundle_sha256=bundle.digest)
        write_d4rl_hdf5(paths["medium-expert"], rows, attrs)

    if "medium-expert" in need:
        manifest.run(f"{task}/medium-expert", recipe_hash("medium-expert", h_src, preset.medium_transitions,
                                                          preset.expert_transitions, preset.medium_expert_max),
                     [paths["medium-expert"]], build_me)
        done(f"{task}/medium-expert")

    ref_path = os.path.join(root, "references", f"{task}.json")

    def build_refs():
        r = roll()
        half = r.groups // 2
        modes = [sac.MODE_UNIFORM] * half + [sac.MODE_DETERMINISTIC] * (r.groups - half)
        rets = r.first_episode_returns([bundle.actors[e]] * r.groups, modes, ref_key, preset.episode_length)
        entry = {"random": float(rets[:half].mean()), "expert": float(rets[half:].mean()),
                 "n_episodes": int(rets[half:].size), "preset": preset_name,
                 "episode_length": preset.episode_length, "mjx_impl": "jax", "expert_checkpoint": e,
                 "note": "random = uniform actions; expert = the bundle's expert SAC actor, deterministic; "
                         f"measured in our MJX env (bundle sha256 {bundle.digest[:16]})"}
        atomic_write_bytes(ref_path, json.dumps(entry, indent=1).encode())
        return entry

    manifest.run(f"{task}/references", recipe_hash("references", h_src, preset.reference_episodes),
                 [ref_path], build_refs)
    done(f"{task}/references")
    pieces = {kind: f"{task}/{kind}" for kind in need}
    return {kind: paths[kind] for kind in need} | {"references": ref_path, "pieces": pieces}


# ----------------------------------------------------------------------------- CLI
BUNDLE_PROG = "python -m prefmmt_jax.generate.behaviour"


def build_parser():
    from prefmmt_jax import cli_common as cli
    from prefmmt_jax.generate.presets import PRESETS

    rebuilding = sorted(name for name, spec in PRESETS.items() if spec.locomotion.rebuild is not None)
    p = cli.Parser(BUNDLE_PROG, description="Train the SAC run of a rebuilding data preset and write the "
                                             "task's committed bundle (behaviour_policies/<preset>/).")
    sub = p.add_subparsers(dest="command", required=True, parser_class=cli.Parser)
    t = sub.add_parser("train", help="train SAC and export the task's bundle for a rebuilding preset")
    t.add_argument("--task", required=True, choices=locomotion.TASKS)
    t.add_argument("--root", required=True, type=cli.dir_or_creatable,
                   help="working folder (SAC checkpoints, resume file)")
    t.add_argument("--preset", default="paper", choices=rebuilding,
                   help="the data preset the bundle serves (its SAC settings are trained)")
    t.add_argument("--out", default=None, type=cli.dir_or_creatable,
                   help="where the bundle goes; None: behaviour_policies/<preset>/")
    t.add_argument("--mjx_impl", default="jax", choices=locomotion.MJX_IMPLS)
    t.add_argument("--medium_candidates", type=cli.nonnegative_int, default=5,
                   help="d4rl_level rule: evaluate this many checkpoints nearest D4RL's medium level "
                        "again and pick among them (0: keep the pick of the short evaluations)")
    t.add_argument("--medium_episodes", type=cli.positive_int, default=100,
                   help="sampled-action episodes of each candidate's second evaluation")
    t.add_argument("--max_seconds", type=cli.positive_float, default=None,
                   help="end SAC at the first checkpoint after this much training time (the bundle "
                        "records how far it ran; rerun without it to resume to the preset's length)")
    return p


def run(args) -> int:
    """Train SAC at the preset's settings (resumable: rerun to continue), then write the bundle."""
    from prefmmt_jax.generate.presets import get_preset

    preset = get_preset(args.preset)
    lp = preset.locomotion
    env = locomotion._env(args.task, lp, None, locomotion.build_solver(lp, args.mjx_impl))
    h = locomotion.sac_recipe_hash(args.task, lp, args.preset, preset.seed, args.mjx_impl)
    resume = os.path.join(locomotion.sac_dir(args.root, args.task), f"resume_{h[:16]}.npz")
    stop = None if args.max_seconds is None else (lambda rec: rec.train_seconds >= args.max_seconds)
    locomotion.train_behaviour_sac(args.task, lp, args.root, preset.seed, env, True, resume, stop)
    if lp.medium_rule == "d4rl_level" and args.medium_candidates:
        refined = refine_medium_pick(args.task, args.root, env, lp, preset.seed, args.medium_candidates,
                                     args.medium_episodes)
        print(json.dumps({"medium_refinement": refined}))
    out_folder = args.out if args.out is not None else preset_bundle_folder(args.preset)
    out = export_bundle(args.task, args.root, out_folder, env.observation_size, env.action_size)
    print(json.dumps({"bundle": out}))
    return 0


def main(argv=None) -> int:
    """``python -m prefmmt_jax.generate.behaviour train --task hopper --root DIR [--preset paper]``."""
    from prefmmt_jax import cli_common as cli
    return cli.run_main(build_parser(), run, argv)


if __name__ == "__main__":
    raise SystemExit(main())
