"""The rules of a run over several processes, checked in one (the runs themselves,
over two processes, are in tests/test_sweep_sharding.py): what needs --out, which
teachers can label on every host, what a sweep skips, and the helpers alone."""

import dataclasses
import json
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlvlmf_jax import multihost
from rlvlmf_jax.cli import main
from rlvlmf_jax.run import config as cfg
from rlvlmf_jax.run import sharding, sweep
from rlvlmf_jax.run.learned import check_processes
from rlvlmf_jax.run.teacher import TeacherConfig


@pytest.fixture
def two_processes(monkeypatch):
    """What the code sees as process 0 of 2 (nothing is started)."""
    monkeypatch.setattr(jax, "process_count", lambda: 2)


def test_distributed_train_needs_a_run_directory(capsys, monkeypatch):
    monkeypatch.setenv("RLVLMF_DISTRIBUTED", "1")  # checked before any initialize
    assert main(["train", "cartpole"]) == 2
    err = capsys.readouterr().err
    assert "--distributed: pass --out RUN_DIR" in err and err.count("\n") == 1, err


def test_cluster_from_the_environment(monkeypatch):
    monkeypatch.setenv("JAX_NUM_PROCESSES", "4")
    monkeypatch.setenv("JAX_PROCESS_ID", "3")
    assert sharding._cluster_from_env() == {"num_processes": 4, "process_id": 3}
    monkeypatch.setenv("JAX_PROCESS_ID", "first")
    with pytest.raises(sharding.UsageError, match="JAX_PROCESS_ID must be an integer"):
        sharding._cluster_from_env()
    assert not sharding.distributed_requested(False)


def test_only_synchronous_scripted_teachers_label_on_every_host(two_processes):
    check_processes(TeacherConfig(kind="gt", synchronous=True))
    check_processes(TeacherConfig(kind="simulated-vlm", synchronous=True))
    for kind, synchronous in (("simulated-vlm", False), ("mock-vlm", True), ("vlm", True)):
        with pytest.raises(cfg.ConfigError, match="a run over 2 processes") as err:
            check_processes(TeacherConfig(kind=kind, synchronous=synchronous))
        assert f"oracle.kind={kind}" in str(err.value)


def test_seeds_must_divide_over_every_process(two_processes):
    with pytest.raises(sharding.UsageError, match="do not divide over the 4 devices of 2"):
        sharding.seed_devices(3, devices=["d0", "d1", "d2", "d3"])


def test_a_sweep_over_several_processes_skips_what_they_cannot_label(tmp_path, two_processes):
    path = tmp_path / "sweep.toml"
    path.write_text(textwrap.dedent("""\
        tasks = ["cartpole"]
        methods = ["rlvlmf-simulated", "rlvlmf-mock", "gt-dense"]
        seeds = 2
        """))
    grid = sweep.load(path)  # the teachers answer asynchronously by default
    simulated, mock, dense = (spec.config for spec in grid.runs)
    assert sweep._cannot_run_here(dense) == ""
    assert sweep._cannot_run_here(cfg.apply(simulated, {"oracle.synchronous": True})) == ""
    assert "oracle.kind=mock-vlm" in sweep._cannot_run_here(mock)
    learned_only = dataclasses.replace(grid, runs=grid.runs[:2])
    records = sweep.run(learned_only, tmp_path / "out", log=lambda _: None)  # trains nothing
    assert [r["status"] for r in records] == ["skipped", "skipped"]
    assert all(r["note"].startswith("skipped: a run over 2 processes") for r in records)
    saved = json.loads((tmp_path / "out" / "sweep.json").read_text())
    assert [r["status"] for r in saved["runs"]] == ["skipped", "skipped"]


def test_helpers_alone_are_what_they_replace():
    tree = {"a": jnp.arange(3.0), "b": (jnp.ones((2, 2), jnp.int32), 1.5)}
    host = multihost.to_host(tree)
    assert isinstance(host["a"], np.ndarray)
    np.testing.assert_array_equal(host["b"][0], np.ones((2, 2)))
    assert multihost.spread_gathered(tree) is tree  # the labelling thread copies later
    assert multihost.is_primary()
    multihost.barrier("alone")  # returns at once



def test_seeds_that_do_not_divide_stop_before_the_run_directory(tmp_path, two_processes,
                                                                 monkeypatch):
    from rlvlmf_jax.run.loop import train

    original = sharding.seed_devices  # as if each of the 2 processes had 1 device
    monkeypatch.setattr(sharding, "seed_devices",
                        lambda seeds, devices=None, log=None: original(seeds, ["d0", "d1"], log))
    config = cfg.resolve("cartpole", "gt", None, {"seeds": 3, "steps": 1000})
    with pytest.raises(sharding.UsageError, match="3 seeds do not divide over the 2 devices"):
        train(config, tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_only_process_0_says_its_notes(capsys, monkeypatch):
    from rlvlmf_jax.errors import note

    note("from the only process")
    monkeypatch.setattr(jax.distributed, "is_initialized", lambda: True)
    monkeypatch.setattr(jax, "process_index", lambda: 1)
    note("from process 1")
    monkeypatch.setattr(jax, "process_index", lambda: 0)
    note("from process 0")
    assert capsys.readouterr().err == "from the only process\nfrom process 0\n"
