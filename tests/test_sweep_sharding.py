"""Sharded seeds give the same per-seed results as unsharded ones: 4 CPU devices in a
child process (XLA's device count is fixed when JAX starts). A file of its own so that
pytest-xdist can run it beside the tiny sweep of tests/test_sweep.py."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

_CHILD = """
import json, os, sys
import jax
from rlvlmf_jax.run import config as cfg, sharding
from rlvlmf_jax.run.loop import train

assert jax.device_count() == 4, jax.devices()
overrides = json.loads(sys.argv[2])
out = {}
for mode in ("off", "auto"):
    os.environ["RLVLMF_SHARDING"] = mode
    for reward in ("gt", "learned"):
        config = cfg.resolve("cartpole", reward, None, overrides if reward == "learned"
                             else {k: v for k, v in overrides.items()
                                   if not k.startswith(("pebble.", "oracle."))})
        result = train(config, f"{sys.argv[1]}/{mode}-{reward}")
        actor = jax.tree.leaves(result.state.seeds.sac.actor_params)
        out[f"{mode}/{reward}"] = {
            "where": sharding.describe(result.state),
            "eval": {k: v.tolist() for k, v in result.final_eval.items()},
            "actor": [float(abs(x).sum()) for x in jax.device_get(actor)[0]]}
print("RESULT " + json.dumps(out))
"""


@pytest.mark.slow
def test_sharded_seeds_give_the_unsharded_results(tmp_path, tiny_overrides):
    """4 seeds over 4 CPU devices vs the same 4 seeds on one device (GT and RL-VLM-F)."""
    env = dict(os.environ, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} "
               "--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")
    overrides = dict(tiny_overrides, seeds=4)
    # the timeout only guards against a hang: four runs compile from scratch in the child
    # (10 min alone on the 2-core CI machine, over 15 min beside another pytest worker)
    proc = subprocess.run([sys.executable, "-c", _CHILD, str(tmp_path), json.dumps(overrides)],
                          env=env, capture_output=True, text=True, timeout=2400, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT "))
    res = json.loads(line[len("RESULT "):])
    for reward in ("gt", "learned"):
        off, on = res[f"off/{reward}"], res[f"auto/{reward}"]
        assert off["where"] == "1 x cpu" and on["where"] == "4 x cpu"
        assert on["eval"].keys() == off["eval"].keys()
        for key in off["eval"]:
            np.testing.assert_allclose(on["eval"][key], off["eval"][key], rtol=1e-4,
                                       atol=1e-4, err_msg=f"{reward} {key}")
        np.testing.assert_allclose(on["actor"], off["actor"], rtol=1e-4)
        assert all(math.isfinite(x) for x in on["actor"])
