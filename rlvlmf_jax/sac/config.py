"""Hyperparameters of the SAC learner, with the authors' values as defaults.

The defaults are the RL-VLM-F / PEBBLE values for MetaWorld (REFERENCE.md): 256x3
MLPs, batch 512, learning rate 3e-4. The CartPole values (1024x2, batch 1024, lr 5e-4)
are the preset ``configs/cartpole.toml``. Every field is documented by the string
under it (cleanrl style); ``rlvlmf_jax.run.config.field_docs`` reads them back.
"""

from __future__ import annotations

import dataclasses
import math


@dataclasses.dataclass(frozen=True)
class SACConfig:
    actor_hidden: tuple[int, ...] = (256, 256, 256)
    """Widths of the actor MLP's hidden layers (ReLU between them)."""
    critic_hidden: tuple[int, ...] = (256, 256, 256)
    """Widths of each critic MLP's hidden layers; the two critics are alike."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the twin critics."""
    alpha_lr: float = 1e-4
    """Adam learning rate of the log-temperature."""
    batch_size: int = 512
    """Transitions per gradient update, sampled uniformly from the replay buffer."""
    discount: float = 0.99
    """Discount factor gamma of the soft Bellman target."""
    tau: float = 0.005
    """Polyak rate of the target critics: target <- tau * online + (1 - tau) * target."""
    target_update_period: int = 2
    """The target critics move every this many gradient updates (the authors' 2)."""
    actor_update_period: int = 1
    """The actor and temperature are updated every this many gradient updates."""
    init_temperature: float = 0.1
    """Initial entropy temperature alpha."""
    learn_temperature: bool = True
    """Learn alpha towards the target entropy; False keeps it at init_temperature."""
    target_entropy: float | None = None
    """Target policy entropy; None means -|A| (minus the action dimension)."""
    log_std_min: float = -5.0
    """Lower bound of the actor's log standard deviation (tanh-rescaled into range)."""
    log_std_max: float = 2.0
    """Upper bound of the actor's log standard deviation."""
    compute_dtype: str = "float32"
    """Dtype of the MLPs' matrix products, float32 or bfloat16 (params and losses
    stay float32)."""

    def validate(self) -> None:
        """Raises ValueError with a one-line message on a bad value."""
        for name in ("actor_hidden", "critic_hidden"):
            sizes = getattr(self, name)
            if not sizes or any(int(s) < 1 for s in sizes):
                raise ValueError(f"sac.{name} must be positive layer widths, got {sizes}")
        for name in ("actor_lr", "critic_lr", "alpha_lr"):
            if not 0 < getattr(self, name) < math.inf:  # NaN fails too
                raise ValueError(f"sac.{name} must be finite and > 0, got {getattr(self, name)}")
        if self.batch_size < 1:
            raise ValueError(f"sac.batch_size must be >= 1, got {self.batch_size}")
        if not 0.0 <= self.discount <= 1.0:
            raise ValueError(f"sac.discount must be in [0, 1], got {self.discount}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"sac.tau must be in (0, 1], got {self.tau}")
        for name in ("target_update_period", "actor_update_period"):
            if getattr(self, name) < 1:
                raise ValueError(f"sac.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.init_temperature < math.inf:
            raise ValueError(f"sac.init_temperature must be finite and > 0, got "
                             f"{self.init_temperature}")
        if self.target_entropy is not None and not math.isfinite(self.target_entropy):
            raise ValueError(f"sac.target_entropy must be finite (or none: -|A|), got "
                             f"{self.target_entropy}")
        if not self.log_std_min < self.log_std_max:
            raise ValueError("sac.log_std_min must be below sac.log_std_max")
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(
                f"sac.compute_dtype must be float32 or bfloat16, got {self.compute_dtype!r}"
            )
