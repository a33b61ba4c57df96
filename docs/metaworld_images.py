"""Draws docs/images/<task>_initial.png and <task>_solved.png for the MetaWorld tasks.

The initial state is the paper's fixed start; the solved state is where the scripted
expert leaves it after ``--steps`` steps. Both are rendered as the VLM sees them: the
task camera, the gripper hidden, shadows on, ``--size`` pixels square (the authors'
300x300 by default).

    python docs/metaworld_images.py --out docs/images
"""

from __future__ import annotations

import argparse
import importlib
import os

import jax
import numpy as np
from PIL import Image

from rlvlmf_jax import envs

TASKS = ("drawer-open", "soccer", "sweep-into")


def expert_states(name: str, steps: int):
    """(initial, final) states of one expert episode from the fixed start."""
    task = envs.make(name)
    module = importlib.import_module(envs._REGISTRY[name].split(":")[0])

    @jax.jit
    def run(key):
        first = task.reset(key)

        def body(state, _):
            return task.step(state, module.expert_policy(task, state)), None

        last, _ = jax.lax.scan(body, first, None, length=steps)
        return first, last

    first, last = run(jax.random.key(0))
    assert float(last.info["success"]) == 1.0, f"{name}: the expert did not succeed"
    return task, first, last


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "images"))
    p.add_argument("--size", type=int, default=300)
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    args = p.parse_args()
    os.makedirs(args.out, exist_ok=True)
    for name in args.tasks:
        task, first, last = expert_states(name, args.steps)
        frames = jax.tree.map(lambda a, b: np.stack([a, b]), task.frame_state(first),
                              task.frame_state(last))
        images = np.asarray(task.render(frames, args.size))
        for tag, img in zip(("initial", "solved"), images):
            path = os.path.join(args.out, f"{name}_{tag}.png")
            Image.fromarray(img).save(path, optimize=True)
            print(path, os.path.getsize(path), "bytes")


if __name__ == "__main__":
    main()
