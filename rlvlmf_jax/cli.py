"""The ``rlvlmf`` command: a thin dispatcher over subcommands that live with their parts.

Each subcommand module exposes ``register(subparsers)``, which adds its parser and sets
``func`` (a callable taking the parsed namespace and returning an exit code). Modules
are listed here by name and imported only if present, so the CLI grows with the project
without this file knowing what each command does.

User errors (a bad task name, a bad size, an unwritable path, a bad config key) are
raised as ``UsageError`` (or an ``OSError`` from the file system) and printed as a single
line with a non-zero exit code, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from rlvlmf_jax.errors import UsageError  # re-exported: commands raise rlvlmf_jax.cli.UsageError

# Keep jax quiet about missing accelerators and mujoco about its optional Warp backend
# before anything imports them.
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

COMMAND_MODULES = (
    "rlvlmf_jax.run.commands",  # tasks, render
    "rlvlmf_jax.run.train_commands",  # train, eval
    "rlvlmf_jax.oracle.commands",  # label, mock-vlm
    "rlvlmf_jax.run.sweep_commands",  # sweep
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rlvlmf",
        description="RL from vision-language-model feedback, in JAX.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name != name:
                raise
            continue
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (UsageError, OSError) as err:
        print(f"rlvlmf {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"rlvlmf {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
