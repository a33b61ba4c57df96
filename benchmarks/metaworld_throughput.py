"""MetaWorld task throughput: env steps/s with and without a rendered frame every step.

For each of drawer-open, soccer and sweep-into, one jitted ``lax.scan`` over T steps of
``vmap(task.step)`` under uniform random actions (state only), and the same with the
task's 64x64 image of every new state rendered inside the scan (the reward model's
input, gripper hidden as in training). Reported: steps/s at each batch size, compile
time (first call minus a steady call) and the device. Every figure is the best of
``--repeats`` timed calls after a warm-up call.

    python benchmarks/metaworld_throughput.py --out metaworld_throughput.json   # GPU
    python benchmarks/metaworld_throughput.py --quick                          # CPU
    python benchmarks/metaworld_throughput.py --tasks cloth-fold --batches 1024 \
        --env partner_refresh=4                       # a task's constructor arguments
"""

from __future__ import annotations

import argparse
import json
import platform
import sys

import jax
import jax.numpy as jnp

from rlvlmf_jax import envs
from rlvlmf_jax.run.config import ConfigError, literal
from rlvlmf_jax.run.loop import make_task

from _timing import device_name, output_file, timed  # benchmarks/_timing.py

TASKS = ("drawer-open", "soccer", "sweep-into")
FULL = dict(batches=(1024, 4096), steps=100, size=64)
QUICK = dict(batches=(32,), steps=20, size=64)


def make_run(task, batch: int, steps: int, render: int, shadows: bool):
    """Jitted (state, key) -> (state, checksum): ``steps`` env steps of the batch, each
    followed by a ``render``-pixel frame per env when ``render`` > 0."""

    def body(carry, key):
        state, check = carry
        action = jax.random.uniform(key, (batch, task.action_size), minval=-1.0, maxval=1.0)
        state = jax.vmap(task.step)(state, action)
        if render:
            rgb = task.render(jax.vmap(task.frame_state)(state), render, shadows=shadows)
            check = check + jnp.sum(rgb[:, ::8, ::8].astype(jnp.float32))
        return (state, check + jnp.sum(state.obs)), None

    @jax.jit
    def run(state, key):
        (state, check), _ = jax.lax.scan(body, (state, 0.0), jax.random.split(key, steps))
        return state, check

    return run


def bench(task, batch: int, steps: int, render: int, shadows: bool, repeats: int) -> dict:
    state = jax.jit(jax.vmap(task.reset))(jax.random.split(jax.random.key(0), batch))
    run = make_run(task, batch, steps, render, shadows)
    key = jax.random.key(1)

    def call():
        jax.block_until_ready(run(state, key))

    first, best = timed(call, repeats)
    return {"batch": batch, "steps_per_s": batch * steps / best,
            "compile_s": max(first - best, 0.0), "call_s": best}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=envs.names(),
                   help="default: the MetaWorld three; any registered task works, e.g. the "
                   "deformable ones with --batches 256 1024 (issue 7's benchmark)")
    p.add_argument("--quick", action="store_true", help="small batches, for a CPU")
    p.add_argument("--batches", type=int, nargs="+", help="override the batch sizes")
    p.add_argument("--steps", type=int, help="env steps per timed call")
    p.add_argument("--shadows", choices=("off", "on", "both"), default="off",
                   help="shadow rays in the rendered runs (the VLM images use them)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                   help="constructor argument of every task timed (a TOML value or a string)")
    p.add_argument("--out", type=output_file, help="write the JSON here too")
    args = p.parse_args(argv)
    cfg = dict(QUICK if args.quick else FULL)
    batches = args.batches or cfg["batches"]
    steps = args.steps or cfg["steps"]
    shadow_modes = {"off": [False], "on": [True], "both": [False, True]}[args.shadows]

    env_args = dict(_env_arg(p, a) for a in args.env)
    result = {"device": device_name(), "host": platform.node(), "steps_per_call": steps,
              "render_size": cfg["size"], "env_args": env_args, "tasks": {}}
    for name in args.tasks:
        try:  # randomised layouts where a task has fixed ones (MetaWorld)
            task = make_task(name, random_initial_states=True, env=env_args)
        except ConfigError as err:
            p.error(str(err))
        rows = []
        for batch in batches:
            rows.append({"mode": "state", **bench(task, batch, steps, 0, False, args.repeats)})
            for shadows in shadow_modes:
                mode = f"render{cfg['size']}" + ("+shadows" if shadows else "")
                row = bench(task, batch, steps, cfg["size"], shadows, args.repeats)
                rows.append({"mode": mode, **row})
            for row in rows[-1 - len(shadow_modes):]:
                print(f"{name:12s} {row['mode']:18s} batch {row['batch']:5d}: "
                      f"{row['steps_per_s']:12,.0f} steps/s  (compile {row['compile_s']:.0f} s)",
                      flush=True)
            result["tasks"][name] = rows
            _write(result, args.out)  # after every batch: a cut-off run keeps its rows
    print(json.dumps(result, indent=1))
    return result


def _env_arg(parser: argparse.ArgumentParser, text: str) -> tuple[str, object]:
    key, eq, value = text.partition("=")
    if not eq or not key:
        parser.error(f"--env wants KEY=VALUE, got {text!r}")
    return key, literal(value)


def _write(result: dict, path: str | None) -> None:
    if path:
        with open(path, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main(sys.argv[1:])
