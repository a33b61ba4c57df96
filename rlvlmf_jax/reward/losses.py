"""Batches and losses of the reward learner (pure functions of per-frame rewards).

Label encoding (``PreferenceBatch.label``, int or float ``[B]``):

* ``0``   -- segment 0 is better (``sigma^0 > sigma^1``), target ``P[sigma^1 > sigma^0] = 0``;
* ``1``   -- segment 1 is better, target 1;
* ``0.5`` -- equally good (:data:`EQUAL`), trained towards ``P = 0.5`` (B-Pref's
  "equal" teacher); needs a float label array;
* ``-1``  -- no preference / incomparable (:data:`NO_PREFERENCE`, the paper's ``y = -1``):
  excluded, zero weight and no gradient, as in the paper.

The label value is the soft target ``t = P[sigma^1 > sigma^0]``; any ``t`` in ``[0, 1]``
is accepted, any negative value means "no preference". ``mask`` marks real rows of a
padded batch (``False`` rows count as absent).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

NO_PREFERENCE = -1.0  # the paper's y = -1: pair not used for training
EQUAL = 0.5  # "equally preferable": trained towards P = 0.5


class PreferenceBatch(NamedTuple):
    """Pairs of segments and their labels. A leading member axis ``[M, ...]`` on every
    field gives each ensemble member its own minibatch (see ``trainer.update``)."""

    frames_0: jax.Array  # uint8 [B, H_seg, h, w, 3] (or [B, h, w, 3] for H_seg = 1)
    frames_1: jax.Array  # uint8, same shape as frames_0
    label: jax.Array  # int32/float32 [B]: 0, 1, 0.5 (equal) or -1 (no preference)
    mask: jax.Array  # bool [B]: row holds a real pair (padding rows are False)


class ScoreBatch(NamedTuple):
    """Single images with a 0-1 score (the paper's VLM-Score baseline)."""

    frames: jax.Array  # uint8 [B, h, w, 3]
    score: jax.Array  # float32 [B], in [0, 1]
    mask: jax.Array  # bool [B]: row holds a real example


class LossAux(NamedTuple):
    """Per-batch statistics returned next to the loss (all scalars)."""

    accuracy: jax.Array  # fraction of hard-labelled pairs (0 or 1) ranked correctly
    n_labels: jax.Array  # pairs that carry weight (mask and label >= 0)
    n_hard: jax.Array  # of which hard labels (0 or 1)


def segment_returns(rewards: jax.Array) -> jax.Array:
    """Sum of per-frame rewards over a segment: ``[B, H_seg] -> [B]`` (``[B]`` stays)."""
    return rewards.reshape(rewards.shape[0], -1).sum(axis=-1)


def preference_weights(label: jax.Array, mask: jax.Array) -> jax.Array:
    """1.0 for pairs that train (real row, label >= 0), else 0.0: ``[B]``."""
    return (mask.astype(bool) & (label >= 0)).astype(jnp.float32)


def bradley_terry_logits(rewards_0: jax.Array, rewards_1: jax.Array) -> jax.Array:
    """Logits of the paper's Eq. 1: ``[sum_t r(s^0_t), sum_t r(s^1_t)]``, shape ``[B, 2]``.

    ``softmax`` of these is ``(P[sigma^0 > sigma^1], P[sigma^1 > sigma^0])``.
    """
    return jnp.stack([segment_returns(rewards_0), segment_returns(rewards_1)], axis=-1)


def bradley_terry_loss(rewards_0: jax.Array, rewards_1: jax.Array, label: jax.Array,
                       mask: jax.Array) -> tuple[jax.Array, LossAux]:
    """Bradley-Terry cross-entropy of RL-VLM-F's Eq. 1-2 (Christiano et al. 2017).

    Eq. 1: ``P[sigma^1 > sigma^0] = exp(sum_t r(s^1_t)) / sum_i exp(sum_t r(s^i_t))``.
    Eq. 2: ``L = -E[ 1{y=0} log P[sigma^0 > sigma^1] + 1{y=1} log P[sigma^1 > sigma^0] ]``,
    here with the soft target ``t = label`` (so ``label = 0.5`` gives
    ``-0.5 log P0 - 0.5 log P1``). Pairs with ``label < 0`` or ``mask = False`` get zero
    weight (exactly zero gradient); the loss is the mean over weighted pairs (0 when none).

    Args:
      rewards_0, rewards_1: per-frame rewards ``[B, H_seg]`` (or ``[B]`` for H_seg = 1).
      label: ``[B]`` target ``P[sigma^1 > sigma^0]``, or ``-1`` for no preference.
      mask: ``[B]`` real rows.
    Returns:
      ``(loss, LossAux)``.
    """
    label = label.astype(jnp.float32)
    w = preference_weights(label, mask)
    target = jnp.where(w > 0, label, 0.0)
    log_p = jax.nn.log_softmax(bradley_terry_logits(rewards_0, rewards_1), axis=-1)
    per_pair = -((1.0 - target) * log_p[:, 0] + target * log_p[:, 1])
    n_labels = w.sum()
    loss = jnp.sum(w * per_pair) / jnp.maximum(n_labels, 1.0)
    hard = w * ((label == 0) | (label == 1))
    correct = (log_p[:, 1] > log_p[:, 0]) == (label == 1)
    n_hard = hard.sum()
    accuracy = jnp.sum(hard * correct) / jnp.maximum(n_hard, 1.0)
    return loss, LossAux(accuracy=accuracy, n_labels=n_labels, n_hard=n_hard)


def score_to_unit(rewards: jax.Array) -> jax.Array:
    """Map a tanh reward in ``[-1, 1]`` to a score in ``[0, 1]``: ``(r + 1) / 2``."""
    return (rewards + 1.0) * 0.5


def score_regression_loss(rewards: jax.Array, score: jax.Array,
                          mask: jax.Array) -> jax.Array:
    """MSE of the VLM-Score baseline: ``mean_mask(((r + 1) / 2 - score)^2)``.

    The network's tanh output ``r`` in ``[-1, 1]`` is read as the score ``(r + 1) / 2`` in
    ``[0, 1]`` so targets at 0 and 1 are reachable; the reward used for RL is ``r``
    itself, ``2 * score - 1`` (a positive affine map of the predicted score).
    """
    w = mask.astype(jnp.float32)
    err = score_to_unit(rewards) - score.astype(jnp.float32)
    return jnp.sum(w * err**2) / jnp.maximum(w.sum(), 1.0)
