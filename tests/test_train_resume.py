"""Checkpoints and resumption: a stopped-and-resumed run equals the uninterrupted one."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from rlvlmf_jax.run import config as cfg
from rlvlmf_jax.run import loop
from rlvlmf_jax.run.checkpoint import Checkpointer, CheckpointMismatch
from rlvlmf_jax.sac import probes
from rlvlmf_jax.sac.training import Trainer

probes.register()

OVERRIDES = {
    "steps": 160,
    "seeds": 2,
    "sac.actor_hidden": "8,8",
    "sac.critic_hidden": "8,8",
    "sac.batch_size": 16,
    "train.num_envs": 4,
    "train.updates_per_step": 0.5,
    "train.learning_starts": 40,
    "train.buffer_capacity": 100,  # wraps around during the run
    "train.chunk_steps": 40,
    "eval.every": 80,
    "eval.episodes": 3,
    "log.checkpoint_every": 80,
    "log.progress": "false",
}


def _config(**extra):
    return cfg.resolve("probe-point-wall", "sparse", overrides={**OVERRIDES, **extra})


def _train_records(run_dir):
    records = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if not k.startswith("time")}
            for r in records if "train/episodes" in r]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("full")
    return loop.train(_config(), run_dir / "run")


def test_stopped_and_resumed_run_equals_uninterrupted(uninterrupted, tmp_path):
    run_dir = tmp_path / "run"
    first = loop.train(_config(), run_dir, max_chunks=3)  # stops after step 120
    assert first.env_steps == 120
    assert Checkpointer(run_dir / "checkpoints").latest_step() == 80
    resumed = loop.train(_config(), run_dir, resume=True)
    assert resumed.env_steps == 160

    a, b = uninterrupted.state, resumed.state
    for x, y in zip(jax.tree.leaves(a.seeds.sac), jax.tree.leaves(b.seeds.sac)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):  # buffers, envs, keys too
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # The log reads as one run: the chunk logged after the checkpoint by the stopped
    # call was dropped and written again, identically.
    assert _train_records(run_dir) == _train_records(uninterrupted.run_dir)
    for key in ("eval/return", "eval/success_rate"):
        np.testing.assert_array_equal(uninterrupted.final_eval[key], resumed.final_eval[key])


def test_the_next_chunk_is_queued_before_a_plain_boundary_is_read(tmp_path, monkeypatch):
    """Between plain boundaries the host queues chunk k+1 before it reads chunk k's
    metrics, so the device never waits on the host's logging; at an evaluation or a
    checkpoint it reads first, since the next chunk donates the state."""
    events = []
    real_compiled, real_to_host = Trainer.compiled_chunk, loop.multihost.to_host

    def compiled_chunk(self, state):
        chunk = real_compiled(self, state)
        return lambda s: (events.append("launch"), chunk(s))[1]

    monkeypatch.setattr(Trainer, "compiled_chunk", compiled_chunk)
    monkeypatch.setattr(loop.multihost, "to_host",
                        lambda x: (events.append("read"), real_to_host(x))[1])
    result = loop.train(_config(), tmp_path / "run")  # boundaries 40, 80 (eval, save), 120, 160
    assert result.env_steps == 160
    plain, evaluated = ["launch", "read"], ["read", "read"]  # the next launch; metrics, eval
    assert events == ["launch", *plain, *evaluated, "launch", *plain, *evaluated]


def test_checkpoint_holds_full_state_and_ignores_partial_saves(uninterrupted):
    ckpt_dir = uninterrupted.run_dir / "checkpoints"
    # A save killed half-way leaves orbax's temporary directory behind.
    (ckpt_dir / "999.orbax-checkpoint-tmp-1234").mkdir()
    (ckpt_dir / "999.orbax-checkpoint-tmp-1234" / "junk").write_text("partial")
    ckpt = Checkpointer(ckpt_dir)
    assert ckpt.latest_step() == 160
    assert ckpt.all_steps() == [80, 160]
    trainer = loop.make_trainer(_config())
    state, meta = ckpt.restore(160, loop.abstract_state(trainer, _config()))
    assert meta["step"] == 160
    for x, y in zip(jax.tree.leaves(state), jax.tree.leaves(uninterrupted.state)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # Policy-only restore leaves the replay buffers abstract.
    light, _ = ckpt.restore(160, loop.abstract_state(trainer, _config()), items=("state",))
    assert isinstance(light.seeds.replay.data.obs, jax.ShapeDtypeStruct)
    np.testing.assert_array_equal(
        np.asarray(light.seeds.sac.log_alpha), np.asarray(state.seeds.sac.log_alpha)
    )
    ckpt.close()


def test_a_checkpoint_of_another_configuration_is_an_error_not_skipped(uninterrupted):
    """Damage makes restore_latest fall back to an older checkpoint; a checkpoint
    shaped for other networks must not (every older one would be skipped too)."""
    ckpt = Checkpointer(uninterrupted.run_dir / "checkpoints")
    other = _config(**{"sac.actor_hidden": "4,4"})
    said = []
    with pytest.raises(CheckpointMismatch, match="does not match"):
        ckpt.restore_latest(loop.abstract_state(loop.make_trainer(other), other), log=said.append)
    assert said == [] and ckpt.all_steps() == [80, 160]
    ckpt.close()


def test_resume_refuses_a_changed_config(uninterrupted):
    with pytest.raises(cfg.ConfigError, match="sac.batch_size"):
        loop.train(_config(**{"sac.batch_size": 32}), uninterrupted.run_dir, resume=True)


def test_fresh_run_refuses_an_existing_run_dir(uninterrupted):
    with pytest.raises(cfg.ConfigError, match="--resume"):
        loop.train(_config(), uninterrupted.run_dir)


def test_run_dir_layout(uninterrupted):
    d = uninterrupted.run_dir
    assert cfg.load(d / "config.json") == _config()
    about = json.loads((d / "config.json").read_text())["_about"]
    assert about["task"]["name"] == "probe-point-wall"
    assert list((d / "tb").glob("events.out.tfevents.*"))
    summary = json.loads((d / "summary.json").read_text())
    assert summary["env_steps"] == 160
    assert set(summary["eval/success_rate"]) == {"mean", "stderr", "per_seed"}
    # the wall's parts: start-up (set-up, initial state) and the chunk's compile
    assert 0 < summary["startup_s"] and 0 < summary["compile_s"]
    assert summary["startup_s"] + summary["compile_s"] < summary["wall_s"]
    assert summary["startup_s"] == pytest.approx(uninterrupted.startup_s)
    last = _train_records(d)[-1]
    assert last["step"] == 160 and len(last["critic/loss/per_seed"]) == 2


def test_resuming_a_finished_run_keeps_its_final_evaluation(uninterrupted, tmp_path):
    """No chunk runs on resume, yet summary.json keeps the final evaluation: the final
    checkpoint is evaluated again with the same keys, so the numbers are the same, also
    for a run killed between its last checkpoint and summary.json."""
    import shutil

    run_dir = tmp_path / "run"
    shutil.copytree(uninterrupted.run_dir, run_dir)
    want = json.loads((run_dir / "summary.json").read_text())
    for killed_before_summary in (True, False):
        if killed_before_summary:
            (run_dir / "summary.json").unlink()
        again = loop.train(_config(), run_dir, resume=True)
        assert again.env_steps == 160
        summary = json.loads((run_dir / "summary.json").read_text())
        for key in ("eval/return", "eval/success_rate"):
            np.testing.assert_array_equal(again.final_eval[key], uninterrupted.final_eval[key])
            assert summary[key] == want[key]
    assert _train_records(run_dir) == _train_records(uninterrupted.run_dir)  # nothing added
