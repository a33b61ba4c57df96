"""The renderer: batched RGB, depth and segmentation of any MJX model, on the device.

One pass per pixel: a primary ray from the model's camera (``intersect``: the
primitive tests of ``primitives`` with MuJoCo's conventions, ``mjx.ray`` for
meshes) gives depth, geom id, the surface normal and base colour; an optional
shadow ray goes towards the light; then ``shading``. Everything is pure JAX, so
the same code runs on CPU and GPU, under ``jit`` and ``vmap``.

Performance notes (why the code is shaped like this):

* Pixels are a ``vmap`` whose ray origin is *not* batched, so the per-geom
  transform of the camera position is computed once per image; for shadow rays
  the light direction is the unbatched input instead.
* On GPU the cast is elementwise arithmetic unrolled over the visible geoms, with
  the winner's normal and colour picked by ``where`` like its distance: no gather,
  reduction or matrix product, so XLA fuses a pixel into few kernels. On CPU a
  grouped-by-type cast compiles far faster (``RenderConfig.unroll``).
* Shadows double the ray cost, so they are a static switch (``shadows=False``
  traces no shadow ray at all).

Measured (one H100, CartPole 64x64, batch 4096, rgb only): 3.5M frames/s without
shadows, 1.5M with (1.2M when depth and segmentation are also returned), against
2.0M for flat-coloured ``mjx.ray`` frames in the same run.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from rlvlmf_jax.render import camera as camera_lib
from rlvlmf_jax.render import intersect, shading


@dataclasses.dataclass(frozen=True)
class RenderConfig:
    """Static settings of a renderer (changing any of them means a new compile)."""

    width: int = 64
    """Image width in pixels."""
    height: int = 64
    """Image height in pixels; the vertical field of view is the camera's ``fovy``."""
    camera: str | int = 0
    """The model camera to render from, by name or id (the free camera is not supported)."""
    hidden_groups: tuple[int, ...] = ()
    """Geom groups (0-5) left out: they are never hit, never seen and cast no shadow."""
    shadows: bool = True
    """Trace a hard shadow ray per pixel (about twice the cost); shadowed points get ambient only."""
    background: tuple[float, float, float] = (0.55, 0.7, 0.85)
    """RGB in [0, 1] of pixels where no geom is hit."""
    light_dir: tuple[float, float, float] = (0.3, -0.5, 1.0)
    """World-frame direction *towards* the directional light (normalised here); the
    default is above and in front of a camera that looks along +y, slightly to its right."""
    ambient: float = 0.35
    """Ambient term: the fraction of the base colour seen in full shadow."""
    diffuse: float = 0.65
    """Lambert term weight: base colour times ``diffuse * max(n.l, 0)``."""
    specular: float = 0.15
    """White Blinn-Phong highlight weight (0 turns it off)."""
    shininess: int = 32
    """Blinn-Phong exponent, an integer so the power is a few multiplies (``pow`` is
    costly per pixel): larger means smaller, sharper highlights."""
    shadow_eps: float = 1e-3
    """Shadow rays start this far (world units) off the surface along the normal, so a
    surface does not shadow itself through float32 round-off."""
    unroll: bool | None = None
    """Ray-cast driver (``intersect``): True unrolls the geoms into one fused kernel
    (fast on GPU, slow to compile on CPU), False tests geoms of a type together
    (compiles in seconds); None picks True on GPU/TPU and False on CPU."""

    def __post_init__(self):
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if int(self.shininess) != self.shininess or self.shininess < 1:
            raise ValueError(f"shininess must be a positive integer, got {self.shininess}")
        bad = [g for g in self.hidden_groups if not 0 <= g < mujoco.mjNGROUP]
        if bad:
            raise ValueError(f"geom groups are 0..{mujoco.mjNGROUP - 1}, got {bad}")


class Image(NamedTuple):
    """One rendered frame (add leading batch axes when vmapped)."""

    rgb: jax.Array  # [H, W, 3] uint8
    depth: jax.Array  # [H, W] float32, distance along the ray to the hit; +inf where nothing is hit
    segmentation: jax.Array  # [H, W] int32, geom id hit; -1 for background


class Renderer:
    """Ray-cast renderer of one camera of an MJX model.

    Usage::

        r = Renderer(mj_model, width=64, height=64, camera="track", hidden_groups=(2,))
        img = r.render(data)              # data: mjx.Data after kinematics + camlight
        imgs = r.render_batch(batched)    # = jax.vmap(r.render)(batched)

    Everything about the model the renderer needs is read once here, so the object
    is immutable in practice; it hashes by identity and can be a ``jit`` static
    argument. ``render`` is pure: its only input is the data.
    """

    def __init__(self, mj_model: mujoco.MjModel, config: RenderConfig | None = None, **fields):
        """Builds a renderer; ``fields`` override those of ``config`` (see RenderConfig)."""
        if "hidden_groups" in fields:
            fields["hidden_groups"] = tuple(fields["hidden_groups"])
        self.config = cfg = dataclasses.replace(config or RenderConfig(), **fields)
        self.camera_id = camera_lib.camera_id(mj_model, cfg.camera)
        self.geomgroup = tuple(g not in cfg.hidden_groups for g in range(mujoco.mjNGROUP))
        colors = shading.geom_colors(mj_model, cfg.background)
        unroll = jax.default_backend() != "cpu" if cfg.unroll is None else cfg.unroll
        self._scene = intersect.Scene(mj_model, self.geomgroup, colors, unroll)
        self._local_dirs = camera_lib.camera_frame_directions(
            cfg.width, cfg.height, float(mj_model.cam_fovy[self.camera_id])
        )
        self._light = shading.unit(cfg.light_dir)
        self._render_jit = jax.jit(self._render)
        self._render_batch_jit = jax.jit(jax.vmap(self._render))

    def render(self, data: mjx.Data) -> Image:
        """Renders one frame. ``data``: one ``mjx.Data`` after kinematics and
        ``mjx.camlight`` (only ``geom_xpos/xmat`` and ``cam_xpos/xmat`` are read).

        Pure and jitted; composes with an outer ``jit`` or ``vmap``.
        """
        return self._render_jit(data)

    def render_batch(self, data: mjx.Data) -> Image:
        """``jax.vmap(self.render)`` over the leading axis of ``data``, jitted."""
        return self._render_batch_jit(data)

    def rays(self, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
        """World-frame camera rays: (origin [3], unit directions [H, W, 3])."""
        c = self.camera_id
        return camera_lib.world_rays(data.cam_xpos[c], data.cam_xmat[c], self._local_dirs)

    def _pixel(self, data: mjx.Data, origin: jax.Array, vec: jax.Array):
        """Colour (uint8 [3]), depth and geom id of one primary ray."""
        cfg = self.config
        dist, gid, normal, base = intersect.cast_surface(self._scene, data, origin, vec)
        light = jnp.asarray(self._light)
        if cfg.shadows:
            start = origin + jnp.where(gid >= 0, dist, 0.0) * vec + cfg.shadow_eps * normal
            shadow_dist, _ = intersect.cast(self._scene, data, start, light)
            lit = jnp.isinf(shadow_dist).astype(jnp.float32)
        else:
            lit = jnp.float32(1.0)
        color = shading.shade(
            base, normal, vec, light, lit, cfg.ambient, cfg.diffuse, cfg.specular, cfg.shininess
        )
        color = jnp.where(gid >= 0, color, base)  # base is the background colour there
        # One packed result per pixel: with three separate outputs XLA (seen on CPU)
        # fuses a copy of the pixel computation into each of them. Geom ids are exact
        # in float32 below 2**24.
        rgb255 = jnp.floor(jnp.clip(color, 0.0, 1.0) * 255.0 + 0.5)
        return jnp.concatenate([rgb255, dist[None], gid.astype(jnp.float32)[None]])

    def _per_pixel(self, fn, data: mjx.Data):
        """Maps ``fn(data, origin, direction)`` over all pixels (origin and data unbatched)."""
        origin, dirs = self.rays(data)
        out = jax.vmap(lambda v: fn(data, origin, v))(dirs.reshape(-1, 3))
        h, w = self.config.height, self.config.width
        return jax.tree.map(lambda x: x.reshape((h, w) + x.shape[1:]), out)

    def _render(self, data: mjx.Data) -> Image:
        packed = self._per_pixel(self._pixel, data)  # [H, W, 5]
        rgb = packed[..., :3].astype(jnp.uint8)
        return Image(rgb, packed[..., 3], packed[..., 4].astype(jnp.int32))

    def normals(self, data: mjx.Data) -> jax.Array:
        """World-frame unit surface normals [H, W, 3] facing the camera, +z where
        nothing is hit (for checks and debugging)."""
        cast = lambda d, o, v: intersect.cast_surface(self._scene, d, o, v)  # noqa: E731
        return self._per_pixel(cast, data)[2]

    def __repr__(self) -> str:
        c = self.config
        return (
            f"Renderer({c.width}x{c.height}, camera={c.camera!r}, "
            f"hidden_groups={c.hidden_groups}, shadows={c.shadows})"
        )


__all__ = ["Image", "RenderConfig", "Renderer"]
