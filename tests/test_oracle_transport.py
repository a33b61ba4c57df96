"""The HTTP transport: keep-alive connections, redirects and proxies, on loopback."""

import http.server
import json
import threading

import pytest
import urllib3

from rlvlmf_jax.oracle.mock_server import MockConfig, MockVLMServer
from rlvlmf_jax.oracle.transport import (
    RateLimiter, RequestRejected, RetryPolicy, Secret, Transport, connection_pool,
)

BODY = {"model": "mock", "messages": [{"role": "user", "content": "Reply 0."}]}
HEADERS = {"Content-Type": "application/json", "Authorization": "Bearer sk-test"}


def make_transport(base_url: str, **kw) -> Transport:
    return Transport("test", Secret(None), RetryPolicy(max_retries=0), RateLimiter(None),
                     timeout=(5.0, 10.0), base_url=base_url, **kw)


def post_in_rounds(transport: Transport, url: str, in_flight: int, rounds: int) -> None:
    """``rounds`` times, ``in_flight`` threads post at once and all wait for their reply."""
    for _ in range(rounds):
        barrier = threading.Barrier(in_flight)

        def one():
            barrier.wait()
            transport.post(url, HEADERS, BODY, lambda payload: payload)

        threads = [threading.Thread(target=one) for _ in range(in_flight)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)


def test_every_request_in_flight_keeps_its_connection():
    # A pool smaller than the requests in flight (requests' default is 10) closes the
    # surplus after each reply, and the next round pays new TCP handshakes: 16 + 2 x 6.
    with MockVLMServer(MockConfig(latency_s=0.2, answer="first")) as srv:
        url = srv.openai_url + "/chat/completions"
        sized = make_transport(srv.openai_url, max_connections=16)
        small = make_transport(srv.openai_url, max_connections=10)
        try:
            post_in_rounds(sized, url, in_flight=16, rounds=3)
            post_in_rounds(small, url, in_flight=16, rounds=3)
            assert sized.connections_opened() == 16
            assert small.connections_opened() == 16 + 2 * 6
        finally:
            sized.close()
            small.close()


class Redirector(http.server.BaseHTTPRequestHandler):
    """/moved -> 307 to /v1 (same host); /away -> 307 to the same server under another
    host name; /loop -> itself; /v1 answers with what it received."""

    def do_POST(self):
        body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
        port = self.server.server_address[1]
        target = {"/moved": "/v1", "/away": f"http://localhost:{port}/v1", "/loop": "/loop"}
        if self.path in target:
            self.send_response(307)
            self.send_header("Location", target[self.path])
            self.send_header("Content-Length", "0")
            self.end_headers()
            return
        reply = json.dumps({"method": self.command, "body": json.loads(body),
                            "auth": self.headers.get("Authorization")}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(reply)))
        self.end_headers()
        self.wfile.write(reply)

    def log_message(self, *args):
        pass


@pytest.fixture
def redirector():
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Redirector)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()


def test_redirects_are_followed_and_the_key_stays_on_its_host(redirector):
    transport = make_transport(redirector, max_connections=2)
    try:
        same, _ = transport.post(redirector + "/moved", HEADERS, BODY, lambda p: p)
        assert same == {"method": "POST", "body": BODY, "auth": "Bearer sk-test"}
        away, _ = transport.post(redirector + "/away", HEADERS, BODY, lambda p: p)
        assert away["method"] == "POST" and away["auth"] is None  # another host: no key
        with pytest.raises(RequestRejected, match="too many redirects"):
            transport.post(redirector + "/loop", HEADERS, BODY, lambda p: p)
    finally:
        transport.close()


def test_proxies_come_from_the_environment_as_requests_reads_them(monkeypatch):
    for name in ("HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY", "NO_PROXY",
                 "http_proxy", "https_proxy", "all_proxy", "no_proxy"):
        monkeypatch.delenv(name, raising=False)
    assert type(connection_pool("https://api.example.com/v1", 4)) is urllib3.PoolManager
    monkeypatch.setenv("HTTPS_PROXY", "http://user:pw@proxy.example.com:3128")
    pool = connection_pool("https://api.example.com/v1", 4)
    assert isinstance(pool, urllib3.ProxyManager)
    assert pool.proxy.host == "proxy.example.com" and pool.proxy.port == 3128
    assert pool.proxy_headers == urllib3.make_headers(proxy_basic_auth="user:pw")
    assert pool.connection_pool_kw["maxsize"] == 4
    assert type(connection_pool("http://api.example.com/v1", 4)) is urllib3.PoolManager
    monkeypatch.setenv("NO_PROXY", "api.example.com")
    assert type(connection_pool("https://api.example.com/v1", 4)) is urllib3.PoolManager
