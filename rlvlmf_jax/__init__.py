"""rlvlmf-jax: RL from vision-language-model feedback, in JAX.

Parts (see DESIGN in the repository): ``rlvlmf_jax.envs`` (MJX tasks),
``rlvlmf_jax.render`` (batched on-device ray-cast renderer), ``rlvlmf_jax.sac``
(jitted SAC), ``rlvlmf_jax.reward`` (preference reward learning, usable alone),
``rlvlmf_jax.oracle`` (scripted and VLM teachers), ``rlvlmf_jax.cli`` (the
``rlvlmf`` command).
"""

__version__ = "0.1.0"

from rlvlmf_jax import _quiet, _xla_flags

_quiet.install()
_xla_flags.install()

# envs/ and configs/ live beside this package in the repository and install as
# rlvlmf_jax.envs and rlvlmf_jax.configs (pyproject.toml), so a source tree put on
# PYTHONPATH without installing lacks them; say so instead of "cannot import name".
_INSTALLED_FROM_ELSEWHERE = ("envs", "configs")


def __getattr__(name: str):
    if name not in _INSTALLED_FROM_ELSEWHERE:
        raise AttributeError(f"module 'rlvlmf_jax' has no attribute {name!r}")
    import importlib

    try:
        return importlib.import_module(f"rlvlmf_jax.{name}")
    except ModuleNotFoundError as err:
        if err.name != f"rlvlmf_jax.{name}":
            raise  # the package exists; something it imports is missing
        raise ImportError(
            f"rlvlmf_jax.{name} is not installed: the repository's {name}/ folder installs "
            f"under that name, so install the project (pip install -e .) rather than "
            f"putting the source tree on PYTHONPATH") from None
