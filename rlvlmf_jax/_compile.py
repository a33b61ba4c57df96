"""``jit_once``: ``jax.jit`` for the programs a run calls once (its initial state,
PEBBLE's critic reset, the analysis rollouts).

Such a program's run time is nothing next to its compile time, and on a CPU that
compile is mostly LLVM optimising code that runs once: a SAC learner's initial
parameters (a dozen inlined threefry samplers) take 6.4 s at XLA's default backend
optimisation level and 0.8 s at level 0 on the 2-core machine (2026-12-17). The
values are the same up to float rounding (level 0 forms fewer fused multiply-adds:
initial weights differ in the last bit or two), so programs called again and again
-- the training chunk, evaluation, reward learning -- keep XLA's default.
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp

RUN_ONCE_OPTIONS = {"xla_backend_optimization_level": 0}


def jit_once(fun: Callable, **jit_kwargs: Any) -> Callable:
    """``jax.jit(fun, **jit_kwargs)``, compiled for compile speed over run speed when
    called from the host. Called inside another trace (``jit``, ``eval_shape``), where
    JAX refuses compiler options, it is a plain nested ``jit``: the outer program's
    compile decides."""
    fast = jax.jit(fun, compiler_options=RUN_ONCE_OPTIONS, **jit_kwargs)
    nested = jax.jit(fun, **jit_kwargs)

    @functools.wraps(fun)
    def call(*args: Any, **kwargs: Any) -> Any:
        return (nested if _tracing() else fast)(*args, **kwargs)

    return call


def _tracing() -> bool:
    """Whether the caller is being traced by ``jit`` or ``eval_shape``: there even a
    new constant is a tracer."""
    return isinstance(jnp.zeros(()), jax.core.Tracer)
