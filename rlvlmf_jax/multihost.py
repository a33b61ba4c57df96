"""One run over several processes (hosts): what the host loops need to agree on.

With ``jax.distributed`` every process runs the same host loop over the same global
arrays, each holding the shards of its own devices (JAX's multi-controller model;
:mod:`rlvlmf_jax.run.sharding` sets it up). A host loop must then read values through
:func:`to_host`, which gathers the other processes' shards, write files only where
:func:`is_primary`, and let every process run every compiled program in the same
order. Alone (one process, any number of devices) each helper is what it replaces.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils


def is_primary() -> bool:
    """Whether this process writes the run's files (process 0; the only one alone)."""
    return jax.process_index() == 0


def to_host(tree: Any) -> Any:
    """``jax.device_get``, for a state spread over several processes too: a leaf with
    shards on other processes is gathered, so every process reads the whole value."""
    if jax.process_count() == 1:
        return jax.device_get(tree)

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return jax.device_get(x)

    return jax.tree.map(one, tree)


def spread_gathered(tree: Any) -> Any:
    """``tree`` itself in one process; with several, :func:`to_host` of it: for code
    that reads device arrays later itself (a labelling thread), which it can only do
    with every shard on this process."""
    return tree if jax.process_count() == 1 else to_host(tree)


def barrier(name: str) -> None:
    """Every process waits here for the others (nothing to wait for alone)."""
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)
