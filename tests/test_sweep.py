"""``rlvlmf sweep``: the grid, its one-line errors, the VLM-Score path and every output of
a tiny sweep (its table equal to the runs' own summaries). Sharded seeds are
tests/test_sweep_sharding.py."""

import csv
import json
import textwrap
from pathlib import Path

import numpy as np
import pytest

from rlvlmf_jax.cli import main
from rlvlmf_jax.run import config as cfg
from rlvlmf_jax.run import sweep

REPO = Path(__file__).resolve().parents[1]
SWEEPS = REPO / "configs" / "sweeps"


def _write(tmp_path, text: str) -> Path:
    path = tmp_path / "sweep.toml"
    path.write_text(textwrap.dedent(text))
    return path


@pytest.mark.parametrize("body, message", [
    ('tasks = ["cartpole"]\nmethods = ["rlvlmf-magic"]\n', "unknown method 'rlvlmf-magic'"),
    ('tasks = ["cartpol"]\nmethods = ["gt-dense"]\n', "unknown task 'cartpol'"),
    ('tasks = ["cartpole"]\nmethods = ["gt-dense"]\nbudget = 3\n', "unknown sweep key 'budget'"),
    ('tasks = ["cartpole"]\nmethods = ["gt-dense"]\n[overrides]\n"sac.nope" = 1\n',
     "unknown config key 'sac.nope'"),
    ('tasks = ["cartpole"]\nmethods = ["gt-dense"]\n[task_overrides.soccer]\nsteps = 1\n',
     "names 'soccer', which the sweep does not run"),
    ('tasks = ["cartpole"]\nmethods = ["gt-dense"]\n[cost]\nusd = 1\n', "unknown [cost] key"),
    ('tasks = ["cartpole"]\nmethods = ["gt-dense"]\nseeds = "five"\n',
     "seeds must be a whole number, got 'five'"),
    ('tasks = ["cartpole"]\nmethods = ["gt-dense"]\nseed = 1.5\n',
     "seed must be a whole number, got 1.5"),
])
def test_bad_sweep_files_are_one_line_errors(tmp_path, capsys, body, message):
    assert main(["sweep", str(_write(tmp_path, body)), "--list"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err


def test_a_run_that_cannot_start_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    """The errors `rlvlmf train` prints as one line (here a VLM backend without its
    key, found before any run directory is made) are one line from a sweep too."""
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    body = 'tasks = ["cartpole"]\nmethods = ["rlvlmf-vlm"]\nseeds = 1\n[vlm]\nbackend = "openai"\n'
    assert main(["sweep", str(_write(tmp_path, body)), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "OPENAI_API_KEY" in err[-1] and err[-1].startswith("rlvlmf sweep: error:"), err
    assert not (tmp_path / "out" / "runs" / "cartpole" / "rlvlmf-vlm").exists()


def test_the_paper_sweep_resolves_every_method():
    grid = sweep.load(SWEEPS / "cartpole_drawer.toml")
    assert grid.seeds == 5 and grid.tasks == ("cartpole", "drawer-open")
    runs = {r.name: r for r in grid.runs}
    assert len(runs) == 16
    assert runs["cartpole/rlvlmf-vlm"].config is None  # no [vlm] backend: skipped, noted
    assert "no [vlm] backend" in runs["cartpole/rlvlmf-vlm"].note
    c = {name: r.config for name, r in runs.items() if r.config is not None}
    assert c["cartpole/rlvlmf-simulated"].oracle.kind == "simulated-vlm"
    assert c["cartpole/rlvlmf-mock"].oracle.kind == "mock-vlm"
    assert c["cartpole/gt-preference"].oracle.kind == "gt"
    assert c["cartpole/vlm-score"].pebble.feedback == "score"
    assert (c["cartpole/single-stage"].oracle.prompt, c["cartpole/single-stage"].oracle.kind) \
        == ("single_stage", "mock-vlm")
    assert (c["cartpole/gt-dense"].reward, c["cartpole/gt-sparse"].reward) == ("gt", "sparse")
    # the paper's schedules: CartPole 50 / 5000 / 10000 over 500k, drawer 40 / 4000 / 20000
    pole, drawer = c["cartpole/rlvlmf-simulated"], c["drawer-open/rlvlmf-simulated"]
    assert (pole.steps, pole.pebble.queries_per_session, pole.pebble.session_every,
            pole.pebble.budget, pole.sac.batch_size) == (500_000, 50, 5000, 10000, 1024)
    assert (drawer.steps, drawer.pebble.queries_per_session, drawer.pebble.session_every,
            drawer.pebble.budget, drawer.pebble.unsup_steps) == (1_000_000, 40, 4000, 20000, 9000)
    assert all(x.seeds == 5 for x in c.values())
    assert (drawer.eval.initial_states, pole.eval.initial_states) == ("training", "random")
    assert grid.metrics == {"cartpole": "eval/return", "drawer-open": "eval/success_rate"}


def test_the_stored_cpu_sweep_is_what_its_sweep_file_makes():
    """results/cartpole_cpu/ holds the runs of configs/sweeps/cartpole_cpu.toml: rerun
    over that folder, the sweep reuses each of them rather than refusing one whose
    settings have changed since (the check a rerun makes before reusing a run)."""
    grid = sweep.load(SWEEPS / "cartpole_cpu.toml")
    stored = REPO / "results" / "cartpole_cpu" / "runs"
    for spec in grid.runs:
        sweep._same_config(stored / spec.task / spec.method, spec.config)  # raises if not


def test_a_gt_run_is_reused_whatever_its_unused_teacher_settings(tmp_path):
    """A GT-reward run has no teacher: its stored pebble/oracle sections do not decide
    reuse; for a learned run they do."""
    gt = cfg.resolve("cartpole", "gt", "cartpole_cpu", {})
    cfg.save(cfg.apply(gt, {"pebble.queries_per_session": 7, "oracle.kind": "gt"}),
             tmp_path / "config.json")
    sweep._same_config(tmp_path, gt)
    learned = cfg.resolve("cartpole", "learned", "cartpole_cpu", {})
    cfg.save(cfg.apply(learned, {"pebble.queries_per_session": 7}), tmp_path / "config.json")
    with pytest.raises(cfg.ConfigError, match="pebble.queries_per_session"):
        sweep._same_config(tmp_path, learned)


def test_a_vlm_backend_enables_the_vlm_methods(tmp_path):
    path = _write(tmp_path, """\
        tasks = ["cartpole"]
        methods = ["rlvlmf-vlm", "single-stage", "gt-dense"]
        seeds = 3
        [vlm]
        backend = "gemini"
        model = "gemini-1.5-pro"
        [method_overrides.single-stage]
        "oracle.in_flight" = 4
        """)
    grid = sweep.load(path, extra={"steps": "2000"})
    vlm, single, dense = (r.config for r in grid.runs)
    assert (vlm.oracle.kind, vlm.oracle.backend, vlm.oracle.model) == ("vlm", "gemini",
                                                                       "gemini-1.5-pro")
    assert (single.oracle.kind, single.oracle.prompt, single.oracle.in_flight) == \
        ("vlm", "single_stage", 4)
    assert dense.steps == 2000 and dense.seeds == 3


def test_simulated_score_teacher():
    from rlvlmf_jax.oracle.teachers import SimulatedScore

    images = np.zeros((1000, 4, 4, 3), np.uint8)
    progress = np.linspace(0.0, 0.2, 1000)
    perfect = SimulatedScore(progress_range=0.2, noise=0.0, unsure=0.0).score(images, progress)
    np.testing.assert_allclose(perfect.scores, progress / 0.2, atol=1e-6)
    noisy = SimulatedScore(progress_range=0.2, noise=0.2, unsure=0.1, seed=1).score(images,
                                                                                  progress)
    missing = np.isnan(noisy.scores)
    assert 0.05 < missing.mean() < 0.15
    ok = noisy.scores[~missing]
    assert ok.min() >= 0 and ok.max() <= 1
    assert np.corrcoef(ok, progress[~missing])[0, 1] > 0.8
    # progress that is minus a distance (soccer: -0.3 at the start, 0 when solved)
    distance = SimulatedScore(progress_range=0.3, noise=0.0, unsure=0.0, progress_start=-0.3)
    np.testing.assert_allclose(distance.score(images[:3], np.array([-0.3, -0.15, 0.0])).scores,
                               [0.0, 0.5, 1.0], atol=1e-6)
    with pytest.raises(ValueError, match="progress_start"):
        SimulatedScore(progress_start=float("nan"))


def test_scores_imply_preferences():
    from rlvlmf_jax.pebble.scores import as_preferences

    s = np.array([[0.1, 0.9], [0.8, 0.2], [0.5, 0.5], [-1.0, 0.3]], np.float32)
    np.testing.assert_array_equal(as_preferences(s), [1.0, 0.0, 0.5, -1.0])


@pytest.mark.slow
def test_vlm_score_run_regresses_perfect_scores(tmp_path, tiny_overrides):
    """pebble.feedback=score with the noise-free score teacher (oracle.kind=gt): both
    images of every query are scored, the labels they imply are all correct, and the
    reward it learns ranks stored frames like GT progress."""
    from rlvlmf_jax.run.loop import train

    overrides = dict(tiny_overrides, **{"oracle.kind": "gt", "pebble.feedback": "score",
                              "pebble.reward_epochs": 20, "steps": 600, "seeds": 2})
    config = cfg.resolve("cartpole", "learned", None, overrides)
    train(config, tmp_path / "run")
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    stored = np.load(tmp_path / "run" / "labels.npz")
    assert stored["scores"].shape == (2 * 16, 2)  # 2 seeds x 2 sessions x 8 pairs
    assert np.all(stored["scores"] >= 0)
    assert summary["analysis/label_accuracy"] == 1.0
    assert summary["analysis/spearman_replay"] > 0.3, summary


@pytest.mark.slow
def test_tiny_sweep_writes_every_output_and_the_table_matches_the_runs(tmp_path, capsys,
                                                                      plumbing_child):
    """The sweep from the command line in a child process compiled for speed (plumbing,
    not learning: conftest.PLUMBING_XLA_FLAGS); the rerun in this process."""
    out = tmp_path / "sweep"
    plumbing_child(["-m", "rlvlmf_jax.cli", "sweep", str(SWEEPS / "tiny_cpu.toml"),
                    "--out", str(out)], cwd=tmp_path, xla_cache=True)
    for name in ("index.md", "results.md", "results.csv", "curves.csv", "sweep.json",
                 "learning_curves.png", "label_accuracy_cartpole.png",
                 "label_accuracy_drawer-open.png", "reward_alignment_drawer-open.png"):
        assert (out / name).is_file(), name
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert [(r["task"], r["method"]) for r in rows] == [
        ("cartpole", "gt-dense"), ("cartpole", "rlvlmf-simulated"),
        ("drawer-open", "gt-dense"), ("drawer-open", "rlvlmf-simulated")]
    curves = list(csv.DictReader(open(out / "curves.csv")))
    index = (out / "index.md").read_text()
    for row in rows:
        run = out / "runs" / row["task"] / row["method"]
        summary = json.loads((run / "summary.json").read_text())
        metric = "eval/success_rate" if row["task"] == "drawer-open" else "eval/return"
        assert row["metric"] == metric and row["seeds"] == "2"
        assert float(row["mean"]) == pytest.approx(summary[metric]["mean"], rel=1e-12)
        assert float(row["stderr"]) == pytest.approx(summary[metric]["stderr"], rel=1e-12,
                                                     abs=1e-12)
        assert json.loads(row["per_seed"]) == summary[metric]["per_seed"]
        assert float(row["wall_s"]) == pytest.approx(summary["wall_s"])
        learned = row["method"] == "rlvlmf-simulated"
        assert int(row["labels"]) == (2 * 16 if learned else 0)  # 2 seeds x the budget
        assert int(row["vlm_calls"]) == (2 * 2 * 16 if learned else 0)  # two-stage
        assert row["device"] == "1 x cpu"  # where the seeds ran (summary.json: seeds_on)
        last = [c for c in curves if (c["task"], c["method"]) == (row["task"], row["method"])][-1]
        assert int(last["step"]) == 400 and float(last["mean"]) == pytest.approx(
            summary[metric]["mean"])  # the figure's last point is the table's number
        assert f"{row['task']} / {row['method']}" in index
    # a rerun reuses every finished run and redraws the outputs
    before = (out / "runs/cartpole/gt-dense/metrics.jsonl").read_text()
    assert main(["sweep", str(SWEEPS / "tiny_cpu.toml"), "--out", str(out)]) == 0
    assert "finished earlier, reused" in capsys.readouterr().err
    assert (out / "runs/cartpole/gt-dense/metrics.jsonl").read_text() == before
    assert main(["sweep", str(SWEEPS / "tiny_cpu.toml"), "--out", str(out),
                 "--report-only"]) == 0


def test_the_index_counts_the_seeds_the_runs_have():
    """A --set seeds=... or [overrides] seeds changes the runs, not the file's count."""
    from rlvlmf_jax.run import sweep_report

    runs = [{"status": "done", "seeds": 3}, {"status": "done", "seeds": 3},
            {"status": "skipped"}]
    assert sweep_report._seed_counts({"seeds": 5, "runs": runs}) == "3"
    assert sweep_report._seed_counts({"seeds": 5, "runs": runs + [
        {"status": "done", "seeds": 2}]}) == "2 or 3"
    assert sweep_report._seed_counts({"seeds": 5, "runs": []}) == "5"


def test_a_sweep_stopped_by_an_error_leaves_a_record_to_report_on(tmp_path, monkeypatch):
    """The first cell diverges, the second crashes: sweep.json already names the first
    and the rest as pending, and the report draws them (training is stubbed)."""
    from rlvlmf_jax.errors import TrainingDiverged
    from rlvlmf_jax.run import loop, sweep_report

    path = tmp_path / "sweep.toml"
    path.write_text('tasks = ["cartpole"]\nmethods = ["gt-dense", "gt-sparse"]\nseeds = 2\n')

    def train(config, run_dir, resume=False):
        if config.reward == "gt":
            raise TrainingDiverged("every seed diverged by step 40")
        raise MemoryError("out of memory")
    monkeypatch.setattr(loop, "train", train)
    with pytest.raises(MemoryError):
        sweep.run(sweep.load(path), tmp_path / "out", log=lambda line: None)
    record = json.loads((tmp_path / "out" / "sweep.json").read_text())
    assert [(r["method"], r["status"]) for r in record["runs"]] == [
        ("gt-dense", "diverged"), ("gt-sparse", "pending")]
    sweep_report.write_report(tmp_path / "out")
    table = (tmp_path / "out" / "results.md").read_text()
    assert "| cartpole | gt-dense | diverged |" in table
    assert "| cartpole | gt-sparse | unfinished |" in table
