"""PT's scripted teacher: prefer the segment with the larger ground-truth return."""
from __future__ import annotations

import numpy as np

from prefmmt_jax.errors import PrefMMTInputError

TIE_RULES = {"segment1": 0, "half": 1}  # rule -> PT's label_type


def segment_returns(rewards: np.ndarray, starts: np.ndarray, query_len: int) -> np.ndarray:
    """Σ rewards[s : s + T] per start, float64, summed the way PT does (a [N,T] float64 array
    reduced over axis 1), so exact ties come out as in PT."""
    rewards = np.asarray(rewards).reshape(-1)
    starts = np.asarray(starts, dtype=np.int64).reshape(-1)
    if starts.size and (starts.min() < 0 or starts.max() + query_len > rewards.shape[0]):
        bad = int(starts[(starts < 0) | (starts + query_len > rewards.shape[0])][0])
        raise PrefMMTInputError(f"segment [{bad}, {bad + query_len}) is outside the rewards",
                                field="start index", expected=f"0 <= start <= {rewards.shape[0] - query_len}")
    window = starts[:, None] + np.arange(query_len)[None, :]
    return np.sum(rewards[window].astype(np.float64), axis=1)


def scripted_labels(rewards: np.ndarray, idx1: np.ndarray, idx2: np.ndarray, query_len: int,
                    tie: str = "segment1") -> np.ndarray:
    """float32 [N,2] one-hot(Σr₁ < Σr₂): PT's `label_type` 0 / 1.

    tie="segment1" (label_type 0, MuJoCo/Adroit): exact ties give [1, 0].
    tie="half" (label_type 1, AntMaze/Robosuite): exact ties (|Σr₁ − Σr₂| <= 0) give [0.5, 0.5].
    """
    if tie not in TIE_RULES:
        raise PrefMMTInputError(f"unknown tie rule {tie!r}", field="tie", expected=f"one of {sorted(TIE_RULES)}")
    sum_1 = segment_returns(rewards, idx1, query_len)
    sum_2 = segment_returns(rewards, idx2, query_len)
    second = (sum_1 < sum_2).astype(np.int64)
    labels = np.zeros((second.shape[0], 2), dtype=np.float32)
    labels[np.arange(second.shape[0]), second] = 1.0
    if tie == "half":
        labels[np.abs(sum_1 - sum_2) <= 0] = 0.5
    return labels
