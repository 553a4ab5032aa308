"""``python -m prefmmt_jax.generate.cli --preset tiny|full [--tasks ...] [--out DIR]``.

Builds the datasets, references and labels of the given tasks (default: the 8 non-AntMaze Table 1
tasks) into ``<out>/<preset>/`` (``out`` defaults to ``$PREFMMT_DATA`` or ``~/.cache/prefmmt_jax``).
Resumable: finished pieces (listed in ``manifest.json`` with their recipe hash) are skipped.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

from prefmmt_jax.generate.presets import PRESETS


def parse_args(argv=None):
    from prefmmt_jax.generate.api import TABLE1_TASKS
    from prefmmt_jax.generate.locomotion import MJX_IMPLS

    p = argparse.ArgumentParser(prog="prefmmt-datasets", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(PRESETS), default="tiny")
    p.add_argument("--tasks", nargs="+", default=list(TABLE1_TASKS),
                   help="Table 1 task names (hopper-medium-replay, sweep-into, ...), hopper/walker2d, or antmaze-*")
    p.add_argument("--out", default=None, help="cache dir (default $PREFMMT_DATA or ~/.cache/prefmmt_jax)")
    p.add_argument("--mjx-impl", choices=MJX_IMPLS, default="jax",
                   help="MJX backend of the hopper / walker2d data (warp: needs warp-lang; faster on a GPU)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--no-compile-cache", action="store_true",
                   help="do not use a persistent jax compilation cache under <out>/jax_cache")
    return p.parse_args(argv)


def _data_hash(entry) -> str:
    """The content hash a Table 1 record of this task will carry (dataset arrays + both teachers)."""
    from prefmmt_jax.data.content_hash import task_data_digest
    from prefmmt_jax.data.d4rl import load_d4rl_hdf5
    from prefmmt_jax.data.labels import load_labels
    teachers = {t: load_labels(v["npz"]) for t, v in sorted(entry["labels"].items()) if isinstance(v, dict)}
    return task_data_digest(load_d4rl_hdf5(entry["hdf5"]), teachers)


def main(argv=None) -> int:
    args = parse_args(argv)
    from prefmmt_jax.generate.api import build
    from prefmmt_jax.paths import data_cache_dir

    out = args.out or os.fspath(data_cache_dir())
    if not args.no_compile_cache:
        import jax
        # MJX functions take 20-60 s to compile on CPU; a persistent cache makes reruns start fast.
        jax.config.update("jax_compilation_cache_dir", os.path.join(out, "jax_cache"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    start = time.time()
    results = build(args.preset, args.tasks, out, progress=not args.no_progress, mjx_impl=args.mjx_impl)
    summary = {"preset": args.preset, "out": os.path.join(out, args.preset), "seconds": round(time.time() - start, 1),
               "tasks": {k: {"hdf5": v.get("hdf5"), "labels": {t: v["labels"][t]["pt_dir"]
                                                              for t in ("synthetic", "scripted")}
                             if "labels" in v else None,
                             "data_hash": _data_hash(v) if "labels" in v else None} for k, v in results.items()}}
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
