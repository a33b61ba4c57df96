"""Batched on-device ray-cast renderer of any MJX model.

``Renderer(mj_model, width=, height=, camera=, hidden_groups=, shadows=)`` draws
RGB, depth and segmentation (``Image``) from one of the model's cameras with
``mujoco.mjx.ray`` (plus a cylinder test it lacks), a directional light, ambient,
Lambert and a little specular shading, and optional hard shadows. It knows
nothing about tasks; see ``renderer.py`` for the details and the cost model.
"""

from rlvlmf_jax.render.renderer import Image, RenderConfig, Renderer

__all__ = ["Image", "RenderConfig", "Renderer"]
