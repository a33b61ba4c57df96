"""The host loop of a training run: compile once, then chunk, log, evaluate, save.

Everything numerical happens inside the compiled chunk
(:meth:`rlvlmf_jax.sac.training.Trainer.chunk`); this loop only moves a few scalars
per chunk to the host, writes them, evaluates and checkpoints at chunk boundaries.

Run directory::

    RUN_DIR/
      config.json          resolved RunConfig (+ "_about": task, versions, device)
      metrics.jsonl        one record per chunk (train metrics, timings, evaluations)
      tb/                  TensorBoard event files of the same records
      checkpoints/<step>/  orbax checkpoints of the full TrainState (step = env steps)
      summary.json         final evaluation, wall and compile times
      eval/                written by `rlvlmf eval` (episodes.gif, learning_curve.png)
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from rlvlmf_jax import multihost
from rlvlmf_jax.run import config as cfg
from rlvlmf_jax.run import sharding
from rlvlmf_jax.run.checkpoint import Checkpointer
from rlvlmf_jax.run.logger import open_logger, summarize
from rlvlmf_jax.sac import divergence
from rlvlmf_jax.sac.rollout import REWARD_SOURCES
from rlvlmf_jax.sac.training import Trainer, TrainState

EVAL_STREAM = 0x5EED_E7A1  # fold_in tag of the evaluation keys
RESUMABLE = ("steps", "eval.", "log.")  # keys a resumed run may change


@dataclasses.dataclass
class RunResult:
    run_dir: Path
    state: TrainState
    final_eval: dict[str, np.ndarray]  # [S] per metric
    wall_s: float  # this call, compile included
    compile_s: float  # the training chunk's
    env_steps: int
    # from the call to the chunk's compile: set-up, restore, init; nan where not measured
    # (the learned loop, whose compile_s is its first chunk, compile and run together)
    startup_s: float = math.nan


def make_trainer(config: cfg.RunConfig, task: Any | None = None) -> Trainer:
    """The trainer of ``config``; without an explicit ``task``, trainers (and so their
    compiled programs) are shared by runs of the same task and learner settings."""
    if config.reward not in REWARD_SOURCES:
        raise cfg.ConfigError(f"reward {config.reward!r} has no SAC-only trainer")
    if task is not None:
        return Trainer(task, config.sac, config.train, REWARD_SOURCES[config.reward])
    return _cached_trainer(config.task, config.random_initial_states, env_key(config.env),
                           config.reward, config.sac, config.train)


@functools.lru_cache(maxsize=4)
def _cached_trainer(task_name: str, random_initial_states: bool, env: tuple, reward: str,
                    sac, train) -> Trainer:
    task = make_task(task_name, random_initial_states, dict(env))
    return Trainer(task, sac, train, REWARD_SOURCES[reward])


def env_key(env: dict[str, Any]) -> tuple:
    """``config.env`` as a hashable cache key (TOML lists become tuples)."""
    freeze = lambda v: tuple(map(freeze, v)) if isinstance(v, (list, tuple)) else v  # noqa: E731
    return tuple(sorted((k, freeze(v)) for k, v in env.items()))


def make_task(task_name: str, random_initial_states: bool = False,
              env: dict[str, Any] | None = None) -> Any:
    """The training task: ``random_initial_states`` reaches tasks with fixed initial
    states (``Task.fixed_initial_states``: the MetaWorld ones); the others are random
    anyway. ``env`` holds constructor arguments (``config.env``); a value the task
    refuses is a one-line ConfigError."""
    from rlvlmf_jax import envs

    cls = envs.task_class(task_name)
    kwargs = dict(env or {})
    if random_initial_states and getattr(cls, "fixed_initial_states", False):
        kwargs["randomize"] = True
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as err:
        if not env:
            raise
        raise cfg.ConfigError(f"env: {err}") from None


def eval_key(config: cfg.RunConfig, env_steps: int) -> jax.Array:
    """Evaluation keys depend on the seed and the step only, never on the state."""
    base = jax.random.fold_in(jax.random.PRNGKey(config.seed), EVAL_STREAM)
    return jax.random.fold_in(base, env_steps)


def abstract_state(trainer: Trainer, config: cfg.RunConfig) -> TrainState:
    return jax.eval_shape(lambda k: trainer.init(k, config.seeds), jax.random.PRNGKey(config.seed))


def _due(every: int, before: int, after: int, last: bool) -> bool:
    return last or (every > 0 and after // every > before // every)


def _about(trainer: Trainer) -> dict[str, Any]:
    describe = getattr(trainer.task, "describe", None)
    return {
        "task": describe() if describe else {},
        "device": jax.devices()[0].device_kind,
        "devices": jax.device_count(),
        "processes": jax.process_count(),
        "jax": jax.__version__,
        "argv": sys.argv,
    }


def _check_new_dir(run_dir: Path) -> None:
    """A new run goes into a new or empty directory, so that its config, metrics and
    checkpoints are never mixed into a folder of other files (``--out .`` in a project)."""
    if run_dir.exists() and not run_dir.is_dir():
        raise cfg.ConfigError(f"{run_dir} is a file, not a run directory")
    if run_dir.is_dir() and any(run_dir.iterdir()):
        raise cfg.ConfigError(f"{run_dir} is not empty and holds no run (no config.json); "
                              "pass a new or empty directory")


def _prepare_dir(run_dir: Path, config: cfg.RunConfig, resume: bool, trainer: Trainer):
    sharding.check_seeds(config.seeds)
    path = run_dir / "config.json"
    if resume:
        saved = cfg.load(path)
        changed = [k for k in cfg.diff(saved, config) if not k.startswith(RESUMABLE)]
        if changed:
            raise cfg.ConfigError(
                f"--resume: the config differs from {path} in {', '.join(changed)}"
            )
        check_not_past(config, run_dir)
    elif path.exists():
        raise cfg.ConfigError(f"{run_dir} already holds a run; pass --resume to continue it")
    else:
        _check_new_dir(run_dir)
    multihost.barrier("rlvlmf: run directory checked")  # before process 0 writes to it
    if multihost.is_primary():
        try:
            run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise cfg.ConfigError(f"cannot make the run directory {run_dir}: {e.strerror}") from e
        cfg.save(config, path, _about(trainer))
    multihost.barrier("rlvlmf: run directory made")


def train(
    config: cfg.RunConfig,
    run_dir: Path | str,
    *,
    resume: bool = False,
    max_chunks: int | None = None,
    task: Any | None = None,
) -> RunResult:
    """Trains ``config`` into ``run_dir``; with ``resume`` continues from its newest
    checkpoint. ``max_chunks`` stops this call early (as if interrupted there);
    ``task`` overrides the registry lookup of ``config.task``. A learned-reward
    config runs RL-VLM-F (:func:`rlvlmf_jax.run.learned.train_learned`). Resuming a
    finished run (killed before summary.json, say) evaluates its final checkpoint again,
    with the same keys, so the summary keeps the final evaluation."""
    if config.reward == "learned":
        from rlvlmf_jax.run.learned import train_learned

        return train_learned(config, run_dir, resume=resume, max_chunks=max_chunks, task=task)
    t_start = time.perf_counter()
    run_dir = Path(run_dir)
    trainer = make_trainer(config, task)
    _prepare_dir(run_dir, config, resume, trainer)
    ckpt = Checkpointer(run_dir / "checkpoints", keep=config.log.keep_checkpoints)
    restored = ckpt.restore_latest(abstract_state(trainer, config)) if resume else None
    meta = None
    if restored is not None:
        _, state, meta = restored
    else:
        state = trainer.init(jax.random.PRNGKey(config.seed), config.seeds)
    state = sharding.shard_seeds(state, config.seeds)  # over every device; none on one
    env_steps = int(state.env_steps)
    logger = open_logger(run_dir, config.log.tensorboard, resume_step=env_steps if resume else None)

    t0 = time.perf_counter()
    startup_s = t0 - t_start
    chunk = trainer.compiled_chunk(state)
    compile_s = time.perf_counter() - t0
    evaluate = trainer.evaluate_jit
    logger.log(env_steps, {}, {"time/compile_s": compile_s})

    bar = _progress(config, env_steps)
    watch = divergence.DivergenceWatch.resumed(config.seeds, meta)
    final_eval: dict[str, np.ndarray] = {}
    chunks_done = 0

    def more() -> bool:
        return env_steps < config.steps and (max_chunks is None or chunks_done < max_chunks)

    def launch(state: TrainState):
        """Queues a chunk and the divergence check of its parameters; waits for nothing."""
        state, metrics = chunk(state)
        return state, metrics, divergence.finite_per_seed(state.seeds.sac)

    ready = time.perf_counter()  # when the device last had this loop's attention
    pending = launch(state) if more() else None
    try:
        while pending is not None:
            state, metrics, finite = pending
            before, env_steps = env_steps, env_steps + config.train.chunk_steps
            chunks_done += 1
            last = env_steps >= config.steps
            evaluating = _due(config.eval.every, before, env_steps, last)
            saving = _due(config.log.checkpoint_every, before, env_steps, last)
            # Between plain boundaries the next chunk is queued before this one's
            # metrics are read, so the device never idles while the host logs.
            # Evaluations and checkpoints read the state first (the chunk donates it).
            pipelined = more() and not (evaluating or saving)
            pending = launch(state) if pipelined else None
            metrics = multihost.to_host(metrics)
            now = time.perf_counter()
            dt, ready = now - ready, now
            scalars = _timings(config, metrics, dt)
            if evaluating:
                t0 = time.perf_counter()
                ev = evaluate(state.seeds.sac, eval_key(config, env_steps), config.eval.episodes,
                              config.eval.initial_states)
                metrics.update(multihost.to_host(ev))
                scalars["time/eval_s"] = time.perf_counter() - t0
                final_eval = {k: v for k, v in metrics.items() if k.startswith("eval/")}
            logger.log(env_steps, metrics, scalars)
            watch.check_finite(finite, env_steps)  # raises when every seed diverged
            if saving:
                ckpt.save(env_steps, state, {"chunks": int(state.chunks), **watch.summary()})
            if not pipelined and more():
                ready = time.perf_counter()
                pending = launch(state)
            _advance(bar, config.train.chunk_steps, metrics, scalars)
        if env_steps >= config.steps and not final_eval:  # a finished run, resumed
            final_eval = multihost.to_host(evaluate(
                state.seeds.sac, eval_key(config, env_steps), config.eval.episodes,
                config.eval.initial_states))
    finally:
        bar.close()
        logger.close()
        ckpt.close()
    wall_s = time.perf_counter() - t_start
    if env_steps >= config.steps:
        _write_summary(run_dir, final_eval, wall_s, compile_s, env_steps,
                       {"startup_s": startup_s, "seeds_on": sharding.describe(state),
                        **watch.summary()})
    return RunResult(run_dir, state, final_eval, wall_s, compile_s, env_steps, startup_s)


def check_not_past(config: cfg.RunConfig, run_dir: Path) -> None:
    """A resume may stop where its newest checkpoint is, not before it (that run's
    summary would describe more steps than its config); checked before the resume
    rewrites config.json."""
    folder = run_dir / "checkpoints"
    steps = [int(p.name) for p in folder.iterdir() if p.name.isdigit()] if folder.is_dir() else []
    if steps and max(steps) > config.steps:
        raise cfg.ConfigError(
            f"--resume: the newest checkpoint in {folder} is at step {max(steps)}, past "
            f"--steps {config.steps}; pass --steps {max(steps)} or more")


def _timings(config: cfg.RunConfig, metrics: dict, dt: float) -> dict[str, float]:
    seeds, steps = config.seeds, config.train.chunk_steps
    updates = float(np.nanmean(metrics.get("train/updates", np.zeros(1))))
    return {
        "time/chunk_s": dt,
        "time/env_steps_per_s": seeds * steps / dt,  # all seeds together
        "time/updates_per_s": seeds * updates / dt,
    }


def _progress(config: cfg.RunConfig, initial: int):
    from rlvlmf_jax.pebble.loop import progress_bar_for

    return progress_bar_for(config.steps, config.log.progress, initial,
                            f"{config.task} {config.reward} x{config.seeds}")


def _advance(bar, steps: int, metrics: dict, scalars: dict) -> None:
    post = {"sps": f"{scalars['time/env_steps_per_s']:.0f}"}
    for key, short in (("train/episode_return", "ret"), ("eval/success_rate", "succ")):
        if key in metrics:
            mean, _, _ = summarize(metrics[key])
            post[short] = f"{mean:.3g}"
    bar.set_postfix(post, refresh=False)
    bar.update(steps)


def _write_summary(run_dir: Path, final_eval: dict, wall_s: float, compile_s: float, steps: int,
                   extra: dict[str, float] | None = None):
    if not multihost.is_primary():  # process 0 writes the run's files
        return
    out: dict[str, Any] = {"env_steps": steps, "wall_s": wall_s, "compile_s": compile_s,
                           **(extra or {})}
    for key, values in final_eval.items():
        mean, stderr, per_seed = summarize(values)
        out[key] = {"mean": mean, "stderr": stderr, "per_seed": per_seed}
    (run_dir / "summary.json").write_text(json.dumps(out, indent=2) + "\n")
