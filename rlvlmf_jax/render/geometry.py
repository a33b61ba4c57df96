"""Static per-geom tables of a model, visibility, and surface normals at a hit.

Normals are computed after the ray cast, for the winning geom only: its pose,
size and type are gathered by id from small per-geom tables, so the per-pixel
cost is a handful of arithmetic operations whatever the number of geoms.
"""

from __future__ import annotations

from typing import NamedTuple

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


class GeomTable(NamedTuple):
    """Static per-geom data (numpy [ngeom, ...], built once per renderer) used after a hit."""

    kind: np.ndarray  # [ngeom] int32, mjtGeom type
    round_h: np.ndarray  # [ngeom] f32, half-length of the axis segment round normals start from
    round_scale: np.ndarray  # [ngeom, 3] f32, 1/size^2 for ellipsoids, else 1
    box_size: np.ndarray  # [ngeom, 3] f32, half-sizes (1 where not a box, to stay finite)
    cyl_size: np.ndarray  # [ngeom, 2] f32, (radius, half-length), 1 where not a cylinder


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


def geom_table(mj_model: mujoco.MjModel) -> GeomTable:
    """Builds the static per-geom tables of ``mj_model``."""
    kind = mj_model.geom_type.astype(np.int32)
    size = mj_model.geom_size.astype(np.float64)
    is_ell, is_box, is_cyl = kind == ELLIPSOID, kind == BOX, kind == CYLINDER
    round_h = np.where((kind == CAPSULE) | is_cyl, size[:, 1], 0.0)
    round_scale = np.where(is_ell[:, None], 1.0 / np.maximum(size, 1e-12) ** 2, 1.0)
    box_size = np.where(is_box[:, None], np.maximum(size, 1e-12), 1.0)
    cyl_size = np.where(is_cyl[:, None], size[:, :2], 1.0)
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    return GeomTable(kind, f32(round_h), f32(round_scale), f32(box_size), f32(cyl_size))


def guard_materials(mx: mjx.Model) -> mjx.Model:
    """Gives a model without materials one dummy material row so ``mjx.ray`` works.

    ``mjx.ray`` evaluates ``m.mat_rgba[m.geom_matid, 3]`` for every geom; with no
    material that gathers from an empty array and fails. Every ``geom_matid`` is
    then -1, so the dummy row never decides anything.
    """
    if mx.mat_rgba.shape[0] > 0:
        return mx
    return mx.replace(mat_rgba=jnp.ones((1, 4), jnp.float32))


def world_normal(
    d: mjx.Data, table: GeomTable, gid: jax.Array, hit: jax.Array, vec: jax.Array
) -> jax.Array:
    """Unit world-frame surface normal at ``hit`` on geom ``gid``, facing the ray.

    The hit point is taken into the geom's frame, the normal found by type, and
    rotated back. Per type, in the local frame ``p``:
    plane ``e_z``; sphere ``p``; ellipsoid ``p / size^2``; capsule ``p`` minus its
    projection on the axis segment ``|z| <= h``; cylinder side ``(p_x, p_y, 0)`` or
    cap ``sign(p_z) e_z``, whichever surface ``p`` lies closer to; box the face
    axis of largest ``|p_i| / size_i``. Meshes (whose triangle ``mjx.ray`` does not
    report) get ``-vec``: lit as if facing the camera. Background pixels (gid -1)
    get a harmless value that the caller discards.
    """
    g = jnp.maximum(gid, 0)
    rot = d.geom_xmat[g]
    dp = hit - d.geom_xpos[g]
    p = rot[0] * dp[0] + rot[1] * dp[1] + rot[2] * dp[2]  # R^T dp
    kind = jnp.asarray(table.kind)[g]
    h = jnp.asarray(table.round_h)[g]
    ez = jnp.array([0.0, 0.0, 1.0], jnp.float32)
    n_round = (p - jnp.clip(p[2], -h, h) * ez) * jnp.asarray(table.round_scale)[g]
    q = jnp.abs(p) / jnp.asarray(table.box_size)[g]
    n_box = jnp.where(q >= jnp.maximum(jnp.maximum(q[0], q[1]), q[2]), jnp.sign(p), 0.0)
    cs = jnp.asarray(table.cyl_size)[g]
    on_cap = jnp.abs(jnp.abs(p[2]) - cs[1]) < jnp.abs(jnp.sqrt(p[0] ** 2 + p[1] ** 2) - cs[0])
    n = jnp.where(kind == BOX, n_box, n_round)
    n = jnp.where((kind == CYLINDER) & on_cap, jnp.sign(p[2]) * ez, n)
    n = jnp.where(kind == PLANE, ez, n)
    n = rot[:, 0] * n[0] + rot[:, 1] * n[1] + rot[:, 2] * n[2]  # R n
    n = jnp.where(kind == MESH, -vec, n)
    n = n * jax.lax.rsqrt(jnp.maximum(dot3(n, n), 1e-24))
    return jnp.where(dot3(n, vec) > 0, -n, n)


def dot3(a: jax.Array, b: jax.Array) -> jax.Array:
    """Dot product of 3-vectors written out (a size-3 reduction would be its own kernel)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
