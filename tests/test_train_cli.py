"""`rlvlmf train` / `rlvlmf eval` end to end on a probe task, and their errors."""

from __future__ import annotations

import json

import pytest

from rlvlmf_jax import cli
from rlvlmf_jax.run import config as cfg
from rlvlmf_jax.sac import probes

probes.register()

@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, tiny_cli):
    out = tmp_path_factory.mktemp("cli") / "run"
    # Overrides on both sides of the options.
    argv = ["train", "probe-point-wall", tiny_cli[0], "--reward", "sparse", "--seeds", "2",
            "--steps", "80", "--out", str(out), *tiny_cli[1:]]
    assert cli.main(argv) == 0
    return out


def test_train_writes_a_run(run_dir):
    config = cfg.load(run_dir / "config.json")
    assert config.reward == "sparse" and config.seeds == 2 and config.steps == 80
    assert config.sac.critic_hidden == (8, 8)
    assert (run_dir / "summary.json").is_file()
    assert (run_dir / "checkpoints" / "80").is_dir()


def test_resume_extends_a_finished_run(run_dir):
    assert cli.main(["train", "--resume", str(run_dir), "--steps", "120"]) == 0
    records = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in records if "train/episodes" in r]
    assert steps == [40, 80, 120]
    assert cfg.load(run_dir / "config.json").steps == 120


def test_eval_writes_results_gif_and_curve(run_dir, capsys):
    assert cli.main(["eval", str(run_dir), "--gif-episodes", "2", "--size", "16"]) == 0
    out = capsys.readouterr().out
    assert "eval/success_rate" in out
    results = json.loads((run_dir / "eval" / "results.json").read_text())
    assert len(results["eval/return"]["per_seed"]) == 2
    from PIL import Image

    gif = Image.open(run_dir / "eval" / "episodes.gif")
    assert gif.size == (32, 16) and gif.n_frames > 1  # two 16-px episodes side by side
    assert (run_dir / "eval" / "learning_curve.png").stat().st_size > 1000


def test_the_eval_gif_shows_hidden_geoms_unless_the_vlm_view_is_asked(run_dir, monkeypatch):
    """People watch the GIF: the MetaWorld gripper, hidden from the VLM, is drawn in it;
    ``--vlm-view`` draws the VLM's images instead."""
    from rlvlmf_jax.run import rollouts

    seen, render = [], rollouts.render_over_time

    def spy(*args, **kwargs):
        seen.append(kwargs.get("show_hidden"))
        return render(*args, **kwargs)

    monkeypatch.setattr(rollouts, "render_over_time", spy)
    for flags in ([], ["--vlm-view"]):
        assert cli.main(["eval", str(run_dir), "--gif-episodes", "1", "--size", "16",
                         *flags]) == 0
    assert seen == [True, False]


def test_a_damaged_metrics_log_is_said_not_drawn_silently(tmp_path, capsys):
    """Lines that are not records are skipped and counted; a log with none left, or
    none at all, is a problem `rlvlmf eval` reports (it used to draw empty axes)."""
    from rlvlmf_jax.run import evaluate, logger

    log, png = tmp_path / "metrics.jsonl", tmp_path / "curve.png"
    log.write_bytes(b'{"step": 10, "eval/return": -5.0}\n[1, 2]\n\xff\xfe junk\n'
                    b'{"step": "10"}\n\n{"step": 20, "eval/ret')
    said = []
    assert [r["step"] for r in logger.read(log, log=said.append)] == [10]
    assert said == [f"{log}: skipped 4 line(s) that are not metric records (kept 1)"]
    assert evaluate.plot_learning_curve(log, png) == [] and png.stat().st_size > 1000
    assert "skipped 4 line(s)" in capsys.readouterr().err
    log.write_text("not a record\n")
    assert evaluate.plot_learning_curve(log, png) == [
        f"the learning curve is empty: {log} holds no metric records"]
    missing = tmp_path / "gone.jsonl"
    assert evaluate.plot_learning_curve(missing, png) == [
        f"no learning curve: {missing} does not exist"]


def test_eval_of_a_run_whose_log_is_garbage_says_so(run_dir, tmp_path, capsys):
    import shutil

    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    (copy / "metrics.jsonl").write_text("garbage\n")
    assert cli.main(["eval", str(copy), "--no-gif"]) == 1
    assert "rlvlmf eval: the learning curve is empty" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["train", "probe-point", "sac.batch_sise=3"], "unknown config key 'sac.batch_sise'"),
        (["train", "probe-point", "sac.batch_size=big"], "sac.batch_size expects an integer"),
        (["train", "probe-point", "sac.tau=2"], "sac.tau must be in (0, 1]"),
        (["train", "probe-point", "sac.alpha_lr=inf"], "sac.alpha_lr must be finite and > 0"),
        (["train", "probe-point", "pebble.reward_lr=nan"], "pebble.reward_lr must be finite"),
        (["train", "probe-point", "oracle.beta=nan"], "oracle.beta must be > 0"),
        (["train", "probe-point", "oracle.gamma=nan"], "oracle.gamma must be in (0, 1]"),
        (["train", "probe-point", "oracle.progress_range=inf"], "oracle.progress_range must"),
        (["train", "probe-point", "eval.initial_states=fixed"],
         "eval.initial_states must be one of random, training"),
        (["train", "probe-point", "--steps", "1001"], "multiple of train.chunk_steps"),
        (["train", "probe-point", "train.chunk_steps=0"],
         "train.chunk_steps (0) must be a positive multiple of train.num_envs"),
        (["train", "probe-point", "--reward", "learned", "pebble.image_size=20"],
         "pebble.image_size must be >= 47 for the cnn reward network, got 20"),
        (["train", "probe-point", "train.num_envs=3"], "multiple of train.num_envs"),
        (["train", "no-such-task"], "unknown task 'no-such-task'"),
        (["train", "probe-point", "--config", "nope"], "no preset 'nope'"),
        (["train", "probe-point", "--config", "/no/such.toml"], "no config file /no/such.toml"),
        (["train", "probe-point", "sac"], "expected KEY=VALUE"),
        (["train", "cartpole", "--reward", "gt", "task=nonexistent"],
         "'task' is not an override: set it with the TASK argument"),
        (["train", "cartpole", "task=drawer-open"], "'task' is not an override"),
        (["train", "probe-point", "reward=learned"], "'reward' is not an override: set it with --reward"),
        (["train", "probe-point", "preset=cartpole"],
         "'preset' is not an override: set it with --config PRESET"),
        (["eval", "/nonexistent/run"], "holds no run"),
        (["train", "probe-point", "env.colour=red"],
         "env.colour: probe-point takes no such argument (it takes: terminate_at_wall, horizon)"),
        (["train", "drawer-open", "env.randomize=true"], "set random_initial_states instead"),
        (["train", "probe-point", "env=3"], "'env' is a table of arguments, not a value"),
        (["train", "cloth-fold", "env.partner_refresh=0"],
         "env: cloth-fold: partner_refresh must be an integer >= 1"),
    ],
)
def test_bad_input_is_one_line_exit_2(argv, message, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err


def test_a_resume_refuses_task_reward_and_preset_overrides(run_dir, capsys):
    for word in ("task=probe-point", "reward=gt", "preset=cartpole"):
        assert cli.main(["train", "--resume", str(run_dir), word]) == 2
        err = capsys.readouterr().err.strip()
        assert f"'{word.split('=')[0]}' is not an override" in err and len(err.splitlines()) == 1
    assert cfg.load(run_dir / "config.json").reward == "sparse"


def test_a_resume_keeps_its_own_config_when_the_task_is_restated(tmp_path, capsys, tiny_cli):
    """The run's command with --resume added goes on with the run's steps, eval.* and
    log.* (not the preset's); a different TASK, --reward or --config is refused, and
    so is a --steps short of the newest checkpoint."""
    out = tmp_path / "run"
    argv = ["train", "probe-point-wall", "--reward", "sparse", "--out", str(out), *tiny_cli,
            "eval.every=80", "log.checkpoint_every=80"]
    assert cli.main([*argv, "--steps", "80"]) == 0
    restated = ["train", "probe-point-wall", "--reward", "sparse", "--resume", str(out)]
    assert cli.main([*restated, "--steps", "120"]) == 0
    config = cfg.load(out / "config.json")
    assert (config.steps, config.eval.every, config.log.checkpoint_every) == (120, 80, 80)
    capsys.readouterr()
    for changed, message in [(["train", "probe-point", "--resume", str(out)],
                              "TASK 'probe-point' is not the run's ('probe-point-wall')"),
                             (["train", "--reward", "gt", "--resume", str(out)],
                              "--reward 'gt' is not the run's ('sparse')"),
                             (["train", "--config", "metaworld", "--resume", str(out)],
                              "--config 'metaworld' is not the run's"),
                             (["train", "--resume", str(out), "--steps", "40"],
                              "is at step 120, past --steps 40; pass --steps 120 or more")]:
        assert cli.main(changed) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err
    assert cfg.load(out / "config.json").steps == 120


def test_run_files_are_replaced_whole(tmp_path, monkeypatch):
    """config.json (rewritten on every resume) and metrics.jsonl (cut back to the
    checkpoint on resume) go through a temporary file and os.replace: a crash while
    writing leaves the old file, and no temporary file behind."""
    import os

    from rlvlmf_jax.run import logger

    config, metrics = tmp_path / "config.json", tmp_path / "metrics.jsonl"
    cfg.save(cfg.RunConfig(), config)
    metrics.write_text('{"step": 40}\n{"step": 80}\n{"step": 120, "tor')
    before = {p: p.read_text() for p in (config, metrics)}

    def crash(src, dst):
        raise OSError("disk full")

    with monkeypatch.context() as m:
        m.setattr(os, "replace", crash)
        with pytest.raises(OSError, match="disk full"):
            cfg.save(cfg.RunConfig(steps=2_000_000), config)
        with pytest.raises(OSError, match="disk full"):
            logger.truncate(metrics, 80)
    assert {p: p.read_text() for p in (config, metrics)} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json", "metrics.jsonl"]
    logger.truncate(metrics, 40)
    assert metrics.read_text() == '{"step": 40}\n'
    cfg.save(cfg.RunConfig(steps=2_000_000), config)
    assert cfg.load(config).steps == 2_000_000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json", "metrics.jsonl"]


def test_a_preset_that_is_not_toml_is_named_in_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("steps = [\n")
    assert cli.main(["train", "probe-point", "--config", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert f"{bad}: not valid TOML" in err and err.count(str(bad)) == 1, err


def test_presets_resolve():
    c = cfg.resolve("cartpole")  # picks configs/cartpole.toml by the task's name
    assert c.preset == "cartpole" and c.sac.actor_hidden == (1024, 1024)
    assert c.sac.batch_size == 1024 and c.sac.actor_lr == 5e-4
    m = cfg.resolve("probe-point", preset="metaworld")
    assert m.sac.critic_hidden == (256, 256, 256) and m.sac.batch_size == 512
    assert cfg.resolve("probe-point").sac == cfg.SACConfig()  # defaults, no preset
    for section in (cfg.RunConfig, cfg.SACConfig, cfg.TrainConfig, cfg.EvalConfig,
                    cfg.LogConfig):
        docs = cfg.field_docs(section)
        assert all(docs.get(f) for f in section.__dataclass_fields__), section


def test_bad_preset_names_its_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[sac]\nbatch_sise = 3\n")
    with pytest.raises(cfg.ConfigError, match="bad.toml: unknown config key 'sac.batch_sise'"):
        cfg.resolve("probe-point", preset=str(bad))


@pytest.mark.parametrize("task, epochs, lr, span, start", [
    ("drawer-open", 10, 3e-4, 0.16, 0.0), ("soccer", 5, 1e-4, 0.3, -0.3),
    ("sweep-into", 10, 3e-4, 0.24, -0.24),
])
def test_metaworld_tasks_get_the_papers_schedule(task, epochs, lr, span, start):
    """REFERENCE.md: M / K / N = 40 / 4000 / 20000, 9000 unsupervised steps; the SAC
    values of configs/metaworld.toml, which each task's preset names as its base."""
    c = cfg.resolve(task, "learned")
    assert c.preset == task  # the file named, not its base
    p = c.pebble
    assert (p.queries_per_session, p.session_every, p.budget, p.unsup_steps) \
        == (40, 4000, 20000, 9000)
    assert (p.reward_epochs, p.reward_lr, c.oracle.progress_range) == (epochs, lr, span)
    assert c.oracle.progress_start == start  # VLM-Score's simulated scores start at 0
    base = cfg.resolve(task, "gt", "metaworld")
    changed = cfg.diff(base, cfg.resolve(task, "gt"))
    assert [k for k in changed if not k.startswith(("pebble.", "oracle."))] \
        == ["preset", "train.chunk_steps"]
    assert (c.train.chunk_steps, base.train.chunk_steps) == (2000, 10_000)
    assert c.steps == 1_000_000 and c.sac.critic_hidden == (256, 256, 256)
    for reward in ("gt", "sparse"):
        assert cfg.resolve(task, reward).pebble == p  # stored, unused


def test_preset_base_errors_are_one_line(tmp_path):
    (tmp_path / "a.toml").write_text('base = "b"\n[sac]\nbatch_size = 7\n')
    (tmp_path / "b.toml").write_text('base = "a"\n')
    with pytest.raises(cfg.ConfigError, match=r"preset base cycle: a -> b -> a$"):
        cfg.resolve("probe-point", preset=str(tmp_path / "a.toml"))
    (tmp_path / "self.toml").write_text('base = "self"\n')
    with pytest.raises(cfg.ConfigError, match="cycle: self -> self"):
        cfg.resolve("probe-point", preset=str(tmp_path / "self.toml"))
    (tmp_path / "c.toml").write_text('base = "no-such-preset"\n')
    with pytest.raises(cfg.ConfigError, match=r"c.toml: base: no preset 'no-such-preset'") as err:
        cfg.resolve("probe-point", preset=str(tmp_path / "c.toml"))
    assert "\n" not in str(err.value)
    (tmp_path / "d.toml").write_text("base = 3\n")
    with pytest.raises(cfg.ConfigError, match="d.toml: base expects a preset name"):
        cfg.resolve("probe-point", preset=str(tmp_path / "d.toml"))
    # a bad key in a base names the base's file; `base` inside a table is a config key
    (tmp_path / "e.toml").write_text('base = "f"\n')
    (tmp_path / "f.toml").write_text("[sac]\nbatch_sise = 3\n")
    with pytest.raises(cfg.ConfigError, match=r"f.toml: unknown config key 'sac.batch_sise'"):
        cfg.resolve("probe-point", preset=str(tmp_path / "e.toml"))
    (tmp_path / "g.toml").write_text('[sac]\nbase = "metaworld"\n')
    with pytest.raises(cfg.ConfigError, match="unknown config key 'sac.base'"):
        cfg.resolve("probe-point", preset=str(tmp_path / "g.toml"))


def test_preset_base_layers_apply_in_order(tmp_path):
    (tmp_path / "top.toml").write_text('base = "mid"\n[sac]\nbatch_size = 7\n')
    (tmp_path / "mid.toml").write_text('base = "metaworld"\nsteps = 20_000\n'
                                       '[sac]\nbatch_size = 5\nactor_lr = 1e-3\n')
    c = cfg.resolve("probe-point", preset=str(tmp_path / "top.toml"))
    assert (c.preset, c.steps, c.sac.batch_size, c.sac.actor_lr) == ("top", 20_000, 7, 1e-3)
    assert c.train.num_envs == 16  # from configs/metaworld.toml, two levels down
    assert "base" not in {f.name for f in cfg.dataclasses.fields(cfg.RunConfig)}


def _damage(checkpoint):
    """Truncates every data file of a checkpoint's ``state`` item, as a full disk would."""
    files = [f for f in (checkpoint / "state").rglob("*") if f.is_file() and f.parent.name == "d"]
    assert files
    for f in files:
        f.write_bytes(f.read_bytes()[:10])


def test_resume_skips_a_damaged_checkpoint_for_the_one_before(tmp_path, capsys, tiny_cli):
    out = tmp_path / "run"
    argv = ["train", "probe-point-wall", "--reward", "sparse", "--seeds", "2", "--out",
            str(out), *tiny_cli, "log.checkpoint_every=40"]
    assert cli.main([*argv, "--steps", "120"]) == 0
    _damage(out / "checkpoints" / "120")
    capsys.readouterr()
    assert cli.main(["train", "--resume", str(out), "--steps", "160"]) == 0
    err = capsys.readouterr().err
    assert "checkpoint" in err and "120 cannot be read" in err and "trying checkpoint 80" in err
    assert (out / "checkpoints" / "damaged-120").is_dir()  # kept aside, not deleted
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["120", "160",
                                                                       "damaged-120"]
    records = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if "train/episodes" in r] == [40, 80, 120, 160]


def test_no_readable_checkpoint_is_one_line(tmp_path, capsys, tiny_cli):
    out = tmp_path / "run"
    assert cli.main(["train", "probe-point-wall", "--reward", "sparse", "--steps", "40",
                     "--out", str(out), *tiny_cli]) == 0
    _damage(out / "checkpoints" / "40")
    capsys.readouterr()
    for argv in (["train", "--resume", str(out), "--steps", "80"], ["eval", str(out), "--no-gif"]):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[0].startswith(f"rlvlmf {argv[0]}: error: no checkpoint in ") \
            and "can be read" in err[0], err


def test_a_new_run_needs_a_new_or_empty_directory(tmp_path, capsys, tiny_cli):
    """Never a run scattered among other files, written over a file, or a raw OSError."""
    taken = tmp_path / "project"
    taken.mkdir()
    (taken / "notes.txt").write_text("mine")
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    cases = [(taken, "is not empty and holds no run"),
             (a_file, "is a file, not a run directory"),
             (a_file / "run", "cannot make the run directory")]
    for out, message in cases:
        argv = ["train", "probe-point", "--reward", "sparse", "--steps", "40",
                "--out", str(out), *tiny_cli]
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err
    assert [p.name for p in taken.iterdir()] == ["notes.txt"]
    assert a_file.read_text() == "x"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli.main(["train", "probe-point", "--reward", "sparse", "--steps", "40",
                     "--out", str(empty), *tiny_cli]) == 0
    assert (empty / "summary.json").is_file()


@pytest.mark.parametrize("text, message", [
    ("{not json", "is not a readable run config"),
    ("[1, 2]", "is not a run config (not a JSON object)"),
    ('{"sac": {"batch_size": -4}}', "sac.batch_size must be >= 1"),
    ('{"sacc": 1}', "unknown config key 'sacc'"),
])
@pytest.mark.parametrize("command", ["eval", "resume"])
def test_a_damaged_run_config_is_one_line_naming_it(tmp_path, capsys, command, text, message):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(text)
    argv = ["eval", str(run)] if command == "eval" else ["train", "--resume", str(run)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and str(run / "config.json") in err and len(err.splitlines()) == 1, err


@pytest.mark.parametrize("flags, message", [
    (["--episodes", "0"], "--episodes must be >= 1, got 0"),
    (["--gif-episodes", "0"], "--gif-episodes must be >= 1, got 0"),
    (["--size", "0"], "--size must be between 1 and 2048, got 0"),
    (["--seed-index", "2"], "--seed-index must be in [0, 2)"),
    (["--seed-index", "-1"], "--seed-index must be in [0, 2)"),
])
def test_bad_eval_flags_are_one_line_before_any_work(run_dir, capsys, flags, message):
    def files():
        return {p: p.stat().st_mtime_ns for p in run_dir.rglob("*") if p.is_file()}

    before = files()
    assert cli.main(["eval", str(run_dir), *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
    assert files() == before  # nothing written or rewritten


def test_task_arguments_reach_the_task_and_stay_with_the_run(tmp_path, capsys, tiny_cli):
    """``env.NAME=value`` goes to the task's constructor, read as a TOML value; the run's
    config keeps it, and a resume may not change it (it changes the physics)."""
    from rlvlmf_jax.run import loop

    out = tmp_path / "run"
    assert cli.main(["train", "probe-point", "env.horizon=10", "--steps", "80",
                     "--out", str(out), *tiny_cli]) == 0
    saved = cfg.load(out / "config.json")
    assert saved.env == {"horizon": 10}
    assert loop.make_trainer(saved).task.horizon == 10
    assert loop.make_trainer(cfg.resolve("probe-point")).task.horizon == 20  # not cached over
    capsys.readouterr()
    assert cli.main(["train", "--resume", str(out), "env.horizon=20"]) == 2
    err = capsys.readouterr().err.strip()
    assert "differs from" in err and "env" in err and len(err.splitlines()) == 1, err
