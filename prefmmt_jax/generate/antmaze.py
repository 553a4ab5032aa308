"""AntMaze datasets in D4RL's format (play / diverse) and their preference labels.

D4RL's recipe (``d4rl_facts.md`` 5.5), and what we do:
* a low-level goal-reaching ant policy steered by a BFS waypoint planner over the maze cells:
  the waypoint is the next cell's centre + U(0, 1)^2 (resampled every step), or the goal itself
  once the next cell is the goal's cell (``maze.MazeArrays.waypoint``, D4RL's floor rule for
  cells);
* action = policy(obs, waypoint) + N(0, 0.2^2), clipped to [-1, 1];
* 1000-step episodes with ``timeouts``; the env never ends an episode during collection; a new
  start (uniform over free cells + U(0, 1)^2) and a new goal at each reset;
* ``play``: goals from the hand-picked G cells of the generation map, starts over the other free
  cells; ``diverse``: goals and starts over all free cells;
* rewards and terminals relabelled against ONE evaluation target (the eval G-cell centre +
  D4RL's goal noise, drawn once per dataset and stored in the attrs): r = terminal =
  (||next_xy - target|| <= 0.5); ``infos/goal`` (the commanded goal), ``infos/qpos``,
  ``infos/qvel`` kept.

The low-level policy: D4RL used an rlkit SAC trained on a goal-reaching ant (goals in a disk of
radius 10). Ours is SAC (``prefmmt_jax.rl.sac``) on ``GoalReachingAnt``: the same ant on an open
floor, observation = ant obs without xy (27) + the goal vector clipped to norm 5 (2), dense reward
= progress toward the goal per second + 1 on reaching it (then a new goal is drawn). The ``full``
preset trains it on the GPU. The ``tiny`` preset trains it only briefly on the CPU: it is a
PARTIALLY TRAINED controller that mostly does not reach far goals, so tiny datasets have few
successes -- recorded as ``low_level_quality`` in every file's attrs. The ``test`` preset uses
uniform random actions (plumbing only, also recorded).

Labels (same pairs for every teacher, PT's layout + our npz, like ``generate/preferences.py``):
* ``scripted``: PT label_type 1 (AntMaze): sum of sparse rewards, exact ties -> [0.5, 0.5];
* ``synthetic``: our NON-Markovian simulated teacher for mazes (``maze_progress_scores``): a person
  watching the clip judges how much closer along the maze's corridors the ant got to the eval
  target: score = path_distance(first xy) - path_distance(last xy) (metres along the BFS path,
  endpoints only) + 4 * reached (the target was reached in the clip); ties within 0.5 m; 5% of
  decided labels flipped. Marked ``synthetic`` in the metadata.
"""
from __future__ import annotations

import dataclasses
import os
import time
from typing import Any, Callable, Dict, Mapping, Optional, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from prefmmt_jax.data.atomic import make_dirs
from prefmmt_jax.data.d4rl import load_d4rl_hdf5, qlearning_dataset, write_d4rl_hdf5
from prefmmt_jax.data.labels import PreferenceLabels, save_labels, write_pt_labels
from prefmmt_jax.data.queries import sample_query_pairs
from prefmmt_jax.data.teacher import scripted_labels
from prefmmt_jax.envs.antmaze import AntMazeConfig, AntMazeEnv, GOAL_THRESHOLD, TORQUE_LIMIT
from prefmmt_jax.envs.base import Env, EnvState, as_float
from prefmmt_jax.envs.maze import Maze, MazeArrays
from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.paths import preset_root
from prefmmt_jax.rl.networks import TanhGaussianPolicy
from prefmmt_jax.rl.sac import SACConfig, SACHparams

TASKS = ("antmaze-medium-play", "antmaze-medium-diverse", "antmaze-large-play", "antmaze-large-diverse")
QUERY_LEN = 100
POLICY_OBS_SIZE = 29          # ant obs without xy (27) + clipped goal vector (2)
GOAL_CLIP = 5.0
RECIPE_VERSION = "2"   # 2: AntMaze walls = one box per cell + exact broad phase


# --------------------------------------------------------------------------------------------
# Presets
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class AntMazePreset:
    name: str
    controller: str                   # "sac" | "random"
    n_lanes: int                      # episodes collected side by side
    episodes_per_lane: int
    episode_length: int = 1000
    action_noise: float = 0.2         # D4RL: N(0, 0.2^2)
    chunk_steps: int = 100            # env steps per jitted collection call
    sac: Optional[SACConfig] = None
    sac_hparams: SACHparams = SACHparams()
    sac_chunks: int = 0
    goal_episode_length: int = 200    # low-level training episodes (goals within radius 10)
    n_pairs: int = 1000
    query_len: int = QUERY_LEN
    integrator: str = "rk4"
    timestep: Optional[float] = None      # physics overrides (test preset only; see AntMazeConfig)
    n_frames: Optional[int] = None
    contacts: str = "restricted"
    low_level_quality: str = ""

    def physics(self) -> Dict[str, Any]:
        return {"integrator": self.integrator, "timestep": self.timestep, "n_frames": self.n_frames,
                "contacts": self.contacts}

    @property
    def transitions(self) -> int:
        return self.n_lanes * self.episodes_per_lane * self.episode_length


PRESETS: Dict[str, AntMazePreset] = {
    # 1000 lanes x 1 episode x 1000 steps = D4RL's 1M transitions. Low level: 2M SAC transitions
    # from 512 lanes (16 chunks x 250 steps), 1M updates (UTD 0.5). A GPU env step costs about the
    # same at 64 lanes as at 1024 (latency-bound): 64 lanes would take 92 min on an H100, these 512
    # took 399 s (BENCHMARKS.md, "AntMaze").
    "full": AntMazePreset(
        name="full", controller="sac", n_lanes=1000, episodes_per_lane=1,
        sac=SACConfig(n_envs=512, buffer_rows=4_000, batch_size=256, hidden_dims=(256, 256),
                      steps_per_chunk=250, updates_per_step=256, random_steps=25, learning_starts=10_000,
                      episode_length=200),
        sac_chunks=16, low_level_quality="SAC goal reacher after 2M transitions (GPU preset)"),
    "tiny": AntMazePreset(
        name="tiny", controller="sac", n_lanes=4, episodes_per_lane=1, chunk_steps=250,
        sac=SACConfig(n_envs=8, buffer_rows=2_000, batch_size=128, hidden_dims=(64, 64),
                      steps_per_chunk=100, updates_per_step=4, random_steps=50, learning_starts=800,
                      episode_length=200),
        sac_hparams=SACHparams(actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3), sac_chunks=10,
        n_pairs=200,
        low_level_quality="PARTIALLY TRAINED: tiny CPU preset, SAC saw only 8k transitions; the ant "
                          "rarely reaches a waypoint, so successes are rare"),
    # Plumbing only: one lane, two episodes, random actions, Euler at D4RL's 0.02 s x 5 (a quarter
    # of RK4's cost) and wall contacts for the torso and feet only.
    "test": AntMazePreset(
        name="test", controller="random", n_lanes=1, episodes_per_lane=2, chunk_steps=500,
        n_pairs=40, query_len=50, integrator="euler", timestep=0.02, n_frames=5, contacts="feet_and_torso",
        low_level_quality="NOT A GOAL REACHER: uniform random actions (test preset, plumbing only); "
                          "Euler 0.02 s x 5 physics, torso+feet wall contacts"),
}


def get_preset(preset: Any) -> AntMazePreset:
    if isinstance(preset, AntMazePreset):
        return preset
    name = getattr(preset, "name", preset)
    if name not in PRESETS:
        raise PrefMMTInputError(f"unknown AntMaze preset {name!r}", field="preset", expected=f"one of {sorted(PRESETS)}")
    return PRESETS[name]


def parse_task(task: str) -> Tuple[str, str]:
    """``antmaze-medium-play`` (optionally ``-v2``) -> ("medium", "play")."""
    base = task[:-3] if task.endswith("-v2") else task
    if base not in TASKS:
        raise PrefMMTInputError(f"unknown AntMaze dataset {task!r}", field="task", expected=f"one of {list(TASKS)}")
    _, maze, kind = base.split("-")
    return maze, kind


# --------------------------------------------------------------------------------------------
# Low-level goal-reaching policy
# --------------------------------------------------------------------------------------------

def policy_obs(obs: jax.Array, target_xy: jax.Array) -> jax.Array:
    """What the goal reacher sees: ant obs without xy + the target vector clipped to norm 5."""
    vec = target_xy - obs[..., :2]
    norm = jnp.linalg.norm(vec, axis=-1, keepdims=True)
    vec = vec * jnp.minimum(1.0, GOAL_CLIP / jnp.maximum(norm, 1e-6))
    return jnp.concatenate([obs[..., 2:], vec], axis=-1)


class GoalReachingAnt(Env):
    """The AntMaze ant on an open floor with goals in a disk of radius 10 around it (D4RL's
    low-level training task). Reward = progress toward the goal / dt + 1 on reaching it, after
    which a new goal is drawn; episodes end if the torso drops below 0.3 m (flipped)."""

    def __init__(self, physics: Optional[Dict[str, Any]] = None, goal_radius: float = 10.0,
                 episode_length: int = 200):
        self.inner = AntMazeEnv(AntMazeConfig(maze="medium", walls="none", eval_mode=False, **(physics or {})))
        self.goal_radius = float(goal_radius)
        self._episode_length = int(episode_length)

    @property
    def observation_size(self) -> int:
        return POLICY_OBS_SIZE

    @property
    def action_size(self) -> int:
        return 8

    @property
    def episode_length(self) -> int:
        return self._episode_length

    def _disk_goal(self, key, centre):
        angle_key, radius_key = jax.random.split(key)
        theta = 2 * jnp.pi * jax.random.uniform(angle_key)
        radius = self.goal_radius * jax.random.uniform(radius_key)
        return centre + radius * jnp.stack([jnp.cos(theta), jnp.sin(theta)])

    def reset(self, key):
        inner_key, goal_key = jax.random.split(key)
        s = self.inner.reset(inner_key)
        goal = self._disk_goal(goal_key, s.obs[:2])
        info = {**s.info, "goal": goal}
        dist = jnp.linalg.norm(s.obs[:2] - goal)
        metrics = {"goal_distance": dist, "reached": (dist <= GOAL_THRESHOLD).astype(jnp.float32)}
        return s.replace(obs=policy_obs(s.obs, goal), info=info, metrics=metrics)

    def step(self, state, action):
        data0 = state.pipeline_state
        goal = state.info["goal"]
        dist0 = jnp.linalg.norm(data0.qpos[:2] - goal)
        data = self.inner.pipeline_step(data0, TORQUE_LIMIT * jnp.clip(as_float(action), -1, 1))
        dist1 = jnp.linalg.norm(data.qpos[:2] - goal)
        reached = dist1 <= GOAL_THRESHOLD
        rng, goal_key = jax.random.split(state.info["rng"])
        new_goal = jnp.where(reached, self._disk_goal(goal_key, data.qpos[:2]), goal)
        reward = (dist0 - dist1) / self.inner.dt + reached.astype(jnp.float32)
        done = (data.qpos[2] < 0.3).astype(jnp.float32)
        raw_obs = jnp.concatenate([data.qpos[:15], data.qvel[:14]])
        info = {**self.inner.next_info(state.info), "goal": new_goal, "rng": rng}
        metrics = {"goal_distance": dist1, "reached": reached.astype(jnp.float32)}
        return state.replace(pipeline_state=data, obs=policy_obs(raw_obs, new_goal), reward=reward,
                             done=done, metrics=metrics, info=info)


def train_low_level(preset: AntMazePreset, key: jax.Array, out_dir: Optional[str] = None,
                    progress: bool = True):
    """SAC on ``GoalReachingAnt``; returns (actor params, record dict)."""
    from prefmmt_jax.rl import sac as sac_lib

    env = GoalReachingAnt(physics=preset.physics(), episode_length=preset.goal_episode_length)
    checkpoint_every = max(1, preset.sac_chunks // 4)
    state, records, _ = sac_lib.train_sac(env, preset.sac, preset.sac_hparams, key, n_chunks=preset.sac_chunks,
                                          checkpoint_every=checkpoint_every, checkpoint_dir=out_dir,
                                          progress=progress, desc="antmaze goal reacher")
    best = max(records, key=lambda r: r.eval_return)
    params = state.actor_params
    if out_dir is not None and best.path is not None:
        params = sac_lib.load_actor_params(best.path, POLICY_OBS_SIZE, 8, preset.sac.hidden_dims)
    return params, {"eval_return": best.eval_return, "transitions": records[-1].transitions,
                    "checkpoint": best.path}


def make_controller(preset: AntMazePreset, actor_params=None) -> Callable[[Any, jax.Array, jax.Array, jax.Array], jax.Array]:
    """``act(params, obs29, waypoint_xy, key) -> action``: the deterministic goal reacher, or uniform
    random actions for ``controller='random'`` (params ignored)."""
    if preset.controller == "random":
        return lambda params, obs, wp, key: jax.random.uniform(key, (8,), minval=-1.0, maxval=1.0)
    actor = TanhGaussianPolicy(hidden_dims=tuple(preset.sac.hidden_dims), action_dim=8)

    def act(params, obs, wp, key):
        mean, _ = actor.dist_params(params, policy_obs(obs, wp)[None])
        return jnp.tanh(mean[0])

    return act


# --------------------------------------------------------------------------------------------
# Collection
# --------------------------------------------------------------------------------------------

def collection_env(maze: str, kind: str, preset: AntMazePreset) -> AntMazeEnv:
    return AntMazeEnv(AntMazeConfig(
        maze=maze, eval_mode=False, reward_type="sparse",
        start="free_not_goal" if kind == "play" else "free",
        goal_cells="generation" if kind == "play" else "free",
        episode_length=preset.episode_length, **preset.physics()))


def make_collect_fn(env: AntMazeEnv, act: Callable, preset: AntMazePreset):
    """A jitted ``collect(params, states, keys) -> (states, rows)`` of ``chunk_steps`` steps on all lanes.

    Lanes auto-reset (new start and goal) every ``episode_length`` steps; rows hold obs, action,
    commanded goal, qpos/qvel (before the step), next xy and the timeout flag."""
    planner = MazeArrays(env.gen_maze, cell_rule="d4rl")
    limit = preset.episode_length
    noise_std = preset.action_noise

    def lane_step(params, state: EnvState, key):
        wp_key, act_key, noise_key, reset_key = jax.random.split(key, 4)
        # A lane whose episode is over (or the placeholder of `initial_states`) starts a new one here,
        # so the first collect call needs no separately compiled reset.
        fresh = env.reset(reset_key)
        over = state.info["steps"] >= limit
        state = jax.tree_util.tree_map(lambda a, b: jnp.where(over, a, b), fresh, state)
        xy = state.pipeline_state.qpos[:2]
        goal = state.info["goal"]
        waypoint = planner.waypoint(xy, goal, jax.random.uniform(wp_key, (2,), maxval=0.25 * planner.scaling))
        action = act(params, state.obs, waypoint, act_key)
        action = jnp.clip(action + noise_std * jax.random.normal(noise_key, (8,)), -1.0, 1.0)
        nxt = env.step(state, action)
        row = {"observations": state.obs, "actions": action, "infos/goal": goal,
               "infos/qpos": state.pipeline_state.qpos, "infos/qvel": state.pipeline_state.qvel,
               "next_observations": nxt.obs, "timeouts": nxt.info["steps"] >= limit}
        return nxt, row

    def collect(params, states, key):
        def body(carry, step_key):
            lane_keys = jax.random.split(step_key, preset.n_lanes)
            return jax.vmap(lane_step, in_axes=(None, 0, 0))(params, carry, lane_keys)

        return jax.lax.scan(body, states, jax.random.split(key, preset.chunk_steps))

    return jax.jit(collect)


def initial_states(env: AntMazeEnv, n_lanes: int, episode_length: int) -> EnvState:
    """Placeholder lane states (zeros, step counter at the limit): the first collect step resets them."""
    shapes = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    zeros = jax.tree_util.tree_map(lambda x: jnp.zeros((n_lanes,) + x.shape, x.dtype), shapes)
    return zeros.replace(info={**zeros.info, "steps": jnp.full((n_lanes,), episode_length, jnp.int32)})


def relabel(rows: Mapping[str, np.ndarray], target: np.ndarray) -> Dict[str, np.ndarray]:
    """D4RL's relabel: reward = terminal = (||next_xy - target|| <= 0.5)."""
    next_xy = np.asarray(rows["next_observations"])[:, :2]
    hit = np.linalg.norm(next_xy - np.asarray(target)[None], axis=1) <= GOAL_THRESHOLD
    out = dict(rows)
    out["rewards"] = hit.astype(np.float32)
    out["terminals"] = hit
    return out


def collect_dataset(task: str, preset: AntMazePreset, key: jax.Array, actor_params=None,
                    progress: bool = True) -> Tuple[Dict[str, np.ndarray], Dict[str, Any]]:
    """The D4RL dict of one dataset and its attrs."""
    from tqdm.auto import tqdm

    maze, kind = parse_task(task)
    env = collection_env(maze, kind, preset)
    target_key, run_key = jax.random.split(key)
    # One evaluation target for the whole file, as D4RL's relabel script (eval map's G cell + noise).
    eval_env = AntMazeEnv(AntMazeConfig(maze=maze, **preset.physics()))
    target = np.asarray(jax.jit(eval_env.sample_goal)(target_key), np.float64)
    act = make_controller(preset, actor_params)
    collect = make_collect_fn(env, act, preset)
    states = initial_states(env, preset.n_lanes, preset.episode_length)
    total_steps = preset.episodes_per_lane * preset.episode_length
    n_chunks = -(-total_steps // preset.chunk_steps)
    chunks = []
    started = time.time()
    for chunk_key in tqdm(jax.random.split(run_key, n_chunks), desc=f"collect {task}", disable=not progress):
        states, rows = collect(actor_params, states, chunk_key)
        chunks.append(jax.device_get(rows))
    # [steps, lanes, ...] -> lane after lane (each lane's episodes stay contiguous, as D4RL's files)
    data = {k: np.concatenate([c[k] for c in chunks], axis=0)[:total_steps].swapaxes(0, 1).reshape(
        (preset.n_lanes * total_steps,) + chunks[0][k].shape[2:]) for k in chunks[0]}
    data = relabel(data, target)
    attrs = {"env": f"{task}-v2", "maze": maze, "kind": kind, "eval_target": [float(v) for v in target],
             "recipe": "D4RL antmaze: BFS waypoints + goal reacher + N(0,0.2^2) noise, relabelled",
             "recipe_version": RECIPE_VERSION, "preset": preset.name, "controller": preset.controller,
             "low_level_quality": preset.low_level_quality, "action_noise": preset.action_noise,
             "episode_length": preset.episode_length, "physics": preset.physics(),
             "collect_seconds": round(time.time() - started, 2),
             "success_rows": int(data["rewards"].sum()), "simulator": "mujoco-mjx"}
    return data, attrs


def reference_returns() -> Dict[str, float]:
    """AntMaze returns are 0/1 success, normalised x100 with D4RL's REF_MIN 0 / REF_MAX 1."""
    return {"ref_min_score": 0.0, "ref_max_score": 1.0}


# --------------------------------------------------------------------------------------------
# Labels
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class MazeTeacher:
    reach_bonus: float = 4.0       # reaching the target is worth one cell of progress
    tie_band: float = 0.5          # half a metre along the corridor is not visible
    error_rate: float = 0.05


def path_distance(maze: Maze, xy: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Metres from each xy to ``target`` along the maze: straight line inside the target's cell, else
    BFS cells between the two cells x 4 + the offset from the own cell's centre (unreachable cells
    count as farther than any reachable one)."""
    rows, cols = maze.xy_to_cell(xy[:, 0], xy[:, 1])
    rows = np.clip(rows, 0, maze.n_rows - 1)
    cols = np.clip(cols, 0, maze.n_cols - 1)
    t_row, t_col = (int(v) for v in maze.xy_to_cell(target[0], target[1]))
    cells = maze.distance_table[:, :, t_row, t_col].astype(np.float64)
    big = cells.max() + 2
    cells = np.where(cells < 0, big, cells)
    centre = np.stack(maze.cell_to_xy(rows, cols), axis=1)
    n_cells = cells[rows, cols]
    return np.where(n_cells == 0, np.linalg.norm(xy - target[None], axis=1),
                    n_cells * maze.scaling + np.linalg.norm(xy - centre, axis=1))


def maze_progress_scores(xys: np.ndarray, rewards: np.ndarray, starts: np.ndarray, query_len: int,
                         maze: Maze, target: np.ndarray, teacher: MazeTeacher = MazeTeacher()) -> np.ndarray:
    first = xys[starts]
    last = xys[starts + query_len - 1]
    progress = path_distance(maze, first, target) - path_distance(maze, last, target)
    window = starts[:, None] + np.arange(query_len)[None]
    reached = (rewards[window] > 0).any(axis=1).astype(np.float64)
    return progress + teacher.reach_bonus * reached


def build_antmaze_labels(dataset_path: str, task_id: str, labels_root: str, n_pairs: int, query_len: int,
                         seed: int) -> Dict[str, Any]:
    """Both teachers on the same pairs; PT folders + npz under ``labels_root/<teacher>/``."""
    from prefmmt_jax.generate.teachers import preferences_from_scores, raw_to_targets

    data = load_d4rl_hdf5(dataset_path)
    qdata = qlearning_dataset(data)
    rng = np.random.default_rng(seed)
    idx1, idx2 = sample_query_pairs(qdata, n_pairs, query_len, rng)
    maze_name, _ = parse_task(task_id)
    target = _eval_target(dataset_path)
    from prefmmt_jax.envs.maze import maze_pair
    _, eval_maze = maze_pair(maze_name)
    xys = np.asarray(qdata["next_observations"])[:, :2]
    teacher = MazeTeacher()
    s1 = maze_progress_scores(xys, qdata["rewards"], idx1, query_len, eval_maze, target, teacher)
    s2 = maze_progress_scores(xys, qdata["rewards"], idx2, query_len, eval_maze, target, teacher)
    targets = {
        "scripted": scripted_labels(qdata["rewards"], idx1, idx2, query_len, tie="half"),
        "synthetic": raw_to_targets(preferences_from_scores(s1, s2, teacher.tie_band, teacher.error_rate,
                                                            np.random.default_rng(seed + 1001))),
    }
    meta_common = {"task": task_id, "dataset": os.path.basename(dataset_path), "query_len": int(query_len),
                   "pair_seed": int(seed), "index_space": "qlearning_dataset", "synthetic": True}
    metas = {
        "scripted": {"teacher": "scripted", "rule": "PT label_type 1: one-hot(sum r1 < sum r2), ties -> [0.5,0.5]"},
        "synthetic": {"teacher": "synthetic", "domain": "antmaze", "markovian": False,
                      "rule": "path_dist(first xy) - path_dist(last xy) + reach_bonus*reached; ties within tie_band",
                      "params": dataclasses.asdict(teacher), "seed": int(seed + 1001)},
    }
    out = {"paths": {}, "stats": {}}
    for name, tgt in targets.items():
        labels = PreferenceLabels(idx1, idx2, np.asarray(tgt, np.float32), query_len, {**meta_common, **metas[name]})
        pt_dir = os.path.join(labels_root, name, f"{task_id}-v2")
        npz = os.path.join(labels_root, name, f"{task_id}-v2.npz")
        write_pt_labels(pt_dir, labels)
        save_labels(npz, labels)
        raw = labels.raw
        out["paths"][name] = {"pt_dir": pt_dir, "npz": npz}
        out["stats"][name] = {"n": int(len(raw)), "prefer_1": int(np.sum(raw == 0)),
                              "prefer_2": int(np.sum(raw == 1)), "ties": int(np.sum(raw == -1))}
    return out


def _eval_target(dataset_path: str) -> np.ndarray:
    import h5py
    import json

    with h5py.File(dataset_path, "r") as handle:
        raw = handle.attrs.get("eval_target")
    if raw is None:
        raise PrefMMTInputError("AntMaze dataset has no eval_target attribute", file=dataset_path,
                                field="eval_target", expected="[x, y]")
    value = json.loads(raw) if isinstance(raw, (str, bytes)) else raw
    return np.asarray(value, np.float64).reshape(2)


# --------------------------------------------------------------------------------------------
# Cache entry point (called by the generate CLI)
# --------------------------------------------------------------------------------------------

def dataset_path(root: str, task: str) -> str:
    """``<cache>/<preset>/d4rl/antmaze-<maze>-<kind>-v2.hdf5`` (the api module's layout)."""
    return os.path.join(root, "d4rl", f"{task}-v2.hdf5")


def _low_level_params(preset: AntMazePreset, root: str, manifest, seed: int, progress: bool):
    """The goal reacher, trained once per preset (it walks on an open floor: no maze involved)."""
    from prefmmt_jax.generate.presets import recipe_hash
    from prefmmt_jax.rl import sac as sac_lib

    piece = "antmaze/low-level"
    recipe = recipe_hash({"piece": piece, "seed": seed, "version": RECIPE_VERSION, "sac": preset.sac,
                          "hparams": preset.sac_hparams, "chunks": preset.sac_chunks,
                          "episode": preset.goal_episode_length, "physics": preset.physics()})
    if not manifest.is_done(piece, recipe):
        out_dir = os.path.join(root, "sac", "antmaze-low-level")
        _, record = train_low_level(preset, jax.random.PRNGKey(seed + 17), out_dir, progress=progress)
        manifest.record(piece, recipe, [record["checkpoint"], record["checkpoint"] + ".json"], record)
        manifest.ran.append(piece)
    else:
        manifest.skipped.append(piece)
    record = manifest.pieces[piece]["info"]
    params = sac_lib.load_actor_params(record["checkpoint"], POLICY_OBS_SIZE, 8, preset.sac.hidden_dims)
    return params, record


def ensure_antmaze_data(task: str, preset: Any = "tiny", cache_dir=None, seed: int = 0,
                        progress: bool = True) -> Dict[str, Any]:
    """Build (or find) the dataset and labels of an AntMaze task under ``<cache_dir>/<preset>``.

    Resumable through the preset's build manifest. Returns the same keys as
    ``generate.api.ensure_task_data``: ``hdf5``, ``env_id``, ``task``, ``domain``, ``root``,
    ``labels`` ({teacher: {pt_dir, pt_data_dir, npz, n_pairs}, query_len}), ``references``
    (None: AntMaze is scored 0/1 with D4RL's REF 0 / 1), plus ``skipped``."""
    from prefmmt_jax.generate.manifest import Manifest
    from prefmmt_jax.generate.presets import recipe_hash

    spec = get_preset(preset)
    maze, kind = parse_task(task)
    task = f"antmaze-{maze}-{kind}"
    env_id = f"{task}-v2"
    root = preset_root(cache_dir, spec.name)
    make_dirs(root, field="cache_dir ($PREFMMT_DATA)")
    manifest = Manifest(root)
    path = dataset_path(root, task)
    labels_root = os.path.join(root, "labels")
    label_info = {t: {"pt_dir": os.path.join(labels_root, t, env_id), "pt_data_dir": os.path.join(labels_root, t),
                      "npz": os.path.join(labels_root, t, f"{env_id}.npz"), "n_pairs": spec.n_pairs}
                  for t in ("synthetic", "scripted")}
    label_files = []
    for info in label_info.values():
        label_files += [os.path.join(info["pt_dir"], f"indices_num{spec.n_pairs}"),
                        os.path.join(info["pt_dir"], f"indices_2_num{spec.n_pairs}"),
                        os.path.join(info["pt_dir"], "label_human"), info["npz"]]
    result = {"hdf5": path, "env_id": env_id, "task": task, "domain": "antmaze", "root": root,
              "labels": {**label_info, "query_len": spec.query_len}, "references": None,
              "reference_record": None, "labels_root": labels_root}
    piece = f"antmaze/{task}"
    params, ll_record = None, {"controller": spec.controller}
    if spec.controller == "sac":
        ll_hash = manifest.pieces.get("antmaze/low-level", {}).get("hash")
    else:
        ll_hash = "random"
    recipe = recipe_hash({"task": task, "seed": seed, "version": RECIPE_VERSION, "low_level": ll_hash}, spec)
    if ll_hash is not None and manifest.is_done(piece, recipe):
        manifest.skipped.append(piece)
        return {**result, "skipped": True}
    if spec.controller == "sac":
        params, ll_record = _low_level_params(spec, root, manifest, seed, progress)
        recipe = recipe_hash({"task": task, "seed": seed, "version": RECIPE_VERSION,
                              "low_level": manifest.pieces["antmaze/low-level"]["hash"]}, spec)
        if manifest.is_done(piece, recipe):
            manifest.skipped.append(piece)
            return {**result, "skipped": True}
    data, attrs = collect_dataset(task, spec, jax.random.PRNGKey(seed), params, progress=progress)
    attrs.update({"seed": seed, "low_level": ll_record, **reference_returns()})
    write_d4rl_hdf5(path, data, attrs)
    stats = build_antmaze_labels(path, task, labels_root, spec.n_pairs, spec.query_len, seed)
    manifest.record(piece, recipe, [path] + label_files, {"success_rows": attrs["success_rows"],
                                                          "labels": stats["stats"]})
    manifest.ran.append(piece)
    return {**result, "skipped": False}


__all__ = ["TASKS", "PRESETS", "AntMazePreset", "get_preset", "parse_task", "policy_obs", "GoalReachingAnt",
           "train_low_level", "make_controller", "collection_env", "make_collect_fn", "relabel",
           "collect_dataset", "MazeTeacher", "path_distance", "maze_progress_scores", "build_antmaze_labels",
           "dataset_path", "ensure_antmaze_data", "reference_returns"]
