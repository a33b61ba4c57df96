"""The compiled training chunk: K iterations of (act, step, store, update) per call.

One *iteration* resets the environments that finished in the previous iteration,
steps the ``num_envs`` environments of every seed once (vmapped over seeds and
environments), writes the ``num_envs`` transitions into each seed's replay buffer
(a terminal transition keeps its true ``next_obs``) and then makes
``num_envs * updates_per_step`` sequential SAC updates per seed (vmapped over seeds).
``updates_per_step`` is therefore gradient updates per environment step, the same
ratio whatever ``num_envs``: 1M environment steps at ``updates_per_step = 1`` are 1M
sequential updates whether they come from 1 or 1024 environments. Below one update
per iteration (``num_envs * updates_per_step < 1``), one update is made every
``1 / (num_envs * updates_per_step)`` iterations.

A *chunk* is ``chunk_steps / num_envs`` iterations in one ``lax.scan``;
:meth:`Trainer.chunk` is pure (``TrainState -> (TrainState, metrics)``), compiled once
and called with the state donated. All randomness comes from keys inside the state,
so a chunk's result depends only on the state it is given: a run restored from a
checkpoint continues exactly as the uninterrupted run would.

The reward the learner trains on comes from one ``reward_fn(reward_params,
transitions)`` applied as transitions are stored; ``reward_params`` is carried per
seed in ``SeedState.reward_params`` so a learned reward model can live in the state.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
from brax.envs.base import State
from flax import struct

from rlvlmf_jax._batching import vmap_seeds
from rlvlmf_jax._compile import jit_fast_compile
from rlvlmf_jax.sac import learner, replay, rollout
from rlvlmf_jax.sac.config import SACConfig
from rlvlmf_jax.sac.replay import ReplayBuffer, RewardFn


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    num_envs: int = 1
    """Parallel environments per seed, stepped together (vmapped)."""
    updates_per_step: float = 1.0
    """Gradient updates per environment step of a seed (UTD). Each iteration makes
    num_envs * updates_per_step sequential updates; that product must be a whole
    number, or 1/k for one update every k iterations."""
    learning_starts: int = 1000
    """Environment steps per seed taken with uniform random actions, without updates
    (the authors' seed steps), rounded up to whole iterations of num_envs steps (1000
    with 16 envs: 1008)."""
    buffer_capacity: int = 1_000_000
    """Transitions a seed's replay buffer holds; the oldest are overwritten."""
    chunk_steps: int = 1000
    """Environment steps per seed in one compiled chunk (a multiple of num_envs);
    logging, evaluation and checkpoints happen between chunks."""
    update_unroll: int = 1
    """Sequential updates of an iteration unrolled into straight-line code (1 = a
    loop). On a GPU each loop trip costs a device-to-host round trip of its
    predicate; unrolling trades that for compile time. Unrolled, the gradient-norm
    metrics come from each iteration's last update only."""

    @property
    def iterations_per_chunk(self) -> int:
        return self.chunk_steps // self.num_envs

    @property
    def updates_per_iteration(self) -> int:
        """Sequential updates in an iteration that updates (>= 1)."""
        return max(1, round(self.num_envs * self.updates_per_step))

    @property
    def update_every(self) -> int:
        """Iterations between updating iterations (1 unless below 1 update/iteration)."""
        u = self.num_envs * self.updates_per_step
        return 1 if u >= 1 else round(1.0 / u)

    def validate(self) -> None:
        if self.num_envs < 1:
            raise ValueError(f"train.num_envs must be >= 1, got {self.num_envs}")
        u = self.num_envs * self.updates_per_step
        if not 0 < u < math.inf:  # NaN fails too
            raise ValueError(f"train.updates_per_step must be finite and > 0, got "
                             f"{self.updates_per_step}")
        if u < 1e-6:
            raise ValueError(f"train.num_envs * train.updates_per_step = {u:g}: fewer than one "
                             "update per million iterations")
        whole = abs(u - round(u)) < 1e-9 if u >= 1 else abs(1 / u - round(1 / u)) < 1e-6
        if not whole:
            raise ValueError(
                f"train.num_envs * train.updates_per_step = {u:g} must be a whole number "
                "or 1/k"
            )
        if self.update_unroll < 1:
            raise ValueError(f"train.update_unroll must be >= 1, got {self.update_unroll}")
        if self.learning_starts < 0:
            raise ValueError("train.learning_starts must be >= 0")
        if self.buffer_capacity < self.num_envs:
            raise ValueError("train.buffer_capacity must be >= train.num_envs")
        if self.chunk_steps < self.num_envs or self.chunk_steps % self.num_envs:
            raise ValueError(
                f"train.chunk_steps ({self.chunk_steps}) must be a positive multiple of "
                f"train.num_envs ({self.num_envs})"
            )


@struct.dataclass
class SeedState:
    """One independent run; in ``TrainState`` every leaf has a leading [S] axis."""

    sac: learner.SACState
    replay: ReplayBuffer
    env: State  # leaves [N, ...]
    done: jax.Array  # [N] bool, the episode ended: reset before the next step
    episode_return: jax.Array  # [N] GT return of the running episodes
    key: jax.Array  # [2] uint32, acting / resets / minibatches
    reward_params: Any  # the reward source's state (() for ground truth)


@struct.dataclass
class TrainState:
    seeds: SeedState  # leaves [S, ...]
    env_steps: jax.Array  # [] int32, environment steps per seed so far
    chunks: jax.Array  # [] int32, chunks done


EVAL_INITIAL_STATES = ("random", "training")


def shardings(state: Any) -> Any:
    """Every leaf's sharding: where a run keeps its state between programs."""
    return jax.tree.map(lambda x: x.sharding, state)


def keep_shardings(state: Any, layout: Any) -> Any:
    """``state`` with every leaf on its sharding in ``layout``; a leaf already there is
    returned as it is (no copy).

    A program that makes a value afresh (a new critic from a replicated key, a flag's
    ``zeros_like``) hands it back on the sharding XLA picks, which on a seed mesh is
    replicated; the chunk, compiled for seed-sharded leaves, would then compile again,
    and once more when it hands them back sharded. The RL-VLM-F loop puts the state
    back on the run's layout after those programs so that a run compiles one chunk.
    """
    return jax.tree.map(lambda x, s: x if x.sharding == s else jax.device_put(x, s),
                        state, layout)


class Trainer:
    """Builds and runs the training chunk for one task and configuration.

    ``reward_fn`` turns stored transitions into training rewards; ``reward_init(key)``
    makes one seed's ``reward_params`` (default: none).
    """

    def __init__(
        self,
        task: Any,
        sac_config: SACConfig,
        train_config: TrainConfig,
        reward_fn: RewardFn = rollout.gt_reward,
        reward_init: Callable[[jax.Array], Any] | None = None,
    ):
        sac_config.validate()
        train_config.validate()
        self.task = task
        self.sac_config = sac_config
        self.config = train_config
        self.reward_fn = reward_fn
        self.reward_init = reward_init or (lambda key: ())
        self._init_jit = jax.jit(self._init, static_argnums=1)
        self._chunk_jit = jax.jit(self.chunk, donate_argnums=0)
        self._compiled: dict[Any, Any] = {}
        self.evaluate_jit = jit_fast_compile(self.evaluate, static_argnums=(2, 3))

    def compiled_chunk(self, state: TrainState):
        """The chunk compiled (ahead of time, once per state shape) for ``state``;
        call it as ``state, metrics = compiled(state)`` (``state`` is donated)."""
        leaves, treedef = jax.tree.flatten(state)
        key = (treedef, tuple((x.shape, str(x.dtype), jax.typeof(x).weak_type,
                               getattr(x, "sharding", None))
                              for x in leaves))  # a sharded state compiles its own
        if key not in self._compiled:
            self._compiled[key] = self._chunk_jit.lower(state).compile()
        return self._compiled[key]

    @property
    def chunk_compiles(self) -> int:
        """How many chunk programs have been compiled (one per state shape/sharding)."""
        return len(self._compiled)

    # ------------------------------------------------------------------ state
    def init(self, key: jax.Array, num_seeds: int) -> TrainState:
        """Fresh state of ``num_seeds`` runs; seed ``i`` uses ``fold_in(key, i)``.

        Built under ``jit`` so that every leaf is its own buffer (the chunk donates
        them all)."""
        return self._init_jit(key, num_seeds)

    def _init(self, key: jax.Array, num_seeds: int) -> TrainState:
        keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(num_seeds))
        seeds = jax.vmap(self._init_seed)(keys)
        zero = jnp.zeros((), jnp.int32)
        return strongly_typed(TrainState(seeds=seeds, env_steps=zero, chunks=zero))

    def _init_seed(self, key: jax.Array) -> SeedState:
        k_sac, k_env, k_loop, k_reward = jax.random.split(key, 4)
        task, n = self.task, self.config.num_envs
        sac = learner.init(k_sac, task.observation_size, task.action_size, self.sac_config)
        # Placeholder environments, all marked done: the first iteration resets them
        # (so the reset is compiled once, inside the chunk, not here as well).
        env_shape = jax.eval_shape(jax.vmap(task.reset), rollout.reset_keys(k_env, n))
        env = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), env_shape)
        reward_params = self.reward_init(k_reward)
        return SeedState(
            sac=sac,
            replay=replay.init(rollout.transition_example(task, env_shape),
                               self.config.buffer_capacity),
            env=env,
            done=jnp.ones((n,), bool),
            episode_return=jnp.zeros((n,), jnp.float32),
            key=k_loop,
            reward_params=reward_params,
        )

    # ------------------------------------------------------------------ chunk
    def chunk(self, state: TrainState) -> tuple[TrainState, dict[str, jax.Array]]:
        """``chunk_steps`` environment steps per seed with their updates.

        Metrics are ``[S]`` arrays: means over the chunk (NaN where nothing happened,
        e.g. no episode ended or no update was made).
        """
        state, outs = jax.lax.scan(
            self._iteration, state, None, length=self.config.iterations_per_chunk
        )
        metrics = _reduce(outs, state.seeds, self.config.updates_per_iteration)
        return state.replace(chunks=state.chunks + 1), metrics

    def _iteration(self, state: TrainState, _):
        cfg = self.config
        keys = jax.vmap(lambda k: jax.random.split(k, 4))(state.seeds.key)  # [S, 4, 2]
        k_next, k_reset, k_act, k_update = (keys[:, i] for i in range(4))
        seeds = self._reset_finished(state.seeds.replace(key=k_next), k_reset)
        warm = state.env_steps < cfg.learning_starts
        seeds, trans, ep = vmap_seeds(self._act, in_axes=(0, 0, None))(seeds, k_act, warm)
        done = (trans.terminated + trans.truncated) > 0  # [S, N]
        seeds = seeds.replace(done=done, replay=vmap_seeds(replay.add)(seeds.replay, trans))
        iteration = state.env_steps // cfg.num_envs
        do_update = ~warm & (iteration % cfg.update_every == 0)
        sac, metrics = jax.lax.cond(
            do_update, self._updates, self._no_updates, seeds.sac, seeds.replay, k_update
        )
        out = {
            **metrics,
            "_updated": do_update,
            "_episodes": jnp.sum(done, axis=-1),
            "_return_sum": jnp.sum(jnp.where(done, ep["return"], 0.0), axis=-1),
            "_success_sum": jnp.sum(jnp.where(done, ep["success"], 0.0), axis=-1),
            "_reward_sum": jnp.sum(trans.reward, axis=-1),
            "_gt_reward_sum": jnp.sum(trans.gt_reward, axis=-1),
        }
        new_state = state.replace(
            seeds=seeds.replace(sac=sac), env_steps=state.env_steps + cfg.num_envs
        )
        return new_state, out

    def _reset_finished(self, seeds: SeedState, keys: jax.Array) -> SeedState:
        """Fresh random episodes where ``seeds.done``; skipped when no env finished
        (the predicate spans all seeds, so the branch is a real ``cond``)."""

        def reset(args):
            env, ret, done, k = args
            env = vmap_seeds(lambda e, d, kk: rollout.auto_reset(self.task, e, d, kk))(
                env, done, k
            )
            return env, jnp.where(done, 0.0, ret)

        env, ret = jax.lax.cond(
            jnp.any(seeds.done), reset, lambda a: a[:2],
            (seeds.env, seeds.episode_return, seeds.done, keys),
        )
        return seeds.replace(env=env, episode_return=ret, done=jnp.zeros_like(seeds.done))

    def _act(self, seed: SeedState, key: jax.Array, warm: jax.Array):
        """Acts in and steps one seed's environments (random actions while ``warm``)."""
        obs = seed.env.obs
        shape = obs.shape[:-1] + (self.task.action_size,)
        # A select, not a cond: the actor on N observations is cheap, and a GPU cond
        # costs a device-to-host sync of its predicate every iteration.
        k_random, k_policy = jax.random.split(key)
        action = jnp.where(
            warm,
            jax.random.uniform(k_random, shape, minval=-1.0, maxval=1.0),
            learner.sample_action(seed.sac, obs, k_policy),
        )
        env, trans = rollout.env_step(
            self.task, self.reward_fn, seed.reward_params, seed.env, action
        )
        ret = seed.episode_return + trans.gt_reward
        ep = {"return": ret, "success": env.info["success"].astype(jnp.float32)}
        return seed.replace(env=env, episode_return=ret), trans, ep

    def _updates(self, sac, buffer, key):
        """``updates_per_iteration`` sequential SAC updates of every seed."""
        return vmap_seeds(self._seed_updates)(sac, buffer, key)

    def _seed_updates(self, sac: learner.SACState, buffer: ReplayBuffer, key: jax.Array):
        """The iteration's updates in order. Unrolled, the gradient norms (a reduction
        per parameter leaf) are measured on its last update only: the unrolled copies
        are there anyway, and the norms cost ~7% of an update on a GPU. Rolled, every
        update measures them, so that the program holds a single copy of ``update``."""
        batch_size = self.sac_config.batch_size
        n = self.config.updates_per_iteration
        unroll = min(self.config.update_unroll, n)

        def one(sac, k, grad_norms):
            batch = replay.to_batch(replay.sample(buffer, k, batch_size))
            return learner.update(sac, batch, grad_norms=grad_norms)

        keys = jax.random.split(key, n)
        if unroll == 1:
            sac, metrics = jax.lax.scan(lambda s, k: one(s, k, True), sac, keys)
            return sac, jax.tree.map(jnp.mean, metrics)
        sac, metrics = jax.lax.scan(lambda s, k: one(s, k, False), sac, keys[:-1],
                                    unroll=unroll - 1)
        sac, last = one(sac, keys[-1], True)
        return sac, {k: (jnp.sum(metrics[k]) + v) / n if k in metrics else v
                     for k, v in last.items()}

    def _no_updates(self, sac, buffer, key):
        shapes = jax.eval_shape(self._updates, sac, buffer, key)[1]
        return sac, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, sac: learner.SACState, key: jax.Array, episodes: int,
                 initial_states: str = "random") -> dict:
        """Deterministic evaluation of every seed (``sac`` leaves [S, ...]): ``[S]``
        ``eval/return`` and ``eval/success_rate``; seed ``i`` uses ``fold_in(key, i)``.
        ``initial_states``: "random" (the task's evaluation variant) or "training"."""
        task = self.eval_task(initial_states)
        num_seeds = sac.step.shape[0]
        keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(num_seeds))
        return vmap_seeds(lambda s, k: rollout.evaluate(task, s, k, episodes))(sac, keys)

    def eval_task(self, initial_states: str = "random") -> Any:
        """The task evaluation episodes run on (see ``Task.evaluation_task``; an
        environment without one evaluates on itself)."""
        if initial_states not in EVAL_INITIAL_STATES:
            raise ValueError(f"initial_states must be one of {EVAL_INITIAL_STATES}, "
                             f"got {initial_states!r}")
        variant = getattr(self.task, "evaluation_task", None)
        return variant() if initial_states == "random" and variant else self.task


def _reduce(outs: dict[str, jax.Array], seeds: SeedState, per_iteration: int) -> dict:
    """Per-iteration outputs ``[K, S]`` -> chunk metrics ``[S]``."""
    nan = jnp.float32(jnp.nan)
    updated = outs["_updated"].astype(jnp.float32)[:, None]  # [K, 1]
    n_upd = jnp.sum(updated)
    metrics = {
        k: jnp.where(n_upd > 0, jnp.sum(v * updated, axis=0) / jnp.maximum(n_upd, 1), nan)
        for k, v in outs.items()
        if not k.startswith("_")
    }
    episodes = jnp.sum(outs["_episodes"], axis=0).astype(jnp.float32)
    per_episode = lambda x: jnp.where(episodes > 0, x / jnp.maximum(episodes, 1), nan)
    steps = outs["_reward_sum"].shape[0] * seeds.episode_return.shape[-1]
    metrics.update({
        "train/episodes": episodes,
        "train/episode_return": per_episode(jnp.sum(outs["_return_sum"], axis=0)),
        "train/episode_success": per_episode(jnp.sum(outs["_success_sum"], axis=0)),
        "train/reward": jnp.sum(outs["_reward_sum"], axis=0) / steps,
        "train/gt_reward": jnp.sum(outs["_gt_reward_sum"], axis=0) / steps,
        "train/updates": jnp.broadcast_to(n_upd * per_iteration, episodes.shape),
        "replay/size": seeds.replay.size.astype(jnp.float32),
    })
    return metrics


def strongly_typed(tree: Any) -> Any:
    """``tree`` with every leaf's dtype fixed (under ``jit``). A weakly typed leaf -- a
    Python scalar's dtype -- turns strong once a program computes with it, and every
    program that takes the state would then compile a second time for the new type."""
    return jax.tree.map(lambda x: jnp.asarray(x, x.dtype), tree)
