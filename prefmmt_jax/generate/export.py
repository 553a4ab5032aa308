"""Our generated datasets as Minari datasets (``prefmmt-datasets --minari_dir DIR``)."""
from __future__ import annotations

import os
import re
from typing import Mapping

from prefmmt_jax.data.d4rl import load_d4rl_hdf5
from prefmmt_jax.data.minari import write_minari
from prefmmt_jax.envs.reference_scores import reference_family, reference_returns


def minari_id(env_id: str, preset: str) -> str:
    """``prefmmt/<preset>/<env id>``, with ``-v0`` when the id has no version (MetaWorld)."""
    name = env_id if re.search(r"-v\d+$", env_id) else f"{env_id}-v0"
    return f"prefmmt/{preset}/{name}"


def reference_scores(entry: Mapping) -> tuple[float | None, float | None, str]:
    """(random, expert) returns of a built task and where they come from: our MJX measurements
    for locomotion, 0 / 1 for AntMaze (the return is the success), none for MetaWorld (scored by
    success rate)."""
    task = entry["task"]
    if entry.get("domain") == "metaworld":
        return None, None, "none (MetaWorld is scored by success rate)"
    if reference_family(task) == "antmaze":
        return 0.0, 1.0, "antmaze success (0 / 1)"
    if entry.get("references"):
        low, high = reference_returns(task, "ours", entry["references"])
        return low, high, f"random / expert returns measured in our MJX envs ({entry['references']})"
    return None, None, "none measured"


def export_minari(entry: Mapping, preset: str, root: str | os.PathLike) -> str:
    """Write one built dataset (an entry of ``generate.api.build``) under ``root``; return its id."""
    dataset_id = minari_id(entry["env_id"], preset)
    low, high, source = reference_scores(entry)
    write_minari(root, dataset_id, load_d4rl_hdf5(entry["hdf5"]), ref_min_score=low, ref_max_score=high,
                 description=f"prefmmt_jax generated dataset {entry['env_id']} (preset {preset}); "
                             f"synthetic data; reference scores: {source}")
    return dataset_id
