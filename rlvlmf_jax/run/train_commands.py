"""``rlvlmf train`` and ``rlvlmf eval``.

::

    rlvlmf train TASK [--reward gt|sparse|learned] [--oracle KIND] [--seeds N]
                 [--steps N] [--config PRESET] [--out RUN_DIR] [--resume RUN_DIR]
                 [section.key=value ...]
    rlvlmf eval RUN_DIR [--episodes N] [--no-gif] [--gif-episodes N] [--size PX]

Overrides may come before or after the options (``sac.batch_size=256
train.num_envs=64``); ``rlvlmf train --list-config`` prints every key with its default
and meaning.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from rlvlmf_jax.run import config as cfg
from rlvlmf_jax.run.teacher import KINDS

_EXAMPLES = """\
examples:
  rlvlmf train cartpole --reward learned --config cartpole_cpu
  rlvlmf train cartpole --reward learned --oracle gt pebble.budget=2000
  rlvlmf train drawer-open --reward learned --oracle vlm --backend gemini
  rlvlmf train cartpole --reward gt --seeds 8 --steps 200000
  rlvlmf train cartpole --config configs/cartpole_fast.toml sac.batch_size=256
  rlvlmf train --resume runs/cartpole-gt-20250101-120000
  rlvlmf eval runs/cartpole-gt-20250101-120000
"""


class _IntermixedParser(argparse.ArgumentParser):
    """Lets ``key=value`` overrides and options come in any order."""

    _inner = False

    def parse_known_args(self, args=None, namespace=None):
        if self._inner:
            return super().parse_known_args(args, namespace)
        self._inner = True
        try:
            return self.parse_known_intermixed_args(args, namespace)
        finally:
            self._inner = False


def add_intermixed_parser(subparsers, name: str, **kwargs) -> argparse.ArgumentParser:
    """``subparsers.add_parser`` for a command whose KEY=VALUE words may follow options."""
    default_class = getattr(subparsers, "_parser_class", None)
    if default_class is not None:
        subparsers._parser_class = _IntermixedParser
    try:
        return subparsers.add_parser(name, **kwargs)
    finally:
        if default_class is not None:
            subparsers._parser_class = default_class


def register(subparsers) -> None:
    p = add_intermixed_parser(
        subparsers,
        "train",
        help="train SAC on a task: GT dense/sparse reward, or RL-VLM-F's learned reward",
        description="Train SAC on a task; several seeds run as one vmapped program. "
        "--reward learned runs RL-VLM-F: a reward model fitted to preference labels "
        "from the --oracle (offline by default: no key, no network).",
        epilog=_EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("task", nargs="?", help="task name (see `rlvlmf tasks`)")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides")
    p.add_argument("--reward", choices=cfg.REWARDS, help="reward source (default gt)")
    p.add_argument("--oracle", choices=KINDS, help="--reward learned: who labels "
                   "(default simulated-vlm; = oracle.kind)")
    v = p.add_argument_group("VLM oracle (--oracle vlm); API keys only via environment variables")
    for flag, key, text in _VLM_FLAGS:
        v.add_argument(flag, metavar=key.split(".")[1].upper(), dest=key, help=text)
    p.add_argument("--seeds", type=int, help="independent runs trained together")
    p.add_argument("--steps", type=int, help="environment steps per seed")
    p.add_argument("--config", metavar="PRESET", help="preset name in configs/ or TOML path")
    p.add_argument("--out", metavar="RUN_DIR",
                   help="a new or empty run directory (default runs/TASK-...)")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR")
    p.add_argument("--list-config", action="store_true", help="print every config key")
    p.add_argument("--distributed", action="store_true",
                   help="one run over several processes: call jax.distributed.initialize() "
                   "first (also RLVLMF_DISTRIBUTED=1); needs --out or --resume")
    p.set_defaults(func=_train)

    e = add_intermixed_parser(
        subparsers,
        "eval",
        help="evaluate a run: results, episode GIF, learning curve",
        description="Evaluate a run's newest checkpoint with the deterministic policy.",
    )
    e.add_argument("run_dir", metavar="RUN_DIR")
    e.add_argument("--episodes", type=int, help="episodes per seed (default: the run's)")
    e.add_argument("--no-gif", action="store_true", help="skip the episode GIF")
    e.add_argument("--gif-episodes", type=int, default=4, help="episodes in the GIF")
    e.add_argument("--seed-index", type=int, default=0, help="seed drawn in the GIF")
    e.add_argument("--size", type=int, help="GIF frame side in pixels")
    e.add_argument("--vlm-view", action="store_true",
                   help="draw the GIF as the VLM sees it: without the geoms its images hide "
                        "(the MetaWorld gripper)")
    e.set_defaults(func=_eval)


_VLM_FLAGS = (
    ("--backend", "oracle.backend", "openai, gemini, vllm, ollama, or a name in --oracle-config"),
    ("--model", "oracle.model", "model that sees the images"),
    ("--base-url", "oracle.base_url", "API root, e.g. http://127.0.0.1:8000/v1"),
    ("--api-key-env", "oracle.api_key_env", "NAME of the environment variable holding the key"),
    ("--oracle-config", "oracle.config_file", "TOML/JSON file with named backends and prices"),
    ("--prompt", "oracle.prompt", "two_stage (the paper's) or single_stage"),
)


def _split_words(args) -> tuple[str | None, list[str]]:
    words = ([args.task] if args.task else []) + list(args.overrides)
    task = None
    if words and "=" not in words[0]:
        task = words.pop(0)
    stray = [w for w in words if "=" not in w]
    if stray:
        raise cfg.ConfigError(f"expected KEY=VALUE overrides, got {' '.join(stray)!r}")
    return task, words


def _config_from_args(args, task: str | None, words: list[str], base: cfg.RunConfig | None):
    """The run's config: a new run's from TASK, --reward and --config; a resumed run's
    own (``base``), with this command's overrides on top."""
    overrides = cfg.parse_overrides(words)
    cfg.check_overrides(overrides)  # task=, reward=, preset=: the arguments' job
    if args.seeds is not None:
        overrides["seeds"] = args.seeds
    if args.steps is not None:
        overrides["steps"] = args.steps
    if args.oracle is not None:
        overrides["oracle.kind"] = args.oracle
    for _, key, _ in _VLM_FLAGS:
        if getattr(args, key, None) is not None:
            overrides[key] = getattr(args, key)
    if base is None:
        config = cfg.resolve(task, args.reward or "gt", args.config, overrides)
    else:
        _check_restated(base, task, args.reward, args.config)
        config = cfg.validated(cfg.apply(base, overrides))
    flags = [("--oracle", "oracle")] + [(flag, key) for flag, key, _ in _VLM_FLAGS]
    labeller = [flag for flag, key in flags if getattr(args, key, None) is not None]
    if labeller and config.reward != "learned":
        raise cfg.ConfigError(f"{', '.join(labeller)} choose who labels the pairs of "
                              f"--reward learned; this run's reward is {config.reward}")
    return config


def _check_restated(base: cfg.RunConfig, task: str | None, reward: str | None,
                    preset: str | None) -> None:
    """A resume goes on with the run's own config: TASK, --reward and --config may be
    restated (a run's command with --resume added) but not changed. Rebuilding the
    config from them would put the preset's steps, eval.* and log.* back in silence."""
    given = (("TASK", task, base.task), ("--reward", reward, base.reward),
             ("--config", preset and Path(preset).stem, base.preset or None))
    for flag, value, own in given:
        if value is not None and value != own:
            raise cfg.ConfigError(f"--resume: {flag} {value!r} is not the run's "
                                  f"({own!r}); a resume goes on with the run's own config")


def _train(args) -> int:
    from rlvlmf_jax.cli import UsageError

    if args.list_config:
        print("\n".join(cfg.describe()))
        return 0
    from rlvlmf_jax.run import sharding

    try:
        distributed = sharding.distributed_requested(args.distributed or None)
        if distributed and not (args.out or args.resume):
            raise cfg.ConfigError("--distributed: pass --out RUN_DIR, a directory every "
                                  "process sees (the default name has the time in it)")
        sharding.maybe_initialize_distributed(distributed)
        task, words = _split_words(args)
        if args.resume:
            run_dir = Path(args.resume)
            if args.out and Path(args.out).resolve() != run_dir.resolve():
                raise cfg.ConfigError(f"--resume continues {run_dir} in place; --out "
                                      f"{args.out} names another directory")
            if not (run_dir / "config.json").is_file():
                raise cfg.ConfigError(f"--resume: {run_dir} holds no run (no config.json)")
            base = cfg.load(run_dir / "config.json")
            config = _config_from_args(args, task, words, base)
        else:
            if task is None:
                raise cfg.ConfigError("missing TASK (or --resume RUN_DIR)")
            cfg.check_task(task)
            config = _config_from_args(args, task, words, None)
            stamp = time.strftime("%Y%m%d-%H%M%S")
            run_dir = Path(args.out or f"runs/{task}-{config.reward}-{stamp}")
    except cfg.ConfigError as err:
        raise UsageError(str(err)) from None

    from rlvlmf_jax import multihost
    from rlvlmf_jax.run import loop

    enable_compile_cache()
    try:
        result = loop.train(config, run_dir, resume=bool(args.resume))
    except run_errors() as err:
        where = f" (run directory: {run_dir})" if run_dir.exists() else ""
        raise UsageError(f"{err}{where}") from None
    if not multihost.is_primary():
        return 0  # process 0 of a run over several prints its results
    print(f"run directory: {run_dir}")
    first = "first chunk" if config.reward == "learned" else "compile"
    print(
        f"{result.env_steps} env steps per seed x {config.seeds} seeds in "
        f"{result.wall_s:.1f} s ({first} {result.compile_s:.1f} s)"
    )
    from rlvlmf_jax.run.logger import summarize

    for key, values in sorted(result.final_eval.items()):
        mean, stderr, _ = summarize(values)
        print(f"{key}: {mean:.4g} ± {stderr:.2g}")
    if config.reward == "learned" and (run_dir / "summary.json").is_file():
        import json

        summary = json.loads((run_dir / "summary.json").read_text())
        print(f"labels per seed: {summary.get('labels/sent_per_seed', 0):.0f}, "
              f"label accuracy vs GT: {summary.get('analysis/label_accuracy', float('nan')):.3f}, "
              f"reward-vs-progress Spearman: {summary.get('analysis/spearman_replay', float('nan')):.3f}")
        print(f"figures: {run_dir / 'label_accuracy.png'}, {run_dir / 'reward_alignment.png'}")
    return 0


def run_errors() -> tuple[type[Exception], ...]:
    """What a training run raises for a user's mistake or a dead oracle: ``train`` and
    ``sweep`` print these as one line (with the run directory), never a traceback."""
    from rlvlmf_jax.errors import TrainingDiverged
    from rlvlmf_jax.oracle.config import OracleConfigError
    from rlvlmf_jax.oracle.transport import FatalOracleError
    from rlvlmf_jax.run.checkpoint import CheckpointError

    return (cfg.ConfigError, OracleConfigError, FatalOracleError, TrainingDiverged,
            CheckpointError)


def enable_compile_cache() -> None:
    """Keeps compiled XLA programs in ``~/.cache/rlvlmf-jax/xla`` so that a second run
    of the same configuration (a resumed one, say) skips most of the compile time.
    ``JAX_COMPILATION_CACHE_DIR`` picks another place; ``RLVLMF_COMPILE_CACHE=0``
    turns it off."""
    if os.environ.get("RLVLMF_COMPILE_CACHE", "1") == "0":
        return
    import jax

    if os.environ.get("JAX_COMPILATION_CACHE_DIR") or jax.config.jax_compilation_cache_dir:
        return
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    jax.config.update("jax_compilation_cache_dir", str(root / "rlvlmf-jax" / "xla"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def _check_eval_args(args, config: cfg.RunConfig) -> None:
    """The eval flags' one-line errors, before the run's checkpoint is read."""
    from rlvlmf_jax.run.commands import check_image_side

    if args.episodes is not None and args.episodes < 1:
        raise cfg.ConfigError(f"--episodes must be >= 1, got {args.episodes}")
    if args.no_gif:
        return
    if args.gif_episodes < 1:
        raise cfg.ConfigError(f"--gif-episodes must be >= 1, got {args.gif_episodes}")
    check_image_side(args.size)
    if not 0 <= args.seed_index < config.seeds:
        raise cfg.ConfigError(f"--seed-index must be in [0, {config.seeds}): the run has "
                              f"{config.seeds} seed(s), got {args.seed_index}")


def _eval(args) -> int:
    from rlvlmf_jax.cli import UsageError
    from rlvlmf_jax.run import evaluate

    run_dir = Path(args.run_dir)
    if not (run_dir / "config.json").is_file():
        raise UsageError(f"{run_dir} holds no run (no config.json)")
    from rlvlmf_jax.run.checkpoint import CheckpointError

    try:
        _check_eval_args(args, cfg.load(run_dir / "config.json"))
    except cfg.ConfigError as err:
        raise UsageError(str(err)) from None
    enable_compile_cache()
    try:
        results, problems = evaluate.run_eval(
            run_dir,
            episodes=args.episodes,
            gif=not args.no_gif,
            gif_episodes=args.gif_episodes,
            seed_index=args.seed_index,
            size=args.size,
            show_hidden=not args.vlm_view,
        )
    except (cfg.ConfigError, CheckpointError) as err:
        raise UsageError(str(err)) from None
    print(evaluate.format_results(results))
    print(f"wrote {run_dir / 'eval'}")
    for problem in problems:
        print(f"rlvlmf eval: {problem}", file=sys.stderr)
    return 1 if problems else 0
