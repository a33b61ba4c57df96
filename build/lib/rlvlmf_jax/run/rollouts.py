"""Random-action rollouts that yield frames to look at (for `rlvlmf render` and demos)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from rlvlmf_jax.envs import FrameState, Task


def _random_actions(key: jax.Array, steps: int, action_size: int) -> jax.Array:
    return jax.random.uniform(key, (steps, action_size), minval=-1.0, maxval=1.0)


@functools.partial(jax.jit, static_argnums=(0, 2))
def _rollout(task: Task, key: jax.Array, steps: int) -> FrameState:
    """Frames [steps + 1, ...] of one episode under uniform random actions."""
    k_reset, k_actions = jax.random.split(key)
    state = task.reset(k_reset)

    def body(state, action):
        state = task.step(state, action)
        return state, task.frame_state(state)

    _, frames = jax.lax.scan(body, state, _random_actions(k_actions, steps, task.action_size))
    first = jax.tree.map(lambda x: x[None], task.frame_state(state))
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b]), first, frames)


def random_rollout_frames(task: Task, seed: int, steps: int) -> FrameState:
    """Frames of one random-action episode of ``steps`` steps (initial frame included)."""
    return _rollout(task, jax.random.key(seed), steps)


def random_frames(task: Task, seed: int, n: int, max_steps: int | None = None) -> FrameState:
    """``n`` states reached by random actions after a random number of steps each.

    Each state comes from its own episode, stopped somewhere in its first
    ``max_steps`` steps (default half the horizon), so a batch shows a spread of
    situations rather than n copies of the initial state.
    """
    max_steps = max_steps or max(1, task.horizon // 2)
    k_rollouts, k_times = jax.random.split(jax.random.key(seed))
    frames = jax.vmap(lambda k: _rollout(task, k, max_steps))(jax.random.split(k_rollouts, n))
    times = jax.random.randint(k_times, (n,), 0, max_steps + 1)
    return jax.tree.map(lambda x: x[jnp.arange(n), times], frames)
