"""Sharded seeds give the same per-seed results as unsharded ones, on one process and
over two. Three child processes at once (XLA's device count is fixed when JAX
starts): one with 4 CPU devices that runs the seeds unsharded and then sharded over
its 4 devices; and the two processes of one run over ``jax.distributed`` with 2
devices each (rlvlmf_jax.multihost), which stop that run at a checkpoint and resume
it. A file of its own so that pytest-xdist can run it beside the tiny sweep
of tests/test_sweep.py."""

import json
import math
import socket
import subprocess
import sys

import numpy as np
import pytest

_SHARED = """
import json, os, sys
import jax
from rlvlmf_jax import multihost
from rlvlmf_jax.run import config as cfg, sharding
from rlvlmf_jax.run.learned import make_algo
from rlvlmf_jax.run.loop import train

out_dir, overrides = sys.argv[1], json.loads(sys.argv[2])

def per_seed_sums(tree):
    return [float(abs(x).sum()) for x in multihost.to_host(jax.tree.leaves(tree))[0]]

def learned_run(run_dir, resume=False):
    config = cfg.resolve("cartpole", "learned", None, overrides)
    result = train(config, run_dir, resume=resume)
    algo = make_algo(config)  # the run's own (cached): every run here shares it
    return {
        "where": sharding.describe(result.state),
        "eval": {k: v.tolist() for k, v in result.final_eval.items()},
        "actor": per_seed_sums(result.state.seeds.sac.actor_params),
        "reward": per_seed_sums(result.state.seeds.reward_params.reward.params),
        "compiled": {"chunk": algo.trainer.chunk_compiles,
                     **{name: getattr(algo, name)._cache_size()
                        for name in ("refresh", "reset_critic", "learn", "queries")}}}
"""

_ONE_PROCESS = _SHARED + """
assert jax.device_count() == 4, jax.devices()
out = {}
for mode in ("off", "auto"):
    os.environ["RLVLMF_SHARDING"] = mode
    out[mode] = learned_run(f"{out_dir}/{mode}")
    out[mode]["seeds_on"] = json.load(open(f"{out_dir}/{mode}/summary.json"))["seeds_on"]
print("RESULT " + json.dumps(out))
"""

_TWO_PROCESSES = """
from rlvlmf_jax.run import sharding
sharding.maybe_initialize_distributed()  # RLVLMF_DISTRIBUTED=1
""" + _SHARED + """
assert (jax.process_count(), jax.local_device_count()) == (2, 2), jax.devices()
config = cfg.resolve("cartpole", "learned", None, overrides)
stopped = train(config, f"{out_dir}/learned", max_chunks=2)  # its checkpoint: step 200
assert stopped.env_steps == 200, stopped.env_steps
print("RESULT " + json.dumps(learned_run(f"{out_dir}/learned", resume=True)))
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _results(procs, timeout: float = 2400) -> list[dict]:
    """Each child's RESULT line, in the order given; all killed if one fails."""
    try:
        outs = [p.communicate(timeout=timeout) for p in procs]
    finally:
        for p in procs:
            p.kill()
    results = []
    for p, (stdout, stderr) in zip(procs, outs):
        assert p.returncode == 0, stderr[-3000:]
        line = next(x for x in stdout.splitlines() if x.startswith("RESULT "))
        results.append(json.loads(line[len("RESULT "):]))
    return results


def _records(run_dir) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_sharded_seeds_give_the_unsharded_results(tmp_path, tiny_overrides,
                                                  plumbing_children_env):
    """RL-VLM-F, 4 seeds: on one device, over 4 devices of one process, and over 2x2
    devices of two processes. Its chunk is the GT runs' chunk with a learned reward, so
    this run covers both; the reward side (labels, fit, relabelling) is checked through
    the reward model's parameters."""
    # checkpoints at 200 and 400 steps: the two processes' run stops at the first. The
    # GT teacher has no noise: a scripted teacher's random stream is not checkpointed
    args = json.dumps(dict(tiny_overrides, seeds=4,
                           **{"log.checkpoint_every": 200, "oracle.kind": "gt"}))
    cluster = {"RLVLMF_DISTRIBUTED": "1", "JAX_NUM_PROCESSES": "2",
               "JAX_COORDINATOR_ADDRESS": f"localhost:{_free_port()}"}

    def child(code, out, **env):
        return subprocess.Popen([sys.executable, "-c", code, str(tmp_path / out), args],
                                env=plumbing_children_env(**env), cwd=tmp_path, text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE)

    four = "--xla_force_host_platform_device_count=4"
    two = "--xla_force_host_platform_device_count=2"
    procs = [child(_ONE_PROCESS, "one", xla_flags=four)]
    procs += [child(_TWO_PROCESSES, "two", xla_flags=two, **cluster, JAX_PROCESS_ID=str(i))
              for i in (0, 1)]
    one, first, second = _results(procs)
    off, on, spread = one["off"], one["auto"], first

    assert (off["where"], on["where"], spread["where"]) == ("1 x cpu", "4 x cpu", "4 x cpu")
    assert off["seeds_on"] == off["where"] and on["seeds_on"] == on["where"]
    assert first == second  # every process reads the whole state
    for other in (on, spread):  # spread: stopped at its checkpoint and resumed
        assert other["eval"].keys() == off["eval"].keys()
        for key in off["eval"]:
            np.testing.assert_allclose(other["eval"][key], off["eval"][key], rtol=1e-4,
                                       atol=1e-4, err_msg=key)
        for part in ("actor", "reward"):  # sums of |first leaf| per seed
            np.testing.assert_allclose(other[part], off[part], rtol=1e-4, atol=1e-4,
                                       err_msg=part)
            assert all(math.isfinite(x) for x in other[part])
    # each program compiled once per mode: a program's output left on the sharding XLA
    # picked (a fresh critic, replicated) made the sharded run compile its chunk 3 times
    assert off["compiled"] == dict.fromkeys(off["compiled"], 1), off["compiled"]
    assert on["compiled"] == dict.fromkeys(on["compiled"], 2), on["compiled"]
    assert spread["compiled"] == dict.fromkeys(spread["compiled"], 1), spread["compiled"]

    # process 0 alone wrote the run directory: each record once, as in one process
    steps = [r["step"] for r in _records(tmp_path / "two" / "learned")]
    assert steps == [r["step"] for r in _records(tmp_path / "one" / "off")], steps
    assert json.loads((tmp_path / "two/learned/summary.json").read_text())["seeds_on"] == \
        "4 x cpu"
    assert (tmp_path / "two" / "learned" / "reward_alignment.png").is_file()
