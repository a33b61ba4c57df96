"""``rlvlmf tasks`` and ``rlvlmf render``: look at the task suite without training."""

from __future__ import annotations

import argparse
import sys
import time

from rlvlmf_jax.run.images import check_writable

MAX_IMAGE_SIDE = 2048


def register(subparsers: argparse._SubParsersAction) -> None:
    tasks = subparsers.add_parser("tasks", help="list the tasks with their goal texts")
    tasks.add_argument("--verbose", "-v", action="store_true", help="also show sizes and success rules")
    tasks.set_defaults(func=run_tasks)

    render = subparsers.add_parser(
        "render",
        help="render a task: a PNG grid of random states, or a GIF of a random rollout",
        description="Renders TASK on the device with the batched ray caster. "
        "FILE ending in .png: a grid of --batch random states; .gif: a random rollout.",
    )
    render.add_argument("task", help="task name (see `rlvlmf tasks`)")
    render.add_argument("--out", required=True, metavar="FILE", help="output .png or .gif")
    render.add_argument("--size", type=int, default=None, help="image side in pixels (default: the task's VLM size)")
    render.add_argument("--batch", type=int, default=16, help="states in the PNG grid (default 16)")
    render.add_argument("--steps", type=int, default=None, help="GIF length in steps (default: the task's horizon)")
    render.add_argument("--seed", type=int, default=0)
    render.add_argument("--show-hidden", action="store_true", help="also draw geoms hidden from the VLM (e.g. the robot)")
    render.add_argument("--no-shadows", action="store_true")
    render.set_defaults(func=run_render)


def run_tasks(args: argparse.Namespace) -> int:
    from rlvlmf_jax import envs

    for name in envs.names():
        cls = envs.task_class(name)
        print(f"{name:16s} {cls.goal}")
        if args.verbose:
            task = cls()
            d = task.describe()
            print(f"{'':16s} obs {d['observation_size']}, action {d['action_size']}, horizon {d['horizon']}")
            print(f"{'':16s} success: {d['success']}")
    return 0


def check_image_side(size: int | None) -> None:
    """``--size`` of ``rlvlmf render`` and ``rlvlmf eval``: unset, or 1 to MAX_IMAGE_SIDE."""
    from rlvlmf_jax.cli import UsageError

    if size is not None and not 1 <= size <= MAX_IMAGE_SIDE:
        raise UsageError(f"--size must be between 1 and {MAX_IMAGE_SIDE}, got {size}")


def run_render(args: argparse.Namespace) -> int:
    from rlvlmf_jax import envs
    from rlvlmf_jax.cli import UsageError

    if args.task not in envs.names():
        raise UsageError(f"unknown task {args.task!r}; known tasks: {', '.join(envs.names())}")
    check_image_side(args.size)
    if args.batch < 1 or (args.steps is not None and args.steps < 1):
        raise UsageError("--batch and --steps must be positive")
    out = check_writable(args.out)

    import numpy as np

    from rlvlmf_jax.run import images, rollouts

    task = envs.make(args.task)
    size = args.size or task.vlm_image_size
    start = time.perf_counter()
    if out.suffix.lower() == ".gif":
        frames = rollouts.random_rollout_frames(task, args.seed, args.steps or task.horizon)
        rgb = rollouts.render_over_time(task, frames, size, show_hidden=args.show_hidden,
                                        shadows=not args.no_shadows)
        images.save_gif(out, np.asarray(rgb), task.dt)
    else:
        frames = rollouts.random_frames(task, args.seed, args.batch)
        rgb = task.render(frames, size, show_hidden=args.show_hidden, shadows=not args.no_shadows)
        images.save_png(out, images.grid(np.asarray(rgb)))
    seconds = time.perf_counter() - start
    print(f"wrote {out} ({args.task}, {size}x{size}, {seconds:.1f} s including compile)", file=sys.stderr)
    return 0
