"""A sweep's figures and tables, all drawn from one table of numbers read off its runs.

:func:`collect` reads every finished run directory once (``summary.json``,
``metrics.jsonl``, ``config.json``, ``labels.npz``, ``alignment.npz``); every output
below is drawn from what it returns, so the figures and the table cannot disagree
(the last point of each curve *is* the table's final evaluation)::

    OUT/index.md                  links to everything, the table inline
    OUT/results.md, results.csv   final performance: mean, standard error, per seed,
                                  wall time, device, labels used, estimated VLM cost
    OUT/curves.csv                the learning curves' numbers
    OUT/learning_curves.png       one panel per task, one line per method, mean +- s.e.
    OUT/label_accuracy_<task>.png label accuracy by progress gap, per learned method
    OUT/reward_alignment_<task>.png  learned reward vs GT progress (MetaWorld tasks)
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from rlvlmf_jax.run.config import ConfigError
from rlvlmf_jax.run.logger import read, summarize
from rlvlmf_jax.run.sweep import CALLS_PER_LABEL, METAWORLD, METHODS

COLOURS = ("#2c6fbb", "#d35400", "#27ae60", "#8e44ad", "#c0392b", "#7f8c8d", "#16a085",
           "#f1c40f")


_RECORD_KEYS = ("title", "tasks", "runs", "metrics", "usd_per_call")


def read_record(path: Path) -> dict[str, Any]:
    """A sweep's ``sweep.json``; a damaged one is a one-line ConfigError naming it."""
    try:
        sweep = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ConfigError(f"{path} is not a readable sweep record: {err}") from None
    if not isinstance(sweep, dict):
        raise ConfigError(f"{path} is not a sweep record (not a JSON object)")
    missing = [k for k in _RECORD_KEYS if k not in sweep]
    if missing or not isinstance(sweep["runs"], list):
        what = missing[0] if missing else "runs list"
        raise ConfigError(f"{path} is not a sweep record (no {what})")
    return sweep


def collect(out: Path) -> dict[str, Any]:
    """Everything the outputs need, from ``out/sweep.json`` and the run directories."""
    out = Path(out)
    sweep = read_record(out / "sweep.json")
    runs = []
    for rec in sweep["runs"]:
        row = {"task": rec["task"], "method": rec["method"], "status": rec["status"],
               "note": rec.get("note", ""), "run_dir": rec["run_dir"]}
        run_dir = out / rec["run_dir"]
        if rec["status"] == "done" and (run_dir / "summary.json").is_file():
            row.update(_read_run(run_dir, sweep["metrics"][rec["task"]], sweep["usd_per_call"]))
        else:
            row["status"] = rec["status"] if rec["status"] in ("skipped", "diverged") \
                else "unfinished"
        runs.append(row)
    return {**sweep, "runs": runs}


def _read_run(run_dir: Path, metric: str, usd_per_call: float) -> dict[str, Any]:
    summary = json.loads((run_dir / "summary.json").read_text())
    config = json.loads((run_dir / "config.json").read_text())
    about = config.get("_about", {})
    final = summary.get(metric, {"mean": math.nan, "stderr": math.nan, "per_seed": []})
    steps, mean, stderr = [], [], []
    for r in read(run_dir / "metrics.jsonl"):
        if f"{metric}/per_seed" in r:
            m, s, _ = summarize([math.nan if x is None else x for x in r[f"{metric}/per_seed"]])
            steps.append(r["step"]), mean.append(m), stderr.append(s)
    seeds = int(config["seeds"])
    learned = config["reward"] == "learned"
    labels = int(summary.get("labels/sent_per_seed", 0)) * seeds if learned else 0
    feedback = config.get("pebble", {}).get("feedback", "preference")
    prompt = "score" if feedback == "score" else config.get("oracle", {}).get("prompt", "two_stage")
    calls = labels * CALLS_PER_LABEL[prompt] if learned else 0
    if "oracle/http_calls" in summary:  # a VLM client was asked: what it really did
        calls = int(summary["oracle/http_calls"])
    cost, cost_source = calls * usd_per_call, "calls x price" if learned else "-"
    if "oracle/cost_usd" in summary and summary.get("oracle/calls_without_price", 0) == 0:
        cost, cost_source = float(summary["oracle/cost_usd"]), "tokens x price"
    row = {"metric": metric, "mean": final["mean"], "stderr": final["stderr"],
           "per_seed": final["per_seed"], "seeds": seeds, "env_steps": summary["env_steps"],
           "wall_s": summary["wall_s"], "compile_s": summary.get("compile_s", math.nan),
           # where the seeds ran; older runs name only the first device and the count
           "device": summary.get("seeds_on",
                                 f"{about.get('devices', 1)} x {about.get('device', '?')}"),
           "labels": labels, "teacher": config["oracle"]["kind"] if learned else "-",
           "vlm_calls": calls, "est_cost_usd": cost, "cost_source": cost_source,
           "label_accuracy": summary.get("analysis/label_accuracy", math.nan),
           # a diverged seed's metrics are NaN: the means above are over the others
           "diverged": sum(s is not None for s in summary.get("diverged_at_step", [])),
           "curve": {"step": steps, "mean": mean, "stderr": stderr}}
    for name in ("labels", "alignment"):
        if (run_dir / f"{name}.npz").is_file():
            with np.load(run_dir / f"{name}.npz") as data:
                row[f"{name}_npz"] = {k: data[k] for k in data.files}
    return row


# ---------------------------------------------------------------------------- tables
TABLE_COLUMNS = ("task", "method", "metric", "mean", "stderr", "per_seed", "seeds",
                 "diverged", "env_steps", "wall_s", "device", "teacher", "labels", "label_accuracy",
                 "vlm_calls", "est_cost_usd", "cost_source", "status")


def table_rows(data: dict[str, Any]) -> list[dict[str, Any]]:
    return [{k: r.get(k, "") for k in TABLE_COLUMNS} for r in data["runs"]]


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, TABLE_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({**r, "per_seed": json.dumps(r["per_seed"]) if r["per_seed"] != "" else ""})


def _fmt(x: Any, digits: int = 3) -> str:
    if isinstance(x, float):
        return "-" if not math.isfinite(x) else f"{x:.{digits}g}"
    return str(x)


def markdown_table(rows: list[dict[str, Any]]) -> str:
    head = ("task", "method", "metric", "final (mean ± s.e.)", "seeds", "steps/seed",
            "wall (s)", "device", "teacher", "labels", "label acc.", "VLM calls", "est. cost ($)")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        if r["status"] != "done":
            lines.append(f"| {r['task']} | {r['method']} | {r['status']} |"
                         + " |" * (len(head) - 3))
            continue
        lines.append("| " + " | ".join([
            r["task"], r["method"], r["metric"], f"{_fmt(r['mean'])} ± {_fmt(r['stderr'])}",
            _seeds(r), str(r["env_steps"]), f"{r['wall_s']:.0f}", r["device"],
            r["teacher"], str(r["labels"]), _fmt(r["label_accuracy"]), str(r["vlm_calls"]),
            f"{r['est_cost_usd']:.2f}"]) + " |")
    return "\n".join(lines) + "\n"


def _seeds(row: dict[str, Any]) -> str:
    """The seed count, with the diverged ones the mean leaves out."""
    diverged = row.get("diverged") or 0
    return f"{row['seeds']} ({diverged} diverged)" if diverged else str(row["seeds"])


def write_curves_csv(path: Path, data: dict[str, Any]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(("task", "method", "metric", "step", "mean", "stderr"))
        for r in data["runs"]:
            c = r.get("curve")
            for s, m, e in zip(*(c[k] for k in ("step", "mean", "stderr"))) if c else ():
                w.writerow((r["task"], r["method"], r["metric"], s, m, e))


# ---------------------------------------------------------------------------- figures
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _colour(method: str) -> str:
    return COLOURS[list(METHODS).index(method) % len(COLOURS)]


def plot_curves(path: Path, data: dict[str, Any]) -> None:
    """The paper's learning-curve figure: a panel per task, a line per method."""
    plt = _pyplot()
    tasks = list(data["tasks"])
    fig, axes = plt.subplots(1, len(tasks), figsize=(max(4.2 * len(tasks), 6.4), 3.6),
                             dpi=120, squeeze=False)  # wide enough for the title
    for ax, task in zip(axes[0], tasks):
        for r in (r for r in data["runs"] if r["task"] == task and r.get("curve")):
            c = r["curve"]
            x, m, e = (np.asarray(c[k], float) for k in ("step", "mean", "stderr"))
            ax.plot(x, m, color=_colour(r["method"]), label=r["method"], lw=1.5)
            ax.fill_between(x, m - e, m + e, color=_colour(r["method"]), alpha=0.2, lw=0)
        ax.set_title(task, fontsize=10)
        ax.set_xlabel("environment steps per seed")
        ax.set_ylabel(data["metrics"][task].split("/")[-1].replace("_", " "))
        ax.grid(alpha=0.3)
    handles, labels = axes[0][0].get_legend_handles_labels()
    for ax in axes[0][1:]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            if lab not in labels:
                handles.append(h), labels.append(lab)
    fig.legend(handles, labels, fontsize=7, loc="lower center", ncol=min(len(labels), 8) or 1)
    fig.suptitle(f"{data['title']}\nmean ± standard error over seeds", fontsize=10)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    fig.savefig(path)
    plt.close(fig)


def plot_label_accuracy(path: Path, task: str, runs: list[dict[str, Any]]) -> None:
    """Label accuracy by GT progress gap: a stacked-bar panel per learned method."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(runs), figsize=(3.6 * len(runs), 3.2), dpi=120,
                             squeeze=False, sharey=True)
    for ax, r in zip(axes[0], runs):
        b = r["labels_npz"]
        x, bottom = np.arange(len(b["bin_count"])), np.zeros(len(b["bin_count"]))
        for name, colour in (("correct", "#4c9a2a"), ("incorrect", "#c0392b"),
                             ("no_preference", "#b0b0b0")):
            ax.bar(x, b[f"bin_{name}"], bottom=bottom, color=colour,
                   label=name.replace("_", " "))
            bottom += b[f"bin_{name}"]
        e = b["bin_edges"]
        ax.set_xticks(x, [f"{e[i]:.2g}" for i in range(len(x))], rotation=45, fontsize=6)
        ties = f", {int(b['bin_ties'])} ties out" if "bin_ties" in b else ""
        ax.set_title(f"{r['method']} ({int(b['bin_count'].sum())} labels{ties})", fontsize=8)
        ax.set_xlabel("GT progress gap (bin start)", fontsize=7)
    axes[0][0].set_ylabel("fraction of labels")
    axes[0][-1].legend(fontsize=6, loc="upper left")
    fig.suptitle(f"{task}: label accuracy by progress gap", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _unit(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, float)
    span = x.max() - x.min() if x.size else 0.0
    return np.zeros_like(x) if span < 1e-12 else (x - x.min()) / span


def plot_alignment(path: Path, task: str, runs: list[dict[str, Any]]) -> None:
    """Learned reward (seed 0) vs GT progress along the scripted expert's trajectory."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 3.4), dpi=120)
    progress = runs[0]["alignment_npz"]["trajectory_progress"]
    ax.plot(_unit(progress), color="black", lw=2, label="GT progress")
    for r in runs:
        a = r["alignment_npz"]
        rho = float(a["trajectory_spearman"])
        ax.plot(_unit(a["trajectory_reward"]), color=_colour(r["method"]), lw=1.2,
                label=f"{r['method']} (Spearman {rho:.2f})")
    ax.set_xlabel(f"step ({a['trajectory_policy']})")
    ax.set_ylabel("normalised to [0, 1]")
    ax.set_title(f"{task}: learned reward vs GT progress", fontsize=10)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ---------------------------------------------------------------------------- all
def write_report(out: Path | str) -> dict[str, Any]:
    """Every output of the module doc; returns the collected data."""
    out = Path(out)
    data = collect(out)
    rows = table_rows(data)
    write_csv(out / "results.csv", rows)
    table = markdown_table(rows)
    (out / "results.md").write_text(f"# {data['title']}: final performance\n\n{table}")
    write_curves_csv(out / "curves.csv", data)
    plot_curves(out / "learning_curves.png", data)
    figures = [("Learning curves", "learning_curves.png")]
    for task in data["tasks"]:
        done = [r for r in data["runs"] if r["task"] == task and "labels_npz" in r]
        if done:
            name = f"label_accuracy_{task}.png"
            plot_label_accuracy(out / name, task, done)
            figures.append((f"{task}: label accuracy by progress gap", name))
        aligned = [r for r in data["runs"] if r["task"] == task and "alignment_npz" in r]
        if aligned and task in METAWORLD:
            name = f"reward_alignment_{task}.png"
            plot_alignment(out / name, task, aligned)
            figures.append((f"{task}: learned reward vs GT progress", name))
    _write_index(out, data, table, figures)
    return data


def _seed_counts(data: dict[str, Any]) -> str:
    """The seeds the runs have (an override may change the sweep file's count)."""
    counts = sorted({r["seeds"] for r in data["runs"] if r.get("status") == "done"})
    return " or ".join(map(str, counts or [data["seeds"]]))


def _write_index(out: Path, data: dict[str, Any], table: str, figures: list) -> None:
    lines = [f"# {data['title']}", "",
             f"Sweep file `{data['source']}`: {len(data['tasks'])} tasks x "
             f"{len(data['methods'])} methods x {_seed_counts(data)} seeds. Regenerate with "
             f"`rlvlmf sweep {data['source']} --out {out}` (finished runs are reused).", "",
             "## Final performance", "", table,
             "Final = the last evaluation (deterministic policy), mean ± standard error "
             "over seeds (a seed that diverged is left out, and the seeds column says "
             "so); the same numbers end the curves. Labels: all seeds together. "
             "VLM calls: for runs that asked a VLM client (real or mock), the HTTP calls "
             "it made and, where the config prices the model, the cost from the tokens "
             "its responses reported (`cost_source` = tokens x price in results.csv); for "
             "scripted teachers, what the method's prompt would have cost per label (2 "
             "calls for two-stage, 1 for single-stage, 4 for a score pair: two images, "
             "two stages each) at "
             f"${data['usd_per_call']} per call (`[cost] usd_per_call`).", "",
             "Tables: [results.md](results.md), [results.csv](results.csv), "
             "[curves.csv](curves.csv), [sweep.json](sweep.json).", "", "## Figures", ""]
    for title, name in figures:
        lines += [f"### {title}", "", f"![{title}]({name})", ""]
    lines += ["## Runs", ""]
    for r in data["runs"]:
        about = METHODS[r["method"]].about
        link = f"[{r['run_dir']}]({r['run_dir']})" if r["status"] == "done" else r["note"] or r["status"]
        lines.append(f"- {r['task']} / {r['method']} ({about}): {link}")
    (out / "index.md").write_text("\n".join(lines) + "\n")
