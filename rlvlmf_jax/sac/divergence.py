"""Watching a run's seeds for divergence: parameters that are no longer finite.

A learning rate far too high, a reward that overflows, a NaN frame: SAC's parameters
turn to NaN or inf and every later update keeps them there, while the run goes on
logging nulls for hours. After each chunk the host loops (``rlvlmf_jax.run.loop``,
``rlvlmf_jax.run.learned``, ``RLVLMF.run``) ask one small jitted question -- are this
seed's actor, critics and temperature all finite? -- and say so on stderr the first
time a seed fails it. Its metrics read NaN from then on, the others train on (seeds
are independent), and a run directory's ``summary.json`` gets ``diverged_at_step``
per seed. When every seed has diverged the run stops with
:class:`~rlvlmf_jax.errors.TrainingDiverged` before writing a checkpoint of the
diverged state, so the newest checkpoint is the last finite one. Checkpoints keep the
watch's record (``summary()`` in their meta), so a resumed run reports the step at
which a seed diverged before the stop, not the step of the resume. A resume replays the
same steps bit for bit (and may change only ``steps``, ``eval.*``, ``log.*``), so it
would diverge again: the messages advise a new run with lower learning rates, or a
resume with ``--steps`` at that checkpoint's step to keep (evaluate, summarise) the
finite part.

A critic can also diverge while its parameters stay finite. Where the rewards are
bounded -- the learned reward is an ensemble mean of ``tanh`` outputs, within [-1, 1] --
no discounted return leaves ``[-r, r] / (1 - gamma)``, and a mean Q twice beyond that
cannot be explained by the entropy terms of soft Q either. :meth:`DivergenceWatch.check_q`
says so once per seed and records the step (``q_beyond_reach_at_step`` in the
summary); the run goes on, since such a critic can still come back.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from rlvlmf_jax.errors import TrainingDiverged, note
from rlvlmf_jax.multihost import to_host

# The advice: a resume replays bit for bit and may not change sac.* (RESUMABLE).
_LOWER_LR = "lower sac.actor_lr, sac.critic_lr and sac.alpha_lr"


def finite_per_seed(sac: Any) -> jax.Array:
    """``[S]`` bool: every leaf of each seed's actor, critics and ``log_alpha`` finite."""
    return _all_finite((sac.actor_params, sac.critic_params, sac.log_alpha))


@jax.jit
def _all_finite(tree: Any) -> jax.Array:
    per_leaf = [jnp.isfinite(x).reshape(x.shape[0], -1).all(axis=1)
                for x in jax.tree.leaves(tree)]
    return jnp.stack(per_leaf).all(axis=0)


class DivergenceWatch:
    """Remembers the step at which each seed first had non-finite parameters."""

    def __init__(self, seeds: int, log: Callable[[str], None] | None = None,
                 diverged_at_step: list[int | None] | None = None):
        """``diverged_at_step``: a checkpoint's record (``summary()``'s list) to go on from."""
        record = list(diverged_at_step or [])
        if len(record) not in (0, seeds):
            raise ValueError(f"a divergence record of {len(record)} seeds for a run of {seeds}")
        self.seeds = seeds
        self.at_step: dict[int, int] = {s: int(v) for s, v in enumerate(record) if v is not None}
        self.q_beyond_reach: dict[int, int] = {}
        self._log = log or note

    @classmethod
    def resumed(cls, seeds: int, meta: dict[str, Any] | None) -> "DivergenceWatch":
        """The watch of a run restored from a checkpoint with ``meta`` (None: a new run)."""
        return cls(seeds, diverged_at_step=(meta or {}).get("diverged_at_step"))

    def check(self, sac: Any, env_steps: int) -> None:
        """Call after each chunk with ``state.seeds.sac``; raises when no seed is left."""
        self.check_finite(finite_per_seed(sac), env_steps)

    def check_finite(self, finite: Any, env_steps: int) -> None:
        """:meth:`check` given ``finite_per_seed`` of the chunk's parameters, which a
        pipelined loop queues behind the chunk before the next one donates them."""
        finite = np.asarray(to_host(finite))
        for seed in np.flatnonzero(~finite).tolist():
            if seed not in self.at_step:
                self.at_step[seed] = env_steps
                self._log(f"seed {seed} diverged by step {env_steps}: its SAC parameters are "
                          "no longer finite (its metrics read NaN from here); a resume "
                          f"replays it, so retry in a new run with {_LOWER_LR}")
        if len(self.at_step) == self.seeds:
            raise TrainingDiverged(
                f"every seed diverged (non-finite SAC parameters) by step {env_steps}; "
                f"no checkpoint of that state was written. Start a new run with {_LOWER_LR}, "
                "or --resume with --steps at the last checkpoint's step to keep only the "
                "finite part (a resume replays the same steps and would diverge again)")

    def check_q(self, q_mean: Any, reward_bound: float, discount: float,
                env_steps: int) -> None:
        """Notes, once per seed, a chunk's mean Q (``critic/q``, ``[S]``; NaN where no
        update ran) beyond twice the reach of rewards within ``+-reward_bound``."""
        if discount >= 1.0:  # undiscounted: no bound without the horizon
            return
        reach = reward_bound / (1.0 - discount)
        for seed, q in enumerate(np.asarray(q_mean, np.float64).reshape(-1).tolist()):
            if abs(q) > 2 * reach and seed not in self.q_beyond_reach:  # NaN compares False
                self.q_beyond_reach[seed] = env_steps
                self._log(f"warning: seed {seed}: the critic's mean Q is {q:,.1f} at step "
                          f"{env_steps}, where no return can pass +-{reach:g} (rewards within "
                          f"+-{reward_bound:g}, discount {discount:g}): the critic is "
                          f"diverging; if it does not come back, retry with {_LOWER_LR}")

    def summary(self) -> dict[str, Any]:
        """``{"diverged_at_step": [step or None per seed]}`` if a seed diverged, and
        ``"q_beyond_reach_at_step"`` likewise; ``{}`` if neither happened."""
        out = {}
        if self.at_step:
            out["diverged_at_step"] = [self.at_step.get(s) for s in range(self.seeds)]
        if self.q_beyond_reach:
            out["q_beyond_reach_at_step"] = [self.q_beyond_reach.get(s)
                                             for s in range(self.seeds)]
        return out
