"""Random-action rollouts that yield frames to look at (for `rlvlmf render` and demos),
and the rendering of a whole episode's frames for a GIF."""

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


# Frames ray-cast per call when rendering a whole episode. One call renders every frame
# it is given at once, with per-pixel temporaries for every geom: a 500-step MetaWorld
# episode of 4 evaluation episodes at 300x300 asked the CPU for 64 GB in one call
# (about 32 MB a frame). 16 frames keep a call near half a GB.
FRAMES_PER_CALL = 16


def render_over_time(task: Task, frames: FrameState, size: int, per_step: int = 1,
                     frames_per_call: int = FRAMES_PER_CALL, **render_options) -> jax.Array:
    """``task.render`` of frames ``[T, ...]``, a few time steps per call (``per_step``:
    frames at each time step, e.g. episodes side by side), so memory stays bounded
    whatever the episode length: uint8 ``[T, ..., size, size, 3]``."""
    steps_per_call = max(1, frames_per_call // max(1, per_step))
    return _render_over_time(task, frames, size, steps_per_call,
                             tuple(sorted(render_options.items())))


@functools.partial(jax.jit, static_argnums=(0, 2, 3, 4))
def _render_over_time(task, frames, size, steps_per_call, render_options):
    return jax.lax.map(lambda f: task.render(f, size, **dict(render_options)), frames,
                       batch_size=steps_per_call)
