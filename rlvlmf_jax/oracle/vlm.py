"""The VLM preference oracle: the paper's prompts over HTTP, cached, bounded, budgeted.

``VLMOracle(config, goal)`` implements the ``Oracle`` interface. A batch of pairs fans
out over ``max_in_flight`` worker threads; each worker runs one pair's whole query
(analysis call, then labelling call) so at most ``max_in_flight`` HTTP requests are open
at once. For every pair the order of work is:

1. cache lookup by ``pair_key`` -- a hit costs nothing and sends nothing;
2. budget reservation -- past ``max_queries`` the pair is -1 ("budget"), unsent;
3. the calls, each first looked up in the call cache (a paid analysis survives a
   failed labelling call), then sent through ``Transport`` (rate limit, retries);
4. the answer is parsed and the record committed to the cache *before* it is returned.

A 401/403/404 on any call stops the oracle: the batch's future raises
``FatalOracleError`` and every queued pair returns without sending anything. So do
``max_failures_in_a_row`` queries in a row that got no answer (a dead server).
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import dataclasses
import json
import logging
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rlvlmf_jax.oracle import prompts
from rlvlmf_jax.oracle.base import NO_PREFERENCE, LabelBatch, PairBatch, Reason, ScoreBatch
from rlvlmf_jax.oracle.cache import LabelCache, LabelRecord, call_key, image_hash, pair_key
from rlvlmf_jax.oracle.config import OracleConfig, resolve_api_key
from rlvlmf_jax.oracle.fanout import Batch
from rlvlmf_jax.oracle.parse import failure_reason, parse_label, parse_score
from rlvlmf_jax.oracle.protocols import protocol_for
from rlvlmf_jax.oracle.transport import (
    Counters, FatalOracleError, RateLimiter, RequestRejected, RetriesExhausted, RetryPolicy,
    Secret, Transport,
)

log = logging.getLogger("rlvlmf_jax.oracle")
_FLIP = {0: 1, 1: 0, -1: -1}


@dataclass(frozen=True)
class PairResult:
    """One pair's (or one scored image's) outcome."""

    label: int  # -1, 0, 1
    reason: str  # a Reason code
    analysis: str | None = None  # stage-1 text (or the single-stage reply)
    answer: str | None = None  # stage-2 text (labelling reply)
    score: float | None = None  # VLM-Score only
    cached: bool = False  # answered from the label cache
    record: LabelRecord | None = None  # what was committed (None if nothing was)


def _float(x) -> float | None:
    return None if x is None else float(x)


def _request_settings(b) -> dict[str, Any]:
    """The backend settings besides model, prompt and image size/format that change an
    answer, for ``pair_key``: the endpoint, the token cap, the temperature and the image
    encoding options (JPEG quality only where JPEG is sent)."""
    return {"base_url": b.base_url.rstrip("/"), "max_tokens": b.max_tokens,
            "max_tokens_field": b.max_tokens_field, "temperature": b.temperature,
            "image_detail": b.image_detail,
            "jpeg_quality": b.jpeg_quality if b.image_format == "jpeg" else None}


class VLMOracle:
    """Labels image pairs by asking a vision-language model (see module docstring)."""

    def __init__(self, config: OracleConfig, goal: str, cache: LabelCache | None = None):
        self.config, self.goal = config, goal
        b = config.backend
        self.protocol = protocol_for(b)
        self._secret = Secret(resolve_api_key(b))
        self.transport = Transport(
            name=f"{b.name} ({b.protocol})",
            secret=self._secret,
            policy=RetryPolicy(config.max_retries, config.backoff_base_s, config.backoff_max_s,
                               config.jitter, config.max_retry_after_s),
            limiter=RateLimiter(config.requests_per_minute),
            timeout=(config.connect_timeout_s, config.timeout_s),
            seed=config.seed,
            base_url=b.base_url,
        )
        self._owns_cache = cache is None and config.cache_path is not None
        self.cache = cache or (LabelCache(config.cache_path, config.store_images,
                                          config.cache_sync) if config.cache_path else None)
        self.template = prompts.template_id(config.prompt)
        self.label_model = b.label_model or b.model
        self.wire = f"{b.image_format}@{b.image_size or 'native'}"
        self.request = _request_settings(b)
        self.counters = Counters()
        self._pool = cf.ThreadPoolExecutor(config.max_in_flight, thread_name_prefix="vlm-oracle")
        self._budget_lock = threading.Lock()
        self._queries = 0
        self._sessions = 0
        self._fatal: FatalOracleError | None = None
        self._failures_in_a_row = 0
        self._failures_lock = threading.Lock()
        self._closing = False
        self._batches: list[Batch] = []
        self._batches_lock = threading.Lock()
        self._memo: collections.OrderedDict[str, prompts.Image] = collections.OrderedDict()
        self._memo_lock = threading.Lock()

    # ------------------------------------------------------------- public API
    def label(self, pairs: PairBatch) -> LabelBatch:
        """Labels every pair; raises only FatalOracleError (bad key/model/URL)."""
        return self.submit(pairs).result()

    def submit(self, pairs: PairBatch) -> cf.Future[LabelBatch]:
        """Starts labelling in the background; the future holds the LabelBatch."""
        pairs = PairBatch(*(None if x is None else np.asarray(x) for x in pairs)).validate()
        pa, pb = pairs.progress_a, pairs.progress_b
        jobs = [
            (self._pair_job, pairs.images_a[i], pairs.images_b[i],
             None if pa is None else float(pa[i]), None if pb is None else float(pb[i]))
            for i in range(len(pairs))
        ]
        return self._fan_out(jobs, lambda rs: LabelBatch(
            np.array([r.label for r in rs], np.int8), tuple(r.reason for r in rs),
            tuple(r.analysis or "" for r in rs)))

    def score(self, images: np.ndarray, progress: np.ndarray | None = None) -> ScoreBatch:
        """The VLM-Score baseline: a score in [0, 1] per image (NaN where none)."""
        images = np.asarray(images)
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must be uint8 [N, H, W, 3], got {images.dtype} {images.shape}")
        if self.config.prompt != "score":
            raise ValueError("score() needs an oracle configured with prompt='score'")
        jobs = [(self._query_score, images[i], None if progress is None else float(progress[i]))
                for i in range(images.shape[0])]
        return self._fan_out(jobs, lambda rs: ScoreBatch(
            np.array([np.nan if r.score is None else r.score for r in rs], np.float32),
            tuple(r.reason for r in rs), tuple(r.analysis or "" for r in rs))).result()

    def query_pair(self, image_a: np.ndarray, image_b: np.ndarray,
                   progress_a: float | None = None, progress_b: float | None = None) -> PairResult:
        """One pair, synchronously, with the texts (for the CLI and notebooks)."""
        return self._pair_job(np.asarray(image_a), np.asarray(image_b), progress_a, progress_b)

    def stats(self) -> dict[str, float]:
        """Cumulative counters: pairs, cache hits, queries, HTTP calls, retries, tokens, cost."""
        return {**self.counters.snapshot(), **self.transport.counters.snapshot()}

    @property
    def queries_left(self) -> int | None:
        cap = self.config.max_queries
        return None if cap is None else max(0, cap - self._queries)

    def close(self) -> None:
        """Stops the workers; sessions still queued fail instead of hanging their callers."""
        self._closing = True
        self._pool.shutdown(wait=True, cancel_futures=True)
        with self._batches_lock:
            for batch in self._batches:
                batch.cancel("the oracle was closed before labelling finished")
        self.transport.close()
        if self._owns_cache and self.cache is not None:
            self.cache.close()

    def __enter__(self) -> VLMOracle:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        b = self.config.backend
        return f"VLMOracle(backend={b.name!r}, model={b.model!r}, prompt={self.config.prompt!r})"

    # ----------------------------------------------------------- batch plumbing
    def _fan_out(self, jobs: list[tuple], assemble) -> cf.Future:
        """Runs one session's jobs on the pool (see ``fanout.Batch``) and logs it."""
        if self._fatal is not None:
            out: cf.Future = cf.Future()
            out.set_exception(self._fatal)
            return out
        before, start = self.stats(), time.monotonic()

        def logged(batch) -> None:
            try:
                self._log_session(before, time.monotonic() - start, len(jobs), batch.reasons)
            except Exception as err:  # noqa: BLE001 - e.g. log_path unwritable: keep the labels
                self.counters.add("session_log_errors")
                log.warning("oracle session log not written (%s: %s); the labels are "
                            "delivered anyway", type(err).__name__, err)

        batch = Batch(jobs, assemble, logged)
        with self._batches_lock:
            self._batches = [b for b in self._batches if not b.done] + [batch]
        return batch.start(self._pool, self.config.max_in_flight)

    def _log_session(self, before: dict, elapsed: float, n: int, reasons: tuple[str, ...]) -> None:
        with self._budget_lock:
            self._sessions += 1
            session = self._sessions
        now = self.stats()
        delta = {k: round(v - before.get(k, 0), 6) for k, v in now.items() if v != before.get(k, 0)}
        counts: dict[str, int] = {}
        for r in reasons:
            counts[r] = counts.get(r, 0) + 1
        b = self.config.backend
        line = {"time": time.time(), "session": session, "backend": b.name,
                "model": b.model, "label_model": self.label_model, "prompt": self.config.prompt,
                "pairs": n, "elapsed_s": round(elapsed, 3), "reasons": counts, **delta,
                "total_queries": self._queries, "total_cost_usd": round(now.get("cost_usd", 0), 6)}
        log.info("oracle session %d: %s", session, json.dumps(line))
        if self.config.log_path:
            path = Path(self.config.log_path)
            path.parent.mkdir(parents=True, exist_ok=True)
            with path.open("a") as f:
                f.write(json.dumps(line) + "\n")

    # --------------------------------------------------------------- the work
    def _check_fatal(self) -> None:
        if self._fatal is not None:
            raise self._fatal
        if self._closing:
            raise RuntimeError("the oracle was closed before labelling finished")

    def _reserve(self) -> bool:
        with self._budget_lock:
            if self.config.max_queries is not None and self._queries >= self.config.max_queries:
                return False
            self._queries += 1
        self.counters.add("queries")
        return True

    def _encode(self, sha: str, image: np.ndarray) -> prompts.Image:
        """Encodes an image once: PNG encoding holds the GIL for milliseconds, and the
        same frame often appears in several pairs (and twice with the order swap)."""
        with self._memo_lock:
            hit = self._memo.get(sha)
            if hit is not None:
                self._memo.move_to_end(sha)
                return hit
        b = self.config.backend
        img = prompts.encode_image(image, b.image_size, b.image_format, b.jpeg_quality)
        with self._memo_lock:
            self._memo[sha] = img
            if len(self._memo) > 512:
                self._memo.popitem(last=False)
        return img

    def _call(self, model: str, parts: list, stage: str, final: bool = False) -> dict[str, Any]:
        """One HTTP call (or its cached reply), as the dict stored in ``responses``.

        The reply is committed to the call cache at once, unless ``final``: the last call
        of a query is committed together with the label (one fsync instead of two).
        """
        body = json.dumps(self.protocol.body(model, parts)).encode()  # serialised once
        url = self.protocol.url(model)
        key = call_key(model, body, url)
        hit = self.cache.get_call(key) if self.cache is not None else None
        if hit is not None:
            self.counters.add("call_cache_hits")
            return {"stage": stage, "model": model, **hit, "cached": True}
        self._check_fatal()
        try:
            (comp, raw), latency = self.transport.post(
                url, self.protocol.headers(self._secret.reveal()), body,
                lambda payload: (self.protocol.parse(payload), payload))
        except FatalOracleError as err:
            self._fatal = self._fatal or err
            raise
        self.counters.add("tokens_in", comp.tokens_in)
        self.counters.add("tokens_out", comp.tokens_out)
        price = self.config.price_of(model)
        if price is None:
            self.counters.add("calls_without_price")
        else:
            cost = comp.tokens_in * price.input_per_mtok / 1e6
            self.counters.add("cost_usd", cost + comp.tokens_out * price.output_per_mtok / 1e6)
        out = {"stage": stage, "model": model, "text": comp.text, "finish": comp.finish,
               "tokens_in": comp.tokens_in, "tokens_out": comp.tokens_out,
               "latency_s": round(latency, 4), "cached": False}
        if self.cache is not None:
            row = self.cache.call_row(key, model, comp.text, comp.finish, comp.tokens_in,
                                      comp.tokens_out, latency, raw)
            if final:
                out["_row"] = row
            else:
                self._store(self.cache.put_rows, [row])
        return out

    def _cost(self, calls: list[dict]) -> float | None:
        total = 0.0
        for c in calls:
            price = self.config.price_of(c["model"])
            if price is None:
                return None
            total += (c["tokens_in"] * price.input_per_mtok
                      + c["tokens_out"] * price.output_per_mtok) / 1e6
        return total

    def _pair_job(self, a, b, pa, pb) -> PairResult:
        self.counters.add("pairs")
        first = self._query_pair(a, b, pa, pb)
        if not self.config.order_swap:
            return first
        second = self._query_pair(b, a, pb, pa)
        for r in (first, second):
            if r.reason not in (Reason.OK, Reason.NO_PREFERENCE):
                return dataclasses.replace(r, label=NO_PREFERENCE)
        if first.label == _FLIP[second.label]:
            return first
        self.counters.add("swap_inconsistent")
        return dataclasses.replace(first, label=NO_PREFERENCE, reason=Reason.INCONSISTENT)

    def _query_pair(self, a, b, pa, pb) -> PairResult:
        cfg = self.config
        sha_a, sha_b = image_hash(a), image_hash(b)
        key = pair_key(kind="preference", template=self.template, goal=self.goal,
                       model=cfg.backend.model,
                       label_model=self.label_model if cfg.prompt == "two_stage" else None,
                       image_a=sha_a, image_b=sha_b, wire=self.wire, request=self.request)
        return self._query(key, {sha_a: a, sha_b: b}, pa, pb, self._ask_pair)

    def _query_score(self, image, progress) -> PairResult:
        self.counters.add("pairs")
        sha = image_hash(image)
        key = pair_key(kind="score", template=self.template, goal=self.goal,
                       model=self.config.backend.model, label_model=self.label_model,
                       image_a=sha, image_b=None, wire=self.wire, request=self.request)
        return self._query(key, {sha: image}, progress, None, self._ask_score)

    def _query(self, key: str, arrays: dict, pa, pb, ask) -> PairResult:
        """Cache, budget, ask, commit: the steps every query shares."""
        self._check_fatal()
        if self.cache is not None:
            rec = self.cache.get(key)
            if rec is not None:
                self.counters.add("cache_hits")
                self.counters.add(f"reason/{rec.reason}")
                return self._result(rec, cached=True)
        if not self._reserve():
            self.counters.add(f"reason/{Reason.BUDGET}")
            return PairResult(NO_PREFERENCE, Reason.BUDGET)
        images = {sha: self._encode(sha, arr) for sha, arr in arrays.items()}
        calls: list[dict] = []
        try:
            label, score, reason = ask(list(images.values()), calls)
            rows = [c.pop("_row") for c in calls if "_row" in c]
        except (RetriesExhausted, RequestRejected) as err:
            log.warning("%s", err)
            reason = Reason.HTTP_ERROR if isinstance(err, RetriesExhausted) else Reason.REJECTED
            self.counters.add(f"reason/{reason}")
            self._count_failure(err)
            return PairResult(NO_PREFERENCE, reason, *self._texts(calls))
        self._count_failure(None)
        shas = list(images)
        rec = LabelRecord(
            key=key, kind="score" if ask == self._ask_score else "preference", label=label,
            score=score, reason=reason, goal=self.goal, template=self.template,
            model=self.config.backend.model, label_model=self.label_model if len(calls) > 1 else None,
            image_a=shas[0], image_b=shas[1] if len(shas) > 1 else None,
            analysis=calls[0]["text"] if calls else None, responses=calls,
            latency_s=round(sum(c.get("latency_s") or 0 for c in calls), 4),
            tokens_in=sum(c["tokens_in"] for c in calls),
            tokens_out=sum(c["tokens_out"] for c in calls), cost=self._cost(calls),
            progress_a=_float(pa), progress_b=_float(pb), created=time.time())
        # committed before anyone sees the label; a commit that fails leaves it uncached
        committed = self.cache is None or self._store(self.cache.put, rec, images, rows)
        self.counters.add(f"reason/{reason}")
        result = self._result(rec, cached=False)
        return result if committed else dataclasses.replace(result, record=None)

    def _store(self, put, *args) -> bool:
        """Commits to the cache; a failed commit (locked past 30 s, disk full) is logged and
        counted (``cache_errors``), and the paid answer is used uncached, not lost."""
        try:
            put(*args)
            return True
        except sqlite3.Error as err:
            self.counters.add("cache_errors")
            log.warning("label cache %s: commit failed (%s: %s); the answer is used uncached",
                        self.cache.path, type(err).__name__, err)
            return False

    def _count_failure(self, err: Exception | None) -> None:
        """Counts a query that got no answer (``err``) or resets the count (None); past
        ``max_failures_in_a_row`` the oracle stops, and this query's batch fails."""
        limit = self.config.max_failures_in_a_row
        with self._failures_lock:
            self._failures_in_a_row = 0 if err is None else self._failures_in_a_row + 1
            if err is None or not limit or self._failures_in_a_row < limit:
                return
            self._fatal = self._fatal or FatalOracleError(
                f"{err} -- {self._failures_in_a_row} queries in a row got no answer, so the "
                f"oracle stopped rather than spend the label budget on them; is "
                f"{self.config.backend.base_url} up? (max_failures_in_a_row: 0 never stops)")
        self._check_fatal()

    @staticmethod
    def _texts(calls: list[dict]) -> tuple[str | None, str | None]:
        texts = [c["text"] for c in calls]
        return (texts[0] if texts else None, texts[1] if len(texts) > 1 else None)

    @classmethod
    def _result(cls, rec: LabelRecord, cached: bool) -> PairResult:
        analysis, answer = cls._texts(rec.responses)
        return PairResult(rec.label, rec.reason, analysis, answer, rec.score, cached, rec)

    def _ask_pair(self, images: list, calls: list) -> tuple[int, None, str]:
        cfg, goal = self.config, self.goal
        img_a, img_b = images if len(images) == 2 else (images[0], images[0])
        if cfg.prompt == "single_stage":
            calls.append(self._call(cfg.backend.model,
                                    prompts.single_stage_parts(goal, img_a, img_b), "single",
                                    final=True))
            label, reason = parse_label(calls[-1]["text"], calls[-1]["finish"])
            return label, None, reason
        calls.append(self._call(cfg.backend.model, prompts.analysis_parts(goal, img_a, img_b),
                                "analysis"))
        first = calls[-1]
        if _no_analysis(first):
            return NO_PREFERENCE, None, failure_reason(first["text"], first["finish"])
        calls.append(self._call(self.label_model, [prompts.labeling_text(goal, first["text"])],
                                "labeling", final=True))
        label, reason = parse_label(calls[-1]["text"], calls[-1]["finish"])
        return label, None, reason

    def _ask_score(self, images: list, calls: list) -> tuple[int, float | None, str]:
        goal = self.goal
        calls.append(self._call(self.config.backend.model, prompts.score_parts(goal, images[0]),
                                "analysis"))
        first = calls[-1]
        if _no_analysis(first):
            return NO_PREFERENCE, None, failure_reason(first["text"], first["finish"])
        calls.append(self._call(self.label_model,
                                [prompts.score_labeling_text(goal, first["text"])], "labeling",
                                final=True))
        score, reason = parse_score(calls[-1]["text"], calls[-1]["finish"])
        return NO_PREFERENCE, None if np.isnan(score) else float(score), reason


def _no_analysis(call: dict) -> bool:
    """An analysis stage that gives the labelling stage nothing sound to read: refused,
    empty, or cut by the token limit (a label from half an analysis would be counted as
    an answer; this way it is counted as ``truncated``)."""
    return call["finish"] in ("refusal", "length") or not (call["text"] or "").strip()
