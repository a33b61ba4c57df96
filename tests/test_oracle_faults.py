"""The oracle against a real loopback server that misbehaves the ways real APIs do."""

import concurrent.futures as cf
import dataclasses
import json
import logging
import socket
import sqlite3
import time
import traceback
import types

import numpy as np
import pytest

from rlvlmf_jax.oracle.base import PairBatch
from rlvlmf_jax.oracle.cache import LabelCache
from rlvlmf_jax.oracle.config import BackendConfig, ModelPrice, OracleConfig
from rlvlmf_jax.oracle.dataset import export_dataset
from rlvlmf_jax.oracle.fanout import Batch
from rlvlmf_jax.oracle.mock_server import MockConfig, MockVLMServer
from rlvlmf_jax.oracle.report import report_from_cache
from rlvlmf_jax.oracle.transport import FatalOracleError
from rlvlmf_jax.oracle.vlm import VLMOracle

KEY = "sk-SECRET-do-not-leak-7f3a9c"
GOAL = "to open the drawer"
GAUNTLET = ("429", "500", "503", "hang", "reset", "badjson", "empty")


def make_pairs(n=10, seed=0, size=16):
    """Pairs whose brightness differs, so the mock's "brighter" rule fixes each label."""
    rng = np.random.default_rng(seed)
    base_a, base_b = rng.permutation(n) * 20 + 10, rng.permutation(n) * 20 + 15
    noise = rng.integers(0, 4, (2, n, size, size, 3))
    a = (base_a[:, None, None, None] + noise[0]).astype(np.uint8)
    b = (base_b[:, None, None, None] + noise[1]).astype(np.uint8)
    expected = (b.reshape(n, -1).mean(1) > a.reshape(n, -1).mean(1)).astype(np.int8)
    return PairBatch(a, b, base_a / 200.0, base_b / 200.0), expected


@pytest.fixture
def server():
    srv = MockVLMServer(MockConfig(answer="brighter", retry_after_s=0.2, hang_s=1.5,
                                   api_key=KEY)).start()
    yield srv
    srv.stop()


def make_oracle(srv, protocol, monkeypatch, run_dir=None, key=KEY, backend=None, **kw):
    monkeypatch.setenv("FAULT_TEST_KEY", key)
    url = srv.gemini_url if protocol == "gemini" else srv.openai_url
    backend = BackendConfig(**{"name": f"mock-{protocol}", "protocol": protocol, "base_url": url,
                               "model": "mock-vlm", "api_key_env": "FAULT_TEST_KEY",
                               **(backend or {})})
    settings = dict(timeout_s=0.5, connect_timeout_s=1.0, backoff_base_s=0.01,
                    backoff_max_s=0.05, max_in_flight=4, seed=0,
                    prices=(ModelPrice("mock-vlm", 1.0, 2.0),))
    if run_dir is not None:
        settings.update(cache_path=str(run_dir / "labels.sqlite"),
                        log_path=str(run_dir / "oracle.jsonl"))
    settings.update(kw)
    return VLMOracle(OracleConfig(backend=backend, **settings), GOAL)


@pytest.mark.parametrize("protocol", ["openai", "gemini"])
def test_gauntlet_then_free_rerun(server, monkeypatch, tmp_path, caplog, protocol):
    caplog.set_level(logging.DEBUG)
    pairs, expected = make_pairs()
    server.inject(*GAUNTLET)
    with make_oracle(server, protocol, monkeypatch, tmp_path) as oracle:
        out = oracle.label(pairs)
        stats = oracle.stats()
    np.testing.assert_array_equal(out.labels, expected)
    assert out.reasons == ("ok",) * 10
    assert stats["retries"] == len(GAUNTLET)  # one retry per injected fault, no more
    assert server.counts["requests"] == 20 + len(GAUNTLET)  # 2 calls per pair + the failures
    assert stats["timeouts"] + stats["connection_errors"] == 2 and stats["bad_replies"] == 2
    assert stats["tokens_in"] > 0 and stats["cost_usd"] > 0

    with LabelCache(tmp_path / "labels.sqlite") as cache:  # every answer committed
        records = list(cache.records())
        assert sorted(r.label for r in records) == sorted(expected.tolist())
        assert all(len(r.responses) == 2 and r.responses[1]["text"] for r in records)
        assert all(cache.get_image(r.image_a) is not None for r in records)
        export_dataset(cache, tmp_path / "dataset")
        report_from_cache(cache, tmp_path / "report.html")
    session = json.loads((tmp_path / "oracle.jsonl").read_text().splitlines()[-1])
    assert session["pairs"] == 10 and session["retries"] == len(GAUNTLET)
    assert session["cost_usd"] > 0 and session["reasons"] == {"ok": 10}

    before = server.counts["requests"]
    with make_oracle(server, protocol, monkeypatch, tmp_path) as again:
        np.testing.assert_array_equal(again.label(pairs).labels, expected)
        assert again.stats().get("http_calls", 0) == 0 and again.stats()["cache_hits"] == 10
    assert server.counts["requests"] == before  # the second run sent nothing

    for path in tmp_path.rglob("*"):  # the key is nowhere in the run directory ...
        if path.is_file():
            assert KEY.encode() not in path.read_bytes(), path
    assert KEY not in caplog.text  # ... nor in any log line (urllib3's included)
    assert KEY not in repr(vars(oracle)) + repr(vars(oracle.transport))


@pytest.mark.parametrize("protocol", ["openai", "gemini"])
def test_bad_key_fails_fast_without_leaking(server, monkeypatch, caplog, protocol):
    caplog.set_level(logging.DEBUG)
    wrong = "sk-WRONG-key-also-secret-123"
    pairs, _ = make_pairs(12)
    oracle = make_oracle(server, protocol, monkeypatch, key=wrong, max_retries=5)
    start = time.monotonic()
    with pytest.raises(FatalOracleError) as info:
        oracle.label(pairs)
    assert time.monotonic() - start < 2.0
    assert server.counts["requests"] <= 4  # at most the requests already in flight
    assert oracle.stats().get("retries", 0) == 0
    text = "".join(traceback.format_exception(info.value)) + repr(info.value)
    assert "\n" not in str(info.value) and ("401" in str(info.value) or "API key" in str(info.value))
    for secret in (wrong, KEY):
        assert secret not in text and secret not in caplog.text
    sent = server.counts["requests"]
    with pytest.raises(FatalOracleError):  # stays stopped, sends nothing more
        oracle.label(pairs)
    assert server.counts["requests"] == sent
    oracle.close()


@pytest.mark.parametrize("fault", ["403", "404"])
def test_forbidden_or_missing_model_is_fatal(server, monkeypatch, fault):
    server.inject(fault)
    pairs, _ = make_pairs(1)
    with make_oracle(server, "openai", monkeypatch, max_in_flight=1) as oracle:
        with pytest.raises(FatalOracleError, match=fault):
            oracle.label(pairs)
    assert server.counts["requests"] == 1


def test_retries_exhausted_is_minus_one_and_not_cached(server, monkeypatch, tmp_path):
    pairs, expected = make_pairs(1)
    server.inject("503", "503", "503")
    with make_oracle(server, "openai", monkeypatch, tmp_path, max_retries=2) as oracle:
        out = oracle.label(pairs)
        assert out.labels.tolist() == [-1] and out.reasons == ("http_error",)
        assert oracle.stats()["retries"] == 2
    with LabelCache(tmp_path / "labels.sqlite") as cache:
        assert len(cache) == 0  # a failure is not an answer: the next run asks again
    with make_oracle(server, "openai", monkeypatch, tmp_path) as oracle:
        assert oracle.label(pairs).labels.tolist() == expected.tolist()


def test_rejected_request_skips_one_pair(server, monkeypatch):
    pairs, expected = make_pairs(3)
    server.inject("400")
    with make_oracle(server, "openai", monkeypatch, max_in_flight=1, prompt="single_stage") as o:
        out = o.label(pairs)
        assert o.stats().get("retries", 0) == 0
    assert out.reasons == ("rejected", "ok", "ok")
    assert out.labels.tolist() == [-1, *expected[1:].tolist()]


def test_a_dead_server_stops_the_oracle_instead_of_spending_the_budget(monkeypatch):
    """Nothing listens on the URL: after ``max_failures_in_a_row`` queries with no
    answer the oracle stops with one line naming the URL, and sends nothing more."""
    with socket.socket() as sock:  # a port nothing listens on: connections are refused
        sock.bind(("127.0.0.1", 0))
        url = f"http://127.0.0.1:{sock.getsockname()[1]}/v1"
    srv = types.SimpleNamespace(openai_url=url)
    pairs, _ = make_pairs(12)
    oracle = make_oracle(srv, "openai", monkeypatch, max_retries=1, max_in_flight=2,
                         max_failures_in_a_row=3)
    with pytest.raises(FatalOracleError) as info:
        oracle.label(pairs)
    message = str(info.value)
    assert "\n" not in message and "3 queries in a row" in message and srv.openai_url in message
    assert "connection failed" in message
    stats = oracle.stats()
    assert stats["connection_errors"] <= 2 * (3 + 2)  # 2 attempts x (3 + those in flight)
    assert stats["reason/http_error"] <= 3 + 2
    with pytest.raises(FatalOracleError):  # stays stopped, tries nothing more
        oracle.label(pairs)
    assert oracle.stats()["connection_errors"] == stats["connection_errors"]
    oracle.close()


def test_answered_queries_reset_the_failure_count(server, monkeypatch):
    """Only failures in a row count (an answer resets them); 0 never stops."""
    pairs, expected = make_pairs(2)
    with make_oracle(server, "openai", monkeypatch, max_retries=0, max_in_flight=1,
                     prompt="single_stage", max_failures_in_a_row=2) as oracle:
        server.inject("503")
        assert oracle.label(pairs).reasons == ("http_error", "ok")
        server.inject("503")  # the second failure, but not in a row
        assert oracle.label(make_pairs(1)[0]).reasons == ("http_error",)
        server.inject("503")
        with pytest.raises(FatalOracleError, match="2 queries in a row"):
            oracle.label(make_pairs(1)[0])
    server.inject("503", "503", "503")
    with make_oracle(server, "openai", monkeypatch, max_retries=0, max_in_flight=1,
                     prompt="single_stage", max_failures_in_a_row=0) as oracle:
        assert oracle.label(make_pairs(3)[0]).reasons == ("http_error",) * 3


def test_bad_answers_are_counted_and_cached(server, monkeypatch, tmp_path):
    pairs, expected = make_pairs(4)
    server.inject("refusal", "truncated", "garbage")
    with make_oracle(server, "gemini", monkeypatch, tmp_path, max_in_flight=1,
                     prompt="single_stage") as oracle:
        out = oracle.label(pairs)
        stats = oracle.stats()
    assert out.reasons == ("refusal", "truncated", "unparseable", "ok")
    assert out.labels.tolist() == [-1, -1, -1, int(expected[3])]
    assert stats["reason/refusal"] == stats["reason/truncated"] == stats["reason/unparseable"] == 1
    with LabelCache(tmp_path / "labels.sqlite") as cache:
        assert len(cache) == 4  # paid answers are kept even when they hold no label


def test_retry_after_is_honoured(server, monkeypatch):
    server.config = dataclasses.replace(server.config, retry_after_s=1.0)
    server.inject("429")
    pairs, expected = make_pairs(1)
    with make_oracle(server, "openai", monkeypatch, prompt="single_stage") as oracle:
        start = time.monotonic()
        assert oracle.label(pairs).labels.tolist() == expected.tolist()
        assert time.monotonic() - start >= 1.0  # Retry-After: 1, not the 10 ms backoff


def test_requests_per_minute_and_in_flight_bound(server, monkeypatch):
    pairs, expected = make_pairs(6)
    with make_oracle(server, "openai", monkeypatch, prompt="single_stage", max_in_flight=6,
                     requests_per_minute=600) as oracle:
        start = time.monotonic()
        np.testing.assert_array_equal(oracle.label(pairs).labels, expected)
        assert time.monotonic() - start >= 0.5  # 6 requests at most 10/s: >= 5 gaps of 0.1 s
    server.config = dataclasses.replace(server.config, latency_s=0.15)
    with make_oracle(server, "openai", monkeypatch, prompt="single_stage", max_in_flight=3) as o:
        o.label(make_pairs(9, seed=1)[0])
    assert server.max_in_flight == 3


def test_budget_is_a_hard_cap_and_cache_hits_are_free(server, monkeypatch, tmp_path):
    pairs, expected = make_pairs(5)
    with make_oracle(server, "openai", monkeypatch, tmp_path, prompt="single_stage",
                     max_queries=3, max_in_flight=2) as oracle:
        out = oracle.label(pairs)
        assert oracle.queries_left == 0
    assert sorted(out.reasons) == ["budget", "budget", "ok", "ok", "ok"]
    assert server.counts["requests"] == 3
    done = [i for i, r in enumerate(out.reasons) if r == "ok"]
    with make_oracle(server, "openai", monkeypatch, tmp_path, prompt="single_stage",
                     max_queries=0) as oracle:
        again = oracle.label(pairs)
    assert [again.labels[i] for i in done] == [expected[i] for i in done]
    assert server.counts["requests"] == 3


def test_order_swap_keeps_only_consistent_labels(server, monkeypatch):
    pairs, expected = make_pairs(4)
    with make_oracle(server, "openai", monkeypatch, prompt="single_stage", order_swap=True) as o:
        out = o.label(pairs)
    np.testing.assert_array_equal(out.labels, expected)  # "brighter" is order-consistent
    assert server.counts["requests"] == 8
    server.config = dataclasses.replace(server.config, answer="first")  # position bias
    with make_oracle(server, "openai", monkeypatch, prompt="single_stage", order_swap=True) as o:
        out = o.label(pairs)
    assert out.labels.tolist() == [-1] * 4 and set(out.reasons) == {"inconsistent"}


def test_submit_is_async_and_close_never_strands_a_caller(server, monkeypatch):
    server.config = dataclasses.replace(server.config, latency_s=0.3)
    pairs, expected = make_pairs(4)
    oracle = make_oracle(server, "openai", monkeypatch, prompt="single_stage", max_in_flight=4)
    start = time.monotonic()
    future = oracle.submit(pairs)
    assert time.monotonic() - start < 0.2 and not future.done()  # the caller keeps going
    np.testing.assert_array_equal(future.result(timeout=10).labels, expected)
    pending = oracle.submit(make_pairs(8, seed=3)[0])  # more than one wave, then close
    oracle.close()
    with pytest.raises(RuntimeError, match="closed"):
        pending.result(timeout=10)


def test_a_failing_completion_callback_still_settles_the_batch():
    def boom(_):
        raise OSError("log file not writable")

    with cf.ThreadPoolExecutor(2) as pool:
        jobs = [(lambda x: x * 2, i) for i in range(5)]
        assert Batch(jobs, sum, boom).start(pool, 2).result(timeout=5) == 20  # delivered
        broken = Batch(jobs, lambda rs: 1 / 0).start(pool, 2)
        with pytest.raises(ZeroDivisionError):  # a result that cannot be assembled is raised
            broken.result(timeout=5)


def test_an_unwritable_session_log_still_delivers_the_labels(server, monkeypatch, tmp_path, caplog):
    pairs, expected = make_pairs(3)
    with make_oracle(server, "openai", monkeypatch, log_path=str(tmp_path)) as oracle:  # a dir
        out = oracle.submit(pairs).result(timeout=10)
        assert oracle.stats()["session_log_errors"] == 1
    np.testing.assert_array_equal(out.labels, expected)
    assert out.reasons == ("ok",) * 3
    assert "session log not written (IsADirectoryError" in caplog.text


def test_settings_that_change_the_answer_are_in_the_cache_key(server, monkeypatch, tmp_path):
    pairs, expected = make_pairs(1)
    other_host = server.openai_url.replace("127.0.0.1", "localhost")
    variants = [{}, {"max_tokens": 512}, {"max_tokens_field": "max_completion_tokens"},
                {"temperature": 0.7}, {"image_detail": "low"}, {"base_url": other_host},
                {"image_format": "jpeg"}, {"image_format": "jpeg", "jpeg_quality": 50}]
    for i, backend in enumerate(variants + [{}, {"base_url": server.openai_url + "/"}]):
        with make_oracle(server, "openai", monkeypatch, tmp_path, backend=backend,
                         prompt="single_stage") as oracle:
            assert oracle.label(pairs).labels.tolist() == expected.tolist()
        asked = min(i + 1, len(variants))  # each variant asks once; the base again does not
        assert server.counts["requests"] == asked, backend
    with LabelCache(tmp_path / "labels.sqlite") as cache:
        assert len(cache) == len(variants)


def test_an_analysis_cut_by_the_token_limit_is_counted_not_labelled(server, monkeypatch):
    """Two-stage prompting: an analysis that hit max_tokens is a counted ``truncated``
    answer; its labelling stage is not asked to read half an analysis."""
    pairs, _ = make_pairs(2)
    server.inject("truncated")  # the first request: pair 0's analysis
    with make_oracle(server, "openai", monkeypatch, max_in_flight=1,
                     prompt="two_stage") as oracle:
        out = oracle.label(pairs)
        stats = oracle.stats()
    assert out.reasons == ("truncated", "ok") and out.labels[0] == -1
    assert server.counts["requests"] == 3  # pair 0: the analysis only; pair 1: both stages
    assert stats["reason/truncated"] == 1


def test_a_failed_answer_is_final_only_for_its_settings(server, monkeypatch, tmp_path):
    pairs, expected = make_pairs(1)
    server.inject("truncated")
    for max_tokens, reason, requests in ((8, "truncated", 1), (8, "truncated", 1), (4096, "ok", 2)):
        with make_oracle(server, "openai", monkeypatch, tmp_path, prompt="single_stage",
                         backend={"max_tokens": max_tokens}) as oracle:
            assert oracle.label(pairs).reasons == (reason,)
        assert server.counts["requests"] == requests  # same settings: from the cache
    with make_oracle(server, "openai", monkeypatch, tmp_path, prompt="single_stage",
                     backend={"max_tokens": 4096}) as oracle:
        assert oracle.label(pairs).labels.tolist() == expected.tolist()


def test_a_failed_cache_commit_returns_the_label_uncached(server, monkeypatch, tmp_path, caplog):
    def locked(*args):
        raise sqlite3.OperationalError("database is locked")

    monkeypatch.setattr(LabelCache, "put", locked)
    monkeypatch.setattr(LabelCache, "put_rows", locked)  # the analysis call's own commit
    pairs, expected = make_pairs(2)
    with make_oracle(server, "openai", monkeypatch, tmp_path, max_in_flight=1) as oracle:
        out = oracle.label(pairs)
        assert oracle.stats()["cache_errors"] == 4  # two commits per two-stage pair
        result = oracle.query_pair(pairs.images_a[0], pairs.images_b[0])
    np.testing.assert_array_equal(out.labels, expected)
    assert out.reasons == ("ok", "ok")
    assert result.label == expected[0] and not result.cached and result.record is None
    warnings = [r for r in caplog.records if "commit failed" in r.getMessage()]
    assert len(warnings) == 6 and all("\n" not in r.getMessage() for r in warnings)
    assert "OperationalError: database is locked" in warnings[0].getMessage()
    with LabelCache(tmp_path / "labels.sqlite") as cache:
        assert len(cache) == 0
