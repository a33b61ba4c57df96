"""Request bodies and reply parsing for the two wire protocols. No I/O here.

* OpenAI chat completions (``POST {base_url}/chat/completions``): one user message whose
  content interleaves ``{"type": "text"}`` and ``{"type": "image_url"}`` parts, images as
  ``data:image/png;base64,...`` URLs; the key goes in ``Authorization: Bearer``. Text-only
  calls send the content as a plain string, which every compatible server accepts.
* Gemini ``generateContent`` (``POST {base_url}/models/{model}:generateContent``): one
  user turn whose ``parts`` interleave ``{"text"}`` and ``{"inline_data"}``; the key goes
  in the ``x-goog-api-key`` header, never in the URL, so no exception text or log line
  that quotes a URL can leak it.

``parse`` returns a ``Completion`` or raises ``BadResponse`` for replies that are not
answers at all (invalid JSON, an empty choice list): those are retried like a 5xx.
"""

from __future__ import annotations

import base64
from typing import Any, NamedTuple

from rlvlmf_jax.oracle.config import BackendConfig
from rlvlmf_jax.oracle.prompts import Image, Part


class BadResponse(ValueError):
    """A 200 reply that carries no answer (malformed JSON or shape); retried."""


class Completion(NamedTuple):
    """One model reply, normalised across protocols."""

    text: str | None  # the answer text (reasoning/thought parts left out)
    finish: str | None  # "stop", "length", "refusal", or the server's own word
    tokens_in: int  # prompt tokens billed
    tokens_out: int  # completion tokens billed (reasoning included)


def _b64(image: Image) -> str:
    return base64.b64encode(image.data).decode("ascii")


class OpenAIProtocol:
    """The chat-completions dialect spoken by OpenAI, vLLM, SGLang, Ollama, LM Studio."""

    def __init__(self, backend: BackendConfig):
        self.backend = backend

    def url(self, model: str) -> str:
        return self.backend.base_url.rstrip("/") + "/chat/completions"

    @staticmethod
    def headers(api_key: str | None) -> dict[str, str]:
        head = {"Content-Type": "application/json"}
        if api_key:
            head["Authorization"] = f"Bearer {api_key}"
        return head

    def body(self, model: str, parts: list[Part]) -> dict[str, Any]:
        b = self.backend
        if all(isinstance(p, str) for p in parts):
            content: Any = "".join(parts)  # type: ignore[arg-type]
        else:
            content = []
            for p in parts:
                if isinstance(p, Image):
                    image_url = {"url": f"data:{p.mime};base64,{_b64(p)}"}
                    if b.image_detail:
                        image_url["detail"] = b.image_detail
                    content.append({"type": "image_url", "image_url": image_url})
                else:
                    content.append({"type": "text", "text": p})
        body: dict[str, Any] = {"model": model, "messages": [{"role": "user", "content": content}]}
        if b.max_tokens is not None:
            body[b.max_tokens_field] = b.max_tokens
        if b.temperature is not None:
            body["temperature"] = b.temperature
        return body

    @staticmethod
    def parse(payload: Any) -> Completion:
        if not isinstance(payload, dict):
            raise BadResponse("reply is not a JSON object")
        choices = payload.get("choices")
        if not isinstance(choices, list) or not choices or not isinstance(choices[0], dict):
            raise BadResponse("reply has an empty choice list")
        choice = choices[0]
        message = choice.get("message") or {}
        text = message.get("content")
        if isinstance(text, list):  # some servers return content parts
            text = "".join(str(c.get("text", "")) for c in text if isinstance(c, dict))
        finish = choice.get("finish_reason")
        if message.get("refusal") or finish == "content_filter":
            finish = "refusal"
        usage = payload.get("usage") or {}
        return Completion(
            text if isinstance(text, str) else None,
            finish,
            int(usage.get("prompt_tokens") or 0),
            int(usage.get("completion_tokens") or 0),
        )


class GeminiProtocol:
    """Google's Gemini generateContent REST API."""

    def __init__(self, backend: BackendConfig):
        self.backend = backend

    def url(self, model: str) -> str:
        model = model if model.startswith(("models/", "tunedModels/")) else f"models/{model}"
        return f"{self.backend.base_url.rstrip('/')}/{model}:generateContent"

    @staticmethod
    def headers(api_key: str | None) -> dict[str, str]:
        head = {"Content-Type": "application/json"}
        if api_key:
            head["x-goog-api-key"] = api_key
        return head

    def body(self, model: str, parts: list[Part]) -> dict[str, Any]:
        b = self.backend
        wire = [
            {"inline_data": {"mime_type": p.mime, "data": _b64(p)}}
            if isinstance(p, Image)
            else {"text": p}
            for p in parts
        ]
        body: dict[str, Any] = {"contents": [{"role": "user", "parts": wire}]}
        gen: dict[str, Any] = {}
        if b.max_tokens is not None:
            gen["maxOutputTokens"] = b.max_tokens
        if b.temperature is not None:
            gen["temperature"] = b.temperature
        if gen:
            body["generationConfig"] = gen
        return body

    @staticmethod
    def parse(payload: Any) -> Completion:
        if not isinstance(payload, dict):
            raise BadResponse("reply is not a JSON object")
        usage = payload.get("usageMetadata") or {}
        tokens_in = int(usage.get("promptTokenCount") or 0)
        tokens_out = int(usage.get("candidatesTokenCount") or 0) + int(
            usage.get("thoughtsTokenCount") or 0
        )
        candidates = payload.get("candidates")
        if not isinstance(candidates, list) or not candidates:
            if (payload.get("promptFeedback") or {}).get("blockReason"):
                return Completion(None, "refusal", tokens_in, tokens_out)
            raise BadResponse("reply has an empty candidate list")
        cand = candidates[0] if isinstance(candidates[0], dict) else {}
        parts = (cand.get("content") or {}).get("parts") or []
        texts = [p["text"] for p in parts if isinstance(p, dict) and "text" in p and not p.get("thought")]
        raw = cand.get("finishReason")
        finish = {"STOP": "stop", "MAX_TOKENS": "length"}.get(raw, raw)
        if raw in ("SAFETY", "RECITATION", "BLOCKLIST", "PROHIBITED_CONTENT", "SPII"):
            finish = "refusal"
        return Completion("".join(texts) if texts else None, finish, tokens_in, tokens_out)


def protocol_for(backend: BackendConfig) -> OpenAIProtocol | GeminiProtocol:
    return GeminiProtocol(backend) if backend.protocol == "gemini" else OpenAIProtocol(backend)
