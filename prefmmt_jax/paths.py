"""Where generated data lives: ``$PREFMMT_DATA`` or ``~/.cache/prefmmt_jax``, one root per preset."""
from __future__ import annotations

import os
import pathlib


def data_cache_dir() -> pathlib.Path:
    env = os.environ.get("PREFMMT_DATA")
    return pathlib.Path(env) if env else pathlib.Path.home() / ".cache" / "prefmmt_jax"


def preset_root(cache_dir, preset: str) -> str:
    """``<cache_dir>/<preset>``, the cache dir defaulting to `data_cache_dir()`."""
    return os.path.join(os.fspath(cache_dir if cache_dir is not None else data_cache_dir()), preset)
