"""SAC with the GT dense reward on the MetaWorld tasks: learning curves and wall times.

Issue 6's learning benchmark: ``rlvlmf train TASK --reward gt --config metaworld`` for
each task (the authors' SAC, 1M steps by default), the tasks side by side as separate
processes on the same device (each is launch-bound, so they share a GPU well), each
capped by ``--limit`` seconds so that a cut-off run still reports the evaluations it
made. Training starts from randomised object and goal poses, as evaluation always
does (``random_initial_states=true``; a later override wins). Run directories go to ``--work`` (a full-state checkpoint with a 1M replay buffer
is large); only the curves come back: JSON (``--out``) with per-task evaluations
(step, success rate, return), wall time, the final evaluation and the device, and a
PNG of success rate against environment steps.

    python benchmarks/metaworld_sac_gt.py --quick                      # CPU smoke
    python benchmarks/metaworld_sac_gt.py --limit 560 --out mw_sac.json   # one H100
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _timing import fill_defaults, output_file  # benchmarks/_timing.py

TASKS = ("drawer-open", "soccer", "sweep-into")


def command(task: str, steps: int, run_dir: Path, eval_every: int, extra: list[str]) -> list:
    return [sys.executable, "-m", "rlvlmf_jax.cli", "train", task, "--reward", "gt",
            "--config", "metaworld", "--steps", str(steps), "--out", str(run_dir),
            "log.progress=false", "log.checkpoint_every=0", "log.tensorboard=false",
            "random_initial_states=true", f"eval.every={eval_every}", *extra]


def curve(run_dir: Path) -> dict:
    """Evaluations and speed from a run's metrics.jsonl (complete or cut off)."""
    path = run_dir / "metrics.jsonl"
    rows = [json.loads(line) for line in path.read_text().splitlines()] if path.is_file() else []
    evals = [{"step": r["step"], "success_rate": r["eval/success_rate"],
              "return": r.get("eval/return"),
              "success_per_seed": r.get("eval/success_rate/per_seed")}
             for r in rows if "eval/success_rate" in r]
    speed = [r["time/env_steps_per_s"] for r in rows if "time/env_steps_per_s" in r]
    summary = run_dir / "summary.json"
    return {"evals": evals, "env_steps_per_s_last": speed[-1] if speed else None,
            "finished": summary.is_file(),
            "summary": json.loads(summary.read_text()) if summary.is_file() else None}


def _device(run_dir: Path) -> str:
    """The device a run recorded (this process never starts JAX: on a GPU it would
    take memory the runs need)."""
    try:
        about = json.loads((run_dir / "config.json").read_text()).get("_about", {})
    except (OSError, ValueError):
        return "unknown"
    return f"{about.get('devices', 1)} x {about.get('device', '?')}"


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(4 * len(results), 3), squeeze=False)
    for ax, (task, r) in zip(axes[0], results.items()):
        steps = [e["step"] for e in r["evals"]]
        ax.plot(steps, [e["success_rate"] for e in r["evals"]], marker="o",
                label="mean over seeds")
        per_seed = [e.get("success_per_seed") for e in r["evals"]]
        if per_seed and all(per_seed):
            for i, seed in enumerate(zip(*per_seed)):
                ax.plot(steps, seed, lw=0.8, alpha=0.6, label=f"seed {i}")
            ax.legend(fontsize=7)
        ax.axhline(0.8, color="grey", ls="--", lw=1)
        ax.set(title=f"{task} ({r['wall_s']:.0f} s)", xlabel="env steps",
               ylabel="eval success rate", ylim=(-0.05, 1.05))
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", nargs="+", choices=TASKS,
                   help="default: all three; --quick: the first")
    p.add_argument("--steps", type=int, help="env steps per task (default: 1M; --quick: 400)")
    p.add_argument("--eval-every", type=int, help="default: 50000; --quick: 200")
    p.add_argument("--limit", type=float, default=None, help="seconds per run, then stop")
    p.add_argument("--work", help="run directories here (default: a temporary folder)")
    p.add_argument("--quick", action="store_true",
                   help="tiny CPU smoke run: other defaults, what you pass still wins")
    p.add_argument("--out", type=output_file, help="JSON here; the PNG next to it")
    p.add_argument("overrides", nargs="*", help="config overrides for every run")
    args = p.parse_args(argv)
    fill_defaults(args, full={"tasks": list(TASKS), "steps": 1_000_000, "eval_every": 50_000},
                  quick={"tasks": list(TASKS[:1]), "steps": 400, "eval_every": 200})
    extra = list(args.overrides)
    if args.quick:
        extra = ["sac.actor_hidden=32,32", "sac.critic_hidden=32,32", "sac.batch_size=32",
                 "train.num_envs=2", "train.learning_starts=100", "train.chunk_steps=200",
                 "train.buffer_capacity=1000", "eval.episodes=1", *extra]
    work = Path(args.work or tempfile.mkdtemp(prefix="mw_sac_"))
    work.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if len(args.tasks) > 1:  # several processes on one GPU: none may take all its memory
        env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{0.9 / len(args.tasks):.2f}")
    procs, started = {}, time.perf_counter()
    for task in args.tasks:
        log = open(work / f"{task}.log", "w")
        procs[task] = (subprocess.Popen(command(task, args.steps, work / task, args.eval_every,
                                                extra), stdout=log, stderr=log, env=env),
                       time.perf_counter())
    results = {}
    for task, (proc, t0) in procs.items():
        try:
            rc = proc.wait(timeout=None if args.limit is None
                           else max(1.0, args.limit - (time.perf_counter() - t0)))
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = proc.wait()
        results[task] = {"returncode": rc, "wall_s": time.perf_counter() - t0,
                         **curve(work / task)}
        last = results[task]["evals"][-1] if results[task]["evals"] else None
        print(f"{task:12s} rc {rc:4d}  wall {results[task]['wall_s']:6.0f} s  last eval "
              f"{last}", flush=True)
    out = {"device": _device(work / args.tasks[0]),
           "steps": args.steps, "overrides": extra, "side_by_side": len(args.tasks),
           "wall_s": time.perf_counter() - started, "tasks": results}
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
        plot(results, Path(args.out).with_suffix(".png"))
    return 0 if all(r["returncode"] == 0 for r in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
