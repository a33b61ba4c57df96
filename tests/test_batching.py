"""Loops under the vmap over seeds batch their body once, and one seed is not
vmapped at all (rlvlmf_jax._batching).

The checks count JAX's own ``batch_jaxpr`` calls: the same jaxpr batched twice at the
same axis size is the fixpoint pass that a carry entering unbatched forces. That hook
is JAX-internal; if a JAX release moves it, these tests skip rather than pass blind.
"""

import collections

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlvlmf_jax import envs
from rlvlmf_jax._batching import batched_like, vmap_seeds
from rlvlmf_jax.reward import RewardCNN, create_reward_state, make_preference_dataset, trainer
from rlvlmf_jax.sac import learner, rollout


@pytest.fixture
def passes(monkeypatch):
    """Counter of (jaxpr, axis size) -> times vmap batched it, while the test runs."""
    batching = pytest.importorskip("jax._src.interpreters.batching")
    original = getattr(batching, "batch_jaxpr", None)
    if original is None:
        pytest.skip("this JAX has no batching.batch_jaxpr to count")
    counts = collections.Counter()
    seen = []  # keeps every counted jaxpr alive, so that no id is reused by a new one

    def counted(closed_jaxpr, axis_data, in_batched, instantiate):
        seen.append(closed_jaxpr.jaxpr)
        counts[(id(closed_jaxpr.jaxpr), axis_data.size)] += 1
        return original(closed_jaxpr, axis_data, in_batched, instantiate)

    monkeypatch.setattr(batching, "batch_jaxpr", counted)
    return counts


def _repeated(counts) -> dict:
    return {k: n for k, n in counts.items() if n > 1}


def _counter_scan(tie: bool):
    """A scan whose zero counter carry becomes batched in the body."""
    def one_seed(x):
        init = (jnp.zeros(()), jnp.zeros((0, 2)))
        init = batched_like(init, x) if tie else init
        body = lambda c, _: ((c[0] + x, c[1] * x), None)  # noqa: E731
        return jax.lax.scan(body, init, None, length=3)[0]
    return jax.vmap(one_seed)


def test_an_untied_carry_is_batched_twice_and_a_tied_one_once(passes):
    jax.make_jaxpr(_counter_scan(tie=False))(jnp.arange(4.0))
    assert _repeated(passes), "the hook saw no second pass: it counts nothing"
    passes.clear()
    jax.make_jaxpr(_counter_scan(tie=True))(jnp.arange(4.0))
    assert not _repeated(passes), _repeated(passes)


def test_batched_like_keeps_every_value_bit_for_bit():
    tree = {"f": jnp.array([-0.0, np.nan, np.inf, 1.5]), "i": jnp.arange(3, dtype=jnp.int32),
            "b": jnp.array([True, False]), "empty": jnp.zeros((0, 3)), "scalar": jnp.float32(2.0)}
    out = batched_like(tree, jax.random.PRNGKey(0))
    for k in tree:
        a, b = np.asarray(tree[k]), np.asarray(out[k])
        assert a.dtype == b.dtype and a.shape == b.shape, k
        assert a.tobytes() == b.tobytes(), k
    under_vmap = jax.vmap(lambda key: batched_like(tree, key))(jax.random.split(
        jax.random.PRNGKey(1), 2))
    np.testing.assert_array_equal(under_vmap["f"][1].view(np.uint32),
                                  tree["f"].view(np.uint32))
    assert under_vmap["empty"].shape == (2, 0, 3)


def test_evaluation_under_the_seed_vmap_batches_each_program_once(passes):
    task = envs.make("cartpole")
    config = learner.SACConfig(actor_hidden=(8,), critic_hidden=(8,))
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    sac = jax.vmap(lambda k: learner.init(k, task.observation_size, task.action_size,
                                          config))(keys)
    jax.make_jaxpr(jax.vmap(lambda s, k: rollout.evaluate(task, s, k, 2)))(sac, keys)
    assert passes and not _repeated(passes), _repeated(passes)


def test_reward_fit_under_the_seed_vmap_batches_each_program_once(passes):
    rng = np.random.default_rng(0)
    images = lambda: rng.integers(0, 256, (6, 1, 48, 48, 3), np.uint8)  # noqa: E731
    data = make_preference_dataset(images(), images(), rng.integers(0, 2, 6).astype(np.float32))
    state = create_reward_state(jax.random.key(0), (48, 48, 3), n_members=2,
                                network=RewardCNN(channels=(2, 2, 2, 2), conv_impl="xla"))
    stack = lambda x: jnp.stack([x, x])  # noqa: E731
    states, datasets = jax.tree.map(stack, state), jax.tree.map(stack, data)
    fit = lambda s, d, k: trainer.fit_loop(s, d, k, jnp.int32(2), jnp.float32(0.97), 4)  # noqa: E731
    jax.make_jaxpr(jax.vmap(fit))(states, datasets, jax.random.split(jax.random.key(1), 2))
    assert passes and not _repeated(passes), _repeated(passes)


def _seed_program(params, x, scale):
    """A matmul, a gather and a scalar: what the SAC update does per seed."""
    rows = jnp.argsort(x[:, 0])[:2]
    return {"y": jnp.tanh(x[rows] @ params) * scale, "n": jnp.sum(x > 0)}


@pytest.mark.parametrize("seeds", [1, 3])
def test_vmap_seeds_equals_jax_vmap(seeds):
    rng = np.random.default_rng(seeds)
    params = jnp.asarray(rng.normal(size=(seeds, 3, 4)), jnp.float32)
    x = jnp.asarray(rng.normal(size=(seeds, 5, 3)), jnp.float32)
    ours = vmap_seeds(_seed_program, in_axes=(0, 0, None))(params, x, 2.0)
    ref = jax.vmap(_seed_program, in_axes=(0, 0, None))(params, x, 2.0)
    assert jax.tree.map(lambda a: (a.shape, a.dtype), ours) == \
        jax.tree.map(lambda a: (a.shape, a.dtype), ref)
    np.testing.assert_allclose(ours["y"], ref["y"], rtol=1e-6)
    np.testing.assert_array_equal(ours["n"], ref["n"])


def test_one_seed_compiles_without_batch_dimensions():
    params, x = jnp.ones((1, 3, 4)), jnp.ones((1, 5, 3))
    text = jax.jit(vmap_seeds(_seed_program, in_axes=(0, 0, None))).lower(
        params, x, 2.0).as_text()
    vmapped = jax.jit(jax.vmap(_seed_program, in_axes=(0, 0, None))).lower(
        params, x, 2.0).as_text()
    assert "batching_dims" in vmapped  # the check can see a batched matmul or gather
    assert "batching_dims" not in text
