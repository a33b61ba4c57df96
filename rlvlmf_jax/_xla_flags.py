"""XLA flags the project needs before JAX starts a backend.

XLA's CPU backend can wedge its multi-threaded Eigen pool on large vmapped programs:
the call never returns, every thread asleep, no CPU used (seen here intermittently in
the training loop's first ``int(state.env_steps)`` on a 2-core machine; reported
upstream with the same stacks, PyAutoLabs/PyAutoFit#1528/#1530). Single-threaded
Eigen avoids it at ~10% of CPU speed on our tests. A second hang with the same
symptom, diagnosed later from native stacks (2026-12-12), was not Eigen's: two batched
LAPACK QR calls (the orthogonal init under ``vmap``) each waiting on the intra-op pool
they occupied; the SAC init no longer uses a LAPACK QR (``sac.networks``), and this
flag stays as the guard for the first. The flag only touches the CPU
backend (GPU runs are unaffected), and a user's own ``xla_cpu_multi_thread_eigen``
setting in ``XLA_FLAGS`` wins.
"""

from __future__ import annotations

import os

CPU_EIGEN_FLAG = "--xla_cpu_multi_thread_eigen=false"


def install() -> None:
    """Adds the flag to ``XLA_FLAGS`` unless the user set it either way. Effective
    only if no JAX backend has started yet (importing ``rlvlmf_jax`` first does that)."""
    add_unless_set(CPU_EIGEN_FLAG)


def add_unless_set(flag: str) -> None:
    """Appends ``--name=value`` to ``XLA_FLAGS`` unless ``name`` is already there."""
    flags = os.environ.get("XLA_FLAGS", "")
    if flag.lstrip("-").split("=", 1)[0] not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {flag}".strip()
