"""The VLM-Score baseline's feedback path: a 0-1 score per image, regressed with MSE.

RL-VLM-F asks the teacher which of two images better achieves the goal; the paper's
"VLM Score" baseline instead asks for an absolute score of each image and regresses
the reward on it. Everything else (queries, budget, asynchrony, relabelling, PEBBLE
pre-training) is shared, so the two differ in exactly the feedback, as in the paper:

* :class:`ScoreProgram` -- the preference buffer keeps both images of a query and
  one score per image (``label [C, 2]``, ``-1`` where no score came back); the
  ensemble is fitted with :func:`rlvlmf_jax.reward.score_regression_loss` on the
  scored images instead of Bradley-Terry on the pairs;
* :class:`ScorePipeline` -- the host side: both images of every queried pair go to
  the oracle's ``score(images, progress)`` (a VLM with the score prompt, the mock
  server, or :class:`~rlvlmf_jax.oracle.teachers.SimulatedScore` offline).

A query therefore costs two scored images where a preference costs one comparison;
``pebble.budget`` still counts queries (pairs), so both methods see the same frames.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rlvlmf_jax import reward as rwd
from rlvlmf_jax.pebble import preferences
from rlvlmf_jax.pebble.core import PebbleParams, PebbleProgram
from rlvlmf_jax.pebble.labelling import LabelPipeline, Session

NO_SCORE = -1.0  # stored for an image whose score did not come back


def as_preferences(scores: jax.Array | np.ndarray):
    """Scores ``[..., 2]`` -> the preference they imply ``[...]``: 1 if the second
    image scored higher, 0 if the first, 0.5 for a tie, -1 if either is missing.
    Used for label-accuracy metrics and figures, never for training."""
    xp = jnp if isinstance(scores, jax.Array) else np
    s0, s1 = scores[..., 0], scores[..., 1]
    pref = xp.where(s1 > s0, 1.0, xp.where(s1 < s0, 0.0, 0.5))
    return xp.where((s0 < 0) | (s1 < 0), -1.0, pref).astype(xp.float32)


class ScoreProgram(PebbleProgram):
    """:class:`PebbleProgram` whose reward learns from per-image scores (MSE)."""

    def reward_init(self, key: jax.Array):
        params = super().reward_init(key)
        prefs = params.prefs
        label = jnp.full(prefs.label.shape + (2,), NO_SCORE, jnp.float32)
        return params.replace(prefs=prefs.replace(label=label))

    def _fit_seed(self, params: PebbleParams, pairs: preferences.LabelledPairs,
                  key: jax.Array) -> tuple[PebbleParams, dict]:
        """One seed's scores stored and its ensemble regressed to all of them."""
        c = self.config
        prefs = preferences.add(params.prefs, pairs)
        # [C, 2, ...] -> [2C, ...]: image 2i is frames_0[i], 2i+1 is frames_1[i]
        images = jnp.stack([self.images(prefs.frames_0, c.image_size),
                            self.images(prefs.frames_1, c.image_size)], axis=1)
        images = images.reshape((-1,) + images.shape[2:])
        score = prefs.label.reshape(-1)
        stored = jnp.repeat(jnp.arange(prefs.capacity) < prefs.count, 2)
        usable = stored & (score >= 0)
        order = jnp.argsort(~usable, stable=True)  # scored images first, as fit expects
        dataset = rwd.ScoreDataset(frames=images[order], score=jnp.clip(score[order], 0, 1),
                                   count=usable.sum(dtype=jnp.int32))
        reward_state, metrics = rwd.fit_loop(
            params.reward, dataset, key, jnp.int32(c.reward_epochs),
            jnp.float32(c.acc_threshold), c.reward_batch)
        implied = prefs.replace(label=as_preferences(prefs.label))
        metrics = {**metrics, **preferences.label_accuracy(implied),
                   "labels/scored_images": usable.sum(dtype=jnp.int32)}
        return params.replace(reward=reward_state, prefs=prefs), metrics


class ScorePipeline(LabelPipeline):
    """:class:`LabelPipeline` asking for a score per image instead of a preference."""

    def _label(self, images_0, images_1, progress_0, progress_1, n: int) -> np.ndarray:
        """Worker thread: scores ``[S, n, 2]`` of both images of the first ``n`` pairs."""
        a, b = np.asarray(images_0)[:, :n], np.asarray(images_1)[:, :n]
        pa, pb = np.asarray(progress_0)[:, :n], np.asarray(progress_1)[:, :n]
        seeds = a.shape[0]
        images = np.stack([a, b], axis=2).reshape((-1,) + a.shape[2:])
        progress = np.stack([pa, pb], axis=2).reshape(-1).astype(np.float32)
        out = self.oracle.score(np.ascontiguousarray(images, np.uint8), progress)
        with self._reasons_lock:
            self.reasons.update(out.reasons)
        scores = np.asarray(out.scores, np.float32)
        scores = np.where(np.isfinite(scores), np.clip(scores, 0.0, 1.0), NO_SCORE)
        return scores.reshape(seeds, n, 2)

    def _as_pairs(self, session: Session) -> preferences.LabelledPairs:
        scores = session.future.result()  # [S, n, 2]; re-raises a worker error here
        seeds, m = np.shape(session.progress_0)[:2]
        label = np.full((seeds, m, 2), NO_SCORE, np.float32)
        label[:, : session.sent] = scores
        mask = np.zeros((seeds, m), bool)
        mask[:, : session.sent] = True
        return preferences.LabelledPairs(session.frames_0, session.frames_1, label,
                                         np.asarray(session.progress_0, np.float32),
                                         np.asarray(session.progress_1, np.float32), mask)
