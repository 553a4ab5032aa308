"""How well a reward model predicts a teacher's preferences: the paper's Fig. 3 metrics.

Classes, named as in the paper's Fig. 3: ``1`` = the first segment is preferred, ``0`` = the second,
``-1`` = indecision. (These are the figure's names. The label files use PT's raw codes, where 0 means
the first segment; here a class is read from the target row: [1,0] -> 1, [0,1] -> 0, [0.5,0.5] -> -1.)

A model's predicted preference is the Bradley-Terry probability P = P(σ1 ≻ σ2) =
sigmoid(score_1 − score_2), the scores reduced from ``aux["score_terms"]`` as in training. Its
predicted class is 1 when P > 0.5 + δ, 0 when P < 0.5 − δ and -1 (indecision) otherwise, with the
indecision band δ = ``INDECISION_BAND`` (0.1: P in [0.4, 0.6] is "can't tell") unless given.

Metrics (``preference_metrics``):
- ``confusion``: 3x3 counts, rows = teacher class, columns = predicted class, both in ``CLASSES``
  order (1, 0, -1); the paper's figure puts the human labels on the y-axis, so rows = teacher;
- ``accuracy``: the confusion matrix's trace / n (three classes; indecision must match indecision);
- ``decisive_accuracy``: on the pairs the teacher decided, the share where the model's higher score
  is the teacher's choice (no band; equal scores count as segment 1): the training loop's
  ``eval_acc`` (``training.losses.bt_accuracy``) on the same pairs;
- ``cor``: Pearson correlation between the teacher's and the predicted labels, each coded as the
  probability that segment 1 is preferred (1 -> 1, -1 -> 0.5, 0 -> 0). The paper's codes are names,
  not numbers: as numbers they would put indecision beyond "second preferred". NaN (JSON null) when
  either side is constant, e.g. all ties, where a correlation does not exist;
- ``cor_probability``: the same correlation with the model's P itself instead of its class.
"""
from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np

from prefmmt_jax.errors import PrefMMTInputError

CLASSES = (1, 0, -1)                     # first preferred, second preferred, indecision
CLASS_NAMES = {1: "first", 0: "second", -1: "indecision"}
CLASS_VALUE = {1: 1.0, 0: 0.0, -1: 0.5}  # P(segment 1 preferred) of each class
INDECISION_BAND = 0.1
_TIE_TOLERANCE = 1e-6                    # as training.losses: a target row is a tie below this gap


def teacher_classes(targets) -> np.ndarray:
    """Target rows [N,2] (P(seg1), P(seg2)) -> classes int8 [N] in {1, 0, -1}."""
    targets = np.asarray(targets, np.float64)
    if targets.ndim != 2 or targets.shape[1] != 2:
        raise PrefMMTInputError(f"labels have shape {targets.shape}", field="labels", expected="[N, 2]")
    gap = targets[:, 0] - targets[:, 1]
    return np.where(np.abs(gap) < _TIE_TOLERANCE, -1, np.where(gap > 0, 1, 0)).astype(np.int8)


def preference_probability(score_1, score_2) -> np.ndarray:
    """P(σ1 ≻ σ2) = sigmoid(score_1 - score_2), float64, stable for any score gap."""
    gap = np.asarray(score_1, np.float64) - np.asarray(score_2, np.float64)
    return np.exp(-np.logaddexp(0.0, -gap))


def predicted_classes(probability, band: float = INDECISION_BAND) -> np.ndarray:
    """P(σ1 ≻ σ2) [N] -> classes int8 [N]: 1 above 0.5 + band, 0 below 0.5 - band, else -1."""
    if not 0.0 <= band < 0.5:
        raise PrefMMTInputError(f"indecision band {band}", field="indecision_band", expected="in [0, 0.5)")
    p = np.asarray(probability, np.float64)
    return np.where(p > 0.5 + band, 1, np.where(p < 0.5 - band, 0, -1)).astype(np.int8)


def confusion_matrix(teacher, predicted) -> np.ndarray:
    """int64 [3,3]: rows = teacher class, columns = predicted class, in CLASSES order."""
    teacher, predicted = np.asarray(teacher).reshape(-1), np.asarray(predicted).reshape(-1)
    if teacher.shape != predicted.shape:
        raise PrefMMTInputError(f"{teacher.shape[0]} teacher labels but {predicted.shape[0]} predictions",
                                field="labels", expected="one prediction per labelled pair")
    out = np.zeros((len(CLASSES), len(CLASSES)), np.int64)
    for i, t in enumerate(CLASSES):
        for j, p in enumerate(CLASSES):
            out[i, j] = int(np.sum((teacher == t) & (predicted == p)))
    return out


def pearson(x, y) -> float:
    """Pearson correlation of two equal-length vectors; NaN when either is constant (or n < 2)."""
    x, y = np.asarray(x, np.float64).reshape(-1), np.asarray(y, np.float64).reshape(-1)
    if x.shape != y.shape:
        raise PrefMMTInputError(f"lengths {x.shape[0]} and {y.shape[0]}", field="labels",
                                expected="equal lengths")
    if x.size < 2:
        return math.nan
    dx, dy = x - x.mean(), y - y.mean()
    denom = math.sqrt(float(np.sum(dx * dx)) * float(np.sum(dy * dy)))
    return float(np.sum(dx * dy) / denom) if denom > 0 else math.nan


def preference_metrics(targets, score_1, score_2, band: float = INDECISION_BAND) -> dict:
    """Fig. 3's numbers for one model against one teacher on the same pairs (see the module doc)."""
    from prefmmt_jax.training.losses import bt_accuracy

    teacher = teacher_classes(targets)
    score_1, score_2 = np.asarray(score_1, np.float64), np.asarray(score_2, np.float64)
    if score_1.shape != teacher.shape or score_2.shape != teacher.shape:
        raise PrefMMTInputError(f"{teacher.shape[0]} labels but scores of shape {score_1.shape} / {score_2.shape}",
                                field="scores", expected=f"[{teacher.shape[0]}] each")
    if not (np.all(np.isfinite(score_1)) and np.all(np.isfinite(score_2))):
        raise PrefMMTInputError("non-finite segment scores", field="scores", expected="finite scores")
    n = int(teacher.shape[0])
    if n == 0:
        raise PrefMMTInputError("no labelled pairs", field="labels", expected="at least one pair")
    prob = preference_probability(score_1, score_2)
    predicted = predicted_classes(prob, band)
    confusion = confusion_matrix(teacher, predicted)
    value = np.vectorize(CLASS_VALUE.get)
    decisive = bt_accuracy(score_1.astype(np.float32), score_2.astype(np.float32), np.asarray(targets, np.float32))
    n_decisive = int(decisive["n_decisive"])
    return {"n": n, "accuracy": float(np.trace(confusion)) / n,
            "decisive_accuracy": float(decisive["accuracy"]) if n_decisive else math.nan,
            "n_decisive": n_decisive,
            "cor": pearson(value(teacher), value(predicted)),
            "cor_probability": pearson(value(teacher), prob),
            "confusion": confusion.tolist(), "classes": list(CLASSES),
            "teacher_counts": [int(np.sum(teacher == c)) for c in CLASSES],
            "predicted_counts": [int(np.sum(predicted == c)) for c in CLASSES],
            "indecision_band": float(band)}


def summarize_seeds(per_seed: Sequence[Mapping]) -> dict:
    """Several seeds' metrics against one teacher -> mean / std (population, NaN-aware) of the scalar
    metrics, the summed confusion matrix and the seed count."""
    if not per_seed:
        raise PrefMMTInputError("no seeds to summarise", field="seeds", expected="at least one")
    out = {"n_seeds": len(per_seed), "n": int(per_seed[0]["n"]),
           "confusion": np.sum([np.asarray(m["confusion"]) for m in per_seed], axis=0).tolist(),
           "classes": list(CLASSES), "indecision_band": per_seed[0]["indecision_band"]}
    for key in ("accuracy", "decisive_accuracy", "cor", "cor_probability"):
        values = np.asarray([m[key] for m in per_seed], np.float64)
        finite = values[np.isfinite(values)]
        out[key] = float(finite.mean()) if finite.size else math.nan
        out[f"{key}_std"] = float(finite.std()) if finite.size else math.nan
    return out
