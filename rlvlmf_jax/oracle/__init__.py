"""oracle (placeholder package; filled by its issue)."""
