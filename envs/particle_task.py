"""What the particle tasks (cloth, water) share: brax bookkeeping and batched rendering.

Their dynamics are particles (``envs/particles.py``), not ``mjx.step``, so ``reset``
and ``step`` are written here over a task-defined physics pytree instead of
``mjx.Data``; ``state.info`` keeps the base class's keys (``steps``, ``truncation``,
``progress``, ``success``) and ``done`` the same meaning, so brax's wrappers and the
rest of the project see no difference. The MJX model holds only the rigid scene
(table, picker, glass): it is never stepped, only posed and ray-cast.

A frame (``frame_state``) is what redraws a picture: particle positions plus the pose
of whatever moves in the MJX scene -- never pixels. ``render`` draws any batch of
frames in one jitted vmap: the scene by the ray-cast ``Renderer``, the particles by
splatting (``rlvlmf_jax/render/particles.py``), composited by depth.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.base import State
from rlvlmf_jax._mjx import mjx

from rlvlmf_jax.envs.base import Task, kinematics


class ParticleTask(Task):
    """Subclasses implement ``_init_physics``, ``_advance``, ``_observe``, ``_progress``,
    ``_success_now`` (and may override ``_reward``) on their physics pytree, plus
    ``frame_state``, ``frame_data`` and ``_draw``.

    The ground-truth hooks keep the base class's names and take the physics pytree
    where MJX tasks take ``mjx.Data``, so code that calls them on
    ``state.pipeline_state`` (or on ``frame_data(frame)``) works for both kinds.
    """

    frame_leaf_ndim: int = 2  # rank of a frame's first leaf (particles [N, 3]) unbatched

    @property
    def observation_size(self) -> int:
        phys = jax.eval_shape(self._init_physics, jax.random.PRNGKey(0))
        return int(jax.eval_shape(self._observe, phys).shape[-1])

    @property
    def backend(self) -> str:
        return "pbd"

    def reset(self, rng: jax.Array) -> State:
        phys = self._init_physics(rng)
        zero = jnp.zeros(())
        info = {
            "steps": zero,
            "truncation": zero,
            "progress": self._progress(phys),
            "success": self._success_now(phys).astype(jnp.float32),
        }
        return State(phys, self._observe(phys), zero, zero, {}, info)

    def step(self, state: State, action: jax.Array) -> State:
        action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        phys = self._advance(state.pipeline_state, action)
        steps = state.info["steps"] + 1
        truncated = steps >= self.horizon
        info = {
            **state.info,
            "steps": steps,
            "truncation": truncated.astype(jnp.float32),
            "progress": self._progress(phys),
            "success": self._success_now(phys).astype(jnp.float32),
        }
        return state.replace(
            pipeline_state=phys,
            obs=self._observe(phys),
            reward=self._reward(phys, action),
            done=truncated.astype(jnp.float32),
            info=info,
        )

    # ---------------------------------------------------------------- images
    def scene_data(self, mocap_pos: jax.Array) -> mjx.Data:
        """MJX data of the rigid scene with its mocap bodies at ``mocap_pos`` (posed only)."""
        data = mjx.make_data(self.mjx_model).replace(mocap_pos=mocap_pos)
        data = kinematics(self.mjx_model, data)
        return mjx.camlight(self.mjx_model, data)

    def render(self, frames: Any, size: int | None = None, *, show_hidden: bool = False,
               shadows: bool = True) -> jax.Array:
        """uint8 RGB [..., size, size, 3] of a (batch of) frame(s), one jitted call."""
        renderer = self.renderer(size, show_hidden=show_hidden, shadows=shadows)
        return _render_particle_frames(self, renderer, frames)

    def frame_data(self, frame: Any) -> Any:
        """A physics pytree rebuilt from a frame (velocities zero): what the ground-truth
        hooks need to score a stored frame, as ``Task.frame_data`` is for MJX tasks."""
        raise NotImplementedError

    def _draw(self, renderer, frame) -> jax.Array:
        """uint8 [H, W, 3] of one frame."""
        raise NotImplementedError

    # ---------------------------------------------------------------- per task
    def _init_physics(self, rng: jax.Array) -> Any:
        raise NotImplementedError

    def _advance(self, phys: Any, action: jax.Array) -> Any:
        raise NotImplementedError

    def _observe(self, phys: Any) -> jax.Array:
        raise NotImplementedError

    def _reward(self, phys: Any, action: jax.Array) -> jax.Array:
        """GT task reward: the progress by default."""
        del action
        return self._progress(phys)

    def _progress(self, phys: Any) -> jax.Array:
        raise NotImplementedError

    def _success_now(self, phys: Any) -> jax.Array:
        raise NotImplementedError


@functools.partial(jax.jit, static_argnums=(0, 1))
def _render_particle_frames(task: ParticleTask, renderer, frames) -> jax.Array:
    """Flattens any batch shape, draws every frame in one vmap, restores the shape."""
    first = jax.tree.leaves(frames)[0]
    batch_shape = first.shape[: first.ndim - task.frame_leaf_ndim]
    n = len(batch_shape)
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[n:]), frames)
    rgb = jax.vmap(lambda f: task._draw(renderer, f))(flat)
    return rgb.reshape(batch_shape + rgb.shape[1:])
