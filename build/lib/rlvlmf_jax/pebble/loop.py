"""The host loop of an RL-VLM-F run: chunks on the device, labels on a host thread.

Phases per seed (PEBBLE, the paper's Algorithm 1):

1. ``train.learning_starts`` seed steps with random actions;
2. ``pebble.unsup_steps`` steps of unsupervised pre-training on the k-NN
   state-entropy reward (the replay is relabelled with it after every chunk);
3. the critic is reset, and from then on every ``pebble.session_every`` steps a
   feedback session sends ``pebble.queries_per_session`` pairs per seed to the oracle.
   Labels that came back are stored, the reward ensemble is fitted, and the whole
   replay is relabelled, before the next chunk. SAC trains on the learned reward.

Nothing here waits on the oracle unless ``synchronous`` is set (tests, reproducible
runs): labels enter the first chunk boundary after they arrive.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import numpy as np

from rlvlmf_jax import reward as rwd
from rlvlmf_jax.oracle.base import Oracle
from rlvlmf_jax.pebble.core import PebbleConfig, PebbleProgram
from rlvlmf_jax.pebble.labelling import LabelPipeline
from rlvlmf_jax.sac.config import SACConfig
from rlvlmf_jax.sac.training import Trainer, TrainConfig, TrainState

ALIGNMENT_FRAMES = 256  # held-out replay frames for the reward-vs-progress correlation


@dataclasses.dataclass
class RLVLMFResult:
    state: TrainState
    history: list[dict[str, Any]]  # one record per chunk: step, per-seed metrics
    final_eval: dict[str, np.ndarray]  # [S] per metric
    label_stats: dict[str, float]
    wall_s: float


class RLVLMF:
    """Builds the compiled programs of one RL-VLM-F configuration."""

    def __init__(self, task: Any, sac: SACConfig, train: TrainConfig, pebble: PebbleConfig):
        pebble.validate()
        for name, steps in (("pebble.session_every", pebble.session_every),
                            ("train.learning_starts + pebble.unsup_steps",
                             train.learning_starts + pebble.unsup_steps)):
            if steps % train.chunk_steps:
                raise ValueError(f"{name} ({steps}) must be a multiple of train.chunk_steps "
                                 f"({train.chunk_steps}): sessions happen between chunks")
        self.task, self.train_config, self.config = task, train, pebble
        self.program = PebbleProgram(task, pebble, train.buffer_capacity, train.num_envs)
        init = self.program.reward_init
        self.pretrainer = Trainer(task, sac, train, self.program.intrinsic_reward, init)
        self.trainer = Trainer(task, sac, train, self.program.learned_reward, init)
        self.refresh = jax.jit(self.program.refresh_intrinsic, donate_argnums=0)
        self.learn = jax.jit(self.program.learn, donate_argnums=0)
        self.queries = jax.jit(self.program.queries)
        self.reset_critic = jax.jit(self.program.reset_critic, donate_argnums=0)
        self.alignment = jax.jit(self._alignment)

    @property
    def pretrain_end(self) -> int:
        return self.train_config.learning_starts + self.config.unsup_steps

    def _alignment(self, state: TrainState, key: jax.Array):
        """Learned reward and GT progress of random stored frames, per seed."""

        def seed(s, k):
            rows = jax.random.randint(k, (ALIGNMENT_FRAMES,), 0, jax.numpy.maximum(s.replay.size, 1))
            frames = jax.tree.map(lambda x: x[rows], s.replay.data.next_frame)
            return self.program.frame_reward(s.reward_params, frames), self.program.progress(frames)

        keys = jax.random.split(key, state.seeds.sac.step.shape[0])
        return jax.vmap(seed)(state.seeds, keys)

    def run(self, oracle: Oracle, *, seeds: int, steps: int, seed: int = 0,
            eval_episodes: int = 10, synchronous: bool = False, logger: Any = None,
            progress_bar: bool = True) -> RLVLMFResult:
        """Trains ``seeds`` runs for ``steps`` environment steps each."""
        t_start = time.perf_counter()
        key = jax.random.PRNGKey(seed)
        k_init, k_loop = jax.random.split(key)
        state = self.pretrainer.init(k_init, seeds)
        c = self.config
        pipeline = LabelPipeline(oracle, c.budget, c.queries_per_session, synchronous)
        chunk_steps = self.train_config.chunk_steps
        history, env_steps, next_session, critic_reset = [], 0, self.pretrain_end, False
        bar = _bar(steps, progress_bar)
        try:
            while env_steps < steps:
                k_loop, k_learn, k_query, k_reset, k_align = jax.random.split(k_loop, 5)
                metrics: dict[str, Any] = {}
                for pairs in pipeline.collect():
                    state, learned = self.learn(state, pairs, k_learn)
                    metrics.update(jax.device_get(learned))
                    reward, progress = jax.device_get(self.alignment(state, k_align))
                    metrics["reward/spearman_gt"] = np.array(
                        [rwd.spearman(r, p) for r, p in zip(reward, progress)])
                pretraining = env_steps < self.pretrain_end
                trainer = self.pretrainer if pretraining else self.trainer
                t0 = time.perf_counter()
                state, chunk_metrics = trainer.compiled_chunk(state)(state)
                metrics.update(jax.device_get(chunk_metrics))
                env_steps += chunk_steps
                if pretraining:
                    state = self.refresh(state)
                if env_steps >= self.pretrain_end and not critic_reset:
                    state, critic_reset = self.reset_critic(state, k_reset), True
                if env_steps >= next_session and env_steps < steps:  # none at the very end
                    next_session += c.session_every
                    q = self.queries(state, k_query)
                    pipeline.send(q.frames_0, q.frames_1, q.images_0, q.images_1,
                                  q.progress_0, q.progress_1)
                scalars = {**pipeline.stats(), "time/chunk_s": time.perf_counter() - t0}
                record = {"step": env_steps, **metrics, **scalars}
                history.append(record)
                if logger is not None:
                    logger.log(env_steps, metrics, scalars)
                bar.update(chunk_steps)
                bar.set_postfix(labels=pipeline.sent_per_seed, refresh=False)
            for pairs in pipeline.drain():  # labels still in flight are paid for: keep them
                state, learned = self.learn(state, pairs, k_loop)
            ev = self.trainer.evaluate_jit(state.seeds.sac, jax.random.fold_in(key, 1), eval_episodes)
            final_eval = jax.device_get(ev)
        finally:
            bar.close()
            pipeline.close()
        return RLVLMFResult(state, history, final_eval, dict(pipeline.stats()),
                            time.perf_counter() - t_start)


def _bar(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="step", disable=not enabled, dynamic_ncols=True,
                desc="rl-vlm-f")

