"""Test-wide settings: a persistent XLA compilation cache shared by all tests.

MJX programs take seconds to compile on a CPU; tests in different files often build
the same program (a CartPole step, a render), and the persistent cache, keyed by the
program's HLO, lets the second one load instead of compiling.
"""

import os
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import jax
import pytest

import rlvlmf_jax._xla_flags  # sets the library's XLA flags; no backend started yet

# Compile time dominates the suite on a CPU. XLA's classic elemental emitters compile
# our MJX + renderer + SAC programs faster than its newer MLIR fusion emitters (the toy
# RL-VLM-F CartPole test: 152 s -> 93 s on the 2-core machine, 2026-12-17) but run them
# ~15-20% slower, a net loss for a long run (the README's main job: 248 s -> 296 s), so
# the switch is the tests' alone. A user's own setting in XLA_FLAGS wins; child
# processes started by tests inherit it.
rlvlmf_jax._xla_flags.add_unless_set("--xla_cpu_use_fusion_emitters=false")
# XLA's backend (LLVM) optimisation level 1 instead of the default 2, for the same
# reason: summed over every test, jax.monitoring counted 1,149 s in XLA's backend
# compile of the 2,140 s the tests took (2026-12-23). At level 1 the VLM-Score run
# test took 64 s instead of 104 s and the execution-heavy MetaWorld and cloth modules
# 145 s instead of 137 s (2-core machine, one process, empty cache); the suite 16 min
# 34 s -> 14 min 1 s. Values differ from level 2 in the last bits.
rlvlmf_jax._xla_flags.add_unless_set("--xla_backend_optimization_level=1")

_CACHE = os.environ.get("RLVLMF_TEST_JAX_CACHE", os.path.join(tempfile.gettempdir(), "rlvlmf-jax-test-cache"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

# pytest-xdist runs the suite on every core (pyproject.toml: -n auto --dist loadscope),
# one test module per worker at a time. Modules are handed out in collection order, so
# the longest go first and the workers finish together instead of one waiting on the
# tiny sweep at the end. Seconds beside a second worker on the 2-core CI machine, empty
# XLA cache (2026-12-18); a module missing from the list only runs later, never wrongly.
LONGEST_FIRST = (
    "test_sweep.py",  # ~300 s: the tiny sweep, VLM-Score
    "test_sweep_sharding.py",  # ~180 s before it also ran two processes
    "test_learned_run.py",  # ~290 s: the CLI learning test, resume, RLVLMF.run
    "test_metaworld.py",  # ~100 s
    "test_train_cartpole.py",  # ~85 s
    "test_train_kill.py",  # ~60 s
    "test_deformable_cloth.py",  # ~70 s
    "test_deformable_water.py",  # ~45 s
)


def pytest_collection_modifyitems(config, items):
    """Stable sort: the modules of ``LONGEST_FIRST`` in its order, then the rest."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


# The CLI's smallest learner on a probe task: the `rlvlmf train` plumbing tests of
# test_train_cli.py and test_divergence.py (the same programs as test_train_resume.py's).
TINY_PROBE_CLI = (
    "sac.actor_hidden=8,8",
    "sac.critic_hidden=[8, 8]",
    "sac.batch_size=16",
    "train.num_envs=4",
    "train.updates_per_step=0.5",
    "train.learning_starts=40",
    "train.buffer_capacity=100",
    "train.chunk_steps=40",
    "eval.episodes=3",
    "log.progress=false",
)


@pytest.fixture(scope="session")
def tiny_cli() -> list[str]:
    """:data:`TINY_PROBE_CLI` as ``section.key=value`` arguments for ``rlvlmf train``."""
    return list(TINY_PROBE_CLI)


TINY_SWEEP = Path(__file__).resolve().parents[1] / "configs" / "sweeps" / "tiny_cpu.toml"


@pytest.fixture(scope="session")
def tiny_overrides() -> dict:
    """The tiny CPU sweep's ``[overrides]``: the budgets of the sweep and sharding tests."""
    return dict(tomllib.loads(TINY_SWEEP.read_text())["overrides"])


# XLA's backend optimisation level 0 (LLVM barely optimising) compiles our programs
# ~3x faster on a CPU and runs them ~3x slower. It pays only where a test is nearly all
# compile: the tiny sweep and the sharded-seeds runs check plumbing and equalities, not
# learning (the full suite at level 0: those two 321 s -> 234 s and 324 s -> 234 s, but
# the RL-VLM-F learning test 250 s -> 800 s; 2-core machine, 2026-12-17). The level is
# fixed when a process starts XLA, so those tests run their programs in a child process.
# The flag comes after the tests' level 1 in the child's XLA_FLAGS, and XLA takes the
# last. (The tiny sweep alone at level 1: 207 s, against 180-222 s at 0, 2026-12-23.)
PLUMBING_XLA_FLAGS = "--xla_backend_optimization_level=0"


def plumbing_env(xla_flags: str = "", **extra: str) -> dict[str, str]:
    """The environment of a child process compiled for speed: CPU only, the caller's
    XLA flags after the plumbing ones, and ``extra`` variables."""
    flags = f"{os.environ.get('XLA_FLAGS', '')} {PLUMBING_XLA_FLAGS} {xla_flags}".strip()
    return dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu", **extra)


def run_plumbing_child(args: list[str], *, cwd: Path, xla_flags: str = "",
                       timeout: float = 2400,
                       xla_cache: bool = False) -> subprocess.CompletedProcess:
    """``python ARGS`` in a child process compiled for speed (see above), CPU only, with
    the caller's XLA flags; raises with the child's stderr tail if it fails. The
    timeout only guards against a hang. ``xla_cache``: the child shares the tests' XLA
    cache (XLA flags are part of its keys, so level-0 programs stay apart); otherwise an
    ``rlvlmf`` command in it keeps no cache, rather than filling the user's."""
    cache = {"JAX_COMPILATION_CACHE_DIR": _CACHE} if xla_cache else {"RLVLMF_COMPILE_CACHE": "0"}
    env = plumbing_env(xla_flags, **cache)
    proc = subprocess.run([sys.executable, *args], env=env,
                          capture_output=True, text=True, timeout=timeout, cwd=cwd)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="session")
def plumbing_children_env():
    """:func:`plumbing_env`, for tests that start several children at once."""
    return plumbing_env


@pytest.fixture(scope="session")
def plumbing_child():
    """:func:`run_plumbing_child`, for tests (conftest is not importable under
    ``--import-mode=importlib``)."""
    return run_plumbing_child
