"""Exact request bodies on the wire, both protocols, against a plain capture server.

The expected prompt strings are written out here from the paper's appendix figures
(not imported from the package), so a template edit cannot pass unnoticed.
"""

import base64
import io
import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest
from PIL import Image

from rlvlmf_jax.oracle.base import PairBatch
from rlvlmf_jax.oracle.config import BackendConfig, OracleConfig
from rlvlmf_jax.oracle.vlm import VLMOracle

GOAL = "to open the drawer"
KEY = "sk-proto-test-4b1d"
Q = ("1. What is shown in Image 1?\n2. What is shown in Image 2?\n3. The goal is to open the "
     "drawer. Is there any difference between Image 1 and Image 2 in terms of achieving the goal?\n")
ANALYSIS = "1. A closed drawer.\n2. An open drawer.\n3. Image 2 is closer to the goal."
LABELING = ("Based on the text below to the questions:\n" + Q + ANALYSIS + "\n\n"
            "Is the goal better achieved in Image 1 or Image 2?\n"
            "Reply a single line of 0 if the goal is better achieved in Image 1, or 1 if it is "
            "better achieved in Image 2.\nReply -1 if the text is unsure or there is no difference.\n")
SINGLE_TAIL = Q + ("\nIs the goal better achieved in Image 1 or Image 2?\n"
                   "Reply a single line of 0 if the goal is better achieved in Image 1, or 1 if it "
                   "is better achieved in Image 2.\nReply -1 if the text is unsure or there is no "
                   "difference.\n")
SCORE_Q = ("1. What is shown in the image?\n2. The goal is to open the drawer. On a scale of 0 to 1, "
           "the score is 1 if the goal is achieved. What score would you give the image in terms "
           "of achieving the goal?\n")


class Capture(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def log_message(self, *a):
        pass

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        self.server.seen.append((self.path, dict(self.headers), body))
        has_image = "image_url" in json.dumps(body) or "inline_data" in json.dumps(body)
        score = self.server.mode == "score"
        text = ("I would say 0.8" if score else ANALYSIS) if has_image else ("0.8" if score else "1")
        if ":generateContent" in self.path:
            reply = {"candidates": [{"content": {"parts": [{"text": text}]}, "finishReason": "STOP"}],
                     "usageMetadata": {"promptTokenCount": 11, "candidatesTokenCount": 3}}
        else:
            reply = {"choices": [{"message": {"content": text}, "finish_reason": "stop"}],
                     "usage": {"prompt_tokens": 11, "completion_tokens": 3}}
        data = json.dumps(reply).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)


@pytest.fixture
def capture():
    srv = ThreadingHTTPServer(("127.0.0.1", 0), Capture)
    srv.daemon_threads = True
    srv.seen, srv.mode = [], "pair"
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    yield srv
    srv.shutdown()
    srv.server_close()


def images(n=1, size=24, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (2, n, size, size, 3), dtype=np.uint8)


def oracle(srv, protocol, monkeypatch, **kw):
    monkeypatch.setenv("PROTO_TEST_KEY", KEY)
    root = f"http://127.0.0.1:{srv.server_address[1]}" + ("/v1beta" if protocol == "gemini" else "/v1")
    fields = {"label_model": "text-model", **kw.pop("backend", {})}
    backend = BackendConfig(name="t", protocol=protocol, base_url=root, model="vis-model",
                            api_key_env="PROTO_TEST_KEY", **fields)
    return VLMOracle(OracleConfig(backend=backend, **kw), GOAL)


def png(b64: str) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(b64))).convert("RGB"))


def test_openai_two_stage_bodies(capture, monkeypatch):
    (a, b) = images()
    with oracle(capture, "openai", monkeypatch) as o:
        assert o.label(PairBatch(a, b)).labels.tolist() == [1]
    (p1, h1, analysis), (p2, h2, labeling) = capture.seen
    assert p1 == p2 == "/v1/chat/completions"
    assert h1["Authorization"] == h2["Authorization"] == f"Bearer {KEY}"
    content = analysis["messages"][0]["content"]
    url_a, url_b = content[1]["image_url"]["url"], content[3]["image_url"]["url"]
    assert url_a.startswith("data:image/png;base64,") and url_b.startswith("data:image/png;base64,")
    assert analysis == {
        "model": "vis-model", "max_tokens": 1024, "temperature": 0.0,
        "messages": [{"role": "user", "content": [
            {"type": "text", "text": "Consider the following two images:\nImage 1:\n"},
            {"type": "image_url", "image_url": {"url": url_a}},
            {"type": "text", "text": "Image 2:\n"},
            {"type": "image_url", "image_url": {"url": url_b}},
            {"type": "text", "text": Q}]}]}
    np.testing.assert_array_equal(png(url_a.split(",")[1]), a[0])  # lossless, in order
    np.testing.assert_array_equal(png(url_b.split(",")[1]), b[0])
    assert labeling == {"model": "text-model", "max_tokens": 1024, "temperature": 0.0,
                        "messages": [{"role": "user", "content": LABELING}]}


def test_gemini_two_stage_bodies(capture, monkeypatch):
    (a, b) = images()
    with oracle(capture, "gemini", monkeypatch) as o:
        assert o.label(PairBatch(a, b)).labels.tolist() == [1]
    (p1, h1, analysis), (p2, h2, labeling) = capture.seen
    assert p1 == "/v1beta/models/vis-model:generateContent"
    assert p2 == "/v1beta/models/text-model:generateContent"
    assert "key" not in p1 + p2  # the key travels in a header, never in the URL
    assert h1["x-goog-api-key"] == h2["x-goog-api-key"] == KEY
    parts = analysis["contents"][0]["parts"]
    assert analysis == {
        "contents": [{"role": "user", "parts": [
            {"text": "Consider the following two images:\nImage 1:\n"},
            {"inline_data": {"mime_type": "image/png", "data": parts[1]["inline_data"]["data"]}},
            {"text": "Image 2:\n"},
            {"inline_data": {"mime_type": "image/png", "data": parts[3]["inline_data"]["data"]}},
            {"text": Q}]}],
        "generationConfig": {"maxOutputTokens": 1024, "temperature": 0.0}}
    np.testing.assert_array_equal(png(parts[1]["inline_data"]["data"]), a[0])
    np.testing.assert_array_equal(png(parts[3]["inline_data"]["data"]), b[0])
    assert labeling["contents"] == [{"role": "user", "parts": [{"text": LABELING}]}]


@pytest.mark.parametrize("protocol", ["openai", "gemini"])
def test_single_stage_and_image_options(capture, monkeypatch, protocol):
    (a, b) = images(size=40)
    backend = {"image_size": 20, "image_format": "jpeg", "max_tokens": None, "temperature": None,
               "label_model": None}
    with oracle(capture, protocol, monkeypatch, prompt="single_stage", backend=backend) as o:
        o.label(PairBatch(a, b))
    assert len(capture.seen) == 1  # one call, no labelling stage
    body = capture.seen[0][2]
    if protocol == "openai":
        assert set(body) == {"model", "messages"} and body["model"] == "vis-model"
        content = body["messages"][0]["content"]
        texts = [c["text"] for c in content if c["type"] == "text"]
        datas = [c["image_url"]["url"] for c in content if c["type"] == "image_url"]
        assert all(d.startswith("data:image/jpeg;base64,") for d in datas)
        datas = [d.split(",")[1] for d in datas]
    else:
        assert set(body) == {"contents"}
        parts = body["contents"][0]["parts"]
        texts = [p["text"] for p in parts if "text" in p]
        assert all(p["inline_data"]["mime_type"] == "image/jpeg" for p in parts if "inline_data" in p)
        datas = [p["inline_data"]["data"] for p in parts if "inline_data" in p]
    assert texts == ["Consider the following two images:\nImage 1:\n", "Image 2:\n", SINGLE_TAIL]
    assert [png(d).shape for d in datas] == [(20, 20, 3), (20, 20, 3)]


def test_score_bodies(capture, monkeypatch):
    capture.mode = "score"
    (a, _) = images()
    with oracle(capture, "openai", monkeypatch, prompt="score") as o:
        out = o.score(a)
    assert out.scores.tolist() == pytest.approx([0.8]) and out.reasons == ("ok",)
    content = capture.seen[0][2]["messages"][0]["content"]
    assert [c.get("text") for c in content] == ["Consider the following image:\n", None, SCORE_Q]
    second = capture.seen[1][2]["messages"][0]["content"]
    assert second == ("Based on the text below to the questions:\n" + SCORE_Q + "I would say 0.8"
                      "\n\nPlease reply a single line of the score the text has "
        "given.\nReply -1 if the text is unsure.\n")
