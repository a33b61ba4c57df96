"""What the throughput benchmarks share: the device's name and a timed call.

Imported by the scripts in this folder (``python benchmarks/X.py`` puts it on the path).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def device_name() -> str:
    """``platform:kind (N device(s), jax V)``, the line every result file is labelled with."""
    import jax  # here, so that launchers such as metaworld_sac_gt.py never start jax

    d = jax.devices()[0]
    kind = getattr(d, "device_kind", d.platform)
    return f"{d.platform}:{kind} ({jax.device_count()} device(s), jax {jax.__version__})"


def output_file(text: str) -> Path:
    """The ``type`` of every ``--out``: its folder is made when the arguments are read, so
    a long run never ends on a missing folder and loses what it measured."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a folder; give a file name")
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def timed(fn, repeats: int) -> tuple[float, float]:
    """(first call seconds, best steady call seconds); ``fn`` must block until ready.

    The first call holds the compile; the best of ``repeats`` later calls is the figure
    least disturbed by whatever else the machine is doing."""
    start = time.perf_counter()
    fn()
    first = time.perf_counter() - start
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return first, best


def fill_defaults(args, full: dict, quick: dict) -> None:
    """Set each argument the user left at ``None`` to its ``--quick`` or full-size default.

    A benchmark's arguments default to ``None`` so that ``--quick`` changes only what
    was not given: ``--quick --steps 9000`` runs 9000 steps at smoke size."""
    for name, value in (quick if args.quick else full).items():
        if getattr(args, name) is None:
            setattr(args, name, value)
