"""Cloth Fold: what cheaper PBD settings buy in speed and cost in fidelity.

For each ``SUBSTEPSxSWEEPS[/REFRESH]`` setting (the same simulated time per action:
``dt`` scales as ``160 / substeps`` x 10 ms; ``REFRESH`` is ``partner_refresh``, the
substeps one self-collision partner list serves, 1 by default), one pick-and-place per
episode of the full cloth, vmapped over ``--episodes`` randomised starts, once with the
scripted expert and once with uniform random actions: seconds per batched step (after a
warm-up call), success rates, the expert's lowest progress, the worst stretch, the peak
particle speed, and two self-collision checks: the closest two particles (in spacings;
the expert's layers should stay a thickness apart) and how far the lowest particle of
the folded half sits above its mirror partner (in thicknesses; below 0 it went through).

    python benchmarks/cloth_fidelity.py --settings 160x8 80x4 160x8/2 --episodes 24   # CPU
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp
from _timing import output_file  # benchmarks/_timing.py

from rlvlmf_jax import envs
from rlvlmf_jax.envs import cloth_fold as cf
from rlvlmf_jax.envs import particles as pbd

DEFAULT_SUBSTEPS, DEFAULT_DT = 160, 0.01


def measure(substeps: int, sweeps: int, episodes: int, refresh: int = 1) -> dict:
    dt = DEFAULT_DT * DEFAULT_SUBSTEPS / substeps
    task = envs.make("cloth-fold", substeps=substeps, iterations=sweeps, dt=dt,
                     partner_refresh=refresh)

    def episode(key, use_expert):
        k_reset, k_act = jax.random.split(key)
        s0 = task.reset(k_reset)
        random = jax.random.uniform(k_act, (2,), minval=-1.0, maxval=1.0)
        s1 = task.step(s0, jnp.where(use_expert, cf.expert_policy(task, s0), random))
        x = s1.pipeline_state.x
        return {"success": s1.info["success"], "progress": s1.info["progress"],
                "stretch": pbd.grid_strain(x.reshape(task.n, task.n, 3), task.passes),
                "peak_speed": s1.pipeline_state.peak_speed,
                "finite": jnp.all(jnp.isfinite(x)),
                "closest_pair": _closest_pair(x) / task.spacing,
                "fold_layer_gap": jnp.min(x[task._half, 2] - x[task._mirror, 2]) / task.thickness}

    run = jax.jit(jax.vmap(episode))
    keys = jax.random.split(jax.random.PRNGKey(1), episodes)
    expert = jnp.ones(episodes, bool)
    jax.block_until_ready(run(keys, expert))  # compile
    t0 = time.perf_counter()
    out = jax.device_get(run(keys, expert))
    step_s = time.perf_counter() - t0
    rand = jax.device_get(run(jax.random.split(jax.random.PRNGKey(2), episodes), ~expert))
    return {"substeps": substeps, "sweeps": sweeps, "dt": dt, "partner_refresh": refresh,
            "episodes": episodes,
            "s_per_batched_step": round(step_s, 2),
            "expert_success": float(out["success"].mean()),
            "expert_progress_min": float(out["progress"].min()),
            "random_success": float(rand["success"].mean()),
            "worst_stretch": float(max(out["stretch"].max(), rand["stretch"].max())),
            "peak_speed": float(max(out["peak_speed"].max(), rand["peak_speed"].max())),
            "finite": bool(out["finite"].all() and rand["finite"].all()),
            "expert_closest_pair": float(out["closest_pair"].min()),
            "random_closest_pair": float(rand["closest_pair"].min()),
            "expert_fold_layer_gap": float(out["fold_layer_gap"].min())}


def _closest_pair(x: jax.Array) -> jax.Array:
    d2 = jnp.sum((x[:, None] - x[None]) ** 2, -1)
    return jnp.sqrt(jnp.min(jnp.where(jnp.eye(x.shape[0], dtype=bool), jnp.inf, d2)))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--settings", nargs="+", default=["160x8", "80x4"],
                   help="SUBSTEPSxSWEEPS[/PARTNER_REFRESH] per action")
    p.add_argument("--episodes", type=int, default=24)
    p.add_argument("--out", type=output_file, help="write JSON results here")
    args = p.parse_args(argv)
    rows = []
    for setting in args.settings:
        grid, _, refresh = setting.partition("/")
        substeps, sweeps = (int(x) for x in grid.split("x"))
        rows.append(measure(substeps, sweeps, args.episodes, int(refresh or 1)))
        print(json.dumps(rows[-1]), flush=True)
    if args.out:
        d = jax.devices()[0]
        info = {"device": getattr(d, "device_kind", d.platform), "jax": jax.__version__}
        with open(args.out, "w") as f:
            json.dump({**info, "results": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
