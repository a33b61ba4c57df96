"""Test-wide settings: a persistent XLA compilation cache shared by all tests.

MJX programs take seconds to compile on a CPU; tests in different files often build
the same program (a CartPole step, a render), and the persistent cache, keyed by the
program's HLO, lets the second one load instead of compiling.
"""

import os
import tempfile

import rlvlmf_jax  # noqa: F401  (sets XLA flags, see rlvlmf_jax._xla_flags, before jax starts)
import jax

_CACHE = os.environ.get("RLVLMF_TEST_JAX_CACHE", os.path.join(tempfile.gettempdir(), "rlvlmf-jax-test-cache"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
