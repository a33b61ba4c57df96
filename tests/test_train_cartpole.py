"""Slow: SAC with the GT reward balances CartPole on a 2-core CPU.

Budget (configs/cartpole_cpu.toml): 10k environment steps per seed (8 parallel
envs, 0.5 updates per env step = 4.5k updates after 1k random steps), 128x128 MLPs,
batch 256, lr 1e-3, 2 seeds vmapped. Criterion: the deterministic policy's success
rate (pole within 12 degrees and cart on the track for all 100 steps, 10 random
initial states per seed) averages at least 0.8 over the seeds. Measured on the
shared 2-core CPU under load (load average 5-9): 190-210 s wall, 70-80 s of it
compiling, both seeds at 1.0; about half that on an idle machine (docs/training.md).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from rlvlmf_jax.run import config as cfg
from rlvlmf_jax.run import loop


PRESET = Path(__file__).resolve().parents[1] / "configs" / "cartpole_cpu.toml"


@pytest.mark.slow
def test_cartpole_gt_reward_reaches_success(tmp_path):
    config = cfg.resolve(
        "cartpole", "gt", preset=str(PRESET),
        overrides={"seeds": 2, "log.progress": "false", "log.tensorboard": "false"},
    )
    t0 = time.perf_counter()
    result = loop.train(config, tmp_path / "run")
    wall = time.perf_counter() - t0
    success = np.asarray(result.final_eval["eval/success_rate"])
    ret = np.asarray(result.final_eval["eval/return"])
    print(f"cartpole: success {success}, return {ret}, wall {wall:.0f} s "
          f"(compile {result.compile_s:.0f} s)")
    assert success.mean() >= 0.8, (success, ret)
    # An upright pole scores about -1 degree a step; a fallen one -100 and worse.
    assert ret.mean() > -500
