"""Metrics out of a run: ``metrics.jsonl`` and TensorBoard event files.

Every metric arrives as one value per seed. A record keeps, for each metric ``k``:
``k`` (mean over seeds, ignoring NaN), ``k/stderr`` (standard error of that mean,
sample std / sqrt(n); 0 with one seed) and ``k/per_seed`` (the list). NaN (nothing
to report, e.g. no episode ended in the chunk) is written as ``null``. TensorBoard
gets the mean under ``k``, the standard error under ``k/stderr`` and, with several
seeds, each seed under ``seed_i/k``.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from rlvlmf_jax.errors import note
from rlvlmf_jax.multihost import is_primary


def summarize(values: Any) -> tuple[float, float, list[float]]:
    """``(mean, standard error, per-seed list)`` of one metric's per-seed values."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    ok = v[np.isfinite(v)]
    if ok.size == 0:
        return math.nan, math.nan, v.tolist()
    stderr = float(np.std(ok, ddof=1) / math.sqrt(ok.size)) if ok.size > 1 else 0.0
    return float(np.mean(ok)), stderr, v.tolist()


def _clean(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else x


class MetricsLogger:
    """Appends records to ``RUN_DIR/metrics.jsonl`` and (optionally) ``RUN_DIR/tb``.

    ``resume_step``: a resumed run first drops every record written after its
    checkpoint (the killed run may have logged further), and TensorBoard purges events
    past that step, so the files read as one uninterrupted run.
    """

    def __init__(self, run_dir: Path, tensorboard: bool = True, resume_step: int | None = None):
        self.path = Path(run_dir) / "metrics.jsonl"
        if resume_step is not None:
            truncate(self.path, resume_step)
        self._tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(str(Path(run_dir) / "tb"), purge_step=resume_step)
        self._file = open(self.path, "a", encoding="utf-8")

    def log(self, step: int, metrics: dict[str, Any], scalars: dict[str, float] | None = None):
        """``metrics``: per-seed arrays; ``scalars``: run-wide numbers (timings)."""
        record: dict[str, Any] = {"step": int(step), "time": time.time()}
        for key, value in (scalars or {}).items():
            record[key] = _clean(float(value))
            if self._tb is not None and math.isfinite(float(value)):
                self._tb.add_scalar(key, float(value), step)
        for key, values in sorted(metrics.items()):
            mean, stderr, per_seed = summarize(values)
            record[key] = _clean(mean)
            record[f"{key}/stderr"] = _clean(stderr)
            record[f"{key}/per_seed"] = [_clean(x) for x in per_seed]
            if self._tb is None:
                continue
            if math.isfinite(mean):
                self._tb.add_scalar(key, mean, step)
                self._tb.add_scalar(f"{key}/stderr", stderr, step)
            if len(per_seed) > 1:
                for i, x in enumerate(per_seed):
                    if math.isfinite(x):
                        self._tb.add_scalar(f"seed_{i}/{key}", x, step)
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        return record

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()


def truncate(path: Path, step: int) -> None:
    """Keeps only the records of ``path`` with ``step <= step`` (and drops a torn
    last line)."""
    if not path.exists():
        return
    records, _ = _parse(path)
    write_atomically(path, "".join(json.dumps(r) + "\n" for r in records if r["step"] <= step))


def write_atomically(path: Path, text: str) -> None:
    """Replaces ``path`` with ``text`` through a temporary file in the same directory
    and ``os.replace``: a crash leaves the old file or the new one, never half of one."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read(path: Path, log=note) -> list[dict[str, Any]]:
    """All records of a ``metrics.jsonl``. Lines that are not records (the torn last
    line of a killed run, a file edited or damaged by hand) are skipped, and ``log``
    (default: one line on stderr) says how many, so an empty curve is never silent."""
    records, skipped = _parse(Path(path))
    if skipped:
        log(f"{path}: skipped {skipped} line(s) that are not metric records "
            f"(kept {len(records)})")
    return records


def _parse(path: Path) -> tuple[list[dict[str, Any]], int]:
    """(the records: JSON objects with an integer ``step``, how many other lines)."""
    records, skipped = [], 0
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            record = None
        if isinstance(record, dict) and type(record.get("step")) is int:
            records.append(record)
        else:
            skipped += 1
    return records, skipped


class NullLogger:
    """A :class:`MetricsLogger` that writes nothing: the other processes of a run."""

    def log(self, step: int, metrics: dict[str, Any], scalars: dict[str, float] | None = None):
        pass

    def close(self) -> None:
        pass


def open_logger(run_dir: Path, tensorboard: bool = True,
                resume_step: int | None = None) -> MetricsLogger | NullLogger:
    """The run's logger in the process that writes its files, a :class:`NullLogger`
    in the others (:func:`rlvlmf_jax.multihost.is_primary`)."""
    if not is_primary():
        return NullLogger()
    return MetricsLogger(run_dir, tensorboard, resume_step)
