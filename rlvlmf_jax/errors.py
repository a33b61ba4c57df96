"""Errors that reach the user as one line (see ``rlvlmf_jax.cli``)."""


class UsageError(Exception):
    """A mistake in what the user asked for; printed as one line, exit code 2."""


class TrainingDiverged(Exception):
    """Every seed of a run has non-finite parameters: nothing is left to train."""
