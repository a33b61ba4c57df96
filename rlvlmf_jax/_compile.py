"""``jit_fast_compile``: ``jax.jit`` for programs that only measure a run and whose
run time is nothing next to their compile time on a CPU -- the evaluation episodes
and the analysis rollouts.

On a CPU such a compile is mostly LLVM optimising code that hardly runs: CartPole's
evaluation program takes 8.2 s to compile at XLA's default backend optimisation level
and 2.5 s at level 0, its ten episodes then running in 0.03 s instead of 0.01 s (the
2-core machine, 2026-12-17). Level 0 forms fewer fused multiply-adds, so values
agree only to float rounding; that is harmless in a measurement but not in training,
where a last-bit change in the initial weights (a learner's init compiles in 0.8 s
instead of 6.4 s at level 0) sends the run down another trajectory: the README's main
job then ended at success 0.4 instead of 1.0. Programs that change the training state
keep XLA's default, and so does every program on a GPU, where this was not measured.
"""

from __future__ import annotations

import functools
from typing import Any, Callable

import jax
import jax.numpy as jnp

FAST_COMPILE_OPTIONS = {"xla_backend_optimization_level": 0}


def jit_fast_compile(fun: Callable, **jit_kwargs: Any) -> Callable:
    """``jax.jit(fun, **jit_kwargs)``, compiled at XLA optimisation level 0 when called
    from the host with the CPU as the default backend; only for programs whose
    outputs are reported, never fed back into training. Inside another trace (``jit``,
    ``eval_shape``), where JAX refuses compiler options, it is a plain nested ``jit``
    and the outer program's compile decides."""
    fast = jax.jit(fun, compiler_options=FAST_COMPILE_OPTIONS, **jit_kwargs)
    plain = jax.jit(fun, **jit_kwargs)

    @functools.wraps(fun)
    def call(*args: Any, **kwargs: Any) -> Any:
        use_fast = jax.default_backend() == "cpu" and not _tracing()
        return (fast if use_fast else plain)(*args, **kwargs)

    return call


def _tracing() -> bool:
    """Whether the caller is being traced by ``jit`` or ``eval_shape``: there even a
    new constant is a tracer."""
    return isinstance(jnp.zeros(()), jax.core.Tracer)
