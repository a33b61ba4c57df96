"""The oracle interface every teacher implements: scripted ones and the VLM clients.

An oracle turns a batch of image pairs into preference labels. The training loop hands
it numpy arrays (pairs leave the compiled chunk as host arrays) and gets numpy arrays
back, so this module imports numpy only: nothing here may pull JAX into the HTTP path.

Label convention (the paper's, §4.1): ``0`` means the goal is better achieved in the
*first* image (image 1, ``images_a``), ``1`` in the *second* (image 2, ``images_b``),
``-1`` no preference (the VLM was unsure, said there is no difference, or no usable
answer came back). Pairs labelled ``-1`` are not used to train the reward.
"""

from __future__ import annotations

import abc
import concurrent.futures as cf
import threading
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

FIRST = 0  # the goal is better achieved in image 1 (images_a)
SECOND = 1  # the goal is better achieved in image 2 (images_b)
NO_PREFERENCE = -1  # unsure / no difference / no usable answer
EQUAL = 2  # equally good (scripted B-Pref "equal" teacher only); trained as P = 0.5


class Reason:
    """Why a pair got the label it got; counted per session so failures are visible.

    Only ``OK`` and ``NO_PREFERENCE`` come from a well-formed answer; every other code
    marks a ``-1`` that the model did not choose itself.
    """

    OK = "ok"  # a 0/1 label parsed from the answer
    NO_PREFERENCE = "no_preference"  # the answer itself said -1 / no difference
    UNPARSEABLE = "unparseable"  # an answer came back but held no label
    REFUSAL = "refusal"  # the model or its safety filter declined
    EMPTY = "empty"  # an answer with no text
    TRUNCATED = "truncated"  # the answer hit the token limit before a label
    INCONSISTENT = "inconsistent"  # order-swap check: (a, b) and (b, a) disagree
    HTTP_ERROR = "http_error"  # retries exhausted on 429/5xx/timeouts/resets
    REJECTED = "rejected"  # the server refused this one request (HTTP 400 and kin)
    BUDGET = "budget"  # the query budget was spent; nothing was sent
    EQUAL = "equal"  # scripted teacher: the two are too close to call (label EQUAL)
    SKIP = "skip"  # scripted teacher: both segments too poor to judge (label -1)


class PairBatch(NamedTuple):
    """Image pairs to label; ground truth is optional and never shown to a VLM."""

    images_a: np.ndarray  # [N, H, W, 3] uint8, "Image 1"
    images_b: np.ndarray  # [N, H, W, 3] uint8, "Image 2"
    progress_a: np.ndarray | None = None  # [N] float, task progress of images_a
    progress_b: np.ndarray | None = None  # [N] float, task progress of images_b

    def __len__(self) -> int:  # type: ignore[override]
        return int(np.shape(self.images_a)[0])

    def validate(self) -> PairBatch:
        """Checks shapes and dtypes once at the boundary; returns self for chaining."""
        a, b = np.asarray(self.images_a), np.asarray(self.images_b)
        if a.dtype != np.uint8 or b.dtype != np.uint8:
            raise ValueError(f"images must be uint8, got {a.dtype} and {b.dtype}")
        if a.ndim != 4 or a.shape[-1] != 3 or b.ndim != 4 or b.shape[-1] != 3:
            raise ValueError(f"images must be [N, H, W, 3], got {a.shape} and {b.shape}")
        if a.shape[0] != b.shape[0]:
            raise ValueError(f"images_a has {a.shape[0]} pairs, images_b {b.shape[0]}")
        for name in ("progress_a", "progress_b"):
            p = getattr(self, name)
            if p is not None and np.shape(p) != (a.shape[0],):
                raise ValueError(f"{name} must be [{a.shape[0]}], got {np.shape(p)}")
        return self


class LabelBatch(NamedTuple):
    """Labels for a PairBatch, in the same order."""

    labels: np.ndarray  # [N] int8 in {-1, 0, 1}, or EQUAL (2) from a scripted "equal" teacher
    reasons: tuple[str, ...]  # [N] Reason codes
    texts: tuple[str, ...] | None = None  # [N] the VLM's analysis text, if any

    def __len__(self) -> int:  # type: ignore[override]
        return int(self.labels.shape[0])


class ScoreBatch(NamedTuple):
    """VLM-Score baseline answers: one score in [0, 1] per image, NaN where none."""

    scores: np.ndarray  # [N] float32 in [0, 1], NaN if unsure or failed
    reasons: tuple[str, ...]  # [N] Reason codes
    texts: tuple[str, ...] | None = None  # [N] the VLM's analysis text


def gt_labels(progress_a: np.ndarray, progress_b: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """The ground-truth preference (more progress wins, ties within ``tol`` give -1).

    Used by reports and accuracy metrics; scripted teachers add noise on top of it.
    """
    pa, pb = np.asarray(progress_a, np.float64), np.asarray(progress_b, np.float64)
    out = np.where(pb > pa, SECOND, FIRST).astype(np.int8)
    out[np.abs(pb - pa) <= tol] = NO_PREFERENCE
    return out


@runtime_checkable
class Oracle(Protocol):
    """What the preference loop calls. ``label`` blocks; ``submit`` returns at once.

    ``submit`` lets the training loop send a session's pairs, keep training, and pick
    the labels up in a later chunk (``future.done()`` / ``future.result()``).
    """

    def label(self, pairs: PairBatch) -> LabelBatch: ...

    def submit(self, pairs: PairBatch) -> cf.Future[LabelBatch]: ...

    def close(self) -> None: ...


class BaseOracle(abc.ABC):
    """Gives a synchronous ``label`` a ``submit`` on one background thread.

    Scripted teachers subclass this and write ``label`` only; sessions submitted
    back to back are answered in order.
    """

    def __init__(self) -> None:
        self._executor: cf.ThreadPoolExecutor | None = None
        self._lock = threading.Lock()

    @abc.abstractmethod
    def label(self, pairs: PairBatch) -> LabelBatch:
        """Labels every pair of ``pairs``; must not raise for a bad answer (use -1)."""

    def submit(self, pairs: PairBatch) -> cf.Future[LabelBatch]:
        with self._lock:
            if self._executor is None:
                self._executor = cf.ThreadPoolExecutor(1, thread_name_prefix="oracle")
            return self._executor.submit(self.label, pairs)

    def close(self) -> None:
        with self._lock:
            if self._executor is not None:
                self._executor.shutdown(wait=True)
                self._executor = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
