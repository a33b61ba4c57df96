"""Labels per second of the VLM oracle against the mock server, by latency and in-flight.

The question it answers: does the client keep ``in_flight`` requests busy all the time,
so that throughput is ``in_flight / latency`` (the target, within 10%) whatever the
model's latency? The mock server runs in its own process (``rlvlmf mock-vlm``) so the
client's threads and the server's do not share a GIL. Every label is a fresh pair (no
cache hits; 64x64 noise images, the most expensive to encode) and is committed to a
fresh SQLite cache, as in a real run. Each configuration first labels one untimed wave
(``in_flight`` pairs) so worker threads and keep-alive connections exist, as they do
after a training run's first session; then ``waves`` waves are timed. The
single-stage prompt makes one HTTP call per label; the two-stage rows make two in a
row, so their target is ``in_flight / (2 * latency)``.

    python benchmarks/oracle_throughput.py            # full grid, about a minute
    python benchmarks/oracle_throughput.py --waves 2  # quicker, noisier
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rlvlmf_jax.oracle.base import PairBatch
from rlvlmf_jax.oracle.config import BackendConfig, OracleConfig
from rlvlmf_jax.oracle.vlm import VLMOracle


def start_server(latency: float) -> tuple[subprocess.Popen, str]:
    cmd = [sys.executable, "-m", "rlvlmf_jax.cli", "mock-vlm", "--port", "0",
           "--latency", str(latency), "--answer", "brighter"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = proc.stdout.readline()  # "mock VLM listening on http://127.0.0.1:PORT ..."
    return proc, line.split()[4]


def measure(url: str, latency: float, in_flight: int, waves: int, prompt: str, seed: int) -> dict:
    calls = 2 if prompt == "two_stage" else 1
    n = in_flight * waves
    rng = np.random.default_rng(seed)
    warm, pairs = (PairBatch(rng.integers(0, 256, (k, 64, 64, 3), dtype=np.uint8),
                             rng.integers(0, 256, (k, 64, 64, 3), dtype=np.uint8))
                   for k in (in_flight, n))
    with tempfile.TemporaryDirectory() as tmp:
        cfg = OracleConfig(
            backend=BackendConfig(name="mock", base_url=url + "/v1", model="mock",
                                  api_key_env=None),
            prompt=prompt, max_in_flight=in_flight, cache_path=str(Path(tmp) / "c.sqlite"),
            timeout_s=30.0)
        with VLMOracle(cfg, "to balance the brown pole on the black cart to be upright") as oracle:
            oracle.label(warm)  # untimed: starts the threads and opens the connections
            start = time.perf_counter()
            out = oracle.label(pairs)
            elapsed = time.perf_counter() - start
            stats = oracle.stats()
    target = in_flight / (calls * latency)
    rate = n / elapsed
    return {"prompt": prompt, "latency_s": latency, "in_flight": in_flight, "labels": n,
            "elapsed_s": round(elapsed, 3), "labels_per_s": round(rate, 3),
            "target_per_s": round(target, 3), "ratio": round(rate / target, 4),
            "ok": int(sum(r == "ok" for r in out.reasons)), "retries": int(stats.get("retries", 0))}


def device() -> str:
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, " \
           f"{platform.system()} {platform.release()}, Python {platform.python_version()}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--latencies", default="0.5,2", help="mock latencies in seconds")
    parser.add_argument("--in-flight", default="1,8,32,64")
    parser.add_argument("--waves", type=int, default=4, help="labels = in_flight x waves")
    parser.add_argument("--two-stage-in-flight", default="32",
                        help="in-flight values also measured with the two-stage prompt ('' = none)")
    parser.add_argument("--out", default=str(Path(__file__).with_suffix(".json")))
    args = parser.parse_args()
    rows = []
    for latency in (float(x) for x in args.latencies.split(",")):
        proc, url = start_server(latency)
        try:
            grid = [("single_stage", int(k)) for k in args.in_flight.split(",")]
            grid += [("two_stage", int(k)) for k in args.two_stage_in_flight.split(",") if k]
            for prompt, k in grid:
                row = measure(url, latency, k, args.waves, prompt, seed=len(rows))
                rows.append(row)
                print(f"  {prompt:12s} latency {latency:.1f} s, {k:2d} in flight: "
                      f"{row['labels_per_s']:7.2f} labels/s (target {row['target_per_s']:.2f}, "
                      f"{row['ratio']:.1%})", flush=True)
        finally:
            proc.terminate()
            proc.wait(10)
    result = {"benchmark": "oracle_throughput", "device": device(), "waves": args.waves,
              "time": time.strftime("%Y-%m-%d %H:%M:%S"), "rows": rows}
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nDevice: {result['device']}\n")
    print("| prompt | latency (s) | in flight | labels | labels/s | target | ratio |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['prompt']} | {r['latency_s']} | {r['in_flight']} | {r['labels']} | "
              f"{r['labels_per_s']:.2f} | {r['target_per_s']:.2f} | {r['ratio']:.1%} |")
    print(f"\nwrote {args.out}")
    return 0 if all(abs(r["ratio"] - 1) <= 0.10 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
