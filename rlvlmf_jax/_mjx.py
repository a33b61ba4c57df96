"""``mujoco.mjx``, imported without its start-up chatter.

mujoco-mjx prints "Failed to import warp" to stdout when the optional Warp backend is
absent (always, on CPU machines). Our commands print results to stdout, so the first
import of mjx goes through here with stdout captured.
"""

import contextlib
import io

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx  # noqa: F401

__all__ = ["mjx"]
