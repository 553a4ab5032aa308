"""Pure-functional environment API (Brax-style, our own thin layer).

Contract every environment follows (hopper, walker2d, antmaze, ...):

* ``env.reset(key) -> EnvState`` and ``env.step(state, action) -> EnvState`` are pure functions of
  their inputs: jit-able and vmap-able, no Python side effects.
* ``EnvState`` is a pytree:
  - ``pipeline_state``: the physics state (``mjx.Data`` for MJX envs);
  - ``obs`` [obs_dim], ``reward`` [] float32, ``done`` [] float32 (1.0 = true termination, e.g. a
    fall), ``truncated`` [] float32 (1.0 = the episode limit was hit; set by ``EpisodeLimit``);
  - ``metrics``: dict of scalar float32 arrays (reward terms, x position, ...);
  - ``info``: dict of arrays. Every env keeps ``info["steps"]`` (int32, steps taken in this episode,
    0 after reset) and ``info["rng"]`` (a PRNG key carried for ``AutoReset``). ``reset(key)`` must
    split ``key`` and carry a part it did not use, never ``key`` itself.
* Properties ``observation_size``, ``action_size`` and ``episode_length`` (the task's time limit).
* Actions live in [-1, 1] (D4RL's ``NormalizedBoxEnv`` convention); envs clip them.

``MjxEnv`` implements the MJX plumbing once (model loading, solver settings, a frame-skip loop kept
in ``lax.fori_loop`` because unrolled substeps compiled 3x slower) so a task only writes its
observation, reward and termination.
"""
from __future__ import annotations

import abc
import dataclasses
from typing import Any, Dict, Optional, Tuple

import jax
import jax.numpy as jnp
import mujoco
from flax import struct

from prefmmt_jax.envs.mjx_import import IMPORT_MESSAGES, mjx, warp_available
from prefmmt_jax.errors import PrefMMTInputError


@struct.dataclass
class EnvState:
    """One environment's state; batched envs carry a leading batch axis on every leaf."""

    pipeline_state: Any
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    truncated: jax.Array
    metrics: Dict[str, jax.Array] = struct.field(default_factory=dict)
    info: Dict[str, Any] = struct.field(default_factory=dict)


class Env(abc.ABC):
    """Interface of a pure-functional environment."""

    @abc.abstractmethod
    def reset(self, key: jax.Array) -> EnvState:
        """A fresh episode from ``key``."""

    @abc.abstractmethod
    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """Advance one control step."""

    @property
    @abc.abstractmethod
    def observation_size(self) -> int:
        ...

    @property
    @abc.abstractmethod
    def action_size(self) -> int:
        ...

    @property
    def episode_length(self) -> int:
        """The task's time limit in control steps (what ``EpisodeLimit`` uses by default)."""
        return 1000

    @property
    def unwrapped(self) -> "Env":
        return self


class Wrapper(Env):
    """Delegates everything to the wrapped env; subclasses override what they change."""

    def __init__(self, env: Env):
        self.env = env

    def reset(self, key: jax.Array) -> EnvState:
        return self.env.reset(key)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        return self.env.step(state, action)

    @property
    def observation_size(self) -> int:
        return self.env.observation_size

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def episode_length(self) -> int:
        return self.env.episode_length

    @property
    def unwrapped(self) -> Env:
        return self.env.unwrapped

    def __getattr__(self, name):
        # Only reached for attributes the wrapper lacks (e.g. `sys`, `config`, task helpers).
        if name == "env":
            raise AttributeError(name)
        return getattr(self.env, name)


# --------------------------------------------------------------------------------------------
# MJX plumbing shared by the locomotion and AntMaze envs
# --------------------------------------------------------------------------------------------

_SOLVERS = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}
_INTEGRATORS = {
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "rk4": mujoco.mjtIntegrator.mjINT_RK4,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
}
_DISABLE_BITS = {name[len("mjDSBL_"):].lower(): getattr(mujoco.mjtDisableBit, name)
                 for name in dir(mujoco.mjtDisableBit)
                 if name.startswith("mjDSBL_") and name != "mjNDISABLE"}


@dataclasses.dataclass(frozen=True)
class MjxSolverConfig:
    """MJX solver settings (static: they change the compiled program).

    ``None`` keeps what the XML says (MuJoCo defaults: Newton, 100 iterations, 50 line-search
    iterations). The one default we change is ``ls_iterations=8``: MJX runs its line search as a
    fixed-length scan, and under ``vmap`` every one of the 50 steps is computed even though the
    search converges in a few (MuJoCo's C solver stops there). At 8, trajectories equal the XML's
    50 bit for bit on hopper and AntMaze samples and to float32 round-off on walker2d (tested for
    hopper; ``experiments/bench_line_search.py`` checks any env), and a step is about 2x cheaper
    on the CPU.
    ``contacts="floor_only"`` keeps only robot-floor contact pairs (drops self
    collisions) -- a cheaper-physics option for benchmarks, not the default.
    ``impl`` is MJX's backend ("jax"; "warp" needs the ``warp-lang`` package). The Warp backend
    keeps one contact buffer shared by every lane, so ``warp_lanes`` must be at least the vmapped
    batch: the buffer then holds ``warp_lanes`` x the contacts one lane can have in the JAX backend
    (a smaller buffer would silently drop contacts and change the physics). Warp's line search
    stops early in each lane, so pass ``ls_iterations=None`` there: the XML's 50 cost nothing, and
    at 8 MJWarp reports lanes that reached the limit.
    """

    solver: Optional[str] = None            # "newton" | "cg"
    iterations: Optional[int] = None
    ls_iterations: Optional[int] = 8         # None: the XML's (MuJoCo default 50)
    integrator: Optional[str] = None        # "euler" | "rk4" | "implicitfast"
    disableflags: Tuple[str, ...] = ()      # e.g. ("warmstart", "eulerdamp")
    contacts: str = "all"                   # "all" | "floor_only"
    impl: str = "jax"
    warp_lanes: int = 1                     # Warp only: lanes the shared contact buffer is sized for

    def apply(self, model: mujoco.MjModel, floor_geom: Optional[str] = "floor") -> mujoco.MjModel:
        """Write these settings into a CPU ``MjModel`` (in place) and return it."""
        if self.solver is not None:
            if self.solver not in _SOLVERS:
                raise PrefMMTInputError(f"unknown solver {self.solver!r}", field="solver",
                                        expected=f"one of {sorted(_SOLVERS)}")
            model.opt.solver = _SOLVERS[self.solver]
        if self.integrator is not None:
            if self.integrator not in _INTEGRATORS:
                raise PrefMMTInputError(f"unknown integrator {self.integrator!r}", field="integrator",
                                        expected=f"one of {sorted(_INTEGRATORS)}")
            model.opt.integrator = _INTEGRATORS[self.integrator]
        if self.iterations is not None:
            model.opt.iterations = int(self.iterations)
        if self.ls_iterations is not None:
            model.opt.ls_iterations = int(self.ls_iterations)
        for flag in self.disableflags:
            if flag.lower() not in _DISABLE_BITS:
                raise PrefMMTInputError(f"unknown disable flag {flag!r}", field="disableflags",
                                        expected=f"names from {sorted(_DISABLE_BITS)}")
            model.opt.disableflags |= int(_DISABLE_BITS[flag.lower()])
        if self.contacts == "floor_only":
            if floor_geom is None:
                raise PrefMMTInputError("this env has no floor geom to keep", field="contacts",
                                        expected="'all'")
            floor_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, floor_geom)
            if floor_id < 0:
                raise PrefMMTInputError(f"no geom named {floor_geom!r}", field="contacts")
            # (contype_a & conaffinity_b) | (contype_b & conaffinity_a): robot geoms type 1 /
            # affinity 0 and the floor type 0 / affinity 1 collide only with the floor.
            for g in range(model.ngeom):
                if g == floor_id:
                    model.geom_contype[g], model.geom_conaffinity[g] = 0, 1
                elif model.geom_contype[g] or model.geom_conaffinity[g]:
                    model.geom_contype[g], model.geom_conaffinity[g] = 1, 0
        elif self.contacts != "all":
            raise PrefMMTInputError(f"unknown contacts option {self.contacts!r}", field="contacts",
                                    expected="'all' or 'floor_only'")
        if self.impl not in ("jax", "warp"):
            raise PrefMMTInputError(f"unknown MJX impl {self.impl!r}", field="impl",
                                    expected="'jax' or 'warp'")
        if not (isinstance(self.warp_lanes, int) and self.warp_lanes >= 1):
            raise PrefMMTInputError(f"warp_lanes must be a positive int, got {self.warp_lanes!r}",
                                    field="warp_lanes", expected="the vmapped batch size (>= 1)")
        if self.impl == "warp" and not warp_available():
            raise PrefMMTInputError(f"MJX's Warp backend is not available ({IMPORT_MESSAGES or 'no warp'})",
                                    field="impl", expected='pip install "prefmmt_jax[warp]" on an NVIDIA GPU')
        return model


class MjxEnv(Env):
    """An MJX env: loads an MJCF, applies solver settings, steps ``n_frames`` substeps per action.

    Subclasses implement ``reset`` / ``step`` with the helpers ``pipeline_init`` and
    ``pipeline_step`` and must keep ``info["steps"]`` / ``info["rng"]`` (``new_info`` /
    ``next_info`` do it).
    """

    def __init__(self, mj_model: mujoco.MjModel, n_frames: int, solver: MjxSolverConfig = MjxSolverConfig(),
                 floor_geom: Optional[str] = "floor"):
        if n_frames < 1:
            raise PrefMMTInputError(f"n_frames must be >= 1, got {n_frames}", field="n_frames")
        self.mj_model = solver.apply(mj_model, floor_geom=floor_geom)
        self.solver = solver
        self.n_frames = int(n_frames)
        self.sys = mjx.put_model(self.mj_model, impl=solver.impl)
        if solver.impl == "warp":
            self._warp_naconmax = contact_slots_per_lane(self.mj_model) * solver.warp_lanes
        # Cast once: MJX computes in float32 unless jax_enable_x64 is on.
        self._init_qpos = jnp.asarray(self.mj_model.qpos0, dtype=jnp.float32)

    @property
    def dt(self) -> float:
        """Control period = substeps x physics timestep."""
        return float(self.mj_model.opt.timestep) * self.n_frames

    @property
    def init_qpos(self) -> jax.Array:
        return self._init_qpos

    @property
    def nq(self) -> int:
        return int(self.mj_model.nq)

    @property
    def nv(self) -> int:
        return int(self.mj_model.nv)

    @property
    def action_size(self) -> int:
        return int(self.mj_model.nu)

    def pipeline_init(self, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
        """Physics state at (qpos, qvel), with derived quantities computed by ``mjx.forward``."""
        if self.solver.impl == "warp":  # sized from the host model, with the shared contact buffer
            data = mjx.make_data(self.mj_model, impl="warp", naconmax=self._warp_naconmax)
        else:
            data = mjx.make_data(self.sys)
        data = data.replace(qpos=qpos, qvel=qvel, ctrl=jnp.zeros(self.sys.nu, dtype=qpos.dtype))
        return mjx.forward(self.sys, data)

    def pipeline_step(self, data: mjx.Data, ctrl: jax.Array) -> mjx.Data:
        """``n_frames`` physics steps with ``ctrl`` held (a loop primitive: compiles once)."""
        data = data.replace(ctrl=ctrl)
        return jax.lax.fori_loop(0, self.n_frames, lambda _, d: mjx.step(self.sys, d), data)

    @staticmethod
    def new_info(key: jax.Array) -> Dict[str, Any]:
        return {"steps": jnp.zeros((), jnp.int32), "rng": key}

    @staticmethod
    def next_info(info: Dict[str, Any]) -> Dict[str, Any]:
        return {**info, "steps": info["steps"] + 1}


def contact_slots_per_lane(mj_model: mujoco.MjModel) -> int:
    """Contact slots the JAX backend allocates for one lane: one per contact its collision pairs can
    make, so no pose of that lane has more. Sizes the Warp backend's shared contact buffer."""
    data = mjx.make_data(mjx.put_model(mj_model))
    return max(1, getattr(data, "_impl", data).contact.dist.shape[0])


def as_float(x) -> jax.Array:
    return jnp.asarray(x, dtype=jnp.float32)


def load_mj_model(xml_path: str) -> mujoco.MjModel:
    try:
        return mujoco.MjModel.from_xml_path(str(xml_path))
    except Exception as err:  # mujoco raises ValueError with the parser message
        raise PrefMMTInputError(f"cannot load MJCF: {err}", file=str(xml_path)) from err


def unbatched_keys(key: jax.Array, n: int) -> jax.Array:
    """``n`` independent keys from one (works for raw uint32 and typed keys)."""
    return jax.random.split(key, n)


__all__ = ["EnvState", "Env", "Wrapper", "MjxEnv", "MjxSolverConfig", "as_float", "contact_slots_per_lane",
           "load_mj_model", "unbatched_keys"]
