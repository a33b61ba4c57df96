"""Errors that reach the user as one line (see ``rlvlmf_jax.cli``), and the one way
a run tells the user something on the side (stderr, so that stdout keeps results)."""

import sys


def note(message: str) -> None:
    """One line on stderr: the default ``log`` of the run loops, sweeps and restores."""
    print(message, file=sys.stderr)


class UsageError(Exception):
    """A mistake in what the user asked for; printed as one line, exit code 2."""


class TrainingDiverged(Exception):
    """Every seed of a run has non-finite parameters: nothing is left to train."""
