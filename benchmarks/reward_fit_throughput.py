"""What a feedback session costs on the device: the reward fit and the replay relabel.

An RL-VLM-F session fits the reward ensemble for up to 50 passes over every label so
far (the paper's schedule), then re-renders and rescores the whole replay. On CartPole's
1M-step run that is ~780,000 minibatch updates and 200 relabellings of up to 500,000
frames, so their per-update and per-frame costs decide whether the loop is bound by SAC
or by the reward side. This script times both, for the knobs that change the program
but not the numbers (beyond float rounding):

* fit: ``--conv-impls`` (XLA convolutions or strided slices + matmul; see
  ``reward.Conv2D``), ``--member-modes`` (the ensemble vmapped, one member after
  another, or members unrolled; see ``reward.map_members``); the authors' CNN at
  48x48, ensemble of 3, minibatch 64, ``--labels`` filled rows of a ``--capacity``
  buffer, ``--epochs`` passes (no early stop); ``--vmap-seeds S`` fits S copies under
  ``jax.vmap`` as a run's ``learn`` does (S = 1 included: a vmapped while loop with a
  batched trip count is another program than the plain one);
* relabel: ``--blocks`` (``pebble.relabel_chunk``: frames rendered and scored at a
  time) over a CartPole replay of ``--replay`` stored frames.

Examples::

    python benchmarks/reward_fit_throughput.py --quick      # CPU smoke
    python benchmarks/reward_fit_throughput.py --out fit.json   # GPU
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from _timing import device_name, fill_defaults, output_file, timed  # benchmarks/_timing.py
from rlvlmf_jax import reward as rwd
from rlvlmf_jax.sac import replay, rollout

BATCH = 64  # pairs per minibatch (pebble.reward_batch's default)
FULL = dict(conv_impls=["xla", "im2col"], member_modes=["vmap", "unroll"],
            labels=5000, capacity=20000, epochs=4, blocks=[1024, 4096, 16384],
            replay=500_000, repeats=2)
QUICK = dict(conv_impls=["im2col"], member_modes=["map", "vmap"], labels=256,
             capacity=512, epochs=2, blocks=[256, 1024], replay=2048, repeats=1)


def time_fit(labels: int, capacity: int, epochs: int, conv_impl: str, member_mode: str,
             repeats: int, vmap_seeds: int = 0) -> dict:
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (2, labels, 48, 48, 3), dtype=np.uint8)
    data = rwd.make_preference_dataset(frames[0], frames[1],
                                       rng.integers(0, 2, labels).astype(np.float32), capacity)
    state = rwd.create_reward_state(jax.random.key(0), (48, 48, 3),
                                    network=rwd.RewardCNN(conv_impl=conv_impl),
                                    member_mode=member_mode)
    out = {}
    if vmap_seeds:
        stack = lambda tree: jax.tree.map(lambda x: jnp.stack([x] * vmap_seeds), tree)  # noqa: E731
        fit_seeds = jax.jit(jax.vmap(lambda s, d, k: rwd.fit_loop(
            s, d, k, jnp.int32(epochs), jnp.float32(2.0), BATCH)))
        args = (stack(state), stack(data), jax.random.split(jax.random.key(1), vmap_seeds))
        fit = lambda: fit_seeds(*args)  # noqa: E731
    else:
        fit = lambda: rwd.fit(state, data, jax.random.key(1), batch_size=BATCH,  # noqa: E731
                              max_epochs=epochs, acc_threshold=2.0)

    def run():
        out["state"], out["metrics"] = fit()
        jax.block_until_ready(out["state"].params)

    first, best = timed(run, repeats)
    metrics = jax.tree.map(lambda x: np.asarray(x).reshape(-1)[0], out["metrics"])
    updates = int(metrics["reward/updates"])
    return {"conv_impl": conv_impl, "member_mode": member_mode, "vmap_seeds": vmap_seeds,
            "updates": updates, "first_s": first, "best_s": best,
            "ms_per_update": 1e3 * best / updates,
            "final_loss": float(metrics["reward/train_loss"])}


def time_relabel(stored: int, block: int, repeats: int) -> dict:
    from rlvlmf_jax import envs

    task = envs.make("cartpole")
    states = jax.vmap(task.reset)(jax.random.split(jax.random.key(0), 1024))
    frames = jax.vmap(task.frame_state)(states)
    frames = jax.tree.map(lambda x: jnp.resize(x, (stored,) + x.shape[1:]), frames)
    buffer = replay.init(rollout.transition_example(task, states), stored)
    buffer = buffer.replace(data=buffer.data._replace(next_frame=frames),
                            size=jnp.int32(stored))
    state = rwd.create_reward_state(jax.random.key(0), (48, 48, 3))
    reward_fn = lambda p, t: rwd.reward(p, task.render(t.next_frame, 48))  # noqa: E731
    relabel = jax.jit(lambda b, p: replay.relabel(b, reward_fn, p, block, b.size))
    out = {}

    def run():
        out["buffer"] = relabel(buffer, state)
        jax.block_until_ready(out["buffer"].data.reward)

    first, best = timed(run, repeats)
    return {"block": block, "frames": stored, "first_s": first, "best_s": best,
            "us_per_frame": 1e6 * best / stored}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="CPU smoke sizes")
    parser.add_argument("--conv-impls", nargs="+", choices=["xla", "im2col"])
    parser.add_argument("--member-modes", nargs="+", choices=["vmap", "map", "unroll"])
    parser.add_argument("--vmap-seeds", type=int, default=0,
                        help="fit this many seeds under jax.vmap, as a run does (0: plain fit)")
    for name in ("labels", "capacity", "epochs", "replay", "repeats"):
        parser.add_argument(f"--{name}", type=int)
    parser.add_argument("--blocks", type=int, nargs="+")
    parser.add_argument("--skip", choices=["fit", "relabel"], help="time only the other")
    parser.add_argument("--out", type=output_file, help="write the results as JSON here")
    args = parser.parse_args(argv)
    fill_defaults(args, FULL, QUICK)
    if args.labels > args.capacity:
        parser.error(f"--labels ({args.labels}) must be <= --capacity ({args.capacity})")
    result = {"device": device_name(), "fit": [], "relabel": []}
    print(json.dumps({"device": result["device"]}), flush=True)
    if args.skip != "fit":
        for impl, mode in itertools.product(args.conv_impls, args.member_modes):
            row = time_fit(args.labels, args.capacity, args.epochs, impl, mode, args.repeats,
                           args.vmap_seeds)
            result["fit"].append(row)
            print(json.dumps(row), flush=True)
    if args.skip != "relabel":
        for block in args.blocks:
            row = time_relabel(args.replay, block, args.repeats)
            result["relabel"].append(row)
            print(json.dumps(row), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
    print(f"\n{result['device']}")
    for r in result["fit"]:
        print(f"fit  {r['conv_impl']:>6} {r['member_mode']:>6} vmap seeds {r['vmap_seeds']}: "
              f"{r['ms_per_update']:.3f} ms/update (compile+first {r['first_s']:.1f} s)")
    for r in result["relabel"]:
        print(f"relabel block {r['block']:>6}: {r['us_per_frame']:.2f} us/frame "
              f"(first {r['first_s']:.1f} s)")
    return result


if __name__ == "__main__":
    start = time.perf_counter()
    main(sys.argv[1:])
    print(f"total {time.perf_counter() - start:.0f} s")
