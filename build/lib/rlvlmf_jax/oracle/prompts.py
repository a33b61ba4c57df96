"""The paper's prompts, verbatim (appendix "Prompts"), as protocol-neutral message parts.

A prompt is a list of parts, each either text (``str``) or an image (``Image``, already
encoded for the wire). The protocol modules turn parts into OpenAI content arrays or
Gemini ``parts``; keeping the order here means text and images interleave exactly as in
the paper's figure: "Image 1:" [image 1] "Image 2:" [image 2] questions.

One correction: the paper's figure prints "The goal is to [task description]" while
its goal table already starts every description with "to" ("to open the drawer");
the authors' code (``prompt.py``) fills "The goal is {}." with that description, and so
do we. Pass goals as the table writes them (``"to open the drawer"``).
"""

from __future__ import annotations

import hashlib
import io
from typing import NamedTuple

import numpy as np

PROMPTS = ("two_stage", "single_stage", "score")

INTRO_TWO = "Consider the following two images:\nImage 1:\n"
BETWEEN = "Image 2:\n"
QUESTIONS = (
    "1. What is shown in Image 1?\n"
    "2. What is shown in Image 2?\n"
    "3. The goal is {goal}. Is there any difference between Image 1 and Image 2 in terms "
    "of achieving the goal?\n"
)
ASK_LABEL = (
    "Is the goal better achieved in Image 1 or Image 2?\n"
    "Reply a single line of 0 if the goal is better achieved in Image 1, or 1 if it is "
    "better achieved in Image 2.\n"
    "Reply -1 if the text is unsure or there is no difference.\n"
)
LABELING = "Based on the text below to the questions:\n{questions}{analysis}\n\n" + ASK_LABEL
SINGLE_STAGE_TAIL = "{questions}\n" + ASK_LABEL

INTRO_ONE = "Consider the following image:\n"
SCORE_QUESTIONS = (
    "1. What is shown in the image?\n"
    "2. The goal is {goal}. On a scale of 0 to 1, the score is 1 if the goal is achieved. "
    "What score would you give the image in terms of achieving the goal?\n"
)
SCORE_LABELING = (
    "Based on the text below to the questions:\n{questions}{analysis}\n\n"
    "Please reply a single line of the score the text has given.\n"
    "Reply -1 if the text is unsure.\n"
)


class Image(NamedTuple):
    """An image encoded for the wire."""

    data: bytes  # PNG or JPEG file bytes
    mime: str  # "image/png" or "image/jpeg"


Part = str | Image


def encode_image(
    image: np.ndarray, size: int | None = None, fmt: str = "png", quality: int = 90
) -> Image:
    """Encodes an [H, W, 3] uint8 array, scaling its longer side to ``size`` if given.

    PNG is lossless (the default: the reward's images and the VLM's agree); JPEG is
    offered because some hosted APIs bill or limit by request size.
    """
    from PIL import Image as PILImage

    pil = PILImage.fromarray(np.ascontiguousarray(image, dtype=np.uint8), "RGB")
    if size is not None and max(pil.size) != size:
        scale = size / max(pil.size)
        new = (max(1, round(pil.width * scale)), max(1, round(pil.height * scale)))
        pil = pil.resize(new, PILImage.BILINEAR)
    buf = io.BytesIO()
    if fmt == "png":
        pil.save(buf, format="PNG")
        return Image(buf.getvalue(), "image/png")
    if fmt in ("jpeg", "jpg"):
        pil.save(buf, format="JPEG", quality=quality)
        return Image(buf.getvalue(), "image/jpeg")
    raise ValueError(f"image format must be png or jpeg, got {fmt!r}")


def analysis_parts(goal: str, image_1: Image, image_2: Image) -> list[Part]:
    """Stage 1 of the two-stage query: both images and the three questions."""
    return [INTRO_TWO, image_1, BETWEEN, image_2, QUESTIONS.format(goal=goal)]


def labeling_text(goal: str, analysis: str) -> str:
    """Stage 2: the questions again, the stage-1 answer, and the request for one line."""
    return LABELING.format(questions=QUESTIONS.format(goal=goal), analysis=analysis)


def single_stage_parts(goal: str, image_1: Image, image_2: Image) -> list[Part]:
    """The paper's single-stage ablation: questions and label request in one call."""
    tail = SINGLE_STAGE_TAIL.format(questions=QUESTIONS.format(goal=goal))
    return [INTRO_TWO, image_1, BETWEEN, image_2, tail]


def score_parts(goal: str, image: Image) -> list[Part]:
    """Stage 1 of the VLM-Score baseline: one image, asked for a score in [0, 1]."""
    return [INTRO_ONE, image, SCORE_QUESTIONS.format(goal=goal)]


def score_labeling_text(goal: str, analysis: str) -> str:
    """Stage 2 of VLM-Score: extract the score the analysis gave."""
    return SCORE_LABELING.format(questions=SCORE_QUESTIONS.format(goal=goal), analysis=analysis)


def template_id(prompt: str) -> str:
    """A short hash of every template string a prompt kind uses (part of the cache key).

    Editing a template changes the id, so old cached answers are never reused for a
    question that was not asked.
    """
    if prompt not in PROMPTS:
        raise ValueError(f"prompt must be one of {PROMPTS}, got {prompt!r}")
    texts = {
        "two_stage": (INTRO_TWO, BETWEEN, QUESTIONS, LABELING),
        "single_stage": (INTRO_TWO, BETWEEN, SINGLE_STAGE_TAIL, QUESTIONS, ASK_LABEL),
        "score": (INTRO_ONE, SCORE_QUESTIONS, SCORE_LABELING),
    }[prompt]
    digest = hashlib.sha256("\x1f".join((prompt, *texts)).encode()).hexdigest()
    return f"{prompt}-{digest[:12]}"
