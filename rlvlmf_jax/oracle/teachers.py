"""Scripted teachers: preference labels computed from ground-truth task progress.

Two families, both behind the same :class:`~rlvlmf_jax.oracle.base.Oracle` interface
as the VLM clients, so a run switches teacher with one flag:

* :class:`GTPreference` -- the "GT preference" baseline, with B-Pref's noise models
  (Lee et al. 2021, "B-Pref: Benchmarking Preference-Based RL"): a stochastic teacher
  (Bradley-Terry with rationality ``beta``), a myopic one (discount ``gamma`` over the
  segment, recent frames weigh more), mistakes (label flipped with probability
  ``epsilon``), skips (no label when both segments are poor) and "equal" answers (when
  the two are too close to call). With the defaults it is B-Pref's perfect oracle.
* :class:`SimulatedVLM` -- a stand-in for a real VLM with the error profile the paper
  measured (its label-accuracy figure): the further apart two images are in task
  progress, the more often it answers, and the more often it is right.
* :class:`SimulatedScore` -- the VLM-Score baseline's offline teacher: a noisy 0-1
  score per image from its progress (``score(images, progress)``).

Progress arrives per frame in the :class:`PairBatch` (``[N]`` for single images, the
paper's setting, or ``[N, H]`` for segments of H frames). Teachers are numpy-only and
seeded, so a run with a scripted teacher is reproducible; their random stream goes into
a run's checkpoints (:func:`random_state`), so a resumed run draws the noise the run
that was never stopped would have drawn.
"""

from __future__ import annotations

import dataclasses
import heapq
import json
import threading
import time

import numpy as np

from rlvlmf_jax.oracle.base import (EQUAL, FIRST, NO_PREFERENCE, SECOND, BaseOracle, LabelBatch,
                                    PairBatch, Reason, ScoreBatch)


def segment_returns(progress: np.ndarray, gamma: float = 1.0) -> np.ndarray:
    """Sum of per-frame progress over each segment, frame t weighted ``gamma**(H-1-t)``.

    ``progress`` is ``[N]`` (one frame a segment) or ``[N, H]``. ``gamma = 1`` is the
    plain sum; ``gamma < 1`` is B-Pref's myopic teacher, who remembers the end best.
    """
    p = np.asarray(progress, np.float64)
    if p.ndim == 1:
        return p
    h = p.shape[1]
    weights = gamma ** np.arange(h - 1, -1, -1, dtype=np.float64)
    return p @ weights


@dataclasses.dataclass(frozen=True)
class NoiseModel:
    """B-Pref's scripted-teacher parameters (defaults: the perfect oracle)."""

    beta: float = np.inf
    """Rationality of the stochastic teacher: P[second] = sigmoid(beta * (R1 - R0)).
    ``inf`` always picks the better segment."""
    gamma: float = 1.0
    """Myopia: discount applied to earlier frames of a segment (1 = none)."""
    epsilon: float = 0.0
    """Probability that a label (0/1) is flipped: an honest mistake."""
    skip_threshold: float = -np.inf
    """Skip (label -1) when neither segment's return is above this value."""
    equal_threshold: float = 0.0
    """Answer "equal" when |R1 - R0| is below this value (0 disables it)."""

    def __post_init__(self):
        if not self.beta > 0:
            raise ValueError(f"beta must be > 0 (inf for a rational teacher), got {self.beta}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if not 0 <= self.epsilon <= 1:
            raise ValueError(f"epsilon must be in [0, 1], got {self.epsilon}")
        if not self.equal_threshold >= 0:  # NaN too
            raise ValueError(f"equal_threshold must be >= 0, got {self.equal_threshold}")
        if np.isnan(self.skip_threshold):
            raise ValueError("skip_threshold must be a number (-inf: never skip), got nan")


def noisy_preferences(
    progress_a: np.ndarray, progress_b: np.ndarray, noise: NoiseModel, rng: np.random.Generator
) -> tuple[np.ndarray, tuple[str, ...]]:
    """B-Pref's label rules for segments of per-frame progress (``[N]`` or ``[N, H]``),
    with its precedence: skip, then equal, over a choice that may be a mistake.

    As B-Pref's ``get_label``: skip and equal read the plain segment sums (skip when
    neither is above ``skip_threshold``); only the choice reads the myopic, discounted
    sums (``gamma``). One departure: the rational teacher (``beta = inf``) picks an
    exact tie by a fair coin, as the stochastic one does at any ``beta``, where B-Pref's
    ``1 * (r0 < r1)`` always names the first segment. B-Pref's dense rewards almost
    never tie; progress does (a drawer not yet moved), and "first" would be a label
    about the order of the pair, not about the images."""
    plain_a, plain_b = segment_returns(progress_a), segment_returns(progress_b)
    ra, rb = segment_returns(progress_a, noise.gamma), segment_returns(progress_b, noise.gamma)
    n = ra.shape[0]
    if np.isinf(noise.beta):
        second = _prefers_second(ra, rb, rng)
    else:
        p_second = 1.0 / (1.0 + np.exp(-noise.beta * (rb - ra)))
        second = rng.random(n) < p_second
    labels = np.where(second, SECOND, FIRST).astype(np.int8)
    flip = rng.random(n) < noise.epsilon
    labels[flip] = 1 - labels[flip]
    reasons = np.full(n, Reason.OK, dtype=object)
    equal = np.abs(plain_b - plain_a) < noise.equal_threshold
    labels[equal], reasons[equal] = EQUAL, Reason.EQUAL
    skip = np.maximum(plain_a, plain_b) <= noise.skip_threshold
    labels[skip], reasons[skip] = NO_PREFERENCE, Reason.SKIP
    return labels, tuple(reasons)


def _prefers_second(ra: np.ndarray, rb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``[N]`` bool: the second segment has the larger return; an exact tie is a fair
    coin, drawn only when there is one, so a stream without ties stays as it was."""
    second = rb > ra
    tie = rb == ra
    if tie.any():
        second[tie] = rng.random(int(tie.sum())) < 0.5
    return second


def _require_progress(pairs: PairBatch, who: str) -> tuple[np.ndarray, np.ndarray]:
    if pairs.progress_a is None or pairs.progress_b is None:
        raise ValueError(f"{who} labels from ground-truth progress; the PairBatch carries none")
    return np.asarray(pairs.progress_a), np.asarray(pairs.progress_b)


class SeededTeacher(BaseOracle):
    """A scripted teacher's random stream: one numpy generator, shared by the sessions
    of every thread under the oracle's lock, saved and restored with a checkpoint."""

    def __init__(self, seed: int = 0):
        super().__init__()
        self._rng = np.random.default_rng(seed)

    def _draw(self, fn):
        with self._lock:  # one RNG, sessions may come from several threads
            return fn(self._rng)

    def random_state(self) -> str:
        """The generator's state as JSON (its 128-bit integers kept exact)."""
        with self._lock:
            return json.dumps(self._rng.bit_generator.state)

    def set_random_state(self, state: str) -> None:
        with self._lock:
            self._rng.bit_generator.state = json.loads(state)


def random_state(oracle) -> str | None:
    """``oracle``'s random stream for a checkpoint; None for one without (VLM clients)."""
    get = getattr(oracle, "random_state", None)
    return get() if callable(get) else None


def set_random_state(oracle, state: str | None) -> bool:
    """Restores what :func:`random_state` saved; False if ``oracle`` cannot take it."""
    if state is None:
        return True
    put = getattr(oracle, "set_random_state", None)
    if not callable(put):
        return False
    put(state)
    return True


class GTPreference(SeededTeacher):
    """Labels from ground-truth progress, optionally through B-Pref's noise models."""

    def __init__(self, noise: NoiseModel = NoiseModel(), seed: int = 0):
        super().__init__(seed)
        self.noise = noise

    def label(self, pairs: PairBatch) -> LabelBatch:
        pa, pb = _require_progress(pairs, "GTPreference")
        labels, reasons = self._draw(lambda rng: noisy_preferences(pa, pb, self.noise, rng))
        return LabelBatch(labels, reasons)


@dataclasses.dataclass(frozen=True)
class VLMErrorProfile:
    """How a simulated VLM errs as a function of the progress gap g in [0, 1].

    P[no preference | g] = unsure_at_zero + (unsure_at_one - unsure_at_zero) * g
    P[correct | answered, g] = correct_at_zero + (correct_at_one - correct_at_zero) * g**shape

    The defaults follow the trend of the paper's label-accuracy figure (CartPole,
    drawer, soccer): near chance with many "no preference" answers when two images are
    close in progress, mostly right and rarely unsure when they are far apart.
    """

    unsure_at_zero: float = 0.45
    """Share of "no preference" answers for two images of equal progress."""
    unsure_at_one: float = 0.05
    """Share of "no preference" answers for the largest progress gap."""
    correct_at_zero: float = 0.55
    """Accuracy of the answered labels at a zero gap (0.5 is chance)."""
    correct_at_one: float = 0.97
    """Accuracy of the answered labels at the largest gap."""
    shape: float = 0.5
    """Curvature of accuracy in the gap (< 1: accuracy rises fast for small gaps)."""

    def __post_init__(self):
        for name in ("unsure_at_zero", "unsure_at_one", "correct_at_zero", "correct_at_one"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be a probability, got {getattr(self, name)}")
        if not self.shape > 0:  # NaN too
            raise ValueError(f"shape must be > 0, got {self.shape}")

    def unsure(self, gap: np.ndarray) -> np.ndarray:
        return self.unsure_at_zero + (self.unsure_at_one - self.unsure_at_zero) * gap

    def correct(self, gap: np.ndarray) -> np.ndarray:
        return self.correct_at_zero + (self.correct_at_one - self.correct_at_zero) * gap**self.shape


class SimulatedVLM(SeededTeacher):
    """A VLM stand-in whose accuracy and "unsure" rate depend on the progress gap.

    ``progress_range`` is the span of the task's progress (the gap is divided by it
    and clipped to [0, 1]); CartPole's progress already lies in [0, 1].
    """

    def __init__(self, profile: VLMErrorProfile = VLMErrorProfile(), progress_range: float = 1.0,
                 seed: int = 0):
        super().__init__(seed)
        if not progress_range > 0:
            raise ValueError(f"progress_range must be > 0, got {progress_range}")
        self.profile = profile
        self.progress_range = float(progress_range)

    def label(self, pairs: PairBatch) -> LabelBatch:
        pa, pb = _require_progress(pairs, "SimulatedVLM")
        ra, rb = segment_returns(pa), segment_returns(pb)
        gap = np.clip(np.abs(rb - ra) / self.progress_range, 0.0, 1.0)
        n = gap.shape[0]
        second, draw_right, draw_unsure = self._draw(  # a tie's "truth" is a fair coin
            lambda rng: (_prefers_second(ra, rb, rng), rng.random(n), rng.random(n)))
        truth = np.where(second, SECOND, FIRST).astype(np.int8)
        right = draw_right < self.profile.correct(gap)
        labels = np.where(right, truth, 1 - truth).astype(np.int8)
        unsure = draw_unsure < self.profile.unsure(gap)
        labels[unsure] = NO_PREFERENCE
        reasons = tuple(Reason.NO_PREFERENCE if u else Reason.OK for u in unsure)
        return LabelBatch(labels, reasons)


class SimulatedScore(SeededTeacher):
    """The VLM-Score baseline's offline teacher: a score in [0, 1] per image.

    ``score = clip((progress - progress_start) / progress_range + N(0, noise^2), 0, 1)``,
    and no score (NaN) with probability ``unsure``. ``noise=0, unsure=0`` is the perfect
    score teacher (GT progress rescaled). The defaults are a stand-in, not a
    measurement: the paper reports that absolute VLM scores are noisy and poorly
    calibrated (which is why RL-VLM-F asks for comparisons), and nothing here claims a
    value for a real VLM. Scores are absolute, so ``progress_start`` says where the
    task's progress starts: 0 for CartPole and drawer-open, minus the start distance
    for soccer and sweep-into, whose progress is minus a distance.
    """

    def __init__(self, progress_range: float = 1.0, noise: float = 0.2, unsure: float = 0.1,
                 seed: int = 0, progress_start: float = 0.0):
        super().__init__(seed)
        if not progress_range > 0 or not noise >= 0 or not 0 <= unsure <= 1:  # NaN too
            raise ValueError("progress_range must be > 0, noise >= 0, unsure in [0, 1]")
        if not np.isfinite(progress_start):
            raise ValueError(f"progress_start must be finite, got {progress_start}")
        self.progress_range, self.noise, self.unsure = float(progress_range), noise, unsure
        self.progress_start = float(progress_start)

    def score(self, images: np.ndarray, progress: np.ndarray | None = None) -> ScoreBatch:
        if progress is None:
            raise ValueError("SimulatedScore needs the ground-truth progress of every image")
        p = np.asarray(progress, np.float64).reshape(len(images), -1)[:, -1]  # last frame
        noise, draw = self._draw(lambda rng: (rng.normal(size=p.shape), rng.random(p.shape)))
        scores = np.clip((p - self.progress_start) / self.progress_range + self.noise * noise,
                         0.0, 1.0)
        unsure = draw < self.unsure
        scores[unsure] = np.nan
        reasons = tuple(Reason.NO_PREFERENCE if u else Reason.OK for u in unsure)
        return ScoreBatch(scores.astype(np.float32), reasons)

    def label(self, pairs: PairBatch) -> LabelBatch:
        """Preferences implied by two scores (for tools that only call ``label``)."""
        a = self.score(pairs.images_a, pairs.progress_a).scores
        b = self.score(pairs.images_b, pairs.progress_b).scores
        labels = np.where(b > a, SECOND, FIRST).astype(np.int8)
        missing = ~np.isfinite(a) | ~np.isfinite(b) | (a == b)
        labels[missing] = NO_PREFERENCE
        return LabelBatch(labels, tuple(Reason.NO_PREFERENCE if m else Reason.OK
                                        for m in missing))


class Delayed(BaseOracle):
    """Another oracle made slow: a server answering each pair after ``latency_s``, with
    ``in_flight`` pairs being answered at once (across sessions, as a VLM endpoint
    with a concurrency limit would).

    Each pair takes the earliest free slot; a session returns when its last pair is
    done, with the inner oracle's labels. Sessions submitted from several threads
    share the slots, so a second session overlaps the first one's tail. The timing of
    a remote VLM, without one (benchmarks of the asynchronous pipeline).
    """

    def __init__(self, inner, latency_s: float, in_flight: int = 1):
        super().__init__()
        if not 0 <= latency_s < np.inf or in_flight < 1:  # NaN too
            raise ValueError("latency_s must be finite and >= 0 and in_flight >= 1")
        self.inner, self.latency_s, self.in_flight = inner, float(latency_s), int(in_flight)
        self._slots = [0.0] * self.in_flight  # monotonic time at which each slot frees up
        self._slots_lock = threading.Lock()

    def _schedule(self, n_pairs: int) -> float:
        """Books ``n_pairs`` pairs on the slots; returns when the last one is done."""
        now, done = time.monotonic(), time.monotonic()
        with self._slots_lock:
            for _ in range(n_pairs):
                start = max(now, heapq.heappop(self._slots))
                heapq.heappush(self._slots, start + self.latency_s)
                done = max(done, start + self.latency_s)
        return done

    def label(self, pairs: PairBatch) -> LabelBatch:
        deadline = self._schedule(len(pairs))
        out = self.inner.label(pairs)  # thread-safe: teachers lock their own RNG
        time.sleep(max(0.0, deadline - time.monotonic()))
        return out

    def random_state(self) -> str | None:
        return random_state(self.inner)

    def set_random_state(self, state: str | None) -> None:
        if not set_random_state(self.inner, state):
            raise ValueError(f"{type(self.inner).__name__} has no random stream to restore")

    def close(self) -> None:
        try:
            self.inner.close()
        finally:
            super().close()
