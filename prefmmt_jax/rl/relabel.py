"""PT-style relabelling of every transition with a learned reward, and PT's reward normalisation.

Windowed path (`pt_contract.md` §4.3), for the transition at position p of its trajectory:
  window = the seq_len steps ending at it, inside its own trajectory (causal, never crossing a
  trajectory boundary); when p < seq_len - 1 the window is left-padded with zero rows;
  timestep = 0 on pad rows, then 1..k; attn_mask = 0 on pad rows, then 1;
  new reward = (model rewards * attn_mask)[:, -1]     (label_mode 'last', PT's default)
            or  sum(rewards * mask) / sum(mask)       (label_mode 'mean')
  use_diff=True subtracts the model's output on the window's first seq_len - 1 steps (PT's flag).
Trajectories come from `dones_float` (PT/IQL semantics, `prefmmt_jax.data.d4rl`).
MR path (PT's `--model_type MR`): one transition at a time, no window (= seq_len 1).

On the device: the per-transition positions go to the device once; each jitted call builds a chunk
of windows with one gather and applies the model, so 1M transitions take ~N/chunk_size calls of one
compiled program (the last chunk is padded to the same size). Host reward functions (a PT pickle's
`get_reward`) get numpy windows of the same layout instead.

Reward-function interface: `reward_fn(obs[b,L,O], act[b,L,A], timestep[b,L] int32, attn_mask[b,L])
-> rewards [b,L]`. Adapters: `from_reward_model` (our `RewardModel`), `from_pt_wrapper` (any object
with PT's `get_reward(batch) -> (rewards, aux)`), `load_pt_reward_model` (PT's `model.pkl`, only with
`trust_pickle=True`).
"""
from __future__ import annotations

import functools
import os
from typing import Callable, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from prefmmt_jax.data.d4rl import dones_float as compute_dones_float
from prefmmt_jax.data.d4rl import trajectory_ids
from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.progress import progress_bar
from prefmmt_jax.rl.replay import IQL_ACTION_CLIP

LABEL_MODES = ("last", "mean")
DOMAINS = ("locomotion", "antmaze", "metaworld", "other")
LOCOMOTION_NAMES = ("halfcheetah", "walker2d", "hopper")
METAWORLD_TASKS = ("sweep-into", "drawer-open", "button-press", "window-close", "door-open",
                   "bin-picking", "plate-slide", "assembly")
PT_RELEASE_HORIZON = 1000  # PT's `normalize` default; the PrefMMT release uses it for every env


# ---------------------------------------------------------------- reward-function adapters

class HostRewardFn:
    """A reward function that must run on the host (numpy in, numpy out), e.g. a PT pickle."""

    jittable = False

    def __init__(self, fn: Callable, name: str = "host reward_fn"):
        self._fn, self.name = fn, name

    def __call__(self, observations, actions, timestep, attn_mask):
        out = np.asarray(self._fn(observations, actions, timestep, attn_mask), np.float32)
        return out.reshape(np.shape(timestep))


def _apply_reward_model(model_config, obs_dim, act_dim, params, observations, actions, timestep, attn_mask):
    from prefmmt_jax.training.reward_model import RewardModel

    model = RewardModel(config=model_config, params=params, obs_dim=obs_dim, act_dim=act_dim)
    return model.rewards(observations, actions, timestep, attn_mask)


@functools.lru_cache(maxsize=64)
def _reward_model_apply(model_config, obs_dim: int, act_dim: int):
    # one function object per (config, dims), so relabelling many models of one config compiles once
    return functools.partial(_apply_reward_model, model_config, obs_dim, act_dim)


def from_reward_model(model) -> jax.tree_util.Partial:
    """Our `RewardModel` (prefmmt_jax.training) as a jittable reward_fn; its params stay jit
    arguments (not constants baked into the program)."""
    fn = _reward_model_apply(model.config, int(model.obs_dim), int(model.act_dim))
    return jax.tree_util.Partial(fn, model.params)


def from_pt_wrapper(wrapper, mr: bool = False) -> HostRewardFn:
    """An object with PT's `get_reward(batch)`: windowed batches (keys observations, actions,
    timestep, attn_mask) returning (rewards, aux); with `mr=True`, PT's MR call on flat transitions
    returning [b] (accepted with or without the tuple)."""
    if not hasattr(wrapper, "get_reward"):
        raise PrefMMTInputError("reward model object has no get_reward", field="reward_model",
                                expected="an object with PT's get_reward(batch)")

    def call(observations, actions, timestep, attn_mask):
        if mr:
            b = observations.shape[0]
            out = wrapper.get_reward({"observations": observations.reshape(b, -1),
                                      "actions": actions.reshape(b, -1),
                                      "next_observations": observations.reshape(b, -1)})
        else:
            out = wrapper.get_reward({"observations": observations, "actions": actions,
                                      "timestep": timestep, "attn_mask": attn_mask})
        if isinstance(out, tuple):
            out = out[0]
        return np.asarray(out)

    return HostRewardFn(call, name=type(wrapper).__name__)


def load_pt_reward_model(path: str | os.PathLike, trust_pickle: bool = False):
    """PT's reward checkpoint: `path` is a `.pkl` file or a run directory (best_model.pkl, else
    model.pkl, as PT's `initialize_model`). Returns the pickled wrapper (`ckpt['reward_model']`).

    Unpickling runs arbitrary code: refused unless `trust_pickle=True` (CLI `--trust_pickle`), and
    even then read by `compat.export.read_pt_pickle`, which admits only what our export writes."""
    path = os.fspath(path)
    if os.path.isdir(path):
        best, final = os.path.join(path, "best_model.pkl"), os.path.join(path, "model.pkl")
        path = best if os.path.isfile(best) else final
    if not trust_pickle:
        raise PrefMMTInputError("refusing to unpickle a PT reward checkpoint: unpickling can run arbitrary "
                                "code; pass trust_pickle=True (CLI --trust_pickle) only for files you trust",
                                file=path, field="trust_pickle", expected="trust_pickle=True")
    if not os.path.isfile(path):
        raise PrefMMTInputError("PT reward checkpoint not found", file=path, field="path",
                                expected="a .pkl file or a run dir with best_model.pkl or model.pkl")
    from prefmmt_jax.compat.export import read_pt_pickle
    return read_pt_pickle(path)["reward_model"]  # trusted, and still restricted to our export's layout


def as_reward_fn(model, mr: bool = False):
    """Normalise what callers hand us: a reward_fn, a `RewardModel`, or a PT-style wrapper."""
    if isinstance(model, (jax.tree_util.Partial, HostRewardFn)):
        return model
    if all(hasattr(model, a) for a in ("config", "params", "obs_dim", "act_dim", "rewards")):
        return from_reward_model(model)
    if hasattr(model, "get_reward"):
        return from_pt_wrapper(model, mr=mr)
    if callable(model):
        return model
    raise PrefMMTInputError("not a reward model", field="reward_fn",
                            expected="a callable, a RewardModel or an object with get_reward")


# ---------------------------------------------------------------- windows

def _window_layout(xp, positions, rows, seq_len: int):
    """For transitions `rows` at trajectory positions `positions`: source rows [b,L], valid [b,L],
    timestep [b,L] (0 pad, then 1..k). `xp` is numpy or jax.numpy."""
    j = xp.arange(seq_len)[None, :]
    n_pad = (seq_len - 1) - xp.minimum(positions, seq_len - 1)[:, None]
    valid = j >= n_pad
    source = xp.where(valid, rows[:, None] - (seq_len - 1) + j, 0)
    timestep = xp.where(valid, j - n_pad + 1, 0).astype(xp.int32)
    return source, valid, timestep


def _reduce(rewards, mask, label_mode):
    rewards = rewards * mask
    if label_mode == "last":
        return rewards[:, -1]
    return rewards.sum(axis=1) / mask.sum(axis=1)


def _label(xp, reward_fn, obs, act, timestep, mask, label_mode, use_diff):
    b, seq_len = timestep.shape
    new = xp.reshape(reward_fn(obs, act, timestep, mask), (b, seq_len)) * mask
    if not use_diff:
        return _reduce(new, mask, label_mode)
    prev_mask = mask[:, :-1]
    prev = xp.reshape(reward_fn(obs[:, :-1], act[:, :-1], timestep[:, :-1], prev_mask),
                      (b, seq_len - 1)) * prev_mask
    if label_mode == "last":
        return new[:, -1] - prev[:, -1]
    return new.sum(axis=1) - prev.sum(axis=1)  # PT's use_diff + 'mean' compares sums


def _chunk_labels(reward_fn, observations, actions, positions, start, *, chunk_size, seq_len,
                  label_mode, use_diff):
    n = positions.shape[0]
    rows = jnp.minimum(start + jnp.arange(chunk_size), n - 1)  # the padded tail repeats row n-1
    source, valid, timestep = _window_layout(jnp, positions[rows], rows, seq_len)
    mask = valid.astype(jnp.float32)
    obs = jnp.take(observations, source, axis=0) * mask[..., None]
    act = jnp.take(actions, source, axis=0) * mask[..., None]
    return _label(jnp, reward_fn, obs, act, timestep, mask, label_mode, use_diff)


_CHUNK_STATIC = ("chunk_size", "seq_len", "label_mode", "use_diff")
_device_chunk = jax.jit(_chunk_labels, static_argnames=_CHUNK_STATIC)

# A chunk's working memory grows with its windows and models (the paper's T = 100 windows of PT
# or PrefMMT: ~7 GiB per 4096 windows and model), so the chunk is halved until the compiled
# program needs at most this share of the devices' free memory.
RELABEL_MEMORY_SHARE = 0.5
_CHUNK_PLANS: dict = {}
_MAX_CHUNK_PLANS = 16


def free_memory_bytes(devices) -> Optional[int]:
    """The least free memory of `devices`: the accelerator allocator's limit less what is in use;
    on a CPU, the host's available memory; None where neither is known."""
    free = []
    for device in devices:
        stats = device.memory_stats() if hasattr(device, "memory_stats") else None
        if stats and "bytes_limit" in stats:
            free.append(int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0)))
        elif device.platform == "cpu" and hasattr(os, "sysconf"):
            try:
                free.append(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
            except (ValueError, OSError):
                return None
        else:
            return None
    return min(free) if free else None


def _program_bytes(compiled) -> Optional[int]:
    analysis = compiled.memory_analysis()
    if analysis is None:
        return None
    return int(analysis.temp_size_in_bytes) + int(analysis.output_size_in_bytes)


def planned_chunk(jitted, args, static: dict, chunk_size: int, devices,
                  budget: Optional[int] = None):
    """(chunk, compiled program) of the largest chunk <= `chunk_size`, halving, whose compiled
    program needs at most `budget` bytes (default: RELABEL_MEMORY_SHARE of the devices' free
    memory). `args` are the program's arguments before `chunk_size` (static ones included; the
    compiled program takes the others). A chunk of 1 is kept whatever it needs. Plans are kept
    per program, argument shapes and devices."""
    if budget is None:
        free = free_memory_bytes(devices)
        budget = None if free is None else int(RELABEL_MEMORY_SHARE * free)
    leaves, treedef = jax.tree_util.tree_flatten(args)
    signature = tuple((x.shape, str(x.dtype)) if hasattr(x, "shape") else x for x in leaves)
    key = (jitted, treedef, signature, tuple(sorted(static.items())), chunk_size,
           tuple(sorted(str(d) for d in devices)))     # `devices` may be a set (Array.devices())
    plan = _CHUNK_PLANS.get(key)
    if plan is not None and (budget is None or plan[2] is None or plan[2] <= budget):
        return plan[0], plan[1]
    chunk = max(1, int(chunk_size))
    while True:
        compiled = jitted.lower(*args, chunk_size=chunk, **static).compile()
        need = _program_bytes(compiled)
        if budget is None or need is None or need <= budget or chunk == 1:
            break
        chunk = max(1, chunk // 2)
    if len(_CHUNK_PLANS) >= _MAX_CHUNK_PLANS:
        _CHUNK_PLANS.pop(next(iter(_CHUNK_PLANS)))
    _CHUNK_PLANS[key] = (chunk, compiled, need)
    return chunk, compiled


@functools.partial(jax.jit, static_argnames=("apply_fn",) + _CHUNK_STATIC)
def _device_chunk_runs(apply_fn, params_stacked, observations, actions, positions, start, **static):
    """One chunk of windows relabelled by R models of one config at once: [R, chunk_size]."""
    def one(params):
        return _chunk_labels(jax.tree_util.Partial(apply_fn, params), observations, actions, positions,
                             start, **static)
    return jax.vmap(one)(params_stacked)


def _host_chunk(reward_fn, observations, actions, positions, start, chunk_size, seq_len, label_mode,
                use_diff):
    n = positions.shape[0]
    rows = np.arange(start, min(start + chunk_size, n))
    source, valid, timestep = _window_layout(np, positions[rows], rows, seq_len)
    mask = valid.astype(np.float32)
    obs = observations[source] * mask[..., None]
    act = actions[source] * mask[..., None]
    return _label(np, reward_fn, obs, act, timestep, mask, label_mode, use_diff)


def _relabel_inputs(qdata, seq_len, label_mode, dones, use_diff):
    """Validated (observations, actions, within-trajectory positions) of a relabel call."""
    if label_mode not in LABEL_MODES:
        raise PrefMMTInputError(f"unknown label_mode {label_mode!r}", field="label_mode",
                                expected=f"one of {LABEL_MODES}")
    if seq_len < 1 or (use_diff and seq_len < 2):
        raise PrefMMTInputError(f"seq_len {seq_len} too small", field="seq_len",
                                expected=">= 1 (>= 2 with use_diff)")
    observations = np.asarray(qdata["observations"], np.float32)
    actions = np.asarray(qdata["actions"], np.float32)
    n = observations.shape[0]
    if actions.shape[0] != n:
        raise PrefMMTInputError("observations and actions differ in length", field="actions",
                                expected=f"{n} rows, got {actions.shape[0]}")
    dones = compute_dones_float(qdata) if dones is None else np.asarray(dones)
    if dones.shape != (n,):
        raise PrefMMTInputError("dones have the wrong shape", field="dones", expected=f"({n},)")
    positions = trajectory_ids(dones)[1] if n else np.zeros(0, np.int64)
    return observations, actions, positions


def relabel(qdata: Mapping[str, np.ndarray], reward_fn, seq_len: int = 25, label_mode: str = "last",
            dones: Optional[np.ndarray] = None, chunk_size: int = 4096, use_diff: bool = False,
            progress: bool = False) -> np.ndarray:
    """New reward for every transition of a `qlearning_dataset` dict: float32 [N].

    reward_fn: see the module doc (or a RewardModel / PT wrapper, adapted by `as_reward_fn`).
    dones: PT's dones_float (computed from qdata when omitted). chunk_size: the most windows per
    call (memory ~ chunk_size * seq_len * activations of the model); on the device it is halved
    until the program fits `RELABEL_MEMORY_SHARE` of the free memory (`planned_chunk`).
    """
    observations, actions, positions = _relabel_inputs(qdata, seq_len, label_mode, dones, use_diff)
    n = observations.shape[0]
    if n == 0:
        return np.zeros(0, np.float32)
    reward_fn = as_reward_fn(reward_fn)
    if not getattr(reward_fn, "jittable", True):
        starts = progress_bar(range(0, n, chunk_size), progress=progress, desc="relabel", unit="chunk")
        out = [_host_chunk(reward_fn, observations, actions, positions, s, chunk_size, seq_len,
                           label_mode, use_diff) for s in starts]
        return np.concatenate(out).astype(np.float32)

    if not isinstance(reward_fn, jax.tree_util.Partial):
        reward_fn = jax.tree_util.Partial(reward_fn)  # a pytree: the function is static, params traced
    obs_d, act_d = jnp.asarray(observations), jnp.asarray(actions)
    pos_d = jnp.asarray(positions.astype(np.int32))
    args = (reward_fn, obs_d, act_d, pos_d, jnp.int32(0))
    chunk, program = planned_chunk(_device_chunk, args, dict(seq_len=seq_len, label_mode=label_mode,
                                                             use_diff=use_diff), chunk_size, obs_d.devices())
    starts = progress_bar(range(0, n, chunk), progress=progress, desc="relabel", unit="chunk")
    out = [program(reward_fn, obs_d, act_d, pos_d, jnp.int32(s)) for s in starts]
    return np.asarray(jnp.concatenate(out)[:n], np.float32)


def relabel_runs(qdata: Mapping[str, np.ndarray], models: Sequence, seq_len: int = 25, label_mode: str = "last",
                 dones: Optional[np.ndarray] = None, chunk_size: int = 4096, use_diff: bool = False,
                 mr: bool = False, mesh=None, progress: bool = False) -> np.ndarray:
    """`relabel` by R reward models of one config (seeds of a method) in one vmapped program: [R, N].

    The models are the run axis of `prefmmt_jax.parallel`: their params are stacked, padded to
    the mesh size and sharded over `mesh` (default every device); the dataset is replicated.
    `mr=True` is PT's MR path (each transition alone), as `relabel_transitions`."""
    from prefmmt_jax import parallel as par

    models = list(models)
    if not models:
        raise PrefMMTInputError("no reward models to relabel with", field="models", expected=">= 1 RewardModel")
    first = models[0]
    for i, m in enumerate(models):
        if not all(hasattr(m, a) for a in ("config", "params", "obs_dim", "act_dim")):
            raise PrefMMTInputError(f"model {i} is not a RewardModel", field="models",
                                    expected="RewardModel objects (load_reward_model)")
        if (m.config, m.obs_dim, m.act_dim) != (first.config, first.obs_dim, first.act_dim):
            raise PrefMMTInputError(f"model {i} differs in config or dims from model 0", field="models",
                                    expected="one config and obs/act dims for all models")
    if mr:
        seq_len, label_mode = 1, "last"
        dones = np.ones(len(qdata["observations"]), np.float32)
    observations, actions, positions = _relabel_inputs(qdata, seq_len, label_mode, dones, use_diff)
    n = observations.shape[0]
    if n == 0:
        return np.zeros((len(models), 0), np.float32)
    mesh = par.run_mesh() if mesh is None else mesh
    params = jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *[m.params for m in models])
    params, n_real = par.pad_runs(params, par.mesh_size(mesh))
    params = par.shard_runs(params, mesh)
    obs_d, act_d, pos_d = par.replicate((observations, actions, positions.astype(np.int32)), mesh)
    apply_fn = _reward_model_apply(first.config, int(first.obs_dim), int(first.act_dim))
    static = dict(seq_len=seq_len, label_mode=label_mode, use_diff=use_diff)
    chunk, program = planned_chunk(_device_chunk_runs, (apply_fn, params, obs_d, act_d, pos_d, jnp.int32(0)),
                                   static, chunk_size, list(mesh.devices.flat))
    starts = progress_bar(range(0, n, chunk), progress=progress, desc=f"relabel x{n_real}", unit="chunk")
    out = [program(params, obs_d, act_d, pos_d, jnp.int32(s)) for s in starts]
    return np.asarray(par.unpad(jnp.concatenate(out, axis=1), n_real)[:, :n], np.float32)


def relabel_transitions(qdata: Mapping[str, np.ndarray], reward_fn, chunk_size: int = 4096,
                        progress: bool = False) -> np.ndarray:
    """PT's MR path: each transition alone (a length-1 window, timestep 1, mask 1)."""
    return relabel(qdata, as_reward_fn(reward_fn, mr=True), seq_len=1, label_mode="last",
                   dones=np.ones(len(qdata["observations"]), np.float32), chunk_size=chunk_size,
                   progress=progress)


# ---------------------------------------------------------------- normalisation

def task_domain(task: str) -> str:
    """'antmaze', 'locomotion' (halfcheetah/walker2d/hopper), 'metaworld' or 'other' (PT's name tests)."""
    name = task.lower()
    if "antmaze" in name:
        return "antmaze"
    if any(loco in name for loco in LOCOMOTION_NAMES):
        return "locomotion"
    if name.startswith(("metaworld", "mw_", "mw-")) or any(t in name for t in METAWORLD_TASKS):
        return "metaworld"
    return "other"


def task_horizon(task: str, pt_release: bool = False) -> int:
    """H = the env's max_episode_steps: 1000 locomotion and antmaze medium/large, 700 antmaze-umaze,
    500 MetaWorld. `pt_release=True` gives the PrefMMT release's 1000 for every env."""
    if pt_release:
        return PT_RELEASE_HORIZON
    domain = task_domain(task)
    if domain == "antmaze":
        return 700 if "umaze" in task.lower() else 1000
    if domain == "locomotion":
        return 1000
    if domain == "metaworld":
        return 500
    raise PrefMMTInputError(f"no known episode horizon for task {task!r}", field="horizon",
                            expected="an explicit horizon for tasks outside locomotion/antmaze/MetaWorld")


def _check_domain(domain):
    if domain not in DOMAINS:
        raise PrefMMTInputError(f"unknown domain {domain!r}", field="domain", expected=f"one of {DOMAINS}")


def trajectory_returns(rewards: np.ndarray, dones: np.ndarray):
    """(per-transition trajectory id, returns [n_traj] float64, lengths [n_traj])."""
    ids = trajectory_ids(np.asarray(dones))[0]
    returns = np.bincount(ids, weights=np.asarray(rewards, np.float64))
    lengths = np.bincount(ids)
    return ids, returns, lengths


def _return_range(returns):
    spread = float(returns.max() - returns.min())
    if not spread > 0:
        raise PrefMMTInputError("all trajectory returns are equal: cannot normalise", field="rewards",
                                expected="max_return > min_return over trajectories")
    return spread


def normalize_rewards(rewards: np.ndarray, dones: np.ndarray, domain: str, horizon: int) -> np.ndarray:
    """PT's normalisation after relabelling (`pt_contract.md` §5.1), float32 [N]:
      antmaze:    (r - min_ret / len(own trajectory)) / (max_ret - min_ret) * H - 1
      locomotion: r / (max_ret - min_ret) * H + 0.5
      otherwise:  r / (max_ret - min_ret) * H
    Trajectories from `dones` (dones_float), returns of the relabelled rewards."""
    _check_domain(domain)
    r = np.asarray(rewards, np.float64)
    ids, returns, lengths = trajectory_returns(r, dones)
    spread = _return_range(returns)
    if domain == "antmaze":
        return ((r - returns.min() / lengths[ids]) / spread * horizon - 1.0).astype(np.float32)
    out = r / spread * horizon
    if domain == "locomotion":
        out = out + 0.5
    return out.astype(np.float32)


def normalize_task_rewards(rewards: np.ndarray, dones: np.ndarray, domain: str) -> np.ndarray:
    """IQL's branch without a reward model (`pt_contract.md` §5.2): antmaze r - 1; locomotion
    r / (max_ret - min_ret) * 1000; others unchanged."""
    _check_domain(domain)
    r = np.asarray(rewards, np.float64)
    if domain == "antmaze":
        return (r - 1.0).astype(np.float32)
    if domain == "locomotion":
        _, returns, _ = trajectory_returns(r, dones)
        return (r / _return_range(returns) * 1000.0).astype(np.float32)
    return r.astype(np.float32)


def relabel_and_normalize(qdata: Mapping[str, np.ndarray], reward_model, task: str, *,
                          seq_len: int = 25, label_mode: str = "last", mr: bool = False,
                          horizon: Optional[int] = None, domain: Optional[str] = None,
                          action_clip: Optional[float] = IQL_ACTION_CLIP, chunk_size: int = 4096,
                          progress: bool = False) -> np.ndarray:
    """PT's `make_env_and_dataset` reward path: relabel (windowed, or per transition for MR),
    then normalise with the task's domain and horizon. `reward_model=None` applies the
    no-reward-model branch to qdata['rewards'].

    Like PT, the model sees the IQL-clipped actions (+-(1 - 1e-5), clipped before relabelling in
    `D4RLDataset`); `action_clip=None` keeps them as given."""
    qdata, dones, domain = _normalize_inputs(qdata, task, action_clip, domain)
    if reward_model is None:
        return normalize_task_rewards(qdata["rewards"], dones, domain)
    horizon = task_horizon(task) if horizon is None else int(horizon)
    if mr:
        rewards = relabel_transitions(qdata, reward_model, chunk_size=chunk_size, progress=progress)
    else:
        rewards = relabel(qdata, reward_model, seq_len=seq_len, label_mode=label_mode, dones=dones,
                          chunk_size=chunk_size, progress=progress)
    return normalize_rewards(rewards, dones, domain, horizon)


def _normalize_inputs(qdata, task, action_clip, domain):
    """PT's reward path inputs: (qdata with IQL-clipped actions, dones_float, domain)."""
    dones = compute_dones_float(qdata)
    if action_clip is not None:
        qdata = dict(qdata, actions=np.clip(np.asarray(qdata["actions"], np.float32), -action_clip, action_clip))
    return qdata, dones, (task_domain(task) if domain is None else domain)


def relabel_and_normalize_runs(qdata: Mapping[str, np.ndarray], models: Sequence, task: str, *,
                               seq_len: int = 25, label_mode: str = "last", mr: bool = False,
                               horizon: Optional[int] = None, domain: Optional[str] = None,
                               action_clip: Optional[float] = IQL_ACTION_CLIP, chunk_size: int = 4096,
                               mesh=None, progress: bool = False) -> np.ndarray:
    """`relabel_and_normalize` for R models of one config at once (`relabel_runs`): [R, N]."""
    qdata, dones, domain = _normalize_inputs(qdata, task, action_clip, domain)
    horizon = task_horizon(task) if horizon is None else int(horizon)
    rewards = relabel_runs(qdata, models, seq_len=seq_len, label_mode=label_mode, dones=dones,
                           chunk_size=chunk_size, mr=mr, mesh=mesh, progress=progress)
    return np.stack([normalize_rewards(r, dones, domain, horizon) for r in rewards])
