"""MetaWorld v2 Sweep Into in MJX: get the green cube into the hole in the table.

MetaWorld's layout: the cube starts at (0, 0.6, 0.02) (randomised: x in [-0.1, 0.1],
y in [0.6, 0.7], at least 0.15 m from the hole in the plane), the hole is fixed at
(0, 0.84). Success, as MetaWorld: the cube's centre within 0.05 m of the hole centre
(MetaWorld puts the target at the cube's own height, so the distance is in the plane).
GT progress, as the paper: -(that distance).

The paper starts the gripper close to the object: here the claws start open, straddling
the cube, 5 cm above it. The cube never rotates (MetaWorld's does not either, see the
scene), so its quaternion in the observation is the identity in scipy's (x, y, z, w)
order, as MetaWorld's sweep-into observation.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.base import State

from mujoco import mjx
from rlvlmf_jax.envs import sawyer

CUBE_INIT = (0.0, 0.6, 0.02)
CUBE_LOW, CUBE_HIGH = (-0.1, 0.6), (0.1, 0.7)
HOLE = (0.0, 0.84, 0.02)
MIN_SEPARATION = 0.15
SUCCESS_RADIUS = 0.05
CUBE_HALF = 0.02


def default_config() -> dict[str, Any]:
    """Constructor arguments of `SweepInto` and their defaults."""
    return {"randomize": False, "goal_observable": True}


class SweepInto(sawyer.SawyerTask):
    name = "sweep-into"
    goal = "to minimize the distance between the green cube and the hole"
    camera = "sweep"
    hidden_groups = (sawyer.GRIPPER_GROUP, 3)  # group 3: the cube's contact feet
    success_rule = "the cube's centre within 0.05 m of the hole centre in the plane (MetaWorld v2)"
    hand_init = (0.0, 0.6, 0.13)

    def __init__(self, randomize: bool = False, goal_observable: bool = True):
        super().__init__("sweep_into", randomize=randomize, goal_observable=goal_observable)
        m = self.mj_model
        self._cube = m.body("obj").id
        self._qadr = int(m.jnt_qposadr[m.joint("obj_x").id])

    def cube_pos(self, data: mjx.Data) -> jax.Array:
        return data.xpos[self._cube]

    def hole_distance(self, data: mjx.Data) -> jax.Array:
        return jnp.linalg.norm((self.cube_pos(data) - jnp.asarray(HOLE))[:2])

    def _reset_objects(self, rng, qpos, mocap_pos):
        if self.randomize:
            xy = _far_from_hole(rng)
            offset = xy - jnp.asarray(CUBE_INIT[:2])
            qpos = qpos.at[self._qadr : self._qadr + 2].set(offset)
        return qpos, mocap_pos

    def _object_pose(self, data):
        return self.cube_pos(data), jnp.array([0.0, 0.0, 0.0, 1.0])

    def _goal(self, data):
        return jnp.asarray(HOLE)

    def _progress(self, data):
        return -self.hole_distance(data)

    def _success_now(self, data):
        return self.hole_distance(data) <= SUCCESS_RADIUS

    def _reward(self, data, action):
        """MetaWorld v2's sweep-into reward shape in [0, 10]: 2 x reach + 6 x (reach AND
        in-place), 10 on success. Reach stands in for MetaWorld's pad-caging term, and
        the margins are the nominal start distances (MetaWorld's are per episode)."""
        del action
        cube = self.cube_pos(data)
        in_place_margin = jnp.linalg.norm(jnp.asarray(CUBE_INIT) - jnp.asarray(HOLE))
        in_place = sawyer.tolerance(self.hole_distance(data), SUCCESS_RADIUS, in_place_margin)
        reach_margin = jnp.linalg.norm(jnp.asarray(CUBE_INIT) - jnp.asarray(self.init_tcp))
        reach = sawyer.tolerance(jnp.linalg.norm(self.tcp(data) - cube), 0.02, reach_margin)
        reward = 2.0 * reach + 6.0 * sawyer.hamacher_product(reach, in_place)
        return jnp.where(self.hole_distance(data) < SUCCESS_RADIUS, 10.0, reward)


def _far_from_hole(rng: jax.Array, tries: int = 16) -> jax.Array:
    """MetaWorld's rejection sampling of the cube start (>= 0.15 m from the hole), with a
    fixed number of tries; the first acceptable sample wins."""
    xys = jax.vmap(lambda k: sawyer.uniform(k, CUBE_LOW, CUBE_HIGH))(jax.random.split(rng, tries))
    ok = jnp.linalg.norm(xys - jnp.asarray(HOLE[:2]), axis=-1) >= MIN_SEPARATION
    return xys[jnp.argmax(ok)]


def expert_policy(task: SweepInto, state: State) -> jax.Array:
    """Scripted expert (MetaWorld's sweep-into policy: grasp and drag): close the claws
    on the cube, drag it over the hole centre, let it drop.

    Stateless, so it runs under jit and vmap.
    """
    d = state.pipeline_state
    cube = task.cube_pos(d)
    hole = jnp.asarray(HOLE)
    release = task.hole_distance(d) < 0.01
    held_opening = 2 * (CUBE_HALF + 0.008) / 0.1
    return sawyer.grasp_and_carry(task, d, cube, hole, held_opening, CUBE_INIT[2] - 0.012, release)
