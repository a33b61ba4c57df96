"""A local VLM server speaking both protocols, for offline runs, tests and benchmarks.

It answers ``POST .../chat/completions`` (OpenAI) and ``POST .../models/{m}:generateContent``
(Gemini) the way a real model would answer the paper's prompts: a two-image request
gets a three-point analysis ending in a verdict (plus the label line if the prompt is
the single-stage one), a text-only labelling request gets the label the analysis
implies, a one-image request gets a score. The verdict comes from a scripted rule:

* ``first`` / ``second`` / ``none`` -- always 0 / 1 / -1;
* ``brighter`` / ``darker`` -- the image with the higher / lower mean pixel wins
  (deterministic in the pixels, so a reward model can learn it end to end);
* ``random`` -- a coin seeded by the pixels (the same pair always gets the same answer).

Faults are injected either from a script (``inject("429", "hang", ...)``: consumed by
the next requests in arrival order) or at random (``error_rate`` over ``error_kinds``):
``429`` (with Retry-After), ``500``, ``503``, ``400``, ``401``, ``403``, ``404``,
``hang`` (read the request, never answer), ``reset`` (TCP RST), ``badjson``, ``empty``
(no choices / candidates), ``truncated``, ``refusal``, ``garbage`` (no label in it).
"""

from __future__ import annotations

import base64
import collections
import hashlib
import io
import json
import random
import re
import socket
import struct
import threading
import time
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np

FAULTS = ("429", "500", "503", "400", "401", "403", "404", "hang", "reset", "badjson",
          "empty", "truncated", "refusal", "garbage")
RULES = ("first", "second", "none", "brighter", "darker", "random")
VERDICT = {
    0: "Image 1 achieves the goal better than Image 2.",
    1: "Image 2 achieves the goal better than Image 1.",
    -1: "There is no difference between Image 1 and Image 2 in terms of achieving the goal.",
}


@dataclass(frozen=True)
class MockConfig:
    """How the mock behaves."""

    latency_s: float = 0.0
    """Seconds every answer takes (the model's think time)."""
    latency_jitter_s: float = 0.0
    """Uniform extra latency in [0, jitter]."""
    answer: str = "brighter"
    """Verdict rule, one of RULES."""
    error_rate: float = 0.0
    """Probability a request gets a random fault from error_kinds."""
    error_kinds: tuple[str, ...] = ("429", "500", "503")
    """Faults drawn when error_rate fires."""
    retry_after_s: float = 1.0
    """Retry-After header value sent with 429s."""
    hang_s: float = 30.0
    """How long a "hang" holds the connection before dropping it."""
    api_key: str | None = None
    """If set, requests must carry this key (Bearer / x-goog-api-key) or get 401/400."""
    seed: int = 0
    """Seed for random faults and latency jitter."""


def _decode_mean(data: str) -> tuple[float, bytes]:
    from PIL import Image as PILImage

    raw = base64.b64decode(data)
    arr = np.asarray(PILImage.open(io.BytesIO(raw)).convert("RGB"))
    return float(arr.mean()), raw


def verdict(rule: str, images: list[tuple[float, bytes]]) -> int:
    """The scripted preference for two decoded images (mean, bytes)."""
    (m1, b1), (m2, b2) = images
    if rule in ("first", "second", "none"):
        return {"first": 0, "second": 1, "none": -1}[rule]
    if rule == "random":
        return int(hashlib.sha256(b1 + b2).digest()[0] % 2)
    if abs(m1 - m2) < 1e-6:
        return -1
    return int((m2 > m1) == (rule == "brighter"))


def answer_for(rule: str, texts: str, images: list[tuple[float, bytes]]) -> str:
    """What the mock model says to a prompt with these texts and images."""
    if len(images) >= 2:
        pref = verdict(rule, images[:2])
        analysis = (f"1. Image 1 shows the scene, mean brightness {images[0][0]:.1f}.\n"
                    f"2. Image 2 shows the scene, mean brightness {images[1][0]:.1f}.\n"
                    f"3. {VERDICT[pref]}")
        if "Reply a single line" in texts:  # single-stage prompt: label at the end
            return analysis + f"\n\n{pref}"
        return analysis
    if len(images) == 1:
        score = images[0][0] / 255.0 if rule in ("brighter", "random") else 1 - images[0][0] / 255.0
        return f"1. The image shows the scene.\n2. I would give it a score of {score:.2f}."
    if "score the text has given" in texts:
        m = re.search(r"score of (\d+(?:\.\d+)?)", texts)
        return m.group(1) if m else "-1"
    for label, sentence in VERDICT.items():
        if sentence in texts:
            return str(label)
    return "-1"


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    server: _Server

    def setup(self) -> None:
        super().setup()
        # Headers and body go out in two writes; without NODELAY, Nagle's algorithm holds
        # the body until the client's delayed ACK (~40 ms), which real servers never do.
        self.connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def log_message(self, *args) -> None:  # quiet: the server prints its own summary
        pass

    def _send(self, status: int, payload, headers: dict | None = None) -> None:
        data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(data)

    def do_GET(self) -> None:
        self._send(200 if self.path.rstrip("/").endswith("health") else 404, {"ok": True})

    def do_POST(self) -> None:
        owner: MockVLMServer = self.server.owner
        owner.gauge(+1)
        try:
            self._post(owner)
        finally:
            owner.gauge(-1)

    def _post(self, owner: MockVLMServer) -> None:
        body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
        owner.count("requests")
        gemini = ":generateContent" in self.path
        if not gemini and not self.path.rstrip("/").endswith("/chat/completions"):
            return self._send(404, {"error": {"message": f"no route {self.path}"}})
        try:
            request = json.loads(body)
        except ValueError:
            return self._send(400, {"error": {"message": "request body is not JSON"}})
        owner.record(self.path, dict(self.headers), request, gemini)
        if not owner.authorised(self.headers, self.path, gemini):
            if gemini:  # what Google really sends for a bad key
                return self._send(400, {"error": {"code": 400, "status": "INVALID_ARGUMENT",
                                    "message": "API key not valid. Please pass a valid API key.",
                                    "details": [{"reason": "API_KEY_INVALID"}]}})
            return self._send(401, {"error": {"message": "Incorrect API key provided.",
                                              "type": "invalid_request_error"}})
        fault = owner.next_fault()
        if fault == "hang":
            time.sleep(owner.config.hang_s)
            self.close_connection = True
            return None
        if fault == "reset":
            self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            self.connection.close()
            self.close_connection = True
            return None
        time.sleep(owner.latency())
        if fault in ("429", "500", "503", "400", "401", "403", "404"):
            headers = {"Retry-After": owner.retry_after()} if fault == "429" else None
            return self._send(int(fault), {"error": {"message": f"injected {fault}"}}, headers)
        if fault == "badjson":
            return self._send(200, b'{"choices": [{"message": ')
        model = self.path.split("models/")[-1].split(":")[0] if gemini else request.get("model")
        texts, images = _read_parts(request, gemini)
        text = answer_for(owner.config.answer, texts, images)
        finish = "stop"
        if fault == "truncated":
            text, finish = text[:12], "length"
        elif fault == "refusal":
            text = "I'm sorry, but I can't help with that request."
        elif fault == "garbage":
            text = "Both images are interesting in their own way."
        tokens_in = 258 * len(images) + len(texts) // 4
        tokens_out = len(text) // 4 + 1
        if gemini:
            reply = {"candidates": [] if fault == "empty" else [{
                "content": {"role": "model", "parts": [{"text": text}]},
                "finishReason": "MAX_TOKENS" if finish == "length" else "STOP"}],
                "usageMetadata": {"promptTokenCount": tokens_in, "candidatesTokenCount": tokens_out,
                                  "totalTokenCount": tokens_in + tokens_out},
                "modelVersion": model}
        else:
            reply = {"id": "chatcmpl-mock", "object": "chat.completion", "model": model,
                     "choices": [] if fault == "empty" else [{
                         "index": 0, "message": {"role": "assistant", "content": text},
                         "finish_reason": finish}],
                     "usage": {"prompt_tokens": tokens_in, "completion_tokens": tokens_out,
                               "total_tokens": tokens_in + tokens_out}}
        owner.count("answered")
        return self._send(200, reply)


def _read_parts(request: dict, gemini: bool) -> tuple[str, list[tuple[float, bytes]]]:
    """All prompt text, and the decoded images in order, from either protocol's body."""
    texts, images = [], []
    if gemini:
        for turn in request.get("contents", []):
            for part in turn.get("parts", []):
                if "text" in part:
                    texts.append(part["text"])
                blob = part.get("inline_data") or part.get("inlineData")
                if blob:
                    images.append(_decode_mean(blob["data"]))
    else:
        for msg in request.get("messages", []):
            content = msg.get("content")
            for part in [content] if isinstance(content, str) else content or []:
                if isinstance(part, str):
                    texts.append(part)
                elif part.get("type") == "text":
                    texts.append(part["text"])
                elif part.get("type") == "image_url":
                    images.append(_decode_mean(part["image_url"]["url"].split(",", 1)[1]))
    return "".join(texts), images


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    request_queue_size = 512
    allow_reuse_address = True
    owner: MockVLMServer


class MockVLMServer:
    """The server; ``start()`` serves from a daemon thread, ``serve_forever()`` blocks."""

    def __init__(self, config: MockConfig = MockConfig(), host: str = "127.0.0.1", port: int = 0):
        self.config = config
        self._httpd = _Server((host, port), _Handler)
        self._httpd.owner = self
        self._lock = threading.Lock()
        self._rng = random.Random(config.seed)
        self._faults: collections.deque[str] = collections.deque()
        self.requests: list[dict] = []  # every POST: path, headers, body, protocol
        self.counts: collections.Counter[str] = collections.Counter()
        self.in_flight = self.max_in_flight = 0
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host, port = self._httpd.server_address[:2]
        return f"http://{host}:{port}"

    @property
    def openai_url(self) -> str:
        return self.url + "/v1"

    @property
    def gemini_url(self) -> str:
        return self.url + "/v1beta"

    def inject(self, *faults: str) -> None:
        """Queues faults for the next requests, in arrival order."""
        bad = [f for f in faults if f not in FAULTS]
        if bad:
            raise ValueError(f"unknown fault(s) {bad}; known: {FAULTS}")
        with self._lock:
            self._faults.extend(faults)

    def next_fault(self) -> str | None:
        with self._lock:
            if self._faults:
                fault = self._faults.popleft()
            elif self.config.error_rate and self._rng.random() < self.config.error_rate:
                fault = self._rng.choice(self.config.error_kinds)
            else:
                fault = None
            if fault:
                self.counts[f"fault/{fault}"] += 1
            return fault

    def latency(self) -> float:
        with self._lock:
            return self.config.latency_s + self._rng.random() * self.config.latency_jitter_s

    def retry_after(self) -> str:
        ra = self.config.retry_after_s
        return str(int(ra)) if float(ra).is_integer() else str(ra)

    def authorised(self, headers, path: str, gemini: bool) -> bool:
        key = self.config.api_key
        if key is None:
            return True
        if gemini:
            return headers.get("x-goog-api-key") == key or f"key={key}" in path
        return headers.get("Authorization") == f"Bearer {key}"

    def record(self, path: str, headers: dict, body: dict, gemini: bool) -> None:
        with self._lock:
            if len(self.requests) < 10_000:
                self.requests.append({"path": path, "headers": headers, "body": body,
                                      "protocol": "gemini" if gemini else "openai"})

    def gauge(self, step: int) -> None:
        """Tracks requests being handled now, and the most ever at once."""
        with self._lock:
            self.in_flight += step
            self.max_in_flight = max(self.max_in_flight, self.in_flight)

    def count(self, name: str) -> None:
        with self._lock:
            self.counts[name] += 1

    def start(self) -> MockVLMServer:
        self._thread = threading.Thread(target=self._httpd.serve_forever, args=(0.05,),
                                        name="mock-vlm", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self._httpd.serve_forever()

    def stop(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()

    def __enter__(self) -> MockVLMServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
