"""Soft Actor-Critic for batched JAX environments, with a pluggable reward.

* :mod:`~rlvlmf_jax.sac.learner` -- ``SACState``, ``init``, the pure ``update(state,
  batch) -> (state, metrics)``, ``sample_action`` / ``greedy_action``;
* :mod:`~rlvlmf_jax.sac.losses` -- the losses as pure functions of network outputs;
* :mod:`~rlvlmf_jax.sac.replay` -- the on-device ring buffer of ``Transition``s (physics
  state for re-rendering, a reward slot to relabel, GT reward and success kept apart);
* :mod:`~rlvlmf_jax.sac.rollout` -- vmapped stepping, auto-reset, evaluation, the GT
  reward sources;
* :mod:`~rlvlmf_jax.sac.training` -- ``TrainConfig`` and ``Trainer``: the compiled
  chunk (``lax.scan`` over env steps and their updates, seeds vmapped);
* :mod:`~rlvlmf_jax.sac.probes` -- tiny pure-JAX tasks for fast tests.
"""

from rlvlmf_jax.sac.config import SACConfig
from rlvlmf_jax.sac.learner import Batch, SACState, greedy_action, init, sample_action, update
from rlvlmf_jax.sac.replay import ReplayBuffer, RewardFn, Transition
from rlvlmf_jax.sac.rollout import REWARD_SOURCES, gt_reward, sparse_reward
from rlvlmf_jax.sac.training import SeedState, TrainConfig, Trainer, TrainState

__all__ = [
    "REWARD_SOURCES",
    "Batch",
    "ReplayBuffer",
    "RewardFn",
    "SACConfig",
    "SACState",
    "SeedState",
    "TrainConfig",
    "TrainState",
    "Trainer",
    "Transition",
    "greedy_action",
    "gt_reward",
    "init",
    "sample_action",
    "sparse_reward",
    "update",
]
