"""Cloth Fold: spec, arguments, PBD physics (finite, calm, no particle lost or merged,
bounded constraint violation), ground truth, expert vs random, images.

The full 40 x 40 cloth plays one expert and one random episode (every test but the
statistics). The 50 + 50 randomised episodes (marked slow) use a 20 x 20 cloth of the
same size: the same code, four times cheaper on a CPU (100 episodes at 40 x 40 take
about 4 minutes on the 2-core CI machine). Full-size figures are in docs/deformable.md.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlvlmf_jax import envs
from rlvlmf_jax.envs import cloth_fold as cf
from rlvlmf_jax.envs import particles as pbd
from rlvlmf_jax.run import config

N_EPISODES = 50
STATS_N = 20
MAX_SPEED = 5.0  # m/s: the picker peaks at ~1.7 m/s; a PBD blow-up is orders above
# Constraint violation |length / rest - 1| on any edge. The expert's flat fold stays
# near rest; a random placement can crumple the cloth: over 100 full-size episodes the
# worst stretch was 0.36 and the worst shear 0.54 (shear is the softer constraint).
EXPERT_STRAIN = (0.1, 0.3)  # (stretch, shear)
ANY_STRAIN = (0.5, 0.8)
# Closest two particles, in spacings: the expert's two layers stay a thickness apart;
# in a crumpled random pile self-collision lets layers touch (0.06 spacing at worst in
# 100 full-size episodes), but no two particles ever coincide.
EXPERT_GAP, ANY_GAP = 0.4, 0.02
# non-background pixel fraction of a 64 px top-down frame (the flat cloth: ~0.26)
FLAT_FRACTION = (0.2, 0.32)
ANY_FRACTION = (0.1, 0.4)


def _episodes(task, keys, expert):
    """One step (= one pick-and-place) per episode, vmapped; expert or uniform random."""

    def episode(key, use_expert):
        k_reset, k_act = jax.random.split(key)
        s0 = task.reset(k_reset)
        rand = jax.random.uniform(k_act, (2,), minval=-1.0, maxval=1.0)
        s1 = task.step(s0, jnp.where(use_expert, cf.expert_policy(task, s0), rand))
        ph = s1.pipeline_state
        return dict(
            x0=s0.pipeline_state.x, x1=ph.x, obs0=s0.obs, obs1=s1.obs,
            progress0=s0.info["progress"], progress=s1.info["progress"],
            success=s1.info["success"], done=s1.done, truncation=s1.info["truncation"],
            peak_speed=ph.peak_speed, end_speed=ph.end_speed,
            strain=pbd.grid_strain(ph.x.reshape(task.n, task.n, 3), task.passes),
            first=task.frame_state(s0), last=task.frame_state(s1),
        )

    return jax.device_get(jax.jit(jax.vmap(episode))(keys, expert))


def _edge_strain(x, n, spacing):
    """numpy: largest |length / rest - 1| per episode of the stretch and shear edges."""
    g = x.reshape(-1, n, n, 3)

    def worst(a, b, rest):
        return np.abs(np.linalg.norm(g[b] - g[a], axis=-1) / rest - 1.0).max(axis=(1, 2))

    stretch = np.maximum(worst(np.s_[:, :, :-1], np.s_[:, :, 1:], spacing),
                         worst(np.s_[:, :-1], np.s_[:, 1:], spacing))
    shear = np.maximum(worst(np.s_[:, :-1, :-1], np.s_[:, 1:, 1:], np.sqrt(2) * spacing),
                       worst(np.s_[:, :-1, 1:], np.s_[:, 1:, :-1], np.sqrt(2) * spacing))
    return stretch, shear


def _min_pair_distance(x):
    """numpy: closest distance between two particles, per episode."""
    out = []
    for xi in x:
        d = np.linalg.norm(xi[:, None] - xi[None], axis=-1)
        np.fill_diagonal(d, np.inf)
        out.append(d.min())
    return np.array(out)


@pytest.fixture(scope="module")
def task():
    return envs.make("cloth-fold")


@pytest.fixture(scope="module")
def full(task):
    """The 40 x 40 cloth: episode 0 expert, episode 1 random."""
    return _episodes(task, jax.random.split(jax.random.PRNGKey(3), 2), jnp.array([True, False]))


@pytest.fixture(scope="module")
def small():
    return envs.make("cloth-fold", n=STATS_N)


@pytest.fixture(scope="module")
def stats(small):
    keys = jax.random.split(jax.random.PRNGKey(5), 2 * N_EPISODES)
    return _episodes(small, keys, jnp.arange(2 * N_EPISODES) < N_EPISODES)


def test_spec(task):
    assert "cloth-fold" in envs.names()
    assert task.n == 40
    assert task.observation_size == 3 + 8 * 8 * 3  # picker + 8 x 8 subsampled particles
    assert task.action_size == 2
    assert task.horizon == 1
    assert task.goal == "to fold the cloth diagonally from top left corner to bottom right corner"



def test_preset_has_the_papers_feedback_schedule():
    """configs/cloth-fold.toml: M / K / N = 50 / 1000 / 500 with the ResNet-18 reward."""
    run = config.resolve("cloth-fold", reward="learned")  # validated, sessions on chunk ends
    assert run.preset == "cloth-fold"
    p = run.pebble
    assert (p.queries_per_session, p.session_every, p.budget) == (50, 1000, 500)
    assert p.network == "resnet18"


@pytest.mark.parametrize("kwargs, word", [
    (dict(n=2), "n must be"), (dict(n=20.0), "n must be"), (dict(size=0.0), "size"),
    (dict(stiffness=(1.0, 0.5)), "stiffness"), (dict(stiffness=(1.0, 2.0, 0.3)), "stiffness"),
    (dict(iterations=0), "iterations"), (dict(friction=-0.1), "friction"),
    (dict(lift=0.0), "lift"), (dict(substeps=0), "substeps"), (dict(dt=0.0), "dt"),
    (dict(partner_refresh=0), "partner_refresh"),
])
def test_bad_arguments_raise_a_one_line_error(kwargs, word):
    with pytest.raises(ValueError, match=f"^cloth-fold: {word}") as err:
        envs.make("cloth-fold", **kwargs)
    assert "\n" not in str(err.value)


def test_unknown_argument_is_named():
    with pytest.raises(TypeError, match="colour"):
        envs.make("cloth-fold", colour="red")


def test_episode_is_finite_and_energy_stays_bounded(task, full):
    for key in ("x1", "obs1", "progress", "peak_speed", "end_speed"):
        assert np.all(np.isfinite(full[key])), key
    # no particle ever moves faster than a few times the picker: no blow-up mid-action
    assert np.all(full["peak_speed"] < MAX_SPEED), full["peak_speed"]
    assert full["peak_speed"][0] > 0.5  # the corner really was carried
    assert full["end_speed"][0] < 0.2, full["end_speed"]  # the expert's cloth settled
    # potential energy bounded: on the table, at most a few layers high, near where it was
    z = full["x1"][..., 2]
    assert z.min() >= task.thickness / 2 - 1e-6 and z.max() < 4 * task.thickness
    assert np.abs(full["x1"][..., :2]).max() < 0.6
    assert np.all(full["done"] == 1) and np.all(full["truncation"] == 1)


def test_no_particle_is_lost_or_merged(task, full):
    assert full["x1"].shape == (2, 40 * 40, 3)
    # every particle still has its own place: none merged into another or sank into
    # the layer below (grid neighbours are a spacing apart, layers a thickness)
    gap = _min_pair_distance(full["x1"]) / task.spacing
    assert gap[0] > EXPERT_GAP and np.all(gap > ANY_GAP), gap
    # the folded half lies on top of the half it was folded onto, every particle of it
    x = full["x1"][0]
    dz = x[task._half, 2] - x[task._mirror, 2]
    assert dz.min() > 0.3 * task.thickness, dz.min() / task.thickness


def test_constraint_violation_stays_bounded(task, full):
    stretch, shear = _edge_strain(full["x1"], 40, task.spacing)
    np.testing.assert_allclose(full["strain"], stretch, rtol=1e-4, atol=1e-5)  # vs numpy
    assert stretch[0] < EXPERT_STRAIN[0] and shear[0] < EXPERT_STRAIN[1], (stretch, shear)
    assert np.all(stretch < ANY_STRAIN[0]) and np.all(shear < ANY_STRAIN[1]), (stretch, shear)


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
        got = float(task._progress(task.frame_data(cf.ClothFrame(jnp.asarray(x), jnp.zeros(3)))))
        np.testing.assert_allclose(got, ref(x) if want is None else want, atol=1e-4)


def test_full_size_expert_folds_and_random_does_not(full):
    assert np.all(np.abs(full["progress0"]) < 1e-4)  # starts flat
    assert full["success"][0] == 1 and full["progress"][0] > 0.93
    assert full["success"][1] == 0 and full["progress"][1] < 0.5


@pytest.mark.slow
def test_expert_succeeds_and_random_fails_over_50_episodes(small, stats):
    expert = stats["success"][:N_EPISODES].mean()
    rand = stats["success"][N_EPISODES:].mean()
    assert expert >= 0.9, expert
    assert rand <= 0.1, rand
    assert np.all(np.abs(stats["progress0"]) < 1e-4)  # every episode starts flat
    # and every one of the 100 stays physical
    assert np.all(np.isfinite(stats["x1"])) and np.all(stats["peak_speed"] < MAX_SPEED)
    stretch, shear = _edge_strain(stats["x1"], STATS_N, small.spacing)
    assert np.all(stretch[:N_EPISODES] < EXPERT_STRAIN[0]), stretch[:N_EPISODES].max()
    assert np.all(shear[:N_EPISODES] < EXPERT_STRAIN[1]), shear[:N_EPISODES].max()
    assert np.all(stretch < ANY_STRAIN[0]) and np.all(shear < ANY_STRAIN[1])
    gap = _min_pair_distance(stats["x1"]) / small.spacing
    assert np.all(gap[:N_EPISODES] > EXPERT_GAP) and np.all(gap > ANY_GAP), gap.min()


def _hidden(frame):
    """The same frame with the cloth moved under the table: the background alone."""
    return frame.replace(x=jnp.asarray(frame.x).at[..., 2].set(-1.0))


def test_images_show_the_cloth_and_the_fold(task, full):
    frames = jax.tree.map(lambda a, b: np.stack([a, b]), full["first"], full["last"])
    both = jax.tree.map(lambda a, b: jnp.stack([a, b]), frames, _hidden(frames))
    img = np.asarray(task.render(both, 64)).astype(np.int32)  # [2 (cloth, bg), 2 (t), 2 (ep), ...]
    assert img.shape == (2, 2, 2, 64, 64, 3)
    shown, background = img[0], img[1]
    assert np.all(background == background[0, 0])  # the scene alone is the same everywhere
    cloth = np.abs(shown - background).max(-1) > 25  # [t, ep, H, W] non-background pixels
    frac = cloth.mean(axis=(-1, -2))
    assert np.all((frac > ANY_FRACTION[0]) & (frac < ANY_FRACTION[1])), frac
    assert np.all((frac[0] > FLAT_FRACTION[0]) & (frac[0] < FLAT_FRACTION[1])), frac[0]
    # the picture changes as the cloth moves: folded in half, the expert's cloth covers
    # about half the area it did flat, and the random placement changed it too
    ratio = frac[1, 0] / frac[0, 0]
    assert 0.35 < ratio < 0.7, ratio
    changed = (np.abs(shown[1] - shown[0]).max(-1) > 25).mean(axis=(-1, -2))
    assert np.all(changed > 0.03), changed
    # and the folded half shows its underside (red) where the cloth was yellow
    red = cloth[1, 0] & (shown[1, 0, ..., 1] < shown[1, 0, ..., 0] * 0.6)
    assert red.mean() > 0.5 * frac[1, 0], red.mean()


def test_partners_kept_for_two_substeps_still_fold_the_cloth(small):
    """``partner_refresh=2`` (the partner search is most of a GPU step) changes the
    physics but not the fold: same success, layers still a thickness apart."""
    keys = jax.random.split(jax.random.PRNGKey(7), 4)
    every = _episodes(small, keys, jnp.ones(4, bool))
    task = envs.make("cloth-fold", n=STATS_N, partner_refresh=2)
    kept = _episodes(task, keys, jnp.ones(4, bool))
    assert not np.array_equal(kept["x1"], every["x1"])  # the partner lists really are reused
    assert np.all(kept["success"] == 1) and np.all(every["success"] == 1)
    np.testing.assert_allclose(kept["progress"], every["progress"], atol=0.01)
    for x in kept["x1"]:
        assert (x[task._half, 2] - x[task._mirror, 2]).min() > 0.3 * task.thickness
    assert np.all(_min_pair_distance(kept["x1"]) / task.spacing > EXPERT_GAP)
