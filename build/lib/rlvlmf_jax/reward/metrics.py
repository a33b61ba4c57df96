"""How well a learned reward orders frames by ground-truth progress (numpy, host side).

* :func:`spearman` -- Spearman rank correlation (average ranks for ties), no scipy.
* :func:`pair_accuracy` -- over all pairs whose progress differs by more than
  ``min_gap``, the fraction the reward orders the same way (reward ties count half).
* :func:`evaluate` -- both, for a :class:`RewardState` on held-out frames.

Progress is read here only to score the reward, never to train it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rlvlmf_jax.reward.inference import reward as ensemble_reward


def rankdata(x: Any) -> np.ndarray:
    """Ranks 0..n-1 of a 1-d array, ties given their average rank."""
    x = np.asarray(x, np.float64).ravel()
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(x.shape[0], np.float64)
    ranks[order] = np.arange(x.shape[0], dtype=np.float64)
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=ranks)
    return (sums / counts)[inverse]


def spearman(a: Any, b: Any) -> float:
    """Spearman's rho: Pearson correlation of the ranks (nan if either is constant)."""
    ra, rb = rankdata(a), rankdata(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    denom = np.sqrt(np.sum(ra**2) * np.sum(rb**2))
    return float(np.sum(ra * rb) / denom) if denom > 0 else float("nan")


def pair_accuracy(pred: Any, progress: Any, min_gap: float = 0.0) -> float:
    """Fraction of pairs with ``|progress_i - progress_j| > min_gap`` that ``pred`` orders
    like ``progress`` (exact ties in ``pred`` count 0.5). nan when there are no pairs."""
    pred = np.asarray(pred, np.float64).ravel()
    progress = np.asarray(progress, np.float64).ravel()
    i, j = np.triu_indices(pred.shape[0], k=1)
    dp, dr = progress[i] - progress[j], pred[i] - pred[j]
    keep = np.abs(dp) > min_gap
    if not keep.any():
        return float("nan")
    agree = np.where(dr == 0, 0.5, (np.sign(dr) == np.sign(dp)).astype(np.float64))
    return float(agree[keep].mean())


def evaluate(state: Any, frames: Any, progress: Any, *, min_gap: float = 0.0,
             chunk_size: int | None = 256) -> dict[str, float]:
    """Score a reward ensemble on held-out ``frames [N, h, w, 3]`` with GT ``progress [N]``.

    Returns ``{"reward/heldout_pair_acc", "reward/spearman"}`` computed on the ensemble
    mean reward.
    """
    frames = np.asarray(frames)
    chunk = None if chunk_size is None or frames.shape[0] <= chunk_size else chunk_size
    r = np.asarray(ensemble_reward(state, frames, chunk))
    return {"reward/heldout_pair_acc": pair_accuracy(r, progress, min_gap),
            "reward/spearman": spearman(r, progress)}
