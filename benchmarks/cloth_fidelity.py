"""Cloth Fold: what fewer, longer PBD substeps buy in speed and cost in fidelity.

For each ``SUBSTEPSxSWEEPS`` setting (the same simulated time per action: ``dt`` scales
as ``160 / substeps`` x 10 ms), one pick-and-place per episode of the full cloth,
vmapped over ``--episodes`` randomised starts, once with the scripted expert and once
with uniform random actions: seconds per batched step (after a warm-up call), success
rates, the expert's lowest progress, the worst stretch and the peak particle speed.

    python benchmarks/cloth_fidelity.py --settings 160x8 80x4 --episodes 24   # CPU
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp

from rlvlmf_jax import envs
from rlvlmf_jax.envs import cloth_fold as cf
from rlvlmf_jax.envs import particles as pbd

DEFAULT_SUBSTEPS, DEFAULT_DT = 160, 0.01


def measure(substeps: int, sweeps: int, episodes: int) -> dict:
    dt = DEFAULT_DT * DEFAULT_SUBSTEPS / substeps
    task = envs.make("cloth-fold", substeps=substeps, iterations=sweeps, dt=dt)

    def episode(key, use_expert):
        k_reset, k_act = jax.random.split(key)
        s0 = task.reset(k_reset)
        random = jax.random.uniform(k_act, (2,), minval=-1.0, maxval=1.0)
        s1 = task.step(s0, jnp.where(use_expert, cf.expert_policy(task, s0), random))
        x = s1.pipeline_state.x
        return {"success": s1.info["success"], "progress": s1.info["progress"],
                "stretch": pbd.grid_strain(x.reshape(task.n, task.n, 3), task.passes),
                "peak_speed": s1.pipeline_state.peak_speed,
                "finite": jnp.all(jnp.isfinite(x))}

    run = jax.jit(jax.vmap(episode))
    keys = jax.random.split(jax.random.PRNGKey(1), episodes)
    expert = jnp.ones(episodes, bool)
    jax.block_until_ready(run(keys, expert))  # compile
    t0 = time.perf_counter()
    out = jax.device_get(run(keys, expert))
    step_s = time.perf_counter() - t0
    rand = jax.device_get(run(jax.random.split(jax.random.PRNGKey(2), episodes), ~expert))
    return {"substeps": substeps, "sweeps": sweeps, "dt": dt, "episodes": episodes,
            "s_per_batched_step": round(step_s, 2),
            "expert_success": float(out["success"].mean()),
            "expert_progress_min": float(out["progress"].min()),
            "random_success": float(rand["success"].mean()),
            "worst_stretch": float(max(out["stretch"].max(), rand["stretch"].max())),
            "peak_speed": float(max(out["peak_speed"].max(), rand["peak_speed"].max())),
            "finite": bool(out["finite"].all() and rand["finite"].all())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--settings", nargs="+", default=["160x8", "80x4"],
                   help="SUBSTEPSxSWEEPS per action")
    p.add_argument("--episodes", type=int, default=24)
    p.add_argument("--out", help="write JSON results here")
    args = p.parse_args(argv)
    rows = []
    for setting in args.settings:
        substeps, sweeps = (int(x) for x in setting.split("x"))
        rows.append(measure(substeps, sweeps, args.episodes))
        print(json.dumps(rows[-1]), flush=True)
    if args.out:
        d = jax.devices()[0]
        info = {"device": getattr(d, "device_kind", d.platform), "jax": jax.__version__}
        with open(args.out, "w") as f:
            json.dump({**info, "results": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
