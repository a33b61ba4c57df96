"""MetaWorld v2 Drawer Open in MJX: pull the drawer out by its handle.

MetaWorld's layout: the cabinet at (0, 0.9, 0) (randomised: x in [-0.1, 0.1]), the drawer
sliding out along -y by up to 0.16 m. MetaWorld's handle point is the drawer's centre of
mass + (0, -0.16, 0); its target is the cabinet position + (0, -0.36, 0.09), and the task
succeeds when the handle point is within 0.03 m of the target. In this scene the handle
point is 2 cm in front of the handle bar, so success means the drawer is pulled out by at
least 0.15 m of its 0.16 m travel. GT progress, as the paper: the distance the drawer has
been pulled out (metres, 0 to 0.16).

The paper starts the gripper close to the object: here the hand starts over the handle
with its rear claw just behind the bar, so lowering it hooks the bar. The object
quaternion in the observation is the drawer's ``xquat`` (w, x, y, z), as MetaWorld's.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.base import State

from mujoco import mjx
from rlvlmf_jax.envs import sawyer

CABINET_INIT = (0.0, 0.9, 0.0)
CABINET_X_RANGE = (-0.1, 0.1)
HANDLE_OFFSET = (0.0, -0.16, 0.0)  # MetaWorld: handle point = drawer COM + this
TARGET_OFFSET = (0.0, -0.36, 0.09)  # MetaWorld: target = cabinet + (0, -0.16 - 0.2, 0.09)
MAX_DIST = 0.2  # MetaWorld's maxDist, the margin of its opening reward
SUCCESS_RADIUS = 0.03


def default_config() -> dict[str, Any]:
    """Constructor arguments of `DrawerOpen` and their defaults."""
    return {"randomize": False, "goal_observable": True}


class DrawerOpen(sawyer.SawyerTask):
    name = "drawer-open"
    goal = "to open the drawer"
    camera = "drawer"
    success_rule = (
        "MetaWorld v2: the handle point within 0.03 m of the target 0.2 m in front of the "
        "closed handle (here: the drawer pulled out at least 0.15 of its 0.16 m)"
    )
    hand_init = (0.0, 0.72, 0.17)

    def __init__(self, randomize: bool = False, goal_observable: bool = True):
        super().__init__("drawer_open", randomize=randomize, goal_observable=goal_observable)
        m = self.mj_model
        self._link = m.body("drawer_link").id
        self._slide = int(m.jnt_qposadr[m.joint("goal_slidey").id])
        self._drawer_x = int(m.jnt_qposadr[m.joint("drawer_x").id])

    def cabinet_pos(self, data: mjx.Data) -> jax.Array:
        return data.mocap_pos[1]

    def handle_pos(self, data: mjx.Data) -> jax.Array:
        """MetaWorld's handle point: the drawer's centre of mass + (0, -0.16, 0)."""
        return data.xipos[self._link] + jnp.asarray(HANDLE_OFFSET)

    def pulled_out(self, data: mjx.Data) -> jax.Array:
        return -data.qpos[self._slide]

    def _reset_objects(self, rng, qpos, mocap_pos):
        cabinet = jnp.asarray(CABINET_INIT)
        if self.randomize:
            cabinet = cabinet.at[0].set(sawyer.uniform(rng, *CABINET_X_RANGE))
        # the drawer is not the cabinet's child (see the scene): its x joint follows
        qpos = qpos.at[self._drawer_x].set(cabinet[0] - CABINET_INIT[0])
        return qpos, mocap_pos.at[1].set(cabinet)

    def _object_pose(self, data):
        return self.handle_pos(data), data.xquat[self._link]

    def _goal(self, data):
        return self.cabinet_pos(data) + jnp.asarray(TARGET_OFFSET)

    def _progress(self, data):
        return self.pulled_out(data)

    def _success_now(self, data):
        return jnp.linalg.norm(self.handle_pos(data) - self._goal(data)) <= SUCCESS_RADIUS

    def _reward(self, data, action):
        """MetaWorld v2's drawer-open reward, exactly: 5 x (caging + opening) in [0, 10].

        Opening: tolerance of the handle-target distance (bound 0.02, margin 0.2).
        Caging: tolerance of the (x3, x3, x1)-weighted hand-handle distance, with its
        margin the same distance at the start of the episode (hand at ``hand_init``).
        """
        del action
        handle, target = self.handle_pos(data), self._goal(data)
        opening = sawyer.tolerance(jnp.linalg.norm(handle - target), 0.02, MAX_DIST)
        scale = jnp.array([3.0, 3.0, 1.0])
        handle_init = target + jnp.array([0.0, MAX_DIST, 0.0])
        margin = jnp.linalg.norm((handle_init - jnp.asarray(self.init_tcp)) * scale)
        gripper_error = jnp.linalg.norm((handle - self.hand_pos(data)) * scale)
        caging = sawyer.tolerance(gripper_error, 0.01, margin)
        return 5.0 * (caging + opening)


def expert_policy(task: DrawerOpen, state: State) -> jax.Array:
    """Scripted expert (MetaWorld's drawer-open policy, made robust): claws open, move
    over the handle point, lower the hand until the rear claw is behind the bar, pull
    along -y until the handle point is just inside the success radius, hold.

    Stateless, so it runs under jit and vmap. The hand counts as hooked while it is low
    and within a band around the handle point (it leads the bar by about a centimetre
    while pulling); anywhere else it first rises to clear the handle, then moves over.
    """
    d = state.pipeline_state
    hand, handle, target = task.hand_pos(d), task.handle_pos(d), task._goal(d)
    hook = handle + jnp.array([0.0, 0.0, -0.02])  # MetaWorld's "drop down" point
    above = handle + jnp.array([0.0, 0.0, 0.08])
    rel = hand - hook
    low = rel[2] < 0.025
    hooked = low & (jnp.abs(rel[0]) < 0.03) & (rel[1] > -0.04) & (rel[1] < 0.012)
    aligned = (jnp.abs(rel[0]) < 0.01) & (jnp.abs(rel[1]) < 0.008)
    # pull until the handle point is 2.3 cm short of the target: inside the success
    # radius, 3 mm before the joint limit; then hold
    pull = (hook - hand).at[1].set(target[1] + 0.023 - handle[1])
    delta = jnp.where(
        hooked,
        pull,
        jnp.where(
            aligned,
            hook - hand,
            jnp.where(low, (above - hand).at[:2].set(0.0), above - hand),
        ),
    )
    return jnp.concatenate([sawyer.hand_action(task, d, delta), jnp.array([-1.0])])
