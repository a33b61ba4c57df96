"""The RL-VLM-F loop compiles its between-chunk programs ahead, on background threads
(``RLVLMF.precompile``): the run's own calls then find them compiled."""

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlvlmf_jax import envs
from rlvlmf_jax.pebble.core import PebbleConfig
from rlvlmf_jax.pebble.loop import RLVLMF
from rlvlmf_jax.pebble.preferences import LabelledPairs
from rlvlmf_jax.sac.config import SACConfig
from rlvlmf_jax.sac.training import TrainConfig

BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"


@pytest.fixture
def backend_compiles():
    """Names of the XLA backend compiles while the test runs, the persistent cache off
    (a program loaded from disk would hide a second compile)."""
    seen: list[str] = []

    def listener(event, duration, **kwargs):
        if event == BACKEND_COMPILE:
            seen.append(kwargs.get("fun_name", "?"))

    enabled = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield seen
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
        jax.config.update("jax_enable_compilation_cache", enabled)


def _toy_loop() -> RLVLMF:
    sac = dataclasses.replace(SACConfig(), actor_hidden=(8,), critic_hidden=(8,),
                              batch_size=16)
    train = TrainConfig(num_envs=2, updates_per_step=0.5, learning_starts=20,
                        buffer_capacity=300, chunk_steps=20)
    pebble = PebbleConfig(unsup_steps=20, session_every=40, queries_per_session=4,
                          budget=8, image_size=48, oracle_image_size=8, reference_size=32,
                          relabel_chunk=100, reward_epochs=2, ensemble=2)
    return RLVLMF(envs.make("cartpole"), sac, train, pebble)


def test_precompiled_programs_compile_once(backend_compiles):
    algo = _toy_loop()
    state, progress = algo.init(jax.random.PRNGKey(0), 1)
    pool = algo.precompile(state, progress, 200)
    pool.shutdown(wait=True)
    assert len(backend_compiles) >= 5  # refresh, queries, learn, reset, alignment
    backend_compiles.clear()

    key = jax.random.fold_in(jax.random.PRNGKey(1), 2)  # as the loop makes its keys
    state = algo.refresh(state, key)
    q = algo.queries(state, key)
    m = q.progress_0.shape[1]
    pairs = LabelledPairs(q.frames_0, q.frames_1, np.zeros((1, m), np.float32),
                          np.asarray(q.progress_0, np.float32),
                          np.asarray(q.progress_1, np.float32), np.ones((1, m), bool))
    state, _ = algo.learn(state, pairs, key)
    jax.block_until_ready(algo.alignment(state, key))
    state = jax.block_until_ready(algo.reset_critic(state, key))
    assert backend_compiles == []

    ones = jnp.ones(2)
    fresh = time.time_ns() * 1.0  # a program no cache can hold: the check sees compiles
    jax.block_until_ready(jax.jit(lambda x: x * fresh)(ones))
    assert "jit(<lambda>)" in backend_compiles


def test_only_the_programs_a_run_still_calls_are_compiled_ahead(monkeypatch):
    from rlvlmf_jax.pebble import loop

    algo = _toy_loop()
    state, progress = algo.init(jax.random.PRNGKey(0), 1)
    compiled = []
    monkeypatch.setattr(loop, "_compile_quietly", lambda fn, args: compiled.append(fn))

    def ahead(steps=200, **where):
        compiled.clear()
        pool = algo.precompile(state, dataclasses.replace(progress, **where), steps)
        if pool is not None:
            pool.shutdown(wait=True)
        return set(compiled)

    sessions = {algo.queries, algo.learn, algo.alignment}
    assert algo.pretrain_end == 40 and progress.next_session == 40
    assert ahead() == {algo.refresh, algo.reset_critic} | sessions
    assert ahead(steps=40) == {algo.refresh}  # the run ends as pre-training does
    assert ahead(critic_reset=True, env_steps=60, next_session=80) == sessions  # resumed
    assert ahead(steps=80, critic_reset=True, env_steps=60, next_session=80) == set()
    assert ahead(critic_reset=True, env_steps=60, labels_sent=8) == set()  # budget spent
    assert ahead(env_steps=200) == set()  # a finished run, resumed
    algo.config = dataclasses.replace(algo.config, precompile=False)
    assert algo.precompile(state, progress, 200) is None
