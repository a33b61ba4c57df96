"""Pass Water: spec, arguments, PBF physics (finite, calm, every particle accounted for,
none merged), ground truth, expert vs random, images.

The default glass of 384 particles plays one expert and one random episode (every
test but the statistics). The 50 + 50 randomised episodes (marked slow) use a
4 x 4 x 4 block (64 particles) in a glass sized to it: the same code, about 30 times
cheaper on a CPU (all-pairs neighbours; 100 full-size episodes take about 10 minutes
on the 2-core CI machine). Full-size figures are in docs/deformable.md.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlvlmf_jax import envs
from rlvlmf_jax.envs import pass_water as pw
from rlvlmf_jax.run import config

N_EPISODES = 50
MAX_SPEED = 4.0  # m/s: the glass moves at <= 0.5 m/s; sloshing stays well below this
# Two particles closer than this (in spacings) have merged. Without the solver's
# minimum distance 5-30% of the particles ended an episode in exactly coincident pairs
# (distance 0), which PBF never parts again; with it the closest pair seen in 100
# full-size episodes was 0.02 spacing (a corner clamp right after a push).
MERGED = 0.005
# non-background pixel fraction (the water alone) of a 64 px frame: ~0.02 at 384 particles
WATER_FRACTION = (0.01, 0.04)


def _episodes(task, keys, expert):
    """Full episodes, vmapped; expert or uniform random actions."""

    def episode(key, use_expert):
        k_reset, k_act = jax.random.split(key)
        s0 = task.reset(k_reset)

        def body(s, k):
            rand = jax.random.uniform(k, (1,), minval=-1.0, maxval=1.0)
            s2 = task.step(s, jnp.where(use_expert, pw.expert_policy(task, s), rand))
            v2 = jnp.sum(s2.pipeline_state.v**2, -1)
            i = s2.info
            return s2, (s2.obs, i["progress"], i["success"], s2.done, 0.5 * jnp.mean(v2),
                        jnp.sqrt(jnp.max(v2)))

        end, out = jax.lax.scan(body, s0, jax.random.split(k_act, task.horizon))
        names = ("obs", "progress", "success", "done", "ke", "vmax")
        return dict(zip(names, out), obs0=s0.obs, x0=s0.pipeline_state.x,
                    x=end.pipeline_state.x, glass=end.pipeline_state.glass,
                    first=task.frame_state(s0), last=task.frame_state(end))

    return jax.device_get(jax.jit(jax.vmap(episode))(keys, expert))


def _census(x, glass, tol=1e-4):
    """numpy, from positions [B, N, 3] and glass [B, 4] (floor-centre x, half-sizes,
    height): [B, N] in the glass (SoftGym's ``in_glass``: within its outer box up to
    the rim) and [B, N] inside its solid walls or floor (more than ``tol`` m deep)."""
    lx, ly, z = np.abs(x[..., 0] - glass[:, None, 0]), np.abs(x[..., 1]), x[..., 2]
    ax, ay, h = glass[:, None, 1], glass[:, None, 2], glass[:, None, 3]
    inside = (lx <= ax + pw.WALL) & (ly <= ay + pw.WALL) & (z <= h + pw.WALL)
    block = (lx < ax + pw.WALL - tol) & (ly < ay + pw.WALL - tol) & (z < h - tol)
    cavity = (lx < ax + tol) & (ly < ay + tol) & (z > pw.WALL - tol)
    return inside, block & ~cavity


def _min_pair_distance(x):
    out = []
    for xi in x:
        d = np.linalg.norm(xi[:, None] - xi[None], axis=-1)
        np.fill_diagonal(d, np.inf)
        out.append(d.min())
    return np.array(out)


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



def test_preset_has_the_papers_feedback_schedule():
    """configs/pass-water.toml: M / K / N = 100 / 5000 / 12000 with the ResNet-18 reward."""
    run = config.resolve("pass-water", reward="learned")  # validated, sessions on chunk ends
    assert run.preset == "pass-water"
    p = run.pebble
    assert (p.queries_per_session, p.session_every, p.budget) == (100, 5000, 12000)
    assert p.network == "resnet18"


@pytest.mark.parametrize("kwargs, word", [
    (dict(dims=(4, 4)), "dims"), (dict(dims=(4, 0, 4)), "dims"), (dict(dims=(4, 4.5, 4)), "dims"),
    (dict(substeps=0), "substeps"), (dict(dt=-0.01), "dt"), (dict(iterations=0), "iterations"),
])
def test_bad_arguments_raise_a_one_line_error(kwargs, word):
    with pytest.raises(ValueError, match=f"^pass-water: {word}") as err:
        envs.make("pass-water", **kwargs)
    assert "\n" not in str(err.value)


def test_episode_is_finite_and_calm(full):
    for key in ("obs", "progress", "ke", "vmax", "x"):
        assert np.all(np.isfinite(full[key])), key
    # no energy blow-up at any step: the glass moves at <= 0.5 m/s, so does the water
    # on average, and no droplet is ever flung much faster
    assert full["ke"].max() < 0.5, full["ke"].max()
    assert full["vmax"].max() < MAX_SPEED, full["vmax"].max()
    assert np.abs(full["x"]).max() < 2.0  # no particle flies off
    assert np.all(full["done"][:, :-1] == 0) and np.all(full["done"][:, -1] == 1)


def _check_accounted_for(out, n):
    """Every particle still a particle of its own, somewhere it may be: finite, on or
    above the table, not inside the glass's walls or floor, not merged with another;
    and the state's in / out fractions are the numpy count."""
    assert out["x"].shape[1] == n and np.all(np.isfinite(out["x"]))
    assert out["x"][..., 2].min() >= pw.SPACING / 2 - 1e-6
    inside, in_solid = _census(out["x"], out["glass"])
    assert not in_solid.any(), in_solid.sum(1)
    np.testing.assert_allclose(out["obs"][:, -1, 5], inside.mean(1), atol=1e-6)
    np.testing.assert_allclose(out["obs"][:, -1, 6], 1.0 - inside.mean(1), atol=1e-6)
    gap = _min_pair_distance(out["x"]) / pw.SPACING
    assert np.all(gap > MERGED), gap.min()


def test_every_particle_is_accounted_for(full):
    _check_accounted_for(full, 384)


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


def test_full_size_expert_delivers_and_random_does_not(full):
    assert full["success"][0, -1] == 1 and full["obs"][0, -1, 6] < 0.02
    assert full["success"][1, -1] == 0


@pytest.mark.slow
def test_expert_succeeds_and_random_fails_over_50_episodes(stats):
    expert = stats["success"][:N_EPISODES, -1].mean()
    rand = stats["success"][N_EPISODES:, -1].mean()
    assert expert >= 0.9, expert
    assert rand <= 0.1, rand
    # and every one of the 100 stays physical, with all 64 particles accounted for
    assert stats["ke"].max() < 0.5 and stats["vmax"].max() < MAX_SPEED
    _check_accounted_for(stats, 64)


def test_images_show_water_target_and_motion(task, full):
    frames = jax.tree.map(lambda a, b: np.stack([a, b]), full["first"], full["last"])
    dry = frames.replace(x=np.full_like(frames.x, -1.0))  # the water under the table
    both = jax.tree.map(lambda a, b: np.stack([a, b]), frames, dry)
    img = np.asarray(task.render(both, 64)).astype(np.int32)  # [2 (water, dry), 2 (t), 2 (ep), ...]
    assert img.shape == (2, 2, 2, 64, 64, 3)
    water = np.abs(img[0] - img[1]).max(-1) > 25  # [t, ep, H, W] non-background pixels
    frac = water.mean(axis=(-1, -2))
    assert np.all((frac > WATER_FRACTION[0]) & (frac < WATER_FRACTION[1])), frac
    blue = img[0, ..., 2] > img[0, ..., 0] + 80  # and what differs is the water's blue
    assert np.all((water & blue).sum(axis=(-1, -2)) > 0.8 * water.sum(axis=(-1, -2)))
    red = (img[0, ..., 0] > 150) & (img[0, ..., 1] < 80) & (img[0, ..., 2] < 80)
    assert red[0].mean(axis=(-1, -2)).min() > 0.001  # the target circle, before it is covered
    # the picture follows the water: the expert carried it right, towards the target at +x
    cols = np.arange(64)
    centre = [(water[t, 0] * cols).sum() / water[t, 0].sum() for t in (0, 1)]
    assert centre[1] > centre[0] + 10, centre
