"""HTTP with the faults real APIs have: rate limits, retries, timeouts, bad keys.

One ``Transport`` is shared by all worker threads. Each thread gets its own
``requests.Session`` (sessions are not documented as thread-safe), so connections are
kept alive per worker. Every call first takes a slot from the ``RateLimiter``; a 429
with ``Retry-After`` pauses the limiter for *all* threads, since the server's limit is
shared too.

Errors leave this module as one of three exceptions, each with a message that has been
scrubbed of the API key and never chains the ``requests`` exception (whose text can
quote URLs and hosts):

* ``FatalOracleError`` -- 401/403/404: a bad key or a bad model; nothing else will work,
  so the oracle stops at once with one clear message (:func:`probe` raises it too, for
  a host that takes no connection).
* ``RequestRejected`` -- another 4xx for this one request (e.g. 400): this pair gets -1.
* ``RetriesExhausted`` -- 429/5xx/timeouts/resets/malformed replies past ``max_retries``.
"""

from __future__ import annotations

import email.utils
import json
import logging
import os
import random
import socket
import threading
import time
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import requests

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


def probe(base_url: str, timeout_s: float) -> None:
    """Raises :class:`FatalOracleError` (one line) unless ``base_url``'s host accepts a
    TCP connection within ``timeout_s``: a run checks this before it starts, so a server
    that is down or a mistyped URL fails at once rather than at the first feedback
    session, after a minute of retries. Behind a proxy (``HTTPS_PROXY`` and the like)
    it is the proxy that connects to the host, so nothing is checked."""
    parts = urllib.parse.urlsplit(base_url)
    try:
        host, port = parts.hostname, parts.port
    except ValueError as err:  # a port that is no number
        raise FatalOracleError(f"oracle base_url {base_url!r}: {err}") from None
    if parts.scheme not in ("http", "https") or not host:
        raise FatalOracleError(f"oracle base_url {base_url!r} is no http(s)://HOST[:PORT] URL")
    if requests.utils.get_environ_proxies(base_url):
        return
    port = port or (443 if parts.scheme == "https" else 80)
    try:
        _connect(host, port, timeout_s)
    except OSError as err:
        why = err.strerror or str(err) or type(err).__name__
        raise FatalOracleError(f"cannot reach {base_url} ({host}:{port}: {why}); is the "
                               f"server up and oracle.base_url right? (oracle.probe=false "
                               f"skips this check)") from None


def _connect(host: str, port: int, timeout_s: float) -> None:
    """Opens and closes a TCP connection to ``host:port``. The name lookup gets
    ``timeout_s`` too: ``getaddrinfo`` takes no timeout, and an unreachable DNS server
    can hold it for tens of seconds, so it runs on a daemon thread that is left behind
    if it is late. Each address is tried in turn, as ``socket.create_connection``."""
    found: list = []
    lookup = threading.Thread(target=lambda: found.append(_lookup(host, port)), daemon=True)
    lookup.start()
    lookup.join(timeout_s)
    if not found:
        raise OSError(f"name lookup timed out after {timeout_s:g} s")
    addresses = found[0]
    if isinstance(addresses, OSError):
        raise addresses
    error: OSError = OSError("no address")
    for family, kind, proto, _, address in addresses:
        try:
            with socket.socket(family, kind, proto) as sock:
                sock.settimeout(timeout_s)
                sock.connect(address)
                return
        except OSError as err:
            error = err
    raise error


def _lookup(host: str, port: int) -> list | OSError:
    try:
        return socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except OSError as err:
        return err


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


def _error_message(resp: requests.Response) -> str:
    """The server's own error text, short (APIs put the useful part in error.message)."""
    try:
        err = resp.json().get("error", {})
        msg = err.get("message", "") if isinstance(err, dict) else str(err)
    except (ValueError, AttributeError):
        msg = resp.text
    return " ".join(str(msg).split())[:200]


def _is_key_error(resp: requests.Response) -> bool:
    """Gemini answers a bad key with HTTP 400 (API_KEY_INVALID), not 401: still fatal."""
    return resp.status_code == 400 and (
        "API_KEY_INVALID" in resp.text or "api key not valid" in resp.text.lower()
    )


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
    ):
        self.name, self.secret, self.policy, self.limiter = name, secret, policy, limiter
        # requests re-reads the whole environment (proxies, netrc, CA bundle) on every
        # call when trust_env is on: ~1 ms of GIL per request. Read it once here instead;
        # netrc is left out on purpose (it could inject credentials we did not choose).
        self._proxies = requests.utils.get_environ_proxies(base_url or "") if base_url else {}
        self._verify = os.environ.get("REQUESTS_CA_BUNDLE") or os.environ.get("CURL_CA_BUNDLE") or True
        self.timeout = timeout
        self.counters = Counters()
        self._local = threading.local()
        self._rng = random.Random(seed)
        self._rng_lock = threading.Lock()
        self._sessions: list[requests.Session] = []
        self._sessions_lock = threading.Lock()

    def _session(self) -> requests.Session:
        sess = getattr(self._local, "session", None)
        if sess is None:
            sess = requests.Session()
            sess.trust_env = False
            sess.proxies.update(self._proxies)
            sess.verify = self._verify
            adapter = requests.adapters.HTTPAdapter(pool_connections=1, pool_maxsize=2)
            sess.mount("http://", adapter)
            sess.mount("https://", adapter)
            self._local.session = sess
            with self._sessions_lock:
                self._sessions.append(sess)
        return sess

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
        for attempt in range(self.policy.max_retries + 1):
            last = attempt == self.policy.max_retries
            self.limiter.acquire()
            self.counters.add("http_calls")
            start = time.monotonic()
            try:
                resp = self._session().post(url, data=data, headers=headers, timeout=self.timeout)
            except requests.Timeout:
                why, retry_after = "request timed out", None
                self.counters.add("timeouts")
            except (requests.ConnectionError, requests.exceptions.ChunkedEncodingError) as err:
                why, retry_after = f"connection failed ({type(err).__name__})", None
                self.counters.add("connection_errors")
            else:
                latency = time.monotonic() - start
                status = resp.status_code
                if status == 200:
                    try:
                        return parse(resp.json()), latency
                    except (ValueError, TypeError, KeyError, AttributeError) as err:
                        # invalid JSON, BadResponse (empty choices) or a reply of odd shape
                        why, retry_after = f"malformed reply ({self.secret.scrub(str(err))[:80]})", None
                        self.counters.add("bad_replies")
                elif status in FATAL_STATUS or _is_key_error(resp):
                    self.counters.add(f"http_{status}")
                    raise FatalOracleError(self.secret.scrub(
                        f"{self.name}: HTTP {status} {FATAL_STATUS.get(status, 'bad API key')}: "
                        f"{_error_message(resp)}"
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
                        f"{self.name}: HTTP {status}: {_error_message(resp)}"
                    ))
            if last:
                raise RetriesExhausted(self.secret.scrub(
                    f"{self.name}: gave up after {attempt + 1} attempts; last: {why}"
                ))
            self._sleep_before_retry(attempt, why, retry_after)
        raise AssertionError("unreachable")

    def close(self) -> None:
        with self._sessions_lock:
            for sess in self._sessions:
                sess.close()
            self._sessions.clear()
