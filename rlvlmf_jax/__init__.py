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
