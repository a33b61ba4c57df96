"""``from rlvlmf_jax._mjx import mjx``: mujoco.mjx (its import chatter is muted by ``_quiet``)."""

from mujoco import mjx  # noqa: F401

__all__ = ["mjx"]
