"""What the answers say: counts per annotator, agreement between annotators (Cohen's kappa on the
pairs both labelled) and with the simulated teachers (``generate/teachers.py``) on the same pairs.

Labels are PT's raw values: 0 (left / segment 1 preferred), 1 (right), -1 (equal). Skipped and
unanswered pairs take no part in any agreement figure.
"""
from __future__ import annotations

import itertools
from typing import Mapping, Optional, Sequence

import numpy as np

CATEGORIES = (0, 1, -1)


def cohen_kappa(a: Sequence[int], b: Sequence[int]) -> Optional[float]:
    """Cohen's kappa of two raters' labels over the same items; None when undefined (no items,
    or both raters always gave one and the same label, so chance agreement is 1)."""
    a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
    if a.shape != b.shape:
        raise ValueError(f"kappa needs equal lengths, got {a.shape} and {b.shape}")
    if a.size == 0:
        return None
    observed = float(np.mean(a == b))
    chance = float(sum(np.mean(a == c) * np.mean(b == c) for c in CATEGORIES))
    if chance >= 1.0:
        return None
    return (observed - chance) / (1.0 - chance)


def agreement(a: Sequence[int], b: Sequence[int]) -> dict:
    """n, exact agreement, agreement where both prefer a side, and kappa."""
    a, b = np.asarray(a, np.int64), np.asarray(b, np.int64)
    decided = (a != -1) & (b != -1)
    return {"n": int(a.size), "agree": float(np.mean(a == b)) if a.size else None,
            "n_decided": int(decided.sum()),
            "agree_decided": float(np.mean(a[decided] == b[decided])) if decided.any() else None,
            "kappa": cohen_kappa(a, b)}


def summarize(raw_by_annotator: Mapping[str, Mapping[int, int]], skipped_by_annotator: Mapping[str, int],
              revisions_by_annotator: Mapping[str, int], teachers: Mapping[str, Sequence[int]],
              exported: Mapping[int, int], n_pairs: int) -> dict:
    """``raw_by_annotator``: {annotator: {pair: raw label}} (skips left out); ``exported``: the
    labels written, {pair: raw}; ``teachers``: {name: raw label per pair}."""
    per_annotator = {}
    for who, labels in sorted(raw_by_annotator.items()):
        values = list(labels.values())
        per_annotator[who] = {"answered": len(values) + int(skipped_by_annotator.get(who, 0)),
                              "left": values.count(0), "right": values.count(1), "equal": values.count(-1),
                              "skip": int(skipped_by_annotator.get(who, 0)),
                              "changed": int(revisions_by_annotator.get(who, 0))}
    for who, skipped in skipped_by_annotator.items():
        if who not in per_annotator:
            per_annotator[who] = {"answered": int(skipped), "left": 0, "right": 0, "equal": 0,
                                  "skip": int(skipped), "changed": int(revisions_by_annotator.get(who, 0))}
    between = []
    for first, second in itertools.combinations(sorted(raw_by_annotator), 2):
        shared = sorted(set(raw_by_annotator[first]) & set(raw_by_annotator[second]))
        stats = agreement([raw_by_annotator[first][p] for p in shared], [raw_by_annotator[second][p] for p in shared])
        between.append({"annotators": [first, second], **stats})
    with_teachers = {}
    raters = dict(sorted(raw_by_annotator.items()))
    raters["exported"] = dict(exported)
    for who, labels in raters.items():
        pairs = sorted(labels)
        with_teachers[who] = {name: agreement([labels[p] for p in pairs], [int(raw[p]) for p in pairs])
                              for name, raw in sorted(teachers.items())}
    return {"n_pairs": int(n_pairs), "n_exported": len(exported), "annotators": per_annotator,
            "between_annotators": between, "with_teachers": with_teachers}


def _fmt(value) -> str:
    return "n/a" if value is None else f"{value:.2f}"


def format_summary(summary: Mapping) -> str:
    """The summary as a few lines of text (what ``prefmmt-label export`` prints)."""
    lines = [f"{summary['n_exported']} of {summary['n_pairs']} pairs exported"]
    for who, c in summary["annotators"].items():
        lines.append(f"  {who}: {c['answered']} answered (left {c['left']}, right {c['right']}, equal {c['equal']}, "
                     f"skip {c['skip']}; {c['changed']} changed)")
    for row in summary["between_annotators"]:
        a, b = row["annotators"]
        lines.append(f"  {a} vs {b}: {row['n']} shared pairs, agreement {_fmt(row['agree'])}, "
                     f"Cohen's kappa {_fmt(row['kappa'])}")
    for who, teachers in summary["with_teachers"].items():
        parts = [f"{name} {_fmt(s['agree'])} (kappa {_fmt(s['kappa'])}, n {s['n']})" for name, s in teachers.items()]
        lines.append(f"  {who} agrees with teachers: " + ", ".join(parts))
    return "\n".join(lines)
