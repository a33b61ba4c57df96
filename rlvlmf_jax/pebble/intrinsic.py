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
        batch_count = valid.sum().astype(jnp.float32)  # 0: nothing to add, self comes back
        safe = jnp.maximum(batch_count, 1.0)
        batch_mean = jnp.sum(jnp.where(valid, x, 0.0)) / safe
        batch_var = jnp.sum(jnp.where(valid, (x - batch_mean) ** 2, 0.0)) / safe
        delta = batch_mean - self.mean
        total = self.count + batch_count
        mean = self.mean + delta * batch_count / total
        m2 = self.var * self.count + batch_var * batch_count + delta**2 * self.count * batch_count / total
        return RunningMeanStd(mean, m2 / total, total)


def reference_rows(key: jax.Array, size: jax.Array, n: int) -> jax.Array:
    """``n`` replay rows for the k-NN reference set, spread over all ``size`` stored rows.

    While ``size <= n`` the first ``size`` are every stored row (the rest repeat them
    and are masked by the count). Beyond that, one random row from each of ``n`` equal
    strata of ``[0, size)``: distinct rows from the whole history, old and new, as
    PEBBLE's comparison with the full buffer has it. (The first ``n`` rows alone would
    freeze the reference once the buffer outgrew it; evenly strided rows would pick one
    environment's transitions whenever the stride is a multiple of the batch.)
    """
    j = jnp.arange(n + 1, dtype=jnp.int32)
    size = jnp.asarray(size, jnp.int32)
    # stratum bounds j * size // n, exact in int32 (j * size overflows at a 1M-row replay)
    bounds = j * (size // n) + (j * (size % n)) // n
    width = bounds[1:] - bounds[:-1]  # >= 1 once size > n
    u = jax.random.uniform(key, (n,))
    strata = bounds[:-1] + jnp.minimum((u * width).astype(jnp.int32), width - 1)
    return jnp.where(size > n, strata, j[:-1] % jnp.maximum(size, 1))


def knn_distance(states: jax.Array, reference: jax.Array, count: jax.Array, k: int = 5,
                 state_rows: jax.Array | None = None,
                 reference_rows: jax.Array | None = None) -> jax.Array:
    """Distance from each of ``states`` [B, d] to its k-th nearest neighbour in ``reference``.

    Only the first ``count`` rows of ``reference`` [R, d] are real. A state is not its
    own neighbour: where ``state_rows`` [B] and ``reference_rows`` [R] say which replay
    row each came from, a reference entry from the state's own row is left out (PEBBLE's
    batches come from the buffer they are compared with, so it takes the ``k + 1``-th
    distance; that would count a new state's 6th neighbour instead of its 5th). Without
    rows the states are new, and every entry is a candidate neighbour.

    Squared distances are expanded as ``|s|^2 - 2 s.r + |r|^2`` (one matmul); the
    matmul runs at full float32 precision, since the large norms cancel and a GPU's
    default TF32 product would leave little of the small distance that remains.
    """
    cross = jnp.matmul(states, reference.T, precision=jax.lax.Precision.HIGHEST)
    sq = jnp.sum(states**2, -1)[:, None] - 2.0 * cross + jnp.sum(reference**2, -1)[None, :]
    valid = (jnp.arange(reference.shape[0]) < count)[None, :]
    if state_rows is not None:
        valid = valid & (state_rows[:, None] != reference_rows[None, :])
    sq = jnp.where(valid, jnp.maximum(sq, 0.0), jnp.inf)
    neg_smallest, _ = top_k(-sq, k)  # not lax.top_k: keeps sharded seeds apart
    distance = jnp.sqrt(-neg_smallest[:, -1])
    return jnp.where(jnp.isfinite(distance), distance, 0.0)  # fewer than k neighbours yet


def state_entropy_reward(
    stats: RunningMeanStd, states: jax.Array, reference: jax.Array, count: jax.Array, k: int = 5,
    state_rows: jax.Array | None = None, reference_rows: jax.Array | None = None,
) -> tuple[jax.Array, RunningMeanStd]:
    """PEBBLE's normalised intrinsic reward for a batch of states, and the updated stats
    (rows as in :func:`knn_distance`)."""
    distance = knn_distance(states, reference, count, k, state_rows, reference_rows)
    stats = stats.update(distance)
    return distance / jnp.maximum(stats.std, 1e-8), stats
