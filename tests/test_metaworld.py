"""The MetaWorld tasks (drawer-open, soccer, sweep-into) against MetaWorld's rules.

Each task compiles one program (reset + 500 steps of ``vmap(step)``, half the batch
driven by the scripted expert and half by uniform random actions); every test reads the
trajectories it returns, so the slow MJX compile happens once per task. Ground truth is
checked against the C MuJoCo: each visited ``qpos`` (and mocap pose) goes into an
``MjData``, ``mj_forward`` runs, and success/progress are recomputed in numpy from body
positions with MetaWorld's definitions.

The default run plays 20 randomised episodes per policy per task; the slow test plays
80 more (100 in all), as the acceptance criteria ask, reusing the same program.
"""

from __future__ import annotations

import functools
import importlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from rlvlmf_jax import envs

TASKS = ("drawer-open", "soccer", "sweep-into")
HALF = 20  # episodes per policy and call (expert: the first HALF, random: the rest)
STEPS = 500


@functools.cache
def runner(name: str):
    """(task, jitted rollout) for ``name``, randomised as evaluation uses it."""
    task = envs.make(name, randomize=True)
    module = importlib.import_module(envs._REGISTRY[name].split(":")[0])
    expert = jnp.arange(2 * HALF) < HALF

    def body(state, key):
        a_expert = jax.vmap(lambda s: module.expert_policy(task, s))(state)
        a_random = jax.random.uniform(key, a_expert.shape, minval=-1.0, maxval=1.0)
        action = jnp.where(expert[:, None], a_expert, a_random)
        state = jax.vmap(task.step)(state, action)
        d = state.pipeline_state
        out = (state.obs, d.qpos, d.mocap_pos, state.info["progress"], state.info["success"],
               jnp.isfinite(d.qvel).all(-1))
        return state, out

    @jax.jit
    def rollout(key):
        k_reset, k_steps = jax.random.split(key)
        first = jax.vmap(task.reset)(jax.random.split(k_reset, 2 * HALF))
        last, traj = jax.lax.scan(body, first, jax.random.split(k_steps, STEPS))
        return first, last, traj

    return task, rollout


@functools.cache
def play(name: str, seed: int):
    task, rollout = runner(name)
    first, last, traj = jax.device_get(rollout(jax.random.key(seed)))
    obs, qpos, mocap, progress, success, finite = traj
    obs = np.concatenate([first.obs[None], obs])  # [STEPS + 1, 2 * HALF, 39]
    return dict(first=first, last=last, obs=obs, qpos=qpos, mocap=mocap,
                progress=progress, success=success, finite=finite & np.isfinite(obs[1:]).all(-1))


def independent(task, qpos: np.ndarray, mocap: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(success now, progress) from the C MuJoCo and body positions, MetaWorld's way."""
    m = task.mj_model
    d = mujoco.MjData(m)
    success, progress = [], []
    for q, mp in zip(qpos.reshape(-1, m.nq), mocap.reshape(-1, m.nmocap, 3)):
        d.qpos[:], d.mocap_pos[:] = q, mp
        mujoco.mj_forward(m, d)
        if task.name == "drawer-open":
            handle = d.body("drawer_link").xipos + [0.0, -0.16, 0.0]  # MetaWorld's handle
            target = d.body("drawer").xpos + [0.0, -0.36, 0.09]
            success.append(np.linalg.norm(handle - target) <= 0.03)
            progress.append(0.89 - d.body("drawer_link").xpos[1])  # closed at y = 0.89
        elif task.name == "soccer":
            gap = np.linalg.norm(d.body("soccer_ball").xpos - d.body("goal_whole").xpos)
            success.append(gap <= 0.07)
            progress.append(-gap)
        else:
            gap = np.linalg.norm(d.body("obj").xpos[:2] - [0.0, 0.84])
            success.append(gap <= 0.05)
            progress.append(-gap)
    shape = qpos.shape[:-1]
    return np.reshape(success, shape), np.reshape(progress, shape)


@pytest.mark.parametrize("name", TASKS)
def test_spec(name):
    task = envs.make(name)
    assert task.observation_size == 39 and task.action_size == 4
    assert task.horizon == 500 and task.vlm_image_size == 300
    assert task.dt == pytest.approx(0.0125)  # MetaWorld: 5 x 2.5 ms per action
    assert 2 in task.hidden_groups
    assert task.mj_model.nmat >= 1  # mjx.ray needs a material
    bodies = [task.mj_model.body(b).id for b in ("hand", "rightclaw", "leftclaw")]
    gripper = np.isin(task.mj_model.geom_bodyid, bodies)
    assert (task.mj_model.geom_group[gripper] == 2).all()


@pytest.mark.parametrize("name", TASKS)
def test_fixed_reset_is_metaworlds_layout(name):
    """Default (paper) start: deterministic, hand at hand_init with the claws open, both
    halves of the frame stack equal, the goal in the last three entries."""
    task = envs.make(name)
    a, b = (jax.jit(task.reset)(jax.random.key(s)) for s in (0, 1))
    np.testing.assert_array_equal(a.obs, b.obs)
    obs = np.asarray(a.obs)
    np.testing.assert_allclose(obs[0:3], task.hand_init, atol=1e-6)
    assert obs[3] == pytest.approx(1.0)
    np.testing.assert_array_equal(obs[0:18], obs[18:36])
    np.testing.assert_array_equal(obs[11:18], 0.0)
    expected = {"drawer-open": ([0, 0.72, 0.09], [0, 0.54, 0.09]),
                "soccer": ([0, 0.6, 0.026], [0, 0.9, 0]),
                "sweep-into": ([0, 0.6, 0.02], [0, 0.84, 0.02])}[name]
    np.testing.assert_allclose(obs[4:7], expected[0], atol=1e-6)
    np.testing.assert_allclose(obs[36:39], expected[1], atol=1e-6)


@pytest.mark.parametrize("name", TASKS)
def test_rollouts_finite_and_frame_stacked(name):
    r = play(name, 0)
    assert r["finite"].all(), "NaN/inf in obs or qvel"
    assert np.isfinite(r["qpos"]).all()
    obs = r["obs"]
    np.testing.assert_array_equal(obs[1:, :, 18:36], obs[:-1, :, 0:18])  # previous frame
    np.testing.assert_array_equal(obs[1:, :, 36:], obs[:-1, :, 36:])  # the goal stays
    assert (np.abs(obs[-1, :HALF, 4:7] - obs[0, :HALF, 4:7]).max(-1) > 1e-2).all()
    assert (np.asarray(r["last"].info["steps"]) == STEPS).all()
    assert (np.asarray(r["last"].info["truncation"]) == 1).all()


def _solved(r) -> tuple[int, int]:
    """Episodes solved (success at any step) by the expert and by random actions."""
    final = r["success"][-1] > 0
    return int(final[:HALF].sum()), int(final[HALF:].sum())


@pytest.mark.parametrize("name", TASKS)
def test_expert_solves_random_does_not(name):
    expert, random = _solved(play(name, 0))
    assert expert >= 0.95 * HALF, f"expert solved {expert} of {HALF}"
    assert random <= 0.05 * HALF, f"random actions solved {random} of {HALF}"


@pytest.mark.parametrize("name", TASKS)
def test_ground_truth_matches_c_mujoco(name):
    """Progress at every step, and success-so-far (MetaWorld counts an episode solved
    once any step succeeds), recomputed from body positions in the C MuJoCo."""
    task, _ = runner(name)
    r = play(name, 0)
    now, progress = independent(task, r["qpos"], r["mocap"])
    np.testing.assert_allclose(r["progress"], progress, atol=2e-4)
    ever = np.maximum.accumulate(now, axis=0)
    assert (r["success"] == ever).mean() > 0.999  # float32 vs float64 at the threshold
    assert ever[-1, :HALF].any()


@pytest.mark.slow
@pytest.mark.parametrize("name", TASKS)
def test_expert_and_random_over_100_episodes(name):
    runs = [play(name, seed) for seed in range(5)]  # seed 0 is the default run's
    expert, random = np.sum([_solved(r) for r in runs], axis=0)
    assert all(r["finite"].all() for r in runs)
    assert expert >= 95, f"expert solved {expert} of 100"
    assert random <= 5, f"random actions solved {random} of 100"


def test_evaluation_draws_random_poses_when_training_uses_fixed_ones():
    from rlvlmf_jax.run import loop
    from rlvlmf_jax.sac import SACConfig, TrainConfig, Trainer

    fixed = loop.make_task("drawer-open")
    assert not fixed.randomize and loop.make_task("drawer-open", True).randomize
    trainer = Trainer(fixed, SACConfig(), TrainConfig())
    assert trainer.eval_task("training") is fixed
    randomized = trainer.eval_task("random")
    assert randomized.randomize and randomized is trainer.eval_task("random")
    with pytest.raises(ValueError, match="initial_states"):
        trainer.eval_task("fixed")
    cartpole = loop.make_task("cartpole", True)  # always random: its own evaluation task
    assert cartpole.evaluation_task() is cartpole

    keys = jax.random.split(jax.random.key(3), 8)
    cabinet_x = {t: np.asarray(jax.jit(jax.vmap(t.reset))(keys).pipeline_state.mocap_pos[:, 1, 0])
                 for t in (fixed, randomized)}
    np.testing.assert_array_equal(cabinet_x[fixed], 0.0)  # the paper's pose, every reset
    assert np.ptp(cabinet_x[randomized]) > 0.05  # MetaWorld's range is x in [-0.1, 0.1]
    assert np.all(np.abs(cabinet_x[randomized]) <= 0.1)


def test_an_evaluation_task_first_made_inside_a_trace_holds_no_tracer():
    """A fixed-start task builds its randomised variant on first use, and the first use
    is usually inside the jitted evaluation. A model put on the device there must still
    be concrete: ``rlvlmf eval`` renders its GIF from the same variant in another jit,
    where a leaked tracer raised UnexpectedTracerError."""
    fixed = envs.make("drawer-open")
    jax.jit(lambda key: fixed.evaluation_task().reset(key).obs)(jax.random.key(0))
    variant = fixed.evaluation_task()
    assert variant.randomize and variant is fixed.evaluation_task()
    leaked = [x for x in jax.tree.leaves(variant.mjx_model) if isinstance(x, jax.core.Tracer)]
    assert not leaked, f"{len(leaked)} tracer leaves in the variant's model"
    jax.jit(variant.reset)(jax.random.key(1))  # used in a second trace
