"""The package's own import surface: a source tree on PYTHONPATH without the install
says what is missing (envs/ and configs/ install as rlvlmf_jax.envs / .configs)."""

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import rlvlmf_jax


def test_unknown_attributes_stay_attribute_errors():
    assert not hasattr(rlvlmf_jax, "no_such_part")
    assert rlvlmf_jax.envs.__name__ == "rlvlmf_jax.envs"  # installed: imported on demand


def test_source_tree_without_install_names_the_missing_package(tmp_path):
    package = Path(importlib.util.find_spec("rlvlmf_jax").submodule_search_locations[0])
    shutil.copytree(package, tmp_path / "rlvlmf_jax",
                    ignore=shutil.ignore_patterns("envs", "configs", "__pycache__"))
    # -I -S: no site-packages, so nothing installed can supply rlvlmf_jax.envs
    code = "import sys; sys.path.insert(0, '.'); from rlvlmf_jax import envs"
    proc = subprocess.run([sys.executable, "-I", "-S", "-c", code], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("ImportError: rlvlmf_jax.envs is not installed"), proc.stderr
    assert "pip install -e ." in last
