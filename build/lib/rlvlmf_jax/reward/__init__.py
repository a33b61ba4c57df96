"""Preference reward learning from images, usable on its own (no env or oracle imports).

An ensemble of image-to-scalar nets (the authors' CNN or a GroupNorm ResNet-18) trained
with the Bradley-Terry loss of the paper's Eq. 1-2 on labelled image pairs, or with MSE
on 0-1 scores (VLM-Score baseline). See ``docs/reward.md``.

    state = create_reward_state(key, (64, 64, 3))
    data = make_preference_dataset(frames_0, frames_1, labels, capacity=1000)
    state, metrics = fit(state, data, key)
    r = reward(state, frames)  # [..., 64, 64, 3] -> [...]
"""

from rlvlmf_jax.reward.inference import (disagreement, predict, preference_disagreement,
                                         preference_entropy, preference_probs, reward)
from rlvlmf_jax.reward.losses import (EQUAL, NO_PREFERENCE, LossAux, PreferenceBatch,
                                      ScoreBatch, bradley_terry_logits, bradley_terry_loss,
                                      preference_weights, score_regression_loss,
                                      score_to_unit, segment_returns)
from rlvlmf_jax.reward.metrics import evaluate, pair_accuracy, rankdata, spearman
from rlvlmf_jax.reward.networks import (Conv2D, ResNet18, RewardCNN, apply_ensemble,
                                        cnn_visible_extent,
                                        default_conv_impl, default_member_mode, init_ensemble,
                                        make_network, map_members, to_unit_float)
from rlvlmf_jax.reward.synthetic import preference_labels, progress_bar_frames
from rlvlmf_jax.reward.trainer import (PreferenceDataset, RewardState, ScoreDataset,
                                       create_reward_state, fit, fit_loop,
                                       make_preference_dataset, make_score_dataset,
                                       train_step, update)

__all__ = [
    "Conv2D", "EQUAL", "NO_PREFERENCE", "LossAux", "PreferenceBatch", "PreferenceDataset", "ResNet18",
    "RewardCNN", "RewardState", "ScoreBatch", "ScoreDataset", "apply_ensemble",
    "bradley_terry_logits", "bradley_terry_loss", "cnn_visible_extent", "create_reward_state", "default_conv_impl",
    "default_member_mode", "disagreement",
    "evaluate", "fit", "fit_loop", "init_ensemble", "make_network",
    "make_preference_dataset", "make_score_dataset", "map_members", "pair_accuracy", "predict",
    "preference_disagreement", "preference_entropy", "preference_probs",
    "preference_labels", "preference_weights", "progress_bar_frames", "rankdata", "reward", "score_regression_loss", "score_to_unit",
    "segment_returns", "spearman", "to_unit_float", "train_step", "update",
]
