"""The SAC learner: a frozen state pytree and one pure ``update(state, batch)``.

One update does, in PEBBLE's order: a critic step on the soft TD target (target
critics, next actions from the current actor), then -- every
``actor_update_period`` updates -- an actor step against the *updated* critics and a
temperature step, then -- every ``target_update_period`` updates -- a Polyak step of
the target critics. ``update`` is pure, so ``jax.jit(update)`` compiles once per
configuration and ``jax.vmap(update)`` trains independent seeds together.

The learner sees only ``Batch`` (observations, actions, rewards, terminations): where
the rewards come from (the task, a sparse success signal, a learned image reward) is
decided by whoever fills the batch.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from rlvlmf_jax.sac import losses
from rlvlmf_jax.sac.config import SACConfig
from rlvlmf_jax.sac.networks import Actor, TwinCritic, squash


class Batch(NamedTuple):
    """A minibatch of transitions for one SAC update."""

    obs: jax.Array  # [B, obs_dim]
    action: jax.Array  # [B, action_dim]
    reward: jax.Array  # [B] the reward the learner is trained on
    next_obs: jax.Array  # [B, obs_dim]
    terminated: jax.Array  # [B] 1.0 cuts the bootstrap; truncation must not set it


@struct.dataclass
class SACState:
    """Everything SAC learns and needs to resume: params, optimiser states, key."""

    actor_params: Any
    critic_params: Any  # leaves with a leading [num_critics] axis
    target_critic_params: Any
    log_alpha: jax.Array  # []
    actor_opt_state: Any
    critic_opt_state: Any
    alpha_opt_state: Any
    step: jax.Array  # [] int32, gradient updates done
    key: jax.Array  # [2] uint32, noise of the updates
    config: SACConfig = struct.field(pytree_node=False)
    action_size: int = struct.field(pytree_node=False)

    @property
    def alpha(self) -> jax.Array:
        return jnp.exp(self.log_alpha)

    @property
    def target_entropy(self) -> float:
        te = self.config.target_entropy
        return -float(self.action_size) if te is None else float(te)


def networks(config: SACConfig, action_size: int) -> tuple[Actor, TwinCritic]:
    dtype = jnp.dtype(config.compute_dtype)
    actor = Actor(
        tuple(config.actor_hidden), action_size, config.log_std_min, config.log_std_max, dtype
    )
    return actor, TwinCritic(tuple(config.critic_hidden), 2, dtype)


def optimizers(config: SACConfig) -> tuple[optax.GradientTransformation, ...]:
    """Adam for actor, critics and log-temperature (PEBBLE's betas 0.9 / 0.999)."""
    return (
        optax.adam(config.actor_lr),
        optax.adam(config.critic_lr),
        optax.adam(config.alpha_lr),
    )


def init(key: jax.Array, obs_size: int, action_size: int, config: SACConfig) -> SACState:
    """Fresh learner; ``key`` is a raw ``jax.random.PRNGKey``-style uint32 key."""
    key, k_actor, k_critic = jax.random.split(key, 3)
    actor, critic = networks(config, action_size)
    obs = jnp.zeros((1, obs_size), jnp.float32)
    action = jnp.zeros((1, action_size), jnp.float32)
    actor_params = actor.init(k_actor, obs)
    critic_params = critic.init(k_critic, obs, action)
    log_alpha = jnp.asarray(jnp.log(config.init_temperature), jnp.float32)
    actor_tx, critic_tx, alpha_tx = optimizers(config)
    return SACState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=jax.tree.map(jnp.copy, critic_params),  # own buffers
        log_alpha=log_alpha,
        actor_opt_state=actor_tx.init(actor_params),
        critic_opt_state=critic_tx.init(critic_params),
        alpha_opt_state=alpha_tx.init(log_alpha),
        step=jnp.zeros((), jnp.int32),
        key=key,
        config=config,
        action_size=action_size,
    )


def policy(state: SACState, actor_params: Any, obs: jax.Array, noise: jax.Array):
    """Tanh-Gaussian action and log-prob for given noise: ``[..., O] -> [..., A], [...]``."""
    actor, _ = networks(state.config, state.action_size)
    mean, log_std = actor.apply(actor_params, obs)
    return squash(mean, log_std, noise)


def sample_action(state: SACState, obs: jax.Array, key: jax.Array) -> jax.Array:
    """Stochastic action for exploration: ``obs [..., O] -> action [..., A]``."""
    noise = jax.random.normal(key, obs.shape[:-1] + (state.action_size,))
    return policy(state, state.actor_params, obs, noise)[0]


def greedy_action(state: SACState, obs: jax.Array) -> jax.Array:
    """Deterministic action ``tanh(mean)`` for evaluation: ``[..., O] -> [..., A]``."""
    actor, _ = networks(state.config, state.action_size)
    mean, _ = actor.apply(state.actor_params, obs)
    return jnp.tanh(mean)


def critic_objective(
    critic_params: Any, state: SACState, batch: Batch, next_noise: jax.Array
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Critic loss of ``critic_params`` on ``batch``; ``next_noise [B, A]`` draws a'."""
    _, critic = networks(state.config, state.action_size)
    next_action, next_log_prob = policy(state, state.actor_params, batch.next_obs, next_noise)
    next_q = critic.apply(state.target_critic_params, batch.next_obs, next_action)
    target = losses.soft_td_target(
        batch.reward, batch.terminated, next_q, next_log_prob, state.alpha,
        state.config.discount,
    )
    q = critic.apply(critic_params, batch.obs, batch.action)
    loss = losses.critic_loss(q, target)
    return loss, {"critic/q": jnp.mean(q), "critic/target": jnp.mean(target)}


def actor_objective(
    actor_params: Any, critic_params: Any, state: SACState, obs: jax.Array, noise: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Actor loss of ``actor_params`` against ``critic_params``; returns log pi too."""
    _, critic = networks(state.config, state.action_size)
    action, log_prob = policy(state, actor_params, obs, noise)
    q = critic.apply(critic_params, obs, action)
    return losses.actor_loss(q, log_prob, state.alpha), log_prob


def polyak(target: Any, online: Any, tau: jax.Array | float) -> Any:
    """``target <- tau * online + (1 - tau) * target``, leaf by leaf."""
    return jax.tree.map(lambda t, o: t + tau * (o - t), target, online)


def _norm(tree: Any) -> jax.Array:
    return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(tree)))


def _select(flag: jax.Array, new: Any, old: Any) -> Any:
    return jax.tree.map(lambda n, o: jnp.where(flag, n, o), new, old)


def update(state: SACState, batch: Batch, *, grad_norms: bool = True
           ) -> tuple[SACState, dict[str, jax.Array]]:
    """One SAC gradient update. Pure; metrics are scalars named ``critic/...``,
    ``actor/...``, ``alpha/...``.

    ``grad_norms=False`` leaves out ``critic/grad_norm`` and ``actor/grad_norm``: they
    are a reduction kernel per parameter leaf, about 7% of a CartPole-sized update on
    an H100 (``benchmarks/sac_update_ablation.py``), so the training chunk computes
    them on one update of each iteration only."""
    cfg = state.config
    actor_tx, critic_tx, alpha_tx = optimizers(cfg)
    key, k_next, k_actor = jax.random.split(state.key, 3)
    noise_shape = batch.action.shape

    # Critic step.
    (c_loss, c_aux), c_grads = jax.value_and_grad(critic_objective, has_aux=True)(
        state.critic_params, state, batch, jax.random.normal(k_next, noise_shape)
    )
    c_updates, critic_opt_state = critic_tx.update(c_grads, state.critic_opt_state)
    critic_params = optax.apply_updates(state.critic_params, c_updates)

    # Actor step against the updated critics, then the temperature.
    (a_loss, log_prob), a_grads = jax.value_and_grad(actor_objective, has_aux=True)(
        state.actor_params, critic_params, state, batch.obs,
        jax.random.normal(k_actor, noise_shape),
    )
    a_updates, actor_opt_state = actor_tx.update(a_grads, state.actor_opt_state)
    actor_params = optax.apply_updates(state.actor_params, a_updates)
    t_loss, t_grad = jax.value_and_grad(losses.temperature_loss)(
        state.log_alpha, log_prob, state.target_entropy
    )
    log_alpha, alpha_opt_state = state.log_alpha, state.alpha_opt_state
    if cfg.learn_temperature:
        t_updates, alpha_opt_state = alpha_tx.update(t_grad, state.alpha_opt_state)
        log_alpha = optax.apply_updates(state.log_alpha, t_updates)
    if cfg.actor_update_period > 1:
        do_actor = state.step % cfg.actor_update_period == 0
        actor_params, actor_opt_state, log_alpha, alpha_opt_state = _select(
            do_actor,
            (actor_params, actor_opt_state, log_alpha, alpha_opt_state),
            (state.actor_params, state.actor_opt_state, state.log_alpha,
             state.alpha_opt_state),
        )

    # Target critics.
    do_target = state.step % cfg.target_update_period == 0
    tau = jnp.where(do_target, cfg.tau, 0.0)
    target_critic_params = polyak(state.target_critic_params, critic_params, tau)

    new_state = state.replace(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=target_critic_params,
        log_alpha=log_alpha,
        actor_opt_state=actor_opt_state,
        critic_opt_state=critic_opt_state,
        alpha_opt_state=alpha_opt_state,
        step=state.step + 1,
        key=key,
    )
    metrics = {
        "critic/loss": c_loss,
        **c_aux,
        "actor/loss": a_loss,
        "actor/entropy": -jnp.mean(log_prob),
        "alpha/value": jnp.exp(log_alpha),
        "alpha/loss": t_loss,
    }
    if grad_norms:
        metrics.update({"critic/grad_norm": _norm(c_grads), "actor/grad_norm": _norm(a_grads)})
    return new_state, metrics
