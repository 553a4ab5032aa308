"""Environments: pure-functional MJX envs (hopper, walker2d, antmaze), MetaWorld, evaluation.

Heavy modules (MJX, MetaWorld) import lazily so ``import prefmmt_jax.envs`` stays cheap.
"""
from prefmmt_jax.envs.base import Env, EnvState, MjxEnv, MjxSolverConfig, Wrapper
from prefmmt_jax.envs.wrappers import AutoReset, EpisodeLimit, VmapWrapper, wrap_env

__all__ = ["Env", "EnvState", "MjxEnv", "MjxSolverConfig", "Wrapper", "AutoReset", "EpisodeLimit",
           "VmapWrapper", "wrap_env", "make_env", "list_tasks", "register"]


def __getattr__(name):
    if name in ("make_env", "list_tasks", "register"):
        from prefmmt_jax.envs import registry
        return getattr(registry, name)
    raise AttributeError(f"module 'prefmmt_jax.envs' has no attribute {name!r}")
