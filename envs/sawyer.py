"""What the three MetaWorld tasks share: the mocap-driven Sawyer gripper, its action and
observation conventions, MetaWorld's reward shaping helpers, and the expert building blocks.

MetaWorld (v2) drives the end effector by moving a mocap body welded to the hand: the
action ``[dx, dy, dz, grip]`` in [-1, 1] moves the mocap by ``action[:3] / 100`` metres,
clipped to the task's hand limits, and ``grip`` drives the two claw motors with
``[grip, -grip]`` (positive closes). Each action lasts 12.5 ms of simulated time. The
observation is MetaWorld's 39-vector::

    [ hand xyz (3), gripper opening (1), object xyz (3), object quat (4), zeros (7),
      the same 18 values of the previous frame, goal xyz (3) ]

The previous frame lives in the observation itself: ``step`` shifts ``state.obs[:18]``
into slots 18:36, so nothing else needs to be carried in ``State``. At reset both halves
are the current frame, as in MetaWorld.

Success is counted once it has happened (``info['success']`` is 1.0 from the first
successful step to the end of the episode). The authors' evaluation
(``episode_success = max(episode_success, info['success'])``) and MetaWorld's benchmarks
count an episode as solved if any step succeeds; with the per-step rule, a drawer opened
and then nudged back in, or a ball knocked out of the goal, would count as a failure.
"""

from __future__ import annotations

from importlib import resources
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State
from mujoco import mjx
from rlvlmf_jax.envs.base import Task, kinematics

HAND_LOW = np.array([-0.5, 0.40, 0.05])  # MetaWorld's hand_low = mocap_low for all three
HAND_HIGH = np.array([0.5, 1.0, 0.5])
ACTION_SCALE = 1.0 / 100.0  # metres of mocap motion per unit of action
N_SUBSTEPS = 2  # x 6.25 ms = MetaWorld's 5 x 2.5 ms per action
TCP_BELOW_HAND = 0.045  # the claw tips (MetaWorld's tcp_center) hang 4.5 cm below the hand
GRIPPER_GROUP = 2  # geom group of every gripper geom: hidden from the learner's images
_INCLUDE = '<include file="sawyer_gripper.xml"/>'


def scene_xml(name: str) -> str:
    """The task scene ``assets/<name>.xml`` with the shared gripper spliced in.

    ``Task`` compiles from a string, so MuJoCo's own ``<include>`` (which reads files) is
    resolved here by text: the fragment's body replaces the include element.
    """
    assets = resources.files("rlvlmf_jax.envs").joinpath("assets")
    xml = assets.joinpath(f"{name}.xml").read_text()
    fragment = assets.joinpath("sawyer_gripper.xml").read_text()
    body = fragment.split("<mujocoinclude>", 1)[1].rsplit("</mujocoinclude>", 1)[0]
    if _INCLUDE not in xml:
        raise ValueError(f"{name}.xml does not include the gripper")
    return xml.replace(_INCLUDE, body)


class SawyerTask(Task):
    """A MetaWorld task: the gripper conventions above plus a task's objects.

    Subclasses set ``hand_init`` and implement ``_reset_objects``, ``_object_pose``,
    ``_goal``, ``_reward``, ``_progress`` and ``_success_now``.
    """

    horizon = 500
    hidden_groups = (GRIPPER_GROUP,)
    image_size = 64
    vlm_image_size = 300  # the authors' crop for MetaWorld
    hand_init: ClassVar[tuple[float, float, float]]  # fixed start, close to the object
    fixed_initial_states = True
    positions_after_step = True  # MetaWorld runs mj_forward after its substeps

    def __init__(self, scene: str, randomize: bool = False, goal_observable: bool = True):
        """``randomize``: sample object and goal poses from MetaWorld's ranges at every
        reset (evaluation does this) instead of the fixed poses of the paper.
        ``goal_observable``: put the goal in obs[36:39] (the MetaWorld default zeroes it)."""
        super().__init__(scene_xml(scene), n_substeps=N_SUBSTEPS)
        self.randomize = bool(randomize)
        self.goal_observable = bool(goal_observable)
        self._randomized: SawyerTask | None = None
        m = self.mj_model
        self._hand = m.body("hand").id
        self._claws = (m.body("rightclaw").id, m.body("leftclaw").id)
        self._tips = (m.site("rightEndEffector").id, m.site("leftEndEffector").id)

    def evaluation_task(self) -> "SawyerTask":
        """This task with object and goal poses drawn over MetaWorld's ranges: a policy
        trained from the paper's fixed poses is still evaluated on random ones."""
        if self.randomize:
            return self
        if self._randomized is None:
            self._randomized = type(self)(**{**self.constructor_args(), "randomize": True})
        return self._randomized

    def constructor_args(self) -> dict:
        """The arguments that rebuild this task (its evaluation variant keeps them)."""
        return {"randomize": self.randomize, "goal_observable": self.goal_observable}

    # ---------------------------------------------------------------- gripper state
    def hand_pos(self, data: mjx.Data) -> jax.Array:
        return data.xpos[self._hand]

    def tcp(self, data: mjx.Data) -> jax.Array:
        """MetaWorld's tcp_center: midway between the two claw tips."""
        return 0.5 * (data.site_xpos[self._tips[0]] + data.site_xpos[self._tips[1]])

    def gripper_opening(self, data: mjx.Data) -> jax.Array:
        """Claw distance / 0.1 m, clipped to [0, 1] (1 = fully open), as MetaWorld."""
        gap = jnp.linalg.norm(data.xpos[self._claws[0]] - data.xpos[self._claws[1]])
        return jnp.clip(gap / 0.1, 0.0, 1.0)

    @property
    def init_tcp(self) -> np.ndarray:
        return np.asarray(self.hand_init) - np.array([0.0, 0.0, TCP_BELOW_HAND])

    # ---------------------------------------------------------------- brax interface
    @property
    def action_size(self) -> int:
        return 4  # [dx, dy, dz, grip]: three drive the mocap, one both claw motors

    def _reset_data(self, rng: jax.Array) -> mjx.Data:
        data = mjx.make_data(self.mjx_model)
        hand = jnp.asarray(self.hand_init, dtype=data.qpos.dtype)
        qpos = jnp.asarray(self.mj_model.qpos0, dtype=data.qpos.dtype).at[0:3].set(hand)
        mocap_pos = data.mocap_pos.at[0].set(hand)
        qpos, mocap_pos = self._reset_objects(rng, qpos, mocap_pos)
        return data.replace(qpos=qpos, mocap_pos=mocap_pos)

    def _forward_initial(self, data: mjx.Data) -> mjx.Data:
        """Kinematics only: everything reset reports is positions, and it compiles in a
        fraction of a full forward pass (the first step runs one anyway)."""
        return kinematics(self.mjx_model, data)

    def _apply_action(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        target = data.mocap_pos[0] + action[:3] * ACTION_SCALE
        target = jnp.clip(target, HAND_LOW, HAND_HIGH)
        ctrl = jnp.stack([action[3], -action[3]])
        return data.replace(mocap_pos=data.mocap_pos.at[0].set(target), ctrl=ctrl)

    def step(self, state: State, action: jax.Array) -> State:
        """Base step (ending in kinematics, as MetaWorld's ``mj_forward`` after its
        substeps), then frame stacking: the old current frame moves to obs[18:36]."""
        new = super().step(state, action)
        data = new.pipeline_state
        return new.replace(obs=jnp.concatenate([self._frame(data), state.obs[:18],
                                                self._goal_obs(data)]))

    def _frame(self, data: mjx.Data) -> jax.Array:
        """The 18 per-frame values: hand, opening, object pos + quat, empty 2nd object."""
        pos, quat = self._object_pose(data)
        grip = self.gripper_opening(data)[None]
        return jnp.concatenate([self.hand_pos(data), grip, pos, quat, jnp.zeros(7)])

    def _goal_obs(self, data: mjx.Data) -> jax.Array:
        return self._goal(data) * (1.0 if self.goal_observable else 0.0)

    def _observe(self, data: mjx.Data) -> jax.Array:
        frame = self._frame(data)
        return jnp.concatenate([frame, frame, self._goal_obs(data)])

    def _accumulate_success(self, success_so_far: jax.Array, data: mjx.Data) -> jax.Array:
        return jnp.maximum(success_so_far, self._success_now(data).astype(jnp.float32))

    # ---------------------------------------------------------------- per task
    def _reset_objects(
        self, rng: jax.Array, qpos: jax.Array, mocap_pos: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        raise NotImplementedError

    def _object_pose(self, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
        """(xyz, quat) of the task object in MetaWorld's convention for that task."""
        raise NotImplementedError

    def _goal(self, data: mjx.Data) -> jax.Array:
        raise NotImplementedError

    def describe(self) -> dict:
        info = super().describe()
        info.update(randomize=self.randomize, hand_init=list(self.hand_init))
        return info


# -------------------------------------------------------------------- reward helpers
_LONG_TAIL_SCALE = float(np.sqrt(1.0 / 0.1 - 1.0))  # value 0.1 at one margin away


def tolerance(x: jax.Array, upper: float, margin) -> jax.Array:
    """MetaWorld's ``reward_utils.tolerance(x, bounds=(0, upper), margin, 'long_tail')``
    for a non-negative ``x``: 1 inside the bound, 1 / ((d / margin * s)^2 + 1) beyond."""
    d = jnp.maximum(x - upper, 0.0) / jnp.maximum(margin, 1e-6)
    return 1.0 / ((d * _LONG_TAIL_SCALE) ** 2 + 1.0)


def hamacher_product(a: jax.Array, b: jax.Array) -> jax.Array:
    """MetaWorld's fuzzy AND of two values in [0, 1]."""
    denom = a + b - a * b
    return jnp.where(denom > 0, a * b / jnp.where(denom > 0, denom, 1.0), 0.0)


# -------------------------------------------------------------------- expert helpers
def move(current: jax.Array, target: jax.Array, p: float, limit: float = 1.0) -> jax.Array:
    """MetaWorld policies' proportional step toward ``target``, clipped to ``limit``."""
    return jnp.clip((target - current) * p, -limit, limit)


def hand_action(task: SawyerTask, data: mjx.Data, delta: jax.Array, p: float = 25.0) -> jax.Array:
    """xyz action that moves the hand by ``delta``: steers the mocap towards hand + delta.

    MetaWorld's policies steer by the hand alone; steering the mocap to where the hand
    should be also winds the weld back once the hand is blocked (a drawer at its limit),
    so no spring force is left pressing the claws into the handle.
    """
    return move(data.mocap_pos[0], task.hand_pos(data) + delta, p)


def uniform(rng: jax.Array, low, high) -> jax.Array:
    low, high = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
    return jax.random.uniform(rng, low.shape, minval=low, maxval=high)


def grasp_and_carry(
    task: SawyerTask,
    data: mjx.Data,
    obj: jax.Array,
    destination: jax.Array,
    held_opening: float,
    carry_height: float,
    release: jax.Array,
) -> jax.Array:
    """One step of a stateless pick-and-drag expert (MetaWorld's sweep-into style).

    Hover above ``obj`` with the claws open, descend until the claw tips are a little
    below its centre, close, then drag it in the plane towards ``destination``; once
    ``release`` holds, open and rise. ``held_opening`` is the gripper opening (obs[3]) at
    which the closed claws touch the object; ``carry_height`` the claw-tip height while
    dragging. A grasp that closed on nothing opens again.
    """
    tcp, opening = task.tcp(data), task.gripper_opening(data)
    grasp = obj - jnp.array([0.0, 0.0, 0.012])
    xy_err = jnp.linalg.norm((tcp - grasp)[:2])
    z_err = tcp[2] - grasp[2]
    aligned, low = xy_err < 0.012, z_err < 0.006
    held = (opening < held_opening + 0.03) & (opening > held_opening - 0.08)
    held = held & (jnp.linalg.norm(tcp - grasp) < 0.03)
    missed = opening < held_opening - 0.08
    hover = grasp + jnp.array([0.0, 0.0, 0.07])
    # drag at a fixed height: tracking the object's own height would let a held object
    # and the hand climb together
    carry = (destination - obj).at[2].set(carry_height - tcp[2])
    approach = jnp.where(z_err > 0.05, hover - tcp, (hover - tcp).at[:2].set(0.0))
    descend = jnp.where(low, jnp.zeros(3), grasp - tcp)
    delta = jnp.where(held, carry, jnp.where(aligned, descend, approach))
    delta = jnp.where(release, jnp.array([0.0, 0.0, 0.05]), delta)
    close = ~release & ~missed & (held | (aligned & low))
    grip = jnp.where(close, 1.0, -1.0)
    return jnp.concatenate([hand_action(task, data, delta), grip[None]])
