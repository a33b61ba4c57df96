"""benchmarks/kernel_profile.py reads a Perfetto trace and sums device time correctly:
overlapping kernels count once, host threads are left out, and the per-update
figures divide by the updates given (hand-computed trace)."""

import gzip
import importlib.util
import json
from pathlib import Path

import pytest

_SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "kernel_profile.py"


@pytest.fixture(scope="module")
def kp():
    import sys

    sys.path.insert(0, str(_SCRIPT.parent))  # its `from _timing import ...`
    try:
        spec = importlib.util.spec_from_file_location("kernel_profile", _SCRIPT)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(_SCRIPT.parent))
    return module


def _write_trace(folder: Path, events: list[dict]) -> None:
    meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/host:CPU"}},
            {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/device:GPU:0"}}]
    run = folder / "plugins" / "profile" / "2026_12_22"
    run.mkdir(parents=True)
    with gzip.open(run / "perfetto_trace.json.gz", "wt") as f:
        json.dump({"traceEvents": meta + events}, f)


def test_busy_time_counts_overlaps_once(kp):
    events = [{"ts": 0, "dur": 10}, {"ts": 5, "dur": 10}, {"ts": 30, "dur": 5},
              {"ts": 31, "dur": 1}]
    assert kp.busy_time(events) == 20  # [0, 15) and [30, 35)


def test_summary_of_a_hand_made_trace(kp, tmp_path):
    x = lambda pid, name, ts, dur: {"ph": "X", "pid": pid, "tid": 1, "name": name,  # noqa: E731
                                    "ts": ts, "dur": dur}
    _write_trace(tmp_path, [
        x(1, "python", 0, 1000),  # host: not device time
        x(2, "gemm", 0, 40), x(2, "add", 50, 10), x(2, "gemm", 100, 40),
        x(2, "add", 150, 10),
    ])
    events = kp.read_trace(tmp_path)
    assert {e["process"] for e in events} == {"/host:CPU", "/device:GPU:0"}
    s = kp.summarise(events, updates=2, top=5)
    assert s["device_events"] == 4 and s["events_per_update"] == 2
    assert s["span_us"] == 160 and s["busy_us"] == 100
    assert s["busy_fraction"] == pytest.approx(100 / 160)
    assert s["us_per_update_busy"] == 50 and s["us_per_update_wall"] == 80
    assert [(r["name"], r["count"], r["total_us"]) for r in s["top"]] == [
        ("gemm", 2, 80), ("add", 2, 20)]
    assert s["top"][0]["share"] == pytest.approx(0.8)


def test_a_trace_without_a_device_says_so(kp, tmp_path):
    _write_trace(tmp_path, [{"ph": "X", "pid": 1, "tid": 1, "name": "python", "ts": 0,
                             "dur": 5}])
    s = kp.summarise(kp.read_trace(tmp_path), updates=1, top=5)
    assert "no GPU events" in s["error"] and s["processes"] == {"/host:CPU": 1}


def test_no_trace_is_a_clear_error(kp, tmp_path):
    with pytest.raises(FileNotFoundError, match="perfetto_trace"):
        kp.read_trace(tmp_path)


def _out_argument_types(script: Path) -> list[str]:
    """The ``type=`` of each ``add_argument("--out", ...)`` call in ``script``."""
    import ast

    types = []
    for node in ast.walk(ast.parse(script.read_text())):
        if (isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "add_argument"
                and node.args and getattr(node.args[0], "value", None) == "--out"):
            kind = next((k.value for k in node.keywords if k.arg == "type"), None)
            types.append(getattr(kind, "id", None))
    return types


def test_every_benchmark_makes_its_out_folder_up_front_and_refuses_a_folder(tmp_path, capsys):
    """``--out`` is checked when the arguments are read, not after a long run: a missing
    folder is made, a folder given as the file is a one-line usage error."""
    import argparse
    import sys

    scripts = sorted(_SCRIPT.parent.glob("*.py"))
    with_out = {p.name: _out_argument_types(p) for p in scripts}
    with_out = {name: kinds for name, kinds in with_out.items() if kinds}
    assert len(with_out) >= 12 and all(k == ["output_file"] for k in with_out.values()), with_out

    sys.path.insert(0, str(_SCRIPT.parent))
    try:
        from _timing import output_file
    finally:
        sys.path.remove(str(_SCRIPT.parent))
    parser = argparse.ArgumentParser(prog="bench")
    parser.add_argument("--out", type=output_file)
    target = parser.parse_args(["--out", str(tmp_path / "new" / "deeper" / "r.json")]).out
    assert target.parent.is_dir() and not target.exists()
    with pytest.raises(SystemExit) as stop:
        parser.parse_args(["--out", str(tmp_path)])
    assert stop.value.code == 2
    assert capsys.readouterr().err.strip().splitlines()[-1].endswith(
        "is a folder; give a file name")
