"""Ray casting against every visible geom of a scene: nearest distance and geom id.

Why not ``mujoco.mjx.ray`` alone: it has no cylinder test (its ``_RAY_FUNC``
table lacks one), it fails on a model without materials (it indexes the empty
``m.mat_rgba``), and its vmapped matrix products and six divisions per box cost
about 1.8x the fused arithmetic below (CPU, CartPole, same hits on every pixel).
So primitives (plane, sphere, capsule, ellipsoid, cylinder, box) are intersected
here with the exact conventions of MuJoCo's C ``mj_ray`` -- planes are hit from
their front side only and inside finite ``size``; a ray starting inside a closed
geom reports the exit point -- and ``mjx.ray`` is kept for meshes only, on a model
copy whose other geoms it skips.

Visibility follows ``mj_ray`` too (``geometry.visible_geoms``): hidden groups and
alpha-0 geoms (alpha of the material if the geom has one) are never hit, so they
are neither seen nor cast shadows.

All functions below act on one ray and the ``n`` geoms of one type, written as
elementwise arithmetic on components so XLA fuses a whole ray cast into one loop;
``cast`` is meant to be vmapped over rays with whatever input is shared (the
camera origin, the light direction) left unbatched, which keeps the per-geom
transforms of that input out of the per-ray work.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from rlvlmf_jax.render import geometry as geo

_INF = float("inf")
_MINVAL = float(mujoco.mjMINVAL)


def _quad_roots(a, b, c):
    """Non-negative roots of ``a t^2 + 2 b t + c = 0`` (near, far), inf where none."""
    det = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(det, 0.0))
    ok = (det >= _MINVAL) & (a > _MINVAL)
    inv_a = 1.0 / jnp.where(ok, a, 1.0)
    t0, t1 = (-b - sq) * inv_a, (-b + sq) * inv_a
    return jnp.where(ok & (t0 >= 0), t0, _INF), jnp.where(ok & (t1 >= 0), t1, _INF)


def _first(t0, t1):
    """The near root if it is in front of the ray, else the far one (``mj_ray``'s rule)."""
    return jnp.where(jnp.isinf(t0), t1, t0)


def ray_plane(size, p, v):
    """Plane z = 0 of the local frame, front side (local -z travel) only.

    ``size[..., :2]`` are half-extents, <= 0 for an infinite direction; passed here
    already replaced by ``inf`` (see ``Scene``) so no test is a constant.
    """
    vz = v[..., 2]
    front = vz <= -_MINVAL
    t = -p[..., 2] / jnp.where(front, vz, -1.0)
    x, y = p[..., 0] + t * v[..., 0], p[..., 1] + t * v[..., 1]
    ok = front & (t >= 0) & (jnp.abs(x) <= size[..., 0]) & (jnp.abs(y) <= size[..., 1])
    return jnp.where(ok, t, _INF)


def ray_sphere(size, p, v):
    """Sphere of radius ``size[..., 0]`` at the local origin."""
    r = size[..., 0]
    a = v[..., 0] ** 2 + v[..., 1] ** 2 + v[..., 2] ** 2
    b = p[..., 0] * v[..., 0] + p[..., 1] * v[..., 1] + p[..., 2] * v[..., 2]
    c = p[..., 0] ** 2 + p[..., 1] ** 2 + p[..., 2] ** 2 - r * r
    return _first(*_quad_roots(a, b, c))


def ray_ellipsoid(inv_size2, p, v):
    """Ellipsoid ``sum(x_i^2 / size_i^2) = 1``; takes ``1 / size^2`` (see ``Scene``)."""
    s = inv_size2
    a = (s * v * v).sum(-1)
    b = (s * v * p).sum(-1)
    c = (s * p * p).sum(-1) - 1.0
    return _first(*_quad_roots(a, b, c))


def _ray_tube(r, h, p, v):
    """Round side of a z-aligned cylinder, radius r, clipped to |z| <= h (nearest valid)."""
    px, py, pz = p[..., 0], p[..., 1], p[..., 2]
    vx, vy, vz = v[..., 0], v[..., 1], v[..., 2]
    t0, t1 = _quad_roots(vx * vx + vy * vy, vx * px + vy * py, px * px + py * py - r * r)
    t0 = jnp.where(jnp.abs(pz + t0 * vz) <= h, t0, _INF)
    t1 = jnp.where(jnp.abs(pz + t1 * vz) <= h, t1, _INF)
    return jnp.minimum(t0, t1)


def ray_capsule(size, p, v):
    """Capsule: a tube of radius ``size[0]``, half-length ``size[1]``, two half-sphere caps."""
    r, h = size[..., 0], size[..., 1]
    t = _ray_tube(r, h, p, v)
    a = v[..., 0] ** 2 + v[..., 1] ** 2 + v[..., 2] ** 2
    bxy = p[..., 0] * v[..., 0] + p[..., 1] * v[..., 1]
    cxy = p[..., 0] ** 2 + p[..., 1] ** 2 - r * r
    for side in (1.0, -1.0):
        dz = p[..., 2] - side * h
        for tc in _quad_roots(a, bxy + dz * v[..., 2], cxy + dz * dz):
            on_cap = side * (p[..., 2] + tc * v[..., 2]) >= h
            t = jnp.minimum(t, jnp.where(on_cap, tc, _INF))
    return t


def ray_cylinder(size, p, v):
    """Cylinder of radius ``size[0]``, half-length ``size[1]``: tube plus two flat caps.

    ``mjx.ray`` has no cylinder routine; this mirrors MuJoCo C's ``ray_cylinder``.
    """
    r, h = size[..., 0], size[..., 1]
    t = _ray_tube(r, h, p, v)
    vz = v[..., 2]
    vz_ok = jnp.abs(vz) > _MINVAL
    inv_vz = 1.0 / jnp.where(vz_ok, vz, 1.0)
    for side in (1.0, -1.0):
        tc = (side * h - p[..., 2]) * inv_vz
        x, y = p[..., 0] + tc * v[..., 0], p[..., 1] + tc * v[..., 1]
        ok = vz_ok & (tc >= 0) & (x * x + y * y <= r * r)
        t = jnp.minimum(t, jnp.where(ok, tc, _INF))
    return t


def ray_box(size, p, v):
    """Box with half-sizes ``size``, by slabs: entry point, or exit if the ray starts inside."""
    safe_v = jnp.where(jnp.abs(v) > _MINVAL, v, _MINVAL)
    inv = 1.0 / safe_v
    t1, t2 = (-size - p) * inv, (size - p) * inv
    t_near = jnp.max(jnp.minimum(t1, t2), axis=-1)
    t_far = jnp.min(jnp.maximum(t1, t2), axis=-1)
    ok = (t_far >= t_near) & (t_far >= 0)
    return jnp.where(ok, jnp.where(t_near >= 0, t_near, t_far), _INF)


_RAY_FN = {
    geo.PLANE: ray_plane,
    geo.SPHERE: ray_sphere,
    geo.CAPSULE: ray_capsule,
    geo.ELLIPSOID: ray_ellipsoid,
    geo.CYLINDER: ray_cylinder,
    geo.BOX: ray_box,
}


class Scene:
    """Static description of what rays can hit: visible geom ids and sizes per type.

    ``groups`` holds ``(type, geom ids, size table)`` for each primitive type present;
    the size table is the model's ``geom_size`` except for planes (unbounded
    extents as inf) and ellipsoids (``1 / size^2``).

    Built once per renderer from the ``MjModel``; holds numpy arrays only (plus an
    MJX model copy for meshes), so it is closed over as compile-time structure.
    """

    def __init__(self, mj_model: mujoco.MjModel, geomgroup: tuple[bool, ...]):
        vis = geo.visible_geoms(mj_model, geomgroup)
        kind = mj_model.geom_type
        self.groups: list[tuple[int, np.ndarray, np.ndarray]] = []
        for k in _RAY_FN:
            ids = np.nonzero(vis & (kind == k))[0].astype(np.int32)
            if ids.size:
                size = mj_model.geom_size[ids].astype(np.float32)
                if k == geo.PLANE:  # <= 0 means unbounded: make the test a plain compare
                    size = np.where(size > 0, size, np.inf).astype(np.float32)
                if k == geo.ELLIPSOID:  # what the test needs, not divided per ray
                    size = (1.0 / size.astype(np.float64) ** 2).astype(np.float32)
                self.groups.append((k, ids, size))
        self.ids = np.concatenate([g[1] for g in self.groups] or [np.zeros(0, np.int32)])
        self.geomgroup = geomgroup
        meshes = vis & (kind == geo.MESH)
        self.mesh_model = None
        if meshes.any():
            # mjx.ray skips geom types it has no routine for (hfield): relabelling every
            # non-mesh geom as one leaves mjx.ray the meshes only. Relies on mjx.ray's
            # per-type dispatch (mujoco.mjx._src.ray._RAY_FUNC); checked in the tests.
            mx = geo.guard_materials(mjx.put_model(mj_model))
            gtype = np.where(meshes, geo.MESH, int(mujoco.mjtGeom.mjGEOM_HFIELD))
            self.mesh_model = mx.replace(geom_type=gtype.astype(mx.geom_type.dtype))


class Frame(NamedTuple):
    """Per-image poses of the scene's geoms, by type group (computed once per image)."""

    rot: tuple  # per group [n, 3, 3]
    pos: tuple  # per group [n, 3]
    size: tuple  # per group [n, 3], behind an optimization barrier


def frame(scene: Scene, d: mjx.Data) -> Frame:
    """Gathers the groups' poses from ``d``; sizes go behind an optimization barrier.

    The barrier keeps XLA from constant-folding tests on model constants once they
    are broadcast to every ray (seconds of compile time per 100k rays otherwise).
    """
    sizes = jax.lax.optimization_barrier(tuple(jnp.asarray(g[2]) for g in scene.groups))
    return Frame(
        tuple(d.geom_xmat[g[1]] for g in scene.groups),
        tuple(d.geom_xpos[g[1]] for g in scene.groups),
        sizes,
    )


def _to_local(rot, pos, pnt, vec):
    """``R^T (pnt - pos)`` and ``R^T vec`` for n geoms, as fusable elementwise sums."""
    dp = pnt - pos
    lp = rot[:, 0, :] * dp[:, 0:1] + rot[:, 1, :] * dp[:, 1:2] + rot[:, 2, :] * dp[:, 2:3]
    lv = rot[:, 0, :] * vec[0] + rot[:, 1, :] * vec[1] + rot[:, 2, :] * vec[2]
    return lp, lv


def cast(scene: Scene, fr: Frame, d: mjx.Data, pnt: jax.Array, vec: jax.Array):
    """Nearest hit of one ray: (distance, inf if none; geom id int32, -1 if none)."""
    dists = []
    for (k, _, _), rot, pos, size in zip(scene.groups, fr.rot, fr.pos, fr.size):
        lp, lv = _to_local(rot, pos, pnt, vec)
        dists.append(_RAY_FN[k](size, lp, lv))
    if dists:
        dists = jnp.concatenate(dists)
        best = jnp.argmin(dists)
        dist, gid = dists[best], jnp.asarray(scene.ids)[best]
    else:
        dist, gid = jnp.float32(_INF), jnp.int32(-1)
    if scene.mesh_model is not None:
        md, mid = mjx.ray(scene.mesh_model, d, pnt, vec, geomgroup=scene.geomgroup)
        closer = (mid >= 0) & (md < dist)
        dist, gid = jnp.where(closer, md, dist), jnp.where(closer, mid, gid)
    gid = jnp.where(jnp.isinf(dist), -1, gid)
    return dist.astype(jnp.float32), gid.astype(jnp.int32)
