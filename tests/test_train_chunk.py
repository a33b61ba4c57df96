"""The compiled training chunk on a probe task: tracing, auto-reset, done flags,
update schedule, reward sources."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlvlmf_jax.sac import SACConfig, TrainConfig, Trainer, probes, rollout

SAC = SACConfig(actor_hidden=(8, 8), critic_hidden=(8, 8), batch_size=16)
TRAIN = TrainConfig(
    num_envs=4, updates_per_step=0.5, learning_starts=40, buffer_capacity=400, chunk_steps=40
)
SEEDS, CHUNKS = 2, 3


def _reward_fn(params, t):
    """A stand-in for a learned reward: depends on its params and the frame state."""
    return params["w"] * t.next_frame.qpos[..., 0] + params["b"]


def _reward_init(key):
    # "b" is weakly typed, as a Python scalar is: init must fix its type, or the chunk
    # that returns it strongly typed would be traced a second time
    return {"w": jax.random.uniform(key, ()), "b": jnp.asarray(0.25)}


@pytest.fixture(scope="module")
def run():
    task = probes.WallProbe(horizon=7)
    trainer = Trainer(task, SAC, TRAIN, reward_fn=_reward_fn, reward_init=_reward_init)
    chunk = jax.jit(chex.assert_max_traces(trainer.chunk, n=1), donate_argnums=0)
    state = trainer.init(jax.random.PRNGKey(0), SEEDS)
    history = []
    for _ in range(CHUNKS):
        state, metrics = chunk(state)  # a retrace would fail here
        history.append(jax.device_get(metrics))
    return trainer, state, history


def test_the_initial_state_has_no_weakly_typed_leaf(run):
    trainer, _, _ = run
    state = trainer.init(jax.random.PRNGKey(0), SEEDS)  # the fixture's compiled init
    assert jax.typeof(_reward_init(jax.random.PRNGKey(0))["b"]).weak_type  # the case under test
    weak = [jax.tree_util.keystr(p) for p, x in jax.tree_util.tree_leaves_with_path(state)
            if jax.typeof(x).weak_type]
    assert weak == []


def test_evaluation_compiled_for_speed_is_the_default_compile_up_to_rounding(run):
    """``Trainer.evaluate_jit`` is a ``jit_fast_compile`` program (XLA optimisation
    level 0 on the CPU): the per-seed evaluation XLA's default compile gives."""
    trainer, state, _ = run
    key = jax.random.PRNGKey(3)
    fast = trainer.evaluate_jit(state.seeds.sac, key, 4, "random")
    default = jax.jit(trainer.evaluate, static_argnums=(2, 3))(state.seeds.sac, key, 4, "random")
    chex.assert_trees_all_close(fast, default, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("task_name", ["probe", "cartpole", "drawer-open", "pass-water"])
def test_transition_example_is_the_shape_of_a_step(task_name):
    """The replay buffer is allocated from shapes read off the state; they must be
    exactly what a traced step produces (whatever its reward function)."""
    from rlvlmf_jax import envs

    task = probes.WallProbe(horizon=7) if task_name == "probe" else envs.make(task_name)
    env = jax.eval_shape(jax.vmap(task.reset), rollout.reset_keys(jax.random.PRNGKey(0), 3))
    params = jax.eval_shape(_reward_init, jax.random.PRNGKey(0))
    _, stepped = jax.eval_shape(
        lambda e, p: rollout.env_step(task, lambda p, t: p["w"] * t.gt_reward + p["b"], p, e,
                                      jnp.zeros((3, task.action_size))),
        env, params)
    expected = jax.tree.map(lambda x: (x.shape[1:], x.dtype), stepped)
    assert jax.tree.map(lambda x: (x.shape, x.dtype),
                        rollout.transition_example(task, env)) == expected


def test_counters_and_metric_shapes(run):
    _, state, history = run
    assert int(state.env_steps) == CHUNKS * TRAIN.chunk_steps
    assert int(state.chunks) == CHUNKS
    for metrics in history:
        for key in ("critic/loss", "actor/loss", "alpha/value", "train/episode_return",
                    "train/updates", "replay/size"):
            assert metrics[key].shape == (SEEDS,), key
    np.testing.assert_array_equal(history[-1]["replay/size"], CHUNKS * TRAIN.chunk_steps)


def test_update_schedule(run):
    _, state, history = run
    # Chunk 0 is all warm-up (learning_starts = 40 = one chunk): no updates, NaN losses.
    np.testing.assert_array_equal(history[0]["train/updates"], 0)
    assert np.isnan(history[0]["critic/loss"]).all()
    # Then 4 envs x 0.5 updates per step = 2 updates per iteration, 10 iterations.
    for metrics in history[1:]:
        np.testing.assert_array_equal(metrics["train/updates"], 20)
        assert np.isfinite(metrics["critic/loss"]).all()
    np.testing.assert_array_equal(np.asarray(state.seeds.sac.step), 40)


def _stored(state):
    """Transitions in write order, per seed and env: leaves [S, T, N, ...]."""
    data = state.seeds.replay.data
    n, steps = TRAIN.num_envs, CHUNKS * TRAIN.chunk_steps
    return jax.tree.map(
        lambda x: np.asarray(x)[:, :steps].reshape((SEEDS, steps // n, n) + x.shape[2:]),
        data,
    )


def test_done_flags_termination_vs_truncation(run):
    _, state, _ = run
    t = _stored(state)
    hit_wall = np.abs(t.next_obs[..., 0]) >= 1.0
    np.testing.assert_array_equal(t.terminated > 0, hit_wall)
    assert not np.any((t.terminated > 0) & (t.truncated > 0))
    assert t.terminated.sum() > 0 and t.truncated.sum() > 0  # both happened


def test_auto_reset_keeps_true_next_obs(run):
    _, state, _ = run
    t = _stored(state)
    # The goal (obs[1]) is fixed within an episode: a terminal transition's next_obs
    # belongs to the finished episode, not to the freshly reset one.
    np.testing.assert_array_equal(t.next_obs[..., 1], t.obs[..., 1])
    done = (t.terminated + t.truncated) > 0
    cont = ~done[:, :-1]
    # Within an episode the next step starts where the last one ended ...
    np.testing.assert_array_equal(t.obs[:, 1:][cont], t.next_obs[:, :-1][cont])
    # ... and after a done the env restarted with a new goal.
    assert np.all(t.obs[:, 1:][~cont][:, 1] != t.next_obs[:, :-1][~cont][:, 1])
    episode_steps = np.asarray(state.seeds.env.info["steps"])
    assert episode_steps.max() <= 7


def test_reward_fn_fills_the_reward_slot(run):
    _, state, _ = run
    t = _stored(state)
    w = np.asarray(state.seeds.reward_params["w"])[:, None, None]
    np.testing.assert_allclose(t.reward, w * t.next_frame.qpos[..., 0] + 0.25, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(t.gt_reward, -np.abs(t.next_obs[..., 0] - t.next_obs[..., 1]),
                               rtol=1e-6, atol=1e-6)


def test_seeds_are_independent(run):
    _, state, _ = run
    k = np.asarray(jax.tree.leaves(state.seeds.sac.actor_params)[0])
    assert not np.allclose(k[0], k[1])


def test_gt_sources():
    t = rollout.Transition(*(jnp.arange(3.0) for _ in range(8)), next_frame=None)
    t = t._replace(gt_reward=jnp.array([-1.0, -2.0, -3.0]), success=jnp.array([0.0, 1.0, 1.0]))
    np.testing.assert_array_equal(np.asarray(rollout.gt_reward((), t)), [-1, -2, -3])
    np.testing.assert_array_equal(np.asarray(rollout.sparse_reward((), t)), [0, 1, 1])


def test_eval_reports_per_seed(run):
    trainer, state, _ = run
    ev = jax.jit(trainer.evaluate, static_argnums=2)(state.seeds.sac, jax.random.PRNGKey(5), 3)
    assert ev["eval/success_rate"].shape == (SEEDS,)
    assert np.all((0 <= np.asarray(ev["eval/success_rate"])) & (ev["eval/success_rate"] <= 1))


def test_fractional_and_bad_update_ratios():
    assert TrainConfig(num_envs=2, updates_per_step=0.25).update_every == 2
    assert TrainConfig(num_envs=8, updates_per_step=2).updates_per_iteration == 16
    with pytest.raises(ValueError, match="whole number"):
        TrainConfig(num_envs=4, updates_per_step=0.3).validate()
    with pytest.raises(ValueError, match="multiple"):
        TrainConfig(num_envs=3, chunk_steps=10).validate()


def test_unrolled_updates_compute_the_same_chunk(run):
    """``update_unroll`` changes the compiled program's shape, not its arithmetic."""
    import dataclasses

    trainer, _, history = run
    unrolled = Trainer(trainer.task, SAC, dataclasses.replace(TRAIN, update_unroll=2),
                       reward_fn=_reward_fn, reward_init=_reward_init)
    state = unrolled.init(jax.random.PRNGKey(0), SEEDS)
    for expected in history:
        state, metrics = unrolled.compiled_chunk(state)(state)
        for key in ("critic/loss", "actor/loss", "alpha/value", "train/episode_return"):
            np.testing.assert_allclose(metrics[key], expected[key], rtol=1e-5, atol=1e-6,
                                       err_msg=key)
        assert metrics.keys() == expected.keys()  # the norms too, from the last update
        for key in ("critic/grad_norm", "actor/grad_norm"):  # NaN where nothing updated
            assert np.array_equal(np.isnan(metrics[key]), np.isnan(expected[key])), key
            assert np.all(np.nan_to_num(metrics[key], nan=1.0) > 0), key
    with pytest.raises(ValueError, match="update_unroll"):
        dataclasses.replace(TRAIN, update_unroll=0).validate()


def test_evaluation_also_runs_inside_another_trace(run):
    """``jit_fast_compile`` programs nest in ``eval_shape`` and ``jit``, where JAX
    refuses compiler options."""
    trainer, state, _ = run
    key = jax.random.PRNGKey(3)
    top = trainer.evaluate_jit(state.seeds.sac, key, 4, "random")
    nested = jax.jit(lambda s, k: trainer.evaluate_jit(s, k, 4, "random"))(state.seeds.sac, key)
    shapes = jax.eval_shape(lambda s, k: trainer.evaluate_jit(s, k, 4, "random"),
                            state.seeds.sac, key)
    chex.assert_trees_all_close(nested, top, rtol=1e-5, atol=1e-5)
    assert jax.tree.map(lambda x: x.shape, shapes) == jax.tree.map(lambda x: x.shape, top)
