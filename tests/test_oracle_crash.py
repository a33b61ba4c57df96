"""A labelling process killed with SIGKILL mid-session loses no committed label."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np

from rlvlmf_jax.oracle.cache import LabelCache
from rlvlmf_jax.oracle.mock_server import MockConfig, MockVLMServer

N_PAIRS = 24
CHILD = textwrap.dedent("""
    import sys
    import numpy as np
    from rlvlmf_jax.oracle.base import PairBatch
    from rlvlmf_jax.oracle.config import BackendConfig, OracleConfig
    from rlvlmf_jax.oracle.vlm import VLMOracle

    url, cache = sys.argv[1], sys.argv[2]
    rng = np.random.default_rng(7)
    a = rng.integers(0, 256, (24, 12, 12, 3), dtype=np.uint8)
    b = rng.integers(0, 256, (24, 12, 12, 3), dtype=np.uint8)
    cfg = OracleConfig(backend=BackendConfig(name="mock", base_url=url, model="mock-vlm",
                                             api_key_env=None),
                       cache_path=cache, max_in_flight=2, backoff_base_s=0.01)
    with VLMOracle(cfg, "to open the drawer") as oracle:
        for start in range(0, 24, 2):  # sessions of 2 pairs, like a training loop's
            out = oracle.label(PairBatch(a[start:start + 2], b[start:start + 2]))
            for i in range(2):
                print("committed", start + i, int(out.labels[i]), flush=True)
""")


def run_child(script, url, cache, **kw):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, str(script), url, str(cache)], env=env,
                            stdout=subprocess.PIPE, text=True, **kw)


def test_sigkill_loses_no_committed_label(tmp_path):
    script, cache_path = tmp_path / "child.py", tmp_path / "labels.sqlite"
    script.write_text(CHILD)
    with MockVLMServer(MockConfig(latency_s=0.05, answer="brighter")) as server:
        child = run_child(script, server.openai_url, cache_path)
        committed = []
        deadline = time.monotonic() + 30
        while len(committed) < 8 and time.monotonic() < deadline:
            line = child.stdout.readline()
            if line.startswith("committed"):
                committed.append(tuple(int(x) for x in line.split()[1:]))
        child.send_signal(signal.SIGKILL)  # mid-session: more requests are in flight
        child.wait(10)
        child.stdout.close()
        assert len(committed) >= 8 and child.returncode == -signal.SIGKILL
        with LabelCache(cache_path) as cache:
            survived = len(cache)
        assert survived >= len(committed)  # everything reported was durable
        assert survived < N_PAIRS  # and it really died mid-run

        sent_before = server.counts["requests"]
        finish = run_child(script, server.openai_url, cache_path)
        lines = finish.communicate(timeout=60)[0].splitlines()
        assert finish.returncode == 0
        labels = dict(tuple(int(x) for x in ln.split()[1:]) for ln in lines)
        for i, label in committed:  # the restarted run reads back the same labels
            assert labels[i] == label
        resent = server.counts["requests"] - sent_before
        # Only pairs not committed are asked again (2 calls each); an analysis paid for
        # just before the kill may be reused from the call cache.
        assert 2 * (N_PAIRS - survived) - 2 <= resent <= 2 * (N_PAIRS - survived)
    with LabelCache(cache_path) as cache:
        assert len(cache) == N_PAIRS
        stored = {r.key for r in cache.records()}
    assert len(stored) == N_PAIRS and np.all(np.isin(list(labels.values()), [-1, 0, 1]))
