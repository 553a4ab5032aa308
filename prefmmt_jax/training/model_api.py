"""The few things training needs from the model registry (`prefmmt_jax.models`, see NOTES.md).

Kept in one place so the trainer, checkpoints and the PT wrapper agree on how a model config becomes
a module and a JSON dict, and so tests can swap in a tiny local registry.
"""
from __future__ import annotations

from typing import Any

from prefmmt_jax.errors import PrefMMTInputError


def _registry():
    try:
        from prefmmt_jax import models
    except ImportError as exc:  # pragma: no cover - only while the models package is missing
        raise PrefMMTInputError(f"the model registry prefmmt_jax.models is not importable: {exc}",
                                field="model", expected="prefmmt_jax.models with get_config/build_model")
    return models


def get_model_config(name: str, preset: str = "paper", **overrides) -> Any:
    return _registry().get_config(name, preset, **overrides)


def build_module(model_cfg: Any, obs_dim: int, act_dim: int):
    return _registry().build_model(model_cfg, obs_dim, act_dim)


def model_config_to_dict(model_cfg: Any) -> dict:
    return model_cfg.to_dict()


def model_config_from_dict(data: dict) -> Any:
    return _registry().config_from_dict(data)


def model_name(model_cfg: Any) -> str:
    return str(getattr(model_cfg, "name"))


def score_reduction(model_cfg: Any) -> str:
    return str(getattr(model_cfg, "score_reduction"))
