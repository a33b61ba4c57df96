"""``rlvlmf sweep SWEEP.toml``: the paper's experiments, tasks x methods x seeds, one command.

A sweep file names tasks, methods and a seed count; every (task, method) becomes one
run of :func:`rlvlmf_jax.run.loop.train` with all its seeds vmapped in one program
(and sharded over every device, :mod:`rlvlmf_jax.run.sharding`). Runs go one after
another; nothing is hand-scheduled. Then :mod:`rlvlmf_jax.run.sweep_report` turns the
run directories into the figures and tables.

Sweep file (``configs/sweeps/*.toml``)::

    tasks = ["cartpole", "drawer-open"]
    methods = ["rlvlmf-simulated", "gt-preference", "vlm-score", "gt-dense", ...]
    seeds = 5                      # per run, vmapped
    seed = 0
    [presets]                      # run preset per task (default: the task's own)
    drawer-open = "metaworld"
    [overrides]                    # every run
    "log.progress" = false
    [task_overrides.drawer-open]   # one task's runs
    "pebble.budget" = 20000
    [method_overrides.vlm-score]   # one method's runs
    "oracle.kind" = "simulated-vlm"
    [vlm]                          # a real VLM backend: enables rlvlmf-vlm
    backend = "openai"             # (and makes single-stage use it instead of the mock)
    [cost]
    usd_per_call = 0.0             # price of one VLM request, for the cost estimate
    [metrics]                      # curve/table metric per task (default: success
    cartpole = "eval/return"       # rate for MetaWorld, return elsewhere)

Later layers win: run preset, ``[overrides]``, ``[task_overrides]``, the method's own
settings, ``[method_overrides]``, then ``--set`` from the command line. Output::

    OUT/runs/<task>/<method>/   one run directory each (resumed or reused on a rerun)
    OUT/sweep.json              the resolved grid, per-run status, wall time, device
    OUT/index.md ...            see sweep_report
"""

from __future__ import annotations

import dataclasses
import json
import time
import tomllib
from pathlib import Path
from typing import Any

from rlvlmf_jax import multihost
from rlvlmf_jax.errors import TrainingDiverged, note
from rlvlmf_jax.run import config as cfg
from rlvlmf_jax.run.logger import write_atomically

METAWORLD = ("drawer-open", "soccer", "sweep-into")
# VLM requests one label costs: the two-stage prompt asks twice (analysis, then the
# label), the single-stage once; a score label is a pair whose two images are scored
# apart, each in two stages.
CALLS_PER_LABEL = {"two_stage": 2, "single_stage": 1, "score": 4}


@dataclasses.dataclass(frozen=True)
class Method:
    """One line of the paper's comparison: a reward source and its settings."""

    reward: str
    """gt | sparse | learned."""
    settings: tuple[tuple[str, Any], ...] = ()
    """Config overrides that make the method (``oracle.kind``, ``pebble.feedback``)."""
    teacher: str = ""
    """Which sweep-file teacher it uses: "" (fixed), "vlm" (needs [vlm]), "vlm-or-mock"."""
    about: str = ""
    """One line for the index page."""


METHODS: dict[str, Method] = {
    "rlvlmf-simulated": Method("learned", (("oracle.kind", "simulated-vlm"),),
                               about="RL-VLM-F, simulated-VLM teacher (offline)"),
    "rlvlmf-mock": Method("learned", (("oracle.kind", "mock-vlm"),),
                          about="RL-VLM-F through the HTTP client and the mock VLM server"),
    "rlvlmf-vlm": Method("learned", (("oracle.kind", "vlm"),), teacher="vlm",
                         about="RL-VLM-F with the real VLM of [vlm]"),
    "gt-preference": Method("learned", (("oracle.kind", "gt"),),
                            about="preferences from GT progress (perfect teacher)"),
    "vlm-score": Method("learned", (("pebble.feedback", "score"),
                                    ("oracle.kind", "simulated-vlm")),
                        about="VLM Score: a 0-1 score per image regressed with MSE"),
    "gt-dense": Method("gt", about="SAC on the task's dense reward"),
    "gt-sparse": Method("sparse", about="SAC on the task's success indicator"),
    "single-stage": Method("learned", (("oracle.prompt", "single_stage"),),
                           teacher="vlm-or-mock",
                           about="RL-VLM-F with the single-stage prompt (ablation)"),
}
SWEEP_KEYS = ("tasks", "methods", "seeds", "seed", "title", "presets", "overrides",
              "task_overrides", "method_overrides", "vlm", "cost", "metrics")


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One (task, method) cell of the grid."""

    task: str
    method: str
    config: cfg.RunConfig | None  # None: skipped
    note: str = ""  # why it was skipped

    @property
    def name(self) -> str:
        return f"{self.task}/{self.method}"


@dataclasses.dataclass(frozen=True)
class Sweep:
    title: str
    tasks: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: int
    runs: tuple[RunSpec, ...]
    metrics: dict[str, str]  # task -> curve/table metric
    usd_per_call: float
    source: str  # the sweep file


def load(path: Path | str, seeds: int | None = None, extra: dict[str, Any] | None = None) -> Sweep:
    """Reads and resolves a sweep file; every mistake is a one-line ``ConfigError``."""
    path = Path(path)
    if not path.is_file():
        raise cfg.ConfigError(f"no sweep file {path}")
    try:
        raw = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise cfg.ConfigError(f"{path}: {err}") from None
    try:
        return _resolve(raw, path, seeds, extra or {})
    except cfg.ConfigError as err:
        raise cfg.ConfigError(f"{path}: {err}") from None


def _names(raw: dict, key: str, known: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    value = raw.get(key)
    if not isinstance(value, list) or not value or not all(isinstance(v, str) for v in value):
        raise cfg.ConfigError(f"{key} must be a non-empty list of names")
    unknown = [v for v in value if v not in known]
    if unknown:
        raise cfg.ConfigError(f"unknown {key[:-1]} {unknown[0]!r} (known: {', '.join(known)})")
    return tuple(dict.fromkeys(value))


def _table(raw: dict, key: str, names: tuple[str, ...] | None = None) -> dict[str, Any]:
    value = raw.get(key, {})
    if not isinstance(value, dict):
        raise cfg.ConfigError(f"[{key}] must be a table")
    if names is not None:
        unknown = [k for k in value if k not in names]
        if unknown:
            raise cfg.ConfigError(f"[{key}] names {unknown[0]!r}, which the sweep does not run")
    return value


def _tables_of(raw: dict, key: str, names: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    """``[key]``: a sub-table of overrides per name (``[task_overrides.cartpole]``)."""
    value = _table(raw, key, names)
    for name, sub in value.items():
        if not isinstance(sub, dict):
            raise cfg.ConfigError(f"[{key}] {name} must be a table of overrides "
                                  f"([{key}.{name}]), got {sub!r}")
    return value


def _whole(value: Any, key: str) -> int:
    """An integer sweep setting (TOML's 5, or "5" from the command line)."""
    try:
        if isinstance(value, bool) or float(value) != int(value):
            raise ValueError
        return int(value)
    except (TypeError, ValueError):
        raise cfg.ConfigError(f"{key} must be a whole number, got {value!r}") from None


def _resolve(raw: dict, path: Path, seeds: int | None, extra: dict[str, Any]) -> Sweep:
    from rlvlmf_jax import envs

    unknown = sorted(set(raw) - set(SWEEP_KEYS))
    if unknown:
        raise cfg.ConfigError(f"unknown sweep key {unknown[0]!r} (known: {', '.join(SWEEP_KEYS)})")
    tasks = _names(raw, "tasks", envs.names())
    methods = _names(raw, "methods", tuple(METHODS))
    seeds = _whole(seeds if seeds is not None else raw.get("seeds", 5), "seeds")
    if seeds < 1:
        raise cfg.ConfigError("seeds must be >= 1")
    seed = _whole(raw.get("seed", 0), "seed")
    presets = _table(raw, "presets", tasks)
    bad_preset = [t for t, p in presets.items() if not isinstance(p, str)]
    if bad_preset:
        raise cfg.ConfigError(f"[presets] {bad_preset[0]} must be a preset name or path, "
                              f"got {presets[bad_preset[0]]!r}")
    common = _table(raw, "overrides")
    per_task = _tables_of(raw, "task_overrides", tasks)
    per_method = _tables_of(raw, "method_overrides", methods)
    vlm = _table(raw, "vlm")
    cost = _table(raw, "cost")
    metrics = {t: str(_table(raw, "metrics", tasks).get(t, default_metric(t))) for t in tasks}
    for task, metric in metrics.items():  # a typo would show only once everything trained
        if metric not in EVAL_METRICS:
            raise cfg.ConfigError(f"[metrics] {task} = {metric!r}: the table reads a final "
                                  f"evaluation, one of {', '.join(EVAL_METRICS)}")
    bad = sorted(set(cost) - {"usd_per_call"})
    if bad:
        raise cfg.ConfigError(f"unknown [cost] key {bad[0]!r} (known: usd_per_call)")
    price = cost.get("usd_per_call", 0.0)
    if isinstance(price, bool) or not isinstance(price, (int, float)) or not price >= 0:
        raise cfg.ConfigError(f"[cost] usd_per_call must be a number >= 0, got {price!r}")
    runs = []
    for task in tasks:
        for name in methods:
            method = METHODS[name]
            if method.teacher == "vlm" and not vlm.get("backend"):
                runs.append(RunSpec(task, name, None, "skipped: no [vlm] backend configured"))
                continue
            layers: dict[str, Any] = {"seeds": seeds, "seed": seed,
                                      **common, **per_task.get(task, {})}
            layers.update(method.settings)
            if method.teacher and vlm.get("backend"):
                layers.update({"oracle.kind": "vlm", **{f"oracle.{k}": v for k, v in vlm.items()}})
            elif method.teacher == "vlm-or-mock":
                layers["oracle.kind"] = "mock-vlm"
            layers.update(per_method.get(name, {}))
            layers.update(extra)
            unused = cfg.unused_by(method.reward)  # the GT baselines have no teacher
            layers = {k: v for k, v in layers.items() if not k.startswith(unused)}
            config = cfg.resolve(task, method.reward, presets.get(task), layers)
            runs.append(RunSpec(task, name, config))
    return Sweep(str(raw.get("title", path.stem)), tasks, methods, seeds, tuple(runs), metrics,
                 float(cost.get("usd_per_call", 0.0)), str(path))


EVAL_METRICS = ("eval/return", "eval/success_rate")  # what sac.rollout.evaluate returns


def default_metric(task: str) -> str:
    return "eval/success_rate" if task in METAWORLD else "eval/return"


# ---------------------------------------------------------------------------- running
def run(sweep: Sweep, out: Path | str, *, log=None) -> list[dict[str, Any]]:
    """Runs every cell not yet finished into ``out/runs`` (a rerun resumes an
    interrupted cell and reuses finished ones); writes ``out/sweep.json`` after every
    cell (those still to run are "pending"), so a sweep stopped by an error or a kill
    leaves a record that ``--report-only`` can draw; returns the per-run records."""
    from rlvlmf_jax.run.loop import train

    log = log or note
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    records: list[dict[str, Any]] = []
    for i, spec in enumerate(sweep.runs, 1):
        if records:
            _write_record(out, sweep, records)
        run_dir = out / "runs" / spec.task / spec.method
        record: dict[str, Any] = {"task": spec.task, "method": spec.method,
                                  "run_dir": str(run_dir.relative_to(out))}
        skip = spec.note if spec.config is None else _cannot_run_here(spec.config)
        if skip:
            log(f"[{i}/{len(sweep.runs)}] {spec.name}: {skip}")
            records.append({**record, "status": "skipped", "note": skip})
            continue
        if (run_dir / "summary.json").is_file():
            _same_config(run_dir, spec.config)
            log(f"[{i}/{len(sweep.runs)}] {spec.name}: finished earlier, reused")
            records.append({**record, "status": "done", "reused": True})
            continue
        resume = (run_dir / "config.json").is_file()
        log(f"[{i}/{len(sweep.runs)}] {spec.name}: {spec.config.seeds} seeds x "
            f"{spec.config.steps} steps" + (" (resumed)" if resume else ""))
        t0 = time.perf_counter()
        try:
            result = train(spec.config, run_dir, resume=resume)
        except TrainingDiverged as err:  # the other runs go on; the table says so
            log(f"[{i}/{len(sweep.runs)}] {spec.name}: {err}")
            records.append({**record, "status": "diverged", "note": str(err)})
            continue
        records.append({**record, "status": "done", "reused": False,
                        "sweep_wall_s": time.perf_counter() - t0,
                        "env_steps": result.env_steps})
    _write_record(out, sweep, records)
    return records


def _write_record(out: Path, sweep: Sweep, records: list[dict[str, Any]]) -> None:
    """``out/sweep.json``: the grid and each cell's record, cells not yet run pending."""
    pending = [{"task": spec.task, "method": spec.method, "status": "pending",
                "run_dir": f"runs/{spec.task}/{spec.method}"}
               for spec in sweep.runs[len(records):]]
    about = {"title": sweep.title, "source": sweep.source, "tasks": sweep.tasks,
             "methods": sweep.methods, "seeds": sweep.seeds, "metrics": sweep.metrics,
             "usd_per_call": sweep.usd_per_call, "runs": records + pending}
    if multihost.is_primary():  # the other processes of a run over several write nothing
        write_atomically(out / "sweep.json", json.dumps(about, indent=2) + "\n")


def _cannot_run_here(config: cfg.RunConfig) -> str:
    """Why this process group cannot train ``config`` ("" if it can): over several
    processes, a learned run needs a synchronous scripted teacher."""
    if config.reward != "learned":
        return ""
    from rlvlmf_jax.run.learned import processes_problem

    problem = processes_problem(config.oracle)
    return f"skipped: {problem}" if problem else ""


def _same_config(run_dir: Path, config: cfg.RunConfig) -> None:
    """A finished run is reused only if it was made with ``config``, logging and the
    sections its reward never reads aside."""
    ignored = ("log.", *cfg.unused_by(config.reward))
    changed = cfg.diff(cfg.load(run_dir / "config.json"), config)
    changed = [k for k in changed if not k.startswith(ignored)]
    if changed:
        raise cfg.ConfigError(f"{run_dir} holds a finished run with other settings "
                              f"({', '.join(changed[:4])}); use another --out")
