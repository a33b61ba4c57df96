"""Cloth Fold: spec, PBD physics (finite, conserved, bounded strain), ground truth,
expert vs random over 50 episodes, images.

The full 40 x 40 cloth plays one expert and one random episode (physics, images); the
50-episode statistics use a 20 x 20 cloth of the same size, which runs the same code
about four times cheaper on a CPU (the docs report the 40 x 40 figures: 50/50 and 0/50).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlvlmf_jax import envs
from rlvlmf_jax.envs import cloth_fold as cf
from rlvlmf_jax.envs import particles as pbd

N_EPISODES = 50
STATS_N = 20


def _episodes(task, keys, expert):
    """One step (= one pick-and-place) per episode, vmapped; expert or uniform random."""

    def episode(key, use_expert):
        k_reset, k_act = jax.random.split(key)
        s0 = task.reset(k_reset)
        rand = jax.random.uniform(k_act, (2,), minval=-1.0, maxval=1.0)
        s1 = task.step(s0, jnp.where(use_expert, cf.expert_policy(task, s0), rand))
        grid = s1.pipeline_state.x.reshape(task.n, task.n, 3)
        return dict(
            x0=s0.pipeline_state.x, x1=s1.pipeline_state.x, obs0=s0.obs, obs1=s1.obs,
            progress0=s0.info["progress"], progress=s1.info["progress"],
            success=s1.info["success"], done=s1.done, truncation=s1.info["truncation"],
            strain=pbd.grid_strain(grid, task.passes),
            first=task.frame_state(s0), last=task.frame_state(s1),
        )

    return jax.device_get(jax.jit(jax.vmap(episode))(keys, expert))


@pytest.fixture(scope="module")
def task():
    return envs.make("cloth-fold")


@pytest.fixture(scope="module")
def full(task):
    """The 40 x 40 cloth: episode 0 expert, episode 1 random."""
    return _episodes(task, jax.random.split(jax.random.PRNGKey(3), 2), jnp.array([True, False]))


@pytest.fixture(scope="module")
def stats():
    small = envs.make("cloth-fold", n=STATS_N)
    keys = jax.random.split(jax.random.PRNGKey(5), 2 * N_EPISODES)
    return _episodes(small, keys, jnp.arange(2 * N_EPISODES) < N_EPISODES)


def test_spec(task):
    assert "cloth-fold" in envs.names()
    assert task.n == 40
    assert task.observation_size == 3 + 8 * 8 * 3  # picker + 8 x 8 subsampled particles
    assert task.action_size == 2
    assert task.horizon == 1
    assert task.goal == "to fold the cloth diagonally from top left corner to bottom right corner"


def test_episode_is_finite_conserved_and_bounded(task, full):
    for key in ("x1", "obs1", "progress"):
        assert np.all(np.isfinite(full[key])), key
    assert full["x1"].shape == (2, 40 * 40, 3)  # no particle made or lost
    # the cloth stays on the table, near where it was
    assert full["x1"][..., 2].min() >= task.thickness / 2 - 1e-6
    assert np.abs(full["x1"][..., :2]).max() < 0.6
    # constraint violation stays bounded: no stretch edge off its rest length by 50%
    assert full["strain"].max() < 0.5, full["strain"]
    assert np.all(full["done"] == 1) and np.all(full["truncation"] == 1)


def test_observation_is_picker_and_subsampled_grid(task, full):
    sub = np.round(np.linspace(0, 39, 8)).astype(int)
    idx = (sub[:, None] * 40 + sub[None, :]).ravel()
    np.testing.assert_allclose(full["obs0"][:, 3:], full["x0"][:, idx].reshape(2, -1), atol=1e-6)
    np.testing.assert_allclose(full["obs0"][:, :3], full["x0"][:, 0], atol=1e-6)  # corner held


def test_progress_against_numpy(task):
    """0 for the flat cloth, 1 for a perfect fold, and the numpy formula in between."""
    flat = np.asarray(task._rest_grid())
    r, c = np.divmod(np.arange(40 * 40), 40)
    half = (r + c) < 39
    mirror = (39 - c) * 40 + (39 - r)

    def ref(x):
        d = np.linalg.norm(x[half, :2] - x[mirror[half], :2], axis=-1).mean()
        d0 = np.linalg.norm(flat[half, :2] - flat[mirror[half], :2], axis=-1).mean()
        return 1.0 - d / d0

    folded = flat.copy()
    folded[half] = flat[mirror[half]] + np.array([0.0, 0.0, task.thickness])
    rng = np.random.default_rng(0)
    noisy = folded + rng.normal(0.0, 0.01, folded.shape)
    for x, want in ((flat, 0.0), (folded, 1.0), (noisy, None)):
        got = float(task.fold_distance(jnp.asarray(x, jnp.float32)))
        got = 1.0 - got / task._flat_dist
        np.testing.assert_allclose(got, ref(x) if want is None else want, atol=1e-4)


def test_expert_folds_and_random_does_not(full, stats):
    assert full["success"][0] == 1 and full["progress"][0] > 0.93  # the 40 x 40 expert
    expert = stats["success"][:N_EPISODES].mean()
    rand = stats["success"][N_EPISODES:].mean()
    assert expert >= 0.9, expert
    assert rand <= 0.1, rand
    assert np.all(np.abs(stats["progress0"]) < 1e-4)  # every episode starts flat
    assert np.all(np.isfinite(stats["progress"]))


def test_images_show_the_cloth_and_the_fold(task, full):
    frames = jax.tree.map(lambda a, b: np.stack([a, b]), full["first"], full["last"])
    img = np.asarray(task.render(frames, 64)).astype(np.int32)  # [2 (t), 2 (episode), 64, 64, 3]
    assert img.shape == (2, 2, 64, 64, 3)
    cloth = img[..., 0] > img[..., 2] + 60  # yellow front / red back vs the grey table
    frac = cloth.mean(axis=(-1, -2))
    assert np.all((frac > 0.1) & (frac < 0.7)), frac
    # folded in half: the expert's cloth covers about half the area it did flat
    ratio = frac[1, 0] / frac[0, 0]
    assert 0.35 < ratio < 0.7, ratio
    # and shows its underside (red) where it was yellow
    red_after = np.mean(cloth[1, 0] & (img[1, 0, ..., 1] < img[1, 0, ..., 0] * 0.6))
    assert red_after > 0.5 * frac[1, 0], red_after
