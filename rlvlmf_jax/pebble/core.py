"""The device side of RL-VLM-F's preference loop, as pure functions of the training state.

The SAC trainer (:mod:`rlvlmf_jax.sac.training`) carries one ``reward_params`` per
seed; for RL-VLM-F that is a :class:`PebbleParams`: the reward ensemble, the
preference buffer, and PEBBLE's state-entropy statistics. Two reward sources read it:

* :meth:`PebbleProgram.intrinsic_reward` -- unsupervised pre-training: the k-NN
  state-entropy reward against a reference set of stored observations;
* :meth:`PebbleProgram.learned_reward` -- the ensemble's mean reward of the frame,
  re-rendered on the device from the stored physics state.

The training chunk takes :meth:`PebbleProgram.chunk_reward`, which picks one of the two
by ``PebbleParams.pretraining`` (cleared at the critic reset): both phases run one
compiled chunk, so the chunk compiles once per run, not once per phase.

Between chunks (all jitted, vmapped over seeds):

* :meth:`refresh_intrinsic` -- new reference set from the replay, running std
  updated, whole replay relabelled with the intrinsic reward;
* :meth:`reset_critic` -- PEBBLE's critic reset at the end of pre-training;
* :meth:`learn` -- labelled pairs in, reward ensemble fitted (the paper's schedule),
  the whole replay relabelled with the new reward (wrap-around included);
* :meth:`queries` -- pairs chosen from recent frames (uniform / disagreement /
  entropy), rendered at the oracle's size for the host.

Deviation from PEBBLE, stated: its intrinsic reward is recomputed per minibatch; here
it is recomputed for the whole buffer at every chunk boundary of the pre-training
phase (keep those chunks short), which needs no change to the SAC update.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from rlvlmf_jax import reward as rwd
from rlvlmf_jax._batching import vmap_seeds
from rlvlmf_jax.pebble import intrinsic, preferences, queries
from rlvlmf_jax.sac import learner, replay
from rlvlmf_jax.sac.training import SeedState, TrainConfig, TrainState


FEEDBACK = ("preference", "score")


@dataclasses.dataclass(frozen=True)
class PebbleConfig:
    """RL-VLM-F / PEBBLE settings (defaults: the paper's CartPole schedule)."""

    unsup_steps: int = 1000
    """Environment steps per seed of unsupervised pre-training (after the seed steps)."""
    session_every: int = 5000
    """K: environment steps per seed between feedback sessions."""
    queries_per_session: int = 50
    """M: pairs per seed sent to the teacher each session."""
    budget: int = 10000
    """N: labels per seed in the whole run; never exceeded."""
    query_method: str = "uniform"
    """uniform | disagreement | entropy (PEBBLE's definitions)."""
    pool_multiplier: int = 10
    """disagreement/entropy: candidates scored per pair chosen."""
    window_episodes: int = 100
    """Pairs are drawn from this many most recent episodes (per seed)."""
    image_size: int = 48
    """Side of the images the reward model sees (re-rendered from state); the authors'
    CNN uses every pixel at 47-48, 71-72 or 95-96 px (see reward.cnn_visible_extent)."""
    oracle_image_size: int = 0
    """Side of the images the teacher sees (0: the task's VLM size)."""
    network: str = "cnn"
    """Reward network: cnn (the authors' 4-layer CNN) or resnet18."""
    ensemble: int = 3
    """Reward ensemble members."""
    reward_lr: float = 3e-4
    """Adam learning rate of the reward ensemble."""
    reward_batch: int = 64
    """Label minibatch of the reward update."""
    reward_epochs: int = 50
    """Up to this many passes over the label buffer per session."""
    acc_threshold: float = 0.97
    """Stop a session's reward training once train accuracy exceeds this."""
    buffer_factor: int = 2
    """Preference buffer capacity = buffer_factor x budget (the authors': 2)."""
    knn_k: int = 5
    """k of the k-NN state-entropy reward."""
    reference_size: int = 4096
    """Stored observations the k-NN reward compares against."""
    relabel_chunk: int = 1024
    """Frames rendered and scored at a time when relabelling the replay."""
    precompile: bool = True
    """Compile the programs between chunks (refresh, queries, fit and relabel, critic
    reset) on background threads while the first chunks run (one device only)."""
    feedback: str = "preference"
    """preference (RL-VLM-F: which of two images is better, Bradley-Terry) or score
    (the VLM-Score baseline: a 0-1 score per image, MSE; see pebble.scores)."""

    def validate(self) -> None:
        if self.query_method not in queries.QUERY_METHODS:
            raise ValueError(f"pebble.query_method must be one of {queries.QUERY_METHODS}, "
                             f"got {self.query_method!r}")
        for name in ("session_every", "queries_per_session", "image_size", "ensemble",
                     "reward_batch", "reward_epochs", "buffer_factor", "knn_k",
                     "reference_size", "relabel_chunk", "window_episodes", "pool_multiplier"):
            if getattr(self, name) < 1:
                raise ValueError(f"pebble.{name} must be >= 1, got {getattr(self, name)}")
        if self.feedback not in FEEDBACK:
            raise ValueError(f"pebble.feedback must be one of {', '.join(FEEDBACK)}, "
                             f"got {self.feedback!r}")
        if self.network not in ("cnn", "resnet18"):
            raise ValueError(f"pebble.network must be cnn or resnet18, got {self.network!r}")
        if self.oracle_image_size < 0:
            raise ValueError(f"pebble.oracle_image_size must be >= 0 (0: the task's VLM size), "
                             f"got {self.oracle_image_size}")
        if self.budget < 0 or self.unsup_steps < 0:
            raise ValueError("pebble.budget and pebble.unsup_steps must be >= 0")
        smallest = rwd.RewardCNN().min_side() if self.network == "cnn" else 1
        if self.image_size < smallest:
            raise ValueError(f"pebble.image_size must be >= {smallest} for the cnn reward "
                             f"network, got {self.image_size}")
        if not 0 < self.reward_lr < math.inf:  # NaN fails too
            raise ValueError(f"pebble.reward_lr must be finite and > 0, got {self.reward_lr}")
        if math.isnan(self.acc_threshold):
            raise ValueError("pebble.acc_threshold must be a number, got nan")


def check_schedule(train: TrainConfig, pebble: PebbleConfig) -> None:
    """Sessions and the end of pre-training must fall on chunk boundaries."""
    for name, steps in (("pebble.session_every", pebble.session_every),
                        ("train.learning_starts + pebble.unsup_steps",
                         train.learning_starts + pebble.unsup_steps)):
        if steps % train.chunk_steps:
            raise ValueError(f"{name} ({steps}) must be a multiple of train.chunk_steps "
                             f"({train.chunk_steps}): sessions happen between chunks")


def no_feedback_problem(train: TrainConfig, pebble: PebbleConfig, steps: int) -> str | None:
    """Why a learned run of ``steps`` steps would never ask for a label, or None. Not an
    error (a run may be cut short on purpose), but worth a warning: its SAC then trains
    on the k-NN pre-training reward, and its reward model is never fitted."""
    first = train.learning_starts + pebble.unsup_steps
    if pebble.budget > 0 and first >= steps:
        return (f"the first feedback session would come at step {first} "
                "(train.learning_starts + pebble.unsup_steps), not before the run ends at "
                f"{steps}: no labels will be asked for and the reward model is never fitted")
    return None


@struct.dataclass
class PebbleParams:
    """One seed's reward-side state (``SeedState.reward_params``)."""

    reward: rwd.RewardState
    prefs: preferences.PreferenceBuffer
    entropy: intrinsic.RunningMeanStd
    reference: jax.Array  # [R, obs_dim] stored observations for the k-NN reward
    reference_count: jax.Array  # [] int32
    pretraining: jax.Array  # [] bool: the chunk trains on the k-NN reward until the critic reset


class QueryBatch(struct.PyTreeNode):
    """Pairs chosen for labelling, every leaf ``[S, M, ...]``."""

    frames_0: Any
    frames_1: Any
    images_0: jax.Array  # uint8 [S, M, h, w, 3] at the oracle's size
    images_1: jax.Array
    progress_0: jax.Array  # [S, M] ground truth, for scripted teachers and metrics
    progress_1: jax.Array


class PebbleProgram:
    """The RL-VLM-F functions for one task and configuration (see the module doc)."""

    reward_bound = 1.0  # the learned reward: an ensemble mean of tanh outputs

    def __init__(self, task: Any, config: PebbleConfig, buffer_capacity: int):
        config.validate()
        self.task, self.config = task, config
        self.capacity = buffer_capacity
        # A seed's ring takes num_envs rows an iteration, and num_envs episodes end every
        # `horizon` iterations: window_episodes episodes are window_episodes * horizon
        # rows whatever the number of environments.
        self.window = max(1, config.window_episodes * task.horizon)
        self.oracle_size = config.oracle_image_size or task.vlm_image_size

    # ------------------------------------------------------------------ state
    def reward_init(self, key: jax.Array) -> PebbleParams:
        c, task = self.config, self.task
        reward_state = rwd.create_reward_state(
            key, (c.image_size, c.image_size, 3), network=c.network, n_members=c.ensemble,
            learning_rate=c.reward_lr)
        example = task.frame_state(jax.eval_shape(task.reset, jax.random.PRNGKey(0)))
        example = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), example)
        prefs = preferences.create(example, max(1, c.buffer_factor * c.budget))
        return PebbleParams(
            reward=reward_state, prefs=prefs, entropy=intrinsic.RunningMeanStd.create(),
            reference=jnp.zeros((c.reference_size, task.observation_size), jnp.float32),
            reference_count=jnp.zeros((), jnp.int32), pretraining=jnp.ones((), bool))

    # ------------------------------------------------------------------ reward sources
    def images(self, frames: Any, size: int) -> jax.Array:
        return self.task.render(frames, size)

    def frame_reward(self, params: PebbleParams, frames: Any) -> jax.Array:
        return rwd.reward(params.reward, self.images(frames, self.config.image_size))

    def learned_reward(self, params: PebbleParams, t: replay.Transition) -> jax.Array:
        return self.frame_reward(params, t.next_frame)

    def intrinsic_reward(self, params: PebbleParams, t: replay.Transition) -> jax.Array:
        d = intrinsic.knn_distance(t.next_obs, params.reference, params.reference_count,
                                   self.config.knn_k)
        return d / jnp.maximum(params.entropy.std, 1e-8)

    def chunk_reward(self, params: PebbleParams, t: replay.Transition) -> jax.Array:
        """The reward of new transitions in the training chunk: intrinsic while
        pre-training, learned after. A select, not a cond: the predicate is per seed
        (batched under vmap), and a GPU cond would sync every iteration; the unused
        k-NN or render is cheap beside the chunk's SAC updates."""
        return jnp.where(params.pretraining, self.intrinsic_reward(params, t),
                         self.learned_reward(params, t))

    # ------------------------------------------------------------------ between chunks
    def refresh_intrinsic(self, state: TrainState, key: jax.Array) -> TrainState:
        """A new k-NN reference set per seed, drawn over its whole replay, and the
        replay's intrinsic rewards recomputed against it (pre-training's boundaries)."""
        keys = jax.random.split(key, state.seeds.sac.step.shape[0])
        filled = jnp.max(state.seeds.replay.size)  # one bound for all seeds: see replay.relabel
        seeds = vmap_seeds(self._refresh_seed, in_axes=(0, 0, None))(state.seeds, keys, filled)
        return state.replace(seeds=seeds)

    def _refresh_seed(self, seed: SeedState, key: jax.Array, filled: jax.Array) -> SeedState:
        c = self.config
        data, size = seed.replay.data, seed.replay.size
        rows = intrinsic.reference_rows(key, size, c.reference_size)
        reference, count = data.next_obs[rows], jnp.minimum(size, c.reference_size)
        distance = intrinsic.knn_distance(reference, reference, count, c.knn_k, rows, rows)
        valid = jnp.arange(c.reference_size) < count
        stats = seed.reward_params.entropy.update(distance, valid)
        params = seed.reward_params.replace(entropy=stats, reference=reference,
                                            reference_count=count)

        def stored_reward(p: PebbleParams, t: replay.Transition, t_rows: jax.Array):
            # a stored state may be in the reference set: its own entry is no neighbour
            d = intrinsic.knn_distance(t.next_obs, p.reference, p.reference_count, c.knn_k,
                                       t_rows, rows)
            return d / jnp.maximum(p.entropy.std, 1e-8)

        buffer = replay.relabel(seed.replay, stored_reward, params, c.relabel_chunk, filled,
                                with_rows=True)
        return seed.replace(replay=buffer, reward_params=params)

    def reset_critic(self, state: TrainState, key: jax.Array) -> TrainState:
        """PEBBLE's reset after pre-training: fresh critics, targets and critic optimiser;
        from here on the chunk trains on the learned reward."""
        keys = jax.random.split(key, state.seeds.sac.step.shape[0])
        sac = vmap_seeds(self._reset_seed_critic)(state.seeds.sac, keys)
        return self.end_pretraining(state.replace(seeds=state.seeds.replace(sac=sac)))

    def end_pretraining(self, state: TrainState) -> TrainState:
        """Clears ``PebbleParams.pretraining``: the chunk trains on the learned reward."""
        params = state.seeds.reward_params
        params = params.replace(pretraining=jnp.zeros_like(params.pretraining))
        return state.replace(seeds=state.seeds.replace(reward_params=params))

    def _reset_seed_critic(self, sac: learner.SACState, key: jax.Array) -> learner.SACState:
        fresh = learner.init(key, self.task.observation_size, self.task.action_size, sac.config)
        return sac.replace(critic_params=fresh.critic_params,
                           target_critic_params=fresh.target_critic_params,
                           critic_opt_state=fresh.critic_opt_state)

    def learn(self, state: TrainState, pairs: preferences.LabelledPairs,
              key: jax.Array) -> tuple[TrainState, dict]:
        """Stores a session's labels, fits the ensemble, relabels the whole replay."""
        seeds = state.seeds
        keys = jax.random.split(key, seeds.sac.step.shape[0])
        params, metrics = vmap_seeds(self._fit_seed)(seeds.reward_params, pairs, keys)
        filled = jnp.max(seeds.replay.size)  # one bound for all seeds: see replay.relabel
        buffers = vmap_seeds(lambda b, p: replay.relabel(b, self.learned_reward, p,
                                                       self.config.relabel_chunk, filled))(
            seeds.replay, params)
        return state.replace(seeds=seeds.replace(replay=buffers, reward_params=params)), metrics

    def _fit_seed(self, params: PebbleParams, pairs: preferences.LabelledPairs,
                  key: jax.Array) -> tuple[PebbleParams, dict]:
        """One seed's labels stored and its ensemble fitted to all of them."""
        c = self.config
        prefs = preferences.add(params.prefs, pairs)
        dataset = rwd.PreferenceDataset(
            frames_0=self.images(prefs.frames_0, c.image_size),
            frames_1=self.images(prefs.frames_1, c.image_size),
            label=prefs.label, count=prefs.count)
        reward_state, metrics = rwd.fit_loop(
            params.reward, dataset, key, jnp.int32(c.reward_epochs),
            jnp.float32(c.acc_threshold), c.reward_batch)
        metrics = {**metrics, **preferences.label_accuracy(prefs)}
        return params.replace(reward=reward_state, prefs=prefs), metrics

    def queries(self, state: TrainState, key: jax.Array) -> QueryBatch:
        keys = jax.random.split(key, state.seeds.sac.step.shape[0])
        return vmap_seeds(self._seed_queries)(state.seeds, keys)

    def _seed_queries(self, seed: SeedState, key: jax.Array) -> QueryBatch:
        c, buf = self.config, seed.replay
        frames = buf.data.next_frame

        def score(i0, i1):
            take = lambda i: self.images(jax.tree.map(lambda x: x[i], frames), c.image_size)  # noqa: E731
            if c.query_method == "disagreement":
                return rwd.preference_disagreement(seed.reward_params.reward, take(i0), take(i1))
            return rwd.preference_entropy(seed.reward_params.reward, take(i0), take(i1))

        where = (buf.insert_pos, buf.size, self.capacity, self.window)
        i0, i1 = queries.select_pairs(key, c.query_method, c.queries_per_session, *where,
                                      score=score, pool_multiplier=c.pool_multiplier)
        if c.query_method != "uniform":  # PEBBLE asks its first session uniformly: an
            # untrained ensemble's disagreement or entropy ranks pairs at random at best
            u0, u1 = queries.select_pairs(key, "uniform", c.queries_per_session, *where)
            first = seed.reward_params.prefs.count == 0
            i0, i1 = jnp.where(first, u0, i0), jnp.where(first, u1, i1)
        f0 = jax.tree.map(lambda x: x[i0], frames)
        f1 = jax.tree.map(lambda x: x[i1], frames)
        return QueryBatch(f0, f1, self.images(f0, self.oracle_size),
                          self.images(f1, self.oracle_size), self.progress(f0), self.progress(f1))

    def progress(self, frames: Any) -> jax.Array:
        """Ground-truth progress of frames [M, ...] (kinematics only)."""
        return jax.vmap(lambda f: self.task._progress(self.task.frame_data(f)))(frames)

