"""``from rlvlmf_jax._mjx import mjx``: mujoco.mjx (its import chatter is muted by ``_quiet``),
and :func:`put_model`, the one way this project puts a MuJoCo model on the device."""

import jax
from mujoco import mjx


def put_model(mj_model) -> mjx.Model:
    """``mjx.put_model`` on this process's own device, eagerly even inside a trace.

    The device: MJX's default, ``jax.devices()[0]``, is process 0's alone when several
    processes share a run (``sharding.maybe_initialize_distributed``). Eagerly: a model
    first made inside a trace (a fixed-start task's lazily built evaluation variant,
    first used in the jitted evaluation; a renderer first built in a jitted render)
    would otherwise keep that trace's tracers and fail in the next jit that uses it."""
    with jax.ensure_compile_time_eval():
        return mjx.put_model(mj_model, device=jax.local_devices()[0])


__all__ = ["mjx", "put_model"]
