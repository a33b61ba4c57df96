"""Ray casting against every visible geom of a scene: nearest distance and geom id.

Why not ``mujoco.mjx.ray`` alone: it has no cylinder test (its ``_RAY_FUNC``
table lacks one), it fails on a model without materials (it indexes the empty
``m.mat_rgba``), and it is slower than the fused arithmetic of ``primitives``
(H100, CartPole 64x64, batch 4096: 2.0M flat frames/s against 3.6M). So
primitives are intersected by ``primitives`` with ``mj_ray``'s conventions, and
``mjx.ray`` is kept for meshes only, on a model copy whose other geoms it skips.

Visibility follows ``mj_ray`` (``geometry.visible_geoms``): hidden groups and
alpha-0 geoms (alpha of the material if the geom has one) are never hit, so they
are neither seen nor cast shadows.

Two drivers, same results (checked against each other in the tests):

* ``unrolled`` (default on GPU/TPU): a Python loop over the visible geoms keeps
  a running nearest hit -- and, for primary rays, the winner's world normal and
  colour -- with ``where``. Everything is elementwise per ray (no reduction,
  concatenation, gather or matrix product), so XLA fuses a whole cast into one
  kernel. On CPU, though, XLA splits that chain at every division and fuses a
  copy of it into each consumer: compiles take 5-10x longer.
* ``grouped`` (default on CPU): geoms of one type are tested together as
  ``[n]`` arrays, then one ``argmin`` picks the winner and a gather its normal
  and colour. The program grows with the number of geom types, not of geoms,
  so it compiles in seconds.

``cast`` and ``cast_surface`` are meant to be vmapped over rays with whatever
input is shared (the camera origin, the light direction) left unbatched, which
keeps the per-geom transforms of that input out of the per-ray work. Rays must
have unit direction.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from rlvlmf_jax._mjx import put_model
from rlvlmf_jax.render import geometry as geo
from rlvlmf_jax.render import primitives as prim

_INF = float("inf")


class Scene:
    """Static description of what rays can hit and what colour it is, built once.

    Attributes:
      geoms: ``(geom id, type, size as Python floats)`` of every visible primitive,
        in id order (ties go to the lower id, as in ``mj_ray``).
      groups: ``(type, geom ids [n], size as a tuple of three float32 [n])`` per type.
      colors: base RGB of every geom, background last, float32 [ngeom + 1, 3].
      unroll: which driver ``cast`` uses (see the module docstring).
      mesh_model: an MJX model for ``mjx.ray`` if visible meshes exist, else None.
    """

    def __init__(
        self,
        mj_model: mujoco.MjModel,
        geomgroup: tuple[bool, ...],
        colors: np.ndarray,
        unroll: bool,
    ):
        vis = geo.visible_geoms(mj_model, geomgroup)
        kind = mj_model.geom_type
        size = mj_model.geom_size.astype(np.float32)
        ids = [g for g in np.nonzero(vis)[0] if int(kind[g]) in prim.RAY_FN]
        self.geoms = [(int(g), int(kind[g]), tuple(float(x) for x in size[g])) for g in ids]
        self.groups = []
        for k in prim.RAY_FN:
            of_k = np.asarray([g for g in ids if kind[g] == k], np.int32)
            if of_k.size:
                self.groups.append((k, of_k, tuple(size[of_k, i] for i in range(3))))
        self.colors = np.asarray(colors, np.float32)
        self.geomgroup = geomgroup
        self.unroll = unroll
        meshes = vis & (kind == geo.MESH)
        self.mesh_model = None
        if meshes.any():
            # mjx.ray skips geom types it has no routine for (hfield): relabelling every
            # non-mesh geom as one leaves mjx.ray the meshes only. Relies on mjx.ray's
            # per-type dispatch (mujoco.mjx._src.ray._RAY_FUNC); covered by the tests.
            with jax.ensure_compile_time_eval():  # as put_model: no tracer outlives it
                mx = geo.guard_materials(put_model(mj_model))
            gtype = np.where(meshes, geo.MESH, int(mujoco.mjtGeom.mjGEOM_HFIELD))
            self.mesh_model = mx.replace(geom_type=gtype.astype(mx.geom_type.dtype))


def _to_local(rot, pos, pnt, vec):
    """``R^T (pnt - pos)`` and ``R^T vec`` by component, for one geom (rot [3, 3])
    or n geoms (rot [n, 3, 3])."""
    dp = [pnt[j] - pos[..., j] for j in range(3)]
    lp = tuple(sum(rot[..., j, i] * dp[j] for j in range(3)) for i in range(3))
    lv = tuple(sum(rot[..., j, i] * vec[j] for j in range(3)) for i in range(3))
    return lp, lv


def _surface(k, size, rot, lp, lv, t):
    """World-frame (unnormalised) outward normal of geom(s) of type k at distance t."""
    n = prim.NORMAL_FN[k](size, tuple(lp[i] + t * lv[i] for i in range(3)))
    return [sum(rot[..., i, j] * n[j] for j in range(3)) for i in range(3)]


def _unrolled(scene: Scene, d: mjx.Data, pnt, vec, surface: bool):
    dist = jnp.full((), _INF, jnp.float32)
    gid = jnp.full((), -1, jnp.int32)
    normal = [jnp.zeros((), jnp.float32)] * 2 + [jnp.ones((), jnp.float32)]
    color = [jnp.full((), c, jnp.float32) for c in scene.colors[-1]]
    for g, k, size in scene.geoms:
        rot = d.geom_xmat[g]
        lp, lv = _to_local(rot, d.geom_xpos[g], pnt, vec)
        t = prim.RAY_FN[k](size, lp, lv)
        closer = t < dist
        dist, gid = jnp.where(closer, t, dist), jnp.where(closer, g, gid)
        if surface:
            n = _surface(k, size, rot, lp, lv, t)
            for i in range(3):
                normal[i] = jnp.where(closer, n[i], normal[i])
                color[i] = jnp.where(closer, float(scene.colors[g, i]), color[i])
    return dist, gid, jnp.stack(normal), jnp.stack(color)


def _grouped(scene: Scene, d: mjx.Data, pnt, vec, surface: bool):
    ts, normals = [], []
    for k, ids, size in scene.groups:
        rot = d.geom_xmat[ids]
        lp, lv = _to_local(rot, d.geom_xpos[ids], pnt, vec)
        t = prim.RAY_FN[k](size, lp, lv)
        ts.append(t)
        if surface:
            n = _surface(k, size, rot, lp, lv, t)
            normals.append(jnp.stack([jnp.broadcast_to(x, t.shape) for x in n], -1))
    if not ts:
        bg = jnp.asarray(scene.colors[-1])
        return jnp.float32(_INF), jnp.int32(-1), jnp.array([0.0, 0.0, 1.0]), bg
    ids = np.concatenate([grp[1] for grp in scene.groups])
    by_id = np.argsort(ids, kind="stable")  # argmin takes the first: ties to the lower id
    ids, t = ids[by_id], jnp.concatenate(ts)[by_id]
    best = jnp.argmin(t)
    dist = t[best]
    hit = jnp.isfinite(dist)
    gid = jnp.where(hit, jnp.asarray(ids)[best], -1)
    color = jnp.asarray(scene.colors)[gid]  # row -1 is the background
    normal = jnp.concatenate(normals)[by_id][best] if surface else None
    return dist, gid, normal, color


def _cast(scene: Scene, d: mjx.Data, pnt, vec, surface: bool):
    driver = _unrolled if scene.unroll else _grouped
    dist, gid, normal, color = driver(scene, d, pnt, vec, surface)
    if scene.mesh_model is not None:
        md, mid = mjx.ray(scene.mesh_model, d, pnt, vec, geomgroup=scene.geomgroup)
        closer = (mid >= 0) & (md < dist)
        dist, gid = jnp.where(closer, md, dist), jnp.where(closer, mid, gid)
        if surface:  # mjx.ray reports no triangle: light meshes as if facing the camera
            normal = jnp.where(closer, -vec, normal)
            color = jnp.where(closer, jnp.asarray(scene.colors)[jnp.maximum(mid, 0)], color)
    return dist, gid, normal, color


def cast(scene: Scene, d: mjx.Data, pnt: jax.Array, vec: jax.Array):
    """Nearest hit of one ray with unit ``vec``: (distance, inf if none; geom id, -1 if none)."""
    dist, gid, _, _ = _cast(scene, d, pnt, vec, surface=False)
    return dist, gid


def cast_surface(scene: Scene, d: mjx.Data, pnt: jax.Array, vec: jax.Array):
    """``cast`` plus what shading needs at the hit: (distance, geom id, unit world
    normal facing the ray [3], +z if no hit; base RGB [3], the background if no hit)."""
    dist, gid, n, color = _cast(scene, d, pnt, vec, surface=True)
    n = n * jax.lax.rsqrt(jnp.maximum(geo.dot3(n, n), 1e-24))
    n = jnp.where(geo.dot3(n, vec) > 0, -n, n)
    n = jnp.where(gid >= 0, n, jnp.array([0.0, 0.0, 1.0], jnp.float32))
    return dist, gid, n, color
