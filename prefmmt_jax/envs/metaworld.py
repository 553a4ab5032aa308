"""MetaWorld v3 tasks on CPU MuJoCo, batched with a gymnasium vector env.

Tasks: ``sweep-into``, ``drawer-open``, ``button-press``, ``window-close`` (metaworld 3.0.0, ``-v3``
classes; PrefMMT used ``-v2``, whose reward shaping and resets differ in details).

Settings (fixed, shared by data generation and evaluation):
  * random object / goal position at every reset (``_freeze_rand_vec = False``), drawn from the
    env's own seeded generator (``seeded_rand_vec = True``) so a seed fixes the whole run;
  * **goal visible**: ``_partially_observable = False``, so obs[36:39] holds the goal position.
    The PrefMMT release left it True (goal slots zeroed); we expose it, as CPL and IPL did,
    because with random goals per reset a goal-blind policy cannot know where to go;
  * 500-step episodes (``max_path_length``); MetaWorld never terminates on success;
  * episode success = max over the episode of ``info["success"]``.

``render_state`` / ``apply_render_state``: what a frame of an episode needs to be drawn again
later (``prefmmt_jax.labeling``): ``qpos``, ``qvel``, the mocap pose, and the model positions of
the task's placed body and site (``RENDER_BODY``, ``RENDER_SITE``: reset moves them in the model,
not in ``qpos``).

``MetaWorldBatch`` runs ``n_envs`` episodes side by side (``SyncVectorEnv`` by default; measured
on 2 cores: see ``experiments/bench_mjx_envs.py --metaworld``). Sub-env ``i`` is lane
``first_lane + i``, seeded from (seed, lane), so a batch is deterministic per seed, and lanes
``k..k+m`` of a wide batch can be replayed by a narrow one with ``first_lane=k``. A reset depends
only on the seed, not on earlier episodes (MetaWorld's reset ends in ``mj_resetData`` and redraws
every placement from the reseeded generator; tested), so one env object can serve any lane.
"""
from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import Callable, Optional

import numpy as np

from prefmmt_jax import tasks as catalogue
from prefmmt_jax.errors import PrefMMTInputError

TASKS = catalogue.METAWORLD_TASKS    # the task catalogue (prefmmt_jax.tasks)
EPISODE_LENGTH = 500
OBS_DIM = 39
ACT_DIM = 4
GOAL_SLICE = slice(36, 39)
# The body and site each task's reset places by editing the model. Where reset leaves one alone
# (sweep-into's object moves through its free joint; button-press has no goal site) a constant
# one is named, so every task stores the same fields.
RENDER_BODY = {"sweep-into": "obj", "drawer-open": "drawer", "button-press": "box",
               "window-close": "window"}
RENDER_SITE = {"sweep-into": "goal", "drawer-open": "goal", "button-press": "hole",
               "window-close": "goal"}
RENDER_STATE_FIELDS = ("qpos", "qvel", "mocap_pos", "mocap_quat", "body_pos", "site_pos")


def canonical_metaworld_task(name: str) -> str:
    """``metaworld_sweep-into-v2`` / ``sweep-into-v3`` / ``sweep-into`` -> ``sweep-into``."""
    base = name
    if base.startswith("metaworld_"):
        base = base[len("metaworld_"):]
    for suffix in ("-v3", "-v2", "-v1"):
        if base.endswith(suffix):
            base = base[: -len(suffix)]
    if base not in TASKS:
        raise PrefMMTInputError(f"unknown MetaWorld task {name!r}", field="task",
                                expected=f"one of {list(TASKS)}")
    return base


def sub_env_seed(seed: int, index: int) -> int:
    """A distinct, reproducible 31-bit seed for sub-env ``index`` of a batch seeded ``seed``."""
    return int(np.random.SeedSequence([int(seed) % (2 ** 32), int(index)]).generate_state(1)[0] >> 1)


def _gym():
    import gymnasium

    return gymnasium


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    import os
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:                                      # macOS, Windows
        return os.cpu_count() or 1


def make_metaworld_env(task: str, seed: int = 0, index: int = 0):
    """One goal-visible, randomly reset, seeded MetaWorld v3 env in a 500-step ``TimeLimit``."""
    gym = _gym()
    import metaworld

    task = canonical_metaworld_task(task)
    env_cls = metaworld.ALL_V3_ENVIRONMENTS[f"{task}-v3"]
    raw = env_cls()
    raw._freeze_rand_vec = False
    raw.seeded_rand_vec = True
    raw._set_task_called = True
    if raw._partially_observable:
        raw._partially_observable = False
        # The observation bounds (used to clip obs) are a cached property of observability.
        raw.__dict__.pop("sawyer_observation_space", None)
        raw.observation_space = raw.sawyer_observation_space
    raw.max_path_length = EPISODE_LENGTH
    env = _Reseedable(gym.wrappers.TimeLimit(raw, EPISODE_LENGTH), index=index, task=task)
    env.reseed(seed)
    return env


class _Reseedable(_gym().Wrapper):
    """Lets a vector env reseed every sub-env from one batch seed (``call("reseed", seed)``)."""

    def __init__(self, env, index: int, task: str):
        super().__init__(env)
        self.index = int(index)
        self.task = task

    def reseed(self, seed: int) -> int:
        s = sub_env_seed(seed, self.index)
        self.env.unwrapped.seed(s)
        return s

    def render_state(self) -> dict:
        return render_state(self.env.unwrapped, self.task)


def render_state(raw_env, task: str) -> dict:
    """The simulator state a frame needs (see ``RENDER_STATE_FIELDS``), copied, flat float64."""
    model, data = raw_env.model, raw_env.data
    task = canonical_metaworld_task(task)
    return {"qpos": np.array(data.qpos, np.float64), "qvel": np.array(data.qvel, np.float64),
            "mocap_pos": np.array(data.mocap_pos, np.float64).reshape(-1),
            "mocap_quat": np.array(data.mocap_quat, np.float64).reshape(-1),
            "body_pos": np.array(model.body(RENDER_BODY[task]).pos, np.float64),
            "site_pos": np.array(model.site(RENDER_SITE[task]).pos, np.float64)}


def apply_render_state(model, data, task: str, state) -> None:
    """Put a stored ``render_state`` into ``model`` / ``data`` and recompute positions (``mj_forward``)."""
    import mujoco

    task = canonical_metaworld_task(task)
    model.body(RENDER_BODY[task]).pos = state["body_pos"]
    model.site(RENDER_SITE[task]).pos = state["site_pos"]
    data.qpos[:] = state["qpos"]
    data.qvel[:] = state["qvel"]
    data.mocap_pos[:] = np.reshape(state["mocap_pos"], data.mocap_pos.shape)
    data.mocap_quat[:] = np.reshape(state["mocap_quat"], data.mocap_quat.shape)
    mujoco.mj_forward(model, data)


def model_xml_path(task: str) -> str:
    """The MJCF file of ``task``'s env (what ``apply_render_state`` expects a model of)."""
    env = make_metaworld_env(task)
    try:
        return str(env.unwrapped.model_name)
    finally:
        env.close()


@dataclasses.dataclass
class BatchRollout:
    """What ``MetaWorldBatch.rollout`` returns (one entry per sub-env episode)."""

    returns: np.ndarray     # [n] float64, sum of dense rewards over the episode
    lengths: np.ndarray     # [n] int
    success: np.ndarray     # [n] float, max over the episode of info["success"]
    observations: Optional[np.ndarray] = None   # [n, T+1, 39] when record=True
    actions: Optional[np.ndarray] = None        # [n, T, 4]
    rewards: Optional[np.ndarray] = None        # [n, T]
    successes: Optional[np.ndarray] = None      # [n, T] per-step info["success"]
    render_states: Optional[dict] = None        # {field: [n, T+1, k]} (``render_state`` per step)


def _sync_vector(task: str, seed: int, lanes):
    gym = _gym()
    makers = [functools.partial(make_metaworld_env, task, seed, lane) for lane in lanes]
    # We only step whole episodes and reset explicitly, so autoreset never fires.
    return gym.vector.SyncVectorEnv(makers, autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)


def _chunk_worker(conn, task: str, seed: int, lanes) -> None:
    """A worker of `_ChunkedVector`: the sub-envs of ``lanes`` in one `SyncVectorEnv`, driven by
    (command, argument) messages until "close"."""
    try:
        import jax        # imported with prefmmt_jax; kept off any accelerator in a worker
        jax.config.update("jax_platforms", "cpu")
    except ImportError:
        pass
    vec = _sync_vector(task, seed, lanes)
    try:
        while True:
            command, arg = conn.recv()
            if command == "close":
                break
            try:
                if command == "step":
                    obs, reward, terminated, truncated, info = vec.step(arg)
                    out = (obs, reward, terminated, truncated, np.asarray(info["success"], np.float64))
                elif command == "reset":
                    out = vec.reset()[0]
                elif command == "call":
                    out = vec.call(arg[0], *arg[1])
                else:                                   # "set_attr"
                    out = vec.set_attr(arg[0], arg[1])
                conn.send(("ok", out))
            except Exception as err:                    # the parent raises it, naming the worker
                conn.send(("error", f"{type(err).__name__}: {err}"))
    finally:
        vec.close()
        conn.close()


class _ChunkedVector:
    """The sub-envs of a batch split over worker processes, a `SyncVectorEnv` of consecutive lanes in
    each, stepped in lockstep: the batch's numbers are those of one `SyncVectorEnv` (every sub-env is
    its own seeded lane), its env steps run on as many cores as workers. What `MetaWorldBatch` needs
    of a vector env: ``step``, ``reset``, ``call``, ``set_attr``, ``close``."""

    def __init__(self, task: str, seed: int, lanes, workers: int):
        import multiprocessing

        lanes = list(lanes)
        bounds = np.linspace(0, len(lanes), workers + 1).round().astype(int)
        self.chunks = [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
        ctx = multiprocessing.get_context("spawn")     # forking a process that runs JAX threads can deadlock
        self.conns, self.procs = [], []
        for a, b in self.chunks:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_chunk_worker, args=(child, task, seed, lanes[a:b]), daemon=True)
            proc.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(proc)

    def _stopped(self, i: int) -> RuntimeError:          # the worker died (killed, out of memory)
        self.procs[i].join(timeout=1)
        return RuntimeError(f"MetaWorld worker {i} (lanes {self.chunks[i]}) stopped: exit code "
                            f"{self.procs[i].exitcode}")

    def _all(self, messages):
        for i, (conn, message) in enumerate(zip(self.conns, messages)):
            try:
                conn.send(message)
            except (BrokenPipeError, ConnectionError) as err:
                raise self._stopped(i) from err
        out = []
        for i, conn in enumerate(self.conns):
            try:
                status, value = conn.recv()
            except (EOFError, ConnectionError) as err:
                raise self._stopped(i) from err
            if status != "ok":
                raise RuntimeError(f"MetaWorld worker {i} (lanes {self.chunks[i]}): {value}")
            out.append(value)
        return out

    def step(self, actions):
        parts = self._all([("step", actions[a:b]) for a, b in self.chunks])
        cat = lambda k: np.concatenate([p[k] for p in parts])
        return cat(0), cat(1), cat(2), cat(3), {"success": cat(4)}

    def reset(self):
        return np.concatenate(self._all([("reset", None)] * len(self.chunks))), {}

    def call(self, name: str, *args):
        return tuple(x for part in self._all([("call", (name, args))] * len(self.chunks)) for x in part)

    def set_attr(self, name: str, values) -> None:
        values = list(values)
        self._all([("set_attr", (name, values[a:b])) for a, b in self.chunks])

    def close(self) -> None:
        for conn in self.conns:
            try:
                conn.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for proc in self.procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
        self.conns, self.procs = [], []


class MetaWorldBatch:
    """``n_envs`` MetaWorld episodes stepped together.

    ``reset(seed)`` reseeds every sub-env from ``seed`` and returns obs [n, 39];
    ``step(actions [n, 4])`` returns (obs, reward, terminated, truncated, success) arrays.
    ``rollout(policy, seed)`` plays one full 500-step episode per sub-env.
    ``vectorization``: "sync" (one process), "async" (gymnasium's, a process per sub-env), or
    "processes" (``workers`` processes of consecutive lanes each, stepped in lockstep; the numbers
    of "sync").
    """

    def __init__(self, task: str, n_envs: int, seed: int = 0, vectorization: str = "sync",
                 first_lane: int = 0, workers: Optional[int] = None):
        gym = _gym()
        if n_envs < 1:
            raise PrefMMTInputError(f"n_envs must be >= 1, got {n_envs}", field="n_envs")
        if first_lane < 0:
            raise PrefMMTInputError(f"first_lane must be >= 0, got {first_lane}", field="first_lane")
        if vectorization not in ("sync", "async", "processes"):
            raise PrefMMTInputError(f"unknown vectorization {vectorization!r}", field="vectorization",
                                    expected="'sync', 'async' or 'processes'")
        if workers is not None and (isinstance(workers, bool) or int(workers) < 1):
            raise PrefMMTInputError(f"workers must be >= 1, got {workers!r}", field="workers",
                                    expected="a positive integer or None (one per core)")
        self.task = canonical_metaworld_task(task)
        self.n_envs = int(n_envs)
        self.seed = int(seed)
        self.first_lane = int(first_lane)
        lanes = range(self.first_lane, self.first_lane + self.n_envs)
        if vectorization == "sync":
            self.vec = _sync_vector(self.task, self.seed, lanes)
        elif vectorization == "processes":
            self.vec = _ChunkedVector(self.task, self.seed, lanes,
                                      min(self.n_envs, int(workers or available_cores())))
        else:
            makers = [functools.partial(make_metaworld_env, self.task, self.seed, lane) for lane in lanes]
            # "spawn": forking a process that already runs JAX threads can deadlock.
            self.vec = gym.vector.AsyncVectorEnv(makers, autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP,
                                                 context="spawn")
        self.vectorization = vectorization
        self.episode_length = EPISODE_LENGTH
        self.observation_size = OBS_DIM
        self.action_size = ACT_DIM

    def set_first_lane(self, first_lane: int) -> None:
        """Make sub-env ``i`` lane ``first_lane + i`` from the next ``reset(seed)`` on."""
        if first_lane < 0:
            raise PrefMMTInputError(f"first_lane must be >= 0, got {first_lane}", field="first_lane")
        self.first_lane = int(first_lane)
        self.vec.set_attr("index", [self.first_lane + i for i in range(self.n_envs)])

    def reset(self, seed: Optional[int] = None) -> np.ndarray:
        if seed is not None:
            self.vec.call("reseed", int(seed))
        obs, _ = self.vec.reset()
        return np.asarray(obs)

    def step(self, actions: np.ndarray):
        actions = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
        if actions.shape != (self.n_envs, ACT_DIM):
            raise PrefMMTInputError(f"actions have shape {actions.shape}", field="actions",
                                    expected=f"({self.n_envs}, {ACT_DIM})")
        obs, reward, terminated, truncated, info = self.vec.step(actions)
        success = np.asarray(info["success"], dtype=np.float64)
        return np.asarray(obs), np.asarray(reward), np.asarray(terminated), np.asarray(truncated), success

    def rollout(self, policy: Callable[[np.ndarray], np.ndarray], seed: int, record: bool = False,
                progress: bool = False, max_steps: Optional[int] = None) -> BatchRollout:
        """One episode per sub-env under ``policy(obs [n, 39]) -> actions [n, 4]``.

        ``max_steps`` cuts episodes short (tests, smoke runs); the default is the full 500.
        """
        obs = self.reset(seed)
        n = self.n_envs
        T = self.episode_length if max_steps is None else min(int(max_steps), self.episode_length)
        returns = np.zeros(n)
        success = np.zeros(n)
        lengths = np.zeros(n, dtype=np.int64)
        alive = np.ones(n, dtype=bool)
        rec = {"obs": [obs], "act": [], "rew": [], "suc": [], "state": [self.vec.call("render_state")]} \
            if record else None
        steps = range(T)
        if progress:
            from tqdm import tqdm
            steps = tqdm(steps, desc=f"{self.task} rollout", leave=False)
        for _ in steps:
            actions = np.asarray(policy(obs), dtype=np.float64).reshape(n, ACT_DIM)
            obs, reward, terminated, truncated, step_success = self.step(actions)
            returns += reward * alive
            lengths += alive
            success = np.maximum(success, step_success * alive)
            if rec is not None:
                rec["obs"].append(obs); rec["act"].append(actions)
                rec["rew"].append(reward); rec["suc"].append(step_success)
                rec["state"].append(self.vec.call("render_state"))
            alive &= ~(terminated | truncated)
            if not alive.any():
                break
        out = BatchRollout(returns=returns, lengths=lengths, success=success)
        if rec is not None:
            out.observations = np.stack(rec["obs"], axis=1)
            out.actions = np.stack(rec["act"], axis=1)
            out.rewards = np.stack(rec["rew"], axis=1)
            out.successes = np.stack(rec["suc"], axis=1)
            out.render_states = {f: np.stack([np.stack([lane[f] for lane in step]) for step in rec["state"]],
                                             axis=1) for f in RENDER_STATE_FIELDS}
        return out

    def close(self) -> None:
        self.vec.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def scripted_policy(task: str) -> Callable[[np.ndarray], np.ndarray]:
    """MetaWorld's scripted expert for ``task`` as a batched policy (obs [n, 39] -> actions [n, 4])."""
    from metaworld.policies import ENV_POLICY_MAP

    # MetaWorld's move() warns when its gain saturates the action, which the env clips (as it says):
    # one line per process and task, dozens in a parallel build's log, with nothing to act on.
    warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high", category=UserWarning,
                            module=r"metaworld\.policies")
    expert = ENV_POLICY_MAP[f"{canonical_metaworld_task(task)}-v3"]()

    def policy(obs: np.ndarray) -> np.ndarray:
        return np.stack([expert.get_action(o) for o in np.asarray(obs)])

    return policy
