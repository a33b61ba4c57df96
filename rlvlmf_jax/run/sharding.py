"""Seeds spread over every device with JAX's own sharding: one code path for 1 or 8 GPUs.

A training state's ``seeds`` leaves all carry the seed axis first (``[S, ...]``) and
every seed is an independent run, so sharding that axis over a one-axis device mesh
(``Mesh(devices, ("seed",))``, ``NamedSharding(mesh, P("seed"))``) splits the work
with no communication at all: XLA's partitioner keeps each seed's chunk on its device,
and the programs compiled for the sharded state are the same ones a single device
runs, partitioned. The run-wide counters (``env_steps``, ``chunks``) are replicated.

:func:`shard_seeds` is called where a run's state is created or restored
(:mod:`rlvlmf_jax.run.loop`, :mod:`rlvlmf_jax.run.learned`). It does nothing on one
device. When the seeds do not divide over the devices it falls back to a smaller
mesh (the largest device count that divides them) and says so on stderr, unless
``RLVLMF_SHARDING=strict``, which makes that a one-line error. ``RLVLMF_SHARDING=off``
keeps everything on the default device (tests compare both).

Several hosts: set ``RLVLMF_DISTRIBUTED=1`` (or pass ``--distributed``) and
:func:`maybe_initialize_distributed` calls ``jax.distributed.initialize()`` before
the first computation; JAX finds the cluster itself under SLURM or Open MPI, and
elsewhere we pass it ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES`` and
``JAX_PROCESS_ID``. The mesh then spans every process's devices, and every process
runs the same host loop over the same global state (JAX's multi-controller model):
:mod:`rlvlmf_jax.multihost` gathers what the loop reads, and only process 0 writes the
run directory's files; checkpoints are written by all, each its own shards.
tests/test_sweep_sharding.py runs two processes on one machine.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from rlvlmf_jax.errors import UsageError, note

AXIS = "seed"
ENV_MODE = "RLVLMF_SHARDING"  # auto (default) | strict | off
ENV_DISTRIBUTED = "RLVLMF_DISTRIBUTED"


def distributed_requested(enabled: bool | None = None) -> bool:
    """Whether a run over several processes is asked for: ``enabled``, or when that is
    None, ``RLVLMF_DISTRIBUTED``."""
    if enabled is None:
        return os.environ.get(ENV_DISTRIBUTED, "").lower() in ("1", "true", "yes", "on")
    return enabled


def maybe_initialize_distributed(enabled: bool | None = None) -> bool:
    """``jax.distributed.initialize()`` when asked (:func:`distributed_requested`);
    returns whether it ran. Must come before anything touches a device."""
    if not distributed_requested(enabled):
        return False
    if not jax.distributed.is_initialized():
        _cpu_collectives()
        jax.distributed.initialize(**_cluster_from_env())
    return True


def _cluster_from_env() -> dict[str, int]:
    """``num_processes`` / ``process_id`` from ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID``
    (JAX itself reads only the coordinator's address from the environment)."""
    out = {}
    for arg, var in (("num_processes", "JAX_NUM_PROCESSES"), ("process_id", "JAX_PROCESS_ID")):
        if os.environ.get(var):
            try:
                out[arg] = int(os.environ[var])
            except ValueError:
                raise UsageError(f"{var} must be an integer, got {os.environ[var]!r}") from None
    return out


def _cpu_collectives() -> None:
    """CPU processes talk through gloo (JAX's CPU default has no cross-process
    collectives); a user's own choice stands."""
    if jax.config.jax_cpu_collectives_implementation in (None, "", "none"):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")


def mode() -> str:
    value = os.environ.get(ENV_MODE, "auto").lower() or "auto"
    if value not in ("auto", "strict", "off"):
        raise UsageError(f"{ENV_MODE} must be auto, strict or off, got {value!r}")
    return value


def seed_devices(seeds: int, devices: list | None = None, log=None) -> list:
    """The devices the seed axis is split over ([] means: leave the state alone)."""
    devices = list(jax.devices() if devices is None else devices)
    how = mode()
    if how == "off" or len(devices) <= 1 or seeds <= 1:
        return []
    if seeds % len(devices) == 0:
        return devices
    if jax.process_count() > 1:  # a part of the mesh would leave other hosts idle
        raise UsageError(f"{seeds} seeds do not divide over the {len(devices)} devices of "
                         f"{jax.process_count()} processes (use a multiple of {len(devices)})")
    if how == "strict":
        raise UsageError(f"{seeds} seeds do not divide over {len(devices)} devices "
                         f"(use a multiple of {len(devices)}, or unset {ENV_MODE}=strict)")
    used = max(n for n in range(1, len(devices) + 1) if seeds % n == 0)
    (log or note)(f"sharding: {seeds} seeds do not divide over {len(devices)} devices; "
                     f"using {used}" + (" (no sharding)" if used == 1 else ""))
    return devices[:used] if used > 1 else []


def check_seeds(seeds: int) -> None:
    """The one-line error :func:`seed_devices` would raise later, raised now (before a
    run directory is made); the fallback's note is left to that later call."""
    seed_devices(seeds, log=lambda _: None)


def seed_mesh(devices: list) -> Mesh:
    return Mesh(np.asarray(devices), (AXIS,))


def state_shardings(state: Any, mesh: Mesh) -> Any:
    """``P("seed")`` for every leaf under ``state.seeds``, replicated for the rest.

    Empty leaves (MJX's zero-size fields, ``[S, 0]``) are replicated: XLA hands them
    back replicated whatever they came in as, and a compiled chunk must get back the
    shardings it was compiled for."""
    split, whole = NamedSharding(mesh, PartitionSpec(AXIS)), NamedSharding(mesh, PartitionSpec())
    per_seed = jax.tree.map(lambda x: split if np.size(x) else whole, state.seeds)
    rest = jax.tree.map(lambda _: whole, state.replace(seeds=None))
    return rest.replace(seeds=per_seed)


def shard_seeds(state: Any, seeds: int, devices: list | None = None, log=None) -> Any:
    """``state`` with its seed axis sharded over the devices (unchanged on one)."""
    chosen = seed_devices(seeds, devices, log)
    if not chosen:
        return state
    if jax.process_count() > 1:  # a restored state sits on this process's device: JAX
        state = jax.device_get(state)  # spreads host values (the same on every process)
    return jax.device_put(state, state_shardings(state, seed_mesh(chosen)))


def describe(state: Any) -> str:
    """Where the seeds live, for logs: ``"4 x cpu"`` or ``"1 x NVIDIA H100 80GB HBM3"``."""
    leaf = jax.tree.leaves(state.seeds)[0]
    devices = sorted(leaf.sharding.device_set, key=lambda d: d.id)
    return f"{len(devices)} x {devices[0].device_kind}"

