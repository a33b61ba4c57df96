"""The whole RL-VLM-F loop, end to end, and what a slow oracle costs it.

For each oracle latency (``--latencies``, seconds per pair, ``--in-flight`` pairs at a
time; 0 = the scripted teacher answering at once) it runs ``rlvlmf train TASK
--reward learned --oracle gt`` for ``--steps`` steps per seed with the preset's
schedule (the paper's, for CartPole: 50 pairs every 5000 steps, 10000 labels,
1000 unsupervised steps) and reports:

* ``wall_s`` -- the whole run, compile, pre-training, sessions, relabelling and the
  final evaluation included;
* ``env_steps_per_s`` -- env steps after pre-training over the wall time they took,
  boundary to boundary: what the run achieves with every host-side pause in it
  (labels absorbed, reward fits, relabelling, queries), compiles after the first
  learned chunk excluded only by starting the count one chunk late. The last chunk
  holds the wait for every label still in flight when the steps run out (a slow
  oracle's backlog, learned before the run ends); ``env_steps_per_s_before_drain``
  leaves that chunk out, and ``chunk_walls_s`` lists every timed chunk;
* ``labels`` -- labels per seed that came back, and how many were still in flight.

A latency run reuses the compiled programs of the zero-latency run before it (same
configuration), so its wall time has no compile in it; compare env steps/s.

Examples::

    python benchmarks/rlvlmf_throughput.py --quick                      # CPU smoke
    python benchmarks/rlvlmf_throughput.py --steps 1000000 --latencies 0,2 \\
        --in-flight 32 --out rlvlmf.json                                 # H100
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _timing import fill_defaults, output_file  # benchmarks/_timing.py
from rlvlmf_jax.run import config as cfg
from rlvlmf_jax.run.learned import train_learned
from rlvlmf_jax.run.logger import read


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x]


def steady_from(config: cfg.RunConfig) -> int:
    """The env step after which chunks are timed: pre-training over and the learned
    chunk compiled (two chunks past the critic reset)."""
    return (config.train.learning_starts + config.pebble.unsup_steps
            + 2 * config.train.chunk_steps)


def one_run(base: cfg.RunConfig, latency: float, in_flight: int,
            run_dir: Path | None = None) -> dict:
    """One training run; its run directory goes to ``run_dir`` when given (a call cut
    short then still returns the metrics it logged), else to a temporary folder."""
    config = cfg.validated(cfg.apply(base, {"oracle.latency_s": latency,
                                            "oracle.in_flight": in_flight}))
    with tempfile.TemporaryDirectory() as tmp:
        out = run_dir or Path(tmp) / "run"
        t0 = time.perf_counter()
        result = train_learned(config, out)
        wall = time.perf_counter() - t0
        records = read(out / "metrics.jsonl")
        summary = json.loads((out / "summary.json").read_text())
    start = steady_from(config)
    steady = [r for r in records if "time/wall_s" in r and r["step"] > start]
    chunk_steps = config.seeds * config.train.chunk_steps
    last = max((r for r in records if "labels/count" in r), key=lambda r: r["step"], default={})
    row = {
        "latency_s": latency, "in_flight": in_flight, "seeds": config.seeds,
        "steps_per_seed": config.steps, "wall_s": round(wall, 1),
        "first_chunk_s": round(result.compile_s, 1),
        "env_steps_per_s": (len(steady) * chunk_steps / sum(r["time/wall_s"] for r in steady))
        if steady else float("nan"),
        "env_steps_per_s_chunk_only": (len(steady) * chunk_steps
                                       / sum(r["time/chunk_s"] for r in steady))
        if steady else float("nan"),
        # None (JSON null) where too few chunks are timed to leave the last one out
        "env_steps_per_s_before_drain": (
            (len(steady) - 1) * chunk_steps / sum(r["time/wall_s"] for r in steady[:-1]))
        if len(steady) > 1 else None,
        "last_chunk_wall_s": steady[-1]["time/wall_s"] if steady else float("nan"),
        "chunk_walls_s": [round(r["time/wall_s"], 3) for r in steady],
        "env_steps_per_s_end_to_end": config.seeds * config.steps / wall,
        "labels_sent_per_seed": summary.get("labels/sent_per_seed"),
        "labels_stored_per_seed": last.get("labels/count"),
        "label_accuracy": last.get("labels/accuracy"),
        "spearman_replay": summary.get("analysis/spearman_replay"),
    }
    for key, values in result.final_eval.items():
        row[f"{key}/mean"] = float(np.mean(values))
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="cartpole")
    p.add_argument("--preset", help="config preset (default: cartpole; --quick: cartpole_cpu)")
    p.add_argument("--steps", type=int, help="env steps per seed (default: 1M; --quick: 5000)")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--latencies", help="seconds per pair, comma-separated (default: 0,2; "
                   "--quick: 0,0.05)")
    p.add_argument("--in-flight", type=int, default=32, help="pairs answered at once")
    p.add_argument("--quick", action="store_true",
                   help="tiny CPU smoke run: other defaults, what you pass still wins")
    p.add_argument("--out", type=output_file, help="write JSON results here")
    p.add_argument("--run-dirs", help="keep each run's directory under this folder")
    p.add_argument("overrides", nargs="*", help="config overrides, section.key=value")
    args = p.parse_args(argv)

    overrides = cfg.parse_overrides(args.overrides)
    fill_defaults(args, full={"preset": "cartpole", "steps": 1_000_000, "latencies": "0,2"},
                  quick={"preset": "cartpole_cpu", "steps": 5000, "latencies": "0,0.05"})
    preset = args.preset
    overrides = {"steps": args.steps, "seeds": args.seeds, "oracle.kind": "gt",
                 "log.progress": "false", "log.tensorboard": "false",
                 "log.checkpoint_every": 0, "eval.every": 0, **overrides}
    base = cfg.resolve(args.task, "learned", preset, overrides)
    if base.steps <= steady_from(base):
        p.error(f"--steps {base.steps} ends before any chunk is timed (timing starts "
                f"after step {steady_from(base)}: pre-training, then two chunks to compile)")

    import jax

    d = jax.devices()[0]
    info = {"platform": d.platform, "device": d.device_kind, "jax": jax.__version__,
            "task": args.task, "preset": preset, "argv": sys.argv[1:],
            "pebble": dataclasses.asdict(base.pebble), "train": dataclasses.asdict(base.train),
            "sac": dataclasses.asdict(base.sac)}
    print(json.dumps({k: info[k] for k in ("platform", "device", "jax", "task", "preset")}),
          flush=True)
    rows = []
    for latency in _floats(args.latencies):
        run_dir = Path(args.run_dirs) / f"latency_{latency:g}" if args.run_dirs else None
        rows.append(one_run(base, latency, args.in_flight, run_dir))
        print(json.dumps(rows[-1]), flush=True)
        if args.out:  # after every run: a call cut short keeps what it measured
            Path(args.out).write_text(json.dumps({**info, "results": rows}, indent=2) + "\n")
    if len(rows) > 1 and rows[0]["latency_s"] == 0:
        for r in rows[1:]:
            r["ratio_to_zero_latency"] = r["env_steps_per_s"] / rows[0]["env_steps_per_s"]
            before = r["env_steps_per_s_before_drain"]
            zero = rows[0]["env_steps_per_s_before_drain"]
            r["ratio_before_drain"] = before / zero if before and zero else None
            drain = (f"{100 * r['ratio_before_drain']:.1f}% before the final wait for labels"
                     if r["ratio_before_drain"] else
                     "too few timed chunks to leave out the final wait for labels")
            print(f"latency {r['latency_s']} s x {r['in_flight']} in flight: "
                  f"{100 * r['ratio_to_zero_latency']:.1f}% of the zero-latency env steps/s "
                  f"({drain})")
    if args.out:
        Path(args.out).write_text(json.dumps({**info, "results": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
