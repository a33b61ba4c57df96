"""Bad input found by probing the CLI: each is a one-line error (exit 2) before any run
directory or compile, where it used to train on in silence or end in a traceback."""

import json

import pytest

from rlvlmf_jax import cli
from rlvlmf_jax.run import config as cfg


def _refused(capsys, argv: list[str], *phrases: str) -> str:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    for phrase in phrases:
        assert phrase in err, err
    return err


def test_labeller_flags_need_a_learned_reward(capsys, tmp_path):
    out = tmp_path / "run"
    _refused(capsys, ["train", "cartpole", "--oracle", "gt", "--out", str(out)],
             "--oracle", "--reward learned", "reward is gt")
    _refused(capsys, ["train", "cartpole", "--reward", "sparse", "--backend", "openai",
                      "--out", str(out)], "--backend", "reward is sparse")
    assert not out.exists()


def test_a_preset_may_not_set_the_task_or_the_reward(capsys, tmp_path):
    for key, value in (("reward", "learned"), ("task", "drawer-open")):
        preset = tmp_path / f"{key}.toml"
        preset.write_text(f'{key} = "{value}"\n')
        _refused(capsys, ["train", "cartpole", "--config", str(preset)],
                 str(preset), f"{key!r} is not an override")


@pytest.mark.parametrize("override, phrase", [
    ("train.updates_per_step=inf", "finite and > 0"),
    ("train.updates_per_step=1e-30", "fewer than one update per million"),
    ("seed=1e30", "seed must be in [0, 2**32)"),
    ("seed=-1", "seed must be in [0, 2**32)"),
])
def test_numbers_a_run_cannot_use(capsys, override, phrase):
    _refused(capsys, ["train", "cartpole", override], phrase)


@pytest.mark.parametrize("override, phrase", [
    ("pebble.network=bogus", "pebble.network must be cnn or resnet18"),
    ("pebble.oracle_image_size=-5", "pebble.oracle_image_size must be >= 0"),
    ("oracle.mock_rule=bogus", "oracle.mock_rule must be one of"),
])
def test_learned_run_settings_are_checked_up_front(capsys, tmp_path, override, phrase):
    out = tmp_path / "run"
    _refused(capsys, ["train", "cartpole", "--reward", "learned", "--oracle", "mock-vlm",
                      override, "--out", str(out)], phrase)
    assert not out.exists()


def test_files_that_are_not_utf8_are_named(capsys, tmp_path):
    preset = tmp_path / "latin1.toml"
    preset.write_bytes(b"steps = 1000 # caf\xe9\n")
    _refused(capsys, ["train", "cartpole", "--config", str(preset)], str(preset), "TOML")
    sweep = tmp_path / "latin1_sweep.toml"
    sweep.write_bytes(b"tasks = ['cartpole'] # caf\xe9\n")
    _refused(capsys, ["sweep", str(sweep), "--list"], str(sweep))


def test_a_saved_config_with_an_unknown_task_is_refused(capsys, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    saved = cfg.to_dict(cfg.RunConfig())
    saved["task"] = "nosuchtask"
    (run / "config.json").write_text(json.dumps(saved))
    _refused(capsys, ["eval", str(run)], "unknown task 'nosuchtask'")
    _refused(capsys, ["train", "--resume", str(run)], "unknown task 'nosuchtask'")


def test_resume_refuses_an_out_elsewhere(capsys, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    cfg.save(cfg.RunConfig(), run / "config.json")
    _refused(capsys, ["train", "--resume", str(run), "--out", str(tmp_path / "other")],
             "continues", "in place")


@pytest.mark.parametrize("table, phrase", [
    ("[task_overrides]\ncartpole = 5\n", "[task_overrides] cartpole must be a table"),
    ("[method_overrides]\ngt-dense = 5\n", "[method_overrides] gt-dense must be a table"),
    ("[presets]\ncartpole = 5\n", "[presets] cartpole must be a preset name"),
    ("[cost]\nusd_per_call = 'abc'\n", "usd_per_call must be a number"),
])
def test_sweep_tables_of_the_wrong_type(capsys, tmp_path, table, phrase):
    sweep = tmp_path / "sweep.toml"
    sweep.write_text("tasks = ['cartpole']\nmethods = ['gt-dense']\nseeds = 1\n" + table)
    _refused(capsys, ["sweep", str(sweep), "--list"], phrase)


@pytest.mark.parametrize("record", ["{not json", "{}", '{"title": "t", "tasks": [], '
                                    '"runs": 3, "metrics": {}, "usd_per_call": 0}'])
def test_report_only_on_a_damaged_sweep_record(capsys, tmp_path, record):
    sweep = tmp_path / "sweep.toml"
    sweep.write_text("tasks = ['cartpole']\nmethods = ['gt-dense']\nseeds = 1\n")
    out = tmp_path / "out"
    out.mkdir()
    (out / "sweep.json").write_text(record)
    _refused(capsys, ["sweep", str(sweep), "--report-only", "--out", str(out)],
             "sweep.json", "sweep record")


def test_a_nan_target_entropy_is_refused(capsys):
    _refused(capsys, ["train", "cartpole", "sac.target_entropy=nan"], "sac.target_entropy")


def test_a_suppressed_context_is_not_the_reason_given():
    """`raise ... from None` hides its context: the message is the error's own."""
    from rlvlmf_jax.run.checkpoint import _first_line

    try:
        try:
            raise StopIteration(0)
        except StopIteration:
            raise ValueError("Expecting value: line 1 column 1") from None
    except ValueError as err:
        assert _first_line(err) == "Expecting value: line 1 column 1"
    try:
        try:
            raise OSError("tensorstore: file missing")
        except OSError as inner:
            raise RuntimeError("orbax could not read") from inner
    except RuntimeError as err:
        assert _first_line(err) == "tensorstore: file missing"


def test_sweep_overrides_may_follow_the_options(capsys, tmp_path):
    """`rlvlmf sweep F --out D key=value`, as the docs write it, reads the override
    (here one that is refused, so nothing trains)."""
    sweep = tmp_path / "sweep.toml"
    sweep.write_text("tasks = ['cartpole']\nmethods = ['gt-dense']\nseeds = 1\n")
    _refused(capsys, ["sweep", str(sweep), "--out", str(tmp_path / "out"), "--list",
                      "sac.batch_size=0"], "sac.batch_size must be >= 1")


def test_a_sweep_metric_typo_is_refused_before_anything_trains(capsys, tmp_path):
    sweep = tmp_path / "sweep.toml"
    sweep.write_text("tasks = ['cartpole']\nmethods = ['gt-dense']\nseeds = 1\n"
                     "[metrics]\ncartpole = 'eval/nonexistent'\n")
    _refused(capsys, ["sweep", str(sweep), "--list"], "eval/nonexistent",
             "eval/return, eval/success_rate")
