"""End to end: the README example learns a reward that ranks held-out frames by progress."""

import pathlib
import re

import pytest

DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "reward.md"


def _example_code() -> str:
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    assert blocks, f"no python block in {DOC}"
    return blocks[0]


@pytest.mark.slow
def test_readme_example_runs_and_learns_progress(capsys):
    """The documented example (own image pairs, no environment) trains the authors' CNN
    ensemble on 256 progress-bar pairs; held-out pair accuracy >= 0.9, Spearman >= 0.8."""
    namespace: dict = {}
    exec(compile(_example_code(), str(DOC), "exec"), namespace)  # noqa: S102
    metrics = namespace["metrics"]
    assert metrics["reward/heldout_pair_acc"] >= 0.9, metrics
    assert metrics["reward/spearman"] >= 0.8, metrics
    assert namespace["r"].shape == (200,)
    assert int(namespace["fit_metrics"]["reward/n_labels"]) == 256
    assert "reward/spearman" in capsys.readouterr().out
