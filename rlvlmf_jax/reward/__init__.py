"""Preference reward learning from images, usable on its own (no env or oracle imports).

An ensemble of image-to-scalar nets (the authors' CNN or a GroupNorm ResNet-18) trained
with the Bradley-Terry loss of the paper's Eq. 1-2 on labelled image pairs, or with MSE
on 0-1 scores (VLM-Score baseline). See ``docs/reward.md``.

    state = create_reward_state(key, (48, 48, 3))
    data = make_preference_dataset(frames_0, frames_1, labels, capacity=1000)
    state, metrics = fit(state, data, key)
    r = reward(state, frames)  # [..., 48, 48, 3] -> [...]

Modules: ``networks`` (CNN, ResNet-18, ensemble mapping), ``losses`` (batches,
Bradley-Terry, score MSE), ``trainer`` (state, update, fit, datasets), ``inference``
(predict, reward, disagreement, preference statistics), ``metrics`` (pair accuracy,
Spearman), ``synthetic`` (a toy progress-bar task).
"""

from rlvlmf_jax.reward.inference import (disagreement, predict, preference_disagreement,
                                         preference_entropy, preference_probs, reward)
from rlvlmf_jax.reward.losses import (EQUAL, NO_PREFERENCE, LossAux, PreferenceBatch,
                                      ScoreBatch, bradley_terry_logits, bradley_terry_loss,
                                      preference_weights, score_regression_loss,
                                      score_to_unit, segment_returns)
from rlvlmf_jax.reward.metrics import evaluate, pair_accuracy, rankdata, spearman
from rlvlmf_jax.reward.networks import (Conv2D, ResNet18, RewardCNN, apply_ensemble,
                                        cnn_visible_extent, default_conv_impl,
                                        default_member_mode, init_ensemble, lecun_normal,
                                        make_network, map_members, to_unit_float)
from rlvlmf_jax.reward.synthetic import preference_labels, progress_bar_frames
from rlvlmf_jax.reward.trainer import (PreferenceDataset, RewardState, ScoreDataset,
                                       create_reward_state, fit, fit_loop,
                                       make_preference_dataset, make_score_dataset,
                                       train_step, update)

__all__ = [
    # networks
    "Conv2D", "ResNet18", "RewardCNN", "apply_ensemble", "cnn_visible_extent",
    "default_conv_impl", "default_member_mode", "init_ensemble", "lecun_normal",
    "make_network", "map_members", "to_unit_float",
    # losses and batches
    "EQUAL", "NO_PREFERENCE", "LossAux", "PreferenceBatch", "ScoreBatch",
    "bradley_terry_logits", "bradley_terry_loss", "preference_weights",
    "score_regression_loss", "score_to_unit", "segment_returns",
    # training
    "PreferenceDataset", "RewardState", "ScoreDataset", "create_reward_state", "fit",
    "fit_loop", "make_preference_dataset", "make_score_dataset", "train_step", "update",
    # inference
    "disagreement", "predict", "preference_disagreement", "preference_entropy",
    "preference_probs", "reward",
    # evaluation and the toy task
    "evaluate", "pair_accuracy", "rankdata", "spearman", "preference_labels",
    "progress_bar_frames",
]
