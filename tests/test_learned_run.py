"""``rlvlmf train --reward learned``: RL-VLM-F end to end from the command line on
CartPole, its run directory and figures, an exact resume, and the library's own loop
(``RLVLMF.run``) at toy scale.

The end-to-end test is the issue's criterion: with the perfect GT teacher and the
``cartpole_cpu`` preset cut to 8,000 steps per seed (400 labels: a session of 80 every
1000 steps from 2000 to 6000), the deterministic policy balances the pole -- success in >= 80%
of 10 evaluation episodes -- on a 2-core CPU in under 10 minutes (294 s measured on
2026-12-17 beside another training run).
"""

import dataclasses
import json

import jax
import numpy as np
import pytest

from rlvlmf_jax import envs
from rlvlmf_jax.cli import main
from rlvlmf_jax.oracle.teachers import GTPreference
from rlvlmf_jax.pebble.core import PebbleConfig
from rlvlmf_jax.pebble.loop import RLVLMF
from rlvlmf_jax.run import config as cfg
from rlvlmf_jax.run.learned import train_learned
from rlvlmf_jax.run.logger import read
from rlvlmf_jax.sac.config import SACConfig
from rlvlmf_jax.sac.training import TrainConfig

SUCCESS = 0.8  # of 10 deterministic evaluation episodes


@pytest.mark.slow
def test_rlvlmf_cartpole_from_the_cli_balances_the_pole(tmp_path, capsys):
    run = tmp_path / "run"
    code = main(["train", "cartpole", "--reward", "learned", "--oracle", "gt",
                 "--config", "cartpole_cpu", "--steps", "8000", "--out", str(run),
                 "oracle.synchronous=true",
                 "log.progress=false"])
    assert code == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["eval/success_rate"]["mean"] >= SUCCESS, summary
    assert summary["labels/sent_per_seed"] == 400  # sessions at 2000 ... 6000
    assert summary["analysis/label_accuracy"] == 1.0  # a perfect teacher
    assert summary["analysis/spearman_replay"] > 0.5
    for name in ("config.json", "metrics.jsonl", "label_accuracy.png", "reward_alignment.png",
                 "labels.npz", "alignment.npz"):
        assert (run / name).is_file(), name
    records = read(run / "metrics.jsonl")
    learned = [r for r in records if "reward/spearman_gt" in r]
    assert len(learned) == 5  # a session every 1000 steps from 2000 to 6000
    assert all(r["labels/accuracy"] == 1.0 for r in learned)
    assert max(r["labels/count"] for r in learned) == 400
    assert learned[-1]["reward/train_acc"] > 0.8 and learned[-1]["reward/n_labels"] == 400
    stored = np.load(run / "labels.npz")
    assert stored["label"].shape == (400,) and stored["bin_count"].sum() == 400
    out = capsys.readouterr().out
    assert "label accuracy vs GT: 1.000" in out
    # the learned run's checkpoint evaluates like any other run
    assert main(["eval", str(run), "--no-gif"]) == 0


def _toy(tmp_path_factory, name, **extra):
    """The toy schedule of the RLVLMF.run test below (the same compiled programs, so the
    persistent compilation cache serves both)."""
    overrides = {
        "steps": 1200, "seeds": 1, "oracle.kind": "gt", "oracle.synchronous": True,
        "sac.actor_hidden": "32,32", "sac.critic_hidden": "32,32", "sac.batch_size": 64,
        "sac.actor_lr": 3e-4, "sac.critic_lr": 3e-4,
        "train.num_envs": 4, "train.updates_per_step": 0.25, "train.learning_starts": 200,
        "train.buffer_capacity": 2000, "train.chunk_steps": 200,
        "pebble.unsup_steps": 200, "pebble.session_every": 400,
        "pebble.queries_per_session": 48, "pebble.budget": 96, "pebble.image_size": 48,
        "pebble.oracle_image_size": 16, "pebble.reference_size": 256,
        "pebble.relabel_chunk": 500, "pebble.reward_epochs": 30, "pebble.reward_lr": 1e-3,
        "eval.episodes": 2, "eval.every": 0, "log.progress": False,
        "log.tensorboard": False, "log.checkpoint_every": 400, **extra,
    }
    config = cfg.resolve("cartpole", "learned", None, overrides)
    return config, tmp_path_factory.mktemp(name)


@pytest.mark.slow
def test_learned_run_resumes_exactly(tmp_path_factory):
    """Stopped after 3 chunks (checkpoint at 400 steps, labels of the 400-step session
    learned before it) and resumed: the same parameters, reward model and labels as
    the run that was never stopped. The teacher flips 30% of its labels, so the resumed
    run's second session matches only if the teacher's random stream was restored."""
    config, whole_dir = _toy(tmp_path_factory, "whole", **{"oracle.epsilon": 0.3})
    whole = train_learned(config, whole_dir / "run")
    _, part_dir = _toy(tmp_path_factory, "part")
    stopped = train_learned(config, part_dir / "run", max_chunks=3)
    assert stopped.env_steps == 600 and not (part_dir / "run" / "summary.json").exists()
    resumed = train_learned(config, part_dir / "run", resume=True)
    assert resumed.env_steps == 1200

    a, b = jax.device_get(whole.state), jax.device_get(resumed.state)
    for name in ("actor_params", "critic_params", "log_alpha"):
        jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6),
                     getattr(a.seeds.sac, name), getattr(b.seeds.sac, name))
    jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6),
                 a.seeds.reward_params.reward.params, b.seeds.reward_params.reward.params)
    np.testing.assert_array_equal(a.seeds.reward_params.prefs.label,
                                  b.seeds.reward_params.prefs.label)
    assert np.all(np.asarray(b.seeds.reward_params.prefs.count) == 96)
    for key in whole.final_eval:
        np.testing.assert_allclose(whole.final_eval[key], resumed.final_eval[key], rtol=1e-5)
    steps = [r["step"] for r in read(part_dir / "run" / "metrics.jsonl") if "time/wall_s" in r]
    assert steps == sorted(set(steps))  # the resumed log reads as one run
    assert dataclasses.asdict(cfg.load(part_dir / "run" / "config.json")) == dataclasses.asdict(config)


@pytest.mark.slow
def test_rlvlmf_cartpole_learns_a_reward_from_gt_preferences():
    """The library's own loop (``RLVLMF.run``, no run directory) on the toy schedule of
    the resume test above, which runs first so the persistent compilation cache holds
    its programs: labels flow, the budget holds, the reward learns."""
    task = envs.make("cartpole")
    sac = dataclasses.replace(SACConfig(), actor_hidden=(32, 32), critic_hidden=(32, 32), batch_size=64)
    train = TrainConfig(num_envs=4, updates_per_step=0.25, learning_starts=200,
                        buffer_capacity=2000, chunk_steps=200)
    pebble = PebbleConfig(unsup_steps=200, session_every=400, queries_per_session=48, budget=96,
                          image_size=48, oracle_image_size=16, reference_size=256,
                          relabel_chunk=500, reward_epochs=30, reward_lr=1e-3)
    algo = RLVLMF(task, sac, train, pebble)
    result = algo.run(GTPreference(), seeds=1, steps=1200, synchronous=True, eval_episodes=2,
                      progress_bar=False)
    learned = [r for r in result.history if "reward/spearman_gt" in r]
    assert len(learned) == 2  # sessions at 400 and 800 steps; the budget stops the third
    assert result.label_stats["labels/sent_per_seed"] == 96
    assert int(np.asarray(learned[-1]["labels/count"])[0]) == 96
    assert float(np.asarray(learned[-1]["labels/accuracy"])[0]) == 1.0  # a perfect teacher
    # the reward, learned from 96 labels on frames of the agent's own episodes, ranks
    # held-out frames by how upright the pole is
    assert float(np.asarray(learned[-1]["reward/spearman_gt"])[0]) > 0.6
    assert np.isfinite(np.asarray(result.final_eval["eval/return"])).all()
    # pre-training and training ran one compiled chunk; the critic reset switched it
    # from the k-NN reward to the learned one
    assert algo.trainer.chunk_compiles == 1
    # and every session's programs were compiled once (a weakly typed leaf of the
    # initial state once made the second session compile them again)
    for program in (algo.learn, algo.queries, algo.alignment):
        assert program._cache_size() == 1, program
    assert not np.asarray(result.state.seeds.reward_params.pretraining).any()


def test_resuming_a_finished_learned_run_keeps_its_final_evaluation(tmp_path, monkeypatch):
    """A learned run killed between its last checkpoint and summary.json, resumed: no
    chunk runs, and the final checkpoint is evaluated again, with the final step's
    keys, for the summary, and the spending the checkpoint recorded is counted with the
    resume's. The algorithm and the checkpoint are stubs: no compiling."""
    import types

    from rlvlmf_jax.pebble.labelling import LabelPipeline
    from rlvlmf_jax.pebble.loop import LoopProgress
    from rlvlmf_jax.run import analysis, learned, sharding
    from rlvlmf_jax.run.loop import eval_key

    config = cfg.resolve("cartpole", "learned", None, {
        "steps": 400, "train.num_envs": 4, "train.chunk_steps": 200, "train.learning_starts": 200,
        "pebble.unsup_steps": 200, "pebble.session_every": 200, "log.progress": False,
        "log.tensorboard": False, "oracle.kind": "gt"})
    state = types.SimpleNamespace(seeds=types.SimpleNamespace(sac=None))
    asked = []

    class Algo:
        trainer = types.SimpleNamespace(task=types.SimpleNamespace(describe=dict))
        task = trainer.task

        def pipeline(self, oracle, synchronous, progress):
            return LabelPipeline(oracle, budget=0, queries_per_session=1)

        def advance(self, *args):
            raise AssertionError("a finished run trains no chunk")

        def precompile(self, got, progress, steps):
            assert progress.env_steps == steps == 400  # which compiles nothing ahead

        def evaluate(self, got, key, episodes, initial_states):
            assert got is state
            asked.append(np.asarray(key))
            return {"eval/return": np.array([7.0]), "eval/success_rate": np.array([1.0])}

    class Checkpoints:
        def __init__(self, *args, **kwargs):
            pass

        def restore_latest(self, abstract):
            return 400, state, {"loop": LoopProgress(env_steps=400).to_dict(),
                                "label_tallies": {"reasons": {"ok": 8},
                                                  "usage": {"oracle/http_calls": 10.0}}}

        def close(self):
            pass

    monkeypatch.setattr(learned, "make_algo", lambda config, task=None: Algo())
    monkeypatch.setattr(learned, "abstract_state", lambda algo, config: None)
    monkeypatch.setattr(learned, "Checkpointer", Checkpoints)
    monkeypatch.setattr(sharding, "shard_seeds", lambda state, seeds: state)
    monkeypatch.setattr(sharding, "describe", lambda state: "1 x cpu")
    monkeypatch.setattr(analysis, "write_analysis", lambda *args: {})
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    cfg.save(config, run_dir / "config.json")
    class Client(GTPreference):  # a VLM client that made 4 calls since the resume
        def stats(self):
            return {"http_calls": 4}

    result = train_learned(config, run_dir, resume=True, oracle=Client())
    assert result.env_steps == 400 and result.final_eval["eval/return"] == [7.0]
    np.testing.assert_array_equal(asked, [np.asarray(eval_key(config, 400))])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["eval/return"]["mean"] == 7.0 and summary["eval/success_rate"]["mean"] == 1.0
    assert summary["oracle/http_calls"] == 14.0  # the checkpoint's 10 and the resume's 4


def test_a_run_that_ends_before_its_first_session_is_warned_about(tmp_path, capsys,
                                                                  monkeypatch, tiny_overrides):
    """--steps at or below seed + pre-training steps asks for no label: said at the start
    (the run itself is valid; its reward model is just never fitted)."""
    from rlvlmf_jax.pebble.core import no_feedback_problem
    from rlvlmf_jax.run import learned

    short = cfg.resolve("cartpole", "learned", None, dict(tiny_overrides, steps=200))
    assert short.train.learning_starts + short.pebble.unsup_steps == 200
    assert "step 200" in no_feedback_problem(short.train, short.pebble, short.steps)
    longer = dataclasses.replace(short, steps=300)
    assert no_feedback_problem(longer.train, longer.pebble, longer.steps) is None
    none_wanted = dataclasses.replace(short.pebble, budget=0)
    assert no_feedback_problem(short.train, none_wanted, short.steps) is None

    class Stop(Exception):
        pass

    def stop(*args, **kwargs):
        raise Stop

    monkeypatch.setattr(learned, "make_algo", stop)  # the warning comes before any compile
    with pytest.raises(Stop):
        train_learned(short, tmp_path / "run")
    assert "warning: the first feedback session would come at step 200" in capsys.readouterr().err
