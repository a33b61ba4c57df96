"""The preference loop's parts, each against numpy or a hand count."""

import json
import threading
import time

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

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
    masked = stats.update(jnp.asarray(batches[0]), jnp.zeros(7, bool))  # nothing valid
    assert (float(masked.mean), float(masked.var), float(masked.count)) == (
        float(stats.mean), float(stats.var), float(stats.count))


def test_knn_distance_matches_brute_force():
    """The k-th nearest *other* state: a state from the reference (same replay row)
    skips its own entry; a new state counts every entry."""
    rng = np.random.default_rng(1)
    reference = rng.normal(size=(50, 3)).astype(np.float32)
    count, rows = 40, jnp.arange(50) + 100  # the reference's replay rows
    d = lambda s: np.linalg.norm(s[:, None] - reference[None, :count], axis=-1)  # noqa: E731
    inside = reference[:8]  # queries from the buffer, as in PEBBLE
    got = intrinsic.knn_distance(jnp.asarray(inside), jnp.asarray(reference), jnp.int32(count),
                                 5, rows[:8], rows)
    np.testing.assert_allclose(got, np.sort(d(inside), axis=1)[:, 5], rtol=1e-3, atol=1e-4)
    new = rng.normal(size=(8, 3)).astype(np.float32)
    got = intrinsic.knn_distance(jnp.asarray(new), jnp.asarray(reference), jnp.int32(count), 5)
    np.testing.assert_allclose(got, np.sort(d(new), axis=1)[:, 4], rtol=1e-3, atol=1e-4)
    few = intrinsic.knn_distance(jnp.asarray(inside), jnp.asarray(reference), jnp.int32(3),
                                 5, rows[:8], rows)
    assert np.all(np.asarray(few) == 0.0)  # not enough neighbours yet: no bonus, no inf


def test_reference_rows_spread_over_the_whole_replay():
    """All stored rows while they fit; beyond, one per stratum: distinct, inside the
    filled rows, and from old and new rows alike (a fixed first-n set froze the k-NN
    reference once the buffer outgrew it)."""
    key = jax.random.key(0)
    np.testing.assert_array_equal(intrinsic.reference_rows(key, jnp.int32(3), 5)[:3], [0, 1, 2])
    size, n = 10_007, 64
    draws = [np.asarray(intrinsic.reference_rows(jax.random.key(i), jnp.int32(size), n))
             for i in range(3)]
    for rows in draws:
        assert len(set(rows.tolist())) == n and rows.min() >= 0 and rows.max() < size
        bounds = np.arange(n + 1, dtype=np.int64) * size // n
        assert np.all((bounds[:-1] <= rows) & (rows < bounds[1:]))  # one in each stratum
        assert rows.max() > size - 2 * size // n  # the newest stratum is in it
    assert not np.array_equal(draws[0], draws[1])  # a new set each refresh
    # strata of 10000 / 64 rows: a batch of 16 environments is not aliased to one
    assert len(set((np.concatenate(draws) % 16).tolist())) == 16


def test_state_entropy_reward_is_normalised_by_running_std():
    x = jnp.asarray(np.random.default_rng(2).normal(size=(64, 2)), jnp.float32)
    rows = jnp.arange(64)
    r, stats = intrinsic.state_entropy_reward(intrinsic.RunningMeanStd.create(), x, x,
                                              jnp.int32(64), 5, rows, rows)
    d = intrinsic.knn_distance(x, x, jnp.int32(64), 5, rows, rows)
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

    def frame_data(self, frame):
        return frame

    def _progress(self, frame):
        return frame["shade"]


@struct.dataclass
class _Seed:
    """The two fields of a SeedState that the between-chunk programs read and write."""

    replay: object
    reward_params: object


def _shade_seed(program, obs):
    """A seed whose replay holds one transition per row of ``obs`` [n, 3], shades
    spread over [0, 1], and a fresh reward model."""
    from rlvlmf_jax.sac import replay
    from rlvlmf_jax.sac.replay import Transition

    n = obs.shape[0]
    zeros = jnp.zeros(n)
    t = Transition(obs=obs, action=jnp.zeros((n, 1)), reward=zeros, gt_reward=zeros,
                   success=zeros, next_obs=obs, terminated=zeros, truncated=zeros,
                   next_frame={"shade": jnp.linspace(0.0, 1.0, n)})
    buffer = replay.add(replay.init(jax.tree.map(lambda x: x[0], t), program.capacity), t)
    return _Seed(buffer, program.reward_init(jax.random.PRNGKey(0)))


def test_chunk_reward_is_intrinsic_until_the_critic_reset():
    """One compiled chunk serves both phases: PebbleParams.pretraining picks the k-NN
    reward, its reset the learned one (exactly the values of each source)."""
    from rlvlmf_jax.pebble.core import PebbleConfig, PebbleProgram
    from rlvlmf_jax.sac.replay import Transition

    program = PebbleProgram(_ShadeTask(), PebbleConfig(reference_size=16, ensemble=2), 100)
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


class _LoopStub:
    """What :meth:`RLVLMF.advance` calls, as Python stand-ins that log their order."""

    def __init__(self, log):
        from rlvlmf_jax.pebble.core import PebbleConfig
        from rlvlmf_jax.sac.training import TrainConfig

        self.log = log
        self.train_config = TrainConfig(num_envs=1, learning_starts=100, chunk_steps=100)
        self.config = PebbleConfig(unsup_steps=100, session_every=100, queries_per_session=2,
                                   budget=6)
        self.trainer = self

    def compiled_chunk(self, state):
        def chunk(s):
            self.log.append(("chunk", bool(s["pretraining"])))
            return s, {}
        return chunk

    def refresh(self, state, key):
        self.log.append(("refresh",))
        return state

    def reset_critic(self, state, key):
        self.log.append(("reset",))
        return dict(state, pretraining=jnp.zeros((), bool))

    def queries(self, state, key):
        from rlvlmf_jax.pebble.core import QueryBatch

        img, p = jnp.zeros((1, 2, 4, 4, 3), jnp.uint8), jnp.arange(2.0)[None]
        return QueryBatch({"x": p}, {"x": -p}, img, img, p, -p)

    def learn(self, state, pairs, key):
        self.log.append(("learn",))
        return state, {"labels/count": np.ones(1)}

    def alignment(self, state, key):
        return np.zeros((1, 8)), np.arange(8.0)[None]


def _phases(synchronous: bool) -> list[tuple]:
    from rlvlmf_jax.pebble.loop import LoopProgress, RLVLMF

    log: list[tuple] = []
    algo = object.__new__(RLVLMF)  # the real host loop over the stand-ins' programs
    vars(algo).update(vars(_LoopStub(log)))
    for name in ("compiled_chunk", "refresh", "reset_critic", "queries", "learn", "alignment"):
        setattr(algo, name, getattr(algo.trainer, name))
    state = {"pretraining": jnp.ones((), bool)}
    progress = LoopProgress(next_session=algo.pretrain_end)
    pipeline = LabelPipeline(GTPreference(), budget=6, queries_per_session=2,
                             synchronous=synchronous)
    try:
        while progress.env_steps < 600:
            state, _ = algo.advance(state, progress, pipeline, jax.random.key(0), 600)
            log.append(("boundary", progress.env_steps))
    finally:
        pipeline.close()
    return log


def test_the_critic_is_reset_once_the_first_labels_are_learned():
    """PEBBLE's order at the end of pre-training: the first labels are learned (and the
    replay relabelled), then the critic is reset, then SAC trains on the learned
    reward. An asynchronous teacher's first labels come a chunk later: pre-training
    (k-NN reward, refreshed) goes on for that chunk instead of training a fresh critic
    on the untrained reward model's output."""
    sync = _phases(synchronous=True)
    assert sync == [
        ("chunk", True), ("refresh",), ("boundary", 100),
        ("chunk", True), ("refresh",), ("boundary", 200),  # pretrain_end: session 1 sent
        ("learn",), ("reset",), ("chunk", False), ("boundary", 300),
        ("learn",), ("chunk", False), ("boundary", 400),
        ("learn",), ("chunk", False), ("boundary", 500),  # the budget is spent
        ("chunk", False), ("boundary", 600)]
    lagged = _phases(synchronous=False)
    assert lagged[:9] == [
        ("chunk", True), ("refresh",), ("boundary", 100),
        ("chunk", True), ("refresh",), ("boundary", 200),
        ("chunk", True), ("refresh",), ("boundary", 300)]  # session 1 is being labelled
    assert lagged[9:12] == [("learn",), ("reset",), ("chunk", False)]
    assert lagged.count(("reset",)) == 1


def test_refresh_relabels_every_stored_row_against_a_reference_from_all_of_them():
    """A replay of 300 rows and a reference of 64: the reference is drawn over all 300
    (not the first 64), and each stored row's intrinsic reward is its 5th nearest other
    state among the reference (numpy), divided by the running std."""
    from rlvlmf_jax.pebble.core import PebbleConfig, PebbleProgram

    program = PebbleProgram(_ShadeTask(), PebbleConfig(reference_size=64, ensemble=2,
                                                       relabel_chunk=128), 400)
    n = 300
    obs = jax.random.normal(jax.random.PRNGKey(1), (n, 3))
    seed = _shade_seed(program, obs)
    out = jax.jit(program._refresh_seed)(seed, jax.random.key(3), jnp.int32(n))

    params = out.reward_params
    reference = np.asarray(params.reference)
    assert int(params.reference_count) == 64
    x = np.asarray(obs)
    rows = [int(np.flatnonzero((x == r).all(1))[0]) for r in reference]
    assert len(set(rows)) == 64 and max(rows) > 64  # not the first 64 rows
    d = np.linalg.norm(x[:, None] - reference[None], axis=-1)  # [300, 64]
    d[np.array(rows), np.arange(64)] = np.inf  # a stored state is not its own neighbour
    want = np.sort(d, axis=1)[:, 4] / np.sqrt(float(params.entropy.var))
    np.testing.assert_allclose(np.asarray(out.replay.data.reward)[:n], want, rtol=1e-4,
                               atol=1e-5)


def test_the_first_session_is_chosen_uniformly_whatever_the_query_method():
    """PEBBLE asks its first feedback uniformly: before any label the ensemble's
    disagreement or entropy ranks pairs by the noise of its initialisation. After, the
    method's own ranking picks them."""
    from rlvlmf_jax.pebble.core import PebbleConfig, PebbleProgram

    def chosen(method, seed):
        program = PebbleProgram(_ShadeTask(), PebbleConfig(
            query_method=method, queries_per_session=8, ensemble=2, reward_batch=8,
            oracle_image_size=8, image_size=48), 400)
        seed = seed or _shade_seed(program, jnp.zeros((300, 3)))
        q = jax.jit(program._seed_queries)(seed, jax.random.key(5))
        return np.asarray(q.frames_0["shade"]), np.asarray(q.frames_1["shade"]), seed

    uniform = chosen("uniform", None)
    for method in ("disagreement", "entropy"):
        first = chosen(method, uniform[2])
        np.testing.assert_array_equal(first[0], uniform[0])
        np.testing.assert_array_equal(first[1], uniform[1])
        labelled = uniform[2].replace(reward_params=uniform[2].reward_params.replace(
            prefs=uniform[2].reward_params.prefs.replace(count=jnp.int32(1))))
        later = chosen(method, labelled)
        assert not np.array_equal(later[0], uniform[0]), method


def test_fits_learned_at_one_boundary_add_their_work_and_keep_the_newest_accuracy():
    from rlvlmf_jax.pebble.loop import merge_fits

    first = {"reward/epochs": np.array([3, 5]), "reward/updates": np.array([30, 50]),
             "reward/train_acc": np.array([0.6, 0.7]), "labels/count": np.array([2, 2])}
    second = {"reward/epochs": np.array([1, 2]), "reward/updates": np.array([10, 20]),
              "reward/train_acc": np.array([0.9, 0.8]), "labels/count": np.array([4, 4])}
    merged = merge_fits(merge_fits({}, first), second)
    assert merged["reward/sessions_learned"] == 2
    np.testing.assert_array_equal(merged["reward/epochs"], [4, 7])
    np.testing.assert_array_equal(merged["reward/updates"], [40, 70])
    np.testing.assert_array_equal(merged["reward/train_acc"], [0.9, 0.8])
    np.testing.assert_array_equal(merged["labels/count"], [4, 4])
    assert merge_fits({}, first)["reward/sessions_learned"] == 1


def test_a_pipeline_restored_from_tallies_counts_the_whole_run():
    class Client(GTPreference):
        def stats(self):
            return {"http_calls": 4, "cost_usd": 0.5}

    before = LabelPipeline(Client(), budget=4, queries_per_session=2)
    before.reasons.update({"ok": 3, "refusal": 1})
    tallies = before.tallies()
    before.close()
    assert tallies == {"reasons": {"ok": 3, "refusal": 1},
                       "usage": {"oracle/http_calls": 4.0, "oracle/cost_usd": 0.5}}
    resumed = LabelPipeline(Client(), budget=4, queries_per_session=2)
    resumed.restore_tallies(json.loads(json.dumps(tallies)))  # as a checkpoint's meta
    stats = resumed.stats()
    resumed.close()
    assert stats["oracle/http_calls"] == 8.0 and stats["oracle/cost_usd"] == 1.0
    assert stats["labels/reason_refusal"] == 0.25


def test_the_query_window_holds_the_last_episodes_of_one_seed():
    """A seed's ring takes num_envs rows an iteration and num_envs episodes end every
    `horizon` iterations, so the last W episodes are the last W * horizon rows: more
    environments must not widen the window (it was W * horizon * num_envs)."""
    from types import SimpleNamespace

    from rlvlmf_jax.pebble.core import PebbleConfig, PebbleProgram

    task = SimpleNamespace(horizon=100, vlm_image_size=64)
    config = PebbleConfig(window_episodes=7)
    assert PebbleProgram(task, config, 100_000).window == 700  # rows of one seed's ring
