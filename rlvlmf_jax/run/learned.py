"""``rlvlmf train --reward learned``: an RL-VLM-F run with a run directory.

The same run directory as a GT-reward run (:mod:`rlvlmf_jax.run.loop`), plus:

* ``labels.sqlite``        -- the VLM oracles' label cache (paid answers survive crashes);
* ``label_accuracy.png``   -- labels correct / incorrect / unsure by progress gap;
* ``reward_alignment.png`` -- learned reward vs GT progress (trajectory and replay);
* ``labels.npz``, ``alignment.npz`` -- the numbers behind the two figures.

Checkpoints hold the whole training state -- reward ensemble, preference buffer and
PEBBLE statistics included -- plus the loop's counters. Before a checkpoint is
written, the sessions still in flight are waited for and learned, so a label that was
asked for is never lost by stopping the run (a VLM's answers are also in the cache).
"""

from __future__ import annotations

import functools
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from rlvlmf_jax import errors
from rlvlmf_jax.oracle import teachers
from rlvlmf_jax.pebble.core import no_feedback_problem
from rlvlmf_jax.pebble.loop import RLVLMF, LoopProgress, progress_bar_for
from rlvlmf_jax.run import config as cfg
from rlvlmf_jax.run import loop as gt_loop
from rlvlmf_jax.run import sharding
from rlvlmf_jax.run.checkpoint import Checkpointer
from rlvlmf_jax.run.logger import open_logger, summarize
from rlvlmf_jax.run.teacher import check_teacher, make_teacher, progress_span
from rlvlmf_jax.sac.divergence import DivergenceWatch

_LOOP_STREAM = 0x100F  # fold_in tag of the loop's keys (sessions, learning, resets)


def make_algo(config: cfg.RunConfig, task: Any | None = None) -> RLVLMF:
    if task is not None:
        return RLVLMF(task, config.sac, config.train, config.pebble)
    return _cached_algo(config.task, config.random_initial_states, gt_loop.env_key(config.env),
                        config.sac, config.train, config.pebble)


def abstract_state(algo: RLVLMF, config: cfg.RunConfig):
    """The training state's shapes (for restoring a checkpoint), computed, not built."""
    return jax.eval_shape(lambda k: algo.init(k, config.seeds)[0],
                          jax.random.PRNGKey(config.seed))


@functools.lru_cache(maxsize=2)
def _cached_algo(task_name: str, random_initial_states: bool, env: tuple, sac, train,
                 pebble) -> RLVLMF:
    task = gt_loop.make_task(task_name, random_initial_states, dict(env))
    return RLVLMF(task, sac, train, pebble)


def train_learned(config: cfg.RunConfig, run_dir: Path | str, *, resume: bool = False,
                  max_chunks: int | None = None, task: Any | None = None,
                  oracle: Any | None = None) -> gt_loop.RunResult:
    """Trains ``config`` (reward = learned) into ``run_dir``; see the module doc.
    ``oracle`` replaces the one ``config.oracle`` describes (tests, custom teachers)."""
    t_start = time.perf_counter()
    run_dir = Path(run_dir)
    if oracle is None:  # a bad teacher setting fails before the run directory exists
        check_teacher(config.oracle, config.pebble.feedback)
        check_processes(config.oracle)
    problem = no_feedback_problem(config.train, config.pebble, config.steps)
    if problem:
        errors.note(f"warning: {problem}")
    algo = make_algo(config, task)
    gt_loop._prepare_dir(run_dir, config, resume, algo.trainer)
    ckpt = Checkpointer(run_dir / "checkpoints", keep=config.log.keep_checkpoints)
    key = jax.random.PRNGKey(config.seed)
    k_loop = jax.random.fold_in(key, _LOOP_STREAM)
    restored = ckpt.restore_latest(abstract_state(algo, config)) if resume else None
    meta = None
    if restored is not None:
        _, state, meta = restored
        progress = LoopProgress.from_dict(meta["loop"])
    else:
        state, progress = algo.init(key, config.seeds)
    state = sharding.shard_seeds(state, config.seeds)  # over every device; none on one
    logger = open_logger(run_dir, config.log.tensorboard,
                         resume_step=progress.env_steps if resume else None)
    oracle = oracle if oracle is not None else make_teacher(config.oracle, algo.task, run_dir,
                                                            config.seed, config.pebble.feedback)
    if restored is not None and not teachers.set_random_state(oracle, meta.get("teacher_rng")):
        errors.note(f"{type(oracle).__name__} cannot take the checkpoint's teacher random "
                    "stream: its labels from here on differ from an unstopped run's")
    pipeline = algo.pipeline(oracle, config.oracle.synchronous, progress)
    if restored is not None:
        pipeline.restore_tallies(meta.get("label_tallies"))
    bar = progress_bar_for(config.steps, config.log.progress, progress.env_steps,
                           f"{config.task} learned/{config.oracle.kind} x{config.seeds}")
    watch = DivergenceWatch.resumed(config.seeds, meta)
    final_eval: dict[str, np.ndarray] = {}
    chunks, first_chunk_s = 0, None
    precompiling = algo.precompile(state, progress, config.steps)
    try:
        while progress.env_steps < config.steps and (max_chunks is None or chunks < max_chunks):
            t0 = time.perf_counter()
            before = progress.env_steps
            state, metrics = algo.advance(state, progress, pipeline, k_loop, config.steps)
            chunks += 1
            last = progress.env_steps >= config.steps
            save = gt_loop._due(config.log.checkpoint_every, before, progress.env_steps, last)
            if save or last:  # nothing in flight is lost by stopping here
                state, learned = algo.absorb(state, pipeline, k_loop, progress.env_steps, True)
                metrics.update(learned)
            scalars = _timings(config, metrics, time.perf_counter() - t0)
            first_chunk_s = first_chunk_s or scalars["time/wall_s"]
            if gt_loop._due(config.eval.every, before, progress.env_steps, last):
                t0 = time.perf_counter()
                ev = algo.evaluate(state, gt_loop.eval_key(config, progress.env_steps),
                                   config.eval.episodes, config.eval.initial_states)
                metrics.update(ev)
                scalars["time/eval_s"] = time.perf_counter() - t0
                final_eval = {k: v for k, v in metrics.items() if k.startswith("eval/")}
            per_seed, run_wide = _split(metrics)
            logger.log(progress.env_steps, per_seed, {**run_wide, **scalars})
            watch.check(state.seeds.sac, progress.env_steps)  # raises when every seed diverged
            algo.check_q(watch, metrics, progress)
            if save:
                ckpt.save(progress.env_steps, state, {"loop": progress.to_dict(),
                                                      "teacher_rng": teachers.random_state(oracle),
                                                      "label_tallies": pipeline.tallies(),
                                                      **watch.summary()})
            _advance(bar, config, pipeline, metrics, scalars)
        analysis = {}
        if progress.env_steps >= config.steps and not final_eval:  # a finished run, resumed
            final_eval = algo.evaluate(state, gt_loop.eval_key(config, progress.env_steps),
                                       config.eval.episodes, config.eval.initial_states)
        if progress.env_steps >= config.steps:
            from rlvlmf_jax.run import analysis as an

            analysis = an.write_analysis(run_dir, algo, state, k_loop,
                                         f"{config.task}, oracle {config.oracle.kind}",
                                         progress_span(config.oracle, algo.task))
            logger.log(progress.env_steps, {}, analysis)
    finally:
        if precompiling is not None:
            precompiling.shutdown(wait=False, cancel_futures=True)
        bar.close()
        logger.close()
        ckpt.close()
        pipeline.close()
    wall_s = time.perf_counter() - t_start
    if progress.env_steps >= config.steps:
        gt_loop._write_summary(run_dir, final_eval, wall_s, first_chunk_s or 0.0,
                               progress.env_steps, {**pipeline.stats(), **analysis,
                                                    "seeds_on": sharding.describe(state),
                                                    **watch.summary()})
    return gt_loop.RunResult(run_dir, state, final_eval, wall_s, first_chunk_s or 0.0,
                             progress.env_steps)


def processes_problem(teacher) -> str:
    """Why ``teacher`` cannot label this run ("" if it can). A run over several
    processes labels its pairs in every process, so each must give the same labels at
    the same boundary: a scripted teacher, synchronously."""
    if jax.process_count() == 1 or (teacher.kind in ("gt", "simulated-vlm")
                                    and teacher.synchronous):
        return ""
    return (f"a run over {jax.process_count()} processes labels in each of them: it needs "
            "a scripted teacher (oracle.kind gt or simulated-vlm) with "
            f"oracle.synchronous=true, not oracle.kind={teacher.kind} with "
            f"oracle.synchronous={str(teacher.synchronous).lower()}")


def check_processes(teacher) -> None:
    """:func:`processes_problem` as a one-line ``ConfigError``."""
    if problem := processes_problem(teacher):
        raise cfg.ConfigError(problem)


def _split(metrics: dict[str, Any]) -> tuple[dict[str, Any], dict[str, float]]:
    """Per-seed device arrays, and the run-wide host numbers (label pipeline, timings)."""
    run_wide = {k: v for k, v in metrics.items() if isinstance(v, (float, int))}
    return {k: v for k, v in metrics.items() if k not in run_wide}, run_wide


def _timings(config: cfg.RunConfig, metrics: dict, dt: float) -> dict[str, float]:
    steps = config.seeds * config.train.chunk_steps
    chunk_s = float(metrics.get("time/chunk_s", dt))
    return {"time/wall_s": dt, "time/chunk_s": chunk_s,
            "time/env_steps_per_s": steps / dt,  # everything between chunks included
            "time/device_env_steps_per_s": steps / chunk_s}  # the compiled chunk alone


def _advance(bar, config: cfg.RunConfig, pipeline, metrics: dict, scalars: dict) -> None:
    post = {"sps": f"{scalars['time/env_steps_per_s']:.0f}", "labels": pipeline.sent_per_seed}
    for key, short in (("reward/spearman_gt", "rho"), ("eval/success_rate", "succ")):
        if key in metrics:
            post[short] = f"{summarize(metrics[key])[0]:.2f}"
    bar.set_postfix(post, refresh=False)
    bar.update(config.train.chunk_steps)
