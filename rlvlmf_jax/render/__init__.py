"""Batched ray-cast renderer of MJX models (placeholder until the renderer lands)."""
class Renderer:  # noqa: D101
    pass
