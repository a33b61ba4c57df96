"""PEBBLE's unsupervised pre-training reward: k-NN state entropy, normalised by a running std.

Before any label exists, PEBBLE (Lee et al. 2021, §4.1) explores with the intrinsic
reward ``r = ||s - s_k||``: the distance from a state to its k-th nearest neighbour
among the states seen so far (k = 5), a particle estimate of state entropy. It is
divided by a running standard deviation so its scale stays fixed while the buffer
grows. The authors' running-mean update has a typo (``mean + delta + batch/total``);
this one is Chan et al.'s parallel update, checked against numpy in the tests.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from rlvlmf_jax._topk import top_k


class RunningMeanStd(struct.PyTreeNode):
    """Mean and variance of every value seen so far (Chan et al.'s pairwise update)."""

    mean: jax.Array  # float32 []
    var: jax.Array  # float32 []
    count: jax.Array  # float32 [], values seen (starts at a tiny epsilon)

    @classmethod
    def create(cls) -> RunningMeanStd:
        return cls(jnp.zeros((), jnp.float32), jnp.ones((), jnp.float32),
                   jnp.full((), 1e-4, jnp.float32))

    @property
    def std(self) -> jax.Array:
        return jnp.sqrt(self.var)

    def update(self, x: jax.Array, valid: jax.Array | None = None) -> RunningMeanStd:
        """Adds the values of ``x`` (only where ``valid``, if given: static shapes)."""
        x = x.reshape(-1).astype(jnp.float32)
        valid = jnp.ones(x.shape, bool) if valid is None else valid.reshape(-1)
        batch_count = jnp.maximum(valid.sum(), 1).astype(jnp.float32)
        batch_mean = jnp.sum(jnp.where(valid, x, 0.0)) / batch_count
        batch_var = jnp.sum(jnp.where(valid, (x - batch_mean) ** 2, 0.0)) / batch_count
        delta = batch_mean - self.mean
        total = self.count + batch_count
        mean = self.mean + delta * batch_count / total
        m2 = self.var * self.count + batch_var * batch_count + delta**2 * self.count * batch_count / total
        return RunningMeanStd(mean, m2 / total, total)


def knn_distance(states: jax.Array, reference: jax.Array, count: jax.Array, k: int = 5) -> jax.Array:
    """Distance from each of ``states`` [B, d] to its k-th nearest neighbour in ``reference``.

    Only the first ``count`` rows of ``reference`` [R, d] are real. As in PEBBLE the
    states are themselves in the buffer, so the query's own zero distance is the first
    neighbour and the k-th *other* state is the ``k + 1``-th smallest distance.
    """
    sq = (
        jnp.sum(states**2, -1)[:, None]
        - 2.0 * states @ reference.T
        + jnp.sum(reference**2, -1)[None, :]
    )
    valid = jnp.arange(reference.shape[0]) < count
    sq = jnp.where(valid[None, :], jnp.maximum(sq, 0.0), jnp.inf)
    neg_smallest, _ = top_k(-sq, k + 1)  # not lax.top_k: keeps sharded seeds apart
    distance = jnp.sqrt(-neg_smallest[:, -1])
    return jnp.where(jnp.isfinite(distance), distance, 0.0)  # fewer than k + 1 states yet


def state_entropy_reward(
    stats: RunningMeanStd, states: jax.Array, reference: jax.Array, count: jax.Array, k: int = 5
) -> tuple[jax.Array, RunningMeanStd]:
    """PEBBLE's normalised intrinsic reward for a batch of states, and the updated stats."""
    distance = knn_distance(states, reference, count, k)
    stats = stats.update(distance)
    return distance / jnp.maximum(stats.std, 1e-8), stats
