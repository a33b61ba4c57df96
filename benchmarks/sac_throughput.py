"""Throughput of the compiled SAC training chunk, and end-to-end training runs.

Grid mode (default): for every (num_envs, updates_per_step, seeds) it builds the
chunk of a task with a preset's networks, compiles it (timed separately), runs one
warm-up chunk, then times ``--chunks`` chunks. Every iteration makes updates
(``learning_starts = 0``), so the numbers are the steady state of training. Reported
per configuration: compile seconds, environment steps/s and gradient updates/s summed
over seeds, and the same per seed.

End-to-end mode (``--e2e``): a whole ``rlvlmf train`` run (the host loop with
evaluation, logging and checkpoints) of ``--steps`` steps per seed, reporting
wall time, compile time and the final deterministic evaluation, and where the wall went:
start-up to the chunk's compile (``startup_s``: set-up and the initial state), the
chunk's compile (``compile_s``), the chunks alone (``chunks_s``, and the env steps/s they
make), the evaluations with their compile (``evals_s``), and the rest (``other_s``: the
final checkpoint and summary, the host loop's ends).

Examples::

    python benchmarks/sac_throughput.py --quick                  # CPU smoke run
    python benchmarks/sac_throughput.py --preset cartpole --envs 16,64,256 \\
        --utd 1,0.25 --seeds 1,16 --out sac_grid.json            # GPU grid
    python benchmarks/sac_throughput.py --e2e --preset cartpole --steps 1000000 \\
        --seeds 1 --out e2e_1seed.json                           # 1M steps, UTD 1

Results are JSON (``--out``) with the device named, and a table on stdout.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import re
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from _timing import fill_defaults, output_file  # benchmarks/_timing.py
from rlvlmf_jax.run import config as cfg
from rlvlmf_jax.run import loop
from rlvlmf_jax.run.logger import read
from rlvlmf_jax.sac import Trainer, rollout


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x]


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x]


def device_info() -> dict:
    d = jax.devices()[0]
    return {"platform": d.platform, "device": d.device_kind, "jax": jax.__version__,
            "devices": jax.device_count()}


def grid_point(base: cfg.RunConfig, task, num_envs: int, utd: float, seeds: int,
               chunk_steps: int, chunks: int) -> dict:
    train = dataclasses.replace(
        base.train, num_envs=num_envs, updates_per_step=utd, learning_starts=0,
        chunk_steps=chunk_steps,
        buffer_capacity=max(num_envs, min(base.train.buffer_capacity, 100_000)),
    )
    trainer = Trainer(task, base.sac, train, rollout.REWARD_SOURCES[base.reward])
    state = trainer.init(jax.random.PRNGKey(0), seeds)
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    chunk = trainer.compiled_chunk(state)
    compile_s = time.perf_counter() - t0
    ops = hlo_op_counts(chunk.as_text())
    state, m = chunk(state)  # warm-up
    jax.block_until_ready(m)
    t0 = time.perf_counter()
    for _ in range(chunks):
        state, m = chunk(state)
    jax.block_until_ready(m)
    wall = time.perf_counter() - t0
    env_steps = seeds * chunk_steps * chunks
    updates = seeds * float(np.asarray(m["train/updates"])[0]) * chunks
    return {
        "num_envs": num_envs, "updates_per_step": utd, "seeds": seeds,
        "chunk_steps": chunk_steps, "chunks_timed": chunks,
        "compile_s": round(compile_s, 2), "wall_s": round(wall, 3),
        "env_steps_per_s": env_steps / wall, "updates_per_s": updates / wall,
        "env_steps_per_s_per_seed": env_steps / wall / seeds,
        "updates_per_s_per_seed": updates / wall / seeds,
        "hlo_ops": ops,
    }


def hlo_op_counts(hlo_text: str) -> dict[str, int]:
    """Kernel-launching instructions in a compiled module (fusions, library calls,
    loops, conditionals): on a GPU each fusion and custom call is a kernel, and each
    loop trip and conditional a host round trip, so these explain launch-bound time."""
    counts = {}
    for op in ("fusion", "custom-call", "while", "conditional", "copy-start", "all-reduce"):
        counts[op] = len(re.findall(rf"\s{op}\(", hlo_text))
    return counts


def run_grid(args, base: cfg.RunConfig) -> list[dict]:
    from rlvlmf_jax import envs

    task = envs.make(base.task)
    rows = []
    for n, utd, s in itertools.product(_ints(args.envs), _floats(args.utd), _ints(args.seeds)):
        if (n * utd >= 1 and abs(n * utd - round(n * utd)) > 1e-9) or n * utd <= 0:
            continue
        chunk_steps = max(n, args.chunk_steps // n * n)
        row = grid_point(base, task, n, utd, s, chunk_steps, args.chunks)
        rows.append(row)
        print(_fmt(row), flush=True)
    return rows


def run_e2e(args, base: cfg.RunConfig) -> list[dict]:
    rows = []
    for s in _ints(args.seeds):
        config = cfg.validated(dataclasses.replace(base, seeds=s))
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            result = loop.train(config, Path(tmp) / "run")
            wall = time.perf_counter() - t0
            records = read(Path(tmp) / "run" / "metrics.jsonl")
        # where the wall went: see the module doc (startup_s ... other_s)
        chunks = sum(r.get("time/chunk_s") or 0.0 for r in records)
        evals = sum(r.get("time/eval_s") or 0.0 for r in records)
        row = {"seeds": s, "steps_per_seed": config.steps, "num_envs": config.train.num_envs,
               "updates_per_step": config.train.updates_per_step, "wall_s": round(wall, 1),
               "startup_s": round(result.startup_s, 1),
               "compile_s": round(result.compile_s, 1), "chunks_s": round(chunks, 1),
               "evals_s": round(evals, 1),
               "other_s": round(wall - result.startup_s - result.compile_s - chunks - evals, 1),
               "env_steps_per_s_end_to_end": s * config.steps / wall,
               "env_steps_per_s_chunks": s * config.steps / max(chunks, 1e-9)}
        for key, values in result.final_eval.items():
            row[key] = [float(v) for v in np.asarray(values)]
            row[f"{key}/mean"] = float(np.mean(values))
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def _fmt(r: dict) -> str:
    return (f"envs {r['num_envs']:5d}  utd {r['updates_per_step']:5g}  seeds {r['seeds']:3d}  "
            f"compile {r['compile_s']:6.1f}s  env steps/s {r['env_steps_per_s']:10.0f}  "
            f"updates/s {r['updates_per_s']:9.0f}  (per seed: {r['env_steps_per_s_per_seed']:8.0f}"
            f" / {r['updates_per_s_per_seed']:7.0f})")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="cartpole")
    p.add_argument("--preset", default="cartpole", help="networks and batch from this preset")
    p.add_argument("--envs", help="num_envs values (default: 16,64,256; --quick: 8)")
    p.add_argument("--utd", help="updates_per_step values (default: 1,0.25; --quick: 0.5)")
    p.add_argument("--seeds", help="seed counts (default: 1,16; --quick: 1,4, with --e2e 1,2)")
    p.add_argument("--chunk-steps", type=int,
                   help="env steps per seed per chunk (default: 4096; --quick: 64)")
    p.add_argument("--chunks", type=int,
                   help="timed chunks per configuration (default: 3; --quick: 2)")
    p.add_argument("--e2e", action="store_true", help="whole training runs instead of the grid")
    p.add_argument("--steps", type=int,
                   help="--e2e: env steps per seed (default: 1M; --quick: 4000)")
    p.add_argument("--quick", action="store_true",
                   help="tiny CPU smoke run: other defaults, what you pass still wins")
    p.add_argument("--out", type=output_file, help="write JSON results here")
    p.add_argument("overrides", nargs="*", help="config overrides, section.key=value")
    args = p.parse_args(argv)

    fill_defaults(args, full={"envs": "16,64,256", "utd": "1,0.25", "seeds": "1,16",
                              "chunk_steps": 4096, "chunks": 3, "steps": 1_000_000},
                  quick={"envs": "8", "utd": "0.5", "seeds": "1,2" if args.e2e else "1,4",
                         "chunk_steps": 64, "chunks": 2, "steps": 4000})
    overrides = cfg.parse_overrides(args.overrides)
    if args.quick:
        overrides = {"sac.actor_hidden": "64,64", "sac.critic_hidden": "64,64",
                     "sac.batch_size": 64, **overrides}
        if args.e2e:
            overrides = {"train.chunk_steps": 1000, "eval.every": 0, **overrides}
    overrides.setdefault("log.progress", "false")
    if args.e2e:
        overrides["steps"] = args.steps
        # One checkpoint (the final one), as a run would end; a full-state save every
        # 50k steps (replay buffers included) would time the disk, not the learner.
        overrides.setdefault("log.checkpoint_every", 0)
    base = cfg.resolve(args.task, "gt", args.preset, overrides)

    info = {**device_info(), "mode": "e2e" if args.e2e else "grid", "task": args.task,
            "preset": args.preset, "sac": dataclasses.asdict(base.sac),
            "train": dataclasses.asdict(base.train), "argv": sys.argv[1:]}
    print(json.dumps({k: info[k] for k in ("platform", "device", "jax", "mode", "task")}))
    rows = run_e2e(args, base) if args.e2e else run_grid(args, base)
    if args.out:
        Path(args.out).write_text(json.dumps({**info, "results": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
