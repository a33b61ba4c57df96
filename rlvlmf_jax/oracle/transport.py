"""HTTP with the faults real APIs have: rate limits, retries, timeouts, bad keys.

One ``Transport`` is shared by all worker threads. It sends through one thread-safe
urllib3 pool whose size is the in-flight limit, so every request in flight keeps its
keep-alive connection (a smaller pool closes the surplus after each reply and the next
request pays a new TCP/TLS handshake). It calls urllib3 directly rather than through a
``requests.Session``: at 64 requests in flight the client is bound by Python's GIL, and
``requests`` re-merging session settings, cookies and hooks on every call cost about
0.4 ms of CPU under the GIL per request (0.9 ms against urllib3's 0.5), the largest
share of a label's GIL time. Proxies, ``NO_PROXY`` and the CA bundle are still read
the way ``requests`` reads them, once. Redirects are followed as urllib3 follows them:
307/308 re-send the POST, 303 turns it into a GET, and 301/302 keep the POST (where
``requests`` re-sent a GET that no completion endpoint answers); the Authorization
header never follows a redirect to another host. No cookies are kept.
Every call first takes a slot from the ``RateLimiter``; a 429 with ``Retry-After``
pauses the limiter for *all* threads, since the server's limit is shared too.

Errors leave this module as one of three exceptions, each with a message that has been
scrubbed of the API key and never chains the urllib3 exception (whose text can quote
URLs and hosts):

* ``FatalOracleError`` -- 401/403/404: a bad key or a bad model (or a base_url that is
  no URL); nothing else will work, so the oracle stops at once with one clear message.
* ``RequestRejected`` -- another 4xx (e.g. 400), or a redirect loop, for this one
  request: this pair gets -1.
* ``RetriesExhausted`` -- 429/5xx/timeouts/resets/malformed replies past ``max_retries``.
"""

from __future__ import annotations

import email.utils
import json
import logging
import os
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import requests.utils
import urllib3
from urllib3.exceptions import (
    HTTPError, LocationValueError, MaxRetryError, NewConnectionError, ResponseError,
)
from urllib3.exceptions import TimeoutError as Urllib3Timeout

log = logging.getLogger("rlvlmf_jax.oracle")
T = TypeVar("T")
RETRY_STATUS = frozenset({408, 409, 425, 429, 500, 502, 503, 504, 520, 522, 524, 529})
FATAL_STATUS = {401: "unauthorized (bad API key?)", 403: "forbidden (key lacks access?)",
                404: "not found (bad model name or base_url?)"}


class OracleError(RuntimeError):
    """Base of the errors the oracle's HTTP path raises."""


class FatalOracleError(OracleError):
    """The endpoint refuses every request (bad key, bad model, bad URL): stop now."""


class RequestRejected(OracleError):
    """The endpoint refused this request for good (HTTP 400 and other 4xx)."""


class RetriesExhausted(OracleError):
    """Transient failures outlasted the retry budget."""


class Secret:
    """Holds the API key; its repr and str never show it, so it cannot leak by printing."""

    __slots__ = ("_value",)

    def __init__(self, value: str | None):
        self._value = value or None

    def reveal(self) -> str | None:
        return self._value

    def scrub(self, text: str) -> str:
        """Replaces any occurrence of the key in ``text`` with ``***``."""
        return text.replace(self._value, "***") if self._value else text

    def __repr__(self) -> str:
        return "Secret(***)" if self._value else "Secret(None)"

    __str__ = __repr__


class RateLimiter:
    """Spaces requests at least 60/rpm seconds apart, across threads; thread-safe.

    Slots are reserved, not polled: each caller gets the next free slot and sleeps until
    it, so N threads never wake together and burst past the limit.
    """

    def __init__(self, requests_per_minute: float | None, clock=time.monotonic, sleep=time.sleep):
        self.interval = 60.0 / requests_per_minute if requests_per_minute else 0.0
        self._next = 0.0
        self._paused_until = 0.0
        self._lock = threading.Lock()
        self._clock, self._sleep = clock, sleep

    def acquire(self) -> float:
        """Blocks until this caller may send; returns the seconds waited."""
        with self._lock:
            now = self._clock()
            slot = max(now, self._next, self._paused_until)
            self._next = slot + self.interval
        wait = slot - now
        if wait > 0:
            self._sleep(wait)
        return max(wait, 0.0)

    def pause(self, seconds: float) -> None:
        """Holds every caller back for ``seconds`` (a server's Retry-After)."""
        with self._lock:
            self._paused_until = max(self._paused_until, self._clock() + seconds)


def parse_retry_after(value: str | None) -> float | None:
    """Seconds from a Retry-After header (delta-seconds or an HTTP date); None if absent."""
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


@dataclass(frozen=True)
class RetryPolicy:
    """Exponential backoff with jitter (see OracleConfig for the meaning of each field)."""

    max_retries: int = 6
    base_s: float = 1.0
    max_s: float = 60.0
    jitter: float = 0.5
    max_retry_after_s: float = 300.0

    def delay(self, attempt: int, rng: random.Random, retry_after: float | None = None) -> float:
        """Delay before retry number ``attempt`` (0-based); never below Retry-After."""
        backoff = min(self.max_s, self.base_s * 2.0**attempt)
        backoff *= 1.0 - self.jitter * rng.random()
        if retry_after is not None:
            return max(backoff * 0.1, min(retry_after, self.max_retry_after_s))
        return backoff


class Counters:
    """Thread-safe counters (HTTP calls, retries, failure kinds, tokens, dollars)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.values: dict[str, float] = {}

    def add(self, name: str, n: float = 1) -> None:
        with self._lock:
            self.values[name] = self.values.get(name, 0) + n

    def snapshot(self) -> dict[str, float]:
        with self._lock:
            return dict(self.values)


def _text(data: bytes) -> str:
    return data.decode("utf-8", "replace")


def _error_message(data: bytes) -> str:
    """The server's own error text, short (APIs put the useful part in error.message)."""
    try:
        err = json.loads(data).get("error", {})
        msg = err.get("message", "") if isinstance(err, dict) else str(err)
    except (ValueError, AttributeError):
        msg = _text(data)
    return " ".join(str(msg).split())[:200]


def _is_key_error(status: int, data: bytes) -> bool:
    """Gemini answers a bad key with HTTP 400 (API_KEY_INVALID), not 401: still fatal."""
    text = _text(data)
    return status == 400 and ("API_KEY_INVALID" in text or "api key not valid" in text.lower())


def _failure(err: HTTPError) -> tuple[str, str]:
    """(why, kind) for a request that got no reply. Kinds: "timeouts" and
    "connection_errors" (refused, reset, truncated, TLS, proxy), split as ``requests``
    splits them, are retried; "fatal" (no valid URL) and "rejected" (a redirect loop)
    are not. urllib3 wraps some failures in MaxRetryError; the reason inside is what
    happened."""
    if isinstance(err, MaxRetryError) and err.reason is not None:
        err = err.reason
    if isinstance(err, LocationValueError):
        return "the URL is not valid (bad base_url?)", "fatal"
    if isinstance(err, ResponseError):
        return "too many redirects", "rejected"
    if isinstance(err, Urllib3Timeout) and not isinstance(err, NewConnectionError):
        return "request timed out", "timeouts"
    return f"connection failed ({type(err).__name__})", "connection_errors"


def connection_pool(base_url: str | None, max_connections: int) -> urllib3.PoolManager:
    """The pool every worker thread sends through, holding ``max_connections`` keep-alive
    connections per host.

    Proxies (``HTTPS_PROXY``, ``ALL_PROXY``, ``NO_PROXY``, ...) are read from the
    environment once, with ``requests``' own rules; netrc is left out on purpose (it
    could inject credentials we did not choose). The CA bundle is REQUESTS_CA_BUNDLE or
    CURL_CA_BUNDLE if set, else certifi's, as in ``requests``.
    """
    import certifi  # a dependency of requests

    ca = os.environ.get("REQUESTS_CA_BUNDLE") or os.environ.get("CURL_CA_BUNDLE") or certifi.where()
    kw: dict[str, Any] = {"num_pools": 4, "maxsize": max_connections, "block": False,
                          "cert_reqs": "CERT_REQUIRED",
                          ("ca_cert_dir" if os.path.isdir(ca) else "ca_certs"): ca}
    proxies = requests.utils.get_environ_proxies(base_url) if base_url else {}
    proxy = requests.utils.select_proxy(base_url, proxies) if proxies else None
    if not proxy:
        return urllib3.PoolManager(**kw)
    proxy = requests.utils.prepend_scheme_if_needed(proxy, "http")
    user, password = requests.utils.get_auth_from_url(proxy)
    if proxy.lower().startswith("socks"):
        from urllib3.contrib.socks import SOCKSProxyManager  # needs PySocks, as in requests

        return SOCKSProxyManager(proxy, username=user or None, password=password or None, **kw)
    auth = urllib3.make_headers(proxy_basic_auth=f"{user}:{password}") if user else None
    return urllib3.ProxyManager(proxy, proxy_headers=auth, **kw)


class Transport:
    """POSTs JSON with retries, a shared rate limit and per-request timeouts."""

    def __init__(
        self,
        name: str,
        secret: Secret,
        policy: RetryPolicy,
        limiter: RateLimiter,
        timeout: tuple[float, float],
        seed: int | None = None,
        base_url: str | None = None,
        max_connections: int = 10,
    ):
        self.name, self.secret, self.policy, self.limiter = name, secret, policy, limiter
        self.timeout = timeout
        self.counters = Counters()
        self._rng = random.Random(seed)
        self._rng_lock = threading.Lock()
        self._http = connection_pool(base_url, max_connections)
        self._timeout = urllib3.Timeout(connect=timeout[0], read=timeout[1])
        # Follow redirects (urllib3 drops Authorization when one leaves the host), and
        # retry nothing else here: post() owns retries, with backoff and counters.
        self._redirects = urllib3.Retry(total=None, connect=0, read=0, redirect=30, status=0,
                                        other=0, raise_on_redirect=True, raise_on_status=False)
        self._headers = dict(requests.utils.default_headers())  # User-Agent, Accept, ...

    def connections_opened(self) -> int:
        """TCP connections opened so far: one per request in flight if keep-alive works."""
        pools = self._http.pools
        return sum(pools[key].num_connections for key in list(pools.keys()) if key in pools)

    def _sleep_before_retry(self, attempt: int, why: str, retry_after: float | None) -> None:
        with self._rng_lock:
            delay = self.policy.delay(attempt, self._rng, retry_after)
        self.counters.add("retries")
        log.warning("%s: %s; retry %d/%d in %.2f s", self.name, why, attempt + 1,
                    self.policy.max_retries, delay)
        time.sleep(delay)

    def post(
        self, url: str, headers: dict[str, str], body: dict[str, Any] | bytes,
        parse: Callable[[Any], T],
    ) -> tuple[T, float]:
        """Sends ``body`` (a dict, or JSON bytes) until ``parse`` accepts a reply;
        returns (parsed, seconds)."""
        data = body if isinstance(body, bytes) else json.dumps(body).encode()
        headers = {**self._headers, **headers}
        for attempt in range(self.policy.max_retries + 1):
            last = attempt == self.policy.max_retries
            self.limiter.acquire()
            self.counters.add("http_calls")
            start = time.monotonic()
            try:
                resp = self._http.urlopen("POST", url, body=data, headers=headers,
                                          timeout=self._timeout, retries=self._redirects)
            except HTTPError as err:  # no reply; raised below, outside this block, unchained
                resp, (why, kind) = None, _failure(err)
            if resp is None:
                if kind == "fatal":
                    raise FatalOracleError(f"{self.name}: {why}")
                if kind == "rejected":
                    raise RequestRejected(f"{self.name}: {why}")
                self.counters.add(kind)
                retry_after = None
            else:
                latency = time.monotonic() - start
                status = resp.status
                if status == 200:
                    try:
                        return parse(json.loads(resp.data)), latency
                    except (ValueError, TypeError, KeyError, AttributeError) as err:
                        # invalid JSON, BadResponse (empty choices) or a reply of odd shape
                        why, retry_after = f"malformed reply ({self.secret.scrub(str(err))[:80]})", None
                        self.counters.add("bad_replies")
                elif status in FATAL_STATUS or _is_key_error(status, resp.data):
                    self.counters.add(f"http_{status}")
                    raise FatalOracleError(self.secret.scrub(
                        f"{self.name}: HTTP {status} {FATAL_STATUS.get(status, 'bad API key')}: "
                        f"{_error_message(resp.data)}"
                    ))
                elif status in RETRY_STATUS or status >= 500:
                    self.counters.add(f"http_{status}")
                    why = f"HTTP {status}"
                    retry_after = parse_retry_after(resp.headers.get("Retry-After"))
                    if status == 429 and retry_after:
                        self.limiter.pause(min(retry_after, self.policy.max_retry_after_s))
                else:
                    self.counters.add(f"http_{status}")
                    raise RequestRejected(self.secret.scrub(
                        f"{self.name}: HTTP {status}: {_error_message(resp.data)}"
                    ))
            if last:
                raise RetriesExhausted(self.secret.scrub(
                    f"{self.name}: gave up after {attempt + 1} attempts; last: {why}"
                ))
            self._sleep_before_retry(attempt, why, retry_after)
        raise AssertionError("unreachable")

    def close(self) -> None:
        self._http.clear()
