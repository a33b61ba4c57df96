"""The CPU-pool deadlock guard: added once, and a user's own setting wins."""

import os

from rlvlmf_jax import _xla_flags


def test_flag_is_added_to_existing_flags(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
    _xla_flags.install()
    _xla_flags.install()
    assert _xla_flags.CPU_EIGEN_FLAG in os.environ["XLA_FLAGS"]
    assert os.environ["XLA_FLAGS"].split() == [
        "--xla_force_host_platform_device_count=4", _xla_flags.CPU_EIGEN_FLAG]


def test_users_setting_is_kept(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=true")
    _xla_flags.install()
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_multi_thread_eigen=true"


def test_unset_flags(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    _xla_flags.install()
    assert os.environ["XLA_FLAGS"] == _xla_flags.CPU_EIGEN_FLAG
