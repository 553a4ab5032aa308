"""Preference labels for a dataset we made: one pool of query pairs, two teachers, two formats.

For a dataset file and a task id (``hopper-medium-replay-v2``, ``sweep-into``, ...):
  1. ``qlearning_dataset`` of the file gives the index space PT's labels point into;
  2. ``sample_query_pairs`` draws ``n_pairs`` (default 1000) segment pairs inside episodes;
  3. each teacher (``scripted``, ``synthetic``; see ``teachers.py``) labels the SAME pairs;
  4. per teacher: PT's folder ``<labels>/<teacher>/<task>/{indices_num<N>, indices_2_num<N>,
     label_human}`` (``write_pt_labels``) and our safe ``<labels>/<teacher>/<task>.npz``.

100 / 500 / 1000 queries are PT's "last K" of this one pool (``--num_query K`` /
``select_queries(labels, K)``), so the three sizes are nested and need one file.
"""
from __future__ import annotations

import os
from typing import Dict, Mapping

import numpy as np

from prefmmt_jax.data.d4rl import load_d4rl_hdf5, qlearning_dataset
from prefmmt_jax.data.labels import PreferenceLabels, save_labels, write_pt_labels
from prefmmt_jax.data.queries import sample_query_pairs
from prefmmt_jax.errors import PrefMMTInputError
from prefmmt_jax.generate.teachers import TEACHERS, label_pairs, teacher_metadata


def kept_rows(dataset: Mapping[str, np.ndarray]) -> np.ndarray:
    """Row numbers of the raw file that ``qlearning_dataset`` keeps (its N-1 loop, timeouts skipped)."""
    n_rows = int(np.asarray(dataset["rewards"]).shape[0])
    rows = np.arange(max(n_rows - 1, 0))
    if "timeouts" not in dataset:
        raise PrefMMTInputError("our datasets always carry timeouts", field="timeouts")
    return rows[~np.asarray(dataset["timeouts"], dtype=bool)[:len(rows)]]


def teacher_arrays(dataset: Mapping[str, np.ndarray], domain: str) -> Dict[str, np.ndarray]:
    """qlearning-aligned arrays the teachers read (same index space as the labels)."""
    rows = kept_rows(dataset)
    out = {"rewards": np.asarray(dataset["rewards"])[rows], "actions": np.asarray(dataset["actions"])[rows],
           "terminals": np.asarray(dataset["terminals"], dtype=bool)[rows]}
    if domain == "locomotion":
        out["x_position"] = np.asarray(dataset["infos/qpos"])[rows, 0]
    else:
        out["success"] = np.asarray(dataset["infos/success"])[rows]
    return out


def label_paths(labels_root: str, task_id: str) -> Dict[str, Dict[str, str]]:
    return {t: {"pt_dir": os.path.join(labels_root, t, task_id),
                "npz": os.path.join(labels_root, t, f"{task_id}.npz")} for t in TEACHERS}


def build_labels(dataset_path: str, task_id: str, domain: str, labels_root: str, n_pairs: int,
                 query_len: int, seed: int, extra_metadata: Mapping | None = None) -> Dict:
    """Writes both teachers' labels for ``dataset_path``; returns {teacher: {pt_dir, npz}} + stats."""
    data = load_d4rl_hdf5(dataset_path)
    qdata = qlearning_dataset(data)
    rng = np.random.default_rng(seed)
    idx1, idx2 = sample_query_pairs(qdata, n_pairs, query_len, rng)
    arrays = teacher_arrays(data, domain)
    if len(arrays["rewards"]) != len(qdata["rewards"]) or not np.array_equal(arrays["rewards"], qdata["rewards"]):
        raise PrefMMTInputError("teacher arrays are not aligned with qlearning_dataset", file=dataset_path,
                                field="timeouts")
    paths = label_paths(labels_root, task_id)
    stats = {}
    for i, teacher in enumerate(TEACHERS):
        targets = label_pairs(teacher, domain, arrays, idx1, idx2, query_len, seed=seed + 1000 + i)
        meta = {**teacher_metadata(teacher, domain, seed + 1000 + i), "task": task_id,
                "dataset": os.path.basename(dataset_path), "query_len": int(query_len),
                "pair_seed": int(seed), "index_space": "qlearning_dataset",
                "num_query_options": "PT last-K of this pool", **dict(extra_metadata or {})}
        labels = PreferenceLabels(idx1, idx2, targets, query_len, meta)
        write_pt_labels(paths[teacher]["pt_dir"], labels)
        save_labels(paths[teacher]["npz"], labels)
        raw = labels.raw
        stats[teacher] = {"n": int(len(raw)), "prefer_1": int(np.sum(raw == 0)),
                          "prefer_2": int(np.sum(raw == 1)), "ties": int(np.sum(raw == -1))}
    return {"paths": paths, "stats": stats}


def label_outputs(labels_root: str, task_id: str, n_pairs: int):
    """Every file ``build_labels`` writes (for the build manifest)."""
    out = []
    for p in label_paths(labels_root, task_id).values():
        out += [os.path.join(p["pt_dir"], f"indices_num{n_pairs}"),
                os.path.join(p["pt_dir"], f"indices_2_num{n_pairs}"),
                os.path.join(p["pt_dir"], "label_human"), p["npz"]]
    return out
