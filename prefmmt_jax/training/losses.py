"""Segment scores and the Bradley-Terry preference loss (PT's soft-label cross-entropy).

Conventions (PT, `pt_contract.md` §2.2):
- labels[:, 0] is the probability that segment 1 is preferred: [1,0], [0,1] or [0.5,0.5] (tie);
- logits = [score_1, score_2], so P(seg1 > seg2) = sigmoid(score_1 - score_2);
- loss = mean over pairs of the softmax cross-entropy against the soft labels.

Accuracy convention: PT logs no accuracy. We count a *decisive* pair (label != [0.5,0.5]) as correct
when argmax(logits) == argmax(labels), with score ties (score_1 == score_2) counting as segment 1
(argmax picks the first index, as `jnp.argmax` does). Tie labels are left out of the accuracy and
reported separately as their count, so accuracy = n_correct / n_decisive.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

SCORE_REDUCTIONS = ("sum", "mean", "last")
_TIE_TOLERANCE = 1e-6  # a label is a tie when |p1 - p2| is below this


def segment_score(values: jax.Array, mask: jax.Array | None, reduction: str) -> jax.Array:
    """Reduce per-step values [B,T] (rewards or PT's weighted-sum terms) to one score per segment.

    - "sum": sum over valid steps;
    - "mean": sum over valid steps / number of valid steps (a fully padded row gives 0);
    - "last": the value at the last valid step (right-most step with mask 1; 0 if none).
    """
    if reduction not in SCORE_REDUCTIONS:
        raise ValueError(f"unknown score reduction {reduction!r}; expected one of {SCORE_REDUCTIONS}")
    values = jnp.asarray(values)
    if values.ndim == 3 and values.shape[-1] == 1:
        values = values[..., 0]
    if mask is None:
        mask = jnp.ones(values.shape, values.dtype)
    mask = jnp.asarray(mask, values.dtype)
    masked = values * mask
    if reduction == "sum":
        return masked.sum(axis=-1)
    if reduction == "mean":
        count = mask.sum(axis=-1)
        return masked.sum(axis=-1) / jnp.maximum(count, 1.0)
    # "last": index of the right-most valid step.
    steps = values.shape[-1]
    valid = mask > 0
    last_index = steps - 1 - jnp.argmax(valid[..., ::-1], axis=-1)
    picked = jnp.take_along_axis(values, last_index[..., None], axis=-1)[..., 0]
    return jnp.where(valid.any(axis=-1), picked, jnp.zeros_like(picked))


def pair_log_probs(score_1: jax.Array, score_2: jax.Array) -> jax.Array:
    """log softmax of the logits [score_1, score_2] -> [B, 2]; stable for any score size."""
    logits = jnp.stack([score_1, score_2], axis=-1).astype(jnp.float32)
    return jax.nn.log_softmax(logits, axis=-1)


def bt_pair_losses(score_1: jax.Array, score_2: jax.Array, labels: jax.Array) -> jax.Array:
    """Per-pair soft-label cross-entropy [B]."""
    return -(jnp.asarray(labels, jnp.float32) * pair_log_probs(score_1, score_2)).sum(axis=-1)


def bt_loss(score_1: jax.Array, score_2: jax.Array, labels: jax.Array,
            weights: jax.Array | None = None) -> jax.Array:
    """Mean Bradley-Terry cross-entropy. `weights` (0/1 per pair) excludes padding pairs."""
    losses = bt_pair_losses(score_1, score_2, labels)
    if weights is None:
        return losses.mean()
    weights = jnp.asarray(weights, losses.dtype)
    return (losses * weights).sum() / jnp.maximum(weights.sum(), 1.0)


def is_tie(labels: jax.Array) -> jax.Array:
    labels = jnp.asarray(labels, jnp.float32)
    return jnp.abs(labels[..., 0] - labels[..., 1]) < _TIE_TOLERANCE


def bt_accuracy(score_1: jax.Array, score_2: jax.Array, labels: jax.Array,
                weights: jax.Array | None = None) -> dict[str, jax.Array]:
    """Argmax agreement on decisive (non-tie) labels; ties counted separately.

    Returns {"accuracy": n_correct / max(n_decisive, 1), "n_correct", "n_decisive", "n_ties"}.
    """
    labels = jnp.asarray(labels, jnp.float32)
    if weights is None:
        weights = jnp.ones(labels.shape[:-1], jnp.float32)
    weights = jnp.asarray(weights, jnp.float32)
    tie = is_tie(labels)
    predicted_second = score_2 > score_1
    labelled_second = labels[..., 1] > labels[..., 0]
    decisive = weights * (~tie)
    n_correct = (decisive * (predicted_second == labelled_second)).sum()
    n_decisive = decisive.sum()
    n_ties = (weights * tie).sum()
    return {"accuracy": n_correct / jnp.maximum(n_decisive, 1.0), "n_correct": n_correct,
            "n_decisive": n_decisive, "n_ties": n_ties}
