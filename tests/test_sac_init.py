"""Orthogonal initialisation without LAPACK: the same matrices as numpy's QR, and no QR
left in the (vmapped) learner init, whose batched LAPACK QR could hang XLA's CPU pool."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from rlvlmf_jax.sac import SACConfig, learner
from rlvlmf_jax.sac.networks import orthogonal_init


@pytest.mark.parametrize("shape", [(5, 32), (32, 32), (32, 3), (256, 256)])
def test_orthogonal_init_is_numpys_sign_fixed_qr_of_the_same_draw(shape):
    key = jax.random.key(7)
    rows, cols = shape
    z = np.asarray(jax.random.normal(key, (max(rows, cols), min(rows, cols))), np.float64)
    q, r = np.linalg.qr(z)
    q = q * np.sign(np.diag(r))  # the unique QR with a positive-diagonal R
    expected = q.T if rows < cols else q
    got = np.asarray(orthogonal_init(key, shape), np.float64)
    np.testing.assert_allclose(got, expected, atol=2e-5)
    small = min(rows, cols)
    gram = got.T @ got if rows >= cols else got @ got.T
    np.testing.assert_allclose(gram, np.eye(small), atol=1e-5)


def _primitives(jaxpr) -> set[str]:
    names = set()
    for eqn in jaxpr.eqns:
        names.add(eqn.primitive.name)
        for param in eqn.params.values():
            inner = getattr(param, "jaxpr", param)
            if hasattr(inner, "eqns"):
                names |= _primitives(inner)
    return names


def test_vmapped_learner_init_has_no_qr():
    config = SACConfig(actor_hidden=(16, 16), critic_hidden=(16, 16))
    init = jax.vmap(lambda k: learner.init(k, 4, 2, config))
    jaxpr = jax.make_jaxpr(init)(jax.random.split(jax.random.PRNGKey(0), 3)).jaxpr
    names = _primitives(jaxpr)
    assert {"scan", "while"} & names  # the search reaches the Gram-Schmidt loop ...
    assert not names & {"qr", "householder_product", "geqrf", "geqp3"}, names


def test_the_gram_schmidt_loop_transposes_nothing():
    """The projection reads ``v @ done``: unbatched, XLA's CPU backend ran the same
    product written ``done.T @ v`` 15x slower (a 1024 x 1024 kernel 9.4 s against 0.4
    s on a 2-core machine), so a transpose inside the loop is a regression."""
    from rlvlmf_jax.sac.networks import orthonormal_columns

    jaxpr = jax.make_jaxpr(orthonormal_columns)(np.zeros((8, 8), np.float32)).jaxpr
    names = _primitives(jaxpr)
    assert {"scan", "while"} & names and "dot_general" in names  # the loop is searched
    assert "transpose" not in names, names
