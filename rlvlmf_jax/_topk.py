"""Top-k along the last axis that keeps a seed-sharded ``vmap`` on its own devices.

XLA's SPMD partitioner does not split a ``TopK`` along its batch dimensions: under a
``vmap`` over seeds sharded across devices (:mod:`rlvlmf_jax.run.sharding`) it
all-gathers every seed's rows onto every device and runs the whole top-k on each.
For PEBBLE's k-NN reward that was an all-gather of ``[seeds, envs, reference]``
distances in every environment step of the chunk, and of ``[seeds, chunk, reference]``
in each refresh (the CPU backend's partitioned HLO, 2026-12-17). Reductions and sorts
partition cleanly along batch dimensions, so where more than one device is present:

* :func:`top_k` takes ``k`` passes of max-and-mask (for a small ``k``: the k-NN's 6,
  the cloth's 8 collision partners);
* :func:`top_k_indices` takes a stable ``argsort`` (for a larger ``k`` over short
  rows: query selection, where ``k`` passes would make a long program).

On one device both are ``lax.top_k``, which is faster there: on the 2-core CPU
(2026-12-17) the passes took 1.7x its time for the cloth's 8 of 162 and 4-6x for
the k-NN's 6 of 4096. Either way the numbers are ``lax.top_k``'s, ties going to the
lower index (``tests/test_topk.py``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _partition_friendly(force: bool | None) -> bool:
    return jax.device_count() > 1 if force is None else force


def top_k(x: jax.Array, k: int, *, passes: bool | None = None) -> tuple[jax.Array, jax.Array]:
    """``lax.top_k(x, k)``: the ``k`` largest values along the last axis, largest first,
    and their int32 indices. ``passes`` forces (True) or forbids (False) the
    partition-friendly form; by default it is used when there are several devices.
    In that form, once only ``-inf`` is left the indices returned for it may repeat
    (the values are right); callers mask on the value."""
    _check(x, k)
    if not _partition_friendly(passes):
        return jax.lax.top_k(x, k)  # its indices are int32 already
    column = jnp.arange(x.shape[-1])
    values, indices = [], []
    for _ in range(k):
        # max, then the first index holding it: XLA:CPU's argmax (a two-operand
        # reduce) is ~2x slower than these two plain reductions
        best_value = jnp.max(x, -1)
        best = jnp.argmax(x == best_value[..., None], -1)
        values.append(best_value)
        indices.append(best)
        x = jnp.where(column == best[..., None], -jnp.inf, x)
    return jnp.stack(values, -1), jnp.stack(indices, -1).astype(jnp.int32)


def top_k_indices(x: jax.Array, k: int, *, sort: bool | None = None) -> jax.Array:
    """The int32 indices of ``lax.top_k(x, k)`` (largest first, ties to the lower index);
    ``sort`` as ``passes`` of :func:`top_k`."""
    _check(x, k)
    if not _partition_friendly(sort):
        return jax.lax.top_k(x, k)[1]
    return jnp.argsort(-x, axis=-1, stable=True)[..., :k].astype(jnp.int32)


def _check(x: jax.Array, k: int) -> None:
    if not 1 <= k <= x.shape[-1]:
        raise ValueError(f"k must be in [1, {x.shape[-1]}], got {k}")
