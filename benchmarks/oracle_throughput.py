"""Labels per second of the VLM oracle against the mock server, by latency and in-flight.

The question it answers: does the client keep ``in_flight`` requests busy all the time,
so that throughput is ``in_flight / latency`` (the target, within 10%) whatever the
model's latency? The mock server runs in its own process (``rlvlmf mock-vlm``) so the
client's threads and the server's do not share a GIL. Every label is a fresh pair (no
cache hits; 64x64 noise images, the most expensive to encode) and is committed to a
fresh SQLite cache, as in a real run. Each configuration first labels one untimed wave
(``in_flight`` pairs) so worker threads and keep-alive connections exist, as they do
after a training run's first session; then about ``--seconds`` of waves are timed. The
single-stage prompt makes one HTTP call per label; the two-stage rows make two in a
row, so their target is ``in_flight / (2 * latency)``.

    python benchmarks/oracle_throughput.py               # full grid, about 1.5 minutes
    python benchmarks/oracle_throughput.py --seconds 2   # quicker, noisier
    python benchmarks/oracle_throughput.py --latencies 0.5 --in-flight 64 \\
        --two-stage-in-flight '' --out /tmp/row.json     # one row, about 7 s

It writes JSON (``--out``, default next to this file) naming the machine: CPU model,
CPU count (and how many this process may use), OS, Python, and the 1/5/15-minute load
average before and after; each row also records the 1-minute load when it started, the
client's and the mock's CPU use. Other work on a shared machine skews every number:
compare rows measured at similar load.
The exit status is 1 if any row misses the target.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _timing import output_file  # benchmarks/_timing.py

from rlvlmf_jax.oracle.base import PairBatch
from rlvlmf_jax.oracle.config import BackendConfig, OracleConfig
from rlvlmf_jax.oracle.vlm import VLMOracle


def start_server(latency: float) -> tuple[subprocess.Popen, str]:
    cmd = [sys.executable, "-m", "rlvlmf_jax.oracle.mock_server", "--port", "0",
           "--latency", str(latency), "--answer", "random"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    for line in proc.stdout:  # "mock VLM listening on http://127.0.0.1:PORT ..."
        if line.startswith("mock VLM listening on"):
            return proc, line.split()[4]
    raise RuntimeError("the mock server did not start")


def server_cpu_s(proc: subprocess.Popen) -> float:
    """CPU seconds the mock server process has used (Linux /proc; 0 elsewhere)."""
    try:
        fields = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return 0.0


def measure(proc: subprocess.Popen, url: str, latency: float, in_flight: int, waves: int,
            prompt: str, seed: int) -> dict:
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
            load_1min = (load() or [None])[0]
            cpu, server_cpu, start = time.process_time(), server_cpu_s(proc), time.perf_counter()
            out = oracle.label(pairs)
            elapsed = time.perf_counter() - start
            cpu, server_cpu = time.process_time() - cpu, server_cpu_s(proc) - server_cpu
            stats = oracle.stats()
    target = in_flight / (calls * latency)
    rate = n / elapsed
    return {"prompt": prompt, "latency_s": latency, "in_flight": in_flight, "labels": n,
            "elapsed_s": round(elapsed, 3), "labels_per_s": round(rate, 3),
            "target_per_s": round(target, 3), "ratio": round(rate / target, 4),
            "ok": int(sum(r == "ok" for r in out.reasons)), "retries": int(stats.get("retries", 0)),
            "http_calls": int(stats.get("http_calls", 0)),
            "load_1min": load_1min,
            "client_cpu_ms_per_label": round(cpu / n * 1e3, 2),
            "client_cpu_cores": round(cpu / elapsed, 3),
            "server_cpu_cores": round(server_cpu / elapsed, 3)}


def cpu_model() -> str:
    """The CPU's marketing name (Linux), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict:
    """What the numbers depend on: the client is CPU-bound at high request rates."""
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"cpu": cpu_model(), "cpu_count": os.cpu_count(), "usable_cpus": usable,
            "os": f"{platform.system()} {platform.release()}",
            "python": platform.python_version()}


def device(m: dict) -> str:
    return f"{m['cpu']}, {m['cpu_count']} CPU cores, {m['os']}, Python {m['python']}"


def load() -> list[float]:
    """The 1/5/15-minute load averages: other work on a shared machine skews every number."""
    return [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else []


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--latencies", default="0.5,2",
                        help="mock answer latencies in seconds (default: %(default)s)")
    parser.add_argument("--in-flight", default="1,8,32,64",
                        help="requests in flight, single-stage prompt (default: %(default)s)")
    parser.add_argument("--seconds", type=float, default=5.0,
                        help="timed seconds per configuration (labels = in_flight x waves, "
                        "waves = max(4, seconds / per-label latency))")
    parser.add_argument("--two-stage-in-flight", default="32",
                        help="in-flight values also measured with the two-stage prompt "
                        "('' = none; default: %(default)s)")
    parser.add_argument("--out", type=output_file, default=str(Path(__file__).with_suffix(".json")),
                        help="JSON results file (default: %(default)s)")
    args = parser.parse_args()
    rows, load_before = [], load()
    for latency in (float(x) for x in args.latencies.split(",")):
        proc, url = start_server(latency)
        try:
            grid = [("single_stage", int(k)) for k in args.in_flight.split(",")]
            grid += [("two_stage", int(k)) for k in args.two_stage_in_flight.split(",") if k]
            for prompt, k in grid:
                per_label = latency * (2 if prompt == "two_stage" else 1)
                waves = max(4, math.ceil(args.seconds / per_label))
                row = measure(proc, url, latency, k, waves, prompt, seed=len(rows))
                rows.append(row)
                print(f"  {prompt:12s} latency {latency:.1f} s, {k:2d} in flight: "
                      f"{row['labels_per_s']:7.2f} labels/s (target {row['target_per_s']:.2f}, "
                      f"{row['ratio']:.1%})", flush=True)
        finally:
            proc.terminate()
            proc.wait(10)
    m = machine()
    result = {"benchmark": "oracle_throughput", "device": device(m), "machine": m,
              "load_average": {"before": load_before, "after": load()},
              "time": time.strftime("%Y-%m-%d %H:%M:%S"), "rows": rows}
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nDevice: {result['device']}; load average (1/5/15 min) {load_before} before, "
          f"{result['load_average']['after']} after\n")
    print("| prompt | latency (s) | in flight | labels | labels/s | target | ratio | "
          "client CPU (cores) | mock CPU (cores) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['prompt']} | {r['latency_s']} | {r['in_flight']} | {r['labels']} | "
              f"{r['labels_per_s']:.2f} | {r['target_per_s']:.2f} | {r['ratio']:.1%} | "
              f"{r['client_cpu_cores']:.2f} | {r['server_cpu_cores']:.2f} |")
    print(f"\nwrote {args.out}")
    return 0 if all(abs(r["ratio"] - 1) <= 0.10 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
