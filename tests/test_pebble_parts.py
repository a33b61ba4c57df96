"""The preference loop's parts, each against numpy or a hand count."""

import threading
import time

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlvlmf_jax.oracle.base import BaseOracle, LabelBatch, PairBatch, Reason
from rlvlmf_jax.oracle.teachers import GTPreference, NoiseModel
from rlvlmf_jax.pebble import intrinsic, preferences, queries
from rlvlmf_jax.pebble.labelling import LabelPipeline


def _pairs(labels, mask, offset=0.0):
    m = len(labels)
    frames = {"qpos": jnp.arange(m, dtype=jnp.float32)[:, None] + offset}
    return preferences.LabelledPairs(frames, frames, jnp.asarray(labels, jnp.float32),
                                     jnp.zeros(m), jnp.ones(m), jnp.asarray(mask))


def test_preference_buffer_appends_masked_rows_in_order_and_counts_overflow():
    buffer = preferences.create({"qpos": jnp.zeros(1)}, capacity=4)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def add(buffer, pairs):
        return preferences.add(buffer, pairs)

    chex.clear_trace_counter()
    buffer = add(buffer, _pairs([0, 1, 1], [True, False, True]))
    buffer = add(buffer, _pairs([1, 0, 0], [True, True, True], offset=10))
    assert int(buffer.count) == 4 and int(buffer.dropped) == 1
    np.testing.assert_array_equal(buffer.frames_0["qpos"][:, 0], [0, 2, 10, 11])
    np.testing.assert_array_equal(buffer.label, [0, 1, 1, 0])
    metrics = preferences.label_accuracy(buffer)
    assert float(metrics["labels/accuracy"]) == pytest.approx(2 / 4)  # progress_1 > progress_0


def test_running_mean_std_matches_numpy():
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, size=n) for n in (7, 100, 1, 33)]
    stats = intrinsic.RunningMeanStd.create()
    for b in batches:
        stats = stats.update(jnp.asarray(b))
    everything = np.concatenate(batches)
    assert float(stats.mean) == pytest.approx(everything.mean(), rel=1e-4)
    assert float(stats.var) == pytest.approx(everything.var(), rel=1e-3)


def test_knn_distance_matches_brute_force():
    rng = np.random.default_rng(1)
    reference = rng.normal(size=(50, 3)).astype(np.float32)
    count = 40
    states = reference[:8]  # queries are in the buffer, as in PEBBLE
    got = intrinsic.knn_distance(jnp.asarray(states), jnp.asarray(reference), jnp.int32(count), k=5)
    d = np.linalg.norm(states[:, None] - reference[None, :count], axis=-1)
    expected = np.sort(d, axis=1)[:, 5]  # index 0 is the state itself
    np.testing.assert_allclose(got, expected, rtol=1e-3, atol=1e-4)
    few = intrinsic.knn_distance(jnp.asarray(states), jnp.asarray(reference), jnp.int32(3), k=5)
    assert np.all(np.asarray(few) == 0.0)  # not enough neighbours yet: no bonus, no inf


def test_state_entropy_reward_is_normalised_by_running_std():
    x = jnp.asarray(np.random.default_rng(2).normal(size=(64, 2)), jnp.float32)
    r, stats = intrinsic.state_entropy_reward(intrinsic.RunningMeanStd.create(), x, x, jnp.int32(64))
    d = intrinsic.knn_distance(x, x, jnp.int32(64))
    np.testing.assert_allclose(r, d / np.sqrt(stats.var), rtol=1e-5)


def test_recent_rows_stay_in_the_window_across_wrap_around():
    capacity, window = 10, 4
    rows = queries.recent_rows(jax.random.key(0), 1000, jnp.int32(2), jnp.int32(10), capacity, window)
    assert set(np.asarray(rows).tolist()) == {8, 9, 0, 1}  # the 4 rows written last
    early = queries.recent_rows(jax.random.key(0), 1000, jnp.int32(3), jnp.int32(3), capacity, window)
    assert set(np.asarray(early).tolist()) == {0, 1, 2}  # only filled rows


def test_pairs_are_distinct_and_informative_ones_are_chosen():
    i0, i1 = queries.distinct_pairs(jax.random.key(1), 500, jnp.int32(5), jnp.int32(10), 10, 6)
    assert np.all(np.asarray(i0) != np.asarray(i1))
    score = lambda a, b: (a * 10 + b).astype(jnp.float32)  # noqa: E731
    s0, s1 = queries.select_pairs(jax.random.key(2), "disagreement", 3, jnp.int32(5), jnp.int32(10),
                                  10, 6, score=score, pool_multiplier=20)
    p0, p1 = queries.distinct_pairs(jax.random.key(2), 60, jnp.int32(5), jnp.int32(10), 10, 6)
    best = np.sort(np.asarray(score(p0, p1)))[-3:]
    np.testing.assert_array_equal(np.sort(np.asarray(score(s0, s1))), best)
    with pytest.raises(ValueError, match="unknown query method"):
        queries.select_pairs(jax.random.key(0), "greedy", 3, 0, 1, 10, 6)


def _session(pipeline, seeds=2, m=10, size=4):
    frames = {"qpos": jnp.zeros((seeds, m, 1))}
    images = jnp.zeros((seeds, m, size, size, 3), jnp.uint8)
    pa = jnp.tile(jnp.linspace(0, 1, m), (seeds, 1))
    return pipeline.send(frames, frames, images, images, pa, 1.0 - pa)


def test_label_budget_is_spent_exactly():
    pipeline = LabelPipeline(GTPreference(), budget=25, queries_per_session=10, synchronous=True)
    sent = [_session(pipeline) for _ in range(4)]
    assert sent == [10, 10, 5, 0] and pipeline.remaining == 0
    batches = pipeline.collect()
    assert len(batches) == 3
    assert sum(int(np.asarray(b.mask).sum()) for b in batches) == 25 * 2  # 2 seeds
    last = batches[-1]
    assert np.asarray(last.mask)[:, :5].all() and not np.asarray(last.mask)[:, 5:].any()
    assert np.all(np.asarray(last.label)[:, 5:] == -1)  # padding is never a label


def test_equal_labels_become_one_half():
    teacher = GTPreference(NoiseModel(equal_threshold=10.0))  # everything is "equal"
    pipeline = LabelPipeline(teacher, budget=10, queries_per_session=10, synchronous=True)
    _session(pipeline)
    (batch,) = pipeline.collect()
    assert np.all(np.asarray(batch.label) == 0.5)


class SlowOracle(BaseOracle):
    def __init__(self, seconds):
        super().__init__()
        self.seconds, self.release = seconds, threading.Event()

    def label(self, pairs: PairBatch) -> LabelBatch:
        self.release.wait(self.seconds)
        return LabelBatch(np.zeros(len(pairs), np.int8), (Reason.OK,) * len(pairs))


def test_async_sessions_do_not_block_and_arrive_in_order():
    oracle = SlowOracle(seconds=5.0)
    pipeline = LabelPipeline(oracle, budget=100, queries_per_session=10)
    start = time.perf_counter()
    _session(pipeline), _session(pipeline)
    assert time.perf_counter() - start < 1.0  # send returned while the oracle sleeps
    assert pipeline.collect() == [] and pipeline.in_flight == 2
    oracle.release.set()
    batches = pipeline.drain()
    assert len(batches) == 2 and pipeline.in_flight == 0
    pipeline.close()



class _ShadeTask:
    """A stand-in task for the reward plumbing: a frame is one number, its image that
    shade of grey (no physics, no renderer to compile)."""

    observation_size, horizon, vlm_image_size = 3, 10, 16

    def reset(self, key):
        return {"shade": jax.random.uniform(key, ())}

    def frame_state(self, state):
        return state

    def render(self, frames, size):
        shade = frames["shade"][..., None, None, None]
        return (255 * shade * jnp.ones((size, size, 3))).astype(jnp.uint8)


def test_chunk_reward_is_intrinsic_until_the_critic_reset():
    """One compiled chunk serves both phases: PebbleParams.pretraining picks the k-NN
    reward, its reset the learned one (exactly the values of each source)."""
    from rlvlmf_jax.pebble.core import PebbleConfig, PebbleProgram
    from rlvlmf_jax.sac.replay import Transition

    program = PebbleProgram(_ShadeTask(), PebbleConfig(reference_size=16, ensemble=2), 100, 2)
    params = program.reward_init(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (24, 3))
    params = params.replace(reference=obs[:16], reference_count=jnp.int32(16))
    zeros = jnp.zeros(8)
    t = Transition(obs=obs[16:], action=jnp.zeros((8, 1)), reward=zeros, gt_reward=zeros,
                   success=zeros, next_obs=obs[16:], terminated=zeros, truncated=zeros,
                   next_frame={"shade": jnp.linspace(0.0, 1.0, 8)})
    rewards = jax.jit(lambda p: (program.intrinsic_reward(p, t), program.learned_reward(p, t),
                                 program.chunk_reward(p, t)))
    knn, learned, chunk = rewards(params)
    assert bool(params.pretraining) and not np.allclose(knn, learned)
    np.testing.assert_array_equal(chunk, knn)
    knn, learned, chunk = rewards(params.replace(pretraining=jnp.zeros((), bool)))
    np.testing.assert_array_equal(chunk, learned)
