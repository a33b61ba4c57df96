"""The on-device ring buffer: writes, wrap-around, sampling, relabelling."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rlvlmf_jax.sac import replay
from rlvlmf_jax.sac.replay import Transition


def _transitions(start: int, n: int) -> Transition:
    """n transitions whose every field encodes its global index start..start+n-1."""
    i = jnp.arange(start, start + n, dtype=jnp.float32)
    return Transition(
        obs=jnp.stack([i, -i], -1),
        action=i[:, None],
        reward=jnp.zeros(n),
        gt_reward=i,
        success=(i % 2 == 0).astype(jnp.float32),
        next_obs=jnp.stack([i + 0.5, -i], -1),
        terminated=jnp.zeros(n),
        truncated=jnp.ones(n),
        next_frame={"qpos": jnp.stack([i, i], -1), "empty": jnp.zeros((n, 0, 3))},
    )


def _example() -> Transition:
    return jax.tree.map(lambda x: x[0], _transitions(0, 1))


def test_add_wraps_around_like_a_numpy_ring():
    cap = 5
    buf = replay.init(_example(), cap)
    add = jax.jit(replay.add)
    ring = np.full(cap, np.nan)
    pos, written = 0, 0
    for start, n in [(0, 3), (3, 3), (6, 3), (9, 4)]:
        buf = add(buf, _transitions(start, n))
        for k in range(n):  # reference ring
            ring[(pos + k) % cap] = start + k
        pos, written = (pos + n) % cap, written + n
        assert int(buf.insert_pos) == pos
        assert int(buf.size) == min(written, cap)
        np.testing.assert_array_equal(np.asarray(buf.data.gt_reward)[: min(written, cap)],
                                      ring[: min(written, cap)])
    # Every field moved together, the nested frame pytree too.
    np.testing.assert_array_equal(np.asarray(buf.data.obs[:, 0]), ring)
    np.testing.assert_array_equal(np.asarray(buf.data.next_frame["qpos"][:, 1]), ring)
    assert sorted(ring.tolist()) == [8.0, 9.0, 10.0, 11.0, 12.0]  # only the newest 5


def test_sample_reads_only_valid_slots():
    buf = replay.init(_example(), 100)
    buf = replay.add(buf, _transitions(0, 7))
    batch = jax.jit(replay.sample, static_argnums=2)(buf, jax.random.PRNGKey(0), 1000)
    values = np.asarray(batch.gt_reward)
    assert set(values.tolist()) == set(range(7))  # all 7, nothing from empty slots
    np.testing.assert_array_equal(np.asarray(batch.obs[:, 0]), values)  # rows intact


def test_relabel_rewrites_every_slot_after_wrap_around():
    buf = replay.init(_example(), 6)
    for start in (0, 4, 8):  # 12 writes into 6 slots
        buf = replay.add(buf, _transitions(start, 4))
    fn = lambda params, t: params["scale"] * t.obs[..., 0] + t.success
    out = jax.jit(replay.relabel, static_argnums=(1, 3))(buf, fn, {"scale": 2.0}, 4)
    expected = 2.0 * np.asarray(buf.data.obs[:, 0]) + np.asarray(buf.data.success)
    np.testing.assert_allclose(np.asarray(out.data.reward), expected)
    np.testing.assert_array_equal(np.asarray(out.data.gt_reward), np.asarray(buf.data.gt_reward))


def test_relabel_skips_the_blocks_past_the_filled_rows_even_under_vmap():
    """Blocks starting at or past ``filled`` keep their rewards and never reach the
    reward function (counted by a host callback), for one seed or vmapped seeds with
    one unbatched bound; the rows before the bound are relabelled exactly."""
    calls = []

    def fn(params, t):
        jax.debug.callback(lambda n: calls.append(int(n)), t.obs.shape[0])
        return params["scale"] * t.obs[..., 0]

    buf = replay.add(replay.init(_example(), 10), _transitions(0, 5))  # rows 0-4 of 10
    buf = buf.replace(data=buf.data._replace(reward=jnp.full((10,), -7.0)))
    relabel = jax.jit(replay.relabel, static_argnums=(1, 3))
    out = jax.block_until_ready(relabel(buf, fn, {"scale": 2.0}, 4, buf.size))
    assert calls == [4, 4]  # blocks at rows 0 and 4; the one at row 8 skipped
    reward = np.asarray(out.data.reward)
    np.testing.assert_allclose(reward[:8], 2.0 * np.asarray(buf.data.obs[:8, 0]))
    np.testing.assert_array_equal(reward[8:], [-7.0, -7.0])

    calls.clear()
    seeds = jax.tree.map(lambda x: jnp.stack([x, x]), buf)
    vmapped = jax.jit(jax.vmap(lambda b, n: replay.relabel(b, fn, {"scale": 2.0}, 4, n),
                               in_axes=(0, None)))
    out = jax.block_until_ready(vmapped(seeds, jnp.max(seeds.size)))
    assert len(calls) == 2  # still two blocks: the skip stayed a branch, not a select
    np.testing.assert_array_equal(np.asarray(out.data.reward), np.stack([reward, reward]))


def test_to_batch_drops_truncation():
    t = _transitions(0, 3)._replace(terminated=jnp.array([0.0, 1.0, 0.0]))
    b = replay.to_batch(t)
    np.testing.assert_array_equal(np.asarray(b.terminated), [0.0, 1.0, 0.0])
    assert not hasattr(b, "truncated")
