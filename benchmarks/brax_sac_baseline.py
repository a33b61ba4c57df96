"""brax's own SAC (``brax.training.agents.sac.train``) on our CartPole, same budget.

For a side-by-side with ``benchmarks/sac_throughput.py --e2e`` in the same call: the
same task, environment steps, parallel environments, one gradient update per
environment step (``grad_updates_per_step = num_envs``), networks, batch, learning
rate, discount, tau and seed steps as ``configs/cartpole.toml``. Reported: wall time
of ``train`` (compile included, as for ours), brax's own evaluation return and our
deterministic evaluation (return and success rate, 10 random initial states) of its
final policy.

What cannot be matched (brax's SAC hard-codes it): initial temperature 1.0 (ours
0.1), temperature lr 3e-4 (ours 1e-4), target entropy -|A|/2 (ours -|A|), target
update every step (ours every 2), lecun-uniform init and a softplus std (ours
orthogonal and a tanh-bounded log-std), truncated transitions left out of the critic
loss (ours bootstrap through them).

Our tasks end episodes themselves (``info['steps']``, truncation at the horizon);
brax's ``EpisodeWrapper`` wants to do that, and shares the ``steps`` key.
:class:`BraxView` hands the time limit to brax: it hides the task's own step count
so the task never truncates, and keeps brax's bookkeeping in ``info``.

    python benchmarks/brax_sac_baseline.py --quick                # CPU smoke run
    python benchmarks/brax_sac_baseline.py --steps 1000000 --out brax_sac.json
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State
from brax.training.agents.sac import networks as sac_networks
from brax.training.agents.sac import train as sac

from _timing import fill_defaults, output_file  # benchmarks/_timing.py
from rlvlmf_jax.run import config as cfg

_TASK_KEYS = ("steps", "truncation", "progress", "success")


def _shim_jax_for_brax() -> None:
    """brax 0.14.2 calls ``jax.device_put_replicated``, which newer jax removed; put
    back the one-line equivalent (stack a copy per device, shard the leading axis)."""
    try:
        jax.device_put_replicated  # noqa: B018
        return
    except AttributeError:
        pass

    def device_put_replicated(x, devices):
        mesh = jax.sharding.Mesh(np.array(devices), ("d",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("d"))
        stack = lambda a: jnp.stack([jnp.asarray(a)] * len(devices))
        return jax.device_put(jax.tree.map(stack, x), sharding)

    jax.device_put_replicated = device_put_replicated


class BraxView(Env):
    """A task without its own time limit, for brax's training wrappers."""

    def __init__(self, task):
        self.task = task

    @property
    def observation_size(self) -> int:
        return self.task.observation_size

    @property
    def action_size(self) -> int:
        return self.task.action_size

    @property
    def backend(self) -> str:
        return self.task.backend

    def reset(self, rng: jax.Array) -> State:
        return self.task.reset(rng)

    def step(self, state: State, action: jax.Array) -> State:
        inner = {k: state.info[k] for k in _TASK_KEYS}
        inner["steps"] = jnp.zeros_like(inner["steps"])  # the task never truncates
        nxt = self.task.step(state.replace(info=inner), action)
        info = dict(state.info)
        info.update(progress=nxt.info["progress"], success=nxt.info["success"])
        return nxt.replace(info=info)  # done = termination only


def evaluate_policy(task, policy, key: jax.Array, episodes: int) -> dict:
    """Our evaluation of any ``policy(obs, key) -> (action, extras)``."""

    @jax.jit
    def run(key):
        env = jax.vmap(task.reset)(jax.random.split(key, episodes))

        def step(carry, _):
            env, alive, ret, success = carry
            action, _ = policy(env.obs, key)
            nxt = jax.vmap(task.step)(env, action)
            ending = alive * nxt.done
            success = jnp.where(ending > 0, nxt.info["success"], success)
            return (nxt, alive * (1 - nxt.done), ret + alive * nxt.reward, success), None

        zeros = jnp.zeros((episodes,))
        (_, _, ret, success), _ = jax.lax.scan(
            step, (env, zeros + 1, zeros, zeros), None, length=task.horizon
        )
        return ret, success

    ret, success = run(key)
    return {"eval/return": float(jnp.mean(ret)), "eval/success_rate": float(jnp.mean(success))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="cartpole")
    p.add_argument("--preset", default="cartpole", help="hyperparameters from this preset")
    p.add_argument("--steps", type=int, help="environment steps (default: 1M; --quick: 4000)")
    p.add_argument("--num-envs", type=int, help="parallel envs (default: the preset's)")
    p.add_argument("--num-evals", type=int,
                   help="brax evaluations, i.e. epochs (default: 10; --quick: 2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true",
                   help="tiny CPU smoke run: other defaults, what you pass still wins")
    p.add_argument("--out", type=output_file, help="write JSON results here")
    args = p.parse_args(argv)
    _shim_jax_for_brax()

    from rlvlmf_jax import envs

    fill_defaults(args, full={"steps": 1_000_000, "num_evals": 10},
                  quick={"steps": 4000, "num_evals": 2})
    overrides = {}
    if args.quick:
        overrides = {"sac.actor_hidden": "64,64", "sac.critic_hidden": "64,64",
                     "sac.batch_size": 64, "train.num_envs": 8}
    overrides.update({"steps": args.steps, "train.chunk_steps": args.steps})  # no chunks here
    config = cfg.resolve(args.task, "gt", args.preset, overrides)
    num_envs = args.num_envs or config.train.num_envs
    utd = config.train.updates_per_step
    task = envs.make(args.task)
    if tuple(config.sac.actor_hidden) != tuple(config.sac.critic_hidden):
        print("note: brax uses one hidden size for both networks; using the critic's")
    if config.sac.actor_lr != config.sac.critic_lr:
        print("note: brax uses one learning rate; using the critic's")
    network_factory = functools.partial(
        sac_networks.make_sac_networks, hidden_layer_sizes=tuple(config.sac.critic_hidden)
    )
    kwargs = dict(
        environment=BraxView(task),
        num_timesteps=args.steps,
        episode_length=task.horizon,
        num_envs=num_envs,
        num_eval_envs=128,
        learning_rate=config.sac.critic_lr,
        discounting=config.sac.discount,
        seed=args.seed,
        batch_size=config.sac.batch_size,
        num_evals=args.num_evals,
        tau=config.sac.tau,
        min_replay_size=config.train.learning_starts,
        max_replay_size=min(args.steps, config.train.buffer_capacity),
        grad_updates_per_step=max(1, round(num_envs * utd)),
        deterministic_eval=True,
        network_factory=network_factory,
        max_devices_per_host=1,
    )
    curve = []
    t_last = [time.perf_counter()]

    def progress(step, metrics):
        now = time.perf_counter()
        curve.append({"step": int(step), "eval/episode_reward":
                      float(metrics.get("eval/episode_reward", np.nan)),
                      "elapsed_s": round(now - t_last[0], 1)})
        print(json.dumps(curve[-1]), flush=True)

    print(json.dumps({"device": jax.devices()[0].device_kind, "jax": jax.__version__,
                      "brax_sac": {k: v for k, v in kwargs.items()
                                   if k not in ("environment", "network_factory")}}))
    t0 = time.perf_counter()
    make_policy, params, metrics = sac.train(**kwargs, progress_fn=progress)
    wall = time.perf_counter() - t0
    ours = evaluate_policy(task, make_policy(params, deterministic=True),
                           jax.random.PRNGKey(args.seed + 1), config.eval.episodes)
    result = {
        "device": jax.devices()[0].device_kind,
        "jax": jax.__version__,
        "steps": args.steps,
        "num_envs": num_envs,
        "grad_updates_per_step": kwargs["grad_updates_per_step"],
        "wall_s": round(wall, 1),
        "brax/eval/episode_reward": float(metrics.get("eval/episode_reward", np.nan)),
        "brax/training/sps": float(metrics.get("training/sps", np.nan)),
        **ours,
        "curve": curve,
    }
    print(json.dumps({k: v for k, v in result.items() if k != "curve"}))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
