"""RL-VLM-F end to end on CartPole at toy scale: labels flow, the budget holds, the reward learns."""

import dataclasses

import numpy as np
import pytest

from rlvlmf_jax import envs
from rlvlmf_jax.oracle.teachers import GTPreference
from rlvlmf_jax.pebble.core import PebbleConfig
from rlvlmf_jax.pebble.loop import RLVLMF
from rlvlmf_jax.sac.config import SACConfig
from rlvlmf_jax.sac.training import TrainConfig


@pytest.mark.slow
def test_rlvlmf_cartpole_learns_a_reward_from_gt_preferences():
    task = envs.make("cartpole")
    sac = dataclasses.replace(SACConfig(), actor_hidden=(32, 32), critic_hidden=(32, 32), batch_size=64)
    train = TrainConfig(num_envs=4, updates_per_step=0.25, learning_starts=200,
                        buffer_capacity=2000, chunk_steps=200)
    pebble = PebbleConfig(unsup_steps=200, session_every=400, queries_per_session=48, budget=96,
                          image_size=48, oracle_image_size=16, reference_size=256,
                          relabel_chunk=500, reward_epochs=30, reward_lr=1e-3)
    algo = RLVLMF(task, sac, train, pebble)
    result = algo.run(GTPreference(), seeds=1, steps=1200, synchronous=True, eval_episodes=2,
                      progress_bar=False)
    learned = [r for r in result.history if "reward/spearman_gt" in r]
    assert len(learned) == 2  # sessions at 400 and 800 steps; the budget stops the third
    assert result.label_stats["labels/sent_per_seed"] == 96
    assert int(np.asarray(learned[-1]["labels/count"])[0]) == 96
    assert float(np.asarray(learned[-1]["labels/accuracy"])[0]) == 1.0  # a perfect teacher
    # the reward, learned from 96 labels on frames of the agent's own episodes, ranks
    # held-out frames by how upright the pole is
    assert float(np.asarray(learned[-1]["reward/spearman_gt"])[0]) > 0.6
    assert np.isfinite(np.asarray(result.final_eval["eval/return"])).all()
    # pre-training and training ran one compiled chunk; the critic reset switched it
    # from the k-NN reward to the learned one
    assert algo.trainer.chunk_compiles == 1
    # and every session's programs were compiled once (a weakly typed leaf of the
    # initial state once made the second session compile them again)
    for program in (algo.learn, algo.queries, algo.alignment):
        assert program._cache_size() == 1, program
    assert not np.asarray(result.state.seeds.reward_params.pretraining).any()
