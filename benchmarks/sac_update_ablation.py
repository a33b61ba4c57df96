"""Where a SAC update's time goes: the bare update loop with parts switched on and off.

Times ``jit(scan(update))`` over a synthetic replay buffer (no environment) at the
CartPole preset's sizes (1024x2 networks, batch 1024, bfloat16, ten updates per
iteration unrolled, as ``train.update_unroll=10``), in variants that each change one
thing against the learner of ``rlvlmf_jax.sac.learner``:

* ``base``: the learner as it is (a batch sampled inside every update).
* ``no_norms``: without the two gradient-norm metrics.
* ``presample``: the ten batches of an iteration sampled with one draw and one gather.
* ``static_target``: updates in pairs, the Polyak step only in the first of each
  (the same schedule, known at trace time instead of a ``where`` on every update).
* ``fused_actor``: one actor pass over ``[s', s]`` serves the critic's target and the
  actor's loss (the same gradients: the actor is the same at both points).
* ``all``: every change at once.
* ``vmap1``, ``no_norms_vmap1``: ``base`` and ``no_norms`` under ``jax.vmap`` over a
  seed axis of size 1, as the training chunk runs one seed.

    python benchmarks/sac_update_ablation.py [--updates 2000] [--variants base all]
    python benchmarks/sac_update_ablation.py --quick      # a CPU smoke run
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import optax
from _timing import device_name, fill_defaults, output_file

from rlvlmf_jax.sac import learner, losses
from rlvlmf_jax.sac.config import SACConfig
from rlvlmf_jax.sac.learner import Batch

OBS, ACT, ROWS, PER_ITERATION = 4, 1, 100_000, 10
# What each variant switches on or off against the learner as it is (``base``).
_BASE = {"norms": True, "presample": False, "static_target": False, "fused_actor": False,
         "vmap": False}
_CHANGES = {
    "base": {},
    "no_norms": {"norms": False},
    "presample": {"presample": True},
    "static_target": {"static_target": True},
    "fused_actor": {"fused_actor": True},
    "all": {"norms": False, "presample": True, "static_target": True, "fused_actor": True},
    "vmap1": {"vmap": True},
    "no_norms_vmap1": {"norms": False, "vmap": True},
}
VARIANTS = tuple(_CHANGES)


def _switches(name: str) -> dict:
    return {**_BASE, **_CHANGES[name]}


def update(state, batch, *, norms: bool, do_target, fused_actor: bool):
    """``learner.update`` itself where the update is unchanged; otherwise a rewrite of it
    (actor every update, as the CartPole preset) with the switches."""
    if do_target is None and not fused_actor:
        return learner.update(state, batch, grad_norms=norms)
    cfg = state.config
    actor_tx, critic_tx, alpha_tx = learner.optimizers(cfg)
    key, k_next, k_actor = jax.random.split(state.key, 3)
    next_noise = jax.random.normal(k_next, batch.action.shape)
    actor_noise = jax.random.normal(k_actor, batch.action.shape)
    _, critic = learner.networks(cfg, state.action_size)
    b = batch.obs.shape[0]

    if fused_actor:
        both = jnp.concatenate([batch.next_obs, batch.obs])
        noise = jnp.concatenate([next_noise, actor_noise])
        (acts, logps), pullback = jax.vjp(
            lambda p: learner.policy(state, p, both, noise), state.actor_params)
        next_action, next_log_prob = acts[:b], logps[:b]
    else:
        next_action, next_log_prob = learner.policy(
            state, state.actor_params, batch.next_obs, next_noise)

    def critic_objective(params):
        next_q = critic.apply(state.target_critic_params, batch.next_obs, next_action)
        target = losses.soft_td_target(batch.reward, batch.terminated, next_q,
                                       next_log_prob, state.alpha, cfg.discount)
        q = critic.apply(params, batch.obs, batch.action)
        return losses.critic_loss(q, target), jnp.mean(q)

    (c_loss, q_mean), c_grads = jax.value_and_grad(critic_objective, has_aux=True)(
        state.critic_params)
    c_updates, critic_opt_state = critic_tx.update(c_grads, state.critic_opt_state)
    critic_params = optax.apply_updates(state.critic_params, c_updates)

    if fused_actor:
        def loss_of(action, log_prob):
            q = critic.apply(critic_params, batch.obs, action)
            return losses.actor_loss(q, log_prob, state.alpha)

        a_loss, (g_action, g_log_prob) = jax.value_and_grad(loss_of, argnums=(0, 1))(
            acts[b:], logps[b:])
        (a_grads,) = pullback((jnp.concatenate([jnp.zeros_like(g_action), g_action]),
                               jnp.concatenate([jnp.zeros_like(g_log_prob), g_log_prob])))
        log_prob = logps[b:]
    else:
        (a_loss, log_prob), a_grads = jax.value_and_grad(learner.actor_objective, has_aux=True)(
            state.actor_params, critic_params, state, batch.obs, actor_noise)
    a_updates, actor_opt_state = actor_tx.update(a_grads, state.actor_opt_state)
    actor_params = optax.apply_updates(state.actor_params, a_updates)
    t_loss, t_grad = jax.value_and_grad(losses.temperature_loss)(
        state.log_alpha, log_prob, state.target_entropy)
    t_updates, alpha_opt_state = alpha_tx.update(t_grad, state.alpha_opt_state)
    log_alpha = optax.apply_updates(state.log_alpha, t_updates)

    if do_target is None:  # fused_actor alone: the learner's schedule
        tau = jnp.where(state.step % cfg.target_update_period == 0, cfg.tau, 0.0)
        target = learner.polyak(state.target_critic_params, critic_params, tau)
    elif do_target:
        target = learner.polyak(state.target_critic_params, critic_params, cfg.tau)
    else:
        target = state.target_critic_params
    new = state.replace(actor_params=actor_params, critic_params=critic_params,
                        target_critic_params=target, log_alpha=log_alpha,
                        actor_opt_state=actor_opt_state, critic_opt_state=critic_opt_state,
                        alpha_opt_state=alpha_opt_state, step=state.step + 1, key=key)
    metrics = {"critic/loss": c_loss, "critic/q": q_mean, "actor/loss": a_loss,
               "actor/entropy": -jnp.mean(log_prob), "alpha/loss": t_loss}
    if norms:
        metrics["critic/grad_norm"] = learner._norm(c_grads)
        metrics["actor/grad_norm"] = learner._norm(a_grads)
    return new, metrics


def make_chunk(switches: dict, updates: int, batch_size: int):
    iterations = updates // PER_ITERATION

    def gather(data, idx):
        return Batch(*(x[idx] for x in data))

    def iteration(carry, key):
        state, data = carry
        k_sample, _ = jax.random.split(key)
        if switches["presample"]:
            idx = jax.random.randint(k_sample, (PER_ITERATION, batch_size), 0, ROWS)
            batches = gather(data, idx)  # leaves [10, B, ...]
        else:
            batches = jax.random.split(k_sample, PER_ITERATION)

        def one(s, xs):
            i, item = xs
            batch = item if switches["presample"] else gather(
                data, jax.random.randint(item, (batch_size,), 0, ROWS))
            do_target = (i % 2 == 0) if switches["static_target"] else None
            return update(s, batch, norms=switches["norms"], do_target=do_target,
                          fused_actor=switches["fused_actor"])

        if switches["static_target"]:  # pairs, the index known at trace time
            def pair(s, xs):
                s, m0 = one(s, (0, jax.tree.map(lambda x: x[0], xs)))
                s, m1 = one(s, (1, jax.tree.map(lambda x: x[1], xs)))
                return s, jax.tree.map(lambda a, c: (a + c) / 2, m0, m1)

            pairs = jax.tree.map(lambda x: x.reshape((PER_ITERATION // 2, 2) + x.shape[1:]),
                                 batches)
            state, metrics = jax.lax.scan(pair, state, pairs, unroll=PER_ITERATION // 2)
        else:
            state, metrics = jax.lax.scan(lambda s, x: one(s, (None, x)), state, batches,
                                          unroll=PER_ITERATION)
        return (state, data), jax.tree.map(jnp.mean, metrics)

    def chunk(state, data, key):
        def run(state, data, keys):
            (state, _), metrics = jax.lax.scan(iteration, (state, data), keys)
            return state, jax.tree.map(jnp.mean, metrics)

        keys = jax.random.split(key, iterations)
        if not switches["vmap"]:
            return run(state, data, keys)
        add = lambda t: jax.tree.map(lambda x: x[None], t)  # noqa: E731
        state, metrics = jax.vmap(run)(add(state), add(data), add(keys))
        return jax.tree.map(lambda x: x[0], (state, metrics))

    return jax.jit(chunk, donate_argnums=0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, help="timed updates (default 2000; --quick 20)")
    parser.add_argument("--repeats", type=int, help="timed calls, best kept (default 3; --quick 1)")
    parser.add_argument("--batch-size", type=int, help="default 1024; --quick 32")
    parser.add_argument("--hidden", type=int, help="layer width, two layers (default 1024; --quick 32)")
    parser.add_argument("--dtype", choices=("float32", "bfloat16"),
                        help="compute dtype (default bfloat16; --quick float32)")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--quick", action="store_true",
                        help="tiny CPU smoke run: other defaults, what you pass still wins")
    parser.add_argument("--out", type=output_file)
    args = parser.parse_args()
    fill_defaults(args, full={"updates": 2000, "repeats": 3, "batch_size": 1024, "hidden": 1024,
                              "dtype": "bfloat16"},
                  quick={"updates": 20, "repeats": 1, "batch_size": 32, "hidden": 32,
                         "dtype": "float32"})
    if args.updates < PER_ITERATION or args.updates % PER_ITERATION:
        parser.error(f"--updates must be a positive multiple of {PER_ITERATION}")
    config = dataclasses.replace(
        SACConfig(), actor_hidden=(args.hidden,) * 2, critic_hidden=(args.hidden,) * 2,
        batch_size=args.batch_size, actor_lr=5e-4, critic_lr=5e-4,
        compute_dtype=args.dtype)
    k = jax.random.split(jax.random.PRNGKey(0), 5)
    data = (jax.random.normal(k[0], (ROWS, OBS)),
            jax.random.uniform(k[1], (ROWS, ACT), minval=-1, maxval=1),
            jax.random.uniform(k[2], (ROWS,), minval=-1, maxval=1),
            jax.random.normal(k[3], (ROWS, OBS)),
            (jax.random.uniform(k[4], (ROWS,)) < 0.01).astype(jnp.float32))
    results = {"device": device_name(), "updates": args.updates, "hidden": args.hidden,
               "batch_size": args.batch_size, "dtype": args.dtype,
               "xla_flags": os.environ.get("XLA_FLAGS", ""), "variants": {}}
    for name in args.variants:
        chunk = make_chunk(_switches(name), args.updates, args.batch_size)
        state = learner.init(jax.random.PRNGKey(1), OBS, ACT, config)
        start = time.perf_counter()
        state, metrics = chunk(state, data, jax.random.PRNGKey(2))
        jax.block_until_ready(metrics)
        compile_s = time.perf_counter() - start
        best = float("inf")
        for r in range(args.repeats):
            start = time.perf_counter()
            state, metrics = chunk(state, data, jax.random.PRNGKey(3 + r))
            jax.block_until_ready(metrics)
            best = min(best, time.perf_counter() - start)
        us = best / args.updates * 1e6
        results["variants"][name] = {"us_per_update": us, "first_call_s": compile_s,
                                     "critic_loss": float(metrics["critic/loss"])}
        print(json.dumps({"variant": name, "us_per_update": round(us, 1),
                          "first_call_s": round(compile_s, 1),
                          "critic_loss": float(metrics["critic/loss"])}), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
