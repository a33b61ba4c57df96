"""Choosing which pairs of frames to show the teacher (PEBBLE §4.2, one switch).

* ``uniform`` -- two random frames from the recent window (every published RL-VLM-F
  script uses this);
* ``disagreement`` -- from a pool ``pool_multiplier`` times larger, the pairs whose
  preference probability the ensemble members disagree on most (std over members);
* ``entropy`` -- from the same pool, the pairs the members are least sure about
  (mean Bernoulli entropy of each member's preference probability).

Frames come from the last ``window`` rows written to the replay ring (the paper's
"image observation buffer": the last 100 trajectories). Everything here is traced
with static sizes, so selection runs inside the compiled chunk.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from rlvlmf_jax._topk import top_k_indices

QUERY_METHODS = ("uniform", "disagreement", "entropy")

# (idx_0 [P], idx_1 [P]) -> score [P]; higher is more informative
PairScorer = Callable[[jax.Array, jax.Array], jax.Array]


def recent_rows(key: jax.Array, n: int, insert_pos: jax.Array, size: jax.Array,
                capacity: int, window: int) -> jax.Array:
    """``n`` uniform row indices among the last ``min(size, window)`` rows written.

    ``insert_pos`` is the ring's next write position and ``size`` its filled rows;
    indices wrap around the ring correctly.
    """
    span = jnp.maximum(jnp.minimum(size, window), 1)
    back = jax.random.randint(key, (n,), 0, span)
    return (insert_pos - 1 - back) % capacity


def distinct_pairs(key: jax.Array, n: int, insert_pos: jax.Array, size: jax.Array,
                   capacity: int, window: int) -> tuple[jax.Array, jax.Array]:
    """``n`` pairs of recent rows; the second index is redrawn to differ from the first
    (a frame compared with itself carries no information)."""
    k0, k1 = jax.random.split(key)
    i0 = recent_rows(k0, n, insert_pos, size, capacity, window)
    span = jnp.maximum(jnp.minimum(size, window), 2)
    # a nonzero offset within the window, so i1 != i0 whenever two rows exist
    offset = jax.random.randint(k1, (n,), 1, span)
    back0 = (insert_pos - 1 - i0) % capacity
    back1 = (back0 + offset) % span
    return i0, (insert_pos - 1 - back1) % capacity


def select_pairs(key: jax.Array, method: str, n_queries: int, insert_pos: jax.Array,
                 size: jax.Array, capacity: int, window: int, score: PairScorer | None = None,
                 pool_multiplier: int = 10) -> tuple[jax.Array, jax.Array]:
    """Row indices (idx_0, idx_1), each [n_queries], of the pairs to send for labels."""
    if method not in QUERY_METHODS:
        raise ValueError(f"unknown query method {method!r}; choose from {', '.join(QUERY_METHODS)}")
    if method == "uniform":
        return distinct_pairs(key, n_queries, insert_pos, size, capacity, window)
    if score is None:
        raise ValueError(f"query method {method!r} needs a pair scorer")
    pool_0, pool_1 = distinct_pairs(key, n_queries * pool_multiplier, insert_pos, size,
                                    capacity, window)
    best = top_k_indices(score(pool_0, pool_1), n_queries)  # partitions over seeds
    return pool_0[best], pool_1[best]
