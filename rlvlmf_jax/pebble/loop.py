"""The host loop of an RL-VLM-F run: chunks on the device, labels on a host thread.

Phases per seed (PEBBLE, the paper's Algorithm 1):

1. ``train.learning_starts`` seed steps with random actions;
2. ``pebble.unsup_steps`` steps of unsupervised pre-training on the k-NN
   state-entropy reward (the replay is relabelled with it after every chunk);
3. from then on every ``pebble.session_every`` steps a feedback session sends
   ``pebble.queries_per_session`` pairs per seed to the oracle. Labels that came back
   are stored, the reward ensemble is fitted, and the whole replay is relabelled,
   before the next chunk. Once the first labels are learned the critic is reset (as
   PEBBLE does: reward first, then the reset), and SAC trains on the learned reward;
   until then -- one more chunk with an asynchronous teacher -- pre-training goes on.

Nothing here waits on the oracle unless ``synchronous`` is set (tests): a session's
labels are made while the next chunk trains and enter at the boundary after it, or at
the first one after that where they are back.

:meth:`RLVLMF.run` is the whole loop in one call; :meth:`RLVLMF.advance` is one chunk
of it, for hosts that log, evaluate and checkpoint in between
(:mod:`rlvlmf_jax.run.learned`). Every random key is derived from the run's key and
the step count, so a run resumed from a checkpoint draws the same keys as one that was
never stopped.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import time
from typing import Any

import jax
import numpy as np

from rlvlmf_jax import errors, multihost
from rlvlmf_jax import reward as rwd
from rlvlmf_jax._batching import vmap_seeds
from rlvlmf_jax.oracle.base import Oracle
from rlvlmf_jax.pebble.core import PebbleConfig, PebbleProgram, check_schedule
from rlvlmf_jax.pebble.labelling import LabelPipeline
from rlvlmf_jax.pebble.preferences import LabelledPairs
from rlvlmf_jax.pebble.scores import ScorePipeline, ScoreProgram
from rlvlmf_jax.sac.config import SACConfig
from rlvlmf_jax.sac.divergence import DivergenceWatch
from rlvlmf_jax.sac.training import Trainer, TrainConfig, TrainState, keep_shardings, shardings

ALIGNMENT_FRAMES = 256  # held-out replay frames for the reward-vs-progress correlation
_LEARN, _QUERY, _RESET, _ALIGN, _REFRESH = range(5)  # fold_in tags of the per-boundary keys


@dataclasses.dataclass
class LoopProgress:
    """The host-side counters of a run (what a checkpoint keeps besides the state)."""

    env_steps: int = 0
    next_session: int = 0
    critic_reset: bool = False
    labels_sent: int = 0  # per seed, sessions in flight included

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LoopProgress:
        return cls(**{f.name: data[f.name] for f in dataclasses.fields(cls)})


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
        check_schedule(train, pebble)
        self.task, self.train_config, self.config = task, train, pebble
        program = ScoreProgram if pebble.feedback == "score" else PebbleProgram
        self.program = program(task, pebble, train.buffer_capacity)
        self.trainer = Trainer(task, sac, train, self.program.chunk_reward,
                               self.program.reward_init)
        self.refresh = jax.jit(self.program.refresh_intrinsic, donate_argnums=0)
        self.learn = jax.jit(self.program.learn, donate_argnums=0)
        self.queries = jax.jit(self.program.queries)
        self.reset_critic = jax.jit(self.program.reset_critic, donate_argnums=0)
        self.alignment = jax.jit(self._alignment)

    @property
    def pretrain_end(self) -> int:
        return self.train_config.learning_starts + self.config.unsup_steps

    def _pretraining_over(self, progress: LoopProgress, pipeline: LabelPipeline) -> bool:
        """PEBBLE learns the reward from the first labels, relabels the replay and only
        then resets the critic. While the first session is still out (an asynchronous
        teacher labels it beside the next chunk), pre-training goes on; with no labels
        on the way (budget 0, or all learned before a resume) it ends at pretrain_end."""
        return progress.env_steps >= self.pretrain_end and (
            pipeline.sessions_returned > 0 or pipeline.in_flight == 0)

    # ------------------------------------------------------------------ pieces
    def init(self, key: jax.Array, seeds: int) -> tuple[TrainState, LoopProgress]:
        state = self.trainer.init(key, seeds)
        if self.pretrain_end == 0:  # no seed or pre-training steps: learned reward at once
            state = self.program.end_pretraining(state)  # and no critic to reset
        return state, LoopProgress(next_session=self.pretrain_end,
                                   critic_reset=self.pretrain_end == 0)

    def pipeline(self, oracle: Oracle, synchronous: bool = False,
                 progress: LoopProgress | None = None) -> LabelPipeline:
        c = self.config
        kind = ScorePipeline if c.feedback == "score" else LabelPipeline
        pipe = kind(oracle, c.budget, c.queries_per_session, synchronous)
        if progress is not None:
            pipe.sent_per_seed = progress.labels_sent  # a resumed run's spent budget
        return pipe

    def precompile(self, state: TrainState, progress: LoopProgress,
                   steps: int) -> concurrent.futures.Executor | None:
        """Starts compiling, on background threads, the programs between chunks that a
        run at ``progress`` has still to call before ``steps``: the intrinsic refresh
        while pre-training, the critic reset if the run gets past pre-training, and
        the queries, the fit with its relabel and the alignment if a session is still
        to come. Their compiles then overlap the first chunk's instead of stopping the
        run at the boundaries that first call them (on an H200 those held 71 s of a
        1M-step run's 143 s of start-up; on an H100 this took 27 s off it,
        ``benchmarks/RESULTS.md``). The jitted functions find the executables in JAX's
        compile cache and only retrace. Returns the pool, for the caller to shut down;
        ``None`` if there is nothing to compile, over several devices (where the
        arguments' shardings are the run's to choose), or with ``pebble.precompile``
        off. A compile that fails here is noted and left to the call."""
        if (jax.device_count() > 1 or not self.config.precompile
                or progress.env_steps >= steps):
            return None
        state = _abstract(state)
        key = _abstract(jax.random.fold_in(jax.random.PRNGKey(0), 0))
        plain = lambda: (state, key)  # noqa: E731  (most programs take these two)
        jobs = []  # (program, what makes its example arguments, on the worker)
        if not progress.critic_reset:
            jobs.append((self.refresh, plain))
            if steps > self.pretrain_end:
                jobs.append((self.reset_critic, plain))
        if progress.next_session < steps and progress.labels_sent < self.config.budget:
            jobs += [(self.queries, plain),
                     (self.learn, lambda: (state, self._example_pairs(state, key), key)),
                     (self.alignment, plain)]
        if not jobs:
            return None
        pool = concurrent.futures.ThreadPoolExecutor(max_workers=2,
                                                     thread_name_prefix="precompile")
        for fn, make_args in jobs:
            pool.submit(_compile_quietly, fn, make_args)
        return pool

    def _example_pairs(self, state: Any, key: Any) -> LabelledPairs:
        """The shapes of a session's labels as the pipeline hands them to ``learn``:
        the queries' frames, and host arrays of labels, progress and mask."""
        shown = jax.eval_shape(self.queries, state, key)
        seeds, m = shown.progress_0.shape[:2]
        label = (seeds, m, 2) if self.config.feedback == "score" else (seeds, m)
        return LabelledPairs(
            shown.frames_0, shown.frames_1, jax.ShapeDtypeStruct(label, np.float32),
            *(jax.ShapeDtypeStruct((seeds, m), t) for t in (np.float32, np.float32, bool)))

    def _alignment(self, state: TrainState, key: jax.Array):
        """Learned reward and GT progress of random stored frames, per seed."""

        def seed(s, k):
            rows = jax.random.randint(k, (ALIGNMENT_FRAMES,), 0, jax.numpy.maximum(s.replay.size, 1))
            frames = jax.tree.map(lambda x: x[rows], s.replay.data.next_frame)
            return self.program.frame_reward(s.reward_params, frames), self.program.progress(frames)

        keys = jax.random.split(key, state.seeds.sac.step.shape[0])
        return vmap_seeds(seed)(state.seeds, keys)

    def absorb(self, state: TrainState, pipeline: LabelPipeline, key: jax.Array,
               env_steps: int, wait: bool = False) -> tuple[TrainState, dict[str, Any]]:
        """Learns from the sessions whose labels are back (all in flight with ``wait``):
        store, fit, relabel the replay; then the reward-vs-GT rank correlation.
        Where several sessions come back at once, the fit's work (epochs, updates) is
        summed over them and the rest is the last fit's, which saw every label."""
        metrics: dict[str, Any] = {}
        layout = shardings(state)
        boundary = jax.random.fold_in(key, env_steps)
        for i, pairs in enumerate(pipeline.drain() if wait else pipeline.collect()):
            k = jax.random.fold_in(jax.random.fold_in(boundary, _LEARN), i)
            state, learned = self.learn(state, pairs, k)
            state = keep_shardings(state, layout)
            metrics = merge_fits(metrics, multihost.to_host(learned))
        if metrics:
            k = jax.random.fold_in(boundary, _ALIGN)
            reward, progress = multihost.to_host(self.alignment(state, k))
            metrics["reward/spearman_gt"] = np.array(
                [rwd.spearman(r, p) for r, p in zip(reward, progress)])
        return state, metrics

    def advance(self, state: TrainState, progress: LoopProgress, pipeline: LabelPipeline,
                key: jax.Array, total_steps: int) -> tuple[TrainState, dict[str, Any]]:
        """One chunk: absorb returned labels (and, once the first are learned, reset the
        critic), train, then whatever this boundary holds (intrinsic refresh, a feedback
        session). Updates ``progress``.
        The state leaves on the shardings it came in on (see ``keep_shardings``)."""
        layout = shardings(state)
        state, metrics = self.absorb(state, pipeline, key, progress.env_steps)
        if not progress.critic_reset and self._pretraining_over(progress, pipeline):
            boundary = jax.random.fold_in(key, progress.env_steps)
            state = self.reset_critic(state, jax.random.fold_in(boundary, _RESET))
            state = keep_shardings(state, layout)  # a fresh critic comes back replicated
            progress.critic_reset = True
        pretraining = not progress.critic_reset
        t0 = time.perf_counter()
        state, chunk_metrics = self.trainer.compiled_chunk(state)(state)
        metrics.update(multihost.to_host(chunk_metrics))
        chunk_s = time.perf_counter() - t0
        progress.env_steps += self.train_config.chunk_steps
        boundary = jax.random.fold_in(key, progress.env_steps)
        if pretraining:
            state = keep_shardings(self.refresh(state, jax.random.fold_in(boundary, _REFRESH)),
                                   layout)
        if progress.next_session <= progress.env_steps < total_steps:  # none at the very end
            progress.next_session += self.config.session_every
            q = self.queries(state, jax.random.fold_in(boundary, _QUERY))
            shown = multihost.spread_gathered((q.images_0, q.images_1, q.progress_0,
                                               q.progress_1))
            pipeline.send(q.frames_0, q.frames_1, *shown)
        progress.labels_sent = pipeline.sent_per_seed
        metrics.update(pipeline.stats())
        metrics["time/chunk_s"] = chunk_s
        return state, metrics

    def check_q(self, watch: DivergenceWatch, metrics: dict[str, Any],
                progress: LoopProgress) -> None:
        """Has ``watch`` note a critic whose mean Q no learned reward can reach (from
        the critic reset on; pre-training's k-NN reward has no bound)."""
        if progress.critic_reset and "critic/q" in metrics:
            watch.check_q(metrics["critic/q"], self.program.reward_bound,
                          self.trainer.sac_config.discount, progress.env_steps)

    def evaluate(self, state: TrainState, key: jax.Array, episodes: int,
                 initial_states: str = "random") -> dict[str, np.ndarray]:
        return multihost.to_host(
            self.trainer.evaluate_jit(state.seeds.sac, key, episodes, initial_states))

    # ------------------------------------------------------------------ all of it
    def run(self, oracle: Oracle, *, seeds: int, steps: int, seed: int = 0,
            eval_episodes: int = 10, synchronous: bool = False, logger: Any = None,
            progress_bar: bool = True) -> RLVLMFResult:
        """Trains ``seeds`` runs for ``steps`` environment steps each."""
        t_start = time.perf_counter()
        key = jax.random.PRNGKey(seed)
        k_init, k_loop = jax.random.split(key)
        state, progress = self.init(k_init, seeds)
        pipeline = self.pipeline(oracle, synchronous)
        history: list[dict[str, Any]] = []
        watch = DivergenceWatch(seeds)
        bar = progress_bar_for(steps, progress_bar)
        precompiling = self.precompile(state, progress, steps)
        try:
            while progress.env_steps < steps:
                state, metrics = self.advance(state, progress, pipeline, k_loop, steps)
                history.append({"step": progress.env_steps, **metrics})
                watch.check(state.seeds.sac, progress.env_steps)  # raises: none left
                self.check_q(watch, metrics, progress)
                if logger is not None:
                    logger.log(progress.env_steps, metrics)
                bar.update(self.train_config.chunk_steps)
                bar.set_postfix(labels=pipeline.sent_per_seed, refresh=False)
            # labels still in flight are paid for: keep them
            state, _ = self.absorb(state, pipeline, k_loop, progress.env_steps, wait=True)
            final_eval = self.evaluate(state, jax.random.fold_in(key, 1), eval_episodes)
        finally:
            if precompiling is not None:
                precompiling.shutdown(wait=False, cancel_futures=True)
            bar.close()
            pipeline.close()
        return RLVLMFResult(state, history, final_eval, dict(pipeline.stats()),
                            time.perf_counter() - t_start)


def _abstract(tree: Any) -> Any:
    """Shapes and dtypes of ``tree``, and the sharding of each leaf committed to one.

    An uncommitted array (what ``jit`` hands back from uncommitted inputs, the usual
    one-device run) lowers without a sharding, a committed one (restored from a
    checkpoint) with its own; a mismatch would compile a program no call uses."""
    def one(x):
        committed = getattr(x, "committed", False)
        return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding if committed else None)

    return jax.tree.map(one, tree)


def _compile_quietly(fn: Any, make_args: Any) -> None:
    try:
        fn.lower(*make_args()).compile()
    except Exception as err:  # the run's own call compiles it again and raises
        errors.note(f"warning: precompiling {getattr(fn, '__name__', fn)} failed "
                    f"({type(err).__name__}: {err}); it compiles when first called")


_SUMMED_OVER_FITS = ("reward/epochs", "reward/updates", "reward/sessions_learned")


def merge_fits(earlier: dict[str, Any], fit: dict[str, Any]) -> dict[str, Any]:
    """One boundary's metrics from ``earlier`` fits and one more: work adds up, the
    rest (accuracy, loss, label counts) is the newest fit's."""
    fit = {**fit, "reward/sessions_learned": 1}  # the same sessions for every seed
    merged = {**earlier, **fit}
    for name in _SUMMED_OVER_FITS:
        if name in earlier and name in fit:
            merged[name] = earlier[name] + fit[name]
    return merged


def progress_bar_for(total: int, enabled: bool, initial: int = 0, desc: str = "rl-vlm-f"):
    """A run's progress bar; shown by process 0 alone in a run over several."""
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, unit="step", unit_scale=True,
                disable=not (enabled and multihost.is_primary()), dynamic_ncols=True,
                desc=desc)
