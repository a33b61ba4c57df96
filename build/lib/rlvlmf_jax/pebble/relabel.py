"""Recomputing the whole replay buffer's rewards after each reward update (PEBBLE).

The buffer holds physics states, so relabelling re-renders every stored frame and
scores it with the current ensemble, in chunks of ``chunk_size`` frames (``lax.map``
with ``batch_size``) so memory stays bounded at any buffer size. Every row is
relabelled, filled or not and also after the ring wraps around: the authors' code
stops at the write index and leaves stale rewards behind after a wrap.
"""

from __future__ import annotations

from typing import Any, Callable

import jax


def relabel(frames: Any, reward_of_frame: Callable[[Any], jax.Array], chunk_size: int) -> jax.Array:
    """Rewards [C] for every row of ``frames`` (a pytree with leaves [C, ...]).

    ``reward_of_frame`` maps ONE frame (no row axis) to a scalar: typically
    ``reward(state, render(frame))``; ``lax.map`` vectorises it over chunks.
    """
    return jax.lax.map(reward_of_frame, frames, batch_size=chunk_size)
