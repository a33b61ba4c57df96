"""Loop carries that enter a ``vmap`` already batched, so the loop body is batched once.

Under ``vmap``, ``lax.scan``, ``fori_loop`` and ``while_loop`` batch their body for the
carries that come in batched. When a carry enters unbatched (a zero counter, say) but
the body makes it depend on batched values, JAX batches the whole body again with that
carry batched, until nothing changes. Most of our loops run one seed's work under the
vmap over seeds, and their bodies hold MJX's step or the reward ensemble's update:
each extra pass costs seconds of tracing (the drawer-open evaluation: four passes over
MJX's 6,192-equation step instead of one).
"""

from __future__ import annotations

from typing import Any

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
