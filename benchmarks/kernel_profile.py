"""Where a compiled program's GPU time goes: kernels by total time, and the idle gaps.

Traces one call of the SAC chunk (``--what sac``) or of the reward fit (``--what fit``)
with ``jax.profiler`` (a Perfetto trace, read back here with the standard library) and
prints, for the device's kernel track: the kernels launched per gradient update, the
busy time against the wall span (the rest is launch gaps and host round trips), and
the heaviest kernels by summed time. It answers the question the throughput tables
cannot: is a step bound by arithmetic, by memory, or by the number of kernels?

Examples (GPU; on a CPU the trace has no device track and the script says so)::

    python benchmarks/kernel_profile.py --what sac sac.compute_dtype=bfloat16 \\
        train.update_unroll=10 --out sac_profile.json
    python benchmarks/kernel_profile.py --what fit --out fit_profile.json

``--seed-vmap`` runs the one-seed program as the library did before ``vmap_seeds``:
under a ``jax.vmap`` over a seed axis of size one (the chunk's seed vmaps, or the
reward fit as the RL-VLM-F loop calls it per seed), for an A/B in one call.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import gzip
import json
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from _timing import device_name, output_file  # benchmarks/_timing.py


def read_trace(log_dir: Path) -> list[dict]:
    """The complete events (``ph == "X"``) of the newest Perfetto trace under
    ``log_dir``, each with its process name added as ``"process"``."""
    paths = sorted(log_dir.rglob("perfetto_trace.json.gz"), key=lambda p: p.stat().st_mtime)
    if not paths:
        raise FileNotFoundError(f"no perfetto_trace.json.gz under {log_dir}")
    with gzip.open(paths[-1], "rt") as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {e["pid"]: e["args"]["name"] for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    return [{**e, "process": names.get(e.get("pid"), str(e.get("pid")))}
            for e in events if e.get("ph") == "X" and "dur" in e]


def busy_time(events: list[dict]) -> float:
    """Microseconds covered by at least one event (overlaps counted once)."""
    spans = sorted((e["ts"], e["ts"] + e["dur"]) for e in events)
    total, end = 0.0, -np.inf
    for start, stop in spans:
        if stop > end:
            total += stop - max(start, end)
            end = stop
    return total


def device_events(events: list[dict]) -> list[dict]:
    """Kernel and memcpy events of the GPU's streams (XLA names the processes
    ``/device:GPU:0 ...``); the host's threads are left out."""
    return [e for e in events if "GPU" in e["process"] or "gpu" in e["process"]]


def summarise(events: list[dict], updates: int, top: int) -> dict:
    dev = device_events(events)
    processes = dict(collections.Counter(e["process"] for e in events))
    if not dev:
        return {"error": "no GPU events in the trace (run this on the GPU machine)",
                "processes": processes}
    span = max(e["ts"] + e["dur"] for e in dev) - min(e["ts"] for e in dev)
    busy = busy_time(dev)
    by_name = collections.defaultdict(lambda: [0, 0.0])
    for e in dev:
        by_name[e["name"]][0] += 1
        by_name[e["name"]][1] += e["dur"]
    ranked = sorted(by_name.items(), key=lambda kv: -kv[1][1])
    total = sum(v[1] for v in by_name.values())
    return {
        "processes": processes, "updates": updates, "device_events": len(dev),
        "events_per_update": len(dev) / max(updates, 1),
        "span_us": span, "busy_us": busy, "busy_fraction": busy / span,
        "us_per_update_wall": span / max(updates, 1),
        "us_per_update_busy": busy / max(updates, 1),
        "median_kernel_us": float(np.median([e["dur"] for e in dev])),
        "top": [{"name": n[:90], "count": c, "total_us": t, "share": t / total}
                for n, (c, t) in ranked[:top]],
    }


def profile(fn, log_dir: Path) -> list[dict]:
    """Runs ``fn`` (already compiled and warm) once under the profiler."""
    with jax.profiler.trace(str(log_dir), create_perfetto_trace=True):
        jax.block_until_ready(fn())
    return read_trace(log_dir)


def sac_chunk(overrides: dict, chunk_steps: int, seed_vmap: bool = False):
    """A warm, compiled SAC chunk of the ``cartpole`` preset and its update count."""
    from rlvlmf_jax import envs
    from rlvlmf_jax.run import config as cfg
    from rlvlmf_jax.sac import Trainer, rollout, training

    if seed_vmap:  # the chunk as it was: one seed vmapped like many
        training.vmap_seeds = lambda fn, in_axes=0: jax.vmap(fn, in_axes=in_axes)

    base = cfg.resolve("cartpole", "gt", "cartpole", overrides)
    train = dataclasses.replace(base.train, learning_starts=0, chunk_steps=chunk_steps,
                                buffer_capacity=100_000)
    trainer = Trainer(envs.make("cartpole"), base.sac, train,
                      rollout.REWARD_SOURCES["gt"])
    box = {"state": trainer.init(jax.random.PRNGKey(0), 1)}
    t0 = time.perf_counter()
    chunk = trainer.compiled_chunk(box["state"])
    compile_s = time.perf_counter() - t0

    def call():
        box["state"], metrics = chunk(box["state"])
        return metrics

    jax.block_until_ready(call())  # warm-up: the buffer fills, caches settle
    t0 = time.perf_counter()
    jax.block_until_ready(call())
    wall = time.perf_counter() - t0
    updates = int(chunk_steps * train.updates_per_step)
    return call, updates, {"compile_s": compile_s, "untraced_wall_s": wall,
                           "env_steps_per_s": chunk_steps / wall}


def reward_fit(labels: int, epochs: int, seed_vmap: bool = False):
    """A warm, compiled reward fit (the authors' CNN, 48x48, 3 members, batch 64);
    with ``seed_vmap`` under a ``jax.vmap`` over one seed, as the loop once ran it."""
    import jax.numpy as jnp

    from rlvlmf_jax import reward as rwd

    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (2, labels, 48, 48, 3), dtype=np.uint8)
    data = rwd.make_preference_dataset(frames[0], frames[1],
                                       rng.integers(0, 2, labels).astype(np.float32))
    state = rwd.create_reward_state(jax.random.key(0), (48, 48, 3))

    def fit(s, d, k):
        return rwd.fit_loop(s, d, k, jnp.int32(epochs), jnp.float32(2.0), 64)[1]

    fit_jit = jax.jit(jax.vmap(fit) if seed_vmap else fit)
    args = (state, data, jax.random.key(1))
    if seed_vmap:
        args = jax.tree.map(lambda x: x[None], args)

    def call():
        metrics = fit_jit(*args)
        return jax.tree.map(lambda x: x[0], metrics) if seed_vmap else metrics

    t0 = time.perf_counter()
    jax.block_until_ready(call())
    first_call_s = time.perf_counter() - t0  # the compile and one fit
    t0 = time.perf_counter()
    metrics = jax.block_until_ready(call())
    wall = time.perf_counter() - t0
    updates = int(metrics["reward/updates"])
    return call, updates, {"first_call_s": first_call_s, "untraced_wall_s": wall,
                           "ms_per_update": 1e3 * wall / updates}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--what", choices=["sac", "fit"], default="sac")
    p.add_argument("--chunk-steps", type=int, default=2000, help="sac: env steps traced")
    p.add_argument("--labels", type=int, default=2000, help="fit: labelled pairs")
    p.add_argument("--epochs", type=int, default=2, help="fit: passes traced")
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--seed-vmap", action="store_true",
                   help="one seed under jax.vmap, as before vmap_seeds (an A/B)")
    p.add_argument("--out", type=output_file, help="write the summary as JSON here")
    p.add_argument("overrides", nargs="*", help="sac: config overrides, section.key=value")
    args = p.parse_args(argv)
    from rlvlmf_jax.run import config as cfg

    if args.what == "sac":
        call, updates, timing = sac_chunk(cfg.parse_overrides(args.overrides), args.chunk_steps,
                                          args.seed_vmap)
    else:
        call, updates, timing = reward_fit(args.labels, args.epochs, args.seed_vmap)
    with tempfile.TemporaryDirectory() as tmp:
        summary = summarise(profile(call, Path(tmp)), updates, args.top)
    result = {"device": device_name(), "what": args.what, "overrides": args.overrides,
              "seed_vmap": args.seed_vmap,
              **timing, **summary}
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "top"}))
    for row in result.get("top", []):
        print(f"{row['total_us']:10.0f} us {row['share']:6.1%} x{row['count']:6d}  {row['name']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
