"""Seed-axis batching helpers: loop carries that enter a ``vmap`` already batched (so
the loop body is batched once), and a seed ``vmap`` that runs one seed unbatched.

Under ``vmap``, ``lax.scan``, ``fori_loop`` and ``while_loop`` batch their body for the
carries that come in batched. When a carry enters unbatched (a zero counter, say) but
the body makes it depend on batched values, JAX batches the whole body again with that
carry batched, until nothing changes. Most of our loops run one seed's work under the
vmap over seeds, and their bodies hold MJX's step or the reward ensemble's update:
each extra pass costs seconds of tracing (the drawer-open evaluation: four passes over
MJX's 6,192-equation step instead of one).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp


def batched_like(tree: Any, ref: Any) -> Any:
    """``tree`` with the same values, every leaf tied to ``ref``.

    Under ``vmap``, each leaf then carries every batch axis that ``ref`` carries. Outside
    ``vmap`` it is the identity. Pass a loop's initial carry and a value of the caller's
    own (a key, a parameter). It costs one select per leaf, outside the loop."""
    leaf = jax.tree.leaves(ref)[0]
    never = jnp.zeros((), bool) & jnp.any(leaf == leaf)

    def tie(x):
        x = jnp.asarray(x)
        if x.size:  # a select keeps every value bit for bit
            return jnp.where(never, x, x)
        return x + never.astype(x.dtype)  # jnp.where hands an empty operand back as is

    return jax.tree.map(tie, tree)


def vmap_seeds(fn: Callable, in_axes: Any = 0) -> Callable:
    """``jax.vmap(fn, in_axes)`` over a leading seed axis, except that a single seed is
    indexed out and put back instead of vmapped.

    XLA keeps a vmapped axis of size one: every matmul of the SAC update becomes a
    batched matmul and every replay gather a gather with batching dimensions. One seed
    is the common run, and on an H100 the one-seed vmap cost the SAC chunk 5% and the
    reward fit's update 29% (``benchmarks/RESULTS.md``, "One seed without a vmap").
    ``in_axes`` is ``0`` or ``None`` per positional argument, as in ``jax.vmap``;
    outputs get a leading axis of one either way, so callers see the same shapes."""
    vmapped = jax.vmap(fn, in_axes=in_axes)
    per_arg = isinstance(in_axes, (tuple, list))

    def call(*args):
        axes = tuple(in_axes) if per_arg else (in_axes,) * len(args)
        sizes = {x.shape[0] for a, ax in zip(args, axes) if ax is not None
                 for x in jax.tree.leaves(a)}
        if sizes != {1}:
            return vmapped(*args)
        one = [a if ax is None else jax.tree.map(lambda x: x[0], a) for a, ax in zip(args, axes)]
        return jax.tree.map(lambda x: jnp.asarray(x)[None], fn(*one))

    return call
