"""Colours and the lighting model: one directional light, ambient, Lambert, Blinn-Phong.

The light is fixed in the world (not attached to the camera), so shading and
shadows stay consistent when a tracking camera moves. A pixel's linear colour is

    c = base * (ambient + diffuse * max(n.l, 0) * lit) + specular * max(n.h, 0)^shininess * lit

with ``l`` the unit direction *towards* the light, ``h`` the half vector between
``l`` and the direction back to the camera, and ``lit`` 0 for pixels in shadow
(then only the ambient term remains), 1 otherwise. The result is clipped to
[0, 1] and quantised to uint8.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from rlvlmf_jax.render.geometry import dot3

_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)


def geom_colors(mj_model: mujoco.MjModel, background: tuple[float, float, float]) -> np.ndarray:
    """Base RGB of every geom plus the background as a last row, float32 [ngeom + 1, 3].

    MuJoCo's visualiser rule (``setMaterial`` in engine_vis_visualize.c): a geom with
    a material takes the material's rgba unless its own rgba differs from the default
    (0.5, 0.5, 0.5, 1), which then wins. The last row lets ``colors[geom_id]`` with
    geom id -1 (background) pick the background through negative indexing.
    Transparency is ignored: every visible geom is drawn opaque.
    """
    rgba = mj_model.geom_rgba.astype(np.float32).copy()
    matid = mj_model.geom_matid
    if mj_model.nmat:
        use_mat = (matid >= 0) & np.all(rgba == _DEFAULT_RGBA, axis=1)
        rgba[use_mat] = mj_model.mat_rgba[matid[use_mat]]
    bg = np.asarray(background, np.float32).reshape(1, 3)
    return np.concatenate([rgba[:, :3], bg], axis=0)


def unit(v: tuple[float, float, float]) -> np.ndarray:
    """``v`` normalised, float32 [3]."""
    v = np.asarray(v, np.float32)
    return v / np.linalg.norm(v)


def shade(
    base: jax.Array,
    normal: jax.Array,
    view: jax.Array,
    light: jax.Array,
    lit: jax.Array,
    ambient: float,
    diffuse: float,
    specular: float,
    shininess: int,
) -> jax.Array:
    """Linear RGB [3] of a surface point (see the module docstring for the formula).

    Args:
      base: the geom's base colour [3].
      normal: unit surface normal facing the camera [3].
      view: unit ray direction from the camera to the point [3].
      light: unit direction from the point towards the light [3].
      lit: 1.0 if the light reaches the point, 0.0 in shadow.
    """
    n_dot_l = jnp.maximum(dot3(normal, light), 0.0)
    color = base * (ambient + diffuse * n_dot_l * lit)
    if specular > 0:
        half = light - view
        n_dot_h = dot3(normal, half) * jax.lax.rsqrt(jnp.maximum(dot3(half, half), 1e-24))
        spec = jnp.maximum(n_dot_h, 0.0) ** int(shininess)  # integer_pow: a few multiplies
        color = color + specular * spec * lit * (n_dot_l > 0)
    return color


def to_uint8(color: jax.Array) -> jax.Array:
    """Linear [0, 1] colour to uint8 with rounding."""
    return (jnp.clip(color, 0.0, 1.0) * 255.0 + 0.5).astype(jnp.uint8)
