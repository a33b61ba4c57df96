"""A toy image task with known progress, for examples and tests (no environment needed).

Each frame is a dark background (a random tint per frame) with a yellow bar filled from
the left in proportion to ``progress`` in ``[0, 1]`` -- like a progress bar. A reward
model trained from preferences over such frames should rank them by progress.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def progress_bar_frames(progress: Any, size: int = 48, seed: int = 0) -> np.ndarray:
    """uint8 ``[N, size, size, 3]`` frames whose bar length is ``progress [N]`` x width."""
    progress = np.clip(np.asarray(progress, np.float64).ravel(), 0.0, 1.0)
    rng = np.random.default_rng(seed)
    n = progress.shape[0]
    frames = np.empty((n, size, size, 3), np.uint8)
    frames[:] = rng.integers(20, 28, (n, 1, 1, 3), dtype=np.uint8)
    lengths = np.round(progress * size).astype(int)
    top, bottom = size // 3, 2 * size // 3
    for k, length in enumerate(lengths):
        frames[k, top:bottom, :length] = (230, 210, 60)
    return frames


def preference_labels(progress_0: Any, progress_1: Any) -> np.ndarray:
    """Noise-free labels: 1.0 where segment 1 has more progress, else 0.0 (float32 [N])."""
    return (np.asarray(progress_1) > np.asarray(progress_0)).astype(np.float32)
