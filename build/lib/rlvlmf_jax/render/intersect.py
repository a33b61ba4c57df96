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

Why the code is shaped like this (GPU speed): every function below works on the
scalar components of one ray, and ``cast`` unrolls a Python loop over the
visible geoms keeping a running nearest hit with ``where``. Everything is then
elementwise per ray -- no reductions, no concatenation, no matrix products --
so XLA fuses a whole cast into one kernel instead of materialising per-geom
intermediates between kernels. Sizes are Python floats: tests that a size makes
constant (an unbounded plane) are left out at trace time. ``cast`` is meant to
be vmapped over rays with whatever input is shared (the camera origin, the light
direction) left unbatched, which keeps the per-geom transforms of that input out
of the per-ray work. Rays must have unit direction (the sphere and cap tests
use ``|v| = 1``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from rlvlmf_jax.render import geometry as geo

_INF = float("inf")
_MINVAL = float(mujoco.mjMINVAL)


Vec = tuple  # three scalar jax arrays (x, y, z)


def _quad_roots(a, b, c):
    """Non-negative roots of ``a t^2 + 2 b t + c = 0`` (near, far), inf where none.

    ``a`` may be the Python float 1.0 (unit direction), which saves a division.
    """
    det = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(det, 0.0))
    if isinstance(a, float):
        ok = det >= _MINVAL
        t0, t1 = (-b - sq) / a, (-b + sq) / a
    else:
        ok = (det >= _MINVAL) & (a > _MINVAL)
        inv_a = 1.0 / jnp.where(ok, a, 1.0)
        t0, t1 = (-b - sq) * inv_a, (-b + sq) * inv_a
    return jnp.where(ok & (t0 >= 0), t0, _INF), jnp.where(ok & (t1 >= 0), t1, _INF)


def _first(t0, t1):
    """The near root if it is in front of the ray, else the far one (``mj_ray``'s rule)."""
    return jnp.where(jnp.isinf(t0), t1, t0)


def ray_plane(size, p: Vec, v: Vec):
    """Plane z = 0 of the local frame, hit from its front (local -z travel) only,
    inside the half-extents ``size[:2]`` (<= 0: unbounded, no test)."""
    front = v[2] <= -_MINVAL
    t = -p[2] / jnp.where(front, v[2], -1.0)
    ok = front & (t >= 0)
    for i in (0, 1):
        if size[i] > 0:
            ok &= jnp.abs(p[i] + t * v[i]) <= size[i]
    return jnp.where(ok, t, _INF)


def ray_sphere(size, p: Vec, v: Vec):
    """Sphere of radius ``size[0]`` at the local origin."""
    b = p[0] * v[0] + p[1] * v[1] + p[2] * v[2]
    c = p[0] * p[0] + p[1] * p[1] + p[2] * p[2] - size[0] ** 2
    return _first(*_quad_roots(1.0, b, c))


def ray_ellipsoid(size, p: Vec, v: Vec):
    """Ellipsoid ``sum(x_i^2 / size_i^2) = 1``."""
    s = [1.0 / size[i] ** 2 for i in range(3)]
    a = s[0] * v[0] * v[0] + s[1] * v[1] * v[1] + s[2] * v[2] * v[2]
    b = s[0] * v[0] * p[0] + s[1] * v[1] * p[1] + s[2] * v[2] * p[2]
    c = s[0] * p[0] * p[0] + s[1] * p[1] * p[1] + s[2] * p[2] * p[2] - 1.0
    return _first(*_quad_roots(a, b, c))


def _ray_tube(r, h, p: Vec, v: Vec):
    """Round side of a z-aligned cylinder, radius r, clipped to |z| <= h (nearest valid)."""
    a = v[0] * v[0] + v[1] * v[1]
    b = v[0] * p[0] + v[1] * p[1]
    c = p[0] * p[0] + p[1] * p[1] - r * r
    t0, t1 = _quad_roots(a, b, c)
    t0 = jnp.where(jnp.abs(p[2] + t0 * v[2]) <= h, t0, _INF)
    t1 = jnp.where(jnp.abs(p[2] + t1 * v[2]) <= h, t1, _INF)
    return jnp.minimum(t0, t1)


def ray_capsule(size, p: Vec, v: Vec):
    """Capsule: a tube of radius ``size[0]``, half-length ``size[1]``, two half-sphere caps."""
    r, h = size[0], size[1]
    t = _ray_tube(r, h, p, v)
    bxy = p[0] * v[0] + p[1] * v[1]
    cxy = p[0] * p[0] + p[1] * p[1] - r * r
    for side in (1.0, -1.0):
        dz = p[2] - side * h
        for tc in _quad_roots(1.0, bxy + dz * v[2], cxy + dz * dz):
            on_cap = side * (p[2] + tc * v[2]) >= h
            t = jnp.minimum(t, jnp.where(on_cap, tc, _INF))
    return t


def ray_cylinder(size, p: Vec, v: Vec):
    """Cylinder of radius ``size[0]``, half-length ``size[1]``: tube plus two flat caps.

    ``mjx.ray`` has no cylinder routine; this mirrors MuJoCo C's ``ray_cylinder``.
    """
    r, h = size[0], size[1]
    t = _ray_tube(r, h, p, v)
    vz_ok = jnp.abs(v[2]) > _MINVAL
    inv_vz = 1.0 / jnp.where(vz_ok, v[2], 1.0)
    for side in (1.0, -1.0):
        tc = (side * h - p[2]) * inv_vz
        x, y = p[0] + tc * v[0], p[1] + tc * v[1]
        ok = vz_ok & (tc >= 0) & (x * x + y * y <= r * r)
        t = jnp.minimum(t, jnp.where(ok, tc, _INF))
    return t


def ray_box(size, p: Vec, v: Vec):
    """Box with half-sizes ``size``, by slabs: entry point, or exit if the ray starts inside."""
    t_near, t_far = -_INF, _INF
    for i in range(3):
        inv = 1.0 / jnp.where(jnp.abs(v[i]) > _MINVAL, v[i], _MINVAL)
        t1, t2 = (-size[i] - p[i]) * inv, (size[i] - p[i]) * inv
        t_near = jnp.maximum(t_near, jnp.minimum(t1, t2))
        t_far = jnp.minimum(t_far, jnp.maximum(t1, t2))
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


def normal_plane(size, p: Vec) -> Vec:
    return (0.0, 0.0, 1.0)


def normal_sphere(size, p: Vec) -> Vec:
    return p


def normal_capsule(size, p: Vec) -> Vec:
    """Away from the nearest point of the axis segment |z| <= h."""
    h = size[1]
    return (p[0], p[1], p[2] - jnp.clip(p[2], -h, h))


def normal_ellipsoid(size, p: Vec) -> Vec:
    """Gradient of sum(x_i^2 / size_i^2)."""
    return tuple(p[i] * (1.0 / size[i] ** 2) for i in range(3))


def normal_cylinder(size, p: Vec) -> Vec:
    """Side (p_x, p_y, 0) or cap sign(p_z) e_z, whichever surface p lies closer to."""
    r, h = size[0], size[1]
    side_err = jnp.abs(p[0] * p[0] + p[1] * p[1] - r * r) * (0.5 / r)  # ~ |rho - r|
    on_cap = jnp.abs(jnp.abs(p[2]) - h) < side_err
    zero = jnp.zeros_like(p[0])
    return (jnp.where(on_cap, zero, p[0]), jnp.where(on_cap, zero, p[1]),
            jnp.where(on_cap, jnp.sign(p[2]), zero))


def normal_box(size, p: Vec) -> Vec:
    """The face axis of largest |p_i| / size_i."""
    q = [jnp.abs(p[i]) * (1.0 / size[i]) for i in range(3)]
    q_max = jnp.maximum(jnp.maximum(q[0], q[1]), q[2])
    return tuple(jnp.where(q[i] >= q_max, jnp.sign(p[i]), 0.0) for i in range(3))


# Local-frame (unnormalised) outward normal at a surface point, by type.
_NORMAL_FN = {
    geo.PLANE: normal_plane,
    geo.SPHERE: normal_sphere,
    geo.CAPSULE: normal_capsule,
    geo.ELLIPSOID: normal_ellipsoid,
    geo.CYLINDER: normal_cylinder,
    geo.BOX: normal_box,
}


class Scene:
    """Static description of what rays can hit and what colour it is, built once.

    ``geoms`` lists ``(geom id, type, size as Python floats)`` for every visible
    primitive, in id order (so ties go to the lower id, as in ``mj_ray``);
    ``colors`` is the base RGB of every geom, background last [ngeom + 1, 3].
    """

    def __init__(self, mj_model: mujoco.MjModel, geomgroup: tuple[bool, ...], colors: np.ndarray):
        vis = geo.visible_geoms(mj_model, geomgroup)
        kind = mj_model.geom_type
        self.geoms = [
            (int(g), int(kind[g]), tuple(float(x) for x in mj_model.geom_size[g]))
            for g in np.nonzero(vis)[0]
            if int(kind[g]) in _RAY_FN
        ]
        self.colors = np.asarray(colors, np.float32)
        self.geomgroup = geomgroup
        meshes = vis & (kind == geo.MESH)
        self.mesh_model = None
        if meshes.any():
            # mjx.ray skips geom types it has no routine for (hfield): relabelling every
            # non-mesh geom as one leaves mjx.ray the meshes only. Relies on mjx.ray's
            # per-type dispatch (mujoco.mjx._src.ray._RAY_FUNC); covered by the tests.
            mx = geo.guard_materials(mjx.put_model(mj_model))
            gtype = np.where(meshes, geo.MESH, int(mujoco.mjtGeom.mjGEOM_HFIELD))
            self.mesh_model = mx.replace(geom_type=gtype.astype(mx.geom_type.dtype))


def _to_local(rot, pos, pnt, vec) -> tuple[Vec, Vec]:
    """``R^T (pnt - pos)`` and ``R^T vec`` as scalar components (no matrix product)."""
    dp = [pnt[j] - pos[j] for j in range(3)]
    lp = tuple(rot[0, i] * dp[0] + rot[1, i] * dp[1] + rot[2, i] * dp[2] for i in range(3))
    lv = tuple(rot[0, i] * vec[0] + rot[1, i] * vec[1] + rot[2, i] * vec[2] for i in range(3))
    return lp, lv


def _cast(scene: Scene, d: mjx.Data, pnt: jax.Array, vec: jax.Array, surface: bool):
    """The unrolled nearest-hit loop; with ``surface`` it also carries the winner's
    world normal (unnormalised) and base colour, chosen with ``where`` like the
    distance: no gather by geom id afterwards, so the whole pixel stays one
    elementwise computation."""
    dist = jnp.full((), _INF, jnp.float32)
    gid = jnp.full((), -1, jnp.int32)
    normal = [jnp.zeros((), jnp.float32)] * 2 + [jnp.ones((), jnp.float32)]
    color = [jnp.full((), c, jnp.float32) for c in scene.colors[-1]]
    for g, k, size in scene.geoms:
        rot = d.geom_xmat[g]
        lp, lv = _to_local(rot, d.geom_xpos[g], pnt, vec)
        t = _RAY_FN[k](size, lp, lv)
        closer = t < dist
        dist, gid = jnp.where(closer, t, dist), jnp.where(closer, g, gid)
        if surface:
            hit = tuple(lp[i] + t * lv[i] for i in range(3))
            n = _NORMAL_FN[k](size, hit)
            for i in range(3):  # world normal R n, kept if this geom is the nearest
                ni = rot[i, 0] * n[0] + rot[i, 1] * n[1] + rot[i, 2] * n[2]
                normal[i] = jnp.where(closer, ni, normal[i])
                color[i] = jnp.where(closer, float(scene.colors[g, i]), color[i])
    if scene.mesh_model is not None:
        md, mid = mjx.ray(scene.mesh_model, d, pnt, vec, geomgroup=scene.geomgroup)
        closer = (mid >= 0) & (md < dist)
        dist, gid = jnp.where(closer, md, dist), jnp.where(closer, mid, gid)
        if surface:  # mjx.ray reports no triangle: light meshes as if facing the camera
            mesh_rgb = jnp.asarray(scene.colors)[jnp.maximum(mid, 0)]
            for i in range(3):
                normal[i] = jnp.where(closer, -vec[i], normal[i])
                color[i] = jnp.where(closer, mesh_rgb[i], color[i])
    return dist, gid, jnp.stack(normal), jnp.stack(color)


def cast(scene: Scene, d: mjx.Data, pnt: jax.Array, vec: jax.Array):
    """Nearest hit of one ray with unit ``vec``: (distance, inf if none; geom id, -1 if none)."""
    dist, gid, _, _ = _cast(scene, d, pnt, vec, surface=False)
    return dist, gid


def cast_surface(scene: Scene, d: mjx.Data, pnt: jax.Array, vec: jax.Array):
    """``cast`` plus what shading needs at the hit: (distance, geom id, unit world
    normal facing the ray [3], base RGB [3]; the background colour if no hit)."""
    dist, gid, n, color = _cast(scene, d, pnt, vec, surface=True)
    n = n * jax.lax.rsqrt(jnp.maximum(geo.dot3(n, n), 1e-24))
    n = jnp.where(geo.dot3(n, vec) > 0, -n, n)
    return dist, gid, n, color
