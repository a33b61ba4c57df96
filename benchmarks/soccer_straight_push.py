"""How many of MetaWorld's soccer layouts a straight push along +y solves (no steering).

A question about the task, not a speed figure: the SAC-GT runs over randomised layouts
plateau at 20-50% success (``benchmarks/RESULTS.md``). If a scripted push that never
steers the ball scores more often than that, the policies miss layouts that need no
steering. The push runs in the C MuJoCo on our soccer scene, as the task steps it (1 cm
of mocap motion per action, 2 substeps, the hand limits): the hand starts where the
task starts it, moves along x until it is in line with the ball, then drives along +y
with the claws open for the rest of the 500-step episode. Layouts are drawn in numpy by
MetaWorld's rejection rule (ball x in [-0.1, 0.1], y in [0.6, 0.7]; goal x in
[-0.1, 0.1], y in [0.8, 0.9]; at least 0.15 m apart), independently of the task's own
sampler. Success as the task's: the ball within 0.07 m of the goal at any step.

    python benchmarks/soccer_straight_push.py --layouts 200
"""

from __future__ import annotations

import argparse
import json
import sys

import mujoco
import numpy as np

from rlvlmf_jax import envs
from rlvlmf_jax.envs import sawyer, soccer


def layout(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    while True:
        ball = rng.uniform(soccer.BALL_LOW, soccer.BALL_HIGH)
        goal = rng.uniform(soccer.GOAL_LOW, soccer.GOAL_HIGH)
        if np.linalg.norm(ball - goal) >= soccer.MIN_SEPARATION:
            return ball, goal


def straight_push(m: mujoco.MjModel, ball_xy, goal_xy, steps: int = 500) -> bool:
    d = mujoco.MjData(m)
    hand = np.asarray(soccer.Soccer.hand_init, float)
    ball_q = m.jnt_qposadr[m.joint("ball").id]
    d.qpos[:3] = hand
    d.qpos[ball_q:ball_q + 7] = [*ball_xy, soccer.BALL_RADIUS, 1.0, 0.0, 0.0, 0.0]
    for body, pos in (("mocap", hand), ("goal_whole", [*goal_xy, 0.0]),
                      ("ball_start", [*ball_xy, soccer.BALL_RADIUS])):
        d.mocap_pos[m.body(body).mocapid[0]] = pos
    mujoco.mj_forward(m, d)
    mocap = m.body("mocap").mocapid[0]
    goal = np.array([*goal_xy, 0.0])
    for _ in range(steps):
        dx = ball_xy[0] - d.mocap_pos[mocap][0]
        if abs(dx) > 1e-3:  # line up with the ball first, then push along +y
            action = np.array([np.clip(dx / sawyer.ACTION_SCALE, -1.0, 1.0), 0.0, 0.0])
        else:
            action = np.array([0.0, 1.0, 0.0])
        target = d.mocap_pos[mocap] + action * sawyer.ACTION_SCALE
        d.mocap_pos[mocap] = np.clip(target, sawyer.HAND_LOW, sawyer.HAND_HIGH)
        d.ctrl[:] = [-1.0, 1.0]  # claws open
        for _ in range(sawyer.N_SUBSTEPS):
            mujoco.mj_step(m, d)
        if np.linalg.norm(d.body("soccer_ball").xpos - goal) <= soccer.SUCCESS_RADIUS:
            return True
    return False


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--layouts", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    m = envs.make("soccer").mj_model
    rng = np.random.default_rng(args.seed)
    rows = []
    for _ in range(args.layouts):
        ball, goal = layout(rng)
        rows.append((abs(ball[0] - goal[0]), straight_push(m, ball, goal)))
    dx, solved = map(np.asarray, zip(*rows))
    bins = [0.0, 0.02, 0.04, 0.06, 0.08, 0.1, 0.2]
    by_offset = {f"{lo:.2f}-{hi:.2f}": [int(solved[(dx >= lo) & (dx < hi)].sum()),
                                        int(((dx >= lo) & (dx < hi)).sum())]
                 for lo, hi in zip(bins[:-1], bins[1:])}
    print(json.dumps({"layouts": args.layouts, "seed": args.seed,
                      "solved": float(solved.mean()),
                      "solved_of_layouts_by_abs_dx": by_offset}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
