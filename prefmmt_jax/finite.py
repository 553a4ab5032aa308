"""Finite numbers only: hyper-parameters checked before a run, losses / parameters / scores after.

A NaN learning rate or a run whose loss became NaN must never end as a saved model or a table
cell. `check_hparam` rejects a non-finite or out-of-range setting up front; `DivergenceError`
(a `PrefMMTInputError`, so the CLIs print it as one line) stops a run whose numbers stopped being
finite, naming what diverged and where.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from prefmmt_jax.errors import PrefMMTInputError


class DivergenceError(PrefMMTInputError):
    """A run's loss, parameters or score became NaN / inf: nothing of it is saved or recorded."""


def _concrete(value: Any) -> np.ndarray | None:
    """`value` as a float array, or None while it is being traced (checked on concrete calls)."""
    try:
        return np.asarray(value, dtype=np.float64)
    except Exception:  # a jax tracer (inside jit / vmap) has no concrete value
        return None


def check_hparam(name: str, value: Any, *, minimum: float = 0.0, allow_equal: bool = False,
                 maximum: float | None = None, file: str | None = None) -> Any:
    """Every entry of `value` (a scalar or a sweep array) finite and > `minimum` (>= with
    `allow_equal`), and <= `maximum` when given. Returns `value` unchanged."""
    arr = _concrete(value)
    if arr is None:
        return value
    low_ok = arr >= minimum if allow_equal else arr > minimum
    ok = np.isfinite(arr) & low_ok & (arr <= maximum if maximum is not None else True)
    if not np.all(ok):
        bad = arr.reshape(-1)[int(np.flatnonzero(~np.asarray(ok).reshape(-1))[0])]
        bound = (">= " if allow_equal else "> ") + f"{minimum:g}"
        if maximum is not None:
            bound += f" and <= {maximum:g}"
        raise PrefMMTInputError(f"{name} {bad!r}", file=file, field=name, expected=f"a finite number {bound}")
    return value


def nonfinite_leaves(tree: Any, paths: Sequence[str] | None = None) -> list[str]:
    """Names of the floating leaves of `tree` holding a NaN / inf (host check, after device_get)."""
    import jax

    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    bad = []
    for index, (path, leaf) in enumerate(flat):
        arr = np.asarray(jax.device_get(leaf))
        if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
            bad.append(paths[index] if paths is not None else jax.tree_util.keystr(path))
    return bad


def require_finite_tree(tree: Any, what: str, *, file: str | None = None,
                        paths: Sequence[str] | None = None) -> None:
    """Raise DivergenceError when a leaf of `tree` (parameters about to be saved) is not finite."""
    bad = nonfinite_leaves(tree, paths)
    if bad:
        raise DivergenceError(f"{what}: {len(bad)} arrays hold NaN/inf (first {bad[0]}); refusing to save "
                              "a diverged model", file=file, field=bad[0], expected="finite parameters")


def is_finite_number(value: Any) -> bool:
    try:
        return math.isfinite(float(value))
    except (TypeError, ValueError):
        return False


def check_finite_metrics(metrics: Any, what: str, step: int, n_runs: int | None = None) -> None:
    """Raise DivergenceError when a training metric (a loss, a mean Q) is NaN / inf after `step`
    updates. `metrics`: dict of scalars, or of [R] arrays with one entry per run (the first `n_runs`
    are real; the rest pad a device mesh)."""
    import jax

    bad_keys, bad_runs = [], set()
    for key, value in sorted(dict(jax.device_get(metrics or {})).items()):
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
        if n_runs is not None:
            arr = arr[:n_runs]
        broken = ~np.isfinite(arr)
        if broken.any():
            bad_keys.append(key)
            if arr.size > 1:
                bad_runs.update(int(r) for r in np.flatnonzero(broken))
    if bad_keys:
        runs = f" in runs {sorted(bad_runs)}" if bad_runs else ""
        raise DivergenceError(f"{what} diverged by update {step}: {', '.join(bad_keys)} became NaN/inf{runs}; "
                              "no result of it is recorded", field=bad_keys[0], expected="finite losses")


def check_finite_scores(scores: Any, what: str, step: int) -> None:
    """Raise DivergenceError when an evaluation score (one, or one per run) is NaN / inf."""
    arr = np.asarray(scores, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(arr)):
        runs = np.flatnonzero(~np.isfinite(arr)).tolist()
        raise DivergenceError(f"{what}: the evaluation at update {step} scored {arr[runs[0]]}"
                              + (f" in runs {runs}" if arr.size > 1 else "") + "; no result of it is recorded",
                              field="score", expected="finite scores")
