"""Bradley-Terry (paper Eq. 1-2) and score-regression losses against numpy references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlvlmf_jax.reward import (EQUAL, NO_PREFERENCE, RewardCNN, bradley_terry_loss,
                               score_regression_loss)


def np_bt_loss(r0, r1, label, mask):
    """Hand-written Eq. 1-2 in float64: soft-target cross-entropy, -1 / masked rows dropped."""
    r0, r1 = np.asarray(r0, np.float64), np.asarray(r1, np.float64)
    label = np.asarray(label, np.float64)
    keep = np.asarray(mask, bool) & (label >= 0)
    if not keep.any():
        return 0.0
    s0, s1 = r0.sum(axis=1), r1.sum(axis=1)  # segment returns
    p1 = np.exp(s1) / (np.exp(s0) + np.exp(s1))  # Eq. 1
    per_pair = -((1 - label) * np.log(1 - p1) + label * np.log(p1))  # Eq. 2
    return float(per_pair[keep].mean())


def np_bt_grad(r0, r1, label, mask):
    """Analytic gradient: dL/dr1_t = (P1 - t) / n, dL/dr0_t = -(P1 - t) / n per kept pair."""
    r0, r1 = np.asarray(r0, np.float64), np.asarray(r1, np.float64)
    label = np.asarray(label, np.float64)
    keep = (np.asarray(mask, bool) & (label >= 0)).astype(np.float64)
    p1 = 1.0 / (1.0 + np.exp(r0.sum(1) - r1.sum(1)))
    g = keep * (p1 - np.where(keep > 0, label, 0.0)) / max(keep.sum(), 1.0)
    h = r0.shape[1]
    return -np.repeat(g[:, None], h, 1), np.repeat(g[:, None], h, 1)


@pytest.fixture
def segments():
    rng = np.random.default_rng(0)
    b, h = 12, 4  # H > 1 frames per segment
    r0 = rng.uniform(-1, 1, (b, h)).astype(np.float32)
    r1 = rng.uniform(-1, 1, (b, h)).astype(np.float32)
    label = np.array([0, 1, 1, 0, EQUAL, NO_PREFERENCE, 1, 0, NO_PREFERENCE, EQUAL, 1, 0],
                     np.float32)
    mask = np.ones(b, bool)
    mask[-2:] = False  # two padding rows
    return r0, r1, label, mask


def test_bt_loss_matches_numpy(segments):
    r0, r1, label, mask = segments
    loss, aux = bradley_terry_loss(jnp.asarray(r0), jnp.asarray(r1), jnp.asarray(label),
                                   jnp.asarray(mask))
    np.testing.assert_allclose(float(loss), np_bt_loss(r0, r1, label, mask), rtol=1e-5)
    keep = mask & (label >= 0)
    assert float(aux.n_labels) == keep.sum()
    hard = keep & ((label == 0) | (label == 1))
    right = ((r1.sum(1) > r0.sum(1)) == (label == 1))[hard]
    np.testing.assert_allclose(float(aux.accuracy), right.mean(), rtol=1e-6)
    assert float(aux.n_hard) == hard.sum()


def test_bt_gradient_matches_analytic_and_finite_differences(segments):
    r0, r1, label, mask = segments
    grad_fn = jax.jit(jax.grad(lambda a, b: bradley_terry_loss(a, b, label, mask)[0],
                               argnums=(0, 1)))
    g0, g1 = grad_fn(jnp.asarray(r0), jnp.asarray(r1))
    a0, a1 = np_bt_grad(r0, r1, label, mask)
    np.testing.assert_allclose(np.asarray(g0), a0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(g1), a1, atol=1e-6)
    # central differences of the float64 numpy loss on a few entries
    eps = 1e-5
    for i, t in [(0, 0), (1, 3), (4, 2), (6, 1)]:
        d = np.zeros_like(r1, np.float64)
        d[i, t] = eps
        fd = (np_bt_loss(r0, r1 + d, label, mask) - np_bt_loss(r0, r1 - d, label, mask)) / (2 * eps)
        np.testing.assert_allclose(float(g1[i, t]), fd, atol=1e-5)


def test_single_frame_segments_accept_flat_rewards(segments):
    r0, r1, label, mask = segments
    flat = bradley_terry_loss(r0[:, 0], r1[:, 0], label, mask)[0]
    col = bradley_terry_loss(r0[:, :1], r1[:, :1], label, mask)[0]
    np.testing.assert_allclose(float(flat), float(col), rtol=1e-6)
    np.testing.assert_allclose(float(flat), np_bt_loss(r0[:, :1], r1[:, :1], label, mask),
                               rtol=1e-5)


def test_integer_labels_work():
    r0, r1 = jnp.array([[0.3], [0.1]]), jnp.array([[-0.2], [0.5]])
    li = jnp.array([0, 1], jnp.int32)
    lf = jnp.array([0.0, 1.0])
    m = jnp.ones(2, bool)
    loss = jax.jit(lambda label: bradley_terry_loss(r0, r1, label, m)[0])
    assert float(loss(li)) == float(loss(lf))


def _tiny_net_value_and_grad(images):
    net = RewardCNN(channels=(4, 4, 4, 4), conv_impl="xla")  # cheapest to compile
    params = jax.jit(net.init)(jax.random.key(0), images[:1])["params"]

    def loss(p, f0, f1, label, mask):
        return bradley_terry_loss(net.apply({"params": p}, f0), net.apply({"params": p}, f1),
                                  label, mask)[0]
    return params, jax.jit(jax.value_and_grad(loss)), lambda p, f: net.apply({"params": p}, f)


def test_no_preference_labels_carry_no_gradient():
    rng = np.random.default_rng(1)
    f0 = jnp.asarray(rng.integers(0, 256, (6, 1, 48, 48, 3), np.uint8))
    f1 = jnp.asarray(rng.integers(0, 256, (6, 1, 48, 48, 3), np.uint8))
    params, value_and_grad, net_apply = _tiny_net_value_and_grad(f0[:, 0])
    # only -1 labels (and a padded row): the gradient is exactly zero, loss 0
    label = jnp.full((6,), NO_PREFERENCE)
    mask = jnp.ones(6, bool).at[0].set(False)
    value, g = value_and_grad(params, f0, f1, label, mask)
    assert all(np.all(np.asarray(x) == 0.0) for x in jax.tree_util.tree_leaves(g))
    assert float(value) == 0.0
    # mixed batch == the usable subset alone (rows 0, 2, 3; the others absent, here as
    # masked rows holding other images), for loss and gradient
    label = jnp.array([1.0, NO_PREFERENCE, 0.0, EQUAL, NO_PREFERENCE, 1.0])
    mask = jnp.array([True, True, True, True, True, False])  # last row is padding
    v_mixed, g_mixed = value_and_grad(params, f0, f1, label, mask)
    absent = np.array([1, 4, 5])
    subset = (f0.at[absent].set(f1[absent]), f1.at[absent].set(f0[absent]),
              label.at[absent].set(0.0), jnp.ones(6, bool).at[absent].set(False))
    v_sub, g_sub = value_and_grad(params, *subset)
    np.testing.assert_allclose(float(v_mixed), float(v_sub), rtol=1e-6)
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-7),
                           g_mixed, g_sub)
    # ... and the subset's loss is the mean over its 3 pairs (numpy reference)
    r = jax.jit(lambda p, f: net_apply(p, f))(params, jnp.concatenate([f0, f1]))
    keep = np.array([0, 2, 3])
    want = np_bt_loss(np.asarray(r[:6])[keep], np.asarray(r[6:])[keep], np.asarray(label)[keep],
                      np.ones(3, bool))
    np.testing.assert_allclose(float(v_mixed), want, rtol=1e-5)


def test_equal_label_is_minimised_at_one_half():
    # d loss / d (R1 - R0) = P1 - 0.5: zero exactly when the two returns are equal
    diffs = jnp.linspace(-2.0, 2.0, 9)
    r0 = jnp.zeros((9, 1))
    r1 = diffs[:, None]
    label, mask = jnp.full((9,), EQUAL), jnp.ones(9, bool)
    per_pair = jax.vmap(lambda a, b: bradley_terry_loss(a[None], b[None], label[:1], mask[:1])[0])
    values = np.asarray(jax.jit(per_pair)(r0, r1))
    assert np.argmin(values) == 4 and np.allclose(values[4], np.log(2.0), rtol=1e-6)
    g = jax.jit(jax.grad(lambda b: bradley_terry_loss(r0, b, label, mask)[0]))(r1)
    p1 = 1.0 / (1.0 + np.exp(-np.asarray(diffs)))
    np.testing.assert_allclose(np.asarray(g)[:, 0], (p1 - 0.5) / 9, atol=1e-7)


def test_score_regression_loss_matches_numpy():
    rng = np.random.default_rng(2)
    r = rng.uniform(-1, 1, 10).astype(np.float32)
    score = rng.uniform(0, 1, 10).astype(np.float32)
    mask = np.arange(10) < 7
    want = np.mean(((r[:7] + 1) / 2 - score[:7]) ** 2)
    np.testing.assert_allclose(float(score_regression_loss(r, score, mask)), want, rtol=1e-5)
    assert float(score_regression_loss(r, score, np.zeros(10, bool))) == 0.0
