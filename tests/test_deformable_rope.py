"""Straighten Rope: spec, a full jit+vmap episode, expert vs random, ground truth, images.

One compiled program plays every episode (the expert and the random policy share it
through a per-episode mask), because MJX compiles slowly on a CPU.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlvlmf_jax import envs
from rlvlmf_jax.envs import rope_straighten as rs
from rlvlmf_jax.envs.base import FrameState

N_EPISODES = 50
CHUNK = 10


class Trace(NamedTuple):
    progress: jax.Array  # [B, T]
    success: jax.Array  # [B, T]
    done: jax.Array  # [B, T]
    truncation: jax.Array  # [B, T]
    obs: jax.Array  # [B, T, 36]
    speed: jax.Array  # [B, T] fastest rope point, m/s
    first: FrameState  # [B] frame at reset
    last: FrameState  # [B] frame after the last step
    obs0: jax.Array  # [B, 36]
    progress0: jax.Array  # [B]


@pytest.fixture(scope="module")
def task():
    return envs.make("rope-straighten")


@pytest.fixture(scope="module")
def trace(task) -> Trace:
    """N_EPISODES expert episodes then N_EPISODES random ones, vmapped in one program."""

    def episode(key, expert):
        k_reset, k_act = jax.random.split(key)
        state = task.reset(k_reset)

        def body(s, k):
            rand = jax.random.uniform(k, (6,), minval=-1.0, maxval=1.0)
            a = jnp.where(expert, rs.expert_policy(task, s), rand)
            s2 = task.step(s, a)
            speed = jnp.max(jnp.linalg.norm((s2.obs - s.obs).reshape(-1, 3), axis=-1)) / task.dt
            i = s2.info
            return s2, (i["progress"], i["success"], s2.done, i["truncation"], s2.obs, speed)

        end, out = jax.lax.scan(body, state, jax.random.split(k_act, task.horizon))
        return Trace(*out, task.frame_state(state), task.frame_state(end), state.obs,
                     state.info["progress"])

    keys = jax.random.split(jax.random.PRNGKey(7), 2 * N_EPISODES)
    expert = jnp.arange(2 * N_EPISODES) < N_EPISODES

    @jax.jit
    def run(keys, expert):
        # vmapped chunks of CHUNK episodes, mapped one after the other: batched MJX on a
        # CPU gets slower per episode beyond a few dozen (cache), so chunks are faster.
        chunk = lambda a: a.reshape((-1, CHUNK) + a.shape[1:])  # noqa: E731
        out = jax.lax.map(lambda kx: jax.vmap(episode)(*kx), (chunk(keys), chunk(expert)))
        return jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), out)

    return jax.device_get(run(keys, expert))


def test_spec(task):
    assert "rope-straighten" in envs.names()
    assert task.observation_size == 36  # the paper's 12 points x 3
    assert task.action_size == 6
    assert task.goal == "to straighten the blue rope"
    assert task.horizon == 40


def test_full_episode_is_finite_and_calm(trace):
    for leaf in (trace.progress, trace.obs, trace.speed):
        assert np.all(np.isfinite(leaf))
    # pickers move at most 0.02 m a step = 0.4 m/s; a rope point may whip a little faster
    assert trace.speed.max() < 2.0, trace.speed.max()
    # the rope stays on (or just above) the table
    z = trace.obs.reshape(*trace.obs.shape[:2], -1, 3)[..., 2]
    assert z.min() > 0.0 and z.max() < rs.MAX_HEIGHT + 0.05


def test_done_only_at_the_time_limit(trace, task):
    assert np.all(trace.done[:, :-1] == 0) and np.all(trace.done[:, -1] == 1)
    assert np.all(trace.truncation[:, -1] == 1)


def test_progress_is_end_to_end_over_length(trace, task):
    """Against numpy on the observation: |p_last - p_first| / rope length."""
    pts = trace.obs.reshape(*trace.obs.shape[:2], -1, 3)
    ref = np.linalg.norm(pts[..., -1, :] - pts[..., 0, :], axis=-1) / task.length
    np.testing.assert_allclose(trace.progress, ref, rtol=1e-5, atol=1e-6)
    # random starts: curled, never already straight
    assert trace.progress0.max() < 0.9


def test_expert_succeeds_and_random_does_not(trace):
    final = trace.success[:, -1]
    expert, rand = final[:N_EPISODES].mean(), final[N_EPISODES:].mean()
    assert expert >= 0.9, expert
    assert rand <= 0.1, rand
    assert np.all(trace.success == (trace.progress >= rs.SUCCESS_RATIO))


def test_images_show_the_rope_and_follow_it(task, trace):
    idx = np.array([0, 1])
    frames = jax.tree.map(lambda a, b: np.stack([a[idx], b[idx]]), trace.first, trace.last)
    img = np.asarray(task.render(frames, 64))  # [2, 2, 64, 64, 3] in one call
    assert img.shape == (2, 2, 64, 64, 3) and img.dtype == np.uint8
    rgb = img.astype(np.int32)
    blue = rgb[..., 2] > rgb[..., 0] + 110  # the rope; sky and table are far less blue
    frac = blue.mean(axis=(-1, -2))
    assert np.all((frac > 0.005) & (frac < 0.15)), frac
    # the straightened rope is drawn somewhere else than the curled one
    moved = np.mean(blue[0] != blue[1], axis=(-1, -2))
    assert np.all(moved > 0.002), moved
