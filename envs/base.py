"""What every task of the suite is: a brax ``Env`` over an MJX model, plus ground truth.

A task follows brax's interface (``reset(rng) -> State``, ``step(state, action) ->
State``) so brax's wrappers (``VmapWrapper``, ``EpisodeWrapper``, ``AutoResetWrapper``)
compose with it. On top of that it tells the rest of the project what RL-VLM-F needs:

* ``goal`` -- the goal description that fills the VLM prompt (the paper's table);
* ``progress`` / ``success`` -- ground truth, read only by scripted teachers, metrics
  and evaluation (kept in ``state.info``, never in the observation);
* ``frame_state`` / ``render`` -- the small pytree a replay buffer stores to redraw a
  frame later (physics state, never pixels) and the batched on-device renderer;
* ``camera`` and ``hidden_groups`` -- what the images show and what they leave out.

Episode bookkeeping lives in ``state.info``: ``steps`` (steps taken), ``truncation``
(1.0 when the time limit ends the episode, which must not cut bootstrapping),
``progress`` and ``success``. ``done`` is 1.0 at termination *or* truncation, as in
brax; learners bootstrap through ``done * (1 - truncation)`` only.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import Env, State
from mujoco import mjx

from rlvlmf_jax._mjx import put_model
from rlvlmf_jax.render import Renderer


# MJX's functions, jitted once at module level with the model as an argument. Every
# program that steps, resets or draws a task (the training chunk, evaluation, reward
# relabelling, the analysis rollouts), and every task built from an equal model, then
# reuses one trace of each instead of tracing MJX again: a vmapped MetaWorld step takes
# 6 s to trace on the 2-core CPU, then 0.03 s (2026-12-17). XLA inlines the calls, so
# the compiled programs are those of calling MJX directly.
@functools.partial(jax.jit, static_argnums=2)
def physics_steps(model: mjx.Model, data: mjx.Data, n_substeps: int) -> mjx.Data:
    """``n_substeps`` calls of ``mjx.step``."""
    return jax.lax.fori_loop(0, n_substeps, lambda _, d: mjx.step(model, d), data)


kinematics = jax.jit(mjx.kinematics)
forward = jax.jit(mjx.forward)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FrameState:
    """What it takes to redraw one frame of an MJX task: the generalised coordinates.

    Velocities are not needed to draw, so a replay buffer holding FrameStates costs
    ``nq + nmocap * 7`` floats a transition instead of an image.
    """

    qpos: jax.Array  # [nq]
    mocap_pos: jax.Array  # [nmocap, 3]
    mocap_quat: jax.Array  # [nmocap, 4]


class Task(Env):
    """Base class of the task suite; subclasses set the class attributes and the dynamics.

    Subclasses implement ``_reset_qpos_qvel``, ``_observe``, ``_reward``,
    ``_progress`` and ``_success_now``, and may override ``_apply_action``,
    ``_terminated``, ``_accumulate_success`` and ``_reset_data``; the episode logic
    (time limit, success accumulation, substeps) is shared here.
    """

    name: ClassVar[str]
    goal: ClassVar[str]  # goal description used in the VLM prompt
    horizon: ClassVar[int]  # episode length in environment steps
    camera: ClassVar[str]  # camera the images are taken from
    hidden_groups: ClassVar[tuple[int, ...]] = ()  # geom groups left out of images
    image_size: ClassVar[int] = 64  # default side of the reward model's images
    vlm_image_size: ClassVar[int] = 200  # side of the images sent to the VLM
    success_rule: ClassVar[str] = ""  # one sentence, for docs and `rlvlmf tasks`
    # True: resets use fixed poses unless built with randomize=True (MetaWorld)
    fixed_initial_states: ClassVar[bool] = False
    # True: a step ends with kinematics, so what it reports (observation, reward,
    # progress, success) reads the new qpos, as a frame redrawn from it does; after
    # mjx.step the positions in the data are one substep old. Tasks that read
    # positions (sites, bodies) need it; ones that read qpos alone do not.
    positions_after_step: ClassVar[bool] = False

    def __init__(self, xml: str, n_substeps: int):
        self.mj_model = mujoco.MjModel.from_xml_string(xml)
        self.mjx_model = put_model(self.mj_model)  # this process's device, never a tracer
        self.n_substeps = n_substeps
        self._renderers: dict[tuple, Renderer] = {}

    def evaluation_task(self) -> "Task":
        """The task evaluation episodes start from: randomised initial states. A task
        whose resets are always random (the default) evaluates on itself."""
        return self

    # ---------------------------------------------------------------- brax interface
    @property
    def observation_size(self) -> int:
        data = mjx.make_data(self.mjx_model, device=jax.local_devices()[0])
        return int(self._observe(data).shape[-1])

    @property
    def action_size(self) -> int:
        return int(self.mj_model.nu)

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        """Seconds of simulated time per environment step."""
        return float(self.mj_model.opt.timestep) * self.n_substeps

    def reset(self, rng: jax.Array) -> State:
        data = self._forward_initial(self._reset_data(rng))
        zero = jnp.zeros(())
        info = {
            "steps": zero,
            "truncation": zero,
            "progress": self._progress(data),
            "success": self._success_now(data).astype(jnp.float32),
        }
        return State(data, self._observe(data), zero, zero, {}, info)

    def step(self, state: State, action: jax.Array) -> State:
        # A fixed dtype keeps a weakly typed action (a Python float) from changing the
        # state's types and forcing a retrace on the next call.
        action = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
        data = self._apply_action(state.pipeline_state, action)
        data = physics_steps(self.mjx_model, data, self.n_substeps)
        if self.positions_after_step:
            data = kinematics(self.mjx_model, data)
        steps = state.info["steps"] + 1
        terminated = self._terminated(data)
        truncated = (steps >= self.horizon) & ~terminated
        info = {
            **state.info,  # keeps keys that wrappers (brax's auto-reset) put there
            "steps": steps,
            "truncation": truncated.astype(jnp.float32),
            "progress": self._progress(data),
            "success": self._accumulate_success(state.info["success"], data),
        }
        done = (terminated | truncated).astype(jnp.float32)
        return state.replace(
            pipeline_state=data,
            obs=self._observe(data),
            reward=self._reward(data, action),
            done=done,
            info=info,
        )

    # ---------------------------------------------------------------- images
    def frame_state(self, state: State) -> FrameState:
        """The part of ``state`` a replay buffer keeps to redraw the frame later."""
        d = state.pipeline_state
        return FrameState(d.qpos, d.mocap_pos, d.mocap_quat)

    def frame_data(self, frame: FrameState) -> mjx.Data:
        """MJX data with positions and camera poses of ``frame`` (kinematics only)."""
        data = mjx.make_data(self.mjx_model).replace(
            qpos=frame.qpos, mocap_pos=frame.mocap_pos, mocap_quat=frame.mocap_quat
        )
        data = kinematics(self.mjx_model, data)
        return mjx.camlight(self.mjx_model, data)

    def renderer(
        self, size: int | None = None, *, show_hidden: bool = False, shadows: bool = True
    ) -> Renderer:
        """The (cached) renderer for this task's camera at ``size``² pixels."""
        size = size or self.image_size
        key = (size, show_hidden, shadows)
        if key not in self._renderers:
            self._renderers[key] = Renderer(
                self.mj_model,
                width=size,
                height=size,
                camera=self.camera,
                hidden_groups=() if show_hidden else self.hidden_groups,
                shadows=shadows,
            )
        return self._renderers[key]

    def render(
        self,
        frames: FrameState,
        size: int | None = None,
        *,
        show_hidden: bool = False,
        shadows: bool = True,
    ) -> jax.Array:
        """uint8 RGB images [..., size, size, 3] of a (batch of) FrameState(s).

        Any leading batch shape is allowed; everything runs as one vmapped call.
        """
        renderer = self.renderer(size, show_hidden=show_hidden, shadows=shadows)
        return _render_frames(self, renderer, frames)

    # ---------------------------------------------------------------- ground truth
    def _accumulate_success(self, success_so_far: jax.Array, data: mjx.Data) -> jax.Array:
        """Per-step success by default; tasks whose rule spans the episode override."""
        del success_so_far
        return self._success_now(data).astype(jnp.float32)

    # ---------------------------------------------------------------- per task
    def _reset_data(self, rng: jax.Array) -> mjx.Data:
        """Initial data before ``mjx.forward``; override to also place mocap bodies."""
        qpos, qvel = self._reset_qpos_qvel(rng)
        return mjx.make_data(self.mjx_model).replace(qpos=qpos, qvel=qvel)

    def _forward_initial(self, data: mjx.Data) -> mjx.Data:
        """Derived quantities of the initial data: the full ``mjx.forward`` by default.

        A task whose observation, reward and ground truth read only positions may return
        ``mjx.kinematics`` instead: reset then compiles in seconds rather than as long as
        a step (the first ``step`` runs the full forward pass anyway).
        """
        return forward(self.mjx_model, data)

    def _reset_qpos_qvel(self, rng: jax.Array) -> tuple[jax.Array, jax.Array]:
        raise NotImplementedError

    def _apply_action(self, data: mjx.Data, action: jax.Array) -> mjx.Data:
        """Writes a clipped action into the data before the substeps (controls by
        default; mocap-driven tasks move their mocap bodies here)."""
        return data.replace(ctrl=action)

    def _observe(self, data: mjx.Data) -> jax.Array:
        raise NotImplementedError

    def _reward(self, data: mjx.Data, action: jax.Array) -> jax.Array:
        raise NotImplementedError

    def _terminated(self, data: mjx.Data) -> jax.Array:
        return jnp.zeros((), bool)

    def _progress(self, data: mjx.Data) -> jax.Array:
        raise NotImplementedError

    def _success_now(self, data: mjx.Data) -> jax.Array:
        raise NotImplementedError

    def describe(self) -> dict[str, Any]:
        """A plain-data summary for `rlvlmf tasks` and run directories."""
        return {
            "name": self.name,
            "goal": self.goal,
            "horizon": self.horizon,
            "observation_size": self.observation_size,
            "action_size": self.action_size,
            "camera": self.camera,
            "hidden_groups": list(self.hidden_groups),
            "success": self.success_rule,
        }


@functools.partial(jax.jit, static_argnums=(0, 1))
def _render_frames(task: Task, renderer: Renderer, frames: FrameState) -> jax.Array:
    """Flattens any batch shape, renders every frame in one vmap, restores the shape."""
    batch_shape = frames.qpos.shape[:-1]
    n = len(batch_shape)
    rows = math.prod(batch_shape)  # explicit: a leaf may be empty (no mocap bodies)
    flat = jax.tree.map(lambda x: x.reshape((rows,) + x.shape[n:]), frames)
    rgb = jax.vmap(lambda f: renderer.render(task.frame_data(f)).rgb)(flat)
    return rgb.reshape(batch_shape + rgb.shape[1:])
