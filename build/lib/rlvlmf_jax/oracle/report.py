"""An HTML page of queried pairs: what the VLM saw, what it said, and what was true.

One self-contained file (images inlined as data URLs) a user can open anywhere. Each
row shows both images, the label with its reason, the ground truth where the caller
passed task progress (and whether the VLM agreed), the analysis and the labelling
reply. A summary on top counts labels and reasons and gives the accuracy against
ground truth over the pairs the VLM did label.
"""

from __future__ import annotations

import base64
import html
import os
from collections import Counter
from collections.abc import Callable, Iterable
from pathlib import Path

from rlvlmf_jax.oracle.cache import LabelCache
from rlvlmf_jax.oracle.dataset import read_rows
from rlvlmf_jax.oracle.prompts import Image

LABEL_TEXT = {0: "0: Image 1 better", 1: "1: Image 2 better", -1: "-1: no preference"}
CSS = """body{font-family:sans-serif;margin:1.5em}table{border-collapse:collapse}
td,th{border:1px solid #ccc;padding:6px;vertical-align:top}img{width:160px;image-rendering:pixelated}
pre{white-space:pre-wrap;max-width:46em;margin:0;font-size:12px}.ok{background:#e6f4e6}
.bad{background:#f8e1e1}.none{background:#f2f2f2}"""


def _gt(row: dict) -> int | None:
    pa, pb = row.get("progress_a"), row.get("progress_b")
    if pa is None or pb is None:
        return None
    return -1 if pa == pb else int(pb > pa)


def _img(image: Image | None) -> str:
    if image is None:
        return "<i>not stored</i>"
    return f'<img src="data:{image.mime};base64,{base64.b64encode(image.data).decode()}">'


def _row_html(i: int, row: dict, image: Callable[[str | None], Image | None]) -> str:
    label, gt = row["label"], _gt(row)
    if row.get("kind") == "score":
        verdict = f"score {row['score']:.3f}" if row.get("score") is not None else "no score"
        cls, gt_cell = "none", "" if row.get("progress_a") is None else f"{row['progress_a']:.3f}"
    else:
        verdict = LABEL_TEXT.get(label, str(label))
        cls = "none" if label == -1 or gt in (None, -1) else ("ok" if label == gt else "bad")
        gt_cell = "" if gt is None else (
            f"{LABEL_TEXT[gt]}<br>progress {row['progress_a']:.3f} vs {row['progress_b']:.3f}")
    texts = [r.get("text") or "" for r in row.get("responses") or []]
    analysis = html.escape(row.get("analysis") or (texts[0] if texts else ""))
    answer = html.escape(texts[1] if len(texts) > 1 else "")
    return (f'<tr class="{cls}"><td>{i}</td><td>{_img(image(row.get("image_a")))}</td>'
            f'<td>{_img(image(row.get("image_b"))) if row.get("image_b") else ""}</td>'
            f"<td><b>{verdict}</b><br>{html.escape(row.get('reason', ''))}</td><td>{gt_cell}</td>"
            f"<td><pre>{analysis}</pre></td><td><pre>{answer}</pre></td>"
            f"<td>{row.get('tokens_in', 0)}/{row.get('tokens_out', 0)}<br>"
            f"{row.get('latency_s') or 0:.2f} s</td></tr>")


def write_report(path: str | os.PathLike, rows: Iterable[dict],
                 image: Callable[[str | None], Image | None], title: str = "VLM labels") -> Path:
    """Writes the page for ``rows`` (LabelRecord-shaped dicts); ``image`` fetches by id."""
    rows = list(rows)
    reasons = Counter(r.get("reason", "") for r in rows)
    labels = Counter(r["label"] for r in rows if r.get("kind") != "score")
    judged = [(r["label"], _gt(r)) for r in rows
              if r.get("kind") != "score" and r["label"] != -1 and _gt(r) not in (None, -1)]
    acc = (f"{sum(a == b for a, b in judged) / len(judged):.1%} of {len(judged)} labelled pairs"
           if judged else "n/a (no ground truth)")
    goals = sorted({r.get("goal", "") for r in rows})
    models = sorted({r.get("model", "") for r in rows})
    head = (f"<h1>{html.escape(title)}</h1><p>{len(rows)} queries; goal: "
            f"{html.escape('; '.join(goals))}; model: {html.escape(', '.join(models))}</p>"
            f"<p>labels: {html.escape(str(dict(labels)))}; reasons: "
            f"{html.escape(str(dict(reasons)))}; accuracy vs ground truth: {acc}</p>")
    table = ("<table><tr><th>#</th><th>Image 1</th><th>Image 2</th><th>VLM label</th>"
             "<th>ground truth</th><th>analysis</th><th>labelling reply</th><th>tokens in/out"
             "<br>latency</th></tr>" + "".join(_row_html(i, r, image) for i, r in enumerate(rows))
             + "</table>")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(f"<!doctype html><html><head><meta charset='utf-8'><title>"
                   f"{html.escape(title)}</title><style>{CSS}</style></head><body>{head}{table}"
                   "</body></html>")
    return out


def report_from_cache(cache: LabelCache, path: str | os.PathLike, limit: int | None = None,
                      goal: str | None = None) -> Path:
    """The report for a cache's records (the newest ``limit`` of them)."""
    import dataclasses

    rows = [dataclasses.asdict(r) for r in cache.records(goal=goal)]
    rows = rows[-limit:] if limit else rows
    return write_report(path, rows, lambda sha: cache.get_image(sha) if sha else None)


def report_from_dataset(folder: str | os.PathLike, path: str | os.PathLike) -> Path:
    """The report for a label set written by ``export_dataset`` / ``save_label_set``."""
    root = Path(folder)

    def image(rel: str | None) -> Image | None:
        if not rel or not (root / rel).exists():
            return None
        return Image((root / rel).read_bytes(), "image/jpeg" if rel.endswith(".jpg") else "image/png")

    return write_report(path, read_rows(root), image, title=f"VLM labels: {root.name}")
