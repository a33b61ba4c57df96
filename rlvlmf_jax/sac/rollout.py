"""Acting in a task: one vmapped step into ``Transition``s, auto-reset, evaluation.

A task is anything with the ``rlvlmf_jax.envs.Task`` surface: brax ``reset`` and
``step``, ``info['truncation']`` and ``info['success']``, ``frame_state`` and
``_success_now(pipeline_state)``. Tasks do not reset themselves; :func:`auto_reset`
replaces finished environments by fresh random initial states *after* the terminal
transition was recorded, so every transition keeps its true ``next_obs``.

Reward sources are functions ``reward_fn(reward_params, transitions) -> rewards`` (see
``rlvlmf_jax.sac.replay.RewardFn``); :data:`REWARD_SOURCES` holds the ground-truth
ones. A learned reward is one more such function, with its parameters carried in the
training state.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from brax.envs.base import State

from rlvlmf_jax._batching import batched_like
from rlvlmf_jax.sac import learner
from rlvlmf_jax.sac.replay import RewardFn, Transition


def gt_reward(reward_params: Any, t: Transition) -> jax.Array:
    """The task's dense reward (``state.reward``), as the 'GT task reward' baseline."""
    del reward_params
    return t.gt_reward


def sparse_reward(reward_params: Any, t: Transition) -> jax.Array:
    """1 when the task's success test holds after the step, else 0 ('GT sparse')."""
    del reward_params
    return t.success


REWARD_SOURCES: dict[str, RewardFn] = {"gt": gt_reward, "sparse": sparse_reward}


def _where_done(done: jax.Array, new: Any, old: Any) -> Any:
    """Per-env select over pytrees whose leaves have a leading [N] axis."""

    def pick(n, o):
        d = done.reshape(done.shape + (1,) * (n.ndim - done.ndim))
        return jnp.where(d, n, o)

    return jax.tree.map(pick, new, old)


def env_step(
    task: Any, reward_fn: RewardFn, reward_params: Any, env: State, action: jax.Array
) -> tuple[State, Transition]:
    """Steps ``N`` environments (``env`` leaves ``[N, ...]``, ``action [N, A]``)."""
    nxt = jax.vmap(task.step)(env, action)
    truncated = nxt.info["truncation"].astype(jnp.float32)
    t = Transition(
        obs=env.obs,
        action=action,
        reward=jnp.zeros_like(nxt.reward),
        gt_reward=nxt.reward,
        success=jax.vmap(task._success_now)(nxt.pipeline_state).astype(jnp.float32),
        next_obs=nxt.obs,
        terminated=nxt.done * (1.0 - truncated),
        truncated=truncated,
        next_frame=jax.vmap(task.frame_state)(nxt),
    )
    return nxt, t._replace(reward=reward_fn(reward_params, t).astype(jnp.float32))


def transition_example(task: Any, env: State) -> Transition:
    """The shapes of one (unbatched) transition that :func:`env_step` makes from
    environments shaped like ``env`` (leaves ``[N, ...]``, arrays or shapes). Read off
    the state, not traced through a step: tracing the physics and a learned reward's
    renderer only to learn these shapes cost every run seconds."""
    def one(shape, dtype=jnp.float32):
        return jax.ShapeDtypeStruct(tuple(shape), dtype)

    scalar = one(())
    frame = jax.eval_shape(jax.vmap(task.frame_state), env)
    return Transition(
        obs=one(env.obs.shape[1:], env.obs.dtype),
        action=one((task.action_size,)),
        reward=scalar,
        gt_reward=one((), env.reward.dtype),
        success=scalar,
        next_obs=one(env.obs.shape[1:], env.obs.dtype),
        terminated=one((), jnp.result_type(env.done.dtype, jnp.float32)),
        truncated=scalar,
        next_frame=jax.tree.map(lambda x: one(x.shape[1:], x.dtype), frame),
    )


def reset_keys(key: jax.Array, n: int) -> jax.Array:
    return jax.random.split(key, n)


def auto_reset(task: Any, env: State, done: jax.Array, key: jax.Array) -> State:
    """Environments with ``done [N]`` set start a fresh episode from a random state."""
    fresh = jax.vmap(task.reset)(reset_keys(key, done.shape[0]))
    return _where_done(done, fresh, env)


class EvalRollout(NamedTuple):
    """Deterministic-policy episodes of one seed."""

    frames: Any  # FrameState [T + 1, E] (initial frame first)
    reward: jax.Array  # [T, E] GT reward, zero after the episode ended
    alive: jax.Array  # [T, E] 1.0 while the step belongs to the episode
    episode_return: jax.Array  # [E]
    success: jax.Array  # [E] info['success'] at the episode's end


def eval_rollout(
    task: Any, sac: learner.SACState, key: jax.Array, episodes: int, keep_frames: bool = False
) -> EvalRollout:
    """Runs ``episodes`` episodes from random initial states with ``tanh(mean)``
    actions for the task's ``horizon`` steps (an episode that terminates earlier
    stops counting there). ``frames`` is ``None`` unless ``keep_frames``."""
    env = jax.vmap(task.reset)(reset_keys(key, episodes))
    zeros = jnp.zeros((episodes,), jnp.float32)

    def step(carry, _):
        env, alive, ret, success = carry
        nxt = jax.vmap(task.step)(env, learner.greedy_action(sac, env.obs))
        reward = nxt.reward * alive
        ending = alive * nxt.done
        success = jnp.where(ending > 0, nxt.info["success"], success)
        frame = jax.vmap(task.frame_state)(nxt) if keep_frames else None
        out = (frame, reward, alive)
        return (nxt, alive * (1.0 - nxt.done), ret + reward, success), out

    init = batched_like((env, jnp.ones_like(zeros), zeros, zeros), key)
    (last, alive, ret, success), (frames, rewards, alives) = jax.lax.scan(
        step, init, None, length=int(task.horizon)
    )
    # Tasks end every episode by the horizon; should one still run, it ends here.
    success = jnp.where(alive > 0, last.info["success"], success)
    if keep_frames:
        first = jax.vmap(task.frame_state)(env)
        frames = jax.tree.map(lambda f, fs: jnp.concatenate([f[None], fs]), first, frames)
    return EvalRollout(frames, rewards, alives, ret, success)


def evaluate(task: Any, sac: learner.SACState, key: jax.Array, episodes: int) -> dict:
    """``eval/return`` and ``eval/success_rate`` of one seed (scalars)."""
    r = eval_rollout(task, sac, key, episodes)
    return {
        "eval/return": jnp.mean(r.episode_return),
        "eval/success_rate": jnp.mean(r.success),
    }
