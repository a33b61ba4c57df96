"""Probe tasks: pure-JAX environments with the task interface, for fast tests.

MJX scenes take tens of seconds to compile on a CPU; these compile in a second, so the
training chunk, checkpoints and resumption can be tested in moments. They follow the
same contract as ``rlvlmf_jax.envs.Task`` -- brax ``reset``/``step``, ``info`` with
``steps``/``truncation``/``progress``/``success``, ``frame_state``, ``render``,
``_success_now`` -- and register under ``probe-*`` names with :func:`register`.

:class:`PointProbe`: a point on a line moved by ``0.2 * action`` towards a random
goal. Observation ``[position, goal]``, reward ``-|position - goal|``, success when
within 0.1 of the goal at the episode's end, horizon 20. With
``terminate_at_wall=True`` the episode terminates when the point reaches ``|x| >= 1``,
to exercise termination next to truncation.
"""

from __future__ import annotations

from typing import ClassVar

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from rlvlmf_jax.envs.base import FrameState


class PointProbe(Env):
    name: ClassVar[str] = "probe-point"
    goal: ClassVar[str] = "to move the red dot onto the green dot"
    horizon: ClassVar[int] = 20
    image_size: ClassVar[int] = 32
    vlm_image_size: ClassVar[int] = 64
    success_rule: ClassVar[str] = "the point is within 0.1 of the goal at the episode's end"

    def __init__(self, terminate_at_wall: bool = False, horizon: int = 20):
        self.terminate_at_wall = bool(terminate_at_wall)
        self.horizon = int(horizon)

    @property
    def observation_size(self) -> int:
        return 2

    @property
    def action_size(self) -> int:
        return 1

    @property
    def backend(self) -> str:
        return "jax"

    def reset(self, rng: jax.Array) -> State:
        k_pos, k_goal = jax.random.split(rng)
        pos = jax.random.uniform(k_pos, (), minval=-0.8, maxval=0.8)
        goal = jax.random.uniform(k_goal, (), minval=-0.5, maxval=0.5)
        ps = jnp.stack([pos, goal])
        zero = jnp.zeros(())
        info = {
            "steps": zero,
            "truncation": zero,
            "progress": -jnp.abs(pos - goal),
            "success": self._success_now(ps).astype(jnp.float32),
        }
        return State(ps, ps, zero, zero, {}, info)

    def step(self, state: State, action: jax.Array) -> State:
        action = jnp.clip(action, -1.0, 1.0)
        pos = jnp.clip(state.pipeline_state[0] + 0.2 * action[0], -1.0, 1.0)
        ps = jnp.stack([pos, state.pipeline_state[1]])
        steps = state.info["steps"] + 1
        terminated = (jnp.abs(pos) >= 1.0) & self.terminate_at_wall
        truncated = (steps >= self.horizon) & ~terminated
        info = {
            "steps": steps,
            "truncation": truncated.astype(jnp.float32),
            "progress": -jnp.abs(pos - ps[1]),
            "success": self._success_now(ps).astype(jnp.float32),
        }
        return state.replace(
            pipeline_state=ps,
            obs=ps,
            reward=-jnp.abs(pos - ps[1]),
            done=(terminated | truncated).astype(jnp.float32),
            info=info,
        )

    def _success_now(self, pipeline_state: jax.Array) -> jax.Array:
        return jnp.abs(pipeline_state[0] - pipeline_state[1]) < 0.1

    def frame_state(self, state: State) -> FrameState:
        return FrameState(
            qpos=state.pipeline_state,
            mocap_pos=jnp.zeros((0, 3)),
            mocap_quat=jnp.zeros((0, 4)),
        )

    def render(self, frames: FrameState, size: int | None = None, **_) -> jax.Array:
        """uint8 ``[..., size, size, 3]``: the point in red, the goal in green."""
        size = size or self.image_size
        xs = jnp.linspace(-1.0, 1.0, size)
        half = 2.0 / size * 1.5

        def one(qpos):
            point = jnp.abs(xs - qpos[0]) < half
            goal = jnp.abs(xs - qpos[1]) < half
            row = jnp.stack([point, goal, jnp.zeros_like(point)], -1).astype(jnp.uint8) * 200
            return jnp.broadcast_to(row[None], (size, size, 3)) + jnp.uint8(40)

        lead = frames.qpos.shape[:-1]
        flat = frames.qpos.reshape((-1, 2))
        return jax.vmap(one)(flat).reshape(lead + (size, size, 3))

    def describe(self) -> dict:
        return {
            "name": self.name,
            "goal": self.goal,
            "horizon": self.horizon,
            "observation_size": self.observation_size,
            "action_size": self.action_size,
            "success": self.success_rule,
        }


def register() -> None:
    """Adds ``probe-point`` and ``probe-point-wall`` to the task registry."""
    from rlvlmf_jax import envs

    envs.register("probe-point", "rlvlmf_jax.sac.probes:PointProbe")
    envs.register("probe-point-wall", "rlvlmf_jax.sac.probes:WallProbe")


class WallProbe(PointProbe):
    name: ClassVar[str] = "probe-point-wall"

    def __init__(self, horizon: int = 20):
        super().__init__(terminate_at_wall=True, horizon=horizon)
