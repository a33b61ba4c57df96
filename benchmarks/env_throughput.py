"""Environment throughput: state-only steps/s and rendered frames/s on this device.

State-only: ``lax.scan`` over T steps of ``vmap(task.step)`` in one jitted program
(actions are a cheap function of time, so the figure is the physics alone).
Rendering: ``task.render`` on a batch of frames, the shaded ray caster with and without
shadows. Compile time is measured separately (first call minus a steady call) and
every figure is the best of ``--repeats`` timed calls after a warm-up.

    python benchmarks/env_throughput.py --task cartpole --out results.json
    python benchmarks/env_throughput.py --quick          # small sizes, for a CPU
"""

from __future__ import annotations

import argparse
import json
import platform
import sys

import jax
import jax.numpy as jnp

from rlvlmf_jax import envs
from rlvlmf_jax.run import rollouts

from _timing import device_name, output_file, timed  # benchmarks/_timing.py

FULL = dict(step_batches=(1, 64, 256, 1024, 4096, 8192), render_batches=(1, 256, 1024, 4096, 8192),
            sizes=(64, 128, 224), steps=200, max_rays=4096 * 128 * 128)
QUICK = dict(step_batches=(1, 16, 64), render_batches=(1, 16), sizes=(64,), steps=50, max_rays=16 * 64 * 64)


def bench_steps(task, batch: int, steps: int, repeats: int) -> dict:
    def run(state):
        def body(state, t):
            action = jnp.full((batch, task.action_size), 0.5 * jnp.sin(0.1 * t))
            return jax.vmap(task.step)(state, action), None

        state, _ = jax.lax.scan(body, state, jnp.arange(steps, dtype=jnp.float32))
        return state.obs

    run = jax.jit(run)
    state = jax.jit(jax.vmap(task.reset))(jax.random.split(jax.random.key(0), batch))
    first, best = timed(lambda: run(state).block_until_ready(), repeats)
    return {"kind": "state", "batch": batch, "steps_per_call": steps,
            "steps_per_s": batch * steps / best, "compile_s": max(first - best, 0.0)}


def bench_render(task, batch: int, size: int, shadows: bool, repeats: int) -> dict:
    frames = jax.block_until_ready(rollouts.random_frames(task, 0, batch))
    render = lambda: task.render(frames, size, shadows=shadows).block_until_ready()
    first, best = timed(render, repeats)
    return {"kind": "render", "batch": batch, "size": size, "shadows": shadows,
            "frames_per_s": batch / best, "compile_s": max(first - best, 0.0)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="cartpole", choices=envs.names())
    p.add_argument("--quick", action="store_true", help="small sizes for a CPU smoke run")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=output_file, default=None, help="write results as JSON here")
    p.add_argument("--skip-render", action="store_true")
    p.add_argument("--step-batches", type=int, nargs="+", help="override the state-only batch sizes")
    p.add_argument("--render-batches", type=int, nargs="+", help="override the render batch sizes")
    p.add_argument("--sizes", type=int, nargs="+", help="override the image sides")
    args = p.parse_args(argv)
    grid = dict(QUICK if args.quick else FULL)
    for name in ("step_batches", "render_batches", "sizes"):
        if getattr(args, name):
            grid[name] = tuple(getattr(args, name))
    task = envs.make(args.task)
    results = []
    report = {"benchmark": "env_throughput", "task": args.task, "device": device_name(),
              "python": platform.python_version(), "results": results}

    def save():  # after every figure, so a run stopped by a time limit keeps what it got
        if args.out:
            with open(args.out, "w") as f:
                json.dump(report, f, indent=1)

    for batch in grid["step_batches"]:
        results.append(bench_steps(task, batch, grid["steps"], args.repeats))
        print(f"state  batch {batch:5d}: {results[-1]['steps_per_s']:14,.0f} steps/s  "
              f"(compile {results[-1]['compile_s']:.1f} s)", flush=True)
        save()
    for size in () if args.skip_render else grid["sizes"]:
        for batch in grid["render_batches"]:
            if batch * size * size > grid["max_rays"]:
                continue
            for shadows in (False, True):
                r = bench_render(task, batch, size, shadows, args.repeats)
                results.append(r)
                print(f"render batch {batch:5d} {size}x{size} shadows={shadows!s:5}: "
                      f"{r['frames_per_s']:12,.0f} frames/s (compile {r['compile_s']:.1f} s)", flush=True)
                save()
    print(json.dumps({"device": report["device"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
