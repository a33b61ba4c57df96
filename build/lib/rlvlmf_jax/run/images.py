"""Writing frames to disk: image grids as PNG, rollouts as GIF.

Kept apart from the renderer (which returns arrays on the device) so the renderer
never does I/O and this module never imports JAX.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from PIL import Image

from rlvlmf_jax.errors import UsageError

IMAGE_SUFFIXES = (".png", ".gif")


def check_writable(path: str | Path, suffixes: tuple[str, ...] = IMAGE_SUFFIXES) -> Path:
    """Returns ``path`` if an image can be written there, else raises with one line.

    Checked before any rendering, so a typo costs no compile time.
    """
    path = Path(path)
    if path.suffix.lower() not in suffixes:
        raise UsageError(f"{path}: the file name must end in one of {', '.join(suffixes)}")
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a directory")
    if not parent.is_dir():
        raise FileNotFoundError(f"{parent} does not exist")
    try:
        with open(path, "ab"):
            pass
    except OSError as err:
        raise PermissionError(f"cannot write {path}: {err.strerror}") from None
    return path


def grid(images: np.ndarray, columns: int | None = None, pad: int = 2) -> np.ndarray:
    """Tiles uint8 images [N, H, W, 3] into one [rows*H, cols*W, 3] picture."""
    images = np.asarray(images)
    n, h, w, c = images.shape
    columns = columns or math.ceil(math.sqrt(n))
    rows = math.ceil(n / columns)
    out = np.full((rows * (h + pad) + pad, columns * (w + pad) + pad, c), 255, np.uint8)
    for i, image in enumerate(images):
        r, k = divmod(i, columns)
        y, x = pad + r * (h + pad), pad + k * (w + pad)
        out[y : y + h, x : x + w] = image
    return out


def save_png(path: str | Path, image: np.ndarray) -> None:
    Image.fromarray(np.asarray(image, np.uint8)).save(path)


def save_gif(path: str | Path, frames: np.ndarray, fps: float = 25.0) -> None:
    """Writes uint8 frames [T, H, W, 3] as a looping GIF."""
    pictures = [Image.fromarray(np.asarray(f, np.uint8)) for f in frames]
    pictures[0].save(
        path,
        save_all=True,
        append_images=pictures[1:],
        duration=max(1, int(round(1000 / fps))),
        loop=0,
    )
