"""``rlvlmf sweep``: reproduce the paper's comparison from one sweep file.

::

    rlvlmf sweep SWEEP.toml [--out DIR] [--seeds N] [--list] [--report-only]
                 [--distributed] [KEY=VALUE ...]

``KEY=VALUE`` overrides apply to every run of the grid (after the sweep file's own).
A rerun with the same ``--out`` reuses finished runs and resumes an interrupted one,
then redraws every figure and table (see :mod:`rlvlmf_jax.run.sweep`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rlvlmf_jax.errors import UsageError
from rlvlmf_jax.run import config as cfg

_EXAMPLES = """\
examples:
  rlvlmf sweep configs/sweeps/cartpole_drawer.toml --out results/cartpole_drawer
  rlvlmf sweep configs/sweeps/tiny_cpu.toml --out /tmp/tiny
  rlvlmf sweep configs/sweeps/cartpole_drawer.toml --list
  rlvlmf sweep configs/sweeps/cartpole_drawer.toml --out results/cartpole_drawer --report-only
"""


def register(subparsers) -> None:
    from rlvlmf_jax.run.train_commands import add_intermixed_parser

    p = add_intermixed_parser(  # KEY=VALUE overrides before or after the options
        subparsers, "sweep",
        help="run tasks x methods x seeds and draw the paper's figures and tables",
        description="Runs every (task, method) of a sweep file, one after another, each "
        "with its seeds vmapped (and sharded over every local device), then writes "
        "learning curves, the final-performance table, label-accuracy and "
        "reward-alignment figures and an index page.",
        epilog=_EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sweep_file", metavar="SWEEP.toml", help="sweep file (configs/sweeps/)")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE",
                   help="config overrides for every run")
    p.add_argument("--out", metavar="DIR", help="output directory (default runs/sweep-NAME)")
    p.add_argument("--seeds", type=int, help="seeds per run (default: the sweep file's)")
    p.add_argument("--list", action="store_true", help="print the grid and exit")
    p.add_argument("--report-only", action="store_true",
                   help="redraw figures and tables from finished runs; train nothing")
    p.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize() first (several hosts; "
                   "also RLVLMF_DISTRIBUTED=1)")
    p.set_defaults(func=_sweep)


def _sweep(args) -> int:
    from rlvlmf_jax import multihost
    from rlvlmf_jax.run import sharding, sweep, sweep_report

    sharding.maybe_initialize_distributed(args.distributed or None)
    try:
        extra = cfg.parse_overrides(list(args.overrides))
        grid = sweep.load(args.sweep_file, args.seeds, extra)
    except cfg.ConfigError as err:
        raise UsageError(str(err)) from None
    out = Path(args.out or f"runs/sweep-{Path(args.sweep_file).stem}")
    if args.list:
        for spec in grid.runs:
            what = spec.note if spec.config is None else (
                f"{spec.config.reward}, {spec.config.seeds} seeds x {spec.config.steps} steps"
                + (f", oracle {spec.config.oracle.kind}" if spec.config.reward == "learned"
                   else ""))
            print(f"{spec.name}: {what}")
        return 0
    if not args.report_only:
        from rlvlmf_jax.run.train_commands import enable_compile_cache, run_errors

        enable_compile_cache()  # as `rlvlmf train`: a re-run sweep reuses its programs
        try:
            sweep.run(grid, out)
        except run_errors() as err:  # the same one-line errors as `rlvlmf train`
            raise UsageError(str(err)) from None
    elif not (out / "sweep.json").is_file():
        raise UsageError(f"{out} holds no sweep (no sweep.json); run without --report-only")
    if not multihost.is_primary():  # process 0 of a run over several writes the report
        return 0
    try:
        sweep_report.write_report(out)
    except cfg.ConfigError as err:
        raise UsageError(str(err)) from None
    print(f"sweep: {out / 'index.md'}", file=sys.stderr)
    return 0
