"""Where generated data lives: ``$PREFMMT_DATA`` or ``~/.cache/prefmmt_jax``, one root per preset."""
from __future__ import annotations

import os
import pathlib

from prefmmt_jax.errors import PrefMMTInputError

DATA_ENV = "PREFMMT_DATA"


def data_cache_dir() -> pathlib.Path:
    """The cache root; ``$PREFMMT_DATA`` naming something that is not a folder is an error."""
    env = os.environ.get(DATA_ENV)
    if not env:
        return pathlib.Path.home() / ".cache" / "prefmmt_jax"
    path = pathlib.Path(env)
    if path.exists() and not path.is_dir():
        raise PrefMMTInputError(f"${DATA_ENV} names something that is not a folder", file=str(path),
                                field=DATA_ENV, expected="a writable folder (or a path that can be created)")
    return path


def preset_root(cache_dir, preset: str) -> str:
    """``<cache_dir>/<preset>``, the cache dir defaulting to `data_cache_dir()`."""
    return os.path.join(os.fspath(cache_dir if cache_dir is not None else data_cache_dir()), preset)
