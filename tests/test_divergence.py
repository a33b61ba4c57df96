"""A seed whose SAC parameters stop being finite is reported; a run with none left stops."""

from __future__ import annotations

import json
import types

import numpy as np
import pytest

from rlvlmf_jax import cli
from rlvlmf_jax.errors import TrainingDiverged
from rlvlmf_jax.sac import divergence
from rlvlmf_jax.sac import probes

probes.register()


def _sac(actor, critic, log_alpha):
    return types.SimpleNamespace(actor_params={"w": np.asarray(actor, np.float32)},
                                 critic_params={"q": np.asarray(critic, np.float32)},
                                 log_alpha=np.asarray(log_alpha, np.float32))


def test_finite_per_seed_looks_at_actor_critics_and_temperature():
    actor, critic, log_alpha = np.ones((4, 2, 3)), np.ones((4, 2, 5)), np.zeros(4)
    actor[1, 0, 2] = np.nan
    critic[2, 1, 0] = np.inf
    log_alpha[3] = -np.inf
    got = np.asarray(divergence.finite_per_seed(_sac(actor, critic, log_alpha)))
    want = [np.isfinite(a).all() and np.isfinite(c).all() and np.isfinite(t)
            for a, c, t in zip(actor, critic, log_alpha)]
    assert got.tolist() == want == [True, False, False, False]


def test_watch_says_once_per_seed_and_stops_when_none_is_left():
    said = []
    watch = divergence.DivergenceWatch(2, log=said.append)
    nan_second = _sac([[1.0], [np.nan]], np.ones((2, 1)), np.zeros(2))
    watch.check(nan_second, 100)
    watch.check(nan_second, 200)
    assert len(said) == 1 and said[0].startswith("seed 1 diverged by step 100")
    assert watch.summary() == {"diverged_at_step": [None, 100]}
    with pytest.raises(TrainingDiverged, match="every seed diverged .* by step 300"):
        watch.check(_sac(np.full((2, 1), np.nan), np.ones((2, 1)), np.zeros(2)), 300)
    assert watch.summary() == {"diverged_at_step": [300, 100]}
    assert divergence.DivergenceWatch(3).summary() == {}


def test_a_mean_q_no_bounded_reward_can_reach_is_said_once_per_seed():
    """Rewards within +-1 at discount 0.99 reach at most +-100; twice that is out."""
    said = []
    watch = divergence.DivergenceWatch(3, log=said.append)
    watch.check_q(np.array([150.0, -199.0, np.nan]), 1.0, 0.99, 1000)  # soft-Q slack
    assert said == [] and watch.summary() == {}
    watch.check_q(np.array([228.0, -1872.0, np.nan]), 1.0, 0.99, 2000)
    watch.check_q(np.array([300.0, -3000.0, 250.0]), 1.0, 0.99, 3000)
    assert [line.split(":")[1] for line in said] == [" seed 0", " seed 1", " seed 2"]
    assert "-1,872.0 at step 2000" in said[1] and "+-100" in said[1]
    assert watch.summary() == {"q_beyond_reach_at_step": [2000, 2000, 3000]}
    watch.check_q(np.array([1e6]), 1.0, 1.0, 4000)  # undiscounted: no bound to check
    assert len(said) == 3


def _diverge(seeds_bad):
    """``finite_per_seed`` as if the seeds in ``seeds_bad`` had diverged."""
    real = divergence.finite_per_seed

    def fake(sac):
        ok = np.asarray(real(sac)).copy()
        ok[list(seeds_bad)] = False
        return ok
    return fake


def test_one_diverged_seed_is_reported_and_the_others_train_on(tmp_path, monkeypatch, capsys,
                                                              tiny_cli):
    monkeypatch.setattr(divergence, "finite_per_seed", _diverge([1]))
    out = tmp_path / "run"
    assert cli.main(["train", "probe-point-wall", "--reward", "sparse", "--seeds", "2",
                     "--steps", "80", "--out", str(out), *tiny_cli]) == 0
    assert "seed 1 diverged by step 40" in capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["diverged_at_step"] == [None, 40]


def test_a_resumed_run_keeps_the_step_a_seed_diverged_at(tmp_path, monkeypatch, capsys,
                                                        tiny_cli):
    """The record travels in the checkpoint: a resume says neither the seed's divergence
    again nor a later step for it."""
    monkeypatch.setattr(divergence, "finite_per_seed", _diverge([1]))
    out = tmp_path / "run"
    assert cli.main(["train", "probe-point-wall", "--reward", "sparse", "--seeds", "2",
                     "--steps", "80", "--out", str(out), *tiny_cli,
                     "log.checkpoint_every=40"]) == 0
    capsys.readouterr()
    assert cli.main(["train", "--resume", str(out), "--steps", "160"]) == 0
    assert "diverged" not in capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["env_steps"] == 160 and summary["diverged_at_step"] == [None, 40]


def test_a_divergence_record_must_fit_the_run():
    assert divergence.DivergenceWatch.resumed(2, {"diverged_at_step": [None, 7]}).summary() == {
        "diverged_at_step": [None, 7]}
    assert divergence.DivergenceWatch.resumed(2, None).summary() == {}
    with pytest.raises(ValueError, match="record of 3 seeds for a run of 2"):
        divergence.DivergenceWatch(2, diverged_at_step=[None, None, 4])


def test_a_run_whose_seeds_all_diverged_stops_without_a_checkpoint(tmp_path, monkeypatch,
                                                                  capsys, tiny_cli):
    monkeypatch.setattr(divergence, "finite_per_seed", _diverge([0, 1]))
    out = tmp_path / "run"
    assert cli.main(["train", "probe-point-wall", "--reward", "sparse", "--seeds", "2",
                     "--steps", "80", "--out", str(out), *tiny_cli]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "every seed diverged" in err and str(out) in err, err
    assert not (out / "summary.json").exists()
    assert not any((out / "checkpoints").iterdir())


def test_the_advice_after_divergence_is_what_works(tmp_path, monkeypatch, capsys, tiny_cli):
    """A resume replays the same steps (and may not change sac.*), so the one-line
    advice is a new run with lower learning rates, or ``--resume --steps`` at the last
    finite checkpoint, which evaluates and summarises that part."""
    calls = []

    def second_chunk_diverges(sac):
        calls.append(1)
        ok = np.asarray(divergence._all_finite((sac.actor_params, sac.critic_params,
                                                sac.log_alpha))).copy()
        return ok & (len(calls) < 2)
    monkeypatch.setattr(divergence, "finite_per_seed", second_chunk_diverges)
    out = tmp_path / "run"
    argv = ["train", "probe-point-wall", "--reward", "sparse", "--seeds", "2", "--steps",
            "120", "--out", str(out), *tiny_cli, "log.checkpoint_every=40"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "by step 80" in err and "new run with lower sac.actor_lr, sac.critic_lr" in err
    assert "--resume with --steps at the last checkpoint's step" in err, err
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["40"]
    monkeypatch.undo()
    assert cli.main(["train", "--resume", str(out), "sac.actor_lr=1e-4"]) == 2
    assert "sac.actor_lr" in capsys.readouterr().err
    assert cli.main(["train", "--resume", str(out), "--steps", "40"]) == 0
    assert json.loads((out / "summary.json").read_text())["env_steps"] == 40


def test_a_sweep_marks_a_diverged_run_and_goes_on(tmp_path, monkeypatch):
    """``rlvlmf sweep``: the diverged cell is a row that says so; the next cell still
    runs (training itself is stubbed here: only the sweep's handling is under test)."""
    from rlvlmf_jax.run import loop, sweep, sweep_report

    path = tmp_path / "sweep.toml"
    path.write_text('tasks = ["cartpole"]\nmethods = ["gt-dense", "gt-sparse"]\nseeds = 2\n')
    grid = sweep.load(path)
    ran = []

    def train(config, run_dir, resume=False):
        ran.append(config.reward)
        raise TrainingDiverged("every seed diverged (non-finite SAC parameters) by step 40")
    monkeypatch.setattr(loop, "train", train)
    said = []
    records = sweep.run(grid, tmp_path / "out", log=said.append)
    assert ran == ["gt", "sparse"]
    assert [r["status"] for r in records] == ["diverged", "diverged"]
    assert any("cartpole/gt-dense: every seed diverged" in s for s in said)
    sweep_report.write_report(tmp_path / "out")
    table = (tmp_path / "out" / "results.md").read_text()
    assert "| cartpole | gt-dense | diverged |" in table


def test_the_sweep_table_says_how_many_seeds_its_mean_left_out(tmp_path):
    from rlvlmf_jax.run import sweep_report

    run = tmp_path / "run"
    run.mkdir()
    (run / "summary.json").write_text(json.dumps({
        "env_steps": 80, "wall_s": 3.0, "diverged_at_step": [None, 40],
        "eval/return": {"mean": -5.0, "stderr": float("nan"), "per_seed": [-5.0, None]}}))
    (run / "config.json").write_text(json.dumps({"seeds": 2, "reward": "gt",
                                                 "oracle": {"kind": "gt"}}))
    (run / "metrics.jsonl").write_text("")
    row = sweep_report._read_run(run, "eval/return", 0.01)
    assert row["diverged"] == 1
    row.update(task="cartpole", method="gt-dense", status="done")
    table = sweep_report.markdown_table([row])
    assert "| -5 ± - | 2 (1 diverged) | 80 |" in table, table


def test_the_learned_loop_checks_q_from_the_critic_reset_on():
    from rlvlmf_jax.pebble.loop import LoopProgress, RLVLMF
    from rlvlmf_jax.sac.config import SACConfig

    algo = object.__new__(RLVLMF)  # only what check_q reads
    algo.program = types.SimpleNamespace(reward_bound=1.0)
    algo.trainer = types.SimpleNamespace(sac_config=SACConfig(discount=0.99))
    said = []
    watch = divergence.DivergenceWatch(1, log=said.append)
    metrics = {"critic/q": np.array([5000.0])}
    algo.check_q(watch, metrics, LoopProgress(env_steps=100, critic_reset=False))
    assert said == []  # pre-training's k-NN reward has no bound
    algo.check_q(watch, {}, LoopProgress(env_steps=150, critic_reset=True))  # no update ran
    algo.check_q(watch, metrics, LoopProgress(env_steps=200, critic_reset=True))
    assert len(said) == 1 and "5,000.0 at step 200" in said[0]
