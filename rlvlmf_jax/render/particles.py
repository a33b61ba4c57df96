"""Particles (cloth, fluid) drawn over a ray-cast scene: screen-space splatting with a z-buffer.

The scene renderer (``renderer.py``) casts one ray per pixel against a few dozen geoms.
Doing the same against every particle costs pixels x particles tests (64^2 x 1600 =
6.5M for one cloth frame), so particles are *splatted* instead: each particle is
projected into the image and writes only the ``K x K`` pixels of its footprint, with
an exact ray test at each of them -- a sphere for droplets, an oriented disc (a surfel
in the surface's tangent plane) for cloth -- so depth and silhouette are exact.
Visibility is a z-buffer built with one ``scatter-min`` of the depths; a second
scatter (``max`` of the particle id among the writes that equal the minimum) names
the winner of every pixel, and only winners are shaded. The cost is ``N * K^2``
writes per frame, independent of the image area, against ``N * H * W`` ray tests for
brute force: the cloth (1600 particles, surfels of 0.85 spacing) has K = 5 at 64 px
(40k writes) and K = 9 at 224 px (130k); the water (384 droplets) K = 3 and 7.

Shading is the scene renderer's (``shading.shade``: the same light, ambient,
Lambert and Blinn-Phong terms), so particles and geoms match. Two normal modes:

* ``surface_normals=None``: each particle is a sphere (water droplets) -- the normal is
  the sphere's at the hit point;
* ``surface_normals`` given: the particles sample a surface (cloth) -- each is a disc
  of ``radius`` facing its normal; the shading normal is the surface's at that particle,
  turned towards the camera, and ``back_color`` colours the side facing away from the
  surface normal (so a folded cloth shows its other side).

Particles cast and receive no shadows. ``composite`` merges the layer into a scene
image by depth (both are distances along the same pixel rays).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rlvlmf_jax.render import shading
from rlvlmf_jax.render.renderer import Renderer


class Layer(NamedTuple):
    """Particles rendered alone: linear colour where covered, depth +inf elsewhere."""

    rgb: jax.Array  # [H, W, 3] float32 linear colour in [0, 1]
    depth: jax.Array  # [H, W] float32 distance along the pixel ray; +inf where uncovered


def footprint(renderer: Renderer, fovy: float, radius: float, min_distance: float) -> int:
    """Side K (odd) of the pixel window a sphere of ``radius`` needs when it comes no
    nearer than ``min_distance`` to the camera: the static size of every splat.
    ``fovy``: the camera's vertical field of view in degrees (``mj_model.cam_fovy``)."""
    f_px = renderer.config.height / (2.0 * np.tan(np.deg2rad(fovy) / 2.0))
    r_px = max(f_px * radius / min_distance, 0.75)
    return int(2 * np.ceil(r_px) + 1)


def splat(
    renderer: Renderer,
    fovy: float,
    data,
    centers: jax.Array,
    radius: float,
    color,
    k: int,
    surface_normals: jax.Array | None = None,
    back_color=None,
    visible: jax.Array | None = None,
) -> Layer:
    """Splats ``centers`` [N, 3] as spheres of ``radius`` (world units) into a layer.

    ``data``: the scene's ``mjx.Data`` after ``camlight`` (only the camera pose is read);
    ``color``: RGB [3] or [N, 3] in [0, 1]; ``k``: footprint side from ``footprint``;
    ``visible`` [N] bool masks particles out. See the module docstring for the modes.
    """
    cfg = renderer.config
    h, w = cfg.height, cfg.width
    origin, dirs = renderer.rays(data)  # [3], [H, W, 3]
    cam_xmat = data.cam_xmat[renderer.camera_id]
    n = centers.shape[0]
    rel = centers - origin
    pc = rel @ cam_xmat  # camera frame: x right, y up, looking along -z
    z = jnp.maximum(-pc[:, 2], 1e-6)
    t = np.tan(np.deg2rad(fovy) / 2.0)
    col = ((pc[:, 0] / z) / (t * w / h) + 1.0) * 0.5 * w - 0.5
    row = (1.0 - (pc[:, 1] / z) / t) * 0.5 * h - 0.5
    # pixels may be coarser than particles: grow tiny spheres to reach a pixel centre
    f_px = h / (2.0 * t)
    rad = jnp.maximum(radius, 0.75 * z / f_px)  # [N]

    off = np.arange(k) - k // 2
    di, dj = [jnp.asarray(v.ravel()) for v in np.meshgrid(off, off, indexing="ij")]  # [K^2]
    pi = jnp.round(row).astype(jnp.int32)[:, None] + di[None]  # [N, K^2]
    pj = jnp.round(col).astype(jnp.int32)[:, None] + dj[None]
    inside = (pi >= 0) & (pi < h) & (pj >= 0) & (pj < w) & (-pc[:, 2:3] > 1e-3)
    if visible is not None:
        inside &= visible[:, None]
    v = dirs[jnp.clip(pi, 0, h - 1), jnp.clip(pj, 0, w - 1)]  # [N, K^2, 3] world rays
    b = jnp.sum(v * rel[:, None, :], -1)  # distance along the ray to the centre's foot
    if surface_normals is None:
        # ray-sphere, unit v: |t v - rel|^2 = r^2  ->  t = b - sqrt(b^2 - |rel|^2 + r^2)
        disc = b * b - jnp.sum(rel * rel, -1)[:, None] + (rad * rad)[:, None]
        hit = inside & (disc >= 0.0)
        t_hit = b - jnp.sqrt(jnp.maximum(disc, 0.0))
    else:
        # ray-disc (a surfel in the surface's tangent plane): thin, so two layers of
        # cloth a little apart never poke through each other as spheres would
        nrm = surface_normals[:, None, :]
        vn = jnp.sum(v * nrm, -1)
        grazing = jnp.abs(vn) < 0.2  # seen edge-on: fall back to the centre's depth
        t_plane = jnp.sum(rel[:, None, :] * nrm, -1) / jnp.where(grazing, 1.0, vn)
        t_hit = jnp.where(grazing, b, t_plane)
        off = t_hit[..., None] * v - rel[:, None, :]
        hit = inside & (jnp.sum(off * off, -1) <= (rad * rad)[:, None]) & (t_hit > 0)
    dist = jnp.where(hit, t_hit, jnp.inf).ravel()

    flat = jnp.where(hit, pi * w + pj, h * w).ravel()  # h * w = "nowhere" (dropped)
    zbuf = jnp.full((h * w,), jnp.inf).at[flat].min(dist, mode="drop")
    ids = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None], hit.shape).ravel()
    win = (flat < h * w) & (dist <= zbuf[jnp.minimum(flat, h * w - 1)])
    owner = jnp.full((h * w,), -1, jnp.int32).at[jnp.where(win, flat, h * w)].max(ids, mode="drop")

    vec = dirs.reshape(-1, 3)
    own = jnp.maximum(owner, 0)
    point = origin + jnp.where(owner >= 0, zbuf, 0.0)[:, None] * vec
    base = jnp.broadcast_to(jnp.asarray(color, jnp.float32), (n, 3))[own]
    if surface_normals is None:
        normal = point - centers[own]
        normal = normal / jnp.maximum(jnp.linalg.norm(normal, axis=-1, keepdims=True), 1e-9)
    else:
        sn = surface_normals[own]
        facing = jnp.sum(sn * vec, -1, keepdims=True) < 0  # the normal's side faces the camera
        normal = jnp.where(facing, sn, -sn)
        if back_color is not None:
            base = jnp.where(facing, base, jnp.asarray(back_color, jnp.float32))
    light = jnp.asarray(shading.unit(cfg.light_dir))
    rgb = jax.vmap(  # shade() works on one [3] colour (its dot products index axis 0)
        lambda c, nn, vv: shading.shade(c, nn, vv, light, jnp.float32(1.0), cfg.ambient,
                                        cfg.diffuse, cfg.specular, cfg.shininess)
    )(base, normal, vec)
    rgb = jnp.where((owner >= 0)[:, None], rgb, 0.0)
    return Layer(rgb.reshape(h, w, 3), zbuf.reshape(h, w))


def grid_normals(x: jax.Array) -> jax.Array:
    """Unit normals [n, n, 3] of a particle grid ``x`` [n, n, 3] (central differences
    along rows and columns, one-sided at the border)."""
    du = jnp.gradient(x, axis=1)
    dv = jnp.gradient(x, axis=0)
    nrm = jnp.cross(du, dv)
    return nrm / jnp.maximum(jnp.linalg.norm(nrm, axis=-1, keepdims=True), 1e-9)


def composite(scene_rgb: jax.Array, scene_depth: jax.Array, layer: Layer) -> jax.Array:
    """uint8 [H, W, 3]: the layer where it is nearer than the scene, the scene elsewhere."""
    front = layer.depth < scene_depth
    return jnp.where(front[..., None], shading.to_uint8(layer.rgb), scene_rgb)


def translucent_boxes(
    origin: jax.Array,
    dirs: jax.Array,
    centers: jax.Array,
    half: jax.Array,
    color,
    alpha: float,
    rgb: jax.Array,
    depth: jax.Array,
) -> jax.Array:
    """Blends axis-aligned boxes (glass walls) over an image: uint8 [H, W, 3].

    ``centers``/``half`` [B, 3]: box centres and half-extents; a pixel whose ray meets
    a box in front of ``depth`` is mixed with ``color`` by ``alpha`` per wall crossed
    (at most two: the near and far face of the container both tint it).
    """
    inv = 1.0 / jnp.where(jnp.abs(dirs) < 1e-9, 1e-9, dirs)  # [H, W, 3]
    lo = (centers - half - origin)[:, None, None, :] * inv[None]
    hi = (centers + half - origin)[:, None, None, :] * inv[None]
    t0 = jnp.max(jnp.minimum(lo, hi), -1)
    t1 = jnp.min(jnp.maximum(lo, hi), -1)
    hit = (t1 >= jnp.maximum(t0, 0.0)) & (jnp.maximum(t0, 0.0) < depth[None])
    layers = jnp.minimum(jnp.sum(hit, 0), 2).astype(jnp.float32)[..., None]
    keep = (1.0 - alpha) ** layers
    out = rgb.astype(jnp.float32) / 255.0 * keep + jnp.asarray(color, jnp.float32) * (1.0 - keep)
    return shading.to_uint8(out)
