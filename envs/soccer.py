"""MetaWorld v2 Soccer in MJX: push (or carry) the soccer ball into the goal.

MetaWorld's layout: the ball (radius 0.026 m) starts at (0, 0.6) and the goal at
(0, 0.9); randomised, the ball comes from x in [-0.1, 0.1], y in [0.6, 0.7] and the goal
from x in [-0.1, 0.1], y in [0.8, 0.9], at least 0.15 m apart in the plane. Success, as
MetaWorld: the ball within 0.07 m of the goal position (the goal body's origin on the
table, 0.1 m behind the goal line). GT progress, as the paper: -||ball - goal||.

The paper starts the gripper close to the object; here the hand starts 0.1 m behind the
ball, its claw tips at the ball's centre height, ready to push it. Over randomised
layouts the hand starts where MetaWorld's does, at the fixed start's (0, 0.5), whatever
the ball's place; ``hand_behind_ball=True`` keeps the fixed start's pose relative to the
ball instead (the paper's "gripper moved close to the object" in every layout; an easier
task than MetaWorld's, so results with it must say so). The ball touches the
claws' flat box pads (MetaWorld's pad size), not the capsules the other tasks use: a
capsule deflects a pushed ball sideways. The goal is a mocap body so each environment
of a batch can place it anywhere without a batched model; a third, geomless mocap body
keeps the episode's starting ball position for the reward's margins. The object
quaternion in the observation is scipy's (x, y, z, w), as MetaWorld's soccer
observation.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State
from mujoco import mjx
from rlvlmf_jax.envs import sawyer

BALL_INIT = (0.0, 0.6, 0.026)
GOAL_INIT = (0.0, 0.9, 0.0)
BALL_LOW, BALL_HIGH = (-0.1, 0.6), (0.1, 0.7)
GOAL_LOW, GOAL_HIGH = (-0.1, 0.8), (0.1, 0.9)
MIN_SEPARATION = 0.15
SUCCESS_RADIUS = 0.07
BALL_RADIUS = 0.026
GOAL_DEPTH = 0.1  # goal line to the goal position
MOUTH_HALF_WIDTH = 0.1  # MetaWorld's reward: beside the mouth beyond this |dx|


def default_config() -> dict[str, Any]:
    """Constructor arguments of `Soccer` and their defaults."""
    return {"randomize": False, "goal_observable": True, "hand_behind_ball": False}


class Soccer(sawyer.SawyerTask):
    name = "soccer"
    goal = "to move the soccer ball into the goal"
    camera = "soccer"
    success_rule = "the ball's centre within 0.07 m of the goal position (MetaWorld v2)"
    hand_init = (0.0, 0.5, 0.07)

    def __init__(self, randomize: bool = False, goal_observable: bool = True,
                 hand_behind_ball: bool = False):
        super().__init__("soccer", randomize=randomize, goal_observable=goal_observable)
        if not isinstance(hand_behind_ball, bool):
            raise ValueError(f"soccer: hand_behind_ball must be true or false, got {hand_behind_ball!r}")
        self.hand_behind_ball = hand_behind_ball
        self._ball = self.mj_model.body("soccer_ball").id
        self._qadr = int(self.mj_model.jnt_qposadr[self.mj_model.joint("ball").id])
        self._goal_mocap = int(self.mj_model.body("goal_whole").mocapid[0])
        self._start_mocap = int(self.mj_model.body("ball_start").mocapid[0])

    def constructor_args(self) -> dict[str, Any]:
        return {**super().constructor_args(), "hand_behind_ball": self.hand_behind_ball}

    def describe(self) -> dict:
        return {**super().describe(), "hand_behind_ball": self.hand_behind_ball}

    def _start_tcp(self, ball: jax.Array) -> jax.Array:
        """The claw tips' start for an episode whose ball starts at ``ball``."""
        if self.hand_behind_ball:
            return ball + (self.init_tcp - np.asarray(BALL_INIT))
        return self.init_tcp

    def ball_pos(self, data: mjx.Data) -> jax.Array:
        return data.xpos[self._ball]

    def _reset_objects(self, rng, qpos, mocap_pos):
        ball, goal = jnp.asarray(BALL_INIT), jnp.asarray(GOAL_INIT)
        if self.randomize:
            ball_xy, goal_xy = _separated_pair(rng)
            ball = ball.at[:2].set(ball_xy)
            goal = goal.at[:2].set(goal_xy)
        a = self._qadr
        qpos = qpos.at[a : a + 3].set(ball).at[a + 3 : a + 7].set(jnp.array([1.0, 0, 0, 0]))
        mocap_pos = mocap_pos.at[self._goal_mocap].set(goal).at[self._start_mocap].set(ball)
        if self.hand_behind_ball:
            hand = ball + (np.asarray(self.hand_init) - np.asarray(BALL_INIT))
            qpos, mocap_pos = qpos.at[0:3].set(hand), mocap_pos.at[0].set(hand)
        return qpos, mocap_pos

    def _object_pose(self, data):
        w, x, y, z = data.xquat[self._ball]
        quat = jnp.stack([x, y, z, w]) * jnp.where(w < 0, -1.0, 1.0)
        return self.ball_pos(data), quat

    def _goal(self, data):
        return data.mocap_pos[self._goal_mocap]

    def ball_start(self, data: mjx.Data) -> jax.Array:
        """Where the episode's ball started (set at reset, never moved)."""
        return data.mocap_pos[self._start_mocap]

    def _progress(self, data):
        return -jnp.linalg.norm(self.ball_pos(data) - self._goal(data))

    def _success_now(self, data):
        return jnp.linalg.norm(self.ball_pos(data) - self._goal(data)) <= SUCCESS_RADIUS

    def _reward(self, data, action):
        """MetaWorld v2's soccer reward shape in [0, 10]: 3 x reach + 6.5 x in-place,
        10 on success. In-place uses MetaWorld's x-weighted distance, and MetaWorld's
        penalty for a ball past the goal line beside the mouth (pushed along the outside
        of a side net). Both margins are the episode's starting distances (ball to goal,
        claw tips to ball), as MetaWorld's push tasks and its caging term set theirs, so
        every layout starts with the same shaping: a ball 0.2 m off the goal's line is
        0.6 m away in the x-weighted distance, where a fixed 0.3 m margin is nearly flat.
        (MetaWorld's soccer code takes the in-place margin from the distance the ball has
        moved so far, which pays nothing for the first push.)"""
        del action
        ball, goal, start = self.ball_pos(data), self._goal(data), self.ball_start(data)
        scale = jnp.array([3.0, 1.0, 1.0])
        to_goal = jnp.linalg.norm((ball - goal) * scale)
        start_to_goal = jnp.linalg.norm((start - goal) * scale)
        in_place = sawyer.tolerance(to_goal, SUCCESS_RADIUS, margin=start_to_goal)
        goal_line = goal[1] - GOAL_DEPTH
        beside = (ball[1] > goal_line) & (jnp.abs(ball[0] - goal[0]) > MOUTH_HALF_WIDTH)
        penalty = 2.0 * (ball[1] - goal_line) / (1.0 - goal_line)
        in_place = jnp.where(beside, jnp.clip(in_place - penalty, 0.0, 1.0), in_place)
        reach_margin = jnp.linalg.norm(start - self._start_tcp(start))
        reach = sawyer.tolerance(jnp.linalg.norm(self.tcp(data) - ball), 0.02, reach_margin)
        reward = 3.0 * reach + 6.5 * in_place
        return jnp.where(to_goal < SUCCESS_RADIUS, 10.0, reward)


def _separated_pair(rng: jax.Array, tries: int = 16) -> tuple[jax.Array, jax.Array]:
    """MetaWorld's rejection sampling of ball and goal, with a fixed number of tries (the
    first separated pair wins; all 16 failing has probability < 1e-9)."""
    k_ball, k_goal = jax.random.split(rng)
    balls = jax.vmap(lambda k: sawyer.uniform(k, BALL_LOW, BALL_HIGH))(
        jax.random.split(k_ball, tries)
    )
    goals = jax.vmap(lambda k: sawyer.uniform(k, GOAL_LOW, GOAL_HIGH))(
        jax.random.split(k_goal, tries)
    )
    ok = jnp.linalg.norm(balls - goals, axis=-1) >= MIN_SEPARATION
    i = jnp.argmax(ok)
    return balls[i], goals[i]


def expert_policy(task: Soccer, state: State) -> jax.Array:
    """Scripted expert: grasp the ball, carry it in through the goal mouth, let go.

    Stateless (reads only the physics state), so it runs under jit and vmap. The ball is
    dragged first to a point 0.16 m in front of the goal, unless it is already in line
    with the mouth, so that it never meets a side net, then to the goal centre.
    """
    d = state.pipeline_state
    ball, goal = task.ball_pos(d), task._goal(d)
    mouth = goal + jnp.array([0.0, -0.16, 0.0])
    in_line = (jnp.abs(ball[0] - goal[0]) < 0.02) | (ball[1] > goal[1] - GOAL_DEPTH)
    destination = jnp.where(in_line, goal, mouth)
    release = jnp.linalg.norm((ball - goal)[:2]) < 0.02
    pad_half_thickness = float(task.mj_model.geom("rightpad_box").size[1])  # the ball's pads
    held_opening = 2 * (BALL_RADIUS + pad_half_thickness) / 0.1
    return sawyer.grasp_and_carry(task, d, ball, destination, held_opening, BALL_INIT[2] - 0.012, release)
