"""What the mock VLM says: scripted verdicts and the replies built from them.

Kept apart from the server's I/O so the answer rules can be read (and tested) alone.
A two-image prompt gets a three-point analysis ending in a verdict sentence (plus the
label line for the single-stage prompt), a text-only labelling prompt gets the label
its analysis implies, a one-image prompt gets a score.
"""

from __future__ import annotations

import base64
import functools
import hashlib
import io
import re

import numpy as np

RULES = ("first", "second", "none", "brighter", "darker", "random")
VERDICT = {
    0: "Image 1 achieves the goal better than Image 2.",
    1: "Image 2 achieves the goal better than Image 1.",
    -1: "There is no difference between Image 1 and Image 2 in terms of achieving the goal.",
}


class MockImage:
    """An image from a request, decoded only if a rule needs its pixels (cheap mock)."""

    def __init__(self, b64: str):
        self.b64 = b64

    @functools.cached_property
    def raw(self) -> bytes:
        return base64.b64decode(self.b64)

    @functools.cached_property
    def mean(self) -> float:
        from PIL import Image as PILImage

        return float(np.asarray(PILImage.open(io.BytesIO(self.raw)).convert("RGB")).mean())


def verdict(rule: str, image_1: MockImage, image_2: MockImage) -> int:
    """The scripted preference between two images."""
    if rule in ("first", "second", "none"):
        return {"first": 0, "second": 1, "none": -1}[rule]
    if rule == "random":
        return int(hashlib.sha256(image_1.raw + image_2.raw).digest()[0] % 2)
    if abs(image_1.mean - image_2.mean) < 1e-6:
        return -1
    return int((image_2.mean > image_1.mean) == (rule == "brighter"))


def answer_for(rule: str, texts: str, images: list[MockImage]) -> str:
    """What the mock model says to a prompt with these texts and images."""
    pixels = rule in ("brighter", "darker")
    if len(images) >= 2:
        pref = verdict(rule, images[0], images[1])
        # a short id per image keeps each analysis unique, as a real model's would be
        shown = [f" (#{hashlib.sha1(im.b64.encode()).hexdigest()[:8]}"
                 + (f", mean brightness {im.mean:.1f})" if pixels else ")") for im in images[:2]]
        analysis = (f"1. Image 1 shows the scene{shown[0]}.\n"
                    f"2. Image 2 shows the scene{shown[1]}.\n"
                    f"3. {VERDICT[pref]}")
        if "Reply a single line" in texts:  # single-stage prompt: label at the end
            return analysis + f"\n\n{pref}"
        return analysis
    if len(images) == 1:
        brightness = images[0].mean / 255.0
        score = brightness if rule != "darker" else 1 - brightness
        return f"1. The image shows the scene.\n2. I would give it a score of {score:.2f}."
    if "score the text has given" in texts:
        m = re.search(r"score of (\d+(?:\.\d+)?)", texts)
        return m.group(1) if m else "-1"
    for label, sentence in VERDICT.items():
        if sentence in texts:
            return str(label)
    return "-1"


def read_parts(request: dict, gemini: bool) -> tuple[str, list[MockImage]]:
    """All prompt text, and the decoded images in order, from either protocol's body."""
    texts, images = [], []
    if gemini:
        for turn in request.get("contents", []):
            for part in turn.get("parts", []):
                if "text" in part:
                    texts.append(part["text"])
                blob = part.get("inline_data") or part.get("inlineData")
                if blob:
                    images.append(MockImage(blob["data"]))
    else:
        for msg in request.get("messages", []):
            content = msg.get("content")
            for part in [content] if isinstance(content, str) else content or []:
                if isinstance(part, str):
                    texts.append(part)
                elif part.get("type") == "text":
                    texts.append(part["text"])
                elif part.get("type") == "image_url":
                    images.append(MockImage(part["image_url"]["url"].split(",", 1)[1]))
    return "".join(texts), images
