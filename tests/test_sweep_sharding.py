"""Sharded seeds give the same per-seed results as unsharded ones: 4 CPU devices in a
child process (XLA's device count is fixed when JAX starts). A file of its own so that
pytest-xdist can run it beside the tiny sweep of tests/test_sweep.py."""

import json
import math

import numpy as np
import pytest

_CHILD = """
import json, os, sys
import jax
from rlvlmf_jax.run import config as cfg, sharding
from rlvlmf_jax.run.learned import make_algo
from rlvlmf_jax.run.loop import train

assert jax.device_count() == 4, jax.devices()
overrides = json.loads(sys.argv[2])
out = {}
for mode in ("off", "auto"):
    os.environ["RLVLMF_SHARDING"] = mode
    config = cfg.resolve("cartpole", "learned", None, overrides)
    result = train(config, f"{sys.argv[1]}/{mode}")
    algo = make_algo(config)  # the run's own (cached): both modes share it
    actor = jax.tree.leaves(result.state.seeds.sac.actor_params)
    reward = jax.tree.leaves(result.state.seeds.reward_params.reward.params)
    out[mode] = {
        "where": sharding.describe(result.state),
        "seeds_on": json.load(open(f"{sys.argv[1]}/{mode}/summary.json"))["seeds_on"],
        "eval": {k: v.tolist() for k, v in result.final_eval.items()},
        "actor": [float(abs(x).sum()) for x in jax.device_get(actor)[0]],
        "reward": [float(abs(x).sum()) for x in jax.device_get(reward)[0]],
        "compiled": {"chunk": algo.trainer.chunk_compiles,
                     **{name: getattr(algo, name)._cache_size()
                        for name in ("refresh", "reset_critic", "learn", "queries")}}}
print("RESULT " + json.dumps(out))
"""


@pytest.mark.slow
def test_sharded_seeds_give_the_unsharded_results(tmp_path, tiny_overrides, plumbing_child):
    """RL-VLM-F, 4 seeds over 4 CPU devices vs the same 4 seeds on one device. Its chunk
    is the GT runs' chunk with a learned reward, so this run covers both; the reward
    side (labels, fit, relabelling) is checked through the reward model's parameters."""
    overrides = dict(tiny_overrides, seeds=4)
    proc = plumbing_child(["-c", _CHILD, str(tmp_path), json.dumps(overrides)],
                          cwd=tmp_path, xla_flags="--xla_force_host_platform_device_count=4")
    line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT "))
    res = json.loads(line[len("RESULT "):])
    off, on = res["off"], res["auto"]
    assert off["where"] == "1 x cpu" and on["where"] == "4 x cpu"
    assert off["seeds_on"] == off["where"] and on["seeds_on"] == on["where"]
    assert on["eval"].keys() == off["eval"].keys()
    for key in off["eval"]:
        np.testing.assert_allclose(on["eval"][key], off["eval"][key], rtol=1e-4, atol=1e-4,
                                   err_msg=key)
    # each program compiled once per mode: a program's output left on the sharding XLA
    # picked (a fresh critic, replicated) made the sharded run compile its chunk 3 times
    assert off["compiled"] == dict.fromkeys(off["compiled"], 1), off["compiled"]
    assert on["compiled"] == dict.fromkeys(on["compiled"], 2), on["compiled"]
    for part in ("actor", "reward"):
        np.testing.assert_allclose(on[part], off[part], rtol=1e-4, err_msg=part)
        assert all(math.isfinite(x) for x in on[part])
