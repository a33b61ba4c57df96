"""Ray-primitive intersection and surface normals, one function per geom type.

Conventions are MuJoCo C's ``mj_ray`` (engine_ray.c): the geom's local frame,
z the axis of capsules and cylinders, ``size`` as in ``mjModel.geom_size``.
Planes are hit from their front side (local -z travel) only and inside finite
half-extents; a ray starting inside a closed geom reports the exit point.
Distances are along unit ray directions (the sphere and cap tests use |v| = 1).

Every function takes components: ``p`` and ``v`` are ``(x, y, z)`` tuples of
jax arrays, and ``size`` a tuple of Python floats (one geom, unrolled) or of
numpy arrays (``n`` geoms of one type, grouped), so the same code serves both
ray-cast drivers in ``intersect``. Written by component, the maths stays
elementwise: XLA fuses it, with no size-3 reductions or matrix products.
Misses are ``inf``.
"""

from __future__ import annotations

import jax.numpy as jnp
import mujoco
import numpy as np

from rlvlmf_jax.render import geometry as geo

Vec = tuple  # (x, y, z): three jax arrays of one shape ([] unrolled, [n] grouped)
_INF = float("inf")
_MINVAL = float(mujoco.mjMINVAL)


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
        s = np.asarray(size[i])
        if np.any(s > 0):  # decided at trace time: no test at all for unbounded planes
            ok &= jnp.abs(p[i] + t * v[i]) <= np.where(s > 0, s, np.inf).astype(np.float32)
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


RAY_FN = {
    geo.PLANE: ray_plane,
    geo.SPHERE: ray_sphere,
    geo.CAPSULE: ray_capsule,
    geo.ELLIPSOID: ray_ellipsoid,
    geo.CYLINDER: ray_cylinder,
    geo.BOX: ray_box,
}


def normal_plane(size, p: Vec) -> Vec:
    one = jnp.ones_like(p[0])
    return (0.0 * one, 0.0 * one, one)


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
NORMAL_FN = {
    geo.PLANE: normal_plane,
    geo.SPHERE: normal_sphere,
    geo.CAPSULE: normal_capsule,
    geo.ELLIPSOID: normal_ellipsoid,
    geo.CYLINDER: normal_cylinder,
    geo.BOX: normal_box,
}
