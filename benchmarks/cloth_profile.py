"""Cloth Fold: where one batched pick-and-place goes, piece by piece.

A cloth-fold step is ``substeps`` PBD substeps; each builds self-collision partners
(a spatial hash, then the nearest ``PARTNERS`` of its candidates) and runs
``iterations`` sweeps of the grid constraints, the tether and the collision
projection. This times, at each batch size, the whole step (with and without
self-collision, and with the partners' top-k as max-and-mask passes instead of
``lax.top_k``) and each piece of one substep on its own, vmapped over the batch, on
a folded cloth (after the scripted expert's step, so the layers touch). The pieces
times ``substeps`` (and ``iterations``) should add up to about the step. Last, the
step and the expert's success with the partner list kept for ``partner_refresh``
substeps (``--refresh``): what the partner search costs and what skipping it loses.

    python benchmarks/cloth_profile.py --out results/cloth_profile.json   # GPU
    python benchmarks/cloth_profile.py --quick                            # CPU
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from unittest import mock

import jax
import jax.numpy as jnp

from rlvlmf_jax import _topk, envs
from rlvlmf_jax.envs import cloth_fold as cf
from rlvlmf_jax.envs import particles as pbd

from _timing import device_name, fill_defaults, output_file, timed  # benchmarks/_timing.py

FULL = dict(batches=(256, 1024), substeps=160, repeats=3, refresh=(1, 2, 4, 8))
QUICK = dict(batches=(4,), substeps=8, repeats=1, refresh=(1, 2))


def folded_states(task, batch: int):
    """Reset states and the states after the expert's fold, batched."""
    keys = jax.random.split(jax.random.key(0), batch)
    s0 = jax.jit(jax.vmap(task.reset))(keys)
    act = jax.jit(jax.vmap(functools.partial(cf.expert_policy, task)))(s0)
    return s0, jax.jit(jax.vmap(task.step))(s0, act), act


def step_seconds(task, s0, act, repeats: int) -> tuple[float, float]:
    run = jax.jit(jax.vmap(task.step))
    return timed(lambda: jax.block_until_ready(run(s0, act).obs), repeats)


def refresh_rows(s0, act, refreshes, repeats: int, **kwargs) -> list[dict]:
    """The whole step and the expert's fold with the partner list kept for
    ``partner_refresh`` substeps: what each saving costs in folding."""
    rows = []
    for k in refreshes:
        task = envs.make("cloth-fold", partner_refresh=k, **kwargs)
        out = jax.jit(jax.vmap(task.step))(s0, act)
        rows.append({"partner_refresh": k,
                     "step_s": step_seconds(task, s0, act, repeats)[1],
                     "expert_success": float(jnp.mean(out.info["success"])),
                     "expert_progress": float(jnp.mean(out.info["progress"]))})
    return rows


def piece_functions(task):
    """One substep's pieces, each a function of (particle positions [N, 3], partners)."""
    n = task.n
    w = jnp.ones(n * n)
    return {
        "spatial hash": lambda x, p: task.candidates(x),
        "hash + prune (lax.top_k)": lambda x, p: task._find_partners(x),
        "one sweep: grid constraints": lambda x, p: pbd.project_grid(
            x.reshape(n, n, 3), w.reshape(n, n), task.passes),
        "one sweep: tether": lambda x, p: pbd.tether(x, w, x[0], jnp.asarray(task._tether_rest)),
        "one sweep: self-collision projection": lambda x, p: pbd.self_collide(
            x, w, p, task.thickness)[0],
        "table friction": lambda x, p: pbd.table_friction(
            x, jnp.zeros_like(x), task.thickness / 2, task.friction, jnp.ones(x.shape[0], bool)),
    }


def piece_seconds(task, folded, repeats: int) -> dict:
    x = folded.pipeline_state.x
    partners = jax.jit(jax.vmap(task._find_partners))(x)

    def seconds(fn):
        run = jax.jit(jax.vmap(fn))  # traced at its first call
        return timed(lambda: jax.block_until_ready(run(x, partners)), repeats)[1]

    out = {name: seconds(fn) for name, fn in piece_functions(task).items()}
    with _forced_topk_passes():
        out["hash + prune (max-and-mask passes)"] = seconds(lambda x, p: task._find_partners(x))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batches", type=int, nargs="+")
    p.add_argument("--substeps", type=int, help="PBD substeps per action (160 is the task's)")
    p.add_argument("--repeats", type=int)
    p.add_argument("--refresh", type=int, nargs="+", help="partner_refresh values to compare")
    p.add_argument("--quick", action="store_true", help="CPU smoke size")
    p.add_argument("--out", type=output_file, help="write JSON results here")
    args = p.parse_args(argv)
    fill_defaults(args, FULL, QUICK)
    dt = 0.01 * 160 / args.substeps  # the same simulated time per action
    print(device_name(), flush=True)
    rows = []
    for batch in args.batches:
        task = envs.make("cloth-fold", substeps=args.substeps, dt=dt)
        s0, folded, act = folded_states(task, batch)
        row = {"batch": batch, "substeps": args.substeps}
        first, best = step_seconds(task, s0, act, args.repeats)
        row["step_s"], row["compile_s"] = best, first - best
        bare = envs.make("cloth-fold", substeps=args.substeps, dt=dt, self_collision=False)
        row["step_no_self_collision_s"] = step_seconds(bare, s0, act, args.repeats)[1]
        with _forced_topk_passes():
            row["step_topk_passes_s"] = step_seconds(
                envs.make("cloth-fold", substeps=args.substeps, dt=dt), s0, act, args.repeats)[1]
        row["pieces_s"] = piece_seconds(task, folded, args.repeats)
        row["partner_refresh"] = refresh_rows(s0, act, args.refresh, args.repeats,
                                              substeps=args.substeps, dt=dt)
        row["steps_per_s"] = batch / best
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"device": device_name(), "results": rows}, f, indent=2)
    return 0


def _forced_topk_passes():
    """``particles.top_k`` as max-and-mask passes inside the block (the library picks
    them only with several devices); the task's physics is otherwise unchanged."""
    return mock.patch.object(pbd, "top_k", functools.partial(_topk.top_k, passes=True))


if __name__ == "__main__":
    sys.exit(main())
