"""The label cache: every paid answer is committed to SQLite before anyone uses it.

Three tables in one file (WAL mode, ``synchronous=FULL``, so a SIGKILL or power loss
after ``put`` returns cannot lose the row):

* ``labels`` -- one row per queried pair (or scored image), keyed by ``pair_key``: a
  hash of both images' pixel bytes, the prompt template, the goal and the model(s).
  It holds the label, the reason, the analysis text, the raw replies, latency, tokens
  and cost, and the ground truth the caller passed (for reports; not part of the key).
* ``calls`` -- one row per successful HTTP call, keyed by a hash of the request body.
  A two-stage query whose labelling call fails after a paid analysis keeps the analysis,
  so the retry pays for the labelling call only.
* ``images`` -- the encoded images exactly as sent, by hash (reports, dataset export).

Several processes may share a cache (WAL readers never block; writers wait up to 30 s).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sqlite3
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rlvlmf_jax.oracle.prompts import Image

SCHEMA = """
CREATE TABLE IF NOT EXISTS labels (
  key TEXT PRIMARY KEY, kind TEXT NOT NULL, label INTEGER NOT NULL, score REAL,
  reason TEXT NOT NULL, goal TEXT NOT NULL, template TEXT NOT NULL, model TEXT NOT NULL,
  label_model TEXT, image_a TEXT NOT NULL, image_b TEXT, analysis TEXT,
  responses TEXT NOT NULL, latency_s REAL, tokens_in INTEGER, tokens_out INTEGER,
  cost REAL, progress_a REAL, progress_b REAL, created REAL NOT NULL);
CREATE TABLE IF NOT EXISTS calls (
  key TEXT PRIMARY KEY, model TEXT NOT NULL, text TEXT, finish TEXT,
  tokens_in INTEGER, tokens_out INTEGER, latency_s REAL, raw TEXT, created REAL NOT NULL);
CREATE TABLE IF NOT EXISTS images (sha TEXT PRIMARY KEY, mime TEXT NOT NULL, data BLOB NOT NULL);
"""


def image_hash(image: np.ndarray) -> str:
    """Hash of an image's pixels and shape (what the caller gave, before resizing)."""
    arr = np.ascontiguousarray(image, dtype=np.uint8)
    h = hashlib.sha256(repr(arr.shape).encode())
    h.update(arr.tobytes())
    return h.hexdigest()


def pair_key(*, kind: str, template: str, goal: str, model: str, label_model: str | None,
             image_a: str, image_b: str | None, wire: str) -> str:
    """Cache key of one query. ``wire`` names the image size/format sent (e.g. "png@300")."""
    fields = [kind, template, goal, model, label_model or "", image_a, image_b or "", wire]
    return hashlib.sha256(json.dumps(fields).encode()).hexdigest()


def call_key(model: str, body: dict) -> str:
    """Cache key of one HTTP call: its model and exact JSON body (which holds no secret)."""
    return hashlib.sha256((model + "\x1f" + json.dumps(body, sort_keys=True)).encode()).hexdigest()


@dataclass(frozen=True)
class LabelRecord:
    """One answered query, as stored."""

    key: str
    kind: str  # "preference" or "score"
    label: int  # -1, 0, 1 (preference); -1 for score rows
    score: float | None  # VLM-Score answer in [0, 1], or None
    reason: str
    goal: str
    template: str
    model: str
    label_model: str | None
    image_a: str  # image hash (the images table holds the bytes, if stored)
    image_b: str | None
    analysis: str | None
    responses: list  # one dict per call: stage, model, text, finish, tokens, latency
    latency_s: float
    tokens_in: int
    tokens_out: int
    cost: float | None
    progress_a: float | None = None
    progress_b: float | None = None
    created: float = 0.0


_COLUMNS = [f.name for f in dataclasses.fields(LabelRecord)]


class LabelCache:
    """A thread-safe handle on one cache file."""

    def __init__(self, path: str | Path, store_images: bool = True):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.store_images = store_images
        self._lock = threading.Lock()
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None,
                                   timeout=30.0)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(SCHEMA)

    # ------------------------------------------------------------------ labels
    def get(self, key: str) -> LabelRecord | None:
        with self._lock:
            row = self._db.execute(
                f"SELECT {', '.join(_COLUMNS)} FROM labels WHERE key = ?", (key,)
            ).fetchone()
        return self._record(row) if row else None

    def put(self, record: LabelRecord, images: dict[str, Image] | None = None) -> None:
        """Commits the record (and its images) in one transaction; durable on return."""
        values = dataclasses.asdict(record)
        values["responses"] = json.dumps(record.responses)
        values["created"] = record.created or time.time()
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                if self.store_images:
                    for sha, img in (images or {}).items():
                        self._db.execute("INSERT OR IGNORE INTO images VALUES (?, ?, ?)",
                                         (sha, img.mime, img.data))
                marks = ", ".join("?" * len(_COLUMNS))
                self._db.execute(f"INSERT OR REPLACE INTO labels ({', '.join(_COLUMNS)}) "
                                 f"VALUES ({marks})", [values[c] for c in _COLUMNS])
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    def records(self, kind: str | None = None, goal: str | None = None,
                model: str | None = None) -> Iterator[LabelRecord]:
        """All records, oldest first, optionally filtered."""
        where, args = [], []
        for col, val in (("kind", kind), ("goal", goal), ("model", model)):
            if val is not None:
                where.append(f"{col} = ?")
                args.append(val)
        sql = f"SELECT {', '.join(_COLUMNS)} FROM labels"
        if where:
            sql += " WHERE " + " AND ".join(where)
        with self._lock:
            rows = self._db.execute(sql + " ORDER BY created, rowid", args).fetchall()
        return (self._record(r) for r in rows)

    def __len__(self) -> int:
        with self._lock:
            return int(self._db.execute("SELECT COUNT(*) FROM labels").fetchone()[0])

    @staticmethod
    def _record(row) -> LabelRecord:
        values = dict(zip(_COLUMNS, row))
        values["responses"] = json.loads(values["responses"])
        return LabelRecord(**values)

    # ------------------------------------------------------------------- calls
    def get_call(self, key: str) -> dict | None:
        with self._lock:
            row = self._db.execute(
                "SELECT text, finish, tokens_in, tokens_out, latency_s FROM calls WHERE key = ?",
                (key,),
            ).fetchone()
        if row is None:
            return None
        return dict(zip(("text", "finish", "tokens_in", "tokens_out", "latency_s"), row))

    def put_call(self, key: str, model: str, text: str | None, finish: str | None,
                 tokens_in: int, tokens_out: int, latency_s: float, raw: object) -> None:
        with self._lock:
            self._db.execute(
                "INSERT OR REPLACE INTO calls VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (key, model, text, finish, tokens_in, tokens_out, latency_s, json.dumps(raw),
                 time.time()),
            )

    # ------------------------------------------------------------------ images
    def get_image(self, sha: str) -> Image | None:
        with self._lock:
            row = self._db.execute("SELECT data, mime FROM images WHERE sha = ?", (sha,)).fetchone()
        return Image(bytes(row[0]), row[1]) if row else None

    def put_images(self, images: dict[str, Image]) -> None:
        with self._lock:
            self._db.executemany("INSERT OR IGNORE INTO images VALUES (?, ?, ?)",
                                 [(s, i.mime, i.data) for s, i in images.items()])

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> LabelCache:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
