"""Model facts the ray caster needs: geom type ids, visibility, the material guard."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

_G = mujoco.mjtGeom
# Plain ints: pybind's mjtGeom does not compare equal to traced jnp integers.
PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX, MESH = (
    int(_G.mjGEOM_PLANE), int(_G.mjGEOM_SPHERE), int(_G.mjGEOM_CAPSULE),
    int(_G.mjGEOM_ELLIPSOID), int(_G.mjGEOM_CYLINDER), int(_G.mjGEOM_BOX), int(_G.mjGEOM_MESH),
)


def visible_geoms(mj_model: mujoco.MjModel, geomgroup: tuple[bool, ...]) -> np.ndarray:
    """Bool [ngeom]: geoms a ray may hit, by the rule of C ``mj_ray`` and ``mjx.ray``.

    A geom is skipped when its group is hidden, when it has no material and its
    rgba alpha is 0, or when its material's alpha is 0.
    """
    group = np.clip(mj_model.geom_group, 0, mujoco.mjNGROUP - 1)
    vis = np.asarray(geomgroup, bool)[group]
    matid = mj_model.geom_matid
    mat_alpha = mj_model.mat_rgba[np.maximum(matid, 0), 3] if mj_model.nmat else np.ones(len(matid))
    vis &= (matid >= 0) | (mj_model.geom_rgba[:, 3] != 0)
    vis &= (matid < 0) | (mat_alpha != 0)
    return vis


def guard_materials(mx: mjx.Model) -> mjx.Model:
    """Gives a model without materials one dummy material row so ``mjx.ray`` works.

    ``mjx.ray`` evaluates ``m.mat_rgba[m.geom_matid, 3]`` for every geom; with no
    material that gathers from an empty array and fails. Every ``geom_matid`` is
    then -1, so the dummy row never decides anything.
    """
    if mx.mat_rgba.shape[0] > 0:
        return mx
    return mx.replace(mat_rgba=jnp.ones((1, 4), jnp.float32))


def dot3(a: jax.Array, b: jax.Array) -> jax.Array:
    """Dot product of 3-vectors written out (a size-3 reduction would be its own kernel)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
