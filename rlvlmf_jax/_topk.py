"""Top-k along the last axis, written so that a seed-sharded ``vmap`` stays on its devices.

XLA's SPMD partitioner does not split a ``TopK`` along its batch dimensions: under a
``vmap`` over seeds sharded across devices (:mod:`rlvlmf_jax.run.sharding`) it
all-gathers every seed's rows onto every device and runs the whole top-k on each.
For PEBBLE's k-NN reward that was an all-gather of ``[seeds, envs, reference]``
distances in every environment step of the chunk, and of ``[seeds, chunk, reference]``
in each refresh (the CPU backend's partitioned HLO, 2026-12-17). Reductions
(``argmax``) and sorts partition cleanly along batch dimensions, so:

* :func:`top_k` -- ``k`` passes of argmax-and-mask: for a small ``k`` (the k-NN's 6,
  the cloth's 8 collision partners), as fast as ``lax.top_k`` on a CPU.
* :func:`top_k_indices` -- a stable ``argsort``: for a larger ``k`` over short rows
  (query selection), where ``k`` passes would be a long program.

Both give ``lax.top_k``'s numbers, ties going to the lower index.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def top_k(x: jax.Array, k: int) -> tuple[jax.Array, jax.Array]:
    """``lax.top_k(x, k)``: the ``k`` largest values along the last axis, largest first,
    and their indices. Once only ``-inf`` is left, the indices returned for it may
    repeat (the values are right); callers mask on the value."""
    if not 1 <= k <= x.shape[-1]:
        raise ValueError(f"k must be in [1, {x.shape[-1]}], got {k}")
    column = jnp.arange(x.shape[-1])
    values, indices = [], []
    for _ in range(k):
        best = jnp.argmax(x, -1)
        values.append(jnp.take_along_axis(x, best[..., None], -1)[..., 0])
        indices.append(best)
        x = jnp.where(column == best[..., None], -jnp.inf, x)
    return jnp.stack(values, -1), jnp.stack(indices, -1).astype(jnp.int32)


def top_k_indices(x: jax.Array, k: int) -> jax.Array:
    """The indices of ``lax.top_k(x, k)`` (largest first, ties to the lower index)."""
    if not 1 <= k <= x.shape[-1]:
        raise ValueError(f"k must be in [1, {x.shape[-1]}], got {k}")
    return jnp.argsort(-x, axis=-1, stable=True)[..., :k].astype(jnp.int32)
