"""CartPole as the RL-VLM-F authors ran it, in MJX.

Gym's cart-pole (cart 1 kg, pole 0.1 kg and 1 m long, 10 N force, 0.02 s a step) with
a continuous action in [-1, 1] scaled to the force, the 4-d state
``[x, x_dot, theta, theta_dot]``, a 100-step horizon and the reward ``-|theta|`` in
degrees. The camera tracks the cart, so the cart stays at the centre of every frame as
in the authors' 200x200 images.

There is no early termination: with a reward that is never positive, ending the
episode when the pole falls would pay the agent to fall. The success rule instead
spans the whole episode: the pole stays within 12 degrees of upright and the cart on
the 4.8 m track at every step.
"""

from __future__ import annotations

from importlib import resources
from typing import Any

import jax
import jax.numpy as jnp
from mujoco import mjx

from rlvlmf_jax.envs.base import Task

MAX_ANGLE = jnp.deg2rad(12.0)  # Gym's failure angle
TRACK_HALF_LENGTH = 2.4  # Gym's failure position


def default_config() -> dict[str, Any]:
    """Constructor arguments of `CartPole` and their defaults."""
    return {"init_noise": 0.05}


class CartPole(Task):
    name = "cartpole"
    goal = "to balance the brown pole on the black cart to be upright"
    horizon = 100
    camera = "track"
    hidden_groups = ()
    image_size = 48  # the authors' CNN sees every pixel at 47-48 px (at 64 it ignores 47-63)
    vlm_image_size = 200
    success_rule = (
        "the pole stays within 12 degrees of upright and the cart within 2.4 m of the "
        "track centre at every step of the 100-step episode"
    )

    def __init__(self, init_noise: float = 0.05):
        """``init_noise``: half-width of the uniform noise on all four state variables
        at reset (Gym's 0.05), so each episode starts near upright but not on it."""
        xml = resources.files("rlvlmf_jax.envs").joinpath("assets/cartpole.xml").read_text()
        super().__init__(xml, n_substeps=2)
        self.init_noise = float(init_noise)

    def _reset_qpos_qvel(self, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        k_qpos, k_qvel = jax.random.split(rng)
        noise = self.init_noise
        qpos = jax.random.uniform(k_qpos, (2,), minval=-noise, maxval=noise)
        qvel = jax.random.uniform(k_qvel, (2,), minval=-noise, maxval=noise)
        return qpos, qvel

    def _observe(self, data: mjx.Data) -> jax.Array:
        x, theta = data.qpos[0], _wrap(data.qpos[1])
        return jnp.stack([x, data.qvel[0], theta, data.qvel[1]])

    def _reward(self, data: mjx.Data, action: jax.Array) -> jax.Array:
        del action
        return -jnp.rad2deg(jnp.abs(_wrap(data.qpos[1])))

    def _progress(self, data: mjx.Data) -> jax.Array:
        """1 when upright, 0 when hanging down: how upright the pole is."""
        return 1.0 - jnp.abs(_wrap(data.qpos[1])) / jnp.pi

    def _success_now(self, data: mjx.Data) -> jax.Array:
        upright = jnp.abs(_wrap(data.qpos[1])) < MAX_ANGLE
        on_track = jnp.abs(data.qpos[0]) < TRACK_HALF_LENGTH
        return upright & on_track

    def _accumulate_success(self, success_so_far: jax.Array, data: mjx.Data) -> jax.Array:
        return success_so_far * self._success_now(data).astype(jnp.float32)


def _wrap(angle: jax.Array) -> jax.Array:
    """Angle in (-pi, pi]."""
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))
