"""SAC networks: a tanh-Gaussian actor and twin Q critics, as in PEBBLE's SAC.

* :class:`Actor` maps an observation to the mean and log standard deviation of a
  Gaussian over pre-squash actions; the log-std passes through ``tanh`` and is
  rescaled into ``[log_std_min, log_std_max]`` (the authors' bounded log-std).
* :class:`TwinCritic` holds two independent MLPs ``Q_i(s, a)`` as one ``nn.vmap``-ed
  module, so both critics run as a single batched matrix product.
* :func:`squash` turns Gaussian noise into a tanh-squashed action and its exact
  log-density (change of variables), numerically stable for large pre-activations.

Kernels use orthogonal initialisation and zero biases, as the authors' ``weight_init``.
The orthogonal matrices come from :func:`orthogonal_init`, not from a LAPACK QR: on a
CPU, batched QR (seeds and critics are vmapped) can deadlock XLA's intra-op pool.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

_LOG_2PI = math.log(2.0 * math.pi)


def orthonormal_columns(a: jax.Array) -> jax.Array:
    """The Q of ``a``'s QR decomposition with a positive-diagonal R (``a [m, n]``,
    m >= n, full rank), by Gram-Schmidt with one re-orthogonalisation pass.

    Pure ``jnp`` on purpose: XLA's CPU backend runs a batched ``jnp.linalg.qr`` as a
    LAPACK call that fans its batch out over the intra-op thread pool and waits; two
    such calls at once (actor and critic init under ``vmap``) can leave every pool
    thread waiting on work queued behind them -- a hang seen on a 2-core machine.

    The projection is written ``v @ done``, not ``done.T @ v``: the same product, but
    unbatched on XLA's CPU backend the transposed form took 2.8 ms a 1024-column
    product against 0.19 ms, and a 1024 x 1024 kernel 9.4 s against 0.4 s."""
    n = a.shape[-1]

    def column(j, q):
        done = q * (jnp.arange(n) < j)  # the finished columns; the rest masked out
        v = q[:, j]
        for _ in range(2):  # "twice is enough" (Giraud et al. 2005)
            v = v - done @ (v @ done)
        return q.at[:, j].set(v / jnp.linalg.norm(v))

    return jax.lax.fori_loop(0, n, column, a)


def orthogonal_init(key: jax.Array, shape: Sequence[int], dtype: Any = jnp.float32) -> jax.Array:
    """Uniform (Haar) orthogonal ``[fan_in, fan_out]`` kernel: the same matrix as
    ``jax.nn.initializers.orthogonal()`` gives for ``key`` (the same Gaussian draw,
    the same sign convention), without a LAPACK QR."""
    rows, cols = math.prod(shape[:-1]), shape[-1]
    z = jax.random.normal(key, (max(rows, cols), min(rows, cols)), dtype)
    q = orthonormal_columns(z)
    return jnp.reshape(q.T if rows < cols else q, shape)


class MLP(nn.Module):
    """ReLU MLP: ``len(hidden)`` hidden layers, then a linear layer of ``out`` units.

    ``dtype`` is the hidden layers' compute dtype; the output layer always computes in
    float32 (its input, the last hidden features, upcast exactly), so Q-values, means
    and log-stds are never rounded to bfloat16 (whose step at 300 is 2)."""

    hidden: Sequence[int]
    out: int
    dtype: Any = jnp.float32  # hidden layers' compute dtype; params stay float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:  # [..., d_in] -> [..., out] float32
        init = orthogonal_init
        for width in self.hidden:
            x = nn.relu(nn.Dense(width, kernel_init=init, dtype=self.dtype)(x))
        return nn.Dense(self.out, kernel_init=init, dtype=jnp.float32)(x)


class Actor(nn.Module):
    """Diagonal Gaussian policy head (before the tanh squash)."""

    hidden: Sequence[int]
    action_size: int
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``obs [..., O]`` -> ``(mean [..., A], log_std [..., A])``."""
        out = MLP(self.hidden, 2 * self.action_size, self.dtype)(obs)
        mean, raw = jnp.split(out, 2, axis=-1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (
            jnp.tanh(raw) + 1.0
        )
        return mean, log_std


class TwinCritic(nn.Module):
    """``num_critics`` independent Q networks evaluated together."""

    hidden: Sequence[int]
    num_critics: int = 2
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        """``obs [..., O]``, ``action [..., A]`` -> ``q [num_critics, ...]``."""
        x = jnp.concatenate([obs, action], axis=-1)
        ensemble = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_critics,
        )
        return ensemble(self.hidden, 1, self.dtype)(x)[..., 0]


def squash(mean: jax.Array, log_std: jax.Array, noise: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Reparameterised tanh-Gaussian sample and its log-density.

    ``u = mean + exp(log_std) * noise``, ``a = tanh(u)``, and
    ``log pi(a) = sum_i [log N(u_i; mean_i, std_i) - log(1 - tanh(u_i)^2)]`` with
    ``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))`` (SAC paper, appendix C).
    Shapes: ``[..., A]`` in, ``(action [..., A], log_prob [...])`` out.
    """
    u = mean + jnp.exp(log_std) * noise
    gaussian = -0.5 * jnp.square(noise) - log_std - 0.5 * _LOG_2PI
    log_det = 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return jnp.tanh(u), jnp.sum(gaussian - log_det, axis=-1)
