"""Pass Water: spec, PBF physics (finite, calm, particles conserved), ground truth,
expert vs random over 50 episodes, images.

The default glass of 384 particles plays one expert and one random episode (physics,
images); the 50-episode statistics use a 4 x 4 x 4 block (64 particles), the same
code about 30 times cheaper on a CPU (all-pairs neighbours).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlvlmf_jax import envs
from rlvlmf_jax.envs import pass_water as pw

N_EPISODES = 50


def _episodes(task, keys, expert):
    """Full episodes, vmapped; expert or uniform random actions."""

    def episode(key, use_expert):
        k_reset, k_act = jax.random.split(key)
        s0 = task.reset(k_reset)

        def body(s, k):
            rand = jax.random.uniform(k, (1,), minval=-1.0, maxval=1.0)
            s2 = task.step(s, jnp.where(use_expert, pw.expert_policy(task, s), rand))
            ke = 0.5 * jnp.mean(jnp.sum(s2.pipeline_state.v**2, -1))
            far = jnp.max(jnp.abs(s2.pipeline_state.x))
            i = s2.info
            return s2, (s2.obs, i["progress"], i["success"], s2.done, ke, far)

        end, out = jax.lax.scan(body, s0, jax.random.split(k_act, task.horizon))
        names = ("obs", "progress", "success", "done", "ke", "far")
        return dict(zip(names, out), obs0=s0.obs, first=task.frame_state(s0),
                    last=task.frame_state(end), n=end.pipeline_state.x.shape[0])

    return jax.device_get(jax.jit(jax.vmap(episode))(keys, expert))


@pytest.fixture(scope="module")
def task():
    return envs.make("pass-water")


@pytest.fixture(scope="module")
def full(task):
    """The default glass: episode 0 expert, episode 1 random."""
    return _episodes(task, jax.random.split(jax.random.PRNGKey(3), 2), jnp.array([True, False]))


@pytest.fixture(scope="module")
def stats():
    small = envs.make("pass-water", dims=(4, 4, 4))
    keys = jax.random.split(jax.random.PRNGKey(5), 2 * N_EPISODES)
    return _episodes(small, keys, jnp.arange(2 * N_EPISODES) < N_EPISODES)


def test_spec(task):
    assert "pass-water" in envs.names()
    assert task.n_particles == 384
    assert task.observation_size == 7
    assert task.action_size == 1
    assert task.horizon == 75
    assert task.goal.startswith("to move the container, which holds water, to be as close")


def test_episode_is_finite_calm_and_conserved(full):
    for key in ("obs", "progress", "ke"):
        assert np.all(np.isfinite(full[key])), key
    assert np.all(full["n"] == 384)
    # in + out fractions account for every particle at every step
    np.testing.assert_allclose(full["obs"][..., 5] + full["obs"][..., 6], 1.0, atol=1e-6)
    # no energy blow-up: the glass moves at <= 0.5 m/s, so should the water (on average)
    assert full["ke"].max() < 0.5, full["ke"].max()
    assert full["far"].max() < 2.0  # no particle flies off
    assert np.all(full["done"][:, :-1] == 0) and np.all(full["done"][:, -1] == 1)


def test_progress_against_observation(task, full):
    """The authors' reward from the 7-d state: -|x - target| - 10 * fraction outside."""
    obs = full["obs"]
    ref = -np.abs(obs[..., 0] - task.target) - pw.SPILL_PENALTY * obs[..., 6]
    np.testing.assert_allclose(full["progress"], ref, atol=1e-5)
    ok = (np.abs(obs[..., 0] - task.target) <= pw.SUCCESS_DISTANCE) & (obs[..., 6] <= pw.SUCCESS_SPILL)
    np.testing.assert_array_equal(full["success"], ok)
    # the glass starts full and the water sits below its rim
    assert np.all(full["obs0"][:, 5] == 1.0)
    assert np.all(full["obs0"][:, 4] < full["obs0"][:, 3])


def test_expert_delivers_and_random_does_not(full, stats):
    assert full["success"][0, -1] == 1 and full["obs"][0, -1, 6] < 0.02  # 384 particles
    expert = stats["success"][:N_EPISODES, -1].mean()
    rand = stats["success"][N_EPISODES:, -1].mean()
    assert expert >= 0.9, expert
    assert rand <= 0.1, rand
    assert np.all(np.isfinite(stats["progress"]))


def test_images_show_water_target_and_motion(task, full):
    frames = jax.tree.map(lambda a, b: np.stack([a, b]), full["first"], full["last"])
    img = np.asarray(task.render(frames, 64)).astype(np.int32)  # [2 (t), 2 (episode), 64, 64, 3]
    assert img.shape == (2, 2, 64, 64, 3)
    water = (img[..., 2] > img[..., 0] + 80) & (img[..., 2] > 120) & (img[..., 1] < 180)
    red = (img[..., 0] > 150) & (img[..., 1] < 80) & (img[..., 2] < 80)
    frac = water.mean(axis=(-1, -2))
    assert np.all((frac > 0.002) & (frac < 0.1)), frac
    assert red[0].mean(axis=(-1, -2)).min() > 0.001  # the target circle, before it is covered
    # the expert carried the water to the right (towards the target at +x)
    cols = np.arange(64)
    centre = [(water[t, 0] * cols).sum() / max(water[t, 0].sum(), 1) for t in (0, 1)]
    assert centre[1] > centre[0] + 10, centre
