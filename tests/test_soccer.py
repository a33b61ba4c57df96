"""Soccer's contact and reward against independent references: the C MuJoCo for the
push, and numpy with MetaWorld v2's formulas (margins from the episode's start) for the
dense reward."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from rlvlmf_jax import envs
from rlvlmf_jax.envs.base import kinematics


@pytest.fixture(scope="module")
def task():
    return envs.make("soccer")


def _push(task, offset: float, grip: float, steps: int = 35) -> np.ndarray:
    """Ball position after driving the hand straight at it along +y, ``offset`` to the
    side, in the C MuJoCo (2 substeps per action, as the task steps)."""
    m = task.mj_model
    d = mujoco.MjData(m)
    hand = np.array([offset, 0.5, 0.07])
    d.qpos[:3], d.mocap_pos[0] = hand, hand
    mujoco.mj_forward(m, d)
    for _ in range(steps):
        d.mocap_pos[0] += [0.0, 0.01, 0.0]
        d.ctrl[:] = [grip, -grip]
        for _ in range(2):
            mujoco.mj_step(m, d)
    return d.body("soccer_ball").xpos.copy()


@pytest.mark.parametrize("grip", (-1.0, 1.0))
@pytest.mark.parametrize("offset", (0.0, 0.006, 0.012))
def test_the_claws_push_the_ball_straight(task, offset, grip):
    """The flat pads push the ball along the push even 12 mm off centre (a capsule claw
    lost it sideways within a few centimetres from 3 mm off)."""
    ball = _push(task, offset, grip)
    assert ball[1] > 0.85, ball  # from y = 0.6, the hand's tips ending near 0.9
    assert abs(ball[0]) < 0.01, ball


def _tolerance(x, upper, margin):
    """MetaWorld's long-tail tolerance, 0.1 one margin beyond ``upper``."""
    d = max(x - upper, 0.0) / margin
    return 1.0 / ((d * np.sqrt(9.0)) ** 2 + 1.0)


INIT_TCP = np.array([0.0, 0.5, 0.025])  # the hand's start, claw tips 4.5 cm below it


def _reference_reward(tcp, ball, goal, start, init_tcp=INIT_TCP) -> float:
    """MetaWorld v2's soccer reward in numpy, its margins the episode's starting
    distances (ball ``start`` to goal, claw tips ``init_tcp`` to the ball)."""
    to_goal = np.linalg.norm((ball - goal) * [3.0, 1.0, 1.0])
    in_place = _tolerance(to_goal, 0.07, np.linalg.norm((start - goal) * [3.0, 1.0, 1.0]))
    goal_line = goal[1] - 0.1
    if ball[1] > goal_line and abs(ball[0] - goal[0]) > 0.1:
        in_place = np.clip(in_place - 2 * (ball[1] - goal_line) / (1 - goal_line), 0.0, 1.0)
    reach = _tolerance(np.linalg.norm(tcp - ball), 0.02, np.linalg.norm(start - init_tcp))
    return 10.0 if to_goal < 0.07 else 3.0 * reach + 6.5 * in_place


PLACEMENTS = {  # ball xy, goal xy, hand xyz, the episode's starting ball xy
    "start": ((0.0, 0.6), (0.0, 0.9), (0.0, 0.5, 0.07), (0.0, 0.6)),
    "at the ball": ((0.05, 0.65), (0.0, 0.85), (0.05, 0.65, 0.071), (0.08, 0.62)),
    "in the mouth": ((0.02, 0.77), (0.0, 0.85), (0.0, 0.5, 0.07), (-0.1, 0.7)),
    "scored": ((0.0, 0.84), (0.0, 0.85), (0.0, 0.5, 0.07), (0.1, 0.6)),
    "beside the net, past the line": ((0.13, 0.83), (0.0, 0.85), (0.13, 0.83, 0.07),
                                      (0.1, 0.65)),
    "beside the net, before the line": ((0.13, 0.72), (0.0, 0.85), (0.0, 0.5, 0.07),
                                        (0.05, 0.6)),
}


@pytest.mark.parametrize("where", PLACEMENTS)
def test_dense_reward_matches_metaworlds_formula(task, where):
    ball_xy, goal_xy, hand, start_xy = PLACEMENTS[where]
    m = task.mj_model
    d = mujoco.MjData(m)
    a = m.jnt_qposadr[m.joint("ball").id]
    d.qpos[:3] = hand
    d.qpos[a:a + 7] = [*ball_xy, 0.026, 1.0, 0.0, 0.0, 0.0]
    start = np.array([*start_xy, 0.026])
    for body, pos in (("mocap", hand), ("goal_whole", [*goal_xy, 0.0]), ("ball_start", start)):
        d.mocap_pos[m.body(body).mocapid[0]] = pos
    mujoco.mj_forward(m, d)
    tcp = 0.5 * (d.site("rightEndEffector").xpos + d.site("leftEndEffector").xpos)
    expected = _reference_reward(tcp, d.body("soccer_ball").xpos, d.body("goal_whole").xpos,
                                 start)

    data = kinematics(task.mjx_model, _mjx_data(task, d))
    got = float(jax.jit(task._reward)(data, jnp.zeros(4)))
    assert got == pytest.approx(expected, abs=2e-5)
    if where == "beside the net, past the line":
        # in-place would be ~0.12 without MetaWorld's penalty; the penalty empties it
        reach = _tolerance(np.linalg.norm(tcp - d.body("soccer_ball").xpos), 0.02,
                           np.linalg.norm(start - INIT_TCP))
        assert got == pytest.approx(3.0 * reach, abs=2e-5)


def _mjx_data(task, d):
    data = mjx.make_data(task.mjx_model)
    return data.replace(qpos=jnp.asarray(d.qpos, data.qpos.dtype),
                        mocap_pos=jnp.asarray(d.mocap_pos, data.mocap_pos.dtype))


def test_reset_keeps_the_starting_ball_for_the_margins():
    """Each randomised reset puts the episode's ball start on the geomless marker the
    reward's margins read; the fixed start is MetaWorld's nominal ball."""
    randomized = envs.make("soccer", randomize=True)
    states = jax.jit(jax.vmap(randomized.reset))(jax.random.split(jax.random.key(0), 8))
    d = states.pipeline_state
    starts = np.asarray(jax.vmap(randomized.ball_start)(d))
    np.testing.assert_allclose(starts, np.asarray(jax.vmap(randomized.ball_pos)(d)), atol=1e-6)
    assert np.ptp(starts[:, 0]) > 0.05 and np.all(np.abs(starts[:, 0]) <= 0.1)
    fixed_task = envs.make("soccer")
    fixed = jax.jit(fixed_task.reset)(jax.random.key(0)).pipeline_state
    np.testing.assert_allclose(np.asarray(fixed_task.ball_start(fixed)), [0.0, 0.6, 0.026],
                               atol=1e-7)
    m = randomized.mj_model
    start = m.body("ball_start").id
    assert not np.any(m.geom_bodyid == start)  # nothing collides with it or draws it


def test_hand_behind_ball_starts_every_layout_as_the_fixed_start():
    """``hand_behind_ball``: the hand starts 0.1 m behind each layout's ball (the fixed
    start's relative pose), the reward's reach margin follows it, and the evaluation
    variant keeps the option."""
    task = envs.make("soccer", randomize=True, hand_behind_ball=True)
    states = jax.jit(jax.vmap(task.reset))(jax.random.split(jax.random.key(1), 8))
    d = states.pipeline_state
    balls = np.asarray(jax.vmap(task.ball_pos)(d))
    hands = np.asarray(jax.vmap(task.hand_pos)(d))
    assert np.ptp(balls[:, 0]) > 0.05  # the layouts differ
    np.testing.assert_allclose(hands - balls, np.tile([0.0, -0.1, 0.044], (8, 1)), atol=1e-6)
    np.testing.assert_allclose(np.asarray(d.mocap_pos[:, 0]), hands, atol=1e-6)
    tcps = np.asarray(jax.vmap(task.tcp)(d))
    goals = np.asarray(d.mocap_pos[:, task.mj_model.body("goal_whole").mocapid[0]])
    rewards = np.asarray(jax.jit(jax.vmap(task._reward))(d, jnp.zeros((8, 4))))
    for i in range(8):  # the reach margin: claw tips to ball at the start, as fixed
        start_tcp = balls[i] + (INIT_TCP - [0.0, 0.6, 0.026])
        expected = _reference_reward(tcps[i], balls[i], goals[i], balls[i], start_tcp)
        assert rewards[i] == pytest.approx(expected, abs=2e-5)
    fixed = envs.make("soccer", hand_behind_ball=True)
    assert fixed.evaluation_task().hand_behind_ball and fixed.evaluation_task().randomize
    start = jax.jit(fixed.reset)(jax.random.key(0)).pipeline_state
    np.testing.assert_allclose(np.asarray(fixed.hand_pos(start)), [0.0, 0.5, 0.07], atol=1e-6)
    assert not envs.make("soccer").evaluation_task().hand_behind_ball
    with pytest.raises(ValueError, match="hand_behind_ball must be true or false"):
        envs.make("soccer", hand_behind_ball="yes")
