"""Named presets (TOML), installed as ``rlvlmf_jax.configs`` so `--config NAME` works from any directory."""
