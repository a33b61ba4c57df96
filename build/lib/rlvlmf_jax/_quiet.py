"""Keeps mujoco-mjx's import-time chatter off stdout, without importing mujoco.

mujoco-mjx prints "Failed to import warp" to stdout whenever its optional Warp backend
is absent (always, on CPU machines), and brax imports it too. Our commands print their
results on stdout, so a meta-path hook runs that one module's import with stdout
captured. Installing the hook costs nothing; mujoco is imported only when used.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.machinery
import io
import sys

_NOISY = {"mujoco.mjx.warp"}


class _QuietLoader(importlib.abc.Loader):
    def __init__(self, loader: importlib.abc.Loader):
        self._loader = loader

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module):
        with contextlib.redirect_stdout(io.StringIO()):
            self._loader.exec_module(module)


class _QuietFinder(importlib.abc.MetaPathFinder):
    def find_spec(self, fullname, path, target=None):
        if fullname not in _NOISY:
            return None
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is not None and spec.loader is not None:
            spec.loader = _QuietLoader(spec.loader)
        return spec


def install() -> None:
    if not any(isinstance(f, _QuietFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _QuietFinder())
