"""rlvlmf_jax._topk: lax.top_k's numbers, and no cross-device traffic under sharded seeds."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlvlmf_jax._topk import top_k, top_k_indices


@pytest.mark.parametrize("shape, k", [((7,), 1), ((3, 50), 6), ((2, 4, 162), 8), ((5, 9), 9)])
def test_partition_friendly_top_k_equals_lax_top_k_with_ties_and_minus_inf(shape, k):
    rng = np.random.default_rng(k)
    x = rng.integers(0, 5, shape).astype(np.float32)  # many ties
    x[rng.random(shape) < 0.3] = -np.inf
    values, indices = jax.jit(lambda v: top_k(v, k, passes=True))(x)
    want_values, want_indices = jax.lax.top_k(x, k)
    np.testing.assert_array_equal(values, want_values)
    finite = np.isfinite(np.asarray(want_values))
    np.testing.assert_array_equal(np.asarray(indices)[finite], np.asarray(want_indices)[finite])
    assert indices.dtype == jnp.int32
    tied = np.where(np.isinf(x), -1.0, x)  # ties, all finite: every index is defined
    np.testing.assert_array_equal(top_k_indices(tied, k, sort=True), jax.lax.top_k(tied, k)[1])


def test_one_device_uses_lax_top_k():
    x = jnp.arange(10.0)
    text = jax.jit(lambda v: top_k(v, 3)).lower(x).as_text()
    assert "top_k" in text  # one device: lax.top_k (chlo.top_k)
    text = jax.jit(lambda v: top_k(v, 3, passes=True)).lower(x).as_text()
    assert "top_k" not in text
    np.testing.assert_array_equal(top_k_indices(x, 3), [9, 8, 7])


def test_k_out_of_range_is_an_error():
    with pytest.raises(ValueError, match="k must be in"):
        top_k(jnp.zeros(4), 5)
    with pytest.raises(ValueError, match="k must be in"):
        top_k_indices(jnp.zeros(4), 0)


_CHILD = """
import json, re
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from rlvlmf_jax.envs import particles
from rlvlmf_jax.pebble import intrinsic, queries

mesh = Mesh(np.array(jax.devices()), ("seed",))
split = lambda x: jax.device_put(x, NamedSharding(mesh, P("seed")))
key = jax.random.key(0)
programs = {
    "knn_distance": (lambda s, r: intrinsic.knn_distance(s, r, 100, 5),
                     (jax.random.normal(key, (2, 16, 4)), jax.random.normal(key, (2, 128, 4)))),
    "select_pairs": (lambda k: queries.select_pairs(
                         k, "disagreement", 8, 50, 200, 256, 200,
                         lambda a, b: jnp.sin(a * 1.0 + b), pool_multiplier=10),
                     (jax.random.split(key, 2),)),
    "prune_candidates": (lambda x, c: particles.prune_candidates(
                             x, c, lambda i, j: i == j, 0.5, 8),
                         (jax.random.uniform(key, (2, 64, 3)),
                          jax.random.randint(key, (2, 64, 30), -1, 64))),
}
out = {}
for name, (fn, args) in programs.items():
    text = jax.jit(jax.vmap(fn)).lower(*map(split, args)).compile().as_text()
    out[name] = len(re.findall(r"all-gather|all-to-all|collective-permute", text))
print("RESULT " + json.dumps(out))
"""


def test_sharded_seeds_exchange_nothing(tmp_path, plumbing_child):
    """PEBBLE's k-NN reward, query selection and the cloth's collision partners, vmapped
    over seeds sharded across 2 CPU devices, compile to programs with no all-gather or
    other cross-device copy (with lax.top_k all three gathered every seed's rows)."""
    proc = plumbing_child(["-c", _CHILD], cwd=tmp_path,
                          xla_flags="--xla_force_host_platform_device_count=2")
    line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT "))
    assert json.loads(line[len("RESULT "):]) == {
        "knn_distance": 0, "select_pairs": 0, "prune_candidates": 0}
