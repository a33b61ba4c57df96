"""The task interface and CartPole: jit/vmap, determinism, NaN-freedom, ground truth."""

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_wrappers

from rlvlmf_jax import envs

STEPS = 1000
BATCH = 8


@pytest.fixture(scope="module")
def cartpole():
    return envs.make("cartpole")


def test_registry_lists_and_rejects():
    assert "cartpole" in envs.names()
    with pytest.raises(KeyError, match="unknown task 'nope'"):
        envs.make("nope")


def test_spec(cartpole):
    assert cartpole.observation_size == 4
    assert cartpole.action_size == 1
    assert cartpole.horizon == 100
    assert cartpole.goal == "to balance the brown pole on the black cart to be upright"
    assert cartpole.dt == pytest.approx(0.02)
    assert cartpole.backend == "mjx"


class Trace(NamedTuple):
    obs: jax.Array  # [B, T, 4]
    action: jax.Array  # [B, T, 1]
    reward: jax.Array  # [B, T]
    done: jax.Array  # [B, T]
    truncation: jax.Array  # [B, T]
    steps: jax.Array  # [B, T]
    success: jax.Array  # [B, T]
    progress: jax.Array  # [B, T]
    qpos0: jax.Array  # [B, 2]
    qvel0: jax.Array  # [B, 2]


@pytest.fixture(scope="module")
def rollout(cartpole):
    """One compiled program for every rollout test (MJX compiles slowly on CPU).

    Actions follow a linear policy plus uniform noise, ``clip(obs @ gain + bias +
    noise * u)``, so the same program plays random, balancing and pushing policies.
    """

    def episode(key, gain, bias, noise):
        k_reset, k_steps = jax.random.split(key)

        def body(state, k):
            u = jax.random.uniform(k, (1,), minval=-1, maxval=1)
            action = jnp.clip(state.obs @ gain + bias + noise * u, -1, 1)
            state = cartpole.step(state, action)
            i = state.info
            return state, (state.obs, action, state.reward, state.done, i["truncation"],
                           i["steps"], i["success"], i["progress"])

        first = cartpole.reset(k_reset)
        _, out = jax.lax.scan(body, first, jax.random.split(k_steps, STEPS))
        return Trace(*out, first.pipeline_state.qpos, first.pipeline_state.qvel)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def run(keys, gain, bias, noise):
        return jax.vmap(episode, in_axes=(0, None, None, None))(keys, gain, bias, noise)

    def play(seed, gain=(0.0, 0.0, 0.0, 0.0), bias=0.0, noise=1.0):
        keys = jax.random.split(jax.random.key(seed), BATCH)
        gain = jnp.asarray(gain, jnp.float32)[:, None]
        return jax.tree.map(np.asarray, run(keys, gain, jnp.float32(bias), jnp.float32(noise)))

    chex.clear_trace_counter()
    return play


BALANCE = dict(gain=(1.0, 1.5, 8.0, 1.5), noise=0.0)
PUSH = dict(bias=1.0, noise=0.0)


def test_step_traces_once_for_new_keys_and_policies(rollout):
    rollout(0)
    rollout(1, **BALANCE)  # raises if the rollout program is traced again


def test_programs_and_tasks_share_one_trace_of_the_mjx_step(monkeypatch):
    """``envs.base.physics_steps`` is jitted at module level with the model as an
    argument: two programs (one a ``scan``) over two tasks built from the same scene
    trace ``mjx.step`` once between them."""
    from mujoco import mjx

    from rlvlmf_jax.envs import base

    traced = []
    real_step = mjx.step
    monkeypatch.setattr(mjx, "step", lambda m, d: traced.append(1) or real_step(m, d))
    base.physics_steps.clear_cache()
    a, b = envs.make("cartpole"), envs.make("cartpole")
    state = jax.eval_shape(a.reset, jax.random.key(0))
    action = jnp.zeros((1,))

    def two_steps(s):
        return jax.lax.scan(lambda s, _: (b.step(s, action), None), s, None, length=2)[0]

    jax.eval_shape(a.step, state, action)
    jax.eval_shape(two_steps, state)
    assert len(traced) == 1


def test_deterministic_for_fixed_key(rollout):
    a, b, c = rollout(3), rollout(3), rollout(4)
    chex.assert_trees_all_equal(a, b)
    assert not np.allclose(a.obs, c.obs)


def test_nan_free_for_1000_random_steps(rollout):
    """1000 steps straight (ten times the horizon, no reset): the physics stays finite."""
    trace = rollout(0)
    assert np.isfinite(trace.obs).all() and np.isfinite(trace.reward).all()
    assert trace.steps[:, -1].tolist() == [STEPS] * BATCH


def test_time_limit_truncates_without_terminating(cartpole, rollout):
    trace = rollout(0)
    horizon = cartpole.horizon
    assert np.all(trace.done[:, : horizon - 1] == 0)
    assert np.all(trace.done[:, horizon - 1] == 1) and np.all(trace.truncation[:, horizon - 1] == 1)


def test_reset_is_near_upright_and_random(rollout):
    trace = rollout(0)
    start = np.concatenate([trace.qpos0, trace.qvel0], axis=1)  # [B, 4]
    assert np.all(np.abs(start) <= 0.05 + 1e-6)
    assert start.std(axis=0).min() > 0.01  # all four variables are randomised
    assert len(np.unique(start[:, 1])) == BATCH


def test_ground_truth_against_mujoco_c(cartpole, rollout):
    """Observations, rewards and progress agree with MuJoCo's C stepping of the same model."""
    trace = rollout(5)
    m = cartpole.mj_model
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = trace.qpos0[0], trace.qvel0[0]
    for t in range(30):
        d.ctrl[:] = trace.action[0, t]
        for _ in range(cartpole.n_substeps):
            mujoco.mj_step(m, d)
        theta = np.arctan2(np.sin(d.qpos[1]), np.cos(d.qpos[1]))
        expected = [d.qpos[0], d.qvel[0], theta, d.qvel[1]]
        np.testing.assert_allclose(trace.obs[0, t], expected, rtol=1e-3, atol=1e-4)
        np.testing.assert_allclose(trace.reward[0, t], -np.degrees(abs(theta)), rtol=1e-3, atol=1e-3)
        np.testing.assert_allclose(trace.progress[0, t], 1 - abs(theta) / np.pi, rtol=1e-4)


def test_success_spans_the_episode(cartpole, rollout):
    """A balancing controller succeeds; a push that drops the pole fails for good."""
    end = cartpole.horizon - 1
    ok, pushed = rollout(0, **BALANCE), rollout(0, **PUSH)
    assert np.all(ok.success[:, end] == 1.0)
    assert np.all(pushed.success[:, end] == 0.0)
    assert np.all(np.diff(pushed.success[:, : end + 1], axis=1) <= 0)  # never successful again
    random = rollout(0)
    assert random.success[:, end].mean() < 0.5


def test_brax_training_wrappers_compose(cartpole):
    """brax's own wrappers (vmap, episode, auto-reset) run our task unchanged."""
    env = brax_wrappers.wrap(cartpole, episode_length=cartpole.horizon, action_repeat=1)
    # brax wrappers take raw uint32 keys (shape [2]), not typed keys.
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 4))
    step = jax.jit(env.step)
    for _ in range(cartpole.horizon + 5):
        state = step(state, jnp.zeros((4, 1)))
    assert state.obs.shape == (4, 4)
    assert np.all(np.asarray(state.info["steps"]) < cartpole.horizon)  # auto-reset happened
