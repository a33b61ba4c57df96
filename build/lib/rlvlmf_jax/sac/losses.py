"""SAC losses as pure functions of network outputs (Haarnoja et al. 2018, "Soft
Actor-Critic Algorithms and Applications", arXiv:1812.05905, section 5; PEBBLE's SAC).

Everything here takes arrays, not parameters, so each loss can be checked against a
hand computation; :mod:`rlvlmf_jax.sac.learner` wires them to the networks.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def soft_td_target(
    reward: jax.Array,  # [B]
    terminated: jax.Array,  # [B] 1.0 where the episode ended by termination
    next_q: jax.Array,  # [C, B] target critics at (s', a'), a' ~ pi(.|s')
    next_log_prob: jax.Array,  # [B] log pi(a'|s')
    alpha: jax.Array,  # []
    discount: float,
) -> jax.Array:  # [B]
    """Soft Bellman target (Eq. 3 of arXiv:1812.05905 with clipped double Q):

    ``y = r + gamma * (1 - terminated) * (min_i Q'_i(s', a') - alpha * log pi(a'|s'))``.

    Only termination cuts the bootstrap; an episode cut by its time limit
    (truncation) bootstraps through ``s'`` like any other step.
    """
    soft_value = jnp.min(next_q, axis=0) - alpha * next_log_prob
    return reward + discount * (1.0 - terminated) * soft_value


def critic_loss(q: jax.Array, target: jax.Array) -> jax.Array:
    """Sum over critics of the mean squared TD error (Eq. 5 of arXiv:1812.05905):

    ``L_Q = sum_i mean_b (Q_i(s_b, a_b) - y_b)^2`` with ``y`` held constant.
    ``q [C, B]``, ``target [B]`` -> scalar.
    """
    target = jax.lax.stop_gradient(target)
    return jnp.sum(jnp.mean(jnp.square(q - target[None]), axis=-1))


def actor_loss(q: jax.Array, log_prob: jax.Array, alpha: jax.Array) -> jax.Array:
    """Policy loss (Eq. 7 of arXiv:1812.05905, reparameterised, clipped double Q):

    ``L_pi = mean_b (alpha * log pi(a_b|s_b) - min_i Q_i(s_b, a_b))``, ``a_b ~ pi(.|s_b)``.
    ``q [C, B]``, ``log_prob [B]`` -> scalar; alpha is held constant.
    """
    alpha = jax.lax.stop_gradient(alpha)
    return jnp.mean(alpha * log_prob - jnp.min(q, axis=0))


def temperature_loss(
    log_alpha: jax.Array, log_prob: jax.Array, target_entropy: float
) -> jax.Array:
    """Temperature loss (Eq. 18 of arXiv:1812.05905, as PEBBLE writes it):

    ``L_alpha = mean_b alpha * (-log pi(a_b|s_b) - H_target)``, ``alpha = exp(log_alpha)``,
    differentiated in ``log_alpha`` with the log-probabilities held constant. Its
    gradient is negative (alpha grows) when the policy's entropy ``-E log pi`` is
    below the target, positive (alpha shrinks) when above.
    """
    log_prob = jax.lax.stop_gradient(log_prob)
    return jnp.mean(jnp.exp(log_alpha) * (-log_prob - target_entropy))
