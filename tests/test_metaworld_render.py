"""What the VLM and the reward model see of the MetaWorld tasks: the scene without the robot.

The authors rendered the Sawyer fully transparent. Here every gripper geom is in group
2 (sweep-into's contact feet in group 3) and the tasks' images leave those groups out.
The check is independent of our renderer's own bookkeeping: MuJoCo's C ray caster
confirms that a gripper geom is in plain view of the task camera at the start, and the
rendered segmentation must then contain the scene's objects but no hidden geom.
"""

from __future__ import annotations

import jax
import mujoco
import numpy as np
import pytest

from rlvlmf_jax import envs

SIZE = 24  # small: the test is about which geoms are hit, not about shading
OBJECT_GEOM = {"drawer-open": "handle", "soccer": "ball", "sweep-into": "objGeom"}


def visible_hidden_geom(task, qpos, mocap) -> int:
    """A hidden geom that a ray from the task camera reaches first (C MuJoCo), or -1."""
    m = task.mj_model
    d = mujoco.MjData(m)
    d.qpos[:], d.mocap_pos[:] = qpos, mocap
    mujoco.mj_forward(m, d)
    cam = m.camera(task.camera).id
    origin, cam_mat = d.cam_xpos[cam], d.cam_xmat[cam].reshape(3, 3)
    half_fov = np.deg2rad(m.cam_fovy[cam]) / 2
    hidden = np.flatnonzero(np.isin(m.geom_group, task.hidden_groups))
    geomid = np.zeros(1, np.int32)
    for g in hidden:
        vec = d.geom_xpos[g] - origin
        local = cam_mat.T @ vec  # camera looks along -z
        in_frame = local[2] < 0 and np.all(np.abs(local[:2] / -local[2]) < np.tan(half_fov))
        if in_frame and mujoco.mj_ray(m, d, origin, vec, None, 1, -1, geomid) > 0:
            if geomid[0] in hidden:
                return int(geomid[0])
    return -1


@pytest.mark.parametrize("name", ("drawer-open", "soccer", "sweep-into"))
def test_hidden_geoms_absent_from_images(name):
    task = envs.make(name)
    state = jax.jit(task.reset)(jax.random.key(0))
    d = state.pipeline_state
    seen = visible_hidden_geom(task, np.asarray(d.qpos), np.asarray(d.mocap_pos))
    assert seen >= 0, "no gripper geom in view: the test would prove nothing"

    renderer = task.renderer(SIZE, shadows=False)
    seg = np.asarray(renderer.render(task.frame_data(task.frame_state(state))).segmentation)
    hit = set(np.unique(seg)) - {-1}
    hidden = set(np.flatnonzero(np.isin(task.mj_model.geom_group, task.hidden_groups)))
    assert not hit & hidden, f"hidden geoms {hit & hidden} in the image"
    assert task.mj_model.geom(OBJECT_GEOM[name]).id in hit, "the task object is not in view"
    assert task.mj_model.geom_group[seen] == 2
