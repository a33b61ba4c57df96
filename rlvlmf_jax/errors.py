"""Errors that reach the user as one line (see ``rlvlmf_jax.cli``), and the one way
a run tells the user something on the side (stderr, so that stdout keeps results)."""

import sys


def note(message: str) -> None:
    """One line on stderr: the default ``log`` of the run loops, sweeps and restores.
    In a run over several processes every process has the same to say; process 0 says it."""
    if not _another_process():
        print(message, file=sys.stderr)


def _another_process() -> bool:
    """Whether this is process 1, 2, ... of a ``jax.distributed`` run (never imports jax)."""
    jax = sys.modules.get("jax")
    return jax is not None and jax.distributed.is_initialized() and jax.process_index() != 0


class UsageError(Exception):
    """A mistake in what the user asked for; printed as one line, exit code 2."""


class TrainingDiverged(Exception):
    """Every seed of a run has non-finite parameters: nothing is left to train."""
